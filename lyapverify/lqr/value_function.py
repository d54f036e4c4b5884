r"""Section 7 of :mod:`lyapverify.lqr`: the value function alone as a generalized Lyapunov
function, checked per gamma.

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
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from lyapverify.lqr.checks import decrease_margin, step_weights
from lyapverify.lqr.thresholds import ClosedLoopGrid, Threshold, scan_threshold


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
        w = step_weights(sigma)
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
