"""Exact-V bounds for a quadratic certificate (lyapverify/bounds/quadratic.py).

Containment against sampling on boxes near, around and away from the equilibrium; the box
maximisation against brute force; and, in the branch-and-bound, the same verdicts with and
without it, a planted violation found with it on, and fewer domains near the origin.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch

from lyapverify import nets
from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph
from lyapverify.bounds.quadratic import concave_box_max, quadratic_box_max
from lyapverify.problem import VerificationProblem
from lyapverify.systems import get_system
from tests.test_bab import WeakenedController, lqr_pendulum, make_problem, simulate_violation


def _random_boxes(center_scale, width_scale, B, n, g, dtype=torch.float64):
    c = (torch.rand(B, n, generator=g, dtype=dtype) * 2 - 1) * center_scale
    w = torch.rand(B, n, generator=g, dtype=dtype) * width_scale
    return c - w / 2, c + w / 2


def _sampled_min(fn, lo, up, k, g):
    """min over k uniform points and the centre of each box: ``[B]``."""
    B, n = lo.shape
    x = lo[:, None] + (up - lo)[:, None] * torch.rand(B, k, n, generator=g, dtype=lo.dtype)
    x = torch.cat([x, 0.5 * (lo + up)[:, None]], dim=1).reshape(-1, n)
    with torch.no_grad():
        return fn(x).reshape(B, k + 1).amin(dim=1)


@pytest.mark.parametrize("definite", [True, False])
def test_box_max_is_sound_and_tight_in_2d(definite):
    g = torch.Generator().manual_seed(0)
    B = 64
    A = torch.randn(B, 2, 2, generator=g, dtype=torch.float64)
    H = -(A @ A.transpose(1, 2)) if definite else 0.5 * (A + A.transpose(1, 2))
    gv = torch.randn(B, 2, generator=g, dtype=torch.float64)
    c = torch.randn(B, generator=g, dtype=torch.float64)
    lo, up = _random_boxes(1.0, 2.0, B, 2, g)
    t = torch.linspace(0, 1, 201, dtype=torch.float64)
    gx, gy = torch.meshgrid(t, t, indexing="ij")
    pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1)  # [P, 2]
    x = lo[:, None] + (up - lo)[:, None] * pts[None]  # [B, P, 2]
    val = torch.einsum("bpi,bij,bpj->bp", x, H, x) + (x * gv[:, None]).sum(-1) + c[:, None]
    brute = val.amax(dim=1)
    fn = concave_box_max if definite else quadratic_box_max
    ub = fn(H, gv, c, lo, up, 300)
    assert bool((ub >= brute - 1e-9).all())
    if definite:  # the tangent plane at the maximiser: tight
        assert float((ub - brute).max()) < 1e-3 * (1 + float(brute.abs().max()))
    ub0 = fn(H, gv, c, lo, up, 0)  # no iterations: still sound
    assert bool((ub0 >= brute - 1e-9).all())


def _quadrotor_problem(seed=0, M=2):
    s = get_system("quadrotor2d")
    torch.manual_seed(seed)
    ctrl = nets.make_controller(s, (8,), "leaky_relu")
    R = torch.eye(6) + 0.3 * torch.randn(6, 6)
    V = nets.QuadraticLyapunov(R, s.x_eq, eps=0.01)
    sigma = {1: (1.0,), 2: (0.4, 1.6)}[M]
    return VerificationProblem(
        s, ctrl, V, M, sigma, 0.001, s.domain_lower.clone(), s.domain_upper.clone()
    )


@pytest.mark.parametrize(
    "which,center,width",
    [
        ("pendulum", 0.02, 0.02),  # around the origin (boxes contain it)
        ("pendulum", 0.5, 0.2),
        ("quadrotor", 0.01, 0.01),
        ("quadrotor", 0.3, 0.2),
    ],
)
def test_quadratic_bounds_contain_sampled_values(which, center, width):
    p = make_problem(M=3) if which == "pendulum" else _quadrotor_problem()
    q = ConditionGraph(p, rho_graph=0.0).quadratic()
    assert q is not None
    g = torch.Generator().manual_seed(3)
    scale = (p.upper - p.lower).double() / 2
    lo, up = _random_boxes(center, width, 96, p.n, g)
    lo, up = lo * scale, up * scale
    b = q.bound(lo, up)
    p64 = p.to(dtype=torch.float64)
    cond = p64.condition_module(0.0)
    negF = _sampled_min(lambda x: cond(x)[:, 0], lo, up, 300, g)
    V = _sampled_min(lambda x: p64.lyapunov(x)[:, 0], lo, up, 300, g)
    slack = 1e-10 * b.scale
    assert bool((negF >= b.neg_F_lb - slack).all()), float((b.neg_F_lb - negF).max())
    assert bool((V >= b.V_lb - slack).all())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_states_lines_from_the_condition_graph_contain_the_sampled_states(dtype):
    """``quadratic_lines: graph``: the linear bounds of ``x_{k+i}`` read off the condition
    graph's margin rows hold at sampled states, and so do the exact-V bounds built on them
    (float32 within the float32 rule's scale); in float64 they are the states graph's."""
    p = _quadrotor_problem(M=2)
    graph = ConditionGraph(p, rho_graph=0.0)
    q, k, n = graph.quadratic(), graph.level_index, p.n
    g = torch.Generator().manual_seed(7)
    scale = (p.upper - p.lower).double() / 2
    lo, up = _random_boxes(0.3, 0.2, 64, n, g)
    lo, up = (lo * scale).to(dtype).double(), (up * scale).to(dtype).double()
    r = graph.graph(dtype).bound(
        lo.to(dtype),
        up.to(dtype),
        method="crown",
        need_upper=False,
        return_A=True,
        return_magnitude=True,
    )
    lines = q.lines_from_margins(r.lA[:, 1:k], r.lbias[:, 1:k], r.magnitude)
    lA, lb, uA, ub, _ = lines
    assert lA.dtype == torch.float64 and lA.shape == (64, p.M, n, n)
    m = 300
    x = lo[:, None] + (up - lo)[:, None] * torch.rand(64, m, n, generator=g, dtype=torch.float64)
    with torch.no_grad():  # the exported graph's own values (its constants are float32's)
        y = graph.graph(torch.float64).forward(x.reshape(-1, n)).reshape(64, m, -1)
    low = y[..., 1:k].reshape(64, m, p.M, 2, n)[:, :, :, 0] + q.lower  # x_{k+i}: [B, m, M, n]
    lin_lo = torch.einsum("bmij,bsj->bsmi", lA, x) + lb[:, None]
    lin_up = torch.einsum("bmij,bsj->bsmi", uA, x) + ub[:, None]
    slack = (1e-4 if dtype == torch.float32 else 1e-9) * (1.0 + r.magnitude.double())
    slack = slack[:, None, None, None]
    assert bool((lin_lo <= low + slack).all()) and bool((low <= lin_up + slack).all())
    b = q.bound(lo, up, lines=lines)
    negF = y[..., 0].amin(dim=1)
    tau = 1e-5 if dtype == torch.float32 else 1e-10
    assert bool((negF >= b.neg_F_lb - tau * b.scale).all())
    if dtype == torch.float64:
        ref = q.bound(lo, up)
        assert torch.allclose(
            b.neg_F_lb, ref.neg_F_lb, rtol=0.0, atol=1e-9 * float(ref.scale.max())
        )


def test_quadratic_bound_proves_near_origin_boxes_crown_does_not():
    """The point of the module: boxes as wide as their distance to x* (LQR pendulum, M = 1)."""
    p = make_problem(M=1)
    graph = ConditionGraph(p, rho_graph=0.0)
    q = graph.quadratic()
    g = torch.Generator().manual_seed(5)
    r = 0.05
    c = torch.rand(512, 2, generator=g, dtype=torch.float64) * 2 - 1
    c = c / c.abs().amax(1, keepdim=True) * 1.5 * r
    lo, up = c - r / 2, c + r / 2
    crown = graph.graph(torch.float64).bound(lo, up, method="crown", need_upper=False).lb[:, 0]
    quad = q.bound(lo, up).neg_F_lb
    assert float((quad > 0).double().mean()) > 0.9
    assert float((crown > 0).double().mean()) < 0.5


def test_bab_with_and_without_quadratic_bounds_agree_and_it_saves_domains():
    p = make_problem(M=2, origin_box=0.002)
    graph = ConditionGraph(p, rho_graph=0.0)
    base = dict(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    on, _ = BranchAndBound(graph, BaBConfig(**base)).run(10.0, progress=False)
    off, _ = BranchAndBound(graph, BaBConfig(quadratic="off", **base)).run(10.0, progress=False)
    assert on.status == off.status == "verified"
    assert on.stats["quadratic_domains"] > 0 and "quadratic_domains" not in off.stats
    assert on.stats["domains"] < off.stats["domains"]
    assert math.isclose(on.proven_volume, on.region_volume, rel_tol=1e-9)


def test_states_lines_from_the_graph_prove_what_the_states_graph_proves():
    """``quadratic_lines: graph`` verifies what ``states`` verifies, with about as many
    domains, and runs the float64 states graph on only part of the exact-V boxes."""
    p = make_problem(M=2, origin_box=0.002)
    graph = ConditionGraph(p, rho_graph=0.0)
    base = dict(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    new, _ = BranchAndBound(graph, BaBConfig(quadratic_lines="graph", **base)).run(
        10.0, progress=False
    )
    old, _ = BranchAndBound(graph, BaBConfig(quadratic_lines="states", **base)).run(
        10.0, progress=False
    )
    assert new.status == old.status == "verified"
    assert math.isclose(new.proven_volume, new.region_volume, rel_tol=1e-9)
    assert abs(new.stats["domains"] - old.stats["domains"]) <= 0.05 * old.stats["domains"]
    assert old.stats["quadratic_float64"] == old.stats["quadratic_domains"]
    assert new.stats.get("quadratic_float64", 0) < new.stats["quadratic_domains"]


def test_auto_states_lines_are_the_graphs_for_a_neural_controller_only():
    from lyapverify.bab import quadratic_lines

    lin = make_problem(M=1).controller
    mlp = _quadrotor_problem().controller
    assert isinstance(lin, nets.LinearController)
    assert quadratic_lines("auto", lin) == "float64"
    assert quadratic_lines("auto", mlp) == "graph"
    assert quadratic_lines("states", mlp) == "states"
    graph = ConditionGraph(_quadrotor_problem(), rho_graph=0.0)
    assert BranchAndBound(graph, BaBConfig()).lines == "graph"


@pytest.mark.parametrize("lines", ["graph", "float64", "states"])
def test_planted_violation_is_found_with_quadratic_bounds(lines):
    s, K, P = lqr_pendulum()
    p = make_problem(M=2, controller=WeakenedController(K))
    graph = ConditionGraph(p, rho_graph=12.0)
    assert graph.quadratic() is not None
    base = dict(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    cfg = BaBConfig(quadratic_lines=lines, **base)
    res, _ = BranchAndBound(graph, cfg).run(12.0, progress=False)
    assert res.status == "falsified"
    assert res.stats.get("quadratic_domains", 0) > 0
    assert simulate_violation(p, res.counterexample["x"], 12.0) > 0


def test_neural_certificate_has_no_quadratic_bound():
    s = get_system("pendulum")
    V = nets.appendix_f_lyapunov(s)
    ctrl = nets.appendix_f_controller(s)
    p = VerificationProblem(
        s, ctrl, V, 1, (1.0,), 0.001, s.domain_lower.clone(), s.domain_upper.clone()
    )
    assert ConditionGraph(p, rho_graph=0.0).quadratic() is None


def test_bad_quadratic_setting_is_one_line_exit_2(tmp_path, capsys):
    from batch_specs import verify_spec

    from lyapverify.cli import main

    spec = verify_spec(tmp_path, "bad", 5.0, extra_verifier=", quadratic: maybe")
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "verifier.quadratic" in err[0] and "bad.yaml" in err[0]
    off = verify_spec(tmp_path, "off", 5.0, extra_verifier=", quadratic: off")  # YAML's False
    assert main(["run", str(off), "--no-progress"]) == 0
    lines = verify_spec(tmp_path, "lines", 5.0, extra_verifier=", quadratic_lines: both")
    assert main(["run", str(lines), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "verifier.quadratic_lines" in err[0] and "lines.yaml" in err[0]


@pytest.mark.parametrize(
    "which,center,width",
    [("pendulum", 0.5, 0.3), ("quadrotor", 0.3, 0.2), ("quadrotor", 0.6, 0.4)],
)
def test_conditional_rows_bound_the_rows_inside_the_level_set(which, center, width):
    """Step 5 (S-procedure): each decrease / margin row >= its conditional bound at every
    sampled state of the box with V <= rho, on boxes that straddle the level set."""
    p = make_problem(M=3) if which == "pendulum" else _quadrotor_problem()
    q = ConditionGraph(p, rho_graph=0.0).quadratic()
    g = torch.Generator().manual_seed(11)
    scale = (p.upper - p.lower).double() / 2
    lo, up = _random_boxes(center, width, 96, p.n, g)
    lo, up = lo * scale, up * scale
    p64 = p.to(dtype=torch.float64)
    with torch.no_grad():
        Vc = p64.lyapunov(0.5 * (lo + up))[:, 0]
    rho = float(Vc.median())
    b = q.bound(lo, up, rho=rho)
    assert b.cond_lb is not None and b.cond_lb.shape == (96, 1 + 2 * p.M * p.n)
    # lambda = 0 is the plain bound: never below it on -F
    assert bool((b.cond_lb[:, 0] >= b.neg_F_lb - 1e-12).all())
    cond = p64.condition_module(0.0)
    k = 400
    x = lo[:, None] + (up - lo)[:, None] * torch.rand(96, k, p.n, generator=g, dtype=torch.float64)
    with torch.no_grad():
        y = cond(x.reshape(-1, p.n)).reshape(96, k, -1)
    inside = y[..., -1] <= rho  # V(x) - 0 <= rho
    rows = y[..., :-1]
    slack = 1e-9 * b.cond_scale[:, None, :]
    ok = (rows >= b.cond_lb[:, None, :] - slack) | ~inside[..., None]
    assert bool(ok.all())
    assert int(inside.sum()) > 1000  # the check is not vacuous
    # at the multipliers the search found (a float32 pass's retry): the same bounds, no search
    again = q.bound(lo, up, rho=rho, lambdas=b.cond_lambda)
    assert bool((again.cond_lambda <= b.cond_lambda).all())  # 0 where no gain
    held = b.cond_lb >= 0
    assert bool((again.cond_lb[held] >= 0).all())
    assert bool((again.cond_lb >= b.cond_lb - 1e-6 * b.cond_scale).all())
    ok = (rows >= again.cond_lb[:, None, :] - slack) | ~inside[..., None]
    assert bool(ok.all())
    # and where the plain bound on -F fails, it is stronger somewhere (the point of step 5)
    fails = b.neg_F_lb < 0
    if which == "quadrotor":
        assert bool(fails.any())
        assert bool((b.cond_lb[fails, 0] > b.neg_F_lb[fails] + 1e-9).any())


def test_conditional_rows_are_dropped_when_the_level_rises():
    """A tree proven at a low level with conditional rows must not prove a higher one: the
    weakened pendulum controller is verified at rho = 1 and falsified at 12 on the same tree."""
    s, K, P = lqr_pendulum()
    p = make_problem(M=2, controller=WeakenedController(K))
    graph = ConditionGraph(p, rho_graph=12.0)
    base = dict(attack_interval=0, presplit=64, min_frontier=256)
    bab = BranchAndBound(graph, BaBConfig(**base))
    low, state = bab.run(1.0, progress=False)
    assert low.status == "verified"
    assert state.stats.get("conditional_rho") == 1.0
    # white box: at a higher level no decrease-row lb of the old tree survives
    probe = copy.deepcopy(state)
    probe.reactivate(12.0, graph.rho_graph, 0.0, BaBConfig(**base))
    assert "conditional_rho" not in probe.stats
    for d in probe.queues:
        for b in probe.leaves[d] + probe.queues[d].chunks:
            assert bool(torch.isinf(b.lb[:, :-1]).all())
    bab2 = BranchAndBound(graph, BaBConfig(**dict(base, attack_interval=4, attack_boxes=32)))
    high, state = bab2.run(12.0, state=state, progress=False)
    assert high.status == "falsified"
    assert simulate_violation(p, high.counterexample["x"], 12.0) > 0


def test_conditional_rows_agree_with_plain_exact_v_and_save_domains():
    p = make_problem(M=2, origin_box=0.002)
    graph = ConditionGraph(p, rho_graph=0.0)
    base = dict(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    on, _ = BranchAndBound(graph, BaBConfig(**base)).run(10.0, progress=False)
    plain, _ = BranchAndBound(graph, BaBConfig(quadratic="bounds", **base)).run(
        10.0, progress=False
    )
    assert on.status == plain.status == "verified"
    assert on.stats["domains"] <= plain.stats["domains"]


def test_conditional_margin_rows_reach_the_constrained_minimum():
    """For a linear closed loop CROWN's margin rows are exact, so with the best multiplier the
    conditional bound of a margin row is its minimum over ``box ∩ {V <= rho}`` (solved here by
    cvxpy): sound (never above it) and within the multiplier search's resolution. The earlier
    search (the four multiples 0.5 .. 4 of lambda_0) stops short on boxes where V's interval
    bound is loose. Checked on each box's worst margin row, which is always searched."""
    cp = pytest.importorskip("cvxpy")
    from lyapverify.systems.linear import LinearSystem

    n = 3
    g = torch.Generator().manual_seed(5)
    A = 2.5 * torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    s = LinearSystem(
        {"A": A.tolist(), "B": [[0.0]] * n, "domain_lower": [-1.0] * n, "domain_upper": [1.0] * n}
    )
    ctrl = nets.LinearController(torch.zeros(1, n), [0.0], torch.zeros(n), [-1.0], [1.0])
    rot = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    R = torch.diag(torch.tensor([1.0, 4.0, 12.0], dtype=torch.float64)) @ rot
    V = nets.QuadraticLyapunov(R.float(), torch.zeros(n), eps=0.01)
    p = VerificationProblem(s, ctrl, V, 1, (1.0,), 0.001, -torch.ones(n), torch.ones(n))
    q = ConditionGraph(p, rho_graph=0.0).quadratic()
    rho, B = 2.0, 48
    # boxes around points on the level set's surface, so that they straddle it
    d = torch.randn(B, n, generator=g, dtype=torch.float64)
    d = d / torch.sqrt(((d @ q.Q) * d).sum(1, keepdim=True)) * math.sqrt(rho)
    w = 0.05 + 0.3 * torch.rand(B, n, generator=g, dtype=torch.float64)
    lo, up = (d - w).clamp(-1, 1), (d + w).clamp(-1, 1)

    def cond_rows(grid, refine):
        qq = copy.copy(q)
        qq.lambda_grid, qq.lambda_refine = grid, refine
        # every row refined: the rows checked here stay below 0 (the give-up only decides
        # which of those are worth refining in a proof, where only proven rows are used)
        qq.refine_give_up = None
        return qq.bound(lo, up, rho=rho).cond_lb[:, 1:]

    plain = cond_rows((), ())  # no multiplier: the plain linear bound
    new = cond_rows(q.lambda_grid, q.lambda_refine)
    old = cond_rows((-1.0, 0.0, 1.0, 2.0), ())
    assert bool((new >= plain).all()) and bool((old >= plain).all())
    Acl, Q = A.numpy(), q.Q.cpu().numpy()
    x = cp.Variable(n)
    gain_new, gain_old = [], []
    for b in range(B):
        k = int(plain[b].argmin())
        side, j = divmod(k, n)
        row = Acl[j] @ x + 1.0 if side == 0 else 1.0 - Acl[j] @ x
        cons = [x >= lo[b].numpy(), x <= up[b].numpy(), cp.quad_form(x, Q) <= rho]
        exact = cp.Problem(cp.Minimize(row), cons).solve()
        assert float(new[b, k]) <= exact + 1e-6 and float(old[b, k]) <= exact + 1e-6  # sound
        room = exact - float(plain[b, k])
        if exact < 0 and room > 1e-4:  # (the search stops once a row is proven)
            # share of the possible gain over the plain bound that the search recovers
            gain_new.append((float(new[b, k]) - float(plain[b, k])) / room)
            gain_old.append((float(old[b, k]) - float(plain[b, k])) / room)
    assert len(gain_new) >= 5
    gain_new, gain_old = torch.tensor(gain_new), torch.tensor(gain_old)
    assert float(gain_new.min()) > 0.9 and float(gain_new.median()) > 0.99
    assert float(gain_old.median()) < 0.7


@pytest.mark.parametrize("baseline", ["states", "search-full"])
def test_exact_v_benchmark_compares_the_lines_and_the_search_in_one_run(tmp_path, baseline):
    """``tools/bench_quadratic.py --baseline states | search-full`` runs both settings on a
    shipped spec and reports the same verdict with its domain and time ratios."""
    import importlib.util
    import json

    from conftest import REPO

    path = REPO / "tools" / "bench_quadratic.py"
    spec = importlib.util.spec_from_file_location("bench_quadratic", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "rows.json"
    argv = ["--specs", "path_tracking_M1", "--baseline", baseline, "--json", str(out)]
    assert mod.main(argv) == 0
    (row,) = json.loads(out.read_text())
    assert row["auto"]["status"] == row[baseline]["status"] == "verified"
    assert row["domain_ratio"] > 0 and row["time_ratio"] > 0
    if baseline == "states":
        assert row["states"]["quadratic_float64"] == row["states"]["quadratic_domains"]
        assert 0 < row["auto"]["quadratic_float64"] < row["auto"]["quadratic_domains"]


def test_states_lines_step_benchmark_runs_both_settings_on_the_same_boxes(tmp_path, capsys):
    import importlib.util

    from conftest import REPO

    path = REPO / "tools" / "bench_states_lines.py"
    spec = importlib.util.spec_from_file_location("bench_states_lines", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sp = REPO / "specs" / "quadrotor2d_lqr_M1.yaml"
    argv = [str(sp), "--grow", "1", "--boxes", "64", "--repeat", "1"]
    assert mod.main(argv) == 0
    out = capsys.readouterr().out
    lines = [ln.split() for ln in out.splitlines() if ln.startswith("  ")]
    assert [ln[0] for ln in lines[:2]] == ["graph", "states"]
    assert lines[0][2] == lines[1][2]  # the same boxes proven
    with pytest.raises(SystemExit) as e:
        mod.main([str(sp), "--boxes", "0"])
    assert e.value.code == 2
    assert "--boxes and --repeat must be positive" in capsys.readouterr().err
