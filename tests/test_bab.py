"""Branch-and-bound (lyapverify/bab/): box bookkeeping, the float rule, the search itself.

Soundness checks: proven leaves tile the region exactly and every sampled point of a proven
leaf satisfies the condition in float64; planted violations are found *by the search* (no PGD
before it) and re-simulate; a timeout leaves the undecided volume accounted for.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
import torch
from torch import nn

from lyapverify import nets
from lyapverify.attack import recheck_by_simulation
from lyapverify.bab import (
    BaBConfig,
    BaBState,
    Boxes,
    BranchAndBound,
    ConditionGraph,
    Queue,
    margins,
    outward,
    presplit_region,
    region_sample_check,
    split_boxes,
    split_scores,
)
from lyapverify.certificate import generalized_decrease, rollout
from lyapverify.problem import VerificationProblem
from lyapverify.systems import get_system


def lqr_pendulum():
    """Discrete LQR (Q = I, R = 1) on the pendulum's linearisation; V = x^T P x."""
    s = get_system("pendulum")
    A = np.array([[1.0, 0.05], [0.05 * 9.81 / 0.5, 1 - 0.05 * 0.1 / 0.0375]])
    B = np.array([[0.0], [0.05 / 0.0375]])
    P = sla.solve_discrete_are(A, B, np.eye(2), np.eye(1))
    K = np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    return s, K, P


def make_problem(M=1, dom=1.0, controller=None, rho=None, clamp="clip", origin_box=0.01):
    s, K, P = lqr_pendulum()
    ctrl = controller or nets.LinearController(K, s.u_eq, s.x_eq, s.u_lower, s.u_upper, clamp)
    V = nets.QuadraticLyapunov.from_matrix(P, s.x_eq)
    sigma = {1: (1.0,), 2: (0.4, 1.6), 3: (0.3, 1.5, 1.2)}[M]
    return VerificationProblem(
        s,
        ctrl,
        V,
        M,
        sigma,
        0.001,
        torch.full((2,), -dom),
        torch.full((2,), dom),
        origin_box=origin_box,
        tolerance=0.0,
        rho=rho,
    )


class WeakenedController(nn.Module):
    """The LQR law, but pushing the wrong way on ``x0 > 0.5`` (a planted violation):
    ``u = clamp(-K x + 40 relu(x0 - 0.5), -6, 6)``."""

    def __init__(self, K):
        super().__init__()
        self.register_buffer("K", torch.as_tensor(np.asarray(K), dtype=torch.float32))

    def forward(self, x):
        bad = torch.relu(x[:, 0:1] - 0.5) * 40.0
        return torch.clamp(-(x @ self.K.T) + bad, -6.0, 6.0)


def fast_config(**kw) -> BaBConfig:
    base = dict(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    base.update(kw)
    return BaBConfig(**base)


def simulate_violation(problem, x, rho):
    """Independent float64 re-simulation: min(decrease-side gap, rho - V) at x (> 0: violated)."""
    p = problem.to(dtype=torch.float64)
    x = torch.as_tensor(x, dtype=torch.float64).reshape(1, -1)
    with torch.no_grad():
        xs = rollout(p.system, p.controller, x, p.M)
        F = float(generalized_decrease(p.lyapunov, xs, x, p.sigma, p.alpha)[0])
        V = float(p.lyapunov(x).reshape(-1)[0])
    out = float(torch.maximum(p.lower - xs, xs - p.upper).max())
    return min(max(F - p.tolerance, out - p.tolerance), rho - V)


# --------------------------------------------------------------------------------------
# bookkeeping
# --------------------------------------------------------------------------------------
def test_outward_rounding_covers_float64_boxes():
    lo = torch.tensor([[0.012, -0.1, 1.0 / 3.0]], dtype=torch.float64)
    up = torch.tensor([[0.7, 0.84, 2.0 / 3.0]], dtype=torch.float64)
    l32, u32 = outward(lo, up, torch.float32)
    assert l32.dtype == torch.float32
    assert bool((l32.double() <= lo).all()) and bool((u32.double() >= up).all())
    # and not by more than one ulp
    assert bool((torch.nextafter(l32, torch.full_like(l32, math.inf)).double() > lo).all())


@pytest.mark.parametrize("d", [1, 2, 3])
def test_split_boxes_tile_the_parent(d):
    g = torch.Generator().manual_seed(0)
    lo = torch.rand(5, 3, generator=g)
    up = lo + torch.rand(5, 3, generator=g) + 0.1
    score = torch.rand(5, 3, generator=g)
    cl, cu = split_boxes(lo, up, score, d)
    assert cl.shape == (5 * 2**d, 3)
    vol = torch.prod(cu - cl, dim=1).reshape(5, 2**d).sum(1)
    assert torch.allclose(vol, torch.prod(up - lo, dim=1), rtol=1e-5)
    # children lie in their parent; random points of the parent lie in exactly one child
    par_lo, par_up = lo.repeat_interleave(2**d, 0), up.repeat_interleave(2**d, 0)
    assert bool((cl >= par_lo).all() and (cu <= par_up).all())
    x = lo + (up - lo) * torch.rand(5, 3, generator=g)
    inside = ((x.repeat_interleave(2**d, 0) >= cl) & (x.repeat_interleave(2**d, 0) < cu)).all(1)
    assert inside.reshape(5, 2**d).sum(1).tolist() == [1] * 5


def test_split_scores_follow_sensitivity_and_do_not_starve_wide_dims():
    lo = torch.zeros(2, 2)
    up = torch.tensor([[1.0, 1.0], [0.4, 1e-8]])
    lb = torch.tensor([[-1.0, 5.0], [-1.0, 5.0]])  # row 0: -F (unproven), row 1: level
    ub = torch.tensor([[1.0, 9.0], [1.0, 9.0]])
    yc = torch.tensor([[0.5, -1.0], [0.5, -1.0]])  # V(centre) < rho: the decrease side it is
    lA = torch.zeros(2, 2, 2)
    lA[0, 0] = torch.tensor([0.1, 10.0])  # box 0: -F is sensitive to dim 1
    lA[1, 0] = torch.tensor([0.0, 14.5])  # box 1: dim 1 is already 1e-8 wide
    s = split_scores(lA, lb, ub, yc, lo, up, torch.ones(2), offset=-6.0, tol=0.0)
    assert int(s[0].argmax()) == 1
    assert int(s[1].argmax()) == 0  # the regression: never bisect a degenerate dim forever


def test_presplit_preserves_volume():
    lo = torch.tensor([[0.012, -12.0], [-0.012, 0.012]])
    up = torch.tensor([[12.0, 12.0], [0.012, 12.0]])
    pl, pu = presplit_region(lo, up, 64, torch.tensor([24.0, 24.0]))
    assert 64 <= pl.shape[0] <= 256
    assert math.isclose(
        float(torch.prod(pu - pl, 1).sum()), float(torch.prod(up - lo, 1).sum()), rel_tol=1e-6
    )


def test_queue_is_lifo_and_keeps_boxes():
    def boxes(v, k):
        lo = torch.full((k, 2), float(v))
        return Boxes(lo, lo + 1, torch.zeros(k, 3), torch.ones(k, 3, dtype=torch.float64))

    q = Queue()
    q.push(boxes(0, 5))
    q.push(boxes(1, 3))
    b = q.pop(4)
    assert len(b) == 4 and len(q) == 4
    assert sorted(b.lo[:, 0].tolist()) == [0.0, 1.0, 1.0, 1.0]
    assert math.isclose(q.volume(), 4.0)


def test_float_rule_needs_a_relative_margin():
    lb = torch.tensor([[1e-6, 5.0, -1.0]])  # -F, one margin, V - rho_g
    scale = torch.tensor([[10.0, 6.0, 2.0]], dtype=torch.float64)
    dec, lvl, dec_raw, lvl_raw = margins(lb, scale, offset=0.0, tol=0.0, tau=1e-4)
    assert float(dec_raw) > 0 and float(dec) < 0  # holds as computed, not by the float rule
    dec64, *_ = margins(lb, scale, offset=0.0, tol=0.0, tau=1e-12)
    assert float(dec64) > 0
    assert float(lvl_raw) == -1.0


# --------------------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lqr_graph():
    return ConditionGraph(make_problem(M=1), rho_graph=0.0)


def _tiles_region(state: BaBState) -> float:
    return state.proven_volume() + state.undecided_volume() - state.region_volume


def test_lqr_verifies_and_proven_leaves_are_sound(lqr_graph):
    bab = BranchAndBound(lqr_graph, fast_config())
    res, state = bab.run(12.0, progress=False)
    assert res.status == "verified", res
    assert res.undecided_volume == 0.0
    assert math.isclose(res.proven_volume, res.region_volume, rel_tol=1e-9)
    assert math.isclose(res.region_volume, 4.0 - 0.02**2, rel_tol=1e-6)
    # sampled containment: points of proven leaves satisfy the condition in float64
    leaves = Boxes.cat([b for parts in state.leaves.values() for b in parts])
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(0, len(leaves), (4000,), generator=g)
    lo, up = leaves.lo[idx].double(), leaves.up[idx].double()
    x = lo + (up - lo) * torch.rand(lo.shape, generator=g, dtype=torch.float64)
    hole = x.abs().amax(1) >= 0.01
    rc = recheck_by_simulation(lqr_graph.problem, x[hole], rho=12.0)
    assert not bool(rc.confirmed.any())


def test_float64_recheck_path_and_float64_mode(lqr_graph):
    # a huge float32 margin sends every leaf through the float64 re-bound (without the
    # exact-V bounds, which are float64 and under float64's rule already)
    bab = BranchAndBound(lqr_graph, fast_config(fp32_margin=1.0, quadratic="off"))
    res, _ = bab.run(12.0, progress=False)
    assert res.status == "verified" and res.stats["fp64_domains"] > 0
    bab64 = BranchAndBound(lqr_graph, fast_config(dtype="float64"))
    res64, _ = bab64.run(12.0, progress=False)
    assert res64.status == "verified"


def test_level_above_the_largest_is_falsified_by_the_search(lqr_graph):
    # PGD + float64 sampling give a falsified level; the search alone must find a witness
    # above it (box centres / in-search PGD), and the witness must re-simulate.
    p = lqr_graph.problem
    chk = region_sample_check(p, 1e9, n=20000, seed=0)
    assert chk["violations"] > 0
    rho = 1.05 * chk["first"]["V"]
    bab = BranchAndBound(lqr_graph, fast_config())
    res, state = bab.run(rho, progress=False)
    assert res.status == "falsified"
    cex = res.counterexample
    assert simulate_violation(p, cex["x"], rho) > 0
    assert cex["V"] < rho


def test_weakened_controller_is_falsified_inside_the_search():
    s, K, P = lqr_pendulum()
    p = make_problem(M=1, controller=WeakenedController(K))
    g = ConditionGraph(p, rho_graph=12.0)
    res, _ = BranchAndBound(g, fast_config()).run(12.0, progress=False)
    assert res.status == "falsified"
    x = res.counterexample["x"]
    assert x[0] > 0.5  # in the weakened part
    assert simulate_violation(p, x, 12.0) > 0


def test_timeout_is_unknown_with_undecided_volume(lqr_graph, capsys):
    import time

    bab = BranchAndBound(lqr_graph, fast_config())
    res, state = bab.run(12.0, progress=False, deadline=time.perf_counter() - 1.0)
    assert res.status == "unknown" and res.reason == "timeout"
    assert math.isclose(res.undecided_volume, res.region_volume, rel_tol=1e-6)
    # stop after two iterations: partial progress, nothing lost
    calls = []

    def stop(st):
        calls.append(st.proven_volume())
        if len(calls) == 2:
            raise KeyboardInterrupt

    saved = []
    with pytest.raises(KeyboardInterrupt):
        bab.run(
            12.0,
            progress=False,
            on_iteration=stop,
            checkpoint=lambda st: saved.append(st.state_dict()),
        )
    # Ctrl-C says that the checkpoint is being written (it can take minutes for a large tree)
    assert "interrupted: writing the checkpoint" in capsys.readouterr().err
    restored = BaBState.from_state_dict(saved[-1], "cpu")
    assert abs(_tiles_region(restored)) < 1e-6 * restored.region_volume
    assert restored.proven_volume() >= calls[-1] - 1e-12
    res2, st2 = bab.run(12.0, restored, progress=False)
    assert res2.status == "verified"
    assert math.isclose(st2.proven_volume(), st2.region_volume, rel_tol=1e-9)


def test_slow_checkpoints_are_spaced_by_twenty_times_their_cost(lqr_graph):
    """A checkpoint that takes 20 ms is written at most every 0.4 s (interval 1 ms asked),
    and still at least once; interval 0 keeps writing after every iteration."""
    import time

    def run(interval):
        times = []

        def slow(st):
            time.sleep(0.02)
            times.append(time.perf_counter())

        bab = BranchAndBound(lqr_graph, fast_config(checkpoint_interval=interval, batch_size=16))
        res, st = bab.run(12.0, progress=False, checkpoint=slow)
        return times, st.stats["iterations"]

    times, iters = run(1e-3)
    assert len(times) >= 1 and iters > 2 * len(times)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert all(g >= 0.4 for g in gaps)
    times0, iters0 = run(0.0)
    assert len(times0) >= iters0


def test_one_tree_serves_several_levels(lqr_graph):
    bab = BranchAndBound(lqr_graph, fast_config())
    r1, st = bab.run(6.0, progress=False)
    assert r1.status == "verified"
    d1 = st.stats["domains"]
    r2, st = bab.run(12.0, st, progress=False)  # raise the level: re-open what V >= 6 proved
    assert r2.status == "verified" and st.stats["domains"] > d1
    d2 = st.stats["domains"]
    r3, st = bab.run(9.0, st, progress=False)  # lower it: everything stays proven
    assert r3.status == "verified" and st.stats["domains"] == d2


def _summed_leaf_volume(state: BaBState) -> float:
    return sum(b.volume() for parts in state.leaves.values() for b in parts)


def test_running_leaf_volume_and_chunk_count_follow_the_tree(lqr_graph):
    bab = BranchAndBound(lqr_graph, fast_config())
    r1, st = bab.run(12.0, progress=False)
    assert math.isclose(r1.proven_volume, _summed_leaf_volume(st), rel_tol=1e-12)
    for parts in st.leaves.values():  # binary-counter merging: strictly decreasing sizes
        sizes = [len(b) for b in parts]
        assert all(a > b for a, b in zip(sizes[:-1], sizes[1:], strict=True)), sizes
        assert len(sizes) <= max(1, math.ceil(math.log2(max(sum(sizes), 2)))) + 1
    # a higher level re-opens leaves (reactivate), a checkpoint round trip rebuilds the lists
    bab.run(14.0, st, progress=False)
    assert math.isclose(st.proven_volume(), _summed_leaf_volume(st), rel_tol=1e-12)
    back = BaBState.from_state_dict(st.state_dict(), "cpu")
    assert math.isclose(back.proven_volume(), _summed_leaf_volume(back), rel_tol=1e-12)
    assert math.isclose(back.proven_volume(), st.proven_volume(), rel_tol=1e-12)
    # every leaf is kept: the merged chunks still tile what was proven
    assert back.leaf_count() == st.leaf_count()
    assert math.isclose(st.proven_volume() + st.undecided_volume(), st.region_volume, rel_tol=1e-9)


def test_condition_graph_is_what_onnxruntime_runs(lqr_graph):
    chk = lqr_graph.check
    assert chk["passed"] and chk["engine_max_scaled_err"] < 1e-4
    assert lqr_graph.K == 2 + 2 * 1 * 2
    assert len(lqr_graph.sha256) == 64


def test_multistep_relu_clamp_graph_matches_onnxruntime():
    """M = 3 with the ReLU-written clamp (the flagship's shape): the bound engine must compute
    the same function as onnxruntime, or ConditionGraph refuses to prove it."""
    g = ConditionGraph(make_problem(M=3, clamp="relu"), rho_graph=0.0)
    assert g.check["engine_max_scaled_err"] < 1e-4


# --------------------------------------------------------------------------------------
# continue mode: a map of proven / falsified / undecided volume
# --------------------------------------------------------------------------------------
def _boxes_of(state: BaBState):
    """(proven, falsified, undecided) boxes as float64 ``(lo [R, n], up [R, n])``."""

    def cat(parts):
        parts = [(lo.double(), up.double()) for lo, up in parts if lo.shape[0] > 0]
        if not parts:
            z = torch.zeros(0, 2, dtype=torch.float64)
            return z, z
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

    proven = cat([(b.lo, b.up) for parts in state.leaves.values() for b in parts])
    fals = cat([(b.lo[f], b.up[f]) for b, f in state.set_aside])
    und = cat(
        [(b.lo[~f], b.up[~f]) for b, f in state.set_aside]
        + [(c.lo, c.up) for q in state.queues.values() for c in q.chunks]
    )
    return proven, fals, und


def _inside(x: torch.Tensor, boxes) -> torch.Tensor:
    lo, up = boxes
    if lo.shape[0] == 0:
        return torch.zeros(x.shape[0], dtype=torch.bool)
    return ((x[:, None] >= lo[None]) & (x[:, None] <= up[None])).all(-1).any(-1)


def test_continue_mode_maps_a_planted_violation():
    """The weakened LQR law violates the decrease condition on a known sub-region (x0 > 0.5,
    where it pushes the wrong way; ground truth by float64 simulation of a grid). Continue
    mode must report ``falsified``, cover that sub-region with falsified (or, at most a thin
    rim, undecided) boxes, never prove a box that holds a violating state, and add up."""
    s, K, P = lqr_pendulum()
    p = make_problem(M=1, controller=WeakenedController(K))
    g = ConditionGraph(p, rho_graph=12.0)
    cfg = fast_config(on_counterexample="continue", min_width=1 / 64, max_counterexamples=50)
    res, state = BranchAndBound(g, cfg).run(12.0, progress=False)
    assert res.status == "falsified"
    assert res.counterexamples and len(res.counterexamples) <= 50
    for c in res.counterexamples:  # every reported point re-simulates as a violation
        assert simulate_violation(p, c["x"], 12.0) > 0
    assert res.counterexample is not None and res.counterexample["x"][0] > 0.5
    total = res.proven_volume + res.falsified_volume + res.undecided_volume
    assert math.isclose(total, res.region_volume, rel_tol=1e-9)
    proven, fals, und = _boxes_of(state)
    # ground truth on a fine grid, in float64 by plain simulation
    t = torch.linspace(-0.999, 0.999, 161, dtype=torch.float64)
    x = torch.cartesian_prod(t, t)
    x = x[x.abs().amax(1) >= 0.01]
    bad = recheck_by_simulation(p, x, rho=12.0).confirmed
    assert int(bad.sum()) > 100 and bool((x[bad, 0] > 0.5).all())  # the planted region
    # proven volume never overlaps the violating states
    assert not bool(_inside(x[bad], proven).any())
    # and they lie in falsified boxes, up to a thin rim of undecided ones at the region's edge
    in_f = _inside(x[bad], fals)
    assert bool((in_f | _inside(x[bad], und)).all())
    assert float(in_f.double().mean()) > 0.9
    assert res.falsified_volume > 0.5 * float(bad.double().mean()) * res.region_volume
    # most of the good part is proven
    assert res.proven_volume > 0.6 * res.region_volume


def test_continue_mode_without_violations_is_verified(lqr_graph):
    # boxes near the excluded origin box need widths below the hole's (0.01 of 2)
    cfg = fast_config(on_counterexample="continue", min_width=1e-3)
    res, _ = BranchAndBound(lqr_graph, cfg).run(12.0, progress=False)
    assert res.status == "verified" and res.falsified_volume == 0.0
    assert not res.counterexamples
    assert math.isclose(res.proven_volume, res.region_volume, rel_tol=1e-9)


# --------------------------------------------------------------------------------------
# selective alpha-CROWN (alpha_gap)
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def relu_clamp_graph():
    """M = 3, the clamp written with ReLUs (unstable neurons for alpha-CROWN to tighten)."""
    return ConditionGraph(make_problem(M=3, dom=2.0, clamp="relu"), rho_graph=12.0)


def test_alpha_pass_only_raises_bounds_and_proves_more(relu_clamp_graph):
    """On CROWN-bounded boxes, the alpha pass leaves every row's lb at least where it was
    and proves boxes CROWN did not; its bounds hold at sampled points of each box."""
    g = relu_clamp_graph
    bab = BranchAndBound(g, fast_config(quadratic="off", alpha_gap=1.0))
    gen = torch.Generator().manual_seed(0)
    c = 4.0 * torch.rand(512, 2, generator=gen) - 2.0
    w = 0.05 + 0.3 * torch.rand(512, 1, generator=gen)
    lo, up = (c - w).clamp(-2.0, 2.0), (c + w).clamp(-2.0, 2.0)
    r = g.graph(torch.float32).bound(lo, up, method="crown", need_upper=False)
    boxes = Boxes(
        lo, up, torch.full_like(r.lb, -math.inf), torch.ones(512, g.K, dtype=torch.float64)
    )
    bab._combine(boxes, r.lb, r.ub, None)
    before, _, _ = bab._decide(boxes, torch.float32, 0.0)
    lb0 = boxes.lb.clone()
    state = BaBState(2, g.K, torch.float32, "cpu")
    bab._bound_s = 0.0  # set per step by _step
    idx = (~before).nonzero().reshape(-1)
    bab._alpha_pass(state, boxes, idx, r.ub, torch.float32)
    assert state.stats["alpha_domains"] == len(idx) > 0
    assert bool((boxes.lb >= lb0).all())
    after, _, _ = bab._decide(boxes, torch.float32, 0.0)
    assert bool((after >= before).all()) and int(after.sum()) > int(before.sum())
    # containment: the raised bounds are below the graph's value at points of the boxes
    x = lo[idx, None] + (up - lo)[idx, None] * torch.rand(len(idx), 64, 2, generator=gen)
    with torch.no_grad():
        y = g.graph(torch.float32).forward(x.reshape(-1, 2)).reshape(len(idx), 64, -1)
    assert bool((y >= boxes.lb[idx, None] - 1e-5 * (1 + y.abs())).all())


def test_alpha_gap_search_is_sound_and_finds_a_planted_violation(relu_clamp_graph):
    bab = BranchAndBound(relu_clamp_graph, fast_config(quadratic="off", alpha_gap=1.0))
    res, state = bab.run(12.0, progress=False)
    assert res.status == "verified" and res.stats["alpha_domains"] > 0
    leaves = Boxes.cat([b for parts in state.leaves.values() for b in parts])
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(0, len(leaves), (4000,), generator=g)
    lo, up = leaves.lo[idx].double(), leaves.up[idx].double()
    x = lo + (up - lo) * torch.rand(lo.shape, generator=g, dtype=torch.float64)
    rc = recheck_by_simulation(relu_clamp_graph.problem, x[x.abs().amax(1) >= 0.01], rho=12.0)
    assert not bool(rc.confirmed.any())
    # the weakened law: the alpha pass must not hide its violation
    s, K, P = lqr_pendulum()
    p = make_problem(M=1, controller=WeakenedController(K))
    gw = ConditionGraph(p, rho_graph=12.0)
    res, _ = BranchAndBound(gw, fast_config(quadratic="off", alpha_gap=1.0)).run(
        12.0, progress=False
    )
    assert res.status == "falsified"
    assert simulate_violation(p, res.counterexample["x"], 12.0) > 0


def test_quadratic_pass_takes_a_bound_only_where_it_proves_more(lqr_graph):
    """White box, with a stub for the exact-V bounds: a larger lb whose rounding scale is
    huge is not taken (it proves less under the float rule), and the conditional rows are
    taken only in boxes whose decrease side they prove outright (elsewhere they would steer
    the split by bounds that hold only inside the level set)."""
    from lyapverify.bounds.quadratic import QuadraticBounds

    bab = BranchAndBound(lqr_graph, fast_config())
    K, n = lqr_graph.K, lqr_graph.n
    B = 3
    lo, up = -torch.ones(B, n), torch.ones(B, n)
    lb = torch.full((B, K), -1.0)
    lb[:, 0] = 0.1  # -F: proven by CROWN under float32's rule (0.1 - 1e-3 * 1 > 0)
    boxes = Boxes(lo, up, lb.clone(), torch.ones(B, K))
    f64 = torch.float64
    stub = QuadraticBounds(
        neg_F_lb=torch.tensor([0.5, 0.5, 0.5], dtype=f64),
        V_lb=torch.zeros(B, dtype=f64),
        scale=torch.tensor([1e13, 1.0, 1.0], dtype=f64),  # box 0: 0.5 - 1e-12 * 1e13 < 0
        cond_lb=torch.tensor(
            [[-0.2] * (K - 1), [0.5] * (K - 1), [0.5] + [-0.2] * (K - 2)], dtype=f64
        ),
        cond_scale=torch.ones(B, K - 1, dtype=f64),
    )

    class Stub:
        def bound(self, lo, up, rho=None, lines=None, lambdas=None):
            return stub

    bab.quad = Stub()
    bab._bound_s = 0.0  # (set per step by _step)
    state = BaBState.initial(lqr_graph, bab.config)
    bab._quadratic_pass(state, boxes, torch.arange(B), torch.float32, rho=1.0, offset=0.0)
    # row 0: box 0 keeps CROWN's 0.1 (the larger 0.5 carries a 1e13 scale); 1 and 2 take 0.5
    assert float(boxes.lb[0, 0]) == pytest.approx(0.1)
    assert float(boxes.lb[1, 0]) == 0.5 and float(boxes.lb[2, 0]) == 0.5
    # conditional rows: taken in box 1 (they prove every decrease-side row there), not in
    # boxes 0 and 2, whose margin rows keep the bounds they had
    assert bool((boxes.lb[1, 1 : K - 1] == 0.5).all())
    assert bool((boxes.lb[[0, 2], 1 : K - 1] == -1.0).all())
    assert state.stats.get("conditional_rho") == 1.0


def test_float32_states_lines_take_the_float32_rule_and_near_boxes_get_float64(lqr_graph):
    """White box: with the states' lines from a float32 CROWN pass, the exact-V bounds are
    judged by the float32 rule; a box they prove only before that margin is bounded again
    from the float64 states graph (and proven by it), a box they do not prove is not, and a
    box whose -F at the centre is already below the rule's margin (around x*, inside the
    level set) goes to the float64 states graph without the float32 pass."""
    from lyapverify.bounds.quadratic import QuadraticBounds

    bab = BranchAndBound(lqr_graph, fast_config(quadratic="bounds", quadratic_lines="graph"))
    K, n = lqr_graph.K, lqr_graph.n
    B = 4
    # boxes 0-2 away from x* (their centres lie outside {V <= rho}), box 3 around x*
    lo = torch.tensor([0.20, 0.21, 0.22, -0.01])[:, None].expand(B, n).clone()
    up = lo + 0.02
    lb = torch.full((B, K), -1.0)
    lb[:, 1 : K - 1] = 0.5  # the margin rows hold (float32 rule): -F decides
    boxes = Boxes(lo, up, lb.clone(), torch.ones(B, K))
    f64 = torch.float64
    # box 0: 5e-4 > 0 but < 1e-3 * scale (near); box 1: 0.5 (proven); box 2: -0.1 (open);
    # box 3: 5e-4 (proven in float64)
    negF = {0.20: 5e-4, 0.21: 0.5, 0.22: -0.1, -0.01: 5e-4}
    calls = []

    class Stub:
        def lines_from_margins(self, A, bias, magnitude):
            assert A.shape[1:] == (K - 2, n) and bias.shape[1:] == (K - 2,)
            return "float32 lines"

        def V_upper(self, lo, up):
            return torch.zeros(len(lo), dtype=f64)

        def bound(self, lo, up, rho=None, lines=None, lambdas=None):
            calls.append((len(lo), lines))
            vals = [negF[round(float(v), 2)] for v in lo[:, 0]]
            return QuadraticBounds(
                neg_F_lb=torch.tensor(vals, dtype=f64),
                V_lb=torch.zeros(len(lo), dtype=f64),
                scale=torch.ones(len(lo), dtype=f64),
            )

    class Main:  # the condition graph's float32 CROWN result on the boxes
        lA = torch.zeros(B, K, n)
        lbias = torch.zeros(B, K)
        magnitude = torch.ones(B)

    bab.quad = Stub()
    bab._bound_s = 0.0
    state = BaBState.initial(lqr_graph, bab.config)
    rho = 1e-3  # x* (box 3's centre) lies in the level set, the others' centres do not
    bab._quadratic_pass(state, boxes, torch.arange(B), torch.float32, rho, 0.0 - rho, Main())
    # box 3 at once, boxes 0-2 with the lines, box 0 again without them
    assert calls == [(1, None), (3, "float32 lines"), (1, None)]
    assert state.stats["quadratic_float64"] == 2
    proven, _, _ = bab._decide(boxes, torch.float32, 0.0 - rho)
    assert proven.tolist() == [True, True, False, True]
    # boxes 0 and 3 hold 5e-4 under float64's rule (stored scale 1e-12 / 1e-3 of S)
    assert float(boxes.scale[0, 0]) == pytest.approx(1e-9)
    assert float(boxes.scale[3, 0]) == pytest.approx(1e-9)
    assert float(boxes.scale[1, 0]) == 1.0  # box 1: the float32 rule (scale S)


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (", alpha_gap: -0.1", "verifier.alpha_gap"),
        (", alpha_iterations: 0", "verifier.alpha_iterations"),
    ],
)
def test_bad_alpha_setting_is_one_line_exit_2(tmp_path, capsys, extra, field):
    from batch_specs import verify_spec

    from lyapverify.cli import main

    spec = verify_spec(tmp_path, "bad", 5.0, extra_verifier=extra)
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and "bad.yaml" in err[0]


def test_leaf_bookkeeping_benchmark_runs_and_refuses_bad_counts(capsys):
    import importlib.util

    from conftest import REPO

    path = REPO / "tools" / "bench_bab_leaves.py"
    spec = importlib.util.spec_from_file_location("bench_bab_leaves", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--leaves", "3000", "--per-iteration", "50", "--iterations", "70"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("6500 leaves") and "baseline / shipped" in out  # 3000 + 70 * 50
    with pytest.raises(SystemExit) as e:
        mod.main(["--iterations", "0"])
    assert e.value.code == 2
    assert "--iterations: expected a positive integer" in capsys.readouterr().err
