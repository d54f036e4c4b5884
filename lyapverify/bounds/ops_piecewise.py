"""Piecewise-linear atoms: ReLU / LeakyReLU, Abs, Clip (all alpha-optimisable).

Their relaxations are affine in the parameters (``slope = c0 + c1 * t``), so ``lines`` costs
two tensor ops per (start, atom) pair in alpha-CROWN.
"""

from __future__ import annotations

import torch

from lyapverify.bounds.ops_base import Atom, safe_div


class ReluFamily(Atom):
    """``max(z, a z)`` with ``0 <= a <= 1`` (ReLU for ``a = 0``, LeakyReLU otherwise).

    Unstable (l < 0 < u): upper = chord through (l, a l), (u, u); lower = ``s z`` with slope
    ``s = a + t (1 - a)``, ``t`` in [0, 1] (CROWN: t = 1 if u >= -l else 0).
    """

    kind = "relu"
    params = ("l",)

    def __init__(self, neg: float = 0.0):
        super().__init__()
        self.neg = float(neg)

    def value(self, zs):
        z = zs[0]
        return torch.relu(z) if self.neg == 0.0 else torch.nn.functional.leaky_relu(z, self.neg)

    def ibp(self, bnds):
        l, u = bnds[0]
        return self.value([l]), self.value([u])

    def unstable(self, bnds):
        l, u = bnds[0]
        return (l < 0) & (u > 0)

    def default_params(self, bnds):
        l, u = bnds[0]
        return {"l": (u >= -l).to(l.dtype)}

    def prepare(self, bnds):
        l, u = bnds[0]
        a = self.neg
        act = l >= 0
        unst = (l < 0) & (u > 0)
        uf = unst.to(l.dtype)
        su = safe_div(u - a * l, u - l, unst)
        stable_s = torch.where(act, torch.ones_like(l), torch.full_like(l, a))
        su = torch.where(unst, su, stable_s)
        bu = torch.where(unst, u - su * u, torch.zeros_like(u))
        c0 = torch.where(unst, torch.full_like(l, a), stable_s)  # sl = c0 + c1 t
        c1 = uf * (1.0 - a)
        return c0, c1, su, bu

    def lines(self, ctx, params):
        c0, c1, su, bu = ctx
        return [c0 + c1 * params["l"]], None, [su], bu


class Abs(Atom):
    """``|z|``. Unstable: upper = chord; lower = ``s z`` with ``s = 2t - 1`` in [-1, 1]."""

    kind = "abs"
    params = ("l",)

    def value(self, zs):
        return zs[0].abs()

    def ibp(self, bnds):
        l, u = bnds[0]
        lo = torch.where(l >= 0, l, torch.where(u <= 0, -u, torch.zeros_like(l)))
        hi = torch.maximum(l.abs(), u.abs())
        return lo, hi

    def unstable(self, bnds):
        l, u = bnds[0]
        return (l < 0) & (u > 0)

    def default_params(self, bnds):
        l, u = bnds[0]
        return {"l": (u >= -l).to(l.dtype)}

    def prepare(self, bnds):
        l, u = bnds[0]
        act = l >= 0
        unst = (l < 0) & (u > 0)
        one = torch.ones_like(l)
        sgn = torch.where(act, one, -one)
        su = torch.where(unst, safe_div(u + l, u - l, unst), sgn)
        bu = torch.where(unst, safe_div(-2.0 * u * l, u - l, unst), torch.zeros_like(l))
        c0 = torch.where(unst, -one, sgn)
        c1 = 2.0 * unst.to(l.dtype)
        return c0, c1, su, bu

    def lines(self, ctx, params):
        c0, c1, su, bu = ctx
        return [c0 + c1 * params["l"]], None, [su], bu


class Clip(Atom):
    """``clip(z, lo, hi)`` with per-position ``lo <= hi`` (``lo, hi: [d]``).

    Lower bound: if ``l < lo``, the line through (lo, lo) with slope ``t * min(1, (hi-lo)/(u-lo))``
    (zero when ``u <= lo``); else the chord (the function is concave on [l, u]).
    Upper bound: if ``u > hi``, the line through (hi, hi) with slope ``t * min(1, (hi-lo)/(hi-l))``;
    else the chord (convex on [l, u]). Both ``t`` are optimisable; these lines span every
    supporting line of the convex hull of the clip graph on [l, u].
    """

    kind = "clip"
    params = ("l", "u")

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor):
        super().__init__()
        self.lo = lo
        self.hi = hi

    def value(self, zs):
        return torch.minimum(torch.maximum(zs[0], self.lo), self.hi)

    def ibp(self, bnds):
        l, u = bnds[0]
        return self.value([l]), self.value([u])

    def unstable(self, bnds):
        l, u = bnds[0]
        stable = (u <= self.lo) | (l >= self.hi) | ((l >= self.lo) & (u <= self.hi))
        return ~stable

    def default_params(self, bnds):
        l, u = bnds[0]
        lo, hi = self.lo, self.hi
        return {"l": (u - lo > lo - l).to(l.dtype), "u": (hi - l > u - hi).to(l.dtype)}

    def prepare(self, bnds):
        l, u = bnds[0]
        lo, hi = self.lo, self.hi
        cl, cu = self.value([l]), self.value([u])
        cs = safe_div(cu - cl, u - l, (u - l) > 0)  # chord
        cb = cl - cs * l
        span = hi - lo
        zero = torch.zeros_like(l)
        kl = l < lo
        amax = torch.clamp(safe_div(span, u - lo, u > lo), max=1.0)
        # sl = l0 + l1 t,  bl = l2 + l3 t
        l0 = torch.where(kl, zero, cs)
        l1 = torch.where(kl, amax, zero)
        l2 = torch.where(kl, lo + zero, cb)
        l3 = -l1 * lo
        ku = u > hi
        bmax = torch.clamp(safe_div(span, hi - l, l < hi), max=1.0)
        u0 = torch.where(ku, zero, cs)
        u1 = torch.where(ku, bmax, zero)
        u2 = torch.where(ku, hi + zero, cb)
        u3 = -u1 * hi
        return l0, l1, l2, l3, u0, u1, u2, u3

    def lines(self, ctx, params):
        l0, l1, l2, l3, u0, u1, u2, u3 = ctx
        tl, tu = params["l"], params["u"]
        return [l0 + l1 * tl], l2 + l3 * tl, [u0 + u1 * tu], u2 + u3 * tu
