"""Base class of the nonlinear operators (atoms) of a bound-propagation plan.

An atom ``h = f(z_1, ..., z_m)`` (elementwise over ``d`` positions) provides:

- ``value(zs)``: the concrete value, ``zs[i]: [B, d]``;
- ``ibp(bnds)``: interval ``(l, u)`` of ``h`` from input intervals ``bnds[i] = (l_i, u_i)``;
- ``default_params(bnds)``: CROWN's relaxation choice, as parameters in [0, 1] (``[B, d]``);
- ``prepare(bnds)``: everything that depends on the input bounds only (``bnds`` are
  ``[B, 1, d]``), computed once per atom and bound computation;
- ``lines(ctx, params)``: sound linear relaxations on the box
  ``sum_i sl_i z_i + bl <= h <= sum_i su_i z_i + bu`` from ``ctx = prepare(bnds)``;
  ``params`` are ``[B, R, d]`` (R relaxation copies, one per row of the bound being computed,
  as alpha-CROWN optimises them per output row) or ``[B, 1, d]``; returns tensors broadcastable
  to ``[B, R, d]`` (``bl``/``bu`` may be ``None`` for zero). These are cheap (mostly affine in
  the parameters) since alpha-CROWN evaluates them for every (start, atom) pair;
- ``unstable(bnds)``: ``[B, d]`` mask of positions whose relaxation is inexact (only those need
  tighter input bounds), or ``None`` when every position benefits.

Parameters in [0, 1] are mapped to valid relaxations for the *current* input bounds, so any
value in [0, 1] is sound, projection is a clamp, and a parent box's parameters are valid
warm starts for its children.

Rounding: intercepts of transcendental relaxations and their IBP results are padded outward by
a few ulps (``pad``); affine arithmetic is not rounded outward (see the README).
"""

from __future__ import annotations

import torch


class Atom:
    kind = "atom"
    params: tuple = ()
    may_inf = False  # can produce infinite bounds (Reciprocal of an interval containing 0)
    n_inputs = 1

    def __init__(self):
        self.inputs: list = []
        self.d = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(d={self.d})"

    def value(self, zs):
        raise NotImplementedError

    def ibp(self, bnds):
        raise NotImplementedError

    def default_params(self, bnds) -> dict:
        return {}

    def prepare(self, bnds):
        return bnds

    def lines(self, ctx, params):
        raise NotImplementedError

    def unstable(self, bnds):
        return None


def pad(x: torch.Tensor, scale=1.0) -> torch.Tensor:
    """A few ulps of ``scale`` in ``x``'s dtype (outward rounding allowance)."""
    return 8.0 * torch.finfo(x.dtype).eps * scale


def safe_div(num: torch.Tensor, den: torch.Tensor, ok: torch.Tensor, fill=0.0) -> torch.Tensor:
    """``num / den`` where ``ok``, ``fill`` elsewhere, without inf/NaN (also in gradients)."""
    d = torch.where(ok, den, torch.ones_like(den))
    return torch.where(
        ok, num / d, torch.full_like(num, fill) if not torch.is_tensor(fill) else fill
    )
