r"""Generalized decrease (eq:relaxed_dec) on the exact closed loop, and the closed-loop check
of every reported LMI bound (section 8 of :mod:`lyapverify.lqr`; part (a), the LMI
re-derived, is in :mod:`lyapverify.lqr.lmis`).

8. Checks (b): the exact closed loop
------------------------------------
Every LMI bound b that is reported as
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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lyapverify.lqr.riccati import ClosedLoop
from lyapverify.lqr.thresholds import ClosedLoopGrid


def step_weights(sigma: Sequence[float]) -> np.ndarray:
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
    for w in step_weights(sigma):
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


def clamp_to_star(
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
