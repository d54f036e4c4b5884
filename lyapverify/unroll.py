"""The unrolled M-step graph whose outputs decide eq:verifier_condition.

:class:`UnrolledCondition` maps ``x: [B, n]`` to ``y: [B, K]``, ``K = 1 + 2 M n + 1``:

=================================  ==============================================
column                             value
=================================  ==============================================
``0``  (:attr:`decrease_index`)    ``-F(x)`` (eq:generalized_loss)
``1 + 2 n (i-1) + j``              ``x_{k+i, j} - lo_j``   (lower margin)
``1 + 2 n (i-1) + n + j``          ``up_j - x_{k+i, j}``   (upper margin)
``K - 1`` (:attr:`level_index`)    ``V(x) - rho``
=================================  ==============================================

for steps ``i = 1..M`` and states ``j = 0..n-1`` (0-based ``j``): the margins are
step-major, and within a step all n lower margins come before the n upper margins
(:meth:`UnrolledCondition.margin_index`). ``[lo, up]`` is the domain X.

eq:verifier_condition at a point x, with the spec's tolerance ``tol``::

    holds  <=>  (y_0 >= -tol  and  every margin >= -tol)   or   y_{K-1} >= 0.

So a box is *proven* when ``lb(y_{K-1}) >= 0`` on it, or ``lb(y_0) >= -tol`` and
``lb(margin) >= -tol`` for every margin on it; a point is a counterexample iff
:func:`violation` is > 0 there (both sides fail: ``V(x) < rho`` and some entry < -tol).
The graph has no data-dependent shapes (slices, ``torch.cat``, matmul, the plant's and
networks' own ops), so it exports to ONNX and the bound engine proves exactly it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from lyapverify.certificate import negated_decrease, rollout

DECREASE_INDEX = 0


class UnrolledCondition(nn.Module):
    """``x: [B, n] -> y: [B, 1 + 2 M n + 1]`` (layout in the module docstring).

    ``sigma`` (M floats) and ``alpha`` are constants of the graph; ``rho`` is a buffer
    (:meth:`set_rho`), as are the domain ``lower``, ``upper`` and the equilibrium ``x_eq``.
    """

    def __init__(
        self,
        system: nn.Module,
        controller: nn.Module,
        lyapunov: nn.Module,
        M: int,
        sigma: Sequence[float],
        alpha: float,
        lower: Any,
        upper: Any,
        rho: float = math.inf,
        x_eq: Any | None = None,
    ):
        super().__init__()
        M = int(M)
        sigma = [float(s) for s in sigma]
        if M < 1:
            raise ValueError(f"M must be at least 1, got {M}")
        if len(sigma) != M:
            raise ValueError(f"sigma has {len(sigma)} entries, expected M={M}")
        self.system, self.controller, self.lyapunov = system, controller, lyapunov
        self.M, self.sigma, self.alpha = M, tuple(sigma), float(alpha)
        dt = torch.get_default_dtype()
        lo = torch.as_tensor(lower, dtype=dt).reshape(1, -1)
        up = torch.as_tensor(upper, dtype=dt).reshape(1, -1)
        self.n = int(lo.shape[1])
        self.register_buffer("lower", lo)
        self.register_buffer("upper", up)
        self.register_buffer("rho", torch.tensor([[float(rho)]], dtype=dt))
        if x_eq is None:
            x_eq = getattr(system, "x_eq", torch.zeros(self.n))
        self.register_buffer("x_eq", torch.as_tensor(x_eq, dtype=dt).reshape(-1).clone())

    # -- layout -------------------------------------------------------------------------
    @property
    def n_outputs(self) -> int:
        return 2 + 2 * self.M * self.n

    @property
    def decrease_index(self) -> int:
        return DECREASE_INDEX

    @property
    def margin_slice(self) -> slice:
        return slice(1, 1 + 2 * self.M * self.n)

    @property
    def level_index(self) -> int:
        return self.n_outputs - 1

    def margin_index(self, step: int, dim: int, side: str) -> int:
        """Column of the margin of ``x_{k+step}`` (``step`` in 1..M), state ``dim``, side lower|upper."""
        if not 1 <= step <= self.M or not 0 <= dim < self.n or side not in ("lower", "upper"):
            raise IndexError(f"no margin for step={step}, dim={dim}, side={side!r}")
        return 1 + 2 * self.n * (step - 1) + (self.n if side == "upper" else 0) + dim

    def output_names(self, state_names: Sequence[str] | None = None) -> list[str]:
        names = list(state_names or [f"x{j}" for j in range(self.n)])
        out = ["-F"]
        for i in range(1, self.M + 1):
            out += [f"{names[j]}[k+{i}]-lo" for j in range(self.n)]
            out += [f"up-{names[j]}[k+{i}]" for j in range(self.n)]
        return out + ["V-rho"]

    def set_rho(self, rho: float) -> None:
        self.rho.fill_(float(rho))

    # -- evaluation ---------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        V0 = self.lyapunov(x)  # [B, 1]
        margins: list[torch.Tensor] = []
        steps = self._future_values(x, margins)
        neg_F = negated_decrease(V0, steps, self.sigma, self.alpha)  # -F(x), eq:generalized_loss
        return torch.cat([neg_F, *margins, V0 - self.rho], dim=1)

    def _future_values(self, x: torch.Tensor, margins: list[torch.Tensor]):
        """Yields ``V(x_{k+i}): [B, 1]`` for ``i = 1..M``; after each, appends that step's lower
        and upper margins ``[B, n]`` to ``margins`` (the graph records step, term, margins)."""
        xi = x
        for _ in range(self.M):
            xi = self.system(xi, self.controller(xi))  # x_{k+i+1}
            yield self.lyapunov(xi)
            margins.append(xi - self.lower)
            margins.append(self.upper - xi)

    def rollout(self, x: torch.Tensor) -> torch.Tensor:
        """``x: [B, n] -> x_{k+1..k+M}: [B, M, n]``."""
        return rollout(self.system, self.controller, x, self.M)


def _decrease_side_gap(y: torch.Tensor, tol: float) -> torch.Tensor:
    """``max(-tol - y_0, -tol - margins)``: ``[B]``, > 0 iff the decrease side fails."""
    return (-float(tol) - y[:, :-1]).max(dim=1).values


def condition_holds(y: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
    """eq:verifier_condition pointwise: ``y: [B, K] -> bool [B]``."""
    return (_decrease_side_gap(y, tol) <= 0) | (y[:, -1] >= 0)


def violation(y: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
    """``min(decrease-side gap, rho - V)``: ``[B]``; > 0 iff the point is a counterexample.

    Piecewise linear in y (max of the decrease-side entries, min with the level side),
    so sign-gradient / Adam ascent on it works: where ``V > rho`` it pulls V down, elsewhere
    it pushes the worst entry of the decrease side further below ``-tol``.
    """
    return torch.minimum(_decrease_side_gap(y, tol), -y[:, -1])


def failure_reason(
    y: torch.Tensor, tol: float, M: int, n: int, state_names: Sequence[str] | None = None
) -> str:
    """Why a counterexample ``y: [K]`` (one point) fails: the worst entry of the decrease side."""
    names = list(state_names or [f"x{j}" for j in range(n)])
    gaps = -float(tol) - y[:-1]
    k = int(torch.argmax(gaps))
    level = float(y[-1])
    at = f" at V(x) - rho = {level:.6g}" if math.isfinite(level) else ""
    if k == 0:
        return f"decrease fails: -F(x) = {float(y[0]):.6g} < -tol{at}"
    step, rem = divmod(k - 1, 2 * n)
    side, dim = divmod(rem, n)
    which = "below the lower" if side == 0 else "above the upper"
    return (
        f"x_{{k+{step + 1}}} leaves the domain: {names[dim]} is {which} bound by "
        f"{-float(y[k]):.6g}{at}"
    )


class UnrolledStates(nn.Module):
    """``x: [B, n] -> [x_{k+1}, ..., x_{k+M}]: [B, M n]`` (step-major), the closed loop alone.

    The graph :class:`lyapverify.bounds.quadratic.QuadraticDecrease` relaxes when V is
    quadratic (V itself is then kept exact).
    """

    def __init__(self, system: nn.Module, controller: nn.Module, M: int):
        super().__init__()
        if int(M) < 1:
            raise ValueError(f"M must be at least 1, got {M}")
        self.system, self.controller, self.M = system, controller, int(M)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, xi = [], x
        for _ in range(self.M):
            xi = self.system(xi, self.controller(xi))
            out.append(xi)
        return torch.cat(out, dim=1)
