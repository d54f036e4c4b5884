"""Smooth atoms: Tanh / Sigmoid, Sin / Cos, Square, Exp, Softplus, Reciprocal, Sqrt.

Tanh, Sigmoid, Sin and Cos use *slope-parametrised* relaxations: for a slope ``s`` the tightest
line ``s z + b`` above (below) ``f`` on [l, u] has ``b = max (min) over [l, u] of f(z) - s z``,
which we compute exactly from the endpoints and the interior critical points ``f'(z) = s``
(closed form for these functions, on intervals of any width). Any slope is therefore sound, so
alpha-CROWN optimises the slopes (within the derivative range on [l, u]) and CROWN's default
choices need not be computed precisely.

Convex/concave functions (Square, Exp, Softplus, Reciprocal, Sqrt) use the chord on the side
where it is valid and a tangent at an optimisable point on the other.
"""

from __future__ import annotations

import math

import torch

from lyapverify.bounds.ops_base import Atom, pad, safe_div

TWO_PI = 2.0 * math.pi


def _frac(s, lo, hi):
    """Slope ``s`` as a fraction of [lo, hi] (0.5 when the range is a point)."""
    return torch.clamp(safe_div(s - lo, hi - lo, hi > lo, 0.5), 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# S-shaped: tanh, sigmoid


class SShaped(Atom):
    """``tanh`` or ``sigmoid``: convex for z < 0, concave for z > 0, ``f'`` even and peaked at 0."""

    params = ("l", "u")

    def __init__(self, fn: str):
        super().__init__()
        self.fn = fn
        self.kind = fn
        if fn == "tanh":
            self.f = torch.tanh
            self.fmax_slope = 1.0
        else:
            self.f = torch.sigmoid
            self.fmax_slope = 0.25

    def fp(self, z):
        y = self.f(z)
        return 1.0 - y * y if self.fn == "tanh" else y * (1.0 - y)

    def crit(self, s):
        """The positive critical point z+ with f'(z+) = s (0 < s < max f'), and f(z+)."""
        if self.fn == "tanh":
            q = torch.sqrt(torch.clamp(1.0 - s, min=0.0))
            q = torch.clamp(q, max=1.0 - torch.finfo(s.dtype).eps)
            return torch.atanh(q), q
        q = torch.sqrt(torch.clamp(1.0 - 4.0 * s, min=0.0))
        q = torch.clamp(q, max=1.0 - torch.finfo(s.dtype).eps)
        return 2.0 * torch.atanh(q), 0.5 * (1.0 + q)

    def value(self, zs):
        return self.f(zs[0])

    def ibp(self, bnds):
        l, u = bnds[0]
        fl, fu = self.f(l), self.f(u)
        return fl - pad(fl), fu + pad(fu)

    def _range(self, l, u):
        dmin = torch.minimum(self.fp(l), self.fp(u))
        dmax = self.fp(torch.clamp(torch.zeros_like(l), l, u))
        return dmin, dmax

    def default_params(self, bnds):
        l, u = bnds[0]
        dmin, dmax = self._range(l, u)
        fl, fu = self.f(l), self.f(u)
        wide = u > l
        chord = safe_div(fu - fl, u - l, wide)
        m = 0.5 * (l + u)
        fpm = self.fp(m)
        # crossing intervals: CROWN's lines through an endpoint, tangent inside (grid estimate;
        # any slope is sound here since the intercept is computed exactly)
        g = torch.linspace(1.0 / 16, 1.0, 16, dtype=l.dtype, device=l.device)
        zs_u = l.unsqueeze(-1) + (u - l).unsqueeze(-1) * g  # (l, u]
        up = safe_div(self.f(zs_u) - fl.unsqueeze(-1), zs_u - l.unsqueeze(-1), wide.unsqueeze(-1))
        s_up = up.max(-1).values
        zs_l = u.unsqueeze(-1) - (u - l).unsqueeze(-1) * g  # [l, u)
        lo = safe_div(fu.unsqueeze(-1) - self.f(zs_l), u.unsqueeze(-1) - zs_l, wide.unsqueeze(-1))
        s_lo = lo.max(-1).values
        convex = u <= 0
        concave = l >= 0
        sl = torch.where(convex, fpm, torch.where(concave, chord, s_lo))
        su = torch.where(convex, chord, torch.where(concave, fpm, s_up))
        return {"l": _frac(sl, dmin, dmax), "u": _frac(su, dmin, dmax)}

    def _extreme(self, l, u, s, fl, fu, upper: bool):
        """max (``upper``) or min over [l, u] of f(z) - s z (exact; broadcasting), padded."""
        gl = fl - s * l
        gu = fu - s * u
        inside = (s > 0) & (s < self.fmax_slope)
        # critical point from the detached slope: d/ds max_z (f(z) - s z) = -z* (envelope
        # theorem), and this avoids the infinite derivative of z*(s) at the range ends.
        zc, _ = self.crit(torch.clamp(s.detach(), min=torch.finfo(s.dtype).tiny))
        if not upper:
            zc = -zc  # the local min of f - s z is at -z+
        v = self.f(zc) - s * zc
        ok = inside & (zc >= l) & (zc <= u)
        scale = 1.0 + s.abs() * torch.maximum(l.abs(), u.abs())
        if upper:  # (where instead of maximum: cheaper to backpropagate)
            hi = torch.where(gu > gl, gu, gl)
            hi = torch.where(ok & (v > hi), v, hi)
            return hi + pad(hi, scale)
        lo = torch.where(gu < gl, gu, gl)
        lo = torch.where(ok & (v < lo), v, lo)
        return lo - pad(lo, scale)

    def prepare(self, bnds):
        l, u = bnds[0]
        dmin, dmax = self._range(l, u)
        return l, u, dmin, dmax - dmin, self.f(l), self.f(u)

    def lines(self, ctx, params):
        l, u, dmin, dw, fl, fu = ctx
        sl = dmin + params["l"] * dw
        su = dmin + params["u"] * dw
        bl = self._extreme(l, u, sl, fl, fu, False)
        bu = self._extreme(l, u, su, fl, fu, True)
        return [sl], bl, [su], bu


# ---------------------------------------------------------------------------------------------
# Sin / Cos


def _contains(l, u, c):
    """Whether [l, u] contains a point c + 2 pi k."""
    k = torch.ceil((l - c) / TWO_PI)
    return c + TWO_PI * k <= u


class Sin(Atom):
    """``sin(z + shift)`` (shift = 0: Sin; shift = pi/2: Cos), on intervals of any width."""

    params = ("l", "u")

    def __init__(self, shift: float = 0.0):
        super().__init__()
        self.shift = float(shift)
        self.kind = "sin" if shift == 0.0 else "cos"

    def value(self, zs):
        z = zs[0]
        return torch.sin(z) if self.shift == 0.0 else torch.cos(z)

    def ibp(self, bnds):
        l, u = bnds[0]
        a, b = l + self.shift, u + self.shift
        sa, sb = torch.sin(a), torch.sin(b)
        one = torch.ones_like(l)
        hi = torch.where(_contains(a, b, math.pi / 2), one, torch.maximum(sa, sb) + pad(one))
        lo = torch.where(_contains(a, b, -math.pi / 2), -one, torch.minimum(sa, sb) - pad(one))
        return torch.clamp(lo, min=-1.0), torch.clamp(hi, max=1.0)

    def _range(self, a, b):
        """Range of the derivative cos on [a, b]."""
        ca, cb = torch.cos(a), torch.cos(b)
        one = torch.ones_like(a)
        dmax = torch.where(_contains(a, b, 0.0), one, torch.maximum(ca, cb))
        dmin = torch.where(_contains(a, b, math.pi), -one, torch.minimum(ca, cb))
        return dmin, dmax

    def default_params(self, bnds):
        l, u = bnds[0]
        a, b = l + self.shift, u + self.shift
        dmin, dmax = self._range(a, b)
        chord = safe_div(torch.sin(b) - torch.sin(a), b - a, b > a)
        s = torch.where(b - a < math.pi, chord, torch.zeros_like(chord))
        s = torch.clamp(s, dmin, dmax)
        t = _frac(s, dmin, dmax)
        return {"l": t, "u": t.clone()}

    @staticmethod
    def _extreme(a, b, s, sa, sb, upper: bool):
        """max (``upper``) or min over [a, b] of sin(z) - s z, |s| <= 1, padded (exact up to
        rounding, any width)."""
        s = torch.clamp(s, -1.0, 1.0)
        ga = sa - s * a
        gb = sb - s * b
        sd = s.detach()  # critical points from the detached slope (envelope theorem)
        ac = torch.acos(sd)  # cos(z) = s at z = +-ac + 2 pi k
        pos = sd >= 0
        if upper:
            # local maxima at ac + 2 pi k (value r - s z): best at the smallest k for s > 0,
            # the largest for s < 0
            k = torch.where(pos, torch.ceil((a - ac) / TWO_PI), torch.floor((b - ac) / TWO_PI))
            z = ac + TWO_PI * k
        else:
            # local minima at -ac + 2 pi k: best at the largest k for s > 0, smallest for s < 0
            k = torch.where(pos, torch.floor((b + ac) / TWO_PI), torch.ceil((a + ac) / TWO_PI))
            z = -ac + TWO_PI * k
        ok = (z >= a) & (z <= b)
        v = torch.sin(z) - s * z
        scale = 1.0 + s.abs() * torch.maximum(a.abs(), b.abs())
        if upper:
            hi = torch.where(gb > ga, gb, ga)
            hi = torch.where(ok & (v > hi), v, hi)
            return hi + pad(hi, scale)
        lo = torch.where(gb < ga, gb, ga)
        lo = torch.where(ok & (v < lo), v, lo)
        return lo - pad(lo, scale)

    def prepare(self, bnds):
        l, u = bnds[0]
        a, b = l + self.shift, u + self.shift
        dmin, dmax = self._range(a, b)
        return a, b, dmin, dmax - dmin, torch.sin(a), torch.sin(b)

    def lines(self, ctx, params):
        a, b, dmin, dw, sa, sb = ctx
        sl = dmin + params["l"] * dw
        su = dmin + params["u"] * dw
        bl = self._extreme(a, b, sl, sa, sb, False)
        bu = self._extreme(a, b, su, sa, sb, True)
        # back from z' = z + shift:  s z' + c = s z + (c + s shift)
        if self.shift != 0.0:
            bl = bl + sl * self.shift
            bu = bu + su * self.shift
        return [sl], bl, [su], bu


# ---------------------------------------------------------------------------------------------
# convex / concave


class Square(Atom):
    """``z^2``: upper chord; lower tangent at ``p = l + t (u - l)`` (CROWN: midpoint)."""

    kind = "square"
    params = ("l",)

    def value(self, zs):
        return zs[0] * zs[0]

    def ibp(self, bnds):
        l, u = bnds[0]
        lo = torch.where(l >= 0, l * l, torch.where(u <= 0, u * u, torch.zeros_like(l)))
        return lo, torch.maximum(l * l, u * u)

    def default_params(self, bnds):
        l, _ = bnds[0]
        return {"l": torch.full_like(l, 0.5)}

    def prepare(self, bnds):
        l, u = bnds[0]
        return l, u - l, l + u, -l * u

    def lines(self, ctx, params):
        l, w, su, bu = ctx
        p = l + params["l"] * w
        return [2.0 * p], -p * p, [su], bu


class Exp(Atom):
    """``exp(z)``: upper chord; lower tangent at ``p = l + t (u - l)``."""

    kind = "exp"
    params = ("l",)

    def value(self, zs):
        return torch.exp(zs[0])

    def ibp(self, bnds):
        l, u = bnds[0]
        el, eu = torch.exp(l), torch.exp(u)
        return el - pad(el, el), eu + pad(eu, eu)

    def default_params(self, bnds):
        l, _ = bnds[0]
        return {"l": torch.full_like(l, 0.5)}

    def prepare(self, bnds):
        l, u = bnds[0]
        el, eu = torch.exp(l), torch.exp(u)
        wide = (u - l) > 1e-6 * (1.0 + u.abs())
        su = torch.where(wide, safe_div(eu - el, u - l, wide), eu)
        bu = el - su * l
        bu = bu + pad(bu, eu * (1.0 + l.abs()))
        return l, u - l, su, bu

    def lines(self, ctx, params):
        l, w, su, bu = ctx
        p = l + params["l"] * w
        ep = torch.exp(p)
        bl = ep * (1.0 - p)
        bl = bl - pad(bl, ep * (1.0 + p.abs()))
        return [ep], bl, [su], bu


class Softplus(Atom):
    """``log(1 + exp(z))``: convex; upper chord; lower tangent at ``p``."""

    kind = "softplus"
    params = ("l",)

    def value(self, zs):
        return torch.nn.functional.softplus(zs[0])

    def ibp(self, bnds):
        l, u = bnds[0]
        fl, fu = self.value([l]), self.value([u])
        return fl - pad(fl, 1.0 + fl), fu + pad(fu, 1.0 + fu)

    def default_params(self, bnds):
        l, _ = bnds[0]
        return {"l": torch.full_like(l, 0.5)}

    def prepare(self, bnds):
        l, u = bnds[0]
        f = torch.nn.functional.softplus
        fl, fu = f(l), f(u)
        wide = (u - l) > 1e-6 * (1.0 + u.abs())
        su = torch.where(wide, safe_div(fu - fl, u - l, wide), torch.sigmoid(u))
        bu = fl - su * l
        bu = bu + pad(bu, 1.0 + fu + l.abs())
        return l, u - l, su, bu

    def lines(self, ctx, params):
        l, w, su, bu = ctx
        f = torch.nn.functional.softplus
        p = l + params["l"] * w
        sl = torch.sigmoid(p)
        fp = f(p)
        bl = fp - sl * p
        bl = bl - pad(bl, 1.0 + fp + p.abs())
        return [sl], bl, [su], bu


class Reciprocal(Atom):
    """``1 / z`` on intervals of one sign (unbounded when 0 is in [l, u]).

    l > 0 (convex): upper chord, lower tangent at ``p``; u < 0 (concave): lower chord, upper
    tangent at ``p``; ``p = l + t (u - l)``.
    """

    kind = "reciprocal"
    params = ("l",)
    may_inf = True

    def value(self, zs):
        return torch.reciprocal(zs[0])

    def ibp(self, bnds):
        l, u = bnds[0]
        one_sign = (l > 0) | (u < 0)
        inf = torch.full_like(l, math.inf)
        ls = torch.where(one_sign, l, torch.ones_like(l))
        us = torch.where(one_sign, u, torch.ones_like(u))
        lo, hi = 1.0 / us, 1.0 / ls
        return (
            torch.where(one_sign, lo - pad(lo, lo.abs()), -inf),
            torch.where(one_sign, hi + pad(hi, hi.abs()), inf),
        )

    def default_params(self, bnds):
        l, _ = bnds[0]
        return {"l": torch.full_like(l, 0.5)}

    def prepare(self, bnds):
        l, u = bnds[0]
        pos, neg = l > 0, u < 0
        one_sign = pos | neg
        ls = torch.where(one_sign, l, torch.ones_like(l))
        us = torch.where(one_sign, u, torch.ones_like(u))
        cs, cb = -1.0 / (ls * us), 1.0 / ls + 1.0 / us
        return pos, neg, ls, us - ls, cs, cb

    def lines(self, ctx, params):
        pos, neg, ls, w, cs, cb = ctx
        p = ls + params["l"] * w
        ts, tb = -1.0 / (p * p), 2.0 / p
        scale = tb.abs() + cb.abs()
        inf = torch.full_like(ts, math.inf)
        zero = torch.zeros_like(ts)
        sl = torch.where(pos, ts, torch.where(neg, cs, zero))
        bl = torch.where(pos, tb, torch.where(neg, cb, -inf))
        su = torch.where(pos, cs, torch.where(neg, ts, zero))
        bu = torch.where(pos, cb, torch.where(neg, tb, inf))
        return [sl], bl - pad(bl, scale), [su], bu + pad(bu, scale)


class Sqrt(Atom):
    """``sqrt(z)`` for z >= 0 (inputs below 0 are treated as 0): lower chord; upper tangent."""

    kind = "sqrt"
    params = ("u",)

    def value(self, zs):
        return torch.sqrt(zs[0])

    def ibp(self, bnds):
        l, u = bnds[0]
        a, b = torch.sqrt(torch.clamp(l, min=0.0)), torch.sqrt(torch.clamp(u, min=0.0))
        return a - pad(a, a), b + pad(b, b)

    def default_params(self, bnds):
        l, _ = bnds[0]
        return {"u": torch.full_like(l, 0.5)}

    def prepare(self, bnds):
        l, u = bnds[0]
        lc, uc = torch.clamp(l, min=0.0), torch.clamp(u, min=0.0)
        ra, rb = torch.sqrt(lc), torch.sqrt(uc)
        sl = safe_div(torch.ones_like(ra), ra + rb, (ra + rb) > 0)
        bl = ra - sl * lc
        bl = bl - pad(bl, 1.0 + rb)
        return lc, uc - lc, uc > 0, 1.0 + rb, sl, bl

    def lines(self, ctx, params):
        lc, w, pos, scale, sl, bl = ctx
        tiny = torch.finfo(lc.dtype).tiny ** 0.5
        p = torch.clamp(lc + params["u"] * w, min=tiny)
        rp = torch.sqrt(p)
        su = torch.where(pos, 0.5 / rp, torch.zeros_like(rp))
        bu = torch.where(pos, 0.5 * rp, torch.zeros_like(rp))
        bu = bu + pad(bu, scale)
        return [sl], bl, [su], bu
