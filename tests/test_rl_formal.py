"""Formal proof of an RL certificate (lyapverify/rl/formal.py) and BaB's continue mode.

* the exported M-step graph (σ's softmax inside) computes the certificate's F, in torch, in
  onnxruntime and in the bound engine;
* a planted violation (zero torque: the pendulum falls away from upright, so V grows) is
  never proven: BaB returns float64-confirmed counterexamples, in stop and continue mode;
* every proven box is sound: sampled states in it satisfy F <= 0 by plain simulation.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from lyapverify.bab import BaBConfig
from lyapverify.rl.certificate import (
    Certificate,
    StepWeights,
    collect_rollouts,
    residual_batched,
)
from lyapverify.rl.formal import FormalCondition, formal_problem, prove, sample_in_boxes
from lyapverify.rl.policies import Clip, Policy
from lyapverify.systems import get_system

REPO = Path(__file__).resolve().parents[1]


def _policy(actor: nn.Module, value: nn.Module) -> Policy:
    for m in (actor, value):
        for p in m.parameters():
            p.requires_grad_(False)
    return Policy(actor.eval(), value.eval(), 3, 1, [-2.0], [2.0], {"kind": "test"})


def _toy(M: int, seed: int = 0, zero_torque: bool = False):
    """A small exportable policy/value and a random certificate on the gym pendulum."""
    torch.manual_seed(seed)
    lin = nn.Linear(3, 1)
    if zero_torque:
        nn.init.zeros_(lin.weight)
        nn.init.zeros_(lin.bias)
    actor = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 3), lin, Clip([-2.0], [2.0]))
    if not zero_torque:
        actor = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 1), Clip([-2.0], [2.0]))
    value = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 1))
    if zero_torque:  # V = beta |obs - obs_eq|^2 only (J and phi constant)
        for m in (*value.modules(),):
            if isinstance(m, nn.Linear):
                nn.init.zeros_(m.weight)
    pol = _policy(actor, value)
    obs_eq = torch.tensor([1.0, 0.0, 0.0])
    cert = Certificate(None, obs_eq, 0.0, beta=1.0 if zero_torque else 0.01, width=16, depth=2)
    if zero_torque:
        for m in cert.phi.modules():
            if isinstance(m, nn.Linear):
                nn.init.zeros_(m.weight)
    sigma = StepWeights(3, M, width=16, depth=2)
    with torch.no_grad():  # saturated logits, as trained σ networks have
        sigma.net[-1].weight.mul_(40.0)
    return get_system("gym_pendulum"), pol, cert, sigma


def test_formal_graph_is_the_certificate(tmp_path):
    from lyapverify.bab import ConditionGraph

    system, pol, cert, sigma = _toy(M=6, seed=1)
    prob = formal_problem(system, pol, cert, sigma, alpha=0.02, origin_box=0.05)
    cond = prob.condition_module(0.0)  # rows [-F, V - 0]
    g = torch.Generator().manual_seed(0)
    # states beyond [-pi, pi) too: V, pi and J see only (cos, sin)
    x = torch.rand(512, 2, generator=g) * torch.tensor([12.0, 16.0]) - torch.tensor([6.0, 8.0])
    with torch.no_grad():
        y = cond(x)
        data = collect_rollouts(system, pol, x, 6)
        cert.value = pol.value
        F_ref = residual_batched(data, cert, sigma, 0.02)
        V_ref = cert(system.observe(x)).squeeze(1)
        sig_ref = sigma(system.observe(x))
        sig_graph = cond.step_weights(system.observe(x))
    scale = 1.0 + V_ref.abs()
    assert float(((-y[:, 0] - F_ref).abs() / scale).max()) < 1e-5
    assert float(((y[:, 1] - V_ref).abs() / scale).max()) < 1e-5
    assert float((sig_graph - sig_ref).abs().max()) < 1e-5
    assert (sig_ref.max(dim=1).values > 14.0 / 6.0).any()  # the test's σ is far from uniform
    # the float64 re-simulation (recheck) agrees; ConditionGraph checks onnxruntime and the
    # bound engine against torch on 2048 states
    rc = prob.recheck(x)
    assert float(((rc.F - F_ref.double()).abs() / scale.double()).max()) < 1e-4
    gr = ConditionGraph(prob, rho_graph=0.0, path=tmp_path / "formal.onnx")
    assert gr.check["passed"] and gr.check["engine_max_scaled_err"] < 1e-4
    import onnx
    import onnxruntime as ort

    ops = {n.op_type for n in onnx.load(str(tmp_path / "formal.onnx")).graph.node}
    assert {"Sin", "Cos", "Clip", "Exp"} <= ops
    sess = ort.InferenceSession(str(tmp_path / "formal.onnx"))
    yo = sess.run(None, {"x": x.numpy().astype(np.float32)})[0]
    assert np.abs(yo - y.numpy()).max() / float(scale.max()) < 1e-4


def _bab_cfg(**kw) -> BaBConfig:
    base = dict(
        method="crown-forward",
        batch_size=256,
        presplit=16,
        min_frontier=256,
        attack_interval=2,
        checkpoint_interval=math.inf,
    )
    base.update(kw)
    return BaBConfig(**base)


def test_planted_violation_is_found_and_never_proven():
    # zero torque: from (0.5, 0.5) the pendulum falls away from upright, V = |obs - obs_eq|^2
    # grows along the whole horizon, so F > 0 on this box; from (0.5, -4) it swings up first
    system, pol, cert, sigma = _toy(M=3, zero_torque=True)
    box_lo, box_hi = torch.tensor([0.4, 0.3]), torch.tensor([0.6, 0.7])
    prob = formal_problem(system, pol, cert, sigma, 0.02, 0.05, lower=box_lo, upper=box_hi)
    rc = prob.recheck(box_lo + (box_hi - box_lo) * torch.rand(500, 2))
    assert bool((rc.F > 0).all())  # the plant really violates on the whole box
    res = prove(prob, _bab_cfg(), budget_s=20, progress=False)
    assert res.status == "falsified"
    assert res.proven_volume == 0.0
    c = res.counterexamples[0]
    assert c["F"] > 0 and all(box_lo[i] <= c["x"][i] <= box_hi[i] for i in range(2))
    # continue mode on a region with both signs: every counterexample is confirmed by
    # simulation, every proven box is sound, and the volumes add up
    lo, hi = torch.tensor([0.3, -4.0]), torch.tensor([0.7, 0.7])
    prob = formal_problem(system, pol, cert, sigma, 0.02, 0.05, lower=lo, upper=hi)
    res = prove(
        prob,
        _bab_cfg(on_counterexample="continue", min_width=1 / 24),
        budget_s=20,
        progress=False,
    )
    assert res.status == "falsified" and res.counterexamples
    xs = torch.tensor([c["x"] for c in res.counterexamples], dtype=torch.float64)
    assert bool((prob.recheck(xs).F > 0).all())
    assert res.proven_volume > 0 and res.falsified_volume > 0
    total = res.proven_volume + res.falsified_volume + res.undecided_volume
    assert total == pytest.approx(res.region_volume, rel=1e-6)
    plo, pup = res.boxes["proven"]
    pts = sample_in_boxes(plo, pup, 4000, torch.Generator().manual_seed(2))
    assert float(prob.recheck(pts).F.max()) <= 0.0
    # and the sampled violations of the region lie outside the proven boxes
    g = torch.Generator().manual_seed(3)
    x = lo.double() + (hi - lo).double() * torch.rand(4000, 2, generator=g, dtype=torch.float64)
    bad = x[prob.recheck(x).F > 0]
    inside = ((bad[:, None] >= plo[None]) & (bad[:, None] <= pup[None])).all(-1).any(-1)
    assert bad.shape[0] > 0 and not bool(inside.any())


def test_proven_boxes_are_sound_on_a_decreasing_certificate():
    # a certificate that holds on part of the region: the proof must cover some of it and
    # sampled states in the proven boxes satisfy F <= 0
    system, pol, cert, sigma = _toy(M=4, seed=3)
    lo, hi = torch.tensor([-3.0, -8.0]), torch.tensor([3.0, 8.0])
    prob = formal_problem(system, pol, cert, sigma, 0.02, 0.05, lower=lo, upper=hi)
    res = prove(
        prob, _bab_cfg(on_counterexample="continue", min_width=1 / 16), budget_s=8, progress=False
    )
    plo, pup = res.boxes["proven"]
    assert res.proven_volume > 0
    pts = sample_in_boxes(plo, pup, 5000, torch.Generator().manual_seed(4))
    assert float(prob.recheck(pts).F.max()) <= 0.0
    # nothing proven inside the excluded origin box
    assert not bool(((plo.abs() < 0.05) & (pup.abs() < 0.05)).all(dim=1).any())


def test_formal_condition_layout():
    system, pol, cert, sigma = _toy(M=2)
    cond = FormalCondition(
        system,
        pol.actor,
        pol.value,
        cert,
        sigma,
        0.02,
        system.domain_lower,
        system.domain_upper,
        torch.zeros(2),
        rho=3.0,
    )
    assert cond.n_outputs == 2 and cond.n == 2 and cond.M == 2
    with torch.no_grad():
        y = cond(torch.tensor([[0.3, 1.0]]))
        assert float(y[0, 1]) == pytest.approx(float(cond.V(torch.tensor([[0.3, 1.0]]))) - 3.0)


@pytest.mark.slow
def test_shipped_ppo_certificate_graph(tmp_path):
    """The shipped PPO certificate's 15-step graph exports, matches, and bounds soundly."""
    pytest.importorskip("stable_baselines3")
    from lyapverify.bab import ConditionGraph
    from lyapverify.bounds.testing import check_sound
    from lyapverify.rl.policies import from_sb3

    blob = torch.load(REPO / "models/rl/pendulum_ppo_certificate.pt", weights_only=False)
    pol = from_sb3(REPO / "models/rl/pendulum_ppo.zip", "ppo")
    cert = Certificate(None, torch.tensor(blob["obs_eq"]), blob["J_eq"], blob["beta"])
    cert.phi.load_state_dict(blob["certificates"][15]["phi"])
    sigma = StepWeights(3, 15)
    sigma.load_state_dict(blob["certificates"][15]["sigma"])
    system = get_system("gym_pendulum")
    prob = formal_problem(system, pol, cert, sigma, blob["alpha"], blob["delta"])
    gr = ConditionGraph(prob, rho_graph=0.0, path=tmp_path / "f.onnx")
    assert gr.check["passed"]
    g = torch.Generator().manual_seed(0)
    c = prob.lower.double() + (prob.upper - prob.lower).double() * torch.rand(
        32, 2, generator=g, dtype=torch.float64
    )
    bg = gr.graph(torch.float64)
    check_sound(bg, c - 0.01, c + 0.01, method="crown-forward", rtol=1e-9, atol=1e-9)
