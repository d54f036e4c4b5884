"""Joint synthesis (§6): losses on hand-computed cases, H over all M steps, the growing
dataset, the partition, the partition check (planted violation), tiny end-to-end runs,
checkpoint/resume, and bad spec inputs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from lyapverify import nets
from lyapverify.errors import SpecError
from lyapverify.lqr import dlqr
from lyapverify.problem import VerificationProblem
from lyapverify.spec import load_spec, validate_spec
from lyapverify.synthesis import losses
from lyapverify.synthesis.boxes import Partition, initial_partition
from lyapverify.synthesis.data import Dataset, boundary_samples, near_origin_samples
from lyapverify.synthesis.models import set_linear
from lyapverify.systems import get_system
from lyapverify.tasks import RunContext
from lyapverify.unroll import UnrolledCondition

# A 2-D linear plant (a slightly unstable rotation) that a saturated linear gain stabilises.
A2 = [[1.02, 0.05], [-0.05, 1.01]]
B2 = [[0.0], [0.1]]


def _linear_spec(tmp_path: Path, **over) -> dict:
    d = {
        "task": "synthesize",
        "system": {
            "name": "linear",
            "params": {"A": A2, "B": B2, "u_lower": [-1.0], "u_upper": [1.0]},
        },
        "condition": {"M": 2, "sigma": [0.4, 1.6], "alpha": 0.001, "origin_box": 0.02},
        "alpha_train": 0.01,
        "controller": {"hidden": [4, 4]},
        "lyapunov": {"type": "quadratic"},
        "init": {"method": "lqr", "level_samples": 5000, "level": 0.8},
        "train": {
            "steps": 6,
            "retrain_steps": 3,
            "batch": 64,
            "dataset": {"samples": 256, "capacity": 512},
            "pgd": {"every": 3, "starts": 64, "steps": 5},
            "region": {"samples": 32, "every": 3},
            "size": {"target": 0.5, "samples": 256},
            "checkpoint_every": 3,
        },
        "certified": {"batch_boxes": 32, "init_box_size": 0.5, "split": {"max_boxes": 2000}},
        "rho": {"growth": 1.3, "bisect": 1, "max_probes": 4},
        "loop": {"rounds": 2},
        "certify": {
            "max_boxes": 20000,
            "time_limit": 60,
            "batch_boxes": 1024,
            "backend": "partition",
            "formal": "partition",
        },
        "roa": {"samples": 20000, "trials": 2, "plot": False},
        "output": {"dir": str(tmp_path / "models"), "verify_spec": str(tmp_path / "verify.yaml")},
        "seed": 0,
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    return d


def _spec(d: dict, tmp_path: Path):
    return validate_spec(d, where="s.yaml", base_dir=tmp_path).model


# --------------------------------------------------------------------------------------
# losses on hand-computed cases
# --------------------------------------------------------------------------------------
def test_domain_violation_counts_every_step():
    lo, up = torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])
    # M = 3: inside at step 1, 0.5 above in x0 at step 2, 0.25 below in x1 and 2 above in x0 at step 3
    xs = torch.tensor([[[0.0, 0.0], [1.5, 0.0], [3.0, -1.25]]])
    H = losses.domain_violation(xs, lo, up)
    assert H.shape == (1,)
    assert float(H) == pytest.approx(0.5 + 2.0 + 0.25)
    # only the last step leaves X: H must still see it
    xs_last = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [0.0, 1.1]]])
    assert float(losses.domain_violation(xs_last, lo, up)) == pytest.approx(0.1)


def test_stability_loss_hand_computed():
    F = torch.tensor([0.3, -0.2, 0.5, 0.4])
    H = torch.tensor([0.0, 0.5, 0.0, 1.0])
    V = torch.tensor([0.2, 0.1, 2.0, 0.9])
    rho, c0 = 1.0, 2.0
    # relu(min(relu(F) + c0 H, rho - V))
    want = [min(0.3, 0.8), min(0.0 + 1.0, 0.9), 0.0, min(0.4 + 2.0, 0.1)]
    got = losses.stability_loss(F, H, V, rho, c0)
    assert got.tolist() == pytest.approx(want)


def test_region_size_and_l1_hand_computed():
    V = torch.tensor([0.5, 1.0, 3.0, 5.0])
    assert float(losses.region_loss(V, 2.0)) == pytest.approx(0.5 + 1.5)  # sum relu(V/rho - 1)
    # 1 of 4 inside {V <= 1}; target 0.75 -> the 3 smallest: relu(V - 1) = 0, 0, 2 -> mean 2/3
    assert float(losses.size_loss(V, 1.0, 0.75)) == pytest.approx(2.0 / 3.0)
    assert float(losses.size_loss(V, 1.0, 0.5)) == pytest.approx(0.0)  # 2 of 4 inside: met
    lin = torch.nn.Linear(2, 1)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[1.0, -2.0]]))
        lin.bias.fill_(-0.5)
    assert float(losses.l1_penalty([lin]).detach()) == pytest.approx(3.5)


def test_condition_terms_match_the_unrolled_graph():
    torch.manual_seed(0)
    s = get_system("pendulum")
    c = nets.appendix_f_controller(s)
    V = nets.appendix_f_lyapunov(s)
    sigma = (0.3, 1.5, 1.2)
    cond = UnrolledCondition(s, c, V, 3, sigma, 0.01, s.domain_lower, s.domain_upper, rho=5.0)
    x = (torch.rand(256, 2) - 0.5) * 24
    F, H, V0 = losses.condition_terms(s, c, V, x, 3, sigma, 0.01, s.domain_lower, s.domain_upper)
    with torch.no_grad():
        y = cond(x)
    assert torch.allclose(F, -y[:, 0], atol=1e-4, rtol=1e-5)
    assert torch.allclose(V0, y[:, -1] + 5.0, atol=1e-4)
    margins = y[:, cond.margin_slice]
    assert torch.allclose(H, torch.relu(-margins).sum(dim=1), atol=1e-4)


def test_box_loss_is_zero_exactly_when_proven():
    g = torch.Generator().manual_seed(1)
    lb = torch.randn(2000, 6, generator=g)
    lb[::3, 1:5] = torch.rand(667, 4, generator=g)  # some boxes stay inside X
    sl = slice(1, 5)
    loss = losses.box_loss(lb, torch.ones(2000), 1.0, 1.0, sl)
    proven = losses.proven_by_bounds(lb, sl, 0.0)
    assert torch.equal(loss == 0, proven)
    assert bool(proven.any()) and bool((~proven).any())


# --------------------------------------------------------------------------------------
# networks, data, partition
# --------------------------------------------------------------------------------------
def test_set_linear_is_exact():
    s = get_system("quadrotor2d")
    c = nets.appendix_f_controller(s)
    K = np.arange(12, dtype=float).reshape(2, 6) / 10
    set_linear(c, K, noise=0.0)
    x = (torch.rand(500, 6) - 0.5) * 0.4
    want = torch.clamp(
        s.u_eq - x @ torch.as_tensor(K, dtype=torch.float32).T, 0.0, float(s.u_upper[0])
    )
    assert torch.allclose(c(x), want, atol=1e-5)


def test_lqr_gain_stabilises():
    A = np.array(A2)
    B = np.array(B2)
    K, P, _ = dlqr(A, B, np.eye(2), np.eye(1), method="scipy")
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1


def test_dataset_grows_with_counterexamples(tmp_path):
    from lyapverify.synthesis.runner import build

    spec = _spec(_linear_spec(tmp_path, init={"method": "lqr", "K": [[-3.0, -3.0]]}), tmp_path)
    syn = build(spec, seed=0)  # a destabilising gain: PGD finds violations everywhere
    n0 = len(syn.data)
    added = syn.refresh_counterexamples()
    assert added > 0
    assert len(syn.data) == n0 + added
    assert syn.data.added == added
    # the points really violate the condition (the training one, at the training level)
    y = syn.cond(syn.data.extra)
    from lyapverify.unroll import violation

    assert bool((violation(y) > 0).all())


def test_dataset_capacity_and_sampling():
    ds = Dataset(torch.zeros(10, 2), capacity=5)
    ds.add(torch.arange(14.0).reshape(7, 2))
    assert len(ds) == 15 and ds.extra[0].tolist() == [4.0, 5.0]  # oldest dropped
    g = torch.Generator().manual_seed(0)
    x = ds.sample(100, g, extra_share=0.5)
    assert x.shape == (100, 2) and int((x.abs().sum(1) > 0).sum()) == 50


def test_boundary_and_near_origin_samples():
    g = torch.Generator().manual_seed(0)
    lo, up = torch.tensor([-2.0, -1.0, -3.0]), torch.tensor([2.0, 1.0, 3.0])
    xb = boundary_samples(500, lo, up, g)
    on_face = ((xb - lo).abs() < 1e-6) | ((up - xb).abs() < 1e-6)
    assert bool(on_face.any(dim=1).all()) and bool(((xb >= lo) & (xb <= up)).all())
    xn = near_origin_samples(2000, lo, up, 0.05, torch.zeros(3), g)
    assert bool(((xn >= lo) & (xn <= up)).all())
    assert bool((xn.abs().max(dim=1).values >= 0.05 - 1e-6).all())
    assert float((xn.abs().max(dim=1).values < 0.3).double().mean()) > 0.2  # concentrated


def test_partition_covers_domain_minus_hole():
    lo, up = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0])
    P = initial_partition(lo, up, 0.1, torch.zeros(2), 0.7)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        idx = torch.randperm(len(P), generator=g)[: len(P) // 3]
        P.split(idx, torch.randint(0, 2, (idx.numel(),), generator=g))
    assert float(P.volume().sum()) == pytest.approx(8.0 - 0.04, rel=1e-5)
    x = lo + (up - lo) * torch.rand(5000, 2, generator=g)
    x = x[x.abs().max(dim=1).values > 0.1]
    inside = ((x[:, None] >= P.lows[None]) & (x[:, None] <= P.ups[None])).all(dim=2)
    assert bool((inside.sum(dim=1) >= 1).all())
    holes = ((P.lows < 0.1) & (P.ups > -0.1)).all(dim=1)  # no box overlaps the open hole
    assert not bool(holes.any())
    d = Partition.from_state_dict(P.state_dict())
    assert torch.equal(d.lows, P.lows) and len(d) == len(P)


# --------------------------------------------------------------------------------------
# the partition check: planted violation and a clean problem
# --------------------------------------------------------------------------------------
def _linear_problem(K, rho):
    s = get_system("linear", {"A": A2, "B": B2, "u_lower": [-1.0], "u_upper": [1.0]})
    Kn = np.asarray(K, dtype=float)
    c = nets.LinearController(Kn, s.u_eq, s.x_eq, s.u_lower, s.u_upper)
    _, P, _ = dlqr(np.array(A2), np.array(B2), np.eye(2), np.eye(1), method="scipy")
    V = nets.QuadraticLyapunov.from_matrix(P, s.x_eq)
    return VerificationProblem(
        s,
        c,
        V,
        2,
        (0.4, 1.6),
        0.001,
        s.domain_lower.clone(),
        s.domain_upper.clone(),
        origin_box=0.02,
        rho=rho,
    )


def _check(problem, rho):
    from lyapverify.bounds import BoundedGraph
    from lyapverify.synthesis.certify import certify_partition

    cond = problem.condition_module(rho)
    bg = BoundedGraph(cond, example_inputs=torch.zeros(2, 2))
    part = initial_partition(problem.lower, problem.upper, problem.origin_box, problem.x_eq, 0.5)
    return certify_partition(problem, bg, cond, part, rho, max_boxes=50_000, time_limit=60)


def test_certify_partition_finds_planted_violation():
    K, _, _ = dlqr(np.array(A2), np.array(B2), np.eye(2), np.eye(1), method="scipy")
    bad = _linear_problem(-K, 5.0)  # the sign flipped: the loop is unstable
    r = _check(bad, 5.0)
    assert r.status == "falsified"
    x = torch.tensor([r.counterexample["x"]], dtype=torch.float64)
    from lyapverify.attack import recheck_by_simulation

    assert bool(recheck_by_simulation(bad, x, rho=5.0).confirmed.all())


def test_certify_partition_proves_lqr_level():
    K, P, _ = dlqr(np.array(A2), np.array(B2), np.eye(2), np.eye(1), method="scipy")
    good = _linear_problem(K, None)
    rho = 0.5 * float(np.linalg.eigvalsh(P).min())  # {V <= rho} well inside X, |u| small
    r = _check(good, rho)
    assert r.status == "verified", r.reason
    # every box of the final partition is proven; a sampled check agrees
    g = torch.Generator().manual_seed(0)
    x = -1 + 2 * torch.rand(20000, 2, generator=g)
    x = x[x.abs().max(dim=1).values >= 0.02]
    y = good.condition_module(rho)(x)
    from lyapverify.unroll import condition_holds

    assert bool(condition_holds(y).all())


# --------------------------------------------------------------------------------------
# tiny end-to-end runs, resume
# --------------------------------------------------------------------------------------
MODEL_FILES = ("controller.pt", "lyapunov.pt", "controller.onnx", "lyapunov.onnx", "meta.json")


def test_tiny_run_trains_verifies_and_writes_models(tmp_path, capsys):
    """End to end into a fresh folder; a second run into it is refused before any work
    (exit 2, one line naming output.dir, the files untouched) unless --force is given."""
    from lyapverify.cli import main
    from lyapverify.synthesis import run

    d = _linear_spec(tmp_path)
    spec_file = tmp_path / "synth.yaml"
    spec_file.write_text(yaml.safe_dump(d))
    loaded = load_spec(spec_file)
    ctx = RunContext(spec_path=spec_file, out_dir=tmp_path / "art", progress=False)
    res = run(loaded.model, ctx)
    rep = res.report
    assert rep["status"] == "certified", rep.get("verification")
    assert rep["rho"] > 0 and 0 < rep["roa"]["volume"] <= 4.0
    out = tmp_path / "models"
    assert rep["models"]["dir"] == str(out) and rep["models"]["installed"]
    for f in MODEL_FILES:
        assert (out / f).is_file()
    assert rep["models"]["onnx_check"]["controller"]["passed"]
    # the verify spec written beside the models loads, and its rho is the certified one
    v = load_spec(tmp_path / "verify.yaml")
    assert v.task == "verify" and v.model.rho_value == pytest.approx(rep["rho"])
    assert v.model.condition.M == 2 and list(v.model.condition.sigma) == [0.4, 1.6]
    assert len(rep["training"]["rounds"]) >= 1
    # the exported pair satisfies the condition at rho at sampled points (float64)
    from lyapverify.problem import problem_from_spec

    prob = problem_from_spec(v.model).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    x = (-1 + 2 * torch.rand(20000, 2, generator=g)).double()
    x = x[x.abs().max(dim=1).values >= 0.02]
    from lyapverify.unroll import condition_holds

    assert bool(condition_holds(prob.condition_module(rep["rho"])(x)).all())
    # a second run into the same folder: exit 2 before any work, nothing replaced
    before = {f: (out / f).read_bytes() for f in MODEL_FILES}
    spec_before = (tmp_path / "verify.yaml").read_bytes()
    capsys.readouterr()
    assert main(["run", str(spec_file), "--out", str(tmp_path / "art2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "output.dir" in err[0] and "--force" in err[0]
    assert not (tmp_path / "art2" / "models").exists()  # no training started
    assert before == {f: (out / f).read_bytes() for f in MODEL_FILES}
    assert spec_before == (tmp_path / "verify.yaml").read_bytes()
    # with --force the run replaces them
    forced = RunContext(spec_path=spec_file, out_dir=tmp_path / "art3", progress=False, force=True)
    rep3 = run(loaded.model, forced).report
    assert rep3["status"] == "certified" and rep3["models"]["installed"]
    assert json.loads((out / "meta.json").read_text())["seed"] == 0


def test_existing_verify_spec_or_file_at_output_dir_is_refused(tmp_path):
    """An existing output.verify_spec (with a fresh output.dir), or a file where output.dir
    should be, is one UserError naming the field, before any work."""
    from lyapverify.errors import UserError
    from lyapverify.synthesis import run

    (tmp_path / "verify.yaml").write_text("task: verify\n")
    spec = _spec(_linear_spec(tmp_path), tmp_path)
    ctx = RunContext(spec_path=tmp_path / "s.yaml", out_dir=tmp_path / "art", progress=False)
    with pytest.raises(UserError, match="output.verify_spec"):
        run(spec, ctx)
    (tmp_path / "models").write_text("not a folder")
    with pytest.raises(UserError, match="output.dir: .* is not a folder"):
        run(spec, ctx)
    assert (tmp_path / "verify.yaml").read_text() == "task: verify\n"
    assert not (tmp_path / "art" / "models").exists()


def test_resume_from_checkpoint_reproduces(tmp_path):
    from lyapverify.synthesis.runner import _load, _save, build

    spec = _spec(_linear_spec(tmp_path), tmp_path)
    a = build(spec, seed=3)
    a.train(6)
    b = build(spec, seed=3)
    b.train(3)
    _save(tmp_path / "c.ckpt.pt", b, {"round": 0})
    c = build(spec, seed=3)
    assert _load(tmp_path / "c.ckpt.pt", c) == {"round": 0}
    c.train(3)
    for k, v in a.controller.state_dict().items():
        assert torch.equal(v, c.controller.state_dict()[k]), k
    for k, v in a.lyapunov.state_dict().items():
        assert torch.equal(v, c.lyapunov.state_dict()[k]), k
    assert len(a.partition) == len(c.partition) and len(a.data) == len(c.data)
    # and training changed something (the test can fail)
    d = build(spec, seed=3)
    assert not torch.equal(d.lyapunov.R, a.lyapunov.R)


def test_run_resume_continues(tmp_path):
    """An interrupted run (checkpoint after round 0) resumed gives the uninterrupted result."""
    from lyapverify.synthesis.runner import build, synthesize

    spec = _spec(_linear_spec(tmp_path, loop={"rounds": 2, "patience": 5}), tmp_path)
    full = synthesize(build(spec, seed=0))
    spec1 = _spec(_linear_spec(tmp_path, loop={"rounds": 1, "patience": 5}), tmp_path)
    ck = tmp_path / "s.ckpt.pt"
    synthesize(build(spec1, seed=0), checkpoint=ck)
    resumed = synthesize(build(spec, seed=0), checkpoint=ck, resume=True)
    assert [r["certified_rho"] for r in resumed["rounds"]] == [
        r["certified_rho"] for r in full["rounds"]
    ]


def test_local_loss_zero_for_lqr_and_positive_for_unstable_gain(tmp_path):
    """train.local: relu(F / V) near x* is 0 for the LQR pair with its Lyapunov matrix and
    > 0 (and independent of the radius scale) when the controller is switched off."""
    from lyapverify.synthesis.runner import build

    for mode in ("linear", "samples"):
        d = _linear_spec(tmp_path, train={"local": {"weight": 1.0, "samples": 512, "mode": mode}})
        _check_local_loss(build(_spec(d, tmp_path), seed=0))


def test_l1_ball_vertices_hold_the_worst_direction():
    """The linearised condition ||G A d||_1 / ||G d||_1 is worst at a vertex of the local
    unit ball: a dense scan of the circle (n = 2) and random directions (n = 3) never
    beat the vertices, the 2-D scan reaches them, and each vertex zeroes n - 1 rows of G."""
    g = torch.Generator().manual_seed(0)
    for n, r in ((2, 3), (2, 5), (3, 4)):
        for _ in range(5):
            G = torch.randn(r, n, generator=g, dtype=torch.float64)
            A = torch.randn(n, n, generator=g, dtype=torch.float64)
            D = losses.l1_ball_vertices(G)
            assert D.shape == (2 * math.comb(r, n - 1), n)
            assert torch.allclose(D.abs().amax(1), torch.ones(len(D), dtype=D.dtype))
            zeros = ((D @ G.T).abs() < 1e-9 * (D @ G.T).abs().amax(1, keepdim=True)).sum(1)
            assert bool((zeros >= n - 1).all())

            def ratio(d, G=G, A=A):
                return (d @ (G @ A).T).abs().sum(1) / (d @ G.T).abs().sum(1)

            if n == 2:
                t = torch.linspace(0, 2 * math.pi, 200001, dtype=torch.float64)
                d = torch.stack([t.cos(), t.sin()], 1)
            else:
                d = torch.randn(200000, n, generator=g, dtype=torch.float64)
            best, scan = float(ratio(D).max()), float(ratio(d).max())
            assert scan <= best * (1 + 1e-12)
            if n == 2:
                assert scan >= best * (1 - 1e-4)


def test_local_vertices_loss_finds_the_l1_corner(tmp_path):
    """A neural V that is eps ||x||_1 near x* (phi flat) has corners on the axes; the LQR
    loop moves x_2 there while x_1 barely changes, so V rises at the corner. The vertices
    loss sees it; every sampled state of the hole's edge is at most as bad as the worst
    vertex (the loop is linear)."""
    from lyapverify.synthesis.runner import build

    local = {"weight": 1.0, "mode": "vertices", "radius": [1.0, 4.0]}
    d = _linear_spec(tmp_path, lyapunov={"type": "neural", "hidden": [4]}, train={"local": local})
    syn = build(_spec(d, tmp_path), seed=0)
    with torch.no_grad():
        syn.lyapunov.phi.layers[-1].weight.zero_()
        syn.lyapunov.R.zero_()  # V = eps ||x - x*||_1
    assert float(syn.local_loss().detach()) > 1e-3
    with torch.no_grad():
        F, _, V = syn._terms(syn._local_vertices())
        Fs, _, Vs = syn._terms(syn._local_points(4096))
    assert float((Fs / Vs).max()) <= float((F / V).max()) + 1e-9
    assert float((Fs / Vs).max()) > 0.0  # the planted corner is a real violation


def _check_local_loss(syn) -> None:
    assert float(syn.local_loss().detach()) == 0.0
    with torch.no_grad():
        for p in syn.controller.parameters():
            p.zero_()  # u = u* = 0: the open loop A2 is unstable
    a = float(syn.local_loss().detach())
    assert a > 1e-3
    syn.hole *= 0.1  # F and V are both quadratic in x for a linear loop: same ratio
    b = float(syn.local_loss().detach())
    assert abs(a - b) < 0.1 * a


# --------------------------------------------------------------------------------------
# bad spec inputs: one line naming the field
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"alpha_train": 0.0001}, "alpha_train"),
        ({"condition": {"M": 2, "sigma": [0.4, 1.5]}}, "condition.sigma"),
        ({"controller": {"hidden": [1, 4]}}, "controller.hidden"),
        ({"lyapunov": {"type": "quadratic", "hidden": [4]}}, "lyapunov.hidden"),
        ({"init": {"method": "lqr", "Q": [1.0, 2.0, 3.0]}}, "init.Q"),
        ({"init": {"method": "lqr", "K": [[1.0]]}}, "init.K"),
        ({"train": {"method": "magic"}}, "train.method"),
        ({"train": {"steps": 0}}, "train.steps"),
        ({"certified": {"init_box_size": [0.5]}}, "certified.init_box_size"),
        ({"rho": {"growth": 0.9}}, "rho.growth"),
        ({"domain": {"lower": [-1, -1, -1], "upper": [1, 1, 1]}}, "domain.lower"),
        ({"bogus": 1}, "bogus"),
        (
            {"controller": {"hidden": [4, 4], "guard": {"state": "x0", "margin": 0.1}}},
            "controller.guard.state",
        ),
        ({"train": {"size": {"target": 1.5}}}, "train.size.target"),
        ({"train": {"local": {"radius": [4.0, 1.0]}}}, "train.local.radius"),
        ({"train": {"local": {"mode": "vertices"}}}, "train.local.mode"),
        (
            {"lyapunov": {"type": "neural"}, "train": {"local": {"mode": "linear"}}},
            "train.local.mode",
        ),
    ],
)
def test_bad_spec_inputs_name_the_field(tmp_path, over, field):
    d = _linear_spec(tmp_path, **over)
    with pytest.raises(SpecError) as err:
        validate_spec(d, where="s.yaml", base_dir=tmp_path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"s.yaml: {field}"), msg


def test_guard_in_a_synthesize_spec_is_built_and_checked(tmp_path):
    from lyapverify.synthesis.runner import build

    d = _linear_spec(tmp_path)
    d["system"] = {"name": "quadrotor2d"}
    d["condition"] = {"M": 1, "alpha": 0.001, "origin_box": 0.01}
    d["controller"] = {"hidden": [8], "guard": {"state": "theta_dot", "margin": 0.05}}
    d["certified"] = {"batch_boxes": 32, "init_box_size": 0.5, "split": {"max_boxes": 2000}}
    syn = build(_spec(d, tmp_path), seed=0)
    assert syn.controller.guard is not None and syn.controller.guard.margin == 0.05
    d["controller"]["guard"]["margin"] = 3.0  # half of theta_dot's range
    with pytest.raises(SpecError) as err:
        validate_spec(d, where="s.yaml", base_dir=tmp_path)
    assert str(err.value).startswith("s.yaml: controller.guard.margin"), str(err.value)


def test_spec_requires_output_and_builtin_system(tmp_path):
    d = _linear_spec(tmp_path)
    del d["output"]
    with pytest.raises(SpecError, match="output"):
        validate_spec(d, where="s.yaml", base_dir=tmp_path)


def test_shipped_synthesize_specs_validate():
    root = Path(__file__).resolve().parents[1] / "specs"
    files = sorted(root.glob("synthesize_*.yaml"))
    if not files:
        pytest.skip("no synthesize specs shipped yet")
    for f in files:
        loaded = load_spec(f)
        assert loaded.task == "synthesize"
        assert math.isclose(sum(loaded.model.sigma) / loaded.model.condition.M, 1.0, rel_tol=1e-9)


def test_loop_with_the_project_verifier(tmp_path):
    """The round check and the final check by lyapverify.verifier (rho: auto)."""
    from lyapverify.synthesis import run

    d = _linear_spec(
        tmp_path, certify={"backend": "verifier", "formal": "verifier", "time_limit": 60}
    )
    spec_file = tmp_path / "synth.yaml"
    spec_file.write_text(yaml.safe_dump(d))
    ctx = RunContext(spec_path=spec_file, out_dir=tmp_path / "art", progress=False)
    res = run(load_spec(spec_file).model, ctx)
    rep = res.report
    assert rep["status"] == "certified", rep.get("verification")
    assert rep["verification"]["by"] == "lyapverify.verifier"
    assert (tmp_path / "models" / "lyapunov.onnx").is_file()  # installed (nothing was there)
    rounds = rep["training"]["rounds"]
    assert rounds and rounds[0]["probes"][0]["by"].startswith("lyapverify.verifier")
    # the next round trains at the level the verifier proved (rho grows)
    assert all(r["certified_rho"] is not None for r in rounds)
    if len(rounds) > 1:
        assert rounds[1]["train_rho"] == pytest.approx(rounds[0]["certified_rho"])


def test_synthesis_prints_its_phases_with_the_round_count_and_the_time_limit(tmp_path, capsys):
    """With progress on, the run says what it does before round 1 (method, rounds, time limit)
    and names each round as r/N when it trains and when it verifies."""
    from lyapverify.synthesis import run

    d = _linear_spec(tmp_path)
    d["loop"] = {**d.get("loop", {}), "rounds": 1}
    d["train"] = {**d["train"], "time_limit": 300}
    spec_file = tmp_path / "synth.yaml"
    spec_file.write_text(yaml.safe_dump(d))
    ctx = RunContext(spec_path=spec_file, out_dir=tmp_path / "art", progress=True)
    run(load_spec(spec_file).model, ctx)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("synthesize:")]
    assert err and "up to 1 rounds" in err[0] and "time limit 300 s" in err[0]
    assert any("round 1/1: training" in ln for ln in err)
    assert any("round 1/1: verifying at rho" in ln for ln in err)
