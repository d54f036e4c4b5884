r"""Sections 3-6 and 8(a) of :mod:`lyapverify.lqr`: the LMIs (cvxpy) of Theorem 3.2, of
Theorem 4.4 as printed (PSD and elementwise), corrected per-step and sound (telescoped),
the SDP solver fallback, and the solver-free re-derivation of alpha.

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

8. Checks (a): the LMI re-derived
---------------------------------
Every LMI is solved by the first solver of ``LMIBank.order`` that succeeds (the spec's
``solver``, then the other installed SDP solvers, ``SDP_SOLVER_ORDER``); which one it was
does not matter to soundness, because no solver's answer is trusted as it stands.
The solver's ``alpha`` is not trusted: for the residual it returns (its PSD part), the
largest ``S_1`` allowed by the section-6 LMI is a Schur complement and the largest alpha a
generalized eigenvalue against P, both computed with numpy (``LMIBank.verified_alpha``);
the bound uses the smaller of the two alphas. Every bound is then checked on the exact
closed loop (part (b), :mod:`lyapverify.lqr.checks`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lyapverify.errors import UserError
from lyapverify.lqr.checks import step_weights
from lyapverify.lqr.errors import LQRSolverError
from lyapverify.lqr.riccati import LQRSystemData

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
        v["w"].value = step_weights(sigma)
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
        v["w"].value = step_weights(sigma)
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
        w = step_weights(sigma)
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
        w = step_weights(sigma)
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
