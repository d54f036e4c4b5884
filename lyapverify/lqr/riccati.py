r"""Section 1 of :mod:`lyapverify.lqr`: the discounted Riccati equation, the gain and the
closed loop.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from lyapverify.lqr.errors import LQRSolverError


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
