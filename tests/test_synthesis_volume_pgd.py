"""train.method volume_pgd (lyapverify/synthesis/volume_pgd.py, staged.py): the start pair,
the exact face levels, the plant's symmetry and the boxes built from it, the selection's
attack, the stages, a tiny end-to-end run of one spec, and bad spec fields."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
from types import SimpleNamespace

import pytest
import torch
import yaml
from conftest import REPO

from lyapverify.attack import find_counterexamples
from lyapverify.errors import SpecError, UserError
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec, validate_spec
from lyapverify.synthesis import staged
from lyapverify.synthesis import volume_pgd as vp
from lyapverify.systems import system_class
from lyapverify.tasks import RunContext
from lyapverify.unroll import UnrolledCondition

YANG = {"dt": 0.01, "position_integration": "midpoint"}
LQR_SPEC = REPO / "specs" / "quadrotor2d_lqr_M1.yaml"  # K, P and the proven level 9.347
TINY = {"batch": 128, "volume_samples": 256, "pgd": {"every": 2, "starts": 64, "steps": 3}}
TINY |= {"select": {"every": 2, "samples": 2000, "pgd_starts": 64, "pgd_steps": 3}}
TINY |= {"attack": {"starts": 64, "steps": 5, "rounds": 1}}


def _tiny_spec(tmp_path, stages=None, params=None, **over) -> dict:
    """A quadrotor synthesize spec with tiny settings (seconds), writing into tmp_path/out."""
    stages = stages or [{"M": 3, "steps": 3, **TINY}, {"M": 1, "steps": 3, **TINY}]
    d = {
        "task": "synthesize",
        "system": {"name": "quadrotor2d", "params": dict(params or {})},
        "condition": {"M": 1, "sigma": [1.0], "alpha": 0.001, "origin_box": 0.01},
        "alpha_train": 0.01,
        "controller": {"hidden": [8], "guard": {"state": "theta_dot", "margin": 0.03}},
        "lyapunov": {"type": "quadratic"},
        "init": {"method": "lqr", "search_iters": 10, "level_samples": 2000},
        "train": {"method": "volume_pgd"},
        "volume_pgd": {
            "start": {"M": 1, "level": 9.347, "clip": ["theta_dot"]},
            "stages": stages,
            "rho": 1.0,
        },
        "verifier": {"method": "crown", "timeout": 120},
        "roa": {"samples": 10000, "trials": 1, "plot": False},
        "output": {"dir": str(tmp_path / "out"), "verify_spec": str(tmp_path / "out" / "v.yaml")},
        "seed": 0,
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    return d


def _spec(d, tmp_path):
    return validate_spec(d, where="s.yaml", base_dir=tmp_path).model


def _start(params=None) -> dict:
    """The start of a stage from the shipped LQR reference pair (K, P / 9.347)."""
    ref = yaml.safe_load(LQR_SPEC.read_text())
    system = system_class("quadrotor2d")(params or {})
    lo, up = system.domain_lower.float(), system.domain_upper.float()
    K = torch.tensor(ref["controller"]["K"], dtype=torch.float32)
    P = torch.tensor(ref["lyapunov"]["P"], dtype=torch.float32)
    info = {"K": ref["controller"]["K"], "P": ref["lyapunov"]["P"], "level": float(ref["rho"])}
    return {"system": system, "lower": lo, "upper": up, "K": K, "P": P} | {
        "level": float(ref["rho"]),
        "info": info,
    }


def _trainer(tmp_path, stage=None, witness_points=None, pocket=None, share=0.25):
    """A stage's trainer on the LQR start pair (default plant)."""
    stage = {"M": 1, "steps": 1, **TINY, **(stage or {})}
    if pocket is not None:
        stage["pocket"] = pocket
    spec = _spec(_tiny_spec(tmp_path, stages=[stage]), tmp_path)
    st = spec.volume_pgd.stages[0]
    start = _start()
    ctrl, V = staged._stage_pair(spec, st, start, None, 0)
    system, lo, up = start["system"], start["lower"], start["upper"]
    sym = system.symmetries()
    wb = []
    if witness_points is not None:
        wb = vp.witness_boxes(witness_points, lo, up, 0.05, sym)
    pk = []
    if st.pocket:
        pk = vp.symmetric_boxes(vp.pocket_box(st.pocket, system.state_names, lo, up), sym, lo, up)
    setup = vp.StageSetup(
        system, lo, up, (1.0,), 0.01, 0.001, 0.01, torch.Generator().manual_seed(0), wb, pk, share
    )
    return vp.VolumePGD(st, setup, ctrl, V)


# --------------------------------------------------------------------------------------
# the start pair
# --------------------------------------------------------------------------------------
def _pairs(bias):
    """A biased-pair controller for a random gain, ``x: [20000, 6]`` uniform in X, and the
    pre-activations of its pair units 0..3 there."""
    system = system_class("quadrotor2d")({})
    g = torch.Generator().manual_seed(0)
    K = torch.randn(2, 6, generator=g)
    lo, up = system.domain_lower.float(), system.domain_upper.float()
    ctrl = vp.biased_pair_controller(system, K, 8, bias, lo, up, g=g)
    x = lo + (up - lo) * torch.rand(20000, 6, generator=g)
    pre = x @ ctrl.net.layers[0].weight[:4].T + ctrl.net.layers[0].bias[:4]
    return system, K, ctrl, x, pre


def test_biased_pairs_hold_the_saturated_linear_gain_exactly_over_X():
    system, K, ctrl, x, pre = _pairs(1.0)
    want = torch.clamp(system.u_eq.reshape(1, -1) - x @ K.T, system.u_lower, system.u_upper)
    # the 4 free units start with output weights 1e-4: the gain is exact up to them
    assert torch.allclose(ctrl(x), want.float(), atol=5e-3)
    # no kink of the pairs inside X: the pre-activations of units 0..3 stay positive
    assert bool((pre > 0).all())


def test_bias_below_one_puts_kinks_inside_X():
    """The check above can fail: with bias 0.3 some pair pre-activation changes sign on X."""
    *_, pre = _pairs(0.3)
    assert bool((pre < 0).any())


def test_clip_units_hold_the_linear_loops_next_rate_inside_X():
    """The start pair's clip units (start.clip: theta_dot) keep the next theta_dot of states
    that the bare linear gain sends out of X inside X (before saturation and guard)."""
    start = _start()
    system, K, lo, up = start["system"], start["K"], start["lower"], start["upper"]
    st = SimpleNamespace(bias=1.0, clip=["theta_dot"], clip_margin=0.1)
    ctrl, _ = vp.start_pair(system, K, start["P"], 9.347, st, 8, lo, up)
    st.clip = []
    bare, _ = vp.start_pair(system, K, start["P"], 9.347, st, 8, lo, up)
    g = torch.Generator().manual_seed(1)
    x = lo + (up - lo) * torch.rand(20000, 6, generator=g)
    from lyapverify.synthesis.models import linearise

    A, B = (torch.as_tensor(t, dtype=torch.float32) for t in linearise(system))

    def next_rate(c):  # theta_dot+ of the linearised plant with the unsaturated net
        u = c.net(x) - c.net(system.x_eq.reshape(1, -1).float())
        return x @ A[5] + u @ B[5]

    out_bare = next_rate(bare).abs() > 3.0
    assert bool(out_bare.any())  # the check can fail: the bare gain leaves X here
    assert bool((next_rate(ctrl)[out_bare].abs() <= 3.0 - 0.1 + 1e-4).all())


def test_start_lyapunov_puts_the_start_level_at_1():
    start = _start()
    V = vp.start_lyapunov(start["P"], 9.347, start["system"].x_eq)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(100, 6, generator=g)
    want = (x * (x @ start["P"].double().T.float())).sum(1) / 9.347
    assert torch.allclose(V(x)[:, 0], want, rtol=1e-3)


# --------------------------------------------------------------------------------------
# faces and symmetry
# --------------------------------------------------------------------------------------
def test_midpoint_plant_has_no_uncontrolled_rows_and_no_face_term():
    system = system_class("quadrotor2d")(YANG)
    lo, up = system.domain_lower, system.domain_upper
    assert vp.uncontrolled_rows(system, lo, up) == []  # q+ depends on u through v+


def test_uncontrolled_rows_are_the_position_euler_steps():
    system = system_class("quadrotor2d")({})
    dt = float(system.params["dt"])
    rows = vp.uncontrolled_rows(system, system.domain_lower, system.domain_upper)
    assert rows == [(0, 3, dt), (1, 4, dt), (2, 5, dt)]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_face_level_is_the_exit_qp_minimum(seed):
    """face_level against cvxpy on min x^T Q x s.t. x_j + k x_v >= h, x_j <= h (both cases:
    the half-space minimiser inside or beyond the face, by scaling Q's (j, j) entry)."""
    import cvxpy as cp
    import numpy as np

    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, 6, generator=g, dtype=torch.float64)
    Q = A @ A.T + 0.5 * torch.eye(6, dtype=torch.float64)
    Q[1, 1] += 5.0 * seed  # larger seeds push the minimiser beyond x_1 = h
    j, v, k, h = 1, 4, 0.05, torch.tensor(0.75, dtype=torch.float64)
    x = cp.Variable(6)
    Qn = Q.numpy()
    prob = cp.Problem(
        cp.Minimize(cp.quad_form(x, 0.5 * (Qn + Qn.T))), [x[j] + k * x[v] >= 0.75, x[j] <= 0.75]
    )
    prob.solve()
    got = float(vp.face_level(Q, j, v, k, h))
    assert np.isclose(got, float(prob.value), rtol=1e-4, atol=1e-7), (got, prob.value)


@pytest.mark.parametrize("plant", [{}, YANG], ids=["paper", "yang"])
def test_quadrotor_mirror_is_a_symmetry_of_the_plant(plant):
    """The plant's symmetry maps the step onto itself (f(S x, P u) = S f(x, u)) and X, x*, u*
    onto themselves; without the rotor swap it is not one (the check can fail)."""
    system = system_class("quadrotor2d")(plant).double()
    (s,) = system.symmetries()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(64, 6, generator=g, dtype=torch.float64)
    u = 3.0 * torch.rand(64, 2, generator=g, dtype=torch.float64)
    assert torch.allclose(system(s.states(x), s.controls(u)), s.states(system(x, u)), atol=1e-12)
    assert not torch.allclose(system(s.states(x), u), s.states(system(x, u)), atol=1e-6)
    lo, up = s.box(system.domain_lower, system.domain_upper)
    assert torch.equal(lo, system.domain_lower) and torch.equal(up, system.domain_upper)
    assert torch.equal(s.states(system.x_eq), system.x_eq)
    assert torch.equal(s.controls(system.u_eq), system.u_eq)


def test_a_plant_without_symmetries_gets_no_image_boxes():
    system = system_class("pendulum")({})
    assert system.symmetries() == ()
    lo, up = system.domain_lower, system.domain_upper
    assert len(vp.witness_boxes(torch.zeros(2, 2), lo, up, 0.1, system.symmetries())) == 2


def test_witness_boxes_hold_the_witness_and_its_mirror_inside_X(tmp_path):
    point = torch.tensor([[0.74, 0.1, 0.2, 1.0, 2.0, -2.99]], dtype=torch.float64)
    tr = _trainer(tmp_path, witness_points=point)
    boxes = tr.su.witness
    assert len(boxes) == 2
    (s,) = tr.system.symmetries()
    for (lo, up), c in zip(boxes, (point[0], s.states(point[0])), strict=True):
        assert bool((lo <= c.float()).all() and (c.float() <= up).all())
        assert bool((lo >= tr.lo).all() and (up <= tr.up).all())  # clipped to X
    assert float(boxes[0][1][0]) == pytest.approx(0.75)  # x's face
    assert float(boxes[0][0][0]) == pytest.approx(0.74 - 0.05 * 0.75)
    # a share witness.share of the PGD's starts lies in the boxes (0 steps: the starts)
    x = tr.pgd(4000, 0)
    inside = torch.zeros(len(x), dtype=torch.bool)
    for lo, up in boxes:
        inside |= ((x >= lo) & (x <= up)).all(1)
    assert int(inside[:1000].sum()) == 1000 and int(inside[1000:].sum()) < 30
    assert len(tr.selection_boxes()) == 3  # X and the two witness boxes


def test_pocket_boxes_are_the_pocket_and_its_mirror_inside_X(tmp_path):
    """A stage's ``pocket`` adds a box and its mirror image to the selection attack: theta,
    z_dot, theta_dot confined to their ranges (theta and theta_dot negated in the mirror)."""
    assert _trainer(tmp_path).selection_boxes() == [None]
    pocket = [
        {"state": "theta", "range": [0.5, 1.1]},
        {"state": 4, "range": [-2.0, -0.5]},
        {"state": "theta_dot", "range": [-3.0, -2.5]},
    ]
    tr = _trainer(tmp_path, pocket=pocket)
    boxes = tr.selection_boxes()
    assert boxes[0] is None and len(boxes) == 3
    (lo1, up1), (lo2, up2) = boxes[1], boxes[2]
    for lo, up in boxes[1:]:
        assert bool((lo >= tr.lo).all() and (up <= tr.up).all() and (lo < up).all())
    for j in (0, 1, 3):
        assert lo1[j] == tr.lo[j] and up2[j] == tr.up[j]
    assert (float(lo1[2]), float(up1[2])) == pytest.approx((0.5, 1.1))
    assert (float(lo2[2]), float(up2[2])) == pytest.approx((-1.1, -0.5))
    assert (float(lo2[4]), float(up2[4])) == pytest.approx((-2.0, -0.5))  # z_dot not mirrored
    assert (float(lo2[5]), float(up2[5])) == pytest.approx((2.5, 3.0))


# --------------------------------------------------------------------------------------
# the selection and the stage
# --------------------------------------------------------------------------------------
def test_find_counterexamples_rejects_a_face_share_outside_0_1(tmp_path):
    tr = _trainer(tmp_path)
    cond = UnrolledCondition(tr.system, tr.controller, tr.V, 1, [1.0], 0.001, tr.lo, tr.up)
    with pytest.raises(ValueError, match="face_starts"):
        find_counterexamples(cond, face_starts=-0.1)


def test_attacked_level_finds_the_verifier_attack_violations_below_a_level(tmp_path):
    """The LQR start pair fails the condition below level 10 (its proven level is 1): the
    verifier's attack at 10 lowers the level to a V where a violation is confirmed; a level
    below the pair's clean level (0.05) stays where it is (the check can fail)."""
    tr = _trainer(tmp_path, {"attack": {"starts": 4096, "steps": 50, "rounds": 2}})
    with torch.no_grad():
        tr.V.R.mul_(0.3)  # V / 11: the proven level 1 becomes ~0.09, violations below 10
    assert len(tr.buffer) == 0
    got = tr.attacked_level(10.0)
    assert got < 10.0
    assert len(tr.buffer) > 0  # the attack's counterexamples join the training data D
    with torch.no_grad():
        V0, F, e = tr.terms(tr.buffer, 0.001)
    assert bool((((F > 0) | (e > 0)) & (V0 < 10.0)).all())
    cond = UnrolledCondition(
        tr.system, tr.controller, tr.V, 1, [1.0], 0.001, tr.lo, tr.up, rho=got * 1.001
    )
    ce = find_counterexamples(cond, origin_box=0.01, seed=0)
    assert len(ce) > 0
    with torch.no_grad():
        V0, F, e = tr.terms(ce.x, 0.001)
    assert bool(((F > 0) | (e > 0)).any())
    assert tr.attacked_level(0.05) == 0.05


def test_exact_level_is_capped_by_the_face_levels(tmp_path):
    select = {"every": 100, "samples": 20_000, "pgd_starts": 4096, "pgd_steps": 30}
    attack = {"starts": 4096, "steps": 50, "rounds": 2}
    tr = _trainer(tmp_path, {"level": "exact", "select": select, "attack": attack})
    clean, vol = tr.evaluate()
    assert clean <= float(tr.face_levels().detach().min()) + 1e-6
    assert 0.0 < vol < tr.volume_X
    assert tr.volume_X == pytest.approx(1.5 * 1.5 * math.pi * 8 * 8 * 6, rel=1e-6)


def test_spread_pgd_levels_find_violations_below_the_top_level(tmp_path):
    """With per-start levels in [0.3, 1 + delta] PGD returns violators well below the top
    level, where a search at the top level alone settles near it (shrunk LQR pair)."""
    found = {}
    for mode in ("top", "spread"):
        tr = _trainer(tmp_path, {"pgd_levels": mode})
        with torch.no_grad():
            tr.V.R.mul_(0.3)
        x = tr.pgd(2048, 20)
        with torch.no_grad():
            V0, F, e = tr.terms(x, 0.001)
        found[mode] = int((((F > 0) | (e > 0)) & (V0 < 0.6)).sum())
    assert found["spread"] > found["top"]


def _run_stage(tmp_path, stage, pair=None):
    spec = _spec(_tiny_spec(tmp_path, stages=[{"M": 1, **TINY, **stage}]), tmp_path)
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    return staged.run_stage(spec, 0, _start(), pair, 0, math.inf, ctx)


def _Q(V: dict) -> torch.Tensor:
    return V["eps"] * torch.eye(6) + V["R"].T @ V["R"]


def test_frozen_lyapunov_keeps_V_and_lyapunov_scale_scales_it(tmp_path):
    """``lyapunov_scale: c`` starts from c V; ``freeze_lyapunov`` then trains the controller
    alone (V stays c V, the controller moves where c V's larger set holds violations); without
    it V moves too (the check can fail)."""
    first = _run_stage(tmp_path, {"steps": 2})
    pair = {"controller": first["controller"], "lyapunov": first["lyapunov"]}
    R0 = pair["lyapunov"]["R"]
    # 0.09 V: its level 1 is the pair's level 11, where the condition fails
    bigger = {"lr": 0.01, "lyapunov_scale": 0.09, "batch": 1024}
    frozen = _run_stage(tmp_path, {"steps": 3, "freeze_lyapunov": True, **bigger}, pair)
    assert torch.allclose(frozen["lyapunov"]["R"], 0.3 * R0, rtol=1e-6, atol=0)
    assert torch.allclose(_Q(frozen["lyapunov"]), 0.09 * _Q(pair["lyapunov"]), rtol=1e-5)
    moved = [not torch.equal(frozen["controller"][k], v) for k, v in pair["controller"].items()]
    assert any(moved)
    free = _run_stage(tmp_path, {"steps": 3, **bigger}, pair)
    assert not torch.allclose(free["lyapunov"]["R"], 0.3 * R0, rtol=1e-6, atol=0)


def test_stage_guard_is_on_while_training(tmp_path):
    spec = _spec(_tiny_spec(tmp_path), tmp_path)
    st = spec.volume_pgd.stages[0].model_copy(
        update={"guard": spec.controller.guard.model_copy(update={"margin": 0.2})}
    )
    ctrl, _ = staged._stage_pair(spec, st, _start(), None, 0)
    assert ctrl.guard is not None and ctrl.guard.margin == pytest.approx(0.2)
    ctrl0, _ = staged._stage_pair(spec, spec.volume_pgd.stages[0], _start(), None, 0)
    assert ctrl0.guard is None


def test_attack_witnesses_are_counterexamples_of_the_stage_pair(tmp_path):
    """``witness: {by: attack}`` on the shrunk start pair: a point per level where the
    condition fails below that level; none below the pair's clean level."""
    stage = {"M": 1, "steps": 1, **TINY}
    stage["witness"] = {"levels": [10.0, 0.05], "by": "attack", "attack_starts": 2048}
    spec = _spec(_tiny_spec(tmp_path, stages=[stage]), tmp_path)
    st = spec.volume_pgd.stages[0]
    start = _start()
    ctrl, V = staged._stage_pair(spec, st, start, None, 0)
    with torch.no_grad():
        V.R.mul_(0.3)
    p = staged._problem(spec, st, ctrl, V, start["lower"], start["upper"], start["system"])
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    points, entries = staged.find_witnesses(spec, st, p, 0, ctx)
    assert [e["level"] for e in entries] == [10.0, 0.05]
    assert len(points) == 1 and "x" in entries[0] and "x" not in entries[1]
    cond = p.condition_module(10.0)
    with torch.no_grad():
        y = cond(points.float())
    assert bool(((-y[:, :-1]).max(dim=1).values > 0).all())  # the condition fails there


# --------------------------------------------------------------------------------------
# one spec, end to end
# --------------------------------------------------------------------------------------
def test_tiny_spec_trains_proves_and_writes_the_pair_and_its_verify_spec(tmp_path, capsys):
    """``lyapverify run`` on a two-stage spec (M = 3, then the spec's M = 1 with the guard,
    a pocket box and attack witnesses): the pair, its verify spec (loadable, quadratic V, the
    guard inside the controller), meta.json and train.json land in output.dir; a second run
    into it is refused before any work and leaves every file as it was."""
    from lyapverify.cli import main

    stages = [
        {"M": 3, "steps": 3, **TINY},
        {
            "M": 1,
            "steps": 3,
            **TINY,
            "guard": {"state": "theta_dot", "margin": 0.03},
            "pocket": [{"state": "theta", "range": [0.5, 1.1]}],
            "witness": {"levels": [1.0], "by": "attack", "attack_starts": 256},
        },
    ]
    f = tmp_path / "synth.yaml"
    f.write_text(yaml.safe_dump(_tiny_spec(tmp_path, stages=stages)))
    rc = main(["run", str(f), "--json", str(tmp_path / "r.json"), "--no-progress"])
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rc == 0 and rep["status"] == "certified", rep.get("verification")
    out = tmp_path / "out"
    assert rep["models"]["dir"] == str(out) and rep["models"]["installed"]
    files = ["controller.pt", "lyapunov.pt", "controller.onnx", "lyapunov.onnx"]
    files += ["meta.json", "train.json", "v.yaml"]
    assert all((out / n).is_file() for n in files)
    p = problem_from_spec(load_spec(out / "v.yaml").model)
    assert p.M == 1 and p.rho == pytest.approx(1.0) and hasattr(p.lyapunov, "Q")
    # the written controller holds theta_dot+ 0.03 inside X (the guard is in the ONNX pair)
    g = torch.Generator().manual_seed(0)
    x = p.lower + (p.upper - p.lower) * torch.rand(5000, 6, generator=g)
    nxt = p.system(x, p.controller(x))
    assert float(nxt[:, 5].abs().max()) <= 3.0 - 0.03 + 1e-5
    train = json.loads((out / "train.json").read_text())["stages"]
    assert [len(s) for s in train] == [2, 2]  # selections at steps 0 and 2 of each stage
    rows = rep["training"]["stages"]
    assert [r["M"] for r in rows] == [3, 1] and rows[1]["witnesses"][0]["level"] == 1.0
    # a second run: exit 2, one line naming output.dir, nothing replaced
    before = {n: (out / n).read_bytes() for n in files}
    capsys.readouterr()
    assert main(["run", str(f), "--out", str(tmp_path / "again")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "output.dir" in err[0]
    assert before == {n: (out / n).read_bytes() for n in files}
    assert not (tmp_path / "again" / "volume_pgd.ckpt.pt").exists()


def test_plant_params_are_the_plant_of_training_and_of_the_written_spec(tmp_path):
    """Yang et al.'s plant in system.params: the staged verify spec names it (one step, a
    short proof; written whatever the proof says)."""
    d = _tiny_spec(tmp_path, stages=[{"M": 1, "steps": 1, **TINY}], params=YANG)
    d["verifier"]["timeout"] = 5
    spec = _spec(d, tmp_path)
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    from lyapverify.synthesis import run

    rep = run(spec, ctx).report
    p = problem_from_spec(load_spec(tmp_path / "art" / "models" / "verify.yaml").model)
    assert p.system.params["dt"] == 0.01
    assert p.system.params["position_integration"] == "midpoint"
    assert rep["init"]["level"] == 9.347 and len(rep["training"]["stages"]) == 1


def test_resume_continues_after_the_last_finished_stage_that_matches(tmp_path):
    """A two-stage run, then the spec with its second stage changed and ``--resume``: the
    first stage is not trained again (its row is the saved one), the second is; a file of
    another start or seed is refused."""
    from lyapverify.synthesis import run

    s0, s1 = {"M": 3, "steps": 3, **TINY}, {"M": 1, "steps": 1, **TINY}
    one = _tiny_spec(tmp_path, stages=[s0, s1])
    one["verifier"]["timeout"] = 5
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    ctx.force = True  # both runs may write into the same output.dir
    first = run(_spec(one, tmp_path), ctx).report
    path = tmp_path / "art" / staged.PROGRESS
    assert len(torch.load(path, weights_only=False)["stage_specs"]) == 2
    two = copy.deepcopy(one)
    two["volume_pgd"]["stages"][1]["steps"] = 2
    ctx.resume = True
    second = run(_spec(two, tmp_path), ctx).report
    rows = second["training"]["stages"]
    assert rows[0] == first["training"]["stages"][0]  # the saved row, seconds and all
    assert rows[1]["steps"] == 2 and second["training"]["resumed_stages"] == 1
    other = copy.deepcopy(two)
    other["volume_pgd"]["start"]["level"] = 5.0
    with pytest.raises(UserError, match="another start or seed"):
        staged._load_progress(path, _spec(other, tmp_path), 0)
    with pytest.raises(UserError, match="another start or seed"):
        staged._load_progress(path, _spec(two, tmp_path), 1)


# --------------------------------------------------------------------------------------
# bad spec fields: one line naming the field, exit 2, before any work
# --------------------------------------------------------------------------------------
def _stage(**kw):
    return [{"M": 1, "steps": 1, **kw}]


@pytest.mark.parametrize(
    "over, field, message",
    [
        (
            {"volume_pgd": {"start": {"clip": ["theta_dott"]}}},
            "volume_pgd.start.clip[0]",
            "unknown state 'theta_dott'",
        ),
        ({"volume_pgd": {"start": {"M": 4}}}, "volume_pgd.start.M", "expected one of [1, 2, 3]"),
        (
            {"volume_pgd": {"stages": _stage(guard={"state": "theta_dot", "margin": 3.5})}},
            "volume_pgd.stages[0].guard.margin",
            "must be in [0, 3)",
        ),
        (
            {"volume_pgd": {"stages": _stage(attack={"face_starts": 1.5})}},
            "volume_pgd.stages[0].attack.face_starts",
            "less than or equal to 1",
        ),
        (
            {"volume_pgd": {"stages": _stage(attack={"starts": 0})}},
            "volume_pgd.stages[0].attack.starts",
            "must be at least 1, got 0",
        ),
        (
            {"volume_pgd": {"stages": _stage(witness={"levels": [1.0], "width": 0})}},
            "volume_pgd.stages[0].witness.width",
            "greater than 0",
        ),
        (
            {"volume_pgd": {"stages": _stage(witness={"levels": [1.0], "share": 1.5})}},
            "volume_pgd.stages[0].witness.share",
            "less than or equal to 1",
        ),
        (
            {"volume_pgd": {"stages": _stage(witness={"levels": []})}},
            "volume_pgd.stages[0].witness.levels",
            "at least 1",
        ),
        (
            {"volume_pgd": {"stages": [{"M": 3, "steps": 1}]}},
            "volume_pgd.stages[0].M",
            "the last stage trains the spec's own M = 1, got 3",
        ),
        (
            {"volume_pgd": {"stages": [{"M": 4, "steps": 1}, {"M": 1, "steps": 1}]}},
            "volume_pgd.stages[0].sigma",
            "required for M = 4",
        ),
        (
            {"volume_pgd": {"stages": [{"M": 2, "steps": 1, "sigma": [1.0]}, *_stage()]}},
            "volume_pgd.stages[0].sigma",
            "expected M=2 entries, got 1",
        ),
        (
            {"volume_pgd": {"stages": _stage(sigma=[0.5])}},
            "volume_pgd.stages[0].sigma",
            "uses condition.sigma",
        ),
        (
            {"volume_pgd": {"stages": _stage(pocket=[{"state": "spin", "range": [0, 1]}])}},
            "volume_pgd.stages[0].pocket[0].state",
            "unknown state 'spin'",
        ),
        (
            {"volume_pgd": {"stages": _stage(pocket=[{"state": 2, "range": [0.5, 2.0]}])}},
            "volume_pgd.stages[0].pocket[0].range",
            "(theta's range in X)",
        ),
        (
            {
                "volume_pgd": {
                    "stages": _stage(
                        pocket=[
                            {"state": 2, "range": [0.5, 1]},
                            {"state": "theta", "range": [0, 1]},
                        ]
                    )
                }
            },
            "volume_pgd.stages[0].pocket[1].state",
            "bounded twice",
        ),
        ({"volume_pgd": {"stages": []}}, "volume_pgd.stages", "at least 1"),
        (
            {"volume_pgd": {"stages": _stage(steps=0)}},
            "volume_pgd.stages[0].steps",
            "must be at least 1, got 0",
        ),
        ({"volume_pgd": {"rho": -1.0}}, "volume_pgd.rho[0]", "greater than 0"),
        ({"volume_pgd": {"rho": [1.0, 0]}}, "volume_pgd.rho[1]", "greater than 0"),
        (
            {"volume_pgd": {"start": {"level": "auto"}}},
            "volume_pgd.start.level",
            "expected 'verified' or a positive number, got 'auto'",
        ),
        (
            {"volume_pgd": {"start": {"level": 0}}},
            "volume_pgd.start.level",
            "expected 'verified' or a positive number, got 0",
        ),
        (
            {"volume_pgd": {"stages": _stage(lr_decay=0)}},
            "volume_pgd.stages[0].lr_decay",
            "greater than 0",
        ),
        ({"controller": {"hidden": [4]}}, "controller.hidden", "width >= 6"),
        ({"controller": {"hidden": [8, 8]}}, "controller.hidden", "one hidden layer"),
        ({"lyapunov": {"type": "neural"}}, "lyapunov.type", "needs a quadratic V"),
        ({"init": {"method": "random"}}, "init.method", "starts from the lqr gain"),
        ({"dtype": "float64"}, "dtype", "trains in float32"),
        ({"train": {"method": "certified"}}, "volume_pgd", "only for train.method volume_pgd"),
        ({"volume_pgd": None}, "volume_pgd", "required for train.method volume_pgd"),
    ],
)
def test_bad_spec_field_is_one_line_naming_it(tmp_path, over, field, message):
    d = _tiny_spec(tmp_path)
    for k, v in over.items():
        if k == "volume_pgd" and v is not None:
            d[k] = {**d[k], **v}
        elif isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    with pytest.raises(SpecError) as e:
        validate_spec(d, where="s.yaml", base_dir=tmp_path)
    assert e.value.where == f"s.yaml: {field}"
    assert message in e.value.message and "\n" not in str(e.value)


def test_bad_spec_field_exits_2_before_any_work(tmp_path, capsys):
    from lyapverify.cli import main

    d = _tiny_spec(tmp_path)
    d["volume_pgd"]["start"]["clip"] = ["theta_dott"]
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(d))
    assert main(["run", str(f), "--out", str(tmp_path / "art")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "volume_pgd.start.clip[0]" in err[0]
    assert not (tmp_path / "out").exists() and not (tmp_path / "art").exists()


def test_shipped_quadrotor_synthesize_specs_write_fresh_folders_outside_models():
    """Every quadrotor synthesize spec trains by volume_pgd, its last stage with its own M,
    into its own folder under lyapverify_out/ (never a shipped pair in models/)."""
    files = sorted((REPO / "specs").glob("synthesize_quadrotor2d*.yaml"))
    assert len(files) == 6
    dirs = set()
    for f in files:
        s = load_spec(f).model
        assert s.train.method == "volume_pgd"
        assert s.volume_pgd.stages[-1].M == s.condition.M
        out = s.output.dir
        assert out.parent == REPO / "lyapverify_out" and out.name == f.stem.replace(
            "synthesize_", ""
        )
        assert s.output.verify_spec.parent == out
        yang = s.system.params == YANG
        assert ("_yang_" in f.name) == yang and (yang or s.system.params == {})
        dirs.add(out)
    assert len(dirs) == 6


def test_lqr_tool_writes_the_plant_into_its_specs(tmp_path):
    """tools/make_quadrotor2d_lqr.py --plant yang: the written spec verifies on Yang et al.'s
    benchmark plant (dt 0.01, midpoint positions), the default one on the default plant."""
    path = REPO / "tools" / "make_quadrotor2d_lqr.py"
    spec = importlib.util.spec_from_file_location("make_quadrotor2d_lqr", path)
    lqr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lqr)
    K, P = [[0.0] * 6, [0.0] * 6], torch.eye(6).tolist()
    for plant, dt, mode in (("default", 0.05, "explicit_euler"), ("yang", 0.01, "midpoint")):
        params, prefix = lqr.PLANTS[plant]
        (tmp_path / "s.yaml").write_text(lqr.spec_text(K, P, 1, "1.0", 60, params))
        p = problem_from_spec(load_spec(tmp_path / "s.yaml").model)
        assert p.system.params["dt"] == dt and p.system.params["position_integration"] == mode
        assert prefix.startswith("quadrotor2d_")


# --------------------------------------------------------------------------------------
# slow: the real recipe
# --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_start_is_the_shipped_lqr_reference_pair(tmp_path):
    """The in-process start of the paper-plant spec (gain search, then the verifier's level)
    has the K and P of specs/quadrotor2d_lqr_M1.yaml, at a level the verifier proves again
    (at least that spec's rho)."""
    import numpy as np

    from lyapverify import verify

    spec = load_spec(REPO / "specs" / "synthesize_quadrotor2d_M3.yaml").model
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    start = staged._start(spec, 0, ctx, None)
    ref = yaml.safe_load(LQR_SPEC.read_text())
    assert np.allclose(start["info"]["K"], ref["controller"]["K"], rtol=1e-12, atol=1e-12)
    assert np.allclose(start["info"]["P"], ref["lyapunov"]["P"], rtol=1e-12, atol=1e-12)
    assert start["level"] >= float(ref["rho"])
    assert verify(LQR_SPEC, rho=start["level"], roa_samples=1000, roa_trials=1).status == "verified"


@pytest.mark.slow
def test_M3_stage_reproduces_the_first_selections_of_the_shipped_M3_pair(tmp_path):
    """Stage 0 of the Yang-plant M = 3 spec from the shipped LQR reference level (73.9) gives
    the clean levels that models/quadrotor2d_yang_M3/train.json logged at steps 0, 100 and 200."""
    spec = load_spec(REPO / "specs" / "synthesize_quadrotor2d_yang_M3.yaml").model
    v = spec.volume_pgd
    st = v.stages[0].model_copy(update={"steps": 201})
    start = v.start.model_copy(update={"level": 73.9})
    spec = spec.model_copy(
        update={"volume_pgd": v.model_copy(update={"stages": [st], "start": start})}
    )
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path, progress=False)
    res = staged.run_stage(spec, 0, staged._start(spec, 0, ctx, None), None, 0, math.inf, ctx)
    ref = json.loads((REPO / "models" / "quadrotor2d_yang_M3" / "train.json").read_text())["log"]
    got = [(r["step"], r["clean_level"]) for r in res["log"]]
    assert got == [(r["step"], r["clean_level"]) for r in ref[: len(got)]] and len(got) == 3


@pytest.mark.slow
def test_yang_M3_spec_trains_and_certifies(tmp_path):
    """The Yang-plant M = 3 spec end to end (hours on one core), into a fresh folder."""
    from lyapverify.synthesis import run

    spec = load_spec(REPO / "specs" / "synthesize_quadrotor2d_yang_M3.yaml").model
    out = spec.output.model_copy(update={"dir": tmp_path / "m", "verify_spec": tmp_path / "v.yaml"})
    spec = spec.model_copy(update={"output": out})
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    rep = run(spec, ctx).report
    assert rep["status"] == "certified" and rep["roa"]["volume"] > 100
    assert load_spec(tmp_path / "v.yaml").model.rho_value == pytest.approx(rep["rho"])
