"""PGD falsifier: planted violations are found and re-simulate; known-good problems stay clean."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
import torch
from torch import nn

from lyapverify import find_counterexamples as exported_find
from lyapverify import nets
from lyapverify.attack import (
    attack_boxes,
    falsified_level,
    find_counterexamples,
    project_out_of_hole,
    recheck_by_simulation,
    sample_region,
)
from lyapverify.lqr import dlqr
from lyapverify.problem import VerificationProblem
from lyapverify.systems import get_system

SIGMA3 = (0.3, 1.5, 1.2)


def _lqr_pendulum():
    """Pendulum, discrete LQR (Q = I, R = 1) on the linearisation, saturated at 6; V = x^T P_lqr x."""
    s = get_system("pendulum")
    A = np.array([[1.0, 0.05], [0.05 * 9.81 / 0.5, 1 - 0.05 * 0.1 / 0.0375]])
    B = np.array([[0.0], [0.05 / 0.0375]])
    K, P, _ = dlqr(A, B, np.eye(2), np.eye(1), method="scipy")
    ctrl = nets.LinearController(K, s.u_eq, s.x_eq, s.u_lower, s.u_upper)
    V = nets.QuadraticLyapunov.from_matrix(P, s.x_eq)
    return s, ctrl, V


def _problem(ctrl=None, rho=None, M=3, sigma=SIGMA3):
    s, c, V = _lqr_pendulum()
    return VerificationProblem(
        s,
        ctrl or c,
        V,
        M,
        sigma,
        0.001,
        s.domain_lower.clone(),
        s.domain_upper.clone(),
        origin_box=0.012,
        tolerance=0.0,
        rho=rho,
    )


def _grid_rho(problem, G=300):
    """Smallest V over grid points where the decrease side fails (>= the largest rho that holds)."""
    p = problem.to(dtype=torch.float64)
    g = torch.linspace(-12, 12, G, dtype=torch.float64)
    X, Y = torch.meshgrid(g, g, indexing="xy")
    pts = torch.stack([X.reshape(-1), Y.reshape(-1)], 1)
    with torch.no_grad():
        y = p.condition_module(math.inf)(pts)
    fail = (-y[:, :-1]).max(dim=1).values > 0
    return float(p.lyapunov(pts).detach()[fail, 0].min())


@pytest.fixture(scope="module")
def grid_rho():
    return _grid_rho(_problem())


def test_rho_just_above_the_largest_that_holds_is_falsified(grid_rho):
    p = _problem(rho=1.02 * grid_rho)
    ce = find_counterexamples(p, seed=0)
    assert len(ce) > 0 and bool((ce.violation > 0).all())
    assert bool((ce.violation[:-1] >= ce.violation[1:]).all())  # worst first
    rc = recheck_by_simulation(p, ce.x[:64])
    assert bool(rc.confirmed.any())
    first = rc.first()
    assert first["V"] < p.rho and first["reason"]
    # every candidate lies in X minus the origin box
    assert bool((ce.x.abs().max(dim=1).values >= 0.012 - 1e-7).all())
    assert bool((ce.x >= p.lower).all() and (ce.x <= p.upper).all())


def test_well_below_the_largest_rho_is_clean(grid_rho):
    p = _problem(rho=0.8 * grid_rho)
    ce = find_counterexamples(p, n_starts=4096, steps=60, seed=1)
    assert len(ce) == 0 and ce.best_violation <= 0


class Weakened(nn.Module):
    """The base controller with its action flipped on the box |x - c|_inf < r."""

    def __init__(self, base, c, r):
        super().__init__()
        self.base, self.r = base, r
        self.register_buffer("c", torch.as_tensor(c, dtype=torch.float32))

    def forward(self, x):
        u = self.base(x)
        inside = ((x - self.c.to(x)).abs().max(dim=1, keepdim=True).values < self.r).to(x.dtype)
        return u * (1 - 2 * inside)


def test_weakened_controller_is_falsified_in_its_region(grid_rho):
    s, c, V = _lqr_pendulum()
    weak = Weakened(c, [1.0, 1.0], 0.3)
    p = _problem(ctrl=weak, rho=0.8 * grid_rho)
    ce = find_counterexamples(p, seed=2)
    assert len(ce) > 0
    rc = recheck_by_simulation(p, ce.x)
    assert bool(rc.confirmed.all())
    assert float((ce.x[0] - torch.tensor([1.0, 1.0])).abs().max()) < 0.3 + 0.05 * 1.2
    # the unweakened controller is clean at this level
    assert len(find_counterexamples(_problem(rho=0.8 * grid_rho), seed=2)) == 0


def test_known_good_linear_case_has_no_counterexample():
    s = get_system(
        "linear",
        {
            "A": [[0.9, 0.2], [0.0, 0.8]],
            "B": [[0.0], [1.0]],
            "domain_lower": [-1, -1],
            "domain_upper": [1, 1],
        },
    )
    c = nets.LinearController(
        [[0.0, 0.3]], s.u_eq, s.x_eq, [-1.0], [1.0]
    )  # A_cl = [[.9,.2],[0,.5]]
    Acl = np.array([[0.9, 0.2], [0.0, 0.5]])
    P = sla.solve_discrete_lyapunov(Acl.T, np.eye(2))
    V = nets.QuadraticLyapunov.from_matrix(P, s.x_eq)
    rho = 0.99 / float(np.linalg.inv(P).diagonal().max())  # ellipse inside the box
    p = VerificationProblem(
        s, c, V, 2, (0.4, 1.6), 0.001, s.domain_lower, s.domain_upper, origin_box=0.01, rho=rho
    )
    ce = find_counterexamples(p, n_starts=2048, steps=50, restarts=2, seed=3)
    assert len(ce) == 0 and ce.best_violation <= 0
    ce_adam = find_counterexamples(p, n_starts=1024, steps=50, method="adam", seed=3)
    assert len(ce_adam) == 0
    # but at a level whose set leaves the box, a counterexample exists and re-simulates
    p_bad = VerificationProblem(
        s,
        c,
        V,
        2,
        (0.4, 1.6),
        0.001,
        s.domain_lower,
        s.domain_upper,
        origin_box=0.01,
        rho=50.0 * rho,
    )
    ce_bad = find_counterexamples(p_bad, n_starts=1024, steps=30, seed=3)
    assert len(ce_bad) > 0 and bool(recheck_by_simulation(p_bad, ce_bad.x[:8]).confirmed.all())


def test_attack_boxes_per_box(grid_rho):
    p = _problem(rho=1.5 * grid_rho)
    cond = p.condition_module()
    edges = torch.linspace(-12, 12, 5)
    lows = torch.stack(torch.meshgrid(edges[:-1], edges[:-1], indexing="ij"), -1).reshape(-1, 2)
    ups = lows + 6.0
    lows = torch.cat([lows, torch.tensor([[0.5, 0.5]])])
    ups = torch.cat([ups, torch.tensor([[1.0, 1.0]])])
    x, v = attack_boxes(cond, lows, ups, steps=10, restarts=3, seed=0)
    assert x.shape == (17, 2) and v.shape == (17,)
    assert bool((x >= lows - 1e-6).all() and (x <= ups + 1e-6).all())
    assert bool((v > 0).any())
    assert float(v[-1]) <= 0  # a small box near the origin is fine
    found = v > 0
    assert bool(recheck_by_simulation(p, x[found]).confirmed.all())


def test_falsified_level_brackets_the_grid_level(grid_rho):
    ls = falsified_level(_problem(), n_starts=2048, steps=60, rtol=0.01)
    assert ls.falsified is not None and ls.clean is not None
    assert ls.clean < ls.falsified
    # the grid's level is a violation too, so PGD's falsified level cannot be far above it
    assert ls.falsified <= grid_rho * 1.02
    assert ls.clean >= 0.9 * grid_rho
    assert ls.witness["V"] == pytest.approx(ls.falsified)


def test_sampling_and_projection_respect_the_hole():
    g = torch.Generator().manual_seed(0)
    lo, up = torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])
    x = sample_region(5000, lo, up, 0.5, torch.zeros(2), g)
    assert x.shape == (5000, 2) and bool((x.abs().max(dim=1).values >= 0.5).all())
    y = project_out_of_hole(torch.tensor([[0.1, -0.3], [0.9, 0.0]]), torch.zeros(2), 0.5)
    assert torch.allclose(y, torch.tensor([[0.1, -0.5], [0.9, 0.0]]))


def test_recheck_rejects_points_in_the_hole_or_outside(grid_rho):
    p = _problem(rho=10 * grid_rho)
    rc = recheck_by_simulation(p, torch.tensor([[0.001, 0.001], [13.0, 0.0]]))
    assert not bool(rc.confirmed.any())


def test_library_entry_point_and_bare_condition(grid_rho):
    p = _problem(rho=1.02 * grid_rho)
    cond = p.condition_module()
    ce = exported_find(cond, n_starts=1024, steps=40, seed=0, origin_box=0.012, rho=0.5 * grid_rho)
    assert float(cond.rho) == pytest.approx(1.02 * grid_rho)  # the caller's level is untouched
    assert len(ce) == 0
    assert len(exported_find(cond, n_starts=2048, steps=50, seed=0, origin_box=0.012)) > 0


def _external_pendulum_problem(external_dir, M, sigma, rho):
    import json

    from lyapverify.systems.onnx_plant import OnnxPlant

    d = external_dir / "pendulum_state_feedback"
    case = json.loads((d / "case.json").read_text())
    plant = OnnxPlant(d / "dynamics.onnx", u_lower=case["u_lower"], u_upper=case["u_upper"])
    c = nets.OnnxController(d / "controller.onnx", 2, 1)
    V = nets.OnnxLyapunov(d / "lyapunov.onnx", 2)
    lo, up = torch.tensor(case["box_lower"]), torch.tensor(case["box_upper"])
    return VerificationProblem(
        plant,
        c,
        V,
        M,
        sigma,
        case["kappa"],
        lo,
        up,
        origin_box=case["origin_hole_half_width"],
        tolerance=1e-6,
        rho=rho,
    )


def test_external_pendulum_M3_clean_at_700_falsified_above_710(external_dir):
    """case.json: alpha-beta-CROWN proves M=3 at rho 700; sampled violations appear at V ~ 708-710."""
    p = _external_pendulum_problem(external_dir, 3, SIGMA3, 700.0)
    ce = find_counterexamples(p, n_starts=4096, steps=50, seed=0)
    assert len(ce) == 0 or not bool(recheck_by_simulation(p, ce.x).confirmed.any())
    p_hi = p.with_rho(720.0)
    ce_hi = find_counterexamples(p_hi, n_starts=4096, steps=50, seed=0)
    assert len(ce_hi) > 0
    rc = recheck_by_simulation(p_hi, ce_hi.x[:32])
    assert bool(rc.confirmed.any())
    assert "leaves the domain" in rc.first()["reason"]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_pgd_and_recheck_on_cuda(grid_rho):
    p = _problem(rho=1.02 * grid_rho).to("cuda")
    ce = find_counterexamples(p, seed=0)
    assert ce.x.device.type == "cuda" and len(ce) > 0
    assert bool(recheck_by_simulation(p, ce.x[:16]).confirmed.any())
    x, v = attack_boxes(
        p.condition_module(), p.lower[None].repeat(2, 1), p.upper[None].repeat(2, 1), seed=0
    )
    assert v.device.type == "cuda"


def _face_sliver_problem():
    """Three double integrators (p+ = p + dt v, v+ = v + dt u) under LQR, V = x^T P x: the
    decrease holds everywhere, and the first violation is a sliver on a position face
    (p_j = 1 with a small outward v_j; the half-space level h^2 / a^T P^-1 a lies outside
    X). Returns the problem without rho and the exact sliver level (a QP)."""
    import cvxpy as cp

    dt = 0.05
    A1, B1 = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.0], [dt]])
    perm = [0, 2, 4, 1, 3, 5]  # (p1, p2, p3, v1, v2, v3)
    A = sla.block_diag(A1, A1, A1)[np.ix_(perm, perm)]
    B = sla.block_diag(B1, B1, B1)[perm]
    K, P, _ = dlqr(A, B, np.diag([1, 1, 1, 0.1, 0.1, 0.1]), np.eye(3), method="scipy")
    lo, up = [-1.0] * 3 + [-10.0] * 3, [1.0] * 3 + [10.0] * 3
    s = get_system(
        "linear", {"A": A.tolist(), "B": B.tolist(), "domain_lower": lo, "domain_upper": up}
    )
    ctrl = nets.LinearController(K, s.u_eq, s.x_eq, s.u_lower, s.u_upper)
    V = nets.QuadraticLyapunov.from_matrix(P, s.x_eq)
    x = cp.Variable(6)
    face = cp.Problem(
        cp.Minimize(cp.quad_form(x, P)), [x[0] == 1.0, x[3] >= 0, x >= lo, x <= up]
    ).solve()
    a = np.array([1.0, 0, 0, dt, 0, 0])
    assert 1.0 / (a @ np.linalg.solve(P, a)) < 0.9 * face  # the sliver case, not a half-space
    p = VerificationProblem(
        s,
        ctrl,
        V,
        1,
        [1.0],
        0.001,
        s.domain_lower.clone(),
        s.domain_upper.clone(),
        origin_box=0.01,
        tolerance=0.0,
    )
    return p, float(face)


def test_face_starts_find_the_exit_sliver_on_a_face():
    """Just above the sliver level, the starts held on X's faces find confirmed position
    exits (uniform starts alone found none here: the exit rows have no pull inside X);
    just below it, nothing is found."""
    p, face = _face_sliver_problem()
    above = p.with_rho(1.02 * face)
    ce = find_counterexamples(above, seed=0)
    assert len(ce) > 0
    first = recheck_by_simulation(above, ce.x[:64]).first()
    assert first is not None and "leaves the domain" in first["reason"]
    assert face <= first["V"] < 1.02 * face
    assert len(find_counterexamples(p.with_rho(0.98 * face), seed=0)) == 0


def test_relative_score_has_the_sign_of_the_violation():
    """``relative_violation`` only rescales: wherever V > 0 it is positive exactly where the
    plain violation is, so searching on it finds the same counterexamples."""
    from lyapverify.attack import relative_violation
    from lyapverify.unroll import violation

    g = torch.Generator().manual_seed(0)
    rho = 0.7
    y = torch.randn(4096, 8, generator=g, dtype=torch.float64) * 0.3
    y[:, -1] = (
        torch.rand(4096, generator=g, dtype=torch.float64) * 1.4 + 1e-3 - rho
    )  # V in (0, 1.4]
    for tol in (0.0, 0.05):
        plain, rel = violation(y, tol), relative_violation(rho)(y, tol)
        assert torch.equal(plain > 0, rel > 0)
        assert torch.equal(plain < 0, rel < 0)


def test_refine_starts_one_per_cell_near_the_best():
    """The refinement keeps the best point of each grid cell, best cells first, and moves
    copies of it by at most 2 % of the half widths."""
    from lyapverify.attack import refine_starts

    lo, up = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0])
    # three points in one cell (the best has score 3), one in another (score 1)
    x = torch.tensor([[0.1, 0.1], [0.2, 0.3], [0.15, 0.2], [-0.9, -1.9]])
    s = torch.tensor([1.5, 3.0, 2.0, 1.0])
    out = refine_starts(x, s, k=2, copies=5, lo=lo, up=up, g=torch.Generator().manual_seed(0))
    assert out.shape == (10, 2)
    centres = torch.stack([x[1], x[3]]).repeat(5, 1)  # best first, one per cell
    assert ((out - centres).abs() <= 0.01 * (up - lo) + 1e-7).all()
    one = refine_starts(x, s, k=1, copies=3, lo=lo, up=up, g=torch.Generator().manual_seed(0))
    assert ((one - x[1]).abs() <= 0.01 * (up - lo) + 1e-7).all()


def test_refine_rejects_bad_shares():
    p = _problem(rho=1.0)
    with pytest.raises(ValueError, match="refine"):
        find_counterexamples(p, refine=-0.5)
    with pytest.raises(ValueError, match="refine_rounds"):
        find_counterexamples(p, refine_rounds=-1)


@pytest.fixture(scope="module")
def quadrotor_M3():
    """A guarded quadrotor M = 3 pair on the dt 0.05 plant (tests/data/quadrotor2d/pocket_M3): its
    condition holds at rho 0.955 and fails in a small pocket (theta ~ +-0.8, z_dot ~ -1.2,
    theta_dot ~ -+2.93) at V ~ 0.964."""
    from pathlib import Path

    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    path = Path(__file__).resolve().parent / "data" / "quadrotor2d" / "pocket_M3" / "verify.yaml"
    return problem_from_spec(load_spec(path).model, base_dir=path.parent)


def test_refined_search_finds_the_quadrotor_pocket(quadrotor_M3):
    """At rho 0.98 the pair fails in a pocket that the search phase alone
    misses (the plain score drifts to the origin box; coarse steps jump over the pocket).
    The refined search finds it, and float64 re-simulation confirms a decrease failure."""
    p = quadrotor_M3.with_rho(0.98)
    ce = find_counterexamples(p, n_starts=16384, steps=100, seed=1)
    assert len(ce) > 0
    first = recheck_by_simulation(p, ce.x[:64]).first()
    assert first is not None and "decrease fails" in first["reason"]
    assert quadrotor_M3.rho < first["V"] < 0.98  # above the proven level, below the probe
    coarse = find_counterexamples(p, n_starts=16384, steps=100, seed=1, refine=0.0)
    assert len(coarse) == 0
