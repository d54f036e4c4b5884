"""The lqr task (paper §3-4): discounted ARE, gamma*, Theorem 3.2, Theorem 4.4 as printed
(and why it is unsound), the sound multi-step certificate, the value-function bound."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import brentq

from lyapverify import lqr
from lyapverify.lqr import (
    PUBLISHED_FIG2_VALUES,
    ClosedLoopGrid,
    LMIBank,
    LQRSystemData,
    ValueFunctionMethod,
    check_certificate,
    closed_loop,
    decrease_margin,
    dlqr,
    gamma_grid,
    gamma_star,
    published_fig2_sigmas,
    scan_threshold,
    search_sigma,
)
from lyapverify.lqr import task as lqr_task
from lyapverify.spec import validate_spec
from lyapverify.tasks import RunContext

REPO = Path(__file__).resolve().parents[1]
PHI = (2 + math.sqrt(5)) / (3 + math.sqrt(5))  # 0.809017: Theorem 3.2 on Example 3.3


def scalar() -> LQRSystemData:
    return LQRSystemData.from_arrays([[2.0]], [[1.0]], [[1.0]], [[1.0]])


def oscillator() -> LQRSystemData:
    return LQRSystemData.from_arrays(
        [[0.84, 0.86], [-0.86, 0.84]], [[0.0], [1.0]], np.eye(2), [[1.0]]
    )


def random_system(seed: int, n: int = 3) -> dict:
    """The property tests' random system: ``A`` scaled normal, ``Q = C'C``, ``R = r I``."""
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 3))
    A = rng.normal(size=(n, n)) * rng.uniform(0.5, 1.6)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(n, n))
    R = np.eye(m) * rng.uniform(0.3, 2.0)
    return {"A": A.tolist(), "B": B.tolist(), "Q": (C.T @ C).tolist(), "R": R.tolist()}


@pytest.fixture(scope="module")
def sc():
    sys = scalar()
    cache = ClosedLoopGrid(sys, gamma_grid(200))
    return sys, cache, LMIBank(sys, lqr.pick_solver("auto"))


def run_spec_dict(data: dict, tmp_path: Path | None = None, **ctx_kw):
    loaded = validate_spec(data, where="t.yaml", base_dir=tmp_path or Path("."))
    ctx = RunContext(spec_path=Path("t.yaml"), progress=False, **ctx_kw)
    return lqr.run(loaded.model, ctx)


# -- discounted ARE ------------------------------------------------------------------------


def example_gain(g: float) -> float:
    """Example 3.3's closed-form K_gamma (as printed in the paper)."""
    return -2.0 / (1.0 + 2.0 / (5 * g - 1 + math.sqrt((5 * g - 1) ** 2 + 4 * g)))


@pytest.mark.parametrize("g", [0.05, 0.2, 1 / 3, 0.5, 0.8, 1.0])
def test_dlqr_matches_example_3_2_gain(g):
    K_pc, P, _ = dlqr(np.array([[2.0]]), np.array([[1.0]]), np.eye(1), np.eye(1), g)
    K = -K_pc  # the paper's u = K_gamma x
    assert K[0, 0] == pytest.approx(example_gain(g), abs=1e-12)


def test_printed_are_form_disagrees_with_the_example():
    """eq:discounted_are as printed (P = A'(P - PB(gB'PB+R)^-1 B'P)A + Q) is not the ARE
    behind the paper's own Example 3.3 except at gamma = 1 (erratum, see lqr docstring)."""
    g = 0.5

    def printed(p):
        return 4 * (p - p * p / (g * p + 1)) + 1 - p

    p = brentq(printed, 1.0, 100.0)
    k_printed = -2 * p / (g * p + 1)
    assert abs(k_printed - example_gain(g)) > 0.05
    K_pc, _, _ = dlqr(np.array([[2.0]]), np.array([[1.0]]), np.eye(1), np.eye(1), g)
    K = -K_pc  # the paper's u = K_gamma x
    assert abs(K[0, 0] - example_gain(g)) < 1e-12


def test_dare_is_bellman_equation_on_random_systems():
    """P_gamma = Q + K'RK + gamma F'P F (value of u = Kx), K minimises, and it agrees with
    scipy's solver applied to (sqrt(g) A, sqrt(g) B)."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        n, m = int(rng.integers(1, 4)), int(rng.integers(1, 3))
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        C = rng.normal(size=(n, n))
        Q, R = C.T @ C, np.eye(m) * rng.uniform(0.2, 2)
        g = float(rng.uniform(0.05, 1.0))
        K_pc, P, _ = dlqr(A, B, Q, R, g)
        K = -K_pc  # the paper's u = K_gamma x
        F = A + B @ K
        np.testing.assert_allclose(
            P, Q + K.T @ R @ K + g * F.T @ P @ F, atol=1e-8 * np.abs(P).max()
        )
        # K minimises the Bellman right-hand side: its gradient in u vanishes
        grad = R @ K + g * B.T @ P @ F
        assert np.abs(grad).max() < 1e-8 * max(1, np.abs(P).max())
        Ps = sla.solve_discrete_are(math.sqrt(g) * A, math.sqrt(g) * B, Q, R)
        np.testing.assert_allclose(P, Ps, rtol=1e-6, atol=1e-8)
        assert lqr.spectral_radius(math.sqrt(g) * F) < 1.0  # stabilizing for the scaled pair


# -- gamma* --------------------------------------------------------------------------------


def test_gamma_star_scalar_is_one_third(sc):
    sys, cache, _ = sc
    thr = gamma_star(sys, cache, 1e-12)
    assert thr.value == pytest.approx(1 / 3, abs=1e-9)
    assert thr.monotone and len(thr.intervals) == 1
    # cross-check against the exact closed loop F = 2 + K
    assert closed_loop(sys, 1 / 3 + 1e-6).rho < 1.0 < closed_loop(sys, 1 / 3 - 1e-6).rho


NONMONO = {  # A stable (rho 0.975); discounting destabilises it on ~(0.008, 0.68)
    "A": [[0.85, -0.1], [0.25, 1.09]],
    "B": [[0.88, 1.22], [-0.43, -0.98]],
    "Q": [[4.0, -3.1], [-3.1, 6.2]],
    "R": [[1.9, 0.0], [0.0, 1.9]],
}


def test_gamma_star_non_monotone_system_is_reported():
    res = run_spec_dict(
        {"task": "lqr", "system": NONMONO, "multi_step": [{"M": 2, "sigma": [1.0, 1.0]}]}
    )
    rep = res.report
    assert rep["status"] == "certified"
    assert rep["gamma_star_monotone"] is False
    (a, b), (c, d) = rep["gamma_star_intervals"]
    assert a == 0.0 and 0.005 < b < 0.01 and 0.6 < c < 0.7 and d == 1.0
    assert rep["gamma_star"] == pytest.approx(c)
    sys = LQRSystemData.from_arrays(**NONMONO)
    assert closed_loop(sys, 0.5 * b).rho < 1 < closed_loop(sys, 0.5 * (b + c)).rho
    assert closed_loop(sys, c + 1e-6).rho < 1 < closed_loop(sys, c - 1e-6).rho
    for bound in (
        rep["one_step"]["gamma_bound"],
        rep["multi_step"][0]["sound_gamma_bound"],
        rep["multi_step"][0]["value_function_gamma_bound"],
    ):
        assert bound is None or bound >= c
    assert "NON-MONOTONE" in res.table


def test_scan_threshold_reports_non_monotone():
    """A planted non-monotone property is reported, not assumed away."""

    def passes(g):
        return 0.2 < g < 0.4 or g > 0.6

    thr = scan_threshold(passes, gamma_grid(50), 1e-10)
    assert not thr.monotone
    assert len(thr.intervals) == 2
    assert thr.value == pytest.approx(0.6, abs=1e-9)
    (a, b), (c, d) = thr.intervals
    assert (a, b, c, d) == pytest.approx((0.2, 0.4, 0.6, 1.0), abs=1e-9)


def test_scan_threshold_fails_at_one():
    thr = scan_threshold(lambda g: g < 0.5, gamma_grid(20), 1e-9)
    assert thr.value is None and not thr.monotone and not thr.holds_at_one


# -- Theorem 3.2 and Theorem 4.4 as printed --------------------------------------------------


def test_one_step_theorem_3_1_scalar(sc):
    _, cache, bank = sc
    res = bank.sound([1.0])
    assert res.gamma_bound == pytest.approx(PHI, abs=1e-5)
    printed = bank.published([1.0])  # Theorem 4.4 at M = 1 is eq:lmi_1step
    assert printed.gamma_bound == pytest.approx(res.gamma_bound, abs=1e-6)
    assert check_certificate(cache, [1.0], res.S0, res.gamma_bound, 1e-9).passed


@pytest.mark.parametrize(
    ("sigma", "expected", "sound"),
    [((1.54, 0.46), 0.6229, True), ((0.5, 1.5), 0.2023, False), ((0.1, 1.9), 0.0349, False)],
)
def test_published_values_and_their_soundness(sc, sigma, expected, sound):
    sys, cache, bank = sc
    pub = bank.published(list(sigma))
    assert pub.gamma_bound == pytest.approx(expected, abs=1e-4)
    star = gamma_star(sys, cache, 1e-12).value
    assert bool(pub.gamma_bound >= star) is sound
    chk = check_certificate(cache, list(sigma), pub.S0, pub.gamma_bound, 1e-9)
    assert chk.passed is sound
    if not sound:  # the refutation is a concrete unstable closed loop
        assert closed_loop(sys, chk.failed_at).rho > 1.0 or chk.failed_at < star


def test_published_elementwise_reproduces_fig2(sc):
    _, _, bank = sc
    for M, sigma in enumerate(published_fig2_sigmas(), start=1):
        ew = bank.published(sigma, "published-elementwise").gamma_bound
        psd = bank.published(sigma).gamma_bound
        assert ew == pytest.approx(sigma[0] / M * PHI, abs=2e-6)
        assert ew == pytest.approx(PUBLISHED_FIG2_VALUES[M - 1], abs=3e-4)
        assert psd == pytest.approx(ew, abs=1e-5)  # sigma_1/M >= 1/4: S0 = 0 is optimal
    # below sigma_1/M = 1/4 the PSD and elementwise readings differ (0.0349 vs 0.0405)
    assert bank.published([0.1, 1.9], "published-elementwise").gamma_bound == pytest.approx(
        0.05 * PHI, abs=2e-6
    )


# -- the sound multi-step methods ----------------------------------------------------------


def test_corrected_per_step_never_beats_one_step(sc):
    """Proposition of lqr section 5: sigma_i > 0 for some i >= 2 -> certifies nothing."""
    _, _, bank = sc
    for sigma in ([1.54, 0.46], [1.0, 1.0], [0.1, 1.9], [2.0, 0.5, 0.5]):
        assert bank.corrected_per_step(sigma).gamma_bound is None
    assert bank.corrected_per_step([2.0, 0.0]).gamma_bound == pytest.approx(PHI, abs=1e-5)
    worse = bank.corrected_per_step([3.0, 0.0]).gamma_bound  # sigma_1 > M is never better
    assert worse is None or worse > PHI


def test_sound_bound_scalar_gains_over_one_step(sc):
    sys, cache, bank = sc
    star = gamma_star(sys, cache, 1e-12).value
    for sigma in ([1.54, 0.46], [1.0, 1.0], [0.5, 1.5], [0.1, 1.9]):
        res = bank.sound(sigma)
        assert star <= res.gamma_bound < PHI - 0.04
        assert check_certificate(cache, sigma, res.S0, res.gamma_bound, 1e-9).passed
    assert bank.sound([1.0, 1.0]).gamma_bound == pytest.approx(0.75146, abs=2e-4)
    assert bank.sound([2.0, 0.0]).gamma_bound == pytest.approx(PHI, abs=1e-5)


def test_sound_lmi_with_first_step_weight_only_is_theorem_3_1():
    """sigma = (M, 0, ..., 0) (sum M) reduces the section-6 LMI to eq:lmi_1step."""
    for seed in (11, 12, 13):
        sys = LQRSystemData.from_arrays(**random_system(seed, n=2))
        bank = LMIBank(sys, lqr.pick_solver("auto"))
        one = bank.sound([1.0]).gamma_bound
        for M in (2, 3):
            e1 = bank.sound([float(M)] + [0.0] * (M - 1)).gamma_bound
            assert (one is None) == (e1 is None)
            if one is not None:
                assert e1 == pytest.approx(one, abs=1e-6)


def test_searched_sound_bound_never_worse_than_theorem_3_1():
    """sigma: search on random 3-state systems: the sound bound is <= Theorem 3.2's. On
    seeds 27 and 36 sigma = (M, 0, ...) is optimal, and its own LMI solve lands ~1e-11
    above the one-step solve: only the exact one-step certificate keeps "<=" true."""
    for seed in (20, 27, 28, 36):
        data = {
            "task": "lqr",
            "system": random_system(seed),
            "multi_step": [{"M": 2, "sigma": "search"}, {"M": 4, "sigma": "search"}],
            "search": {"grid": 5, "samples": 4, "refine": 4},
            "gamma_grid": 60,
        }
        rep = run_spec_dict(data).report
        assert rep["status"] == "certified", rep.get("message")
        one = rep["one_step"]["gamma_bound"]
        assert one is not None
        for e in rep["multi_step"]:
            assert e["sound_gamma_bound"] is not None and e["sound_gamma_bound"] <= one
            assert e["sound_check"]["passed"] is True


def test_bad_search_falls_back_to_theorem_3_1(monkeypatch):
    """The search hands back a sigma whose sound bound is worse than Theorem 3.2 (on the
    oscillator, uniform weights at M = 5): sigma = (M, 0, ...) is reported instead, with
    the one-step bound and a closed-loop check for those weights."""
    monkeypatch.setattr(lqr_task, "search_sigma", lambda obj, M, **kw: ([1.0] * M, 0.0, 1))
    res = run_spec_dict(
        {
            "task": "lqr",
            "system": {
                "A": [[0.84, 0.86], [-0.86, 0.84]],
                "B": [[0.0], [1.0]],
                "Q": [[1.0, 0.0], [0.0, 1.0]],
                "R": [[1.0]],
            },
            "multi_step": [{"M": 5, "sigma": "search"}],
            "gamma_grid": 80,
        }
    )
    rep = res.report
    e = rep["multi_step"][0]
    one = rep["one_step"]["gamma_bound"]
    assert one == pytest.approx(0.80828, abs=1e-4)
    uniform = LMIBank(oscillator(), lqr.pick_solver("auto")).sound([1.0] * 5).gamma_bound
    assert uniform > one + 0.02  # the searched sigma alone would lose to Theorem 3.2
    assert e["sigma"] == [5.0, 0.0, 0.0, 0.0, 0.0] and e["sigma_source"] == "theorem_3_1"
    assert e["sound_gamma_bound"] == one and e["sound_check"]["passed"] is True
    assert e["sound_check"]["points"] == rep["one_step"]["check"]["points"]


def test_telescoped_identity_behind_the_sound_theorem():
    """(1/M) sum s_i V(x_i) - V(x_0) = (a - 1) V(x_0) - sum_j b_j l_j along the closed loop."""
    sys = oscillator()
    rng = np.random.default_rng(0)
    sigma = np.array([0.7, 1.6, 0.9])
    M = len(sigma)
    for g in (0.4, 0.75, 1.0):
        cl = closed_loop(sys, g)
        x = [rng.normal(size=2)]
        for _ in range(M):
            x.append(cl.F @ x[-1])
        V = [float(xi @ cl.P @ xi) for xi in x]
        ell = [float(xi @ sys.Q @ xi + (cl.K @ xi) @ sys.R @ (cl.K @ xi)) for xi in x[:M]]
        lhs = sum(sigma[i] * V[i + 1] for i in range(M)) / M - V[0]
        a = sum(sigma[i] * g ** -(i + 1) for i in range(M)) / M
        b = [sum(sigma[i] * g ** -(i + 1 - j) for i in range(j, M)) / M for j in range(M)]
        rhs = (a - 1) * V[0] - sum(bj * lj for bj, lj in zip(b, ell, strict=True))
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9)


def test_sound_certificate_sampled_containment():
    """The sound certificate V = x'(P_g + S0)x decreases in the M-step sense on sampled
    states, for gammas above the bound (sampling, independent of the eigenvalue check)."""
    sys = oscillator()
    bank = LMIBank(sys, lqr.pick_solver("auto"))
    rng = np.random.default_rng(1)
    for sigma in ([1.0, 1.0], [0.05, 2.95, 0.0], [0.3, 1.7]):
        res = bank.sound(sigma)
        assert res.gamma_bound is not None
        M = len(sigma)
        for g in np.linspace(res.gamma_bound + 1e-3, 1.0, 7):
            cl = closed_loop(sys, float(g))
            PV = cl.P + res.S0
            X = rng.normal(size=(500, 2))
            V0 = np.einsum("bi,ij,bj->b", X, PV, X)
            acc = np.zeros(500)
            Y = X
            for i in range(M):
                Y = Y @ cl.F.T
                acc += sigma[i] / M * np.einsum("bi,ij,bj->b", Y, PV, Y)
            assert np.all(acc - V0 < 0), (sigma, g)


def test_check_catches_a_planted_violation(sc):
    """Below gamma* no certificate can pass; a residual that breaks positivity fails."""
    sys, cache, bank = sc
    assert decrease_margin(closed_loop(sys, 0.25), [1.0]) > 0  # F = 1.219: V grows
    assert decrease_margin(closed_loop(sys, 0.25), [0.5, 1.5]) > 0
    res = bank.sound([1.0, 1.0])
    chk = check_certificate(cache, [1.0, 1.0], res.S0, 0.2, 1e-9)  # claim too much
    assert not chk.passed and chk.failed_at < 1 / 3
    bad = -2.0 * closed_loop(sys, 1.0).P  # V not positive definite
    assert not check_certificate(cache, [1.0], bad, 0.9, 1e-9).passed


def test_value_function_oscillator_multistep_gain():
    """On the oscillator J_gamma alone fails the one-step condition for a range of
    gamma > gamma*, and a two-step condition closes most of that gap."""
    sys = oscillator()
    cache = ClosedLoopGrid(sys, gamma_grid(200))
    star = gamma_star(sys, cache, 1e-10).value
    vf = ValueFunctionMethod(cache, 3, 1e-9)
    one = vf.threshold([1.0], 1e-10).value
    two = vf.threshold([0.02, 1.98], 1e-10).value
    assert star == pytest.approx(0.2854, abs=1e-3)
    assert one > star + 0.3  # the one-step condition fails on (gamma*, ~0.68)
    assert star <= two < one - 0.15
    g = 0.5 * (two + one)  # inside the gap: a concrete one-step failure
    assert decrease_margin(closed_loop(sys, g), [1.0]) > 0
    assert decrease_margin(closed_loop(sys, g), [0.02, 1.98]) < 0
    assert closed_loop(sys, g).rho < 1


def test_search_sigma_finds_known_minimum():
    target = np.array([2.0, 0.5, 1.0, 0.5])

    def obj(s):
        return float(np.sum((np.asarray(s) - target) ** 2))

    s, v, evals = search_sigma(
        obj, 4, grid=21, samples=64, refine=200, rng=np.random.default_rng(0)
    )
    assert v < 0.05 and abs(sum(s) - 4) < 1e-9 and min(s) >= 0
    s3, v3, _ = search_sigma(
        obj3 := (lambda s: (s[0] - 1.2) ** 2),
        3,
        grid=11,
        samples=1,
        refine=0,
        rng=np.random.default_rng(0),
    )
    assert v3 == pytest.approx(0.0, abs=1e-12) and obj3(s3) == v3


# -- property tests: nothing sound below gamma* ----------------------------------------------

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(
    max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 3), m=st.integers(1, 2))
def test_bounds_never_below_gamma_star(seed, n, m):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) * rng.uniform(0.5, 1.6)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(n, n))
    data = {
        "task": "lqr",
        "system": {
            "A": A.tolist(),
            "B": B.tolist(),
            "Q": (C.T @ C).tolist(),
            "R": (np.eye(m) * rng.uniform(0.3, 2.0)).tolist(),
        },
        "multi_step": [{"M": 2, "sigma": rng.dirichlet([1, 1]).dot(2).tolist()}],
        "gamma_grid": 80,
    }
    from lyapverify.errors import SpecError

    try:
        res = run_spec_dict(data)
    except SpecError:  # not stabilizable / detectable: drawn again
        assume(False)
    rep = res.report
    assert rep["status"] == "certified", rep.get("message")
    star = rep["gamma_star"]
    sys = LQRSystemData.from_arrays(A, B, C.T @ C, data["system"]["R"])
    assert closed_loop(sys, min(1.0, star + 1e-6)).rho < 1
    if star > 1e-6:
        assert closed_loop(sys, star - 1e-6).rho >= 1 - 1e-9
    bounds = [rep["one_step"]["gamma_bound"], rep["one_step"]["value_function_gamma_bound"]]
    e = rep["multi_step"][0]
    bounds += [e["sound_gamma_bound"], e["value_function_gamma_bound"]]
    bounds += [e["corrected_per_step_gamma_bound"]]
    for b in bounds:
        assert b is None or b >= star
    if e["sound_gamma_bound"] is not None and rep["one_step"]["gamma_bound"] is not None:
        assert e["corrected_per_step_gamma_bound"] is None  # Proposition, section 5


# -- the task through the CLI ----------------------------------------------------------------


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


SYS1 = "system: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}"
BAD = {
    "A not square": (
        "system: {A: [[2.0, 1.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}",
        "system.A: expected a square matrix, got 1x2",
    ),
    "B rows": (
        "system: {A: [[2, 1], [0, 1]], B: [[1.0], [1.0], [2.0]], Q: [[1, 0], [0, 1]], R: [[1]]}",
        "system.B: expected 2 rows, got 3",
    ),
    "Q shape": (
        "system: {A: [[2, 1], [0, 1]], B: [[1.0], [1.0]], Q: [[1.0]], R: [[1]]}",
        "system.Q: expected 2 rows, got 1",
    ),
    "R shape": (
        "system: {A: [[2, 1], [0, 1]], B: [[1.0], [1.0]], Q: [[1, 0], [0, 1]], R: [[1, 0]]}",
        "system.R: expected a 1x1 matrix, got 1x2",
    ),
    "Q not PSD": (
        "system: {A: [[2.0]], B: [[1.0]], Q: [[-1.0]], R: [[1.0]]}",
        "system.Q: must be positive semidefinite",
    ),
    "Q not symmetric": (
        "system: {A: [[2, 1], [0, 1]], B: [[1.0], [1.0]], Q: [[1, 1], [0, 1]], R: [[1]]}",
        "system.Q: must be symmetric",
    ),
    "R not PD": (
        "system: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[0.0]]}",
        "system.R: must be positive definite",
    ),
    "not stabilizable": (
        "system: {A: [[2, 0], [0, 0.5]], B: [[0.0], [1.0]], Q: [[1, 0], [0, 1]], R: [[1]]}",
        "system.B: (A, B) is not stabilizable",
    ),
    "not detectable": (
        "system: {A: [[2.0]], B: [[1.0]], Q: [[0.0]], R: [[1.0]]}",
        "system.Q: (A, Q) is not detectable",
    ),
    "sigma length": (
        SYS1 + "\nmulti_step:\n  - {M: 2, sigma: [1.54, 0.46]}\n  - {M: 3, sigma: [1.5, 1.5]}",
        "multi_step[1].sigma: expected 3 weights (M=3), got 2",
    ),
    "sigma negative": (
        SYS1 + "\nmulti_step:\n  - {M: 2, sigma: [2.5, -0.5]}",
        "multi_step[0].sigma: weight 1 is negative",
    ),
    "sigma sum": (
        SYS1 + "\nmulti_step:\n  - {M: 2, sigma: [1.0, 0.5]}",
        "multi_step[0].sigma: weights sum to 1.5 < M=2",
    ),
    "sigma word": (
        SYS1 + "\nmulti_step:\n  - {M: 2, sigma: serch}",
        "multi_step[0].sigma: expected a list of weights or 'search'",
    ),
    "M zero": (SYS1 + "\nmulti_step:\n  - {M: 0, sigma: search}", "multi_step[0].M"),
    "unknown key": (SYS1 + "\nfoo: 1", "foo: unknown key"),
    "bad solver": (SYS1 + "\nsolver: MOSEK", "solver"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_exit_2_one_line(case, tmp_path, capsys):
    from lyapverify.cli import main

    body, expected = BAD[case]
    p = tmp_path / "x.yaml"
    p.write_text("task: lqr\n" + body + "\n")
    assert main(["run", str(p), "--no-progress"]) == 2
    err = _one_line(capsys)
    assert f"x.yaml: {expected}" in err, err


def test_solver_failure_is_status_unknown(monkeypatch, tmp_path, capsys):
    """Every solver fails: status unknown, each unsolved LMI named with every solver's
    reason, the LMI-free quantities still reported, no crash."""
    import cvxpy as cp

    from lyapverify.cli import main

    def boom(self, *a, **k):
        raise cp.error.SolverError("planted failure: numerical trouble")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    p = tmp_path / "x.yaml"
    p.write_text(
        "task: lqr\n" + SYS1 + "\nmulti_step:\n  - {M: 2, sigma: [1.54, 0.46]}\n"
        "  - {M: 2, sigma: search}\nsearch: {grid: 5, refine: 2}\n"
    )
    out = tmp_path / "out.json"
    assert main(["run", str(p), "--json", str(out), "--no-progress"]) == 3
    rep = json.loads(out.read_text())
    order = rep["solver_order"]
    assert order[:2] == ["CLARABEL", "SCS"]
    assert rep["status"] == "unknown"
    assert "planted failure: numerical trouble" in rep["message"]
    assert rep["gamma_star"] == pytest.approx(1 / 3, abs=1e-9)  # no solver needed
    one = rep["one_step"]
    assert one["gamma_bound"] is None and one["solvers"] == {"one_step": None}
    assert [f.split(":")[0] for f in one["solver_failures"]["one_step"]] == order
    assert "sound multi-step LMI (M=1)" in one["error"]
    for e in rep["multi_step"]:
        assert e["sound_gamma_bound"] is None and "planted failure" in e["error"]
        assert "sound multi-step LMI (M=2)" in e["error"]
        assert "Theorem 4.4 LMIs (published, M=2)" in e["error"]
        assert set(e["solvers"]) == {
            "published",
            "published_elementwise",
            "sound",
            "corrected_per_step",
        }
        assert all(v is None for v in e["solvers"].values())
        assert e["published_sound"] is None  # not computed, so neither sound nor unsound
        assert e["value_function_gamma_bound"] == pytest.approx(1 / 3, abs=1e-9)  # no LMI
    searched = rep["multi_step"][1]
    assert searched["search_solver_failures"]["sound"]["unsolved"] > 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert "NOT COMPUTED" in captured.out  # the table does not show '-' (certifies nothing)


def _fail_on(monkeypatch, solver: str, mutate=None):
    """``solver`` raises SolverError on every problem; ``mutate(problem)`` (optional) edits
    the answer of the other solvers."""
    import cvxpy as cp

    orig = cp.Problem.solve

    def solve(self, *a, **k):
        if k.get("solver") == solver:
            raise cp.error.SolverError(f"planted: {solver} fails")
        out = orig(self, *a, **k)
        if mutate is not None:
            mutate(self)
        return out

    monkeypatch.setattr(cp.Problem, "solve", solve)


def test_solver_fallback_when_clarabel_fails(monkeypatch):
    """CLARABEL fails on every LMI: SCS solves them, each report entry names it and the
    failure, the bounds match CLARABEL's and pass the closed-loop check, status certified."""
    _fail_on(monkeypatch, "CLARABEL")
    res = run_spec_dict(
        {
            "task": "lqr",
            "system": {"A": [[2.0]], "B": [[1.0]], "Q": [[1.0]], "R": [[1.0]]},
            "multi_step": [{"M": 2, "sigma": [1.54, 0.46]}, {"M": 2, "sigma": "search"}],
            "search": {"grid": 5, "refine": 4},
            "gamma_grid": 80,
        }
    )
    rep = res.report
    assert rep["status"] == "certified", rep.get("message")
    assert rep["solver"] == "CLARABEL" and rep["solver_order"][:2] == ["CLARABEL", "SCS"]
    one = rep["one_step"]
    assert one["solvers"] == {"one_step": "SCS"}
    assert one["solver_failures"]["one_step"] == ["CLARABEL: planted: CLARABEL fails"]
    assert one["gamma_bound"] == pytest.approx(PHI, abs=1e-4) and one["check"]["passed"]
    given, searched = rep["multi_step"]
    for e in (given, searched):
        assert "error" not in e
        assert set(e["solvers"].values()) == {"SCS"}
        assert set(e["solver_failures"]) == set(e["solvers"])
        assert all(f[0].startswith("CLARABEL: planted") for f in e["solver_failures"].values())
        assert e["sound_check"]["passed"] is True
        assert 1 / 3 <= e["sound_gamma_bound"] < PHI - 0.04
    assert given["sound_gamma_bound"] == pytest.approx(0.75946, abs=1e-4)
    assert given["published_gamma_bound"] == pytest.approx(0.6229, abs=1e-4)
    assert searched["search_solver_failures"]["sound"]["fallback"] > 0
    assert "SCS after a solver failure" in res.table


def test_fallback_answer_is_trusted_only_through_the_checks(monkeypatch):
    """The fallback solver claims ten times the optimal alpha: the re-derived alpha
    (LMIBank.verified_alpha) and the bound stay those of the true optimum."""

    def inflate(prob):
        for v in prob.variables():
            if v.shape == () and v.value is not None:
                v.value = 10.0 * float(v.value)

    _fail_on(monkeypatch, "CLARABEL", inflate)
    sys = scalar()
    cache = ClosedLoopGrid(sys, gamma_grid(80))
    bank = LMIBank(sys, "CLARABEL", order=["CLARABEL", "SCS"])
    res = bank.sound([1.54, 0.46])
    assert res.solver == "SCS" and res.failures == ["CLARABEL: planted: CLARABEL fails"]
    assert res.extra["alpha_solver"] > 4.0  # the solver's word
    assert res.alpha == pytest.approx(0.41264, abs=1e-3)  # what is used
    assert res.gamma_bound == pytest.approx(0.75946, abs=1e-4)
    assert check_certificate(cache, [1.54, 0.46], res.S0, res.gamma_bound, 1e-9).passed


def test_real_clarabel_failure_on_printed_lmis_falls_back():
    """A random 3-state system (seed 295) on which CLARABEL fails on the printed
    Theorem 4.4 LMIs for sigma = (0.1, 0.1, 2.8): SCS solves them, and the sound and
    corrected per-step bounds are unaffected."""
    system, sigma = random_system(295), [0.1, 0.1, 2.8]
    bank = LMIBank(LQRSystemData.from_arrays(**system), "CLARABEL")
    try:
        bank.published(sigma, fallback=False)
    except lqr.LQRSolverError:
        pass
    else:
        pytest.skip("this CLARABEL solves the printed LMIs here: no real failure to fall back from")
    res = run_spec_dict(
        {
            "task": "lqr",
            "system": system,
            "multi_step": [{"M": 3, "sigma": sigma}],
            "gamma_grid": 80,
        }
    )
    rep = res.report
    assert rep["status"] == "certified", rep.get("message")
    e = rep["multi_step"][0]
    assert e["solvers"]["published"] == "SCS"
    assert e["solver_failures"]["published"][0].startswith("CLARABEL: ")
    assert e["published_gamma_bound"] is not None and e["published_sound"] is not None
    assert e["solvers"]["sound"] == "CLARABEL"
    assert e["sound_gamma_bound"] is not None and e["sound_check"]["passed"] is True
    assert e["sound_gamma_bound"] >= rep["gamma_star"]


def test_printed_lmi_failure_keeps_the_sound_bound(monkeypatch):
    """No solver solves the printed Theorem 4.4 LMIs: those fields are null and named in
    the error (status unknown), the sound and corrected per-step bounds stay filled."""
    import cvxpy as cp

    build = LMIBank._build_published

    def broken(self, M, elementwise):
        prob, v = build(self, M, elementwise)

        def boom(*a, **k):
            raise cp.error.SolverError("planted: printed LMIs")

        prob.solve = boom
        return prob, v

    monkeypatch.setattr(LMIBank, "_build_published", broken)
    res = run_spec_dict(
        {
            "task": "lqr",
            "system": {"A": [[2.0]], "B": [[1.0]], "Q": [[1.0]], "R": [[1.0]]},
            "multi_step": [{"M": 2, "sigma": [1.54, 0.46]}, {"M": 2, "sigma": [2.0, 0.0]}],
            "gamma_grid": 80,
        }
    )
    rep = res.report
    assert rep["status"] == "unknown" and "published: no solver solved" in rep["message"]
    for e in rep["multi_step"]:
        assert e["published_gamma_bound"] is None and e["published_sound"] is None
        assert e["published_elementwise_gamma_bound"] is None
        assert e["solvers"]["published"] is None and e["solvers"]["sound"] == "CLARABEL"
        assert "published_elementwise: no solver solved" in e["error"]
        assert "sound" not in e["error"].replace("published_sound", "")
        assert e["sound_check"]["passed"] is True
    assert rep["multi_step"][0]["sound_gamma_bound"] == pytest.approx(0.75946, abs=1e-4)
    assert rep["multi_step"][1]["corrected_per_step_gamma_bound"] == pytest.approx(PHI, abs=1e-5)
    assert rep["one_step"]["gamma_bound"] == pytest.approx(PHI, abs=1e-5)


def test_timeout_is_status_unknown(tmp_path):
    res = run_spec_dict(
        {
            "task": "lqr",
            "system": {"A": [[2.0]], "B": [[1.0]], "Q": [[1.0]], "R": [[1.0]]},
            "multi_step": [{"M": 3, "sigma": "search"}],
        },
        timeout=1e-9,
    )
    assert res.report["status"] == "unknown" and "timeout" in res.report["message"]


def test_end_to_end_scalar_spec(tmp_path, capsys):
    from lyapverify.cli import main

    out = tmp_path / "out.json"
    rc = main(["run", str(REPO / "specs" / "lqr_scalar.yaml"), "--json", str(out), "--no-progress"])
    assert rc == 0
    rep = json.loads(out.read_text())
    for key in (
        "task",
        "status",
        "timing",
        "lyapverify_version",
        "spec",
        "gamma_star",
        "gamma_star_monotone",
        "one_step",
        "multi_step",
    ):
        assert key in rep, key
    assert rep["task"] == "lqr" and rep["status"] == "certified"
    assert rep["timing"]["total_s"] > 0
    assert rep["gamma_star"] == pytest.approx(1 / 3, abs=1e-9)
    assert rep["one_step"]["gamma_bound"] == pytest.approx(PHI, abs=1e-4)
    entries = rep["multi_step"]
    assert len(entries) == len(rep["spec"]["multi_step"])
    for e in entries:
        for key in (
            "M",
            "sigma",
            "published_gamma_bound",
            "published_sound",
            "sound_gamma_bound",
            "value_function_gamma_bound",
            "published_elementwise_gamma_bound",
        ):
            assert key in e, key
        assert len(e["sigma"]) == e["M"]
        if e["sound_gamma_bound"] is not None:
            assert e["sound_gamma_bound"] >= rep["gamma_star"]
            assert e["sound_check"]["passed"] is True
        if e["published_gamma_bound"] is not None and e["published_gamma_bound"] < 1 / 3:
            assert e["published_sound"] is False
    first = entries[0]
    assert first["sigma"] == [1.54, 0.46]
    assert first["published_gamma_bound"] == pytest.approx(0.6229, abs=1e-4)
    assert first["published_sound"] is True
    assert entries[1]["published_gamma_bound"] == pytest.approx(0.2023, abs=1e-4)
    assert entries[1]["published_sound"] is False
    assert entries[2]["published_gamma_bound"] == pytest.approx(0.0349, abs=1e-4)
    searched = [e for e in entries if e["sigma_mode"] == "search"]
    assert searched and all(e["sound_gamma_bound"] < PHI - 0.05 for e in searched)
    table = capsys.readouterr().out
    assert "gamma*" in table and "published" in table and "UNSOUND" in table
