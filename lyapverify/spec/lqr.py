"""Spec of the ``lqr`` task: discounted-LQR stability thresholds and LMI certificates (§3-4).

```yaml
task: lqr
system: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}
multi_step:                      # optional list
  - {M: 2, sigma: [1.54, 0.46]}
  - {M: 3, sigma: search}
```

Everything that Assumption 3.1 and Definition 4.1 need is checked here, before any work
starts, and a violation is one line naming the field: ``A`` square; ``B``, ``Q``, ``R`` of
matching shapes; ``Q`` symmetric PSD; ``R`` symmetric PD; ``(A, B)`` stabilizable and
``(A, Q)`` detectable (PBH tests, assump:linear_system); each ``sigma`` has ``M``
non-negative weights with ``sum(sigma) >= M`` (eq: weights_condition); a named ``solver``
is an installed cvxpy solver that accepts SDPs.

``solver`` is the SDP solver tried first (``auto``: CLARABEL); when it fails on an LMI,
every other installed SDP solver is tried in turn (``lyapverify.lqr.SDP_SOLVER_ORDER``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BeforeValidator, Field, StrictInt, model_validator

from lyapverify.spec.common import (
    Matrix,
    PositiveFloat,
    StrictModel,
    as_array,
    field_error,
)

MAX_M = 50  # horizons beyond this make the stacked LMIs large for no demonstrated gain


def _shape(m: np.ndarray) -> str:
    return f"{m.shape[0]}x{m.shape[1]}"


def _scale(*ms: np.ndarray) -> float:
    return max(1.0, *(float(np.abs(m).max()) for m in ms))


def unstable_modes(A: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``A`` on or outside the unit circle (the ones PBH tests look at)."""
    lam = np.linalg.eigvals(A)
    return lam[np.abs(lam) >= 1.0 - 1e-9]


def uncontrollable_mode(A: np.ndarray, B: np.ndarray) -> complex | None:
    """PBH test: a mode ``|lambda| >= 1`` with ``rank [A - lambda I, B] < n``, else None."""
    n = A.shape[0]
    tol = 1e-9 * _scale(A, B)
    for lam in unstable_modes(A):
        smin = np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)[-1]
        if smin <= tol:
            return complex(lam)
    return None


def undetectable_mode(A: np.ndarray, Q: np.ndarray) -> complex | None:
    """PBH test on ``(A, C)`` with ``Q = C'C``: ``rank [A - lambda I; Q] < n`` for ``|lambda| >= 1``."""
    n = A.shape[0]
    tol = 1e-9 * _scale(A, Q)
    for lam in unstable_modes(A):
        smin = np.linalg.svd(np.vstack([A - lam * np.eye(n), Q]), compute_uv=False)[-1]
        if smin <= tol:
            return complex(lam)
    return None


def _fmt_mode(lam: complex) -> str:
    if abs(lam.imag) < 1e-12:
        return f"{lam.real:.6g}"
    return f"{lam.real:.6g}{lam.imag:+.6g}j"


class LQRSystem(StrictModel):
    """``x_{k+1} = A x_k + B u_k`` with stage cost ``x'Qx + u'Ru`` (§3)."""

    A: Matrix
    B: Matrix
    Q: Matrix
    R: Matrix

    @model_validator(mode="after")
    def _check(self) -> LQRSystem:
        A, B, Q, R = (as_array(getattr(self, k)) for k in "ABQR")
        n = A.shape[0]
        if A.shape[1] != n:
            raise field_error("A", f"expected a square matrix, got {_shape(A)}")
        if B.shape[0] != n:
            raise field_error("B", f"expected {n} rows, got {B.shape[0]}")
        m = B.shape[1]
        for name, M, k in (("Q", Q, n), ("R", R, m)):
            if M.shape != (k, k):
                if M.shape[0] != k:
                    raise field_error(name, f"expected {k} rows, got {M.shape[0]}")
                raise field_error(name, f"expected a {k}x{k} matrix, got {_shape(M)}")
            if not np.allclose(M, M.T, rtol=0.0, atol=1e-12 * _scale(M)):
                raise field_error(name, "must be symmetric")
        lq = float(np.linalg.eigvalsh(Q).min())
        if lq < -1e-12 * _scale(Q):
            raise field_error("Q", f"must be positive semidefinite (smallest eigenvalue {lq:.6g})")
        lr = float(np.linalg.eigvalsh(R).min())
        if lr <= 1e-12 * _scale(R):
            raise field_error("R", f"must be positive definite (smallest eigenvalue {lr:.6g})")
        lam = uncontrollable_mode(A, B)
        if lam is not None:
            raise field_error(
                "B",
                f"(A, B) is not stabilizable: mode {_fmt_mode(lam)} of A is not controllable "
                "(PBH test)",
            )
        lam = undetectable_mode(A, Q)
        if lam is not None:
            raise field_error(
                "Q",
                f"(A, Q) is not detectable: mode {_fmt_mode(lam)} of A has no cost in Q "
                "(PBH test; Assumption 3.1)",
            )
        return self

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A [n,n], B [n,m], Q [n,n], R [m,m])`` as float64 arrays."""
        return tuple(as_array(getattr(self, k)) for k in "ABQR")  # type: ignore[return-value]


def _sigma_value(value: Any) -> Any:
    if value == "search":
        return value
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ValueError(f"expected a list of weights or 'search', got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ValueError(f"weight {i} is not a finite number: {v!r}")
        out.append(float(v))
    return out


Sigma = Annotated[Any, BeforeValidator(_sigma_value)]


class MultiStepEntry(StrictModel):
    """One generalized (M-step) certificate to compute: ``sigma`` given, or ``search``."""

    M: StrictInt = Field(ge=1, le=MAX_M)
    sigma: Sigma = "search"

    @model_validator(mode="after")
    def _check(self) -> MultiStepEntry:
        if self.sigma == "search":
            return self
        s = self.sigma
        if len(s) != self.M:
            raise field_error("sigma", f"expected {self.M} weights (M={self.M}), got {len(s)}")
        for i, v in enumerate(s):
            if v < 0:
                raise field_error("sigma", f"weight {i} is negative ({v:g}); weights must be >= 0")
        total = float(sum(s))
        if total < self.M * (1.0 - 1e-9):
            raise field_error(
                "sigma",
                f"weights sum to {total:.6g} < M={self.M} (eq: weights_condition needs sum >= M)",
            )
        return self


class LQRSearch(StrictModel):
    """How ``sigma: search`` looks for weights (Remark 4.5), on the simplex ``sum = M``.

    ``M <= 3``: a grid of ``grid`` points per axis; larger ``M``: ``samples`` random
    weight vectors (plus a few structured ones); then up to ``refine`` evaluations of a
    local pattern search (pairwise weight transfers) from the best.
    """

    grid: StrictInt = Field(default=21, ge=3, le=401)
    samples: StrictInt = Field(default=64, ge=1, le=100_000)
    refine: StrictInt = Field(default=120, ge=0, le=100_000)
    seed: StrictInt = 0


class LQRSpec(StrictModel):
    """The ``lqr`` task (paper §3-4): gamma*, Theorem 3.2 and (corrected) Theorem 4.4."""

    task: Literal["lqr"]
    system: LQRSystem
    multi_step: list[MultiStepEntry] = Field(default_factory=list)
    solver: str = "auto"  # the SDP solver tried first; the other installed ones follow
    search: LQRSearch = Field(default_factory=LQRSearch)
    gamma_grid: StrictInt = Field(default=400, ge=10, le=100_000)  # scan points on [0, 1]
    gamma_tol: PositiveFloat = Field(default=1e-10, le=1e-3)  # bisection width on gamma
    check_tol: PositiveFloat = Field(default=1e-9, le=1e-2)  # margin of the closed-loop check
    timeout: PositiveFloat | None = None  # seconds; --timeout overrides

    @model_validator(mode="after")
    def _check_solver(self) -> LQRSpec:
        if self.solver == "auto":
            return self
        from lyapverify.lqr import sdp_solvers

        avail = sdp_solvers()
        if self.solver not in avail:
            raise field_error(
                "solver",
                f"{self.solver!r} is not an installed SDP solver for cvxpy; expected 'auto' or "
                f"one of: {', '.join(avail) or 'none'}",
            )
        return self
