r"""Discounted LQR: the exact stability threshold gamma*, Theorem 3.2, Theorem 4.4 as
printed, and sound multi-step certificates (paper §3-4, Appendix C).

Notation: ``x_{k+1} = A x_k + B u_k``, ``l(x, u) = x'Qx + u'Ru``, ``Q >= 0``, ``R > 0``,
``(A, B)`` stabilizable, ``(A, Q)`` detectable (assump:linear_system). ``P`` is the
undiscounted ARE solution (gamma = 1); ``P_gamma``, ``K_gamma``, ``F_gamma`` the discounted
ones. Every certificate is ``V_gamma(x) = x'(P_gamma + S_0/varpi)x``
(eq:generalized_augmented_function), and "gamma > b" means: certified for every
``gamma in (b, 1]``.

1. The discounted ARE (eq:discounted_are), with gamma where it belongs
-----------------------------------------------------------------------
``J_gamma(x) = min sum_k gamma^k l(x_k, u_k)`` solves the Bellman equation
``x'Px = min_u x'Qx + u'Ru + gamma (Ax + Bu)'P(Ax + Bu)``, whose minimiser is
``u = K_gamma x`` with ``K_gamma = -gamma (R + gamma B'P_gamma B)^{-1} B'P_gamma A`` and

    P_gamma = Q + gamma A'P_gamma A - gamma^2 A'P_gamma B (R + gamma B'P_gamma B)^{-1} B'P_gamma A,

i.e. the *undiscounted* ARE of ``(sqrt(gamma) A, sqrt(gamma) B, Q, R)``: substitute
``A~ = sqrt(gamma) A``, ``B~ = sqrt(gamma) B`` and both the equation and the gain
``K~ = -(R + B~'P B~)^{-1} B~'P A~ = K_gamma`` coincide. The closed loop of the *real*
plant is ``F_gamma = A + B K_gamma`` (eq:linear_lqr_closed_loop); the stabilizing solution
only guarantees ``rho(F_gamma) < 1/sqrt(gamma)``, which is why gamma* > 0 can happen.
Erratum: eq:discounted_are as printed, ``P = A'(P - PB(gamma B'PB + R)^{-1}B'P)A + Q`` with
``K = -(gamma B'PB + R)^{-1} B'PA``, agrees with the above only at gamma = 1; it does not
reproduce the paper's own Example 3.3 gain ``K_gamma = -2(1 + 2(5g - 1 +
sqrt((5g-1)^2 + 4g))^{-1})^{-1}``, which ours does (tests pin both facts). At gamma -> 0,
``P_0 = Q``, ``K_0 = 0``, ``F_0 = A``.

2. gamma* (the exact threshold)
-------------------------------
``gamma*`` is the infimum of the interval of gamma's, ending at gamma = 1, on which
``rho(F_gamma) < 1``. It is found by a scan of ``gamma_grid + 1`` points of [0, 1] and a
bisection of the last stable/unstable bracket. gamma -> rho(F_gamma) need not be
monotone: the scan reports every stable interval it sees (``gamma_star_monotone: false``
when there is more than one, or an unstable grid point above a stable one) instead of
assuming it away. Scalar example 3.2: F_gamma = 2/(1 + p), p = gamma P_gamma, p = 1 at
gamma = 1/3, so gamma* = 1/3.

3. Theorem 3.2 (one step, eq:lmi_1step) and why ``varpi = 1``
--------------------------------------------------------------
The LMIs are homogeneous of degree one in ``(S_0, S_1, varpi, alpha)`` and the bound
``varpi/(varpi + alpha)`` depends on ``alpha/varpi`` only, so ``varpi = 1`` loses nothing;
the bound ``1/(1 + alpha)`` is then minimised by maximising ``alpha`` (a plain SDP, no
bisection). Strict inequalities (S > 0) are relaxed to their closure; the bound is an
infimum ("gamma > b"). Data are scaled by ``||P||`` for the solver. Scalar example: the
optimum is ``S_0 -> 0``, ``S_1 = Q``, ``alpha = 1/P = 1/(2 + sqrt 5)``, bound
``(2 + sqrt 5)/(3 + sqrt 5) = 0.809017``.

4. Theorem 4.4 as printed is not sound
--------------------------------------
``published_gamma_bound`` solves eq:multi_step_lmi_conditions verbatim (PSD constraints):
maximise ``s`` with ``M(varpi + alpha_1) >= sigma_1 varpi s`` and ``M alpha_i >= sigma_i
varpi s`` (``1/s`` is eq:gamma_condition). The defects (Appendix C):

(a) eq:lmi_future_steps carries ``-S_{i+1}``; eq:W_bound_appendix needs the W-increase
    of step i+1 to be bounded by ``-x_i'S_{i+1}x_i/varpi``, i.e. ``+S_{i+1}`` in the LMI.
    With ``-S_{i+1}`` every ``S_{i+1}``, hence ``alpha_{i+1}``, is unbounded, and the bound
    reduces to ``sigma_1 varpi/(M(varpi + alpha_1))``: it goes to 0 with ``sigma_1``, below
    gamma* (scalar: sigma = (0.5, 1.5) -> 0.2023, (0.1, 1.9) -> 0.0349 < 1/3).
(b) The LMIs bound the W-increase by ``+varpi l``, the proof by ``+varpi (sigma_i/M) l``;
    the value function supplies only ``-(sigma_i/(M gamma)) l`` (eq:bellman_discounted),
    so for ``gamma > sigma_1/M`` the ``l(x_k)`` term of the sum is positive and cannot be
    dropped.
(c) ``V_gamma <= x'Px`` is used with the coefficient ``(sigma_1/(M gamma) - 1)``, which is
    negative for ``gamma > sigma_1/M``; there ``V_gamma >= 0`` must be used instead
    (harmless: the term is then <= 0).

``mode="published-elementwise"`` writes every matrix inequality of
eq:multi_step_lmi_conditions entrywise (``<=``), as the authors' code did (the variables
S_i stay PSD). On the scalar example it forces ``S_0 = 0`` and gives exactly
``sigma_1/M x 0.809017`` for every sigma: the published Fig. 2 curve.

5. The minimal correction gains nothing (``corrected_per_step_gamma_bound``)
---------------------------------------------------------------------------
Fixing (a)-(c) in the per-step structure of Appendix C: for i = 1
``[A B]'(w_1 S_0)[A B] - diag(S_0 - S_1 + varpi w_1 Q, varpi w_1 R) <= 0``, for i >= 2
``[A B]'(w_i S_0)[A B] + diag(S_i - varpi w_i Q, -varpi w_i R) <= 0`` (``w_i = sigma_i/M``),
``alpha_i P <= S_i``, and ``gamma > max(w_1 varpi/(varpi + alpha_1), w_i varpi/alpha_i)``.
Sound by the Appendix C argument with (a)-(c) repaired (the l-weights ``w_i <= w_i/gamma``
for gamma <= 1). **Proposition.** If ``sigma_i > 0`` for some ``i >= 2`` this bound is >= 1.
*Proof.* The top-left block of the i-th LMI gives ``S_i <= varpi w_i Q - w_i A'S_0A <=
varpi w_i Q``, and ``Q <= P`` because ``P = Q + F'PF + K'RK``. So ``alpha_i P <= S_i <=
varpi w_i P`` forces ``alpha_i <= varpi w_i`` and ``w_i varpi/alpha_i >= 1``. If instead
``sigma = (sigma_1, 0, ..., 0)``, ``sigma_1 >= M``, the LMIs are Theorem 3.2's scaled by
``sigma_1/M >= 1``, which is never better than ``sigma_1 = M``. So the corrected per-step
theorem never improves on Theorem 3.2. It is reported for the record.

6. The sound multi-step theorem (``sound_gamma_bound``): telescoped LMIs
------------------------------------------------------------------------
Along the optimal closed loop, eq:bellman_discounted gives exactly
``V_gamma(x_i) = gamma^{-i} V_gamma(x_0) - sum_{j<i} gamma^{-(i-j)} l_j``. Hence, with
``a(gamma) = (1/M) sum_i sigma_i gamma^{-i}`` and ``b_j(gamma) = (1/M) sum_{i>j} sigma_i
gamma^{-(i-j)}``,

    (1/M) sum_i sigma_i V_gamma(x_i) - V_gamma(x_0) = (a(gamma) - 1) V_gamma(x_0) - sum_j b_j(gamma) l_j.

For gamma in (0, 1]: ``a(gamma) >= sum(sigma)/M >= 1`` (so ``V_gamma <= x'Px`` applies
with a non-negative coefficient, no sign case) and ``b_j(gamma) >= c_j := (1/M)
sum_{i>j} sigma_i``. Stack ``z = [x_0; u_0; ...; u_{M-1}]``, ``x_i = Phi_i z``,
``u_j = E_j z``. **Theorem (corrected 4.4).** If ``S_0 >= 0``, ``S_1 >= alpha P``,
``alpha >= 0``, ``varpi > 0`` satisfy the single LMI

    (1/M) sum_i sigma_i Phi_i'S_0 Phi_i - Phi_0'(S_0 - S_1)Phi_0
        - varpi sum_j c_j (Phi_j'Q Phi_j + E_j'R E_j)  <=  0,

(for all inputs, so in particular for ``u_j = K_gamma x_j``, whatever gamma), then
``V_gamma`` satisfies eq:relaxed_dec with weights sigma for every gamma in (0, 1] with
``a(gamma) < 1 + alpha/varpi``, i.e. for all ``gamma > b``, ``b`` the root of
``a(b) = 1 + alpha/varpi`` (unique: a is decreasing). *Proof.* Adding the W-part (the LMI
at ``z``, divided by varpi) to the identity above,
``(1/M) sum sigma_i Y(x_i) - Y(x_0) <= (a - 1)x_0'Px_0 - x_0'S_1x_0/varpi
- sum_j (b_j - c_j) l_j <= (a - 1 - alpha/varpi) x_0'Px_0 - x_0'(S_1 - alpha P)x_0/varpi``,
negative for ``x_0 != 0`` (strictness as for Theorem 3.2 with S_1 > 0).
For M = 1 it is eq:lmi_1step exactly (``a = 1/gamma``, ``b = varpi/(varpi + alpha)``), so
it generalises Theorem 3.2. So does ``sigma = (M, 0, ..., 0)`` (sum M): then ``c = (1, 0,
...)``, the LMI is eq:lmi_1step in ``[x_0; u_0]`` and zero elsewhere, ``a(g) = 1/g``, and
the closed-loop check has the same weights ``(1, 0, ...)``. ``sigma: search`` reports the
better (checked) of its sigma and this one, whose certificate is the one-step one, so it
is never worse than M = 1 (``sigma_source: theorem_3_1`` when that one wins). Unlike
section 5, the stacked LMI lets the residual trade the stage costs of *later* steps
(``c_j > 0``) against the growth of ``x_0'S_0x_0``; it does improve on M = 1 (scalar
example: 0.8090 -> 0.7515 at M = 2, sigma = (1, 1)). This is the method behind ``sound_gamma_bound``: it is a theorem about
*every* gamma > b (a continuum), with gamma-free LMIs, as in the paper.

7. Value function alone (``value_function_gamma_bound``)
--------------------------------------------------------
Is ``J_gamma`` itself (no residual) a generalized Lyapunov function for sigma? That is
``lambda_max(L^{-1}((1/M) sum sigma_i (F_gamma^i)'P_gamma F_gamma^i - P_gamma)L^{-T}) < 0``
(``P_gamma = LL'``), exactly on the closed loop, per gamma. The bound is the infimum of the
interval ending at 1 where it holds: scan + bisection, with the same non-monotonicity
report as gamma*. It is *checked per gamma on the grid* (and at the bisection points), not
proven on a continuum; it needs no LMI, and it is where multi-step conditions gain most
(the example in ``specs/lqr_oscillator.yaml``). On the scalar example every positive
quadratic is a Lyapunov function as soon as |F_gamma| < 1, so it equals gamma* for every
M, including M = 1: there is nothing to gain there.

8. Checks: the LMI re-derived, then the exact closed loop
---------------------------------------------------------
Every LMI is solved by the first solver of ``LMIBank.order`` that succeeds (the spec's
``solver``, then the other installed SDP solvers, ``SDP_SOLVER_ORDER``); which one it was
does not matter to soundness, because no solver's answer is trusted as it stands.
The solver's ``alpha`` is not trusted: for the residual it returns (its PSD part), the
largest ``S_1`` allowed by the section-6 LMI is a Schur complement and the largest alpha a
generalized eigenvalue against P, both computed with numpy (``LMIBank.verified_alpha``);
the bound uses the smaller of the two alphas. Then every LMI bound b that is reported as
sound is re-checked on the closed loop: for gamma on the scan grid in
(b, 1] and at ``b + (1 - b){1e-4, 1e-3, 1e-2}``, ``V_gamma = x'(P_gamma + S_0/varpi)x`` must
be positive definite and satisfy eq:relaxed_dec with margin ``check_tol`` (relative to
V). A failed check turns the bound into null. A generalized Lyapunov function implies
stability (take an eigenvector: ``(1/M) sum sigma_i |lambda|^{2i} < 1`` needs
``|lambda| < 1``), so a bound that passes is never below gamma* up to the bisection
tolerance; a bound within ``10 gamma_tol`` of gamma* is reported as gamma*, and one
further below is refused (null, with the reason).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla

from lyapverify.errors import UserError

__all__ = [
    "ClosedLoop",
    "LMIBank",
    "LMIResult",
    "LQRSolverError",
    "LQRSystemData",
    "SDP_SOLVER_ORDER",
    "SolveInfo",
    "Threshold",
    "ValueFunctionMethod",
    "check_certificate",
    "closed_loop",
    "dare",
    "decrease_margin",
    "dlqr",
    "gamma_star",
    "published_fig2_sigmas",
    "run",
    "scan_threshold",
    "sdp_solvers",
    "search_sigma",
    "spectral_radius",
]

# Weights behind the published Fig. 2 (DESIGN.md errata, from the authors' code), M = 1..10.
PUBLISHED_FIG2_SIGMAS: tuple[tuple[float, ...], ...] = (
    (1.0,),
    (1.54, 0.46),
    (2.012, 0.495, 0.493),
    (2.4, 0.534, 0.533, 0.533),
    (2.8, 0.6, 0.6, 0.5, 0.5),
    (3.14, 0.68, 0.63, 0.55, 0.51, 0.49),
    (3.5, 0.7, 0.65, 0.6, 0.55, 0.5, 0.5),
    (3.88, 0.77, 0.66, 0.55, 0.54, 0.54, 0.53, 0.53),
    (4.26, 0.82, 0.76, 0.68, 0.62, 0.56, 0.49, 0.41, 0.4),
    (4.65, 0.85, 0.8, 0.68, 0.68, 0.68, 0.56, 0.4, 0.4, 0.3),
)
PUBLISHED_FIG2_VALUES: tuple[float, ...] = (
    0.8090,
    0.6229,
    0.5428,
    0.4854,
    0.4530,
    0.4234,
    0.4045,
    0.3924,
    0.3830,
    0.3762,
)


def published_fig2_sigmas() -> list[list[float]]:
    return [list(s) for s in PUBLISHED_FIG2_SIGMAS]


class LQRSolverError(RuntimeError):
    """A numerical solver (cvxpy backend or the Riccati solver) failed; status unknown.

    ``failures``: one ``"SOLVER: reason"`` line per SDP solver that was tried.
    """

    def __init__(self, message: str, failures: Sequence[str] = ()):
        super().__init__(message)
        self.failures = list(failures)


class LQRTimeout(RuntimeError):
    """The run's deadline passed."""


# ----------------------------------------------------------------------------------------
# 1. discounted LQR
# ----------------------------------------------------------------------------------------


def _dare_sda(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, maxit: int = 60
) -> np.ndarray | None:
    """Structure-preserving doubling for ``X = A'X(I + GX)^{-1}A + Q``, ``G = B R^{-1} B'``
    (the DARE of eq:discounted_are by the matrix inversion lemma). ``H_k -> X``
    quadratically; None when it does not converge (the caller falls back to scipy)."""
    n = A.shape[0]
    eye = np.eye(n)
    Ak = A.copy()
    G = B @ np.linalg.solve(R, B.T)
    G = 0.5 * (G + G.T)
    H = 0.5 * (Q + Q.T)
    for _ in range(maxit):
        W = eye + G @ H
        try:
            WA = np.linalg.solve(W, Ak)  # (I + GH)^{-1} A
            WG = np.linalg.solve(W, G)  # (I + GH)^{-1} G
        except np.linalg.LinAlgError:
            return None
        Hn = H + Ak.T @ H @ WA
        G = G + Ak @ WG @ Ak.T
        Ak = Ak @ WA
        Hn = 0.5 * (Hn + Hn.T)
        G = 0.5 * (G + G.T)
        if not np.all(np.isfinite(Hn)):
            return None
        done = np.linalg.norm(Hn - H) <= 1e-14 * max(1.0, np.linalg.norm(Hn))
        H = Hn
        if done:
            return H
    return None


def _riccati_gain(
    A: np.ndarray, B: np.ndarray, R: np.ndarray, S: np.ndarray, gamma: float = 1.0
) -> np.ndarray:
    """``K = gamma (R + gamma B'SB)^{-1} B'SA`` ``[m, n]``: the gain of ``u = -K x`` for the
    Riccati solution ``S`` (python-control's sign)."""
    return gamma * np.linalg.solve(R + gamma * B.T @ S @ B, B.T @ S @ A)


def _dare_ok(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> bool:
    """Residual of the ARE small and ``A + BK`` Schur stable (the stabilizing solution)."""
    K = -_riccati_gain(A, B, R, P)  # u = K x
    res = Q + A.T @ P @ A + A.T @ P @ B @ K - P
    scale = max(1.0, float(np.linalg.norm(P)), float(np.linalg.norm(Q)))
    return float(np.linalg.norm(res)) <= 1e-9 * scale and spectral_radius(A + B @ K) < 1.0


DARE_METHODS = (None, "scipy")


def dare(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    gamma: float = 1.0,
    method: str | None = None,
) -> np.ndarray:
    """Stabilizing solution ``P_gamma [n, n]`` of the discounted ARE (eq:discounted_are,
    gamma where it belongs: the ARE of ``(sqrt(gamma) A, sqrt(gamma) B)``).

    ``method=None``: doubling (fast for small n) with its result verified (residual,
    stabilizing), otherwise scipy's ``solve_discrete_are``; ``"scipy"``: scipy's alone.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    if method not in DARE_METHODS:
        raise ValueError(f"unknown ARE method {method!r}; expected None or 'scipy'")
    if gamma == 0.0:
        return np.array(Q, dtype=np.float64, copy=True)
    g = math.sqrt(gamma)
    Ag, Bg = g * A, g * B
    if method is None:
        P = _dare_sda(Ag, Bg, Q, R)
        if P is not None and _dare_ok(Ag, Bg, Q, R, P):
            return P
    try:
        P = sla.solve_discrete_are(Ag, Bg, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise LQRSolverError(f"discounted ARE failed at gamma={gamma:.6g}: {err}") from None
    if not np.all(np.isfinite(P)):
        raise LQRSolverError(f"discounted ARE returned non-finite values at gamma={gamma:.6g}")
    return 0.5 * (P + P.T)


def dlqr(
    A: Any, B: Any, Q: Any, R: Any, gamma: float = 1.0, method: str | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete-time LQR, as python-control's ``dlqr(A, B, Q, R) -> (K, S, E)``: the gain
    ``K [m, n]`` of ``u = -K x`` minimising ``sum_k gamma^k (x'Qx + u'Ru)``, the Riccati
    solution ``S [n, n]`` (:func:`dare` with ``method``) and the eigenvalues ``E [n]`` of
    ``A - B K``. ``K = gamma (R + gamma B'SB)^{-1} B'SA``; the paper's ``K_gamma``
    (``u = K_gamma x``, ``S = P_gamma``) is ``-K``."""
    A, B, Q, R = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (A, B, Q, R))
    S = dare(A, B, Q, R, gamma, method)
    K = _riccati_gain(A, B, R, S, gamma)
    return K, S, np.linalg.eigvals(A - B @ K)


def spectral_radius(F: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(F))))


@dataclass(frozen=True)
class LQRSystemData:
    """``A [n,n]``, ``B [n,m]``, ``Q [n,n]``, ``R [m,m]`` (float64) and the undiscounted ``P``."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray

    @classmethod
    def from_arrays(cls, A: Any, B: Any, Q: Any, R: Any) -> LQRSystemData:
        A, B, Q, R = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (A, B, Q, R))
        return cls(A, B, Q, R, dare(A, B, Q, R, 1.0))

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]


@dataclass(frozen=True)
class ClosedLoop:
    """Discounted-LQR closed loop at one gamma: ``P [n,n]``, ``K [m,n]``, ``F = A + BK [n,n]``."""

    gamma: float
    P: np.ndarray
    K: np.ndarray
    F: np.ndarray
    rho: float


def closed_loop(sys: LQRSystemData, gamma: float) -> ClosedLoop:
    if gamma == 0.0:
        K = np.zeros((sys.m, sys.n))
        P = sys.Q.copy()
    else:
        K_pc, P, _ = dlqr(sys.A, sys.B, sys.Q, sys.R, gamma)
        K = -K_pc  # u = K_gamma x
    F = sys.A + sys.B @ K
    return ClosedLoop(float(gamma), P, K, F, spectral_radius(F))


# ----------------------------------------------------------------------------------------
# 2. thresholds on gamma: scan + bisection, with non-monotonicity reported
# ----------------------------------------------------------------------------------------


@dataclass
class Threshold:
    """Where a gamma-property holds on [0, 1].

    ``value``: infimum of the interval ending at gamma = 1 on which it holds (None when it
    fails at gamma = 1); ``intervals``: every interval [lo, hi] seen on the scan grid,
    ends refined by bisection; ``monotone``: the grid saw a single interval ending at 1.
    """

    value: float | None
    monotone: bool
    intervals: list[tuple[float, float]]
    holds_at_one: bool

    def as_dict(self, prefix: str) -> dict[str, Any]:
        return {
            f"{prefix}monotone": self.monotone,
            f"{prefix}intervals": [list(iv) for iv in self.intervals],
        }


def _bisect(
    passes: Callable[[float], bool], lo: float, hi: float, tol: float
) -> tuple[float, float]:
    """``passes(lo)`` false, ``passes(hi)`` true -> a bracket of width <= tol."""
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if passes(mid):
            hi = mid
        else:
            lo = mid
    return lo, hi


def scan_threshold(
    passes: Callable[[float], bool],
    grid: np.ndarray,
    tol: float,
    known: Sequence[bool] | None = None,
) -> Threshold:
    """Scan ``grid`` (increasing, ending at 1) and refine each boundary by bisection.

    ``known[k]`` may give ``passes(grid[k])`` already. The reported side of a bracket is
    always a point where ``passes`` holds (``hi`` of a lower end, ``lo`` of an upper end).
    """
    ok = [bool(v) for v in known] if known is not None else [passes(float(g)) for g in grid]
    intervals: list[tuple[float, float]] = []
    k = 0
    N = len(grid)
    while k < N:
        if not ok[k]:
            k += 1
            continue
        start = k
        while k + 1 < N and ok[k + 1]:
            k += 1
        lo = (
            float(grid[start])
            if start == 0
            else _bisect(passes, grid[start - 1], grid[start], tol)[1]
        )
        if k == N - 1:
            hi = float(grid[k])
        else:  # passes at grid[k], fails at grid[k+1]: bisect the falling edge
            a, b = float(grid[k]), float(grid[k + 1])
            while b - a > tol:
                mid = 0.5 * (a + b)
                if passes(mid):
                    a = mid
                else:
                    b = mid
            hi = a
        intervals.append((float(lo), float(hi)))
        k += 1
    holds_at_one = bool(ok[-1])
    value = intervals[-1][0] if holds_at_one and intervals else None
    monotone = holds_at_one and len(intervals) == 1
    return Threshold(value, monotone, intervals, holds_at_one)


def gamma_grid(points: int) -> np.ndarray:
    """``points + 1`` equally spaced gammas on [0, 1]."""
    return np.linspace(0.0, 1.0, int(points) + 1)


class ClosedLoopGrid:
    """Closed loops on a fixed gamma grid, computed once per run (``grid [N+1]``)."""

    def __init__(self, sys: LQRSystemData, grid: np.ndarray, deadline: float | None = None):
        self.sys = sys
        self.grid = grid
        self.loops: list[ClosedLoop] = []
        for g in grid:
            _check_deadline(deadline)
            self.loops.append(closed_loop(sys, float(g)))

    def at(self, gamma: float) -> ClosedLoop:
        k = int(np.searchsorted(self.grid, gamma))
        if k < len(self.grid) and self.grid[k] == gamma:
            return self.loops[k]
        return closed_loop(self.sys, gamma)


def gamma_star(sys: LQRSystemData, cache: ClosedLoopGrid, tol: float) -> Threshold:
    """Exact stability threshold of ``F_gamma`` (eq:linear_lqr_closed_loop), see section 2."""

    def stable(g: float) -> bool:
        return cache.at(g).rho < 1.0

    return scan_threshold(stable, cache.grid, tol, known=[cl.rho < 1.0 for cl in cache.loops])


# ----------------------------------------------------------------------------------------
# 3. generalized decrease on the exact closed loop (eq:relaxed_dec)
# ----------------------------------------------------------------------------------------


def _weights(sigma: Sequence[float]) -> np.ndarray:
    s = np.asarray(sigma, dtype=np.float64)
    return s / len(s)


def decrease_margin(cl: ClosedLoop, sigma: Sequence[float], S: np.ndarray | None = None) -> float:
    """``lambda_max`` of ``(1/M) sum sigma_i (F^i)'P_V F^i - P_V`` relative to ``P_V``,
    ``P_V = P_gamma + S``; ``+inf`` when ``P_V`` is not positive definite.

    Negative means ``V(x) = x'P_V x`` satisfies eq:relaxed_dec with weights sigma.
    """
    PV = cl.P if S is None else cl.P + S
    PV = 0.5 * (PV + PV.T)
    try:
        Li = np.linalg.inv(np.linalg.cholesky(PV))
    except np.linalg.LinAlgError:
        return math.inf
    G = -PV
    Fi = np.eye(cl.F.shape[0])
    for w in _weights(sigma):
        Fi = cl.F @ Fi
        if w != 0.0:
            G = G + w * (Fi.T @ PV @ Fi)
    X = Li @ G @ Li.T
    return float(np.linalg.eigvalsh(0.5 * (X + X.T)).max())


@dataclass
class CertificateCheck:
    passed: bool
    points: int
    worst_margin: float | None  # the largest (least negative) margin seen
    failed_at: float | None  # first gamma where it failed

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "points": self.points,
            "worst_margin": self.worst_margin,
            "failed_at": self.failed_at,
        }


def check_certificate(
    cache: ClosedLoopGrid,
    sigma: Sequence[float],
    S: np.ndarray | None,
    bound: float,
    tol: float,
) -> CertificateCheck:
    """Check ``V_gamma = x'(P_gamma + S)x`` against eq:relaxed_dec for gamma in (bound, 1]:
    the scan grid above ``bound`` plus ``bound + (1 - bound){1e-4, 1e-3, 1e-2}``."""
    gammas = sorted(
        {bound + (1.0 - bound) * t for t in (1e-4, 1e-3, 1e-2)}
        | {float(g) for g in cache.grid if g > bound}
    )
    gammas = [g for g in gammas if bound < g <= 1.0]
    worst = -math.inf
    for g in gammas:
        cl = cache.at(g)
        margin = decrease_margin(cl, sigma, S)
        worst = max(worst, margin)
        if not margin < -tol or not cl.rho < 1.0:
            return CertificateCheck(False, len(gammas), _finite(worst), g)
    return CertificateCheck(True, len(gammas), _finite(worst), None)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class ValueFunctionMethod:
    """Section 7: is ``J_gamma`` (residual 0) a generalized Lyapunov function for sigma?

    Precomputes ``H_i(gamma) = L^{-1}(F^i)'P_gamma F^i L^{-T}`` on the grid (``[N+1, M, n, n]``)
    so that the margin for any sigma is ``lambda_max(sum_i w_i H_i - I)``.
    """

    def __init__(self, cache: ClosedLoopGrid, max_M: int, tol: float):
        self.cache = cache
        self.tol = tol
        n = cache.sys.n
        self.H = np.full((len(cache.grid), max_M, n, n), np.nan)
        self.pd = np.zeros(len(cache.grid), dtype=bool)
        self.rho = np.array([cl.rho for cl in cache.loops])
        for k, cl in enumerate(cache.loops):
            try:
                Li = np.linalg.inv(np.linalg.cholesky(0.5 * (cl.P + cl.P.T)))
            except np.linalg.LinAlgError:
                continue
            self.pd[k] = True
            Fi = np.eye(n)
            for i in range(max_M):
                Fi = cl.F @ Fi
                X = Li @ (Fi.T @ cl.P @ Fi) @ Li.T
                self.H[k, i] = 0.5 * (X + X.T)

    def grid_margins(self, sigma: Sequence[float]) -> np.ndarray:
        """``decrease_margin`` at every grid gamma (``[N+1]``; +inf where not usable)."""
        w = _weights(sigma)
        M = len(w)
        G = np.einsum("i,kiab->kab", w, self.H[:, :M]) - np.eye(self.H.shape[-1])
        lam = np.full(len(self.pd), np.inf)
        lam[self.pd] = np.linalg.eigvalsh(G[self.pd]).max(axis=-1)
        lam[~(self.rho < 1.0)] = np.inf
        return lam

    def grid_passes(self, sigma: Sequence[float]) -> np.ndarray:
        return self.grid_margins(sigma) < -self.tol

    def approx_threshold(self, sigma: Sequence[float]) -> float:
        """Cheap estimate for the sigma search: grid scan, the zero of the margin
        interpolated linearly in the last bracket (2.0 when it fails at gamma = 1).
        Reported bounds always come from :meth:`threshold`."""
        lam = self.grid_margins(sigma)
        ok = lam < -self.tol
        if not ok[-1]:
            return 2.0
        fail = np.flatnonzero(~ok)
        if len(fail) == 0:
            return 0.0
        j = int(fail[-1])
        g0, g1 = float(self.cache.grid[j]), float(self.cache.grid[j + 1])
        m0, m1 = lam[j], lam[j + 1]
        if not math.isfinite(m0):
            return g1
        t = min(1.0, max(0.0, (m0 + self.tol) / (m0 - m1)))
        return g0 + t * (g1 - g0)

    def threshold(self, sigma: Sequence[float], tol: float) -> Threshold:
        def passes(g: float) -> bool:
            cl = self.cache.at(g)
            return cl.rho < 1.0 and decrease_margin(cl, sigma) < -self.tol

        return scan_threshold(passes, self.cache.grid, tol, known=self.grid_passes(sigma))


# ----------------------------------------------------------------------------------------
# 4. LMIs (cvxpy): published (as printed / elementwise), corrected per-step, sound
# ----------------------------------------------------------------------------------------

_ALPHA_CAP = 1e6  # caps the objective of an unbounded (printed) problem: bound ~ 1e-6


@dataclass
class LMIResult:
    """``gamma_bound``: the certified "gamma > b" (None: certifies nothing in (0, 1));
    ``S0``: the residual ``S_0/varpi [n, n]`` in the units of Q (None if not solved)."""

    gamma_bound: float | None
    S0: np.ndarray | None
    alpha: float | None
    status: str
    unbounded: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    solver: str | None = None  # the solver whose answer this is
    failures: list[str] = field(default_factory=list)  # "SOLVER: reason" of those that failed


@dataclass
class SolveInfo:
    """Outcome of :meth:`LMIBank._solve`: the status, the solver that produced it, and
    one ``"SOLVER: reason"`` line per solver tried before it."""

    status: str
    solver: str
    failures: list[str]


# Fallback order of the SDP solvers (section 8: whichever solves, only the re-derived alpha
# and the closed-loop check are trusted). Installed conic solvers cvxpy lists with PSD
# support that are not named here follow, alphabetically.
SDP_SOLVER_ORDER: tuple[str, ...] = ("CLARABEL", "SCS", "MOSEK", "CVXOPT", "SDPA", "COPT")
# cvxpy runs SCS for up to 1e6 iterations; on the printed (unbounded) LMIs that is ~40 s
# for 3 states. A capped run ends "optimal_inaccurate", which the checks handle.
_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {"SCS": {"max_iters": 20_000}}


def _accepts_psd(name: str) -> bool:
    """Does cvxpy's conic interface of solver ``name`` take PSD constraints?"""
    try:
        from cvxpy.reductions.solvers.defines import SOLVER_MAP_CONIC

        kinds = SOLVER_MAP_CONIC[name].SUPPORTED_CONSTRAINTS
    except (ImportError, KeyError, AttributeError):
        return False
    return any(getattr(k, "__name__", "") in ("PSD", "SvecPSD") for k in kinds)


def sdp_solvers() -> list[str]:
    """Installed SDP-capable cvxpy solvers in fallback order (``SDP_SOLVER_ORDER`` first)."""
    import cvxpy as cp

    installed = set(cp.installed_solvers())
    known = [s for s in SDP_SOLVER_ORDER if s in installed]
    extra = sorted(s for s in installed - set(known) if _accepts_psd(s))
    return known + extra


def pick_solver(name: str) -> str:
    """The first solver to try: ``auto`` -> the first of :func:`sdp_solvers` (CLARABEL);
    a named solver must be installed and accept SDPs."""
    avail = sdp_solvers()
    if name == "auto":
        if avail:
            return avail[0]
        raise UserError("no SDP solver is installed for cvxpy", where="solver")
    if name not in avail:
        raise UserError(
            f"{name} is not an installed SDP solver for cvxpy "
            f"(installed: {', '.join(avail) or 'none'})",
            where="solver",
        )
    return name


def _root_a(w: np.ndarray, rhs: float) -> float | None:
    """Root in (0, 1) of ``a(g) = sum_i w_i g^{-i} = rhs`` (a is decreasing); None when
    ``a(1) >= rhs`` (nothing certified in (0, 1)). Bisection on the sign of the polynomial
    ``g^M (a(g) - rhs) = sum_i w_i g^{M-i} - rhs g^M`` (no overflow for large M)."""
    if float(w.sum()) >= rhs:
        return None
    M = len(w)

    def above(g: float) -> bool:  # a(g) > rhs
        return float(sum(wi * g ** (M - i - 1) for i, wi in enumerate(w))) - rhs * g**M > 0

    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if above(mid):
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15:
            break
    return hi


class LMIBank:
    """The SDPs of this module for one system, compiled once per (kind, M) with cvxpy
    Parameters (DPP) and re-solved for each sigma.

    Data are scaled by ``||P||`` (the LMIs are homogeneous, see section 3); ``varpi = 1``.
    """

    def __init__(self, sys: LQRSystemData, solver: str, order: Sequence[str] | None = None):
        """``solver`` is tried first, then the rest of ``order`` (default :func:`sdp_solvers`)."""
        self.sys = sys
        self.solver = solver
        rest = sdp_solvers() if order is None else list(order)
        self.order = [solver] + [s for s in rest if s != solver]
        self.scale = float(np.linalg.norm(sys.P, 2)) or 1.0
        self.Qn = sys.Q / self.scale
        self.Rn = sys.R / self.scale
        self.Pn = sys.P / self.scale
        self._problems: dict[tuple[str, int], tuple[Any, dict[str, Any]]] = {}
        self.solves = 0

    # -- helpers --------------------------------------------------------------------------
    def _solve(
        self, prob: Any, what: str, infeasible_ok: bool = False, fallback: bool = True
    ) -> SolveInfo:
        """Solve with ``self.order[0]``, then (``fallback``) each other solver of
        ``self.order`` until one returns a usable status. An infeasible problem is a
        result only when ``infeasible_ok`` (a certificate that does not exist). When none
        succeeds: LQRSolverError naming ``what`` and every solver's reason (status unknown).
        No answer is trusted here: the callers re-derive alpha and check on the closed loop.
        """
        failures: list[str] = []
        for name in self.order if fallback else self.order[:1]:
            try:
                status = self._solve_with(prob, name, infeasible_ok)
            except LQRSolverError as err:
                failures.append(f"{name}: {err}")
                continue
            return SolveInfo(status, name, failures)
        raise LQRSolverError(f"no solver solved {what} ({'; '.join(failures)})", failures)

    def _solve_with(self, prob: Any, name: str, infeasible_ok: bool) -> str:
        """One solver; its failure is LQRSolverError with a one-line reason."""
        import cvxpy as cp

        self.solves += 1
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "may be inaccurate": the status says so
                prob.solve(solver=name, **_SOLVER_OPTIONS.get(name, {}))
        except cp.error.SolverError as err:
            raise LQRSolverError(_one_line(str(err))) from None
        except Exception as err:  # noqa: BLE001 - any backend failure is "unknown"
            raise LQRSolverError(_one_line(f"{type(err).__name__}: {err}")) from None
        status = str(prob.status)
        if infeasible_ok and status in ("infeasible", "infeasible_inaccurate"):
            return status
        if status not in ("optimal", "optimal_inaccurate"):
            raise LQRSolverError(f"returned status {status!r}")
        return status

    def _blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, m = self.sys.n, self.sys.m
        AB = np.hstack([self.sys.A, self.sys.B])
        Ix = np.hstack([np.eye(n), np.zeros((n, m))])
        Iu = np.hstack([np.zeros((m, n)), np.eye(m)])
        return AB, Ix, Iu

    # -- printed Theorem 4.4 (and 3.2 at M = 1) -------------------------------------------
    def _build_published(self, M: int, elementwise: bool) -> tuple[Any, dict[str, Any]]:
        import cvxpy as cp

        n = self.sys.n
        AB, Ix, Iu = self._blocks()
        w = cp.Parameter(M, nonneg=True)
        S = [cp.Variable((n, n), symmetric=True) for _ in range(M + 1)]
        alpha = cp.Variable(M, nonneg=True)
        s = cp.Variable(nonneg=True)
        Qn, Rn, Pn = self.Qn, self.Rn, self.Pn
        cons = [Si >> 0 for Si in S]
        top = AB.T @ S[0] @ AB
        for i in range(M):
            # eq:lmi_initial_step (i = 0) and eq:lmi_future_steps (i >= 1), varpi = 1
            D = (S[0] - S[1] + Qn) if i == 0 else (S[i + 1] + Qn)
            blk = w[i] * top - Ix.T @ D @ Ix - Iu.T @ Rn @ Iu
            blk = 0.5 * (blk + blk.T)
            cons.append(blk <= 0 if elementwise else blk << 0)
            # eq:lmi_are_comparison
            cmp = alpha[i] * Pn - S[i + 1]
            cons.append(cmp <= 0 if elementwise else cmp << 0)
        # eq:gamma_condition: 1/s >= sigma_1/(M(1 + alpha_1)), sigma_i/(M alpha_i)
        cons.append(1 + alpha[0] >= w[0] * s)
        cons += [alpha[i] >= w[i] * s for i in range(1, M)]
        cons.append(s <= _ALPHA_CAP)
        prob = cp.Problem(cp.Maximize(s), cons)
        return prob, {"w": w, "S0": S[0], "alpha": alpha, "s": s}

    def published(
        self, sigma: Sequence[float], mode: str = "published", fallback: bool = True
    ) -> LMIResult:
        """Theorem 4.4 exactly as printed: ``mode="published"`` (PSD constraints) or
        ``"published-elementwise"`` (entrywise constraints, as the authors' code).
        ``fallback``: try the other solvers of ``order`` when the first fails."""
        if mode not in ("published", "published-elementwise"):
            raise ValueError(f"unknown mode {mode!r}")
        M = len(sigma)
        key = (mode, M)
        if key not in self._problems:
            self._problems[key] = self._build_published(M, mode == "published-elementwise")
        prob, v = self._problems[key]
        v["w"].value = _weights(sigma)
        # entrywise constraints can be infeasible (e.g. Q with a negative entry): then the
        # elementwise reading certifies nothing; the PSD problems are feasible at S = 0.
        ew = mode == "published-elementwise"
        info = self._solve(prob, f"Theorem 4.4 LMIs ({mode}, M={M})", ew, fallback)
        if info.status.startswith("infeasible"):
            return LMIResult(
                None, None, None, info.status, solver=info.solver, failures=info.failures
            )
        s = float(v["s"].value)
        unbounded = s >= _ALPHA_CAP * (1 - 1e-6)
        bound = 0.0 if unbounded else (1.0 / s if s > 0 else None)
        if bound is not None and bound >= 1.0:
            bound = None
        return LMIResult(
            bound,
            self.scale * np.asarray(v["S0"].value),
            float(v["alpha"].value[0]),
            info.status,
            unbounded,
            solver=info.solver,
            failures=info.failures,
        )

    # -- corrected per-step (section 5) ---------------------------------------------------
    def _build_per_step(self, M: int) -> tuple[Any, dict[str, Any]]:
        import cvxpy as cp

        n = self.sys.n
        AB, Ix, Iu = self._blocks()
        w = cp.Parameter(M, nonneg=True)
        S = [cp.Variable((n, n), symmetric=True) for _ in range(M + 1)]
        alpha = cp.Variable(M, nonneg=True)
        s = cp.Variable(nonneg=True)
        cost = Ix.T @ self.Qn @ Ix + Iu.T @ self.Rn @ Iu
        top = AB.T @ S[0] @ AB
        cons = [Si >> 0 for Si in S]
        for i in range(M):
            if i == 0:
                blk = w[0] * (top - cost) - Ix.T @ (S[0] - S[1]) @ Ix
            else:
                blk = w[i] * (top - cost) + Ix.T @ S[i + 1] @ Ix
            cons.append(0.5 * (blk + blk.T) << 0)
            cons.append(S[i + 1] - alpha[i] * self.Pn >> 0)
        cons.append(1 + alpha[0] >= w[0] * s)
        cons += [alpha[i] >= w[i] * s for i in range(1, M)]
        cons.append(s <= _ALPHA_CAP)
        return cp.Problem(cp.Maximize(s), cons), {"w": w, "S0": S[0], "alpha": alpha, "s": s}

    def corrected_per_step(self, sigma: Sequence[float], fallback: bool = True) -> LMIResult:
        """Section 5: Theorem 4.4 with defects (a)-(c) fixed in its per-step structure."""
        M = len(sigma)
        key = ("per-step", M)
        if key not in self._problems:
            self._problems[key] = self._build_per_step(M)
        prob, v = self._problems[key]
        v["w"].value = _weights(sigma)
        info = self._solve(prob, f"corrected per-step LMIs (M={M})", fallback=fallback)
        s = float(v["s"].value)
        bound = 1.0 / s if s > 0 else None
        if bound is not None and bound >= 1.0 - 1e-7:
            bound = None  # certifies nothing in (0, 1): the Proposition of section 5
        S0 = self.scale * np.asarray(v["S0"].value)
        return LMIResult(bound, S0, None, info.status, solver=info.solver, failures=info.failures)

    # -- sound, telescoped (section 6) ----------------------------------------------------
    def _stacked(self, M: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """``Phi_i [n, n+Mm]`` (``x_i = Phi_i z``, i = 0..M) and the stage-cost matrices
        ``L_j = Phi_j'Q Phi_j + E_j'R E_j`` (scaled data), for ``z = [x_0; u_0; ...]``."""
        n, m = self.sys.n, self.sys.m
        N = n + M * m
        Phi = [np.hstack([np.eye(n), np.zeros((n, M * m))])]
        cost = []
        for j in range(M):
            Ej = np.zeros((m, N))
            Ej[:, n + j * m : n + (j + 1) * m] = np.eye(m)
            cost.append(Phi[j].T @ self.Qn @ Phi[j] + Ej.T @ self.Rn @ Ej)
            Phi.append(self.sys.A @ Phi[-1] + self.sys.B @ Ej)
        return Phi, cost

    def _build_sound(self, M: int) -> tuple[Any, dict[str, Any]]:
        import cvxpy as cp

        n = self.sys.n
        Phi, cost = self._stacked(M)
        w = cp.Parameter(M, nonneg=True)
        c = cp.Parameter(M, nonneg=True)
        S0 = cp.Variable((n, n), symmetric=True)
        S1 = cp.Variable((n, n), symmetric=True)
        alpha = cp.Variable(nonneg=True)
        expr = -Phi[0].T @ (S0 - S1) @ Phi[0]
        for i in range(1, M + 1):
            expr = expr + w[i - 1] * (Phi[i].T @ S0 @ Phi[i])
        for j in range(M):
            expr = expr - c[j] * cost[j]
        cons = [0.5 * (expr + expr.T) << 0, S0 >> 0, S1 - alpha * self.Pn >> 0]
        cons.append(alpha <= _ALPHA_CAP)
        return cp.Problem(cp.Maximize(alpha), cons), {"w": w, "c": c, "S0": S0, "alpha": alpha}

    def sound(self, sigma: Sequence[float], fallback: bool = True) -> LMIResult:
        """Section 6: the telescoped multi-step LMI; ``M = 1`` is Theorem 3.2, and so is
        ``sigma = (M, 0, ..., 0)`` (``c = (1, 0, ...)``: only the ``[x_0; u_0]`` block is
        non-zero, and it is eq:lmi_1step; ``a(g) = 1/g``)."""
        M = len(sigma)
        key = ("sound", M)
        if key not in self._problems:
            self._problems[key] = self._build_sound(M)
        prob, v = self._problems[key]
        w = _weights(sigma)
        v["w"].value = w
        v["c"].value = np.array([w[j:].sum() for j in range(M)])  # c_j = (1/M) sum_{i>j} sigma_i
        info = self._solve(prob, f"sound multi-step LMI (M={M})", fallback=fallback)
        S0n = np.asarray(v["S0"].value)
        alpha_solver = max(0.0, float(v["alpha"].value))
        alpha = min(alpha_solver, self.verified_alpha(sigma, S0n))
        bound = _root_a(w, 1.0 + alpha)
        return LMIResult(
            bound,
            self.scale * _psd_part(S0n),
            alpha,
            info.status,
            extra={"alpha_solver": alpha_solver},
            solver=info.solver,
            failures=info.failures,
        )

    def verified_alpha(self, sigma: Sequence[float], S0n: np.ndarray) -> float:
        """Section 6 LMI re-derived without the solver: for the given residual (PSD part
        of ``S0n``, scaled units) the largest ``S_1`` is a Schur complement and the largest
        ``alpha`` a generalized eigenvalue against ``P``. 0 when the LMI fails (or P is
        singular, where the closed-loop check alone decides)."""
        M = len(sigma)
        w = _weights(sigma)
        c = np.array([w[j:].sum() for j in range(M)])
        S0 = _psd_part(S0n)
        Phi, cost = self._stacked(M)
        n = self.sys.n
        X = Phi[0].T @ S0 @ Phi[0]
        for i in range(1, M + 1):
            X = X - w[i - 1] * (Phi[i].T @ S0 @ Phi[i])
        for j in range(M):
            X = X + c[j] * cost[j]
        X = 0.5 * (X + X.T)
        tol = 1e-11 * max(1.0, float(np.abs(X).max()))
        Xxx, Xxu, Xuu = X[:n, :n], X[:n, n:], X[n:, n:]
        lam, V = np.linalg.eigh(Xuu)
        if lam.size and lam.min() < -tol:
            return 0.0
        keep = lam > tol
        C = Xxu @ V  # coupling of x0 with each eigen-direction of the inputs
        if np.any(np.abs(C[:, ~keep]) > 1e-7 * max(1.0, float(np.abs(X).max()))):
            return 0.0
        S1 = Xxx - (C[:, keep] / lam[keep]) @ C[:, keep].T
        try:
            Li = np.linalg.inv(np.linalg.cholesky(self.Pn))
        except np.linalg.LinAlgError:
            return math.inf  # P singular: no independent alpha; the closed-loop check decides
        G = Li @ S1 @ Li.T
        return max(0.0, float(np.linalg.eigvalsh(0.5 * (G + G.T)).min()))


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _psd_part(S: np.ndarray) -> np.ndarray:
    """The nearest PSD matrix (negative eigenvalues of a solver's answer set to 0)."""
    S = 0.5 * (S + S.T)
    lam, V = np.linalg.eigh(S)
    return (V * np.maximum(lam, 0.0)) @ V.T


# ----------------------------------------------------------------------------------------
# 5. sigma search (Remark 4.5)
# ----------------------------------------------------------------------------------------


def simplex_grid(M: int, points: int) -> list[list[float]]:
    """Weights on ``{sigma >= 0, sum sigma = M}`` with ``points`` values per axis (M <= 3)."""
    g = points - 1
    if M == 1:
        return [[1.0]]
    if M == 2:
        return [[M * i / g, M * (g - i) / g] for i in range(g + 1)]
    if M == 3:
        return [
            [M * i / g, M * j / g, M * (g - i - j) / g]
            for i in range(g + 1)
            for j in range(g + 1 - i)
        ]
    raise ValueError("simplex_grid is for M <= 3")


def _check_deadline(deadline: float | None) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise LQRTimeout("timeout")


def search_sigma(
    objective: Callable[[list[float]], float],
    M: int,
    *,
    grid: int,
    samples: int,
    refine: int,
    rng: np.random.Generator,
    progress: bool = False,
    desc: str = "sigma search",
    deadline: float | None = None,
) -> tuple[list[float], float, int]:
    """Minimise ``objective(sigma)`` over ``{sigma >= 0, sum = M}`` (Remark 4.5).

    Candidates: a grid for ``M <= 3``; otherwise ``(M, 0, ..., 0)``, ``(1, ..., 1)``, the
    two-step profiles ``(M - t) e_1 + t e_k`` and ``samples`` Dirichlet draws (half of them
    sparse). Then up to ``refine`` evaluations of a pattern search: move ``step`` of weight
    from one step to another, over all ordered pairs in random order, halving ``step``
    after a sweep without improvement. Returns ``(sigma, value, evaluations)``.
    """
    from tqdm import tqdm

    if M == 1:
        return [1.0], objective([1.0]), 1
    if M <= 3:
        cands = simplex_grid(M, grid)
        step = M / (grid - 1) / 2
    else:
        cands = [[float(M)] + [0.0] * (M - 1), [1.0] * M]
        for k in range(1, M):
            for t in (0.25, 0.5, 1.0):
                c = [float(M) - t] + [0.0] * (M - 1)
                c[k] = t
                cands.append(c)
        half = samples // 2
        cands += (rng.dirichlet(np.ones(M), size=samples - half) * M).tolist()
        cands += (rng.dirichlet(np.full(M, 0.3), size=half) * M).tolist()
        step = 0.25
    best_s, best_v = None, math.inf
    evals = 0
    bar = tqdm(total=len(cands) + refine, desc=desc, disable=not progress, leave=False)
    try:
        for s in cands:
            _check_deadline(deadline)
            v = objective(list(s))
            evals += 1
            bar.update()
            if v < best_v:
                best_s, best_v = list(s), v
        budget = refine
        pairs = [(i, j) for i in range(M) for j in range(M) if i != j]
        while budget > 0 and step > 1e-4:
            improved = False
            for idx in rng.permutation(len(pairs)):
                i, j = pairs[idx]
                delta = min(step, best_s[j])
                if delta <= 1e-12:
                    continue
                if budget <= 0:
                    break
                _check_deadline(deadline)
                s = list(best_s)
                s[i] += delta
                s[j] -= delta
                v = objective(s)
                evals += 1
                budget -= 1
                bar.update()
                if v < best_v - 1e-12:
                    best_s, best_v, improved = s, v, True
            if not improved:
                step /= 2
    finally:
        bar.close()
    return best_s, best_v, evals


# ----------------------------------------------------------------------------------------
# 6. the runner
# ----------------------------------------------------------------------------------------

METHODS = {
    "gamma_star": "exact threshold: inf of the gamma-interval ending at 1 with rho(F_gamma) < 1",
    "one_step.gamma_bound": "Theorem 3.2 (eq:lmi_1step), PSD constraints, checked on the closed loop",
    "published_gamma_bound": "Theorem 4.4 exactly as printed, PSD constraints (NOT sound in general)",
    "published_elementwise_gamma_bound": "Theorem 4.4 as printed with entrywise constraints "
    "(the authors' code; reproduces the published curve)",
    "published_sound": "published bound >= gamma_star and its certificate passes the closed-loop check",
    "sound_gamma_bound": "corrected Theorem 4.4 (telescoped gamma-free LMI, lyapverify.lqr "
    "section 6), checked on the closed loop; null = certifies nothing",
    "corrected_per_step_gamma_bound": "Theorem 4.4 with its defects fixed in its per-step "
    "structure; provably never better than M=1 (section 5)",
    "value_function_gamma_bound": "J_gamma alone as generalized Lyapunov function, checked per "
    "gamma on the exact closed loop (scan + bisection)",
}


def _clamp_to_star(
    bound: float | None, star: float | None, tol: float
) -> tuple[float | None, str | None]:
    """Section 8: no sound bound below gamma* (beyond bisection resolution)."""
    if bound is None or star is None:
        return bound, None
    if bound >= star:
        return bound, None
    if star - bound <= 10 * tol:
        return star, None
    return None, f"bound {bound:.6g} below gamma_star {star:.6g}: refused"


@dataclass
class _SolverLog:
    """Per report entry: the solver whose answer each LMI family uses (None: no solver
    solved it), the ``"SOLVER: reason"`` lines of those that failed, the errors, and the
    sigma search's candidates that needed a fallback or were solved by none."""

    solvers: dict[str, str | None] = field(default_factory=dict)
    failures: dict[str, list[str]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    search: dict[str, dict[str, int]] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)  # why a family has no answer

    def attempt(
        self, key: str, fn: Callable[..., LMIResult], *args: Any, fatal: bool = True
    ) -> LMIResult | None:
        """``fn(*args)``, or None when no solver solved it (an error when ``fatal``)."""
        try:
            res = fn(*args)
        except LQRSolverError as err:
            self.solvers[key] = None
            self.failures[key] = err.failures or [str(err)]
            self.messages[key] = str(err)
            if fatal:
                self.errors.append(f"{key}: {err}")
            return None
        self.solvers[key] = res.solver
        if res.failures:
            self.failures[key] = res.failures
        return res

    def use(self, key: str, res: LMIResult) -> None:
        """Family ``key`` reports ``res`` (solved elsewhere): its solver and failures."""
        self.solvers[key] = res.solver
        self.failures.pop(key, None)
        self.messages.pop(key, None)
        if res.failures:
            self.failures[key] = list(res.failures)

    def reason(self, key: str) -> str:
        return self.messages.get(key, "no solver solved it")

    def count_search(self, key: str, what: str) -> None:
        counts = self.search.setdefault(key, {"fallback": 0, "unsolved": 0})
        counts[what] += 1

    def write(self, out: dict[str, Any]) -> None:
        out["solvers"] = dict(self.solvers)
        if self.failures:
            out["solver_failures"] = {k: list(v) for k, v in self.failures.items()}
        if self.search:
            out["search_solver_failures"] = self.search
        if self.errors:
            out["error"] = "; ".join(self.errors)


class _Runner:
    def __init__(self, spec: Any, ctx: Any):
        self.spec = spec
        self.ctx = ctx
        timeout = ctx.timeout if ctx.timeout is not None else spec.timeout
        self.deadline = time.monotonic() + timeout if timeout else None
        self.seed = ctx.seed if ctx.seed is not None else spec.search.seed
        self.progress = bool(getattr(ctx, "progress", False))
        self.sys = LQRSystemData.from_arrays(*spec.system.arrays())
        self.solver = pick_solver(spec.solver)
        self.bank = LMIBank(self.sys, self.solver)
        self.cache = ClosedLoopGrid(self.sys, gamma_grid(spec.gamma_grid), self.deadline)
        max_M = max([1] + [e.M for e in spec.multi_step])
        self.vf = ValueFunctionMethod(self.cache, max_M, spec.check_tol)
        self.star: float | None = None
        self.one_step_res: LMIResult | None = None

    def checked(self, res: LMIResult, sigma: Sequence[float]) -> tuple[float | None, dict]:
        """Closed-loop check of an LMI certificate (section 8) -> (bound or None, check)."""
        if res.gamma_bound is None or res.S0 is None:
            return None, {"passed": None, "reason": "certifies nothing in (0, 1)"}
        chk = check_certificate(self.cache, sigma, res.S0, res.gamma_bound, self.spec.check_tol)
        out = chk.as_dict()
        bound = res.gamma_bound if chk.passed else None
        bound, reason = _clamp_to_star(bound, self.star, self.spec.gamma_tol)
        if reason:
            out["passed"], out["reason"] = False, reason
        return bound, out

    def value_function(self, sigma: Sequence[float], tol: float) -> Threshold:
        return self.vf.threshold(sigma, tol)

    def _vf_objective(self, sigma: list[float]) -> float:
        return self.vf.approx_threshold(sigma)

    def _lmi_objective(self, fn: Callable[..., LMIResult], key: str, log: _SolverLog) -> Callable:
        """The sigma search's objective: the LMI bound, 2.0 when it certifies nothing or no
        solver solved it (counted in ``log``, never an error: other sigmas remain)."""

        def obj(sigma: list[float]) -> float:
            try:
                res = fn(sigma)
            except LQRSolverError:
                log.count_search(key, "unsolved")
                return 2.0
            if res.failures:
                log.count_search(key, "fallback")
            return res.gamma_bound if res.gamma_bound is not None else 2.0

        return obj

    def _search(self, objective: Callable, M: int, desc: str, offset: int) -> list[float]:
        cfg = self.spec.search
        rng = np.random.default_rng([self.seed, M, offset])
        s, _, _ = search_sigma(
            objective,
            M,
            grid=cfg.grid,
            samples=cfg.samples,
            refine=cfg.refine,
            rng=rng,
            progress=self.progress,
            desc=desc,
            deadline=self.deadline,
        )
        return s

    def _value_function_entry(self, e: Any, search: bool) -> dict[str, Any]:
        """Section 7 for one entry: no LMI, so no solver failure."""
        M = e.M
        if search:
            sigma = self._search(self._vf_objective, M, f"M={M} value function", 2)
        else:
            sigma = list(e.sigma)
        thr = self.value_function(sigma, self.spec.gamma_tol)
        bound, reason = _clamp_to_star(thr.value, self.star, self.spec.gamma_tol)
        out: dict[str, Any] = {
            "value_function_sigma": sigma,
            "value_function_gamma_bound": bound,
            **thr.as_dict("value_function_"),
        }
        if reason:
            out["value_function_refused"] = reason
        return out

    def _published_entry(
        self, out: dict[str, Any], sigma: list[float], log: _SolverLog
    ) -> list[LMIResult | None]:
        """Printed Theorem 4.4 (PSD and entrywise), its soundness against gamma* and the
        closed-loop check. Null fields (and an error) when no solver solved it."""
        pub = log.attempt("published", self.bank.published, sigma)
        ew = log.attempt(
            "published_elementwise", self.bank.published, sigma, "published-elementwise"
        )
        out["published_sigma"] = sigma
        out["published_gamma_bound"] = pub.gamma_bound if pub else None
        out["published_elementwise_gamma_bound"] = ew.gamma_bound if ew else None
        if pub is None:
            out["published_below_gamma_star"] = None
            out["published_check"] = {"passed": None, "reason": "not computed: no solver solved it"}
            out["published_sound"] = None
        elif pub.gamma_bound is not None:
            chk = check_certificate(self.cache, sigma, pub.S0, pub.gamma_bound, self.spec.check_tol)
            below = self.star is not None and pub.gamma_bound < self.star - 10 * self.spec.gamma_tol
            out["published_below_gamma_star"] = below
            out["published_check"] = chk.as_dict()
            out["published_sound"] = (not below) and chk.passed
        else:
            out["published_below_gamma_star"] = False
            out["published_check"] = {"passed": None, "reason": "certifies nothing in (0, 1)"}
            out["published_sound"] = True  # claims nothing, so nothing false
        return [pub, ew]

    def _sound_entry(
        self, out: dict[str, Any], sigma: list[float], search: bool, log: _SolverLog
    ) -> LMIResult | None:
        """Section 6 for one entry. With ``sigma: search`` the better checked bound of the
        searched sigma and ``(M, 0, ..., 0)`` is reported; the latter is Theorem 3.2
        (``LMIBank.sound``), so its certificate is the one-step one, re-checked with these
        weights: a searched bound is never worse than Theorem 3.2."""
        M = len(sigma)
        res = log.attempt("sound", self.bank.sound, sigma, fatal=not search)
        bound, chk = self._checked_or_missing(res, sigma)
        source = "search" if search else "given"
        one = self.one_step_res
        if search and one is not None:
            e1 = [float(M)] + [0.0] * (M - 1)
            b1, chk1 = self.checked(one, e1)
            if b1 is not None and (bound is None or b1 < bound):
                if res is None:  # the searched sigma was a candidate no solver solved
                    log.count_search("sound", "unsolved")
                sigma, res, bound, chk, source = e1, one, b1, chk1, "theorem_3_1"
                log.use("sound", one)
        if res is None and search:  # the searched sigma unsolved, Theorem 3.2 no better
            log.errors.append(f"sound: {log.reason('sound')}")
        out["sigma"] = sigma
        out["sigma_source"] = source
        out["sound_gamma_bound"], out["sound_check"] = bound, chk
        out["sound_lmi_gamma_bound"] = res.gamma_bound if res else None
        out["sound_alpha"] = res.alpha if res else None
        return res

    def _checked_or_missing(
        self, res: LMIResult | None, sigma: Sequence[float]
    ) -> tuple[float | None, dict]:
        if res is None:
            return None, {"passed": None, "reason": "not computed: no solver solved it"}
        return self.checked(res, sigma)

    def entry(self, e: Any) -> dict[str, Any]:
        """One ``multi_step`` entry. Each LMI family is solved (with solver fallback) on
        its own: a family no solver solves is null, named in ``error``; the rest stand."""
        M = e.M
        search = e.sigma == "search"
        out: dict[str, Any] = {"M": M, "sigma_mode": "search" if search else "given"}
        vf_out = self._value_function_entry(e, search)
        log = _SolverLog()
        if search:
            pub_obj = self._lmi_objective(self.bank.published, "published", log)
            pub_sigma = self._search(pub_obj, M, f"M={M} published", 0)
            snd_obj = self._lmi_objective(self.bank.sound, "sound", log)
            sound_sigma = self._search(snd_obj, M, f"M={M} sound", 1)
        else:
            pub_sigma = sound_sigma = list(e.sigma)
        results = self._published_entry(out, pub_sigma, log)
        results.append(self._sound_entry(out, sound_sigma, search, log))
        per = log.attempt("corrected_per_step", self.bank.corrected_per_step, out["sigma"])
        out["corrected_per_step_gamma_bound"] = self.checked(per, out["sigma"])[0] if per else None
        out["solver_status"] = sorted({r.status for r in [*results, per] if r is not None})
        log.write(out)
        out.update(vf_out)
        return out

    def one_step(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        log = _SolverLog()
        res = log.attempt("one_step", self.bank.sound, [1.0])  # = eq:lmi_1step (section 6, M = 1)
        self.one_step_res = res
        if res is not None:
            out["gamma_bound"], out["check"] = self.checked(res, [1.0])
            out["lmi_gamma_bound"] = res.gamma_bound
            out["alpha"] = res.alpha
            out["solver_status"] = res.status
        else:
            out["gamma_bound"] = None
        log.write(out)
        thr = self.value_function([1.0], self.spec.gamma_tol)
        out["value_function_gamma_bound"], reason = _clamp_to_star(
            thr.value, self.star, self.spec.gamma_tol
        )
        out.update(thr.as_dict("value_function_"))
        if reason:
            out["value_function_refused"] = reason
        return out

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        rep: dict[str, Any] = {
            "status": "certified",
            "solver": self.solver,
            "solver_order": list(self.bank.order),
            "dtype": "float64",
            "seed": self.seed,
            "gamma_grid": self.spec.gamma_grid,
        }
        thr = gamma_star(self.sys, self.cache, self.spec.gamma_tol)
        self.star = thr.value
        rep["gamma_star"] = thr.value
        rep.update(thr.as_dict("gamma_star_"))
        if thr.value is not None:
            d = max(1e-6, 10 * self.spec.gamma_tol)
            above = min(1.0, thr.value + d)
            rep["gamma_star_check"] = {
                "gamma_above": above,
                "rho_above": closed_loop(self.sys, above).rho,
                "gamma_below": max(0.0, thr.value - d) if thr.value > 0 else None,
                "rho_below": closed_loop(self.sys, thr.value - d).rho
                if thr.value - d > 0
                else None,
            }
        errors: list[str] = []
        try:
            rep["one_step"] = self.one_step()
            if "error" in rep["one_step"]:
                errors.append(rep["one_step"]["error"])
            rep["multi_step"] = []
            for e in self.spec.multi_step:
                _check_deadline(self.deadline)
                ent = self.entry(e)
                if "error" in ent:
                    errors.append(ent["error"])
                rep["multi_step"].append(ent)
        except LQRTimeout:
            errors.append("timeout: the run's deadline passed; finished entries are reported")
            rep.setdefault("one_step", {"gamma_bound": None})
            rep.setdefault("multi_step", [])
        if thr.value is None:
            errors.append("the closed loop is not stable at gamma = 1 on the grid")
        if errors:
            rep["status"] = "unknown"
            rep["message"] = "; ".join(errors)
        rep["methods"] = METHODS
        rep["lmi_solves"] = self.bank.solves
        rep["timing"] = {"lqr_s": time.perf_counter() - t0}
        return rep


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.4f}"
    return v


def _fmt_sigma(sig: Any) -> str:
    if not sig:
        return "-"
    return "(" + ", ".join(f"{x:.3g}" for x in sig) + ")"


def format_report_table(rep: dict[str, Any]) -> str:
    """The terminal table of an lqr report: one row per (entry, method)."""
    from lyapverify.report import format_table

    one = rep.get("one_step") or {}
    star = rep.get("gamma_star")
    rows: list[list[Any]] = [
        ["-", "gamma* (exact closed loop)", "", _fmt(star), _star_note(rep)],
        ["1", "Theorem 3.2 (LMI)", "(1)", _fmt(one.get("gamma_bound")), _chk(one.get("check"))],
        [
            "1",
            "value function only",
            "(1)",
            _fmt(one.get("value_function_gamma_bound")),
            "per gamma",
        ],
    ]
    for e in rep.get("multi_step", []):
        M = e["M"]
        mode = " [search]" if e.get("sigma_mode") == "search" else ""
        if "error" in e:
            rows.append([M, "error" + mode, _fmt_sigma(e.get("sigma")), None, e["error"][:60]])
        pub_note = "SOUND? no" if e.get("published_sound") is False else "not refuted"
        if e.get("published_below_gamma_star"):
            pub_note = "UNSOUND: below gamma*"
        elif e.get("published_sound") is False:
            pub_note = "UNSOUND: check failed"
        sound_note = _chk(e.get("sound_check"))
        if e.get("sigma_source") == "theorem_3_1":
            sound_note = "sigma = (M, 0, ...): Theorem 3.2; " + sound_note
        rows += [
            [
                M,
                "published, PSD" + mode,
                _fmt_sigma(e.get("published_sigma")),
                _fmt(e.get("published_gamma_bound")),
                _unsolved(e, "published") or pub_note,
            ],
            [
                M,
                "published, elementwise",
                _fmt_sigma(e.get("published_sigma")),
                _fmt(e.get("published_elementwise_gamma_bound")),
                _unsolved(e, "published_elementwise") or "reproduction only",
            ],
            [
                M,
                "sound (corrected 4.4)" + mode,
                _fmt_sigma(e.get("sigma")),
                _fmt(e.get("sound_gamma_bound")),
                (_unsolved(e, "sound") or sound_note) + _fallback_note(e, "sound"),
            ],
            [
                M,
                "value function only" + mode,
                _fmt_sigma(e.get("value_function_sigma")),
                _fmt(e.get("value_function_gamma_bound")),
                "per gamma" + ("" if e.get("value_function_monotone", True) else ", NON-MONOTONE"),
            ],
        ]
    out = format_table(rows, ["M", "method", "sigma", "gamma >", "note"])
    return out + "\n('-' in 'gamma >': certifies nothing in (0, 1))"


def _unsolved(e: dict[str, Any], key: str) -> str:
    """The note of a row whose LMI no solver solved ('-' would read "certifies nothing")."""
    solvers = e.get("solvers") or {}
    return "NOT COMPUTED: no solver solved it" if key in solvers and solvers[key] is None else ""


def _fallback_note(e: dict[str, Any], key: str) -> str:
    solver = (e.get("solvers") or {}).get(key)
    return (
        f" [{solver} after a solver failure]"
        if solver and key in e.get("solver_failures", {})
        else ""
    )


def _star_note(rep: dict[str, Any]) -> str:
    if rep.get("gamma_star_monotone") is False:
        return "NON-MONOTONE: stable on " + ", ".join(
            f"[{a:.4g}, {b:.4g}]" for a, b in rep.get("gamma_star_intervals", [])
        )
    return "stable for every gamma above"


def _chk(check: dict | None) -> str:
    if not check or check.get("passed") is None:
        return ""
    if check.get("passed"):
        return f"closed-loop check ok ({check.get('points')} gammas)"
    return "closed-loop check FAILED" + (f": {check['reason']}" if check.get("reason") else "")


def run(spec: Any, ctx: Any):
    """Runner of the ``lqr`` task: ``run(LQRSpec, RunContext) -> TaskResult``."""
    from lyapverify.tasks import TaskResult

    try:
        rep = _Runner(spec, ctx).run()
    except LQRSolverError as err:  # e.g. the undiscounted ARE
        rep = {"status": "unknown", "message": str(err), "gamma_star": None}
        rep["one_step"] = {"gamma_bound": None}
        rep["multi_step"] = []
    except LQRTimeout:
        rep = {
            "status": "unknown",
            "message": "timeout before gamma* was found",
            "gamma_star": None,
        }
        rep["one_step"] = {"gamma_bound": None}
        rep["multi_step"] = []
    return TaskResult(report=rep, table=format_report_table(rep))
