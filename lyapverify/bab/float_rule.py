"""The float rule: when a bound computed in float32 or float64 proves a box.

Float soundness
---------------
The engine computes bounds in the working precision without outward rounding. A leaf proven
in float32 counts only when its proving margin exceeds ``fp32_margin * S`` row by row, ``S``
a magnitude scale of the row's computation (:func:`row_scale`: ``1 + |lb| + |ub|``, plus twice
the box's ``|V|`` bound for ``-F``, a difference of V values, and twice the domain's largest
``|bound|`` for the margins ``x_{k+i} - lo``; and never below the engine's ``magnitude``, the
largest |value| of any intermediate interval of the box). Leaves proven with a smaller margin are
re-bounded from scratch in float64 (no float32 parent bounds are reused) and count when the
float64 margin exceeds ``fp64_margin * S``; otherwise their subtree continues in float64.
Float32 and float64 boxes live in separate queues. Calibration (``tools``-free, measured on
the six external cases and the flagship, boxes of width 1e-5..1e-2): float32 CROWN/IBP lower
bounds exceeded the float64-evaluated minimum of 200 sampled points per box by at most
``1e-5 S``, so the default ``fp32_margin = 1e-3`` leaves a factor of about 100. The bounds hold
for the real-number semantics of the exported graph (its float32 weights); the region boxes
are rounded outward (``nextafter``) so that they cover X minus the spec's origin box exactly.
"""

from __future__ import annotations

import math
from typing import Any

import torch


def outward(lo: torch.Tensor, up: torch.Tensor, dtype: torch.dtype):
    """Cast float64 boxes to ``dtype`` rounding lower bounds down and upper bounds up."""
    lo64, up64 = lo.double(), up.double()
    l, u = lo64.to(dtype), up64.to(dtype)
    if dtype != torch.float64:
        l = torch.where(l.double() > lo64, torch.nextafter(l, torch.full_like(l, -math.inf)), l)
        u = torch.where(u.double() < up64, torch.nextafter(u, torch.full_like(u, math.inf)), u)
    return l, u


def row_scale(
    lb: torch.Tensor, ub: torch.Tensor, rho_graph: float, domain_scale: float = 0.0
) -> torch.Tensor:
    """Magnitude scale ``S: [B, K]`` (float64) of each row's bound computation.

    ``1 + |lb| + |ub|`` per row; the decrease row adds ``2 max|V|`` on the box (``-F`` is a
    difference of V values, so its rounding error scales with V, not with ``-F``); the margin
    rows add ``2 domain_scale`` (``x_{k+i} - lo`` is a difference of state-sized numbers).
    """

    def clean(t):
        return torch.nan_to_num(t.double(), nan=0.0, posinf=0.0, neginf=0.0)

    S = 1.0 + clean(lb).abs() + clean(ub).abs()
    vmax = torch.maximum((clean(lb[:, -1]) + rho_graph).abs(), (clean(ub[:, -1]) + rho_graph).abs())
    S[:, 0] = S[:, 0] + 2.0 * vmax
    S[:, 1:-1] = S[:, 1:-1] + 2.0 * float(domain_scale)
    S[:, -1] = S[:, -1] + abs(rho_graph)
    return S


def margins(
    lb: torch.Tensor, scale: torch.Tensor, offset: float, tol: float, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per box ``(dec, lvl, dec_raw, lvl_raw)`` (float64, ``[B]``).

    ``dec_raw = min_s (lb_s + tol)`` over the decrease rows and ``lvl_raw = lb_{K-1} + offset``
    (``offset = rho_g - rho``): >= 0 means that side holds on the box by the bounds as
    computed. ``dec``/``lvl`` subtract the float margin ``tau * S`` row by row: >= 0 means
    proven under the float rule.
    """
    lb64 = torch.nan_to_num(lb.double(), nan=-math.inf)
    dec_rows = lb64[:, :-1] + tol
    dec_raw = dec_rows.min(dim=1).values
    dec = (dec_rows - tau * scale[:, :-1]).min(dim=1).values
    lvl_raw = lb64[:, -1] + offset
    lvl = lvl_raw - tau * scale[:, -1]
    return dec, lvl, dec_raw, lvl_raw


def decrease_gap(lb: torch.Tensor, scale: torch.Tensor, tol: float) -> torch.Tensor:
    """``[B]``: ``min_s (lb_s + tol) / scale_s`` over the decrease rows (``-F`` and the
    margins; ``lb, scale: [B, K]``): how far, relative to each row's magnitude, the box's
    decrease side is from holding (>= 0: it holds by the bounds as computed)."""
    lb64 = torch.nan_to_num(lb[:, :-1].double(), nan=-math.inf)
    return ((lb64 + tol) / scale[:, :-1].double()).min(dim=1).values


def tau_for(dtype: torch.dtype, config: Any) -> float:
    """The float rule's relative margin for bounds computed in ``dtype`` (``config``: a
    :class:`~lyapverify.bab.config.BaBConfig`)."""
    return float(config.fp64_margin if dtype == torch.float64 else config.fp32_margin)


def decide(
    lb: torch.Tensor, scale: torch.Tensor, offset: float, tol: float, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per box ``(proven, near, raw)`` (``[B]``): ``proven`` by the float rule at margin
    ``tau``; ``near``: not proven, but a side holds by the bounds as computed (the float32
    leaves that go to float64); ``raw``: the larger raw margin of the two sides."""
    dec, lvl, dec_raw, lvl_raw = margins(lb, scale, offset, tol, tau)
    proven = (dec >= 0) | (lvl >= 0)
    near = ~proven & ((dec_raw >= 0) | (lvl_raw >= 0))
    return proven, near, torch.maximum(dec_raw, lvl_raw)
