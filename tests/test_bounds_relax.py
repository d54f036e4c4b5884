"""Soundness of every atom's relaxation, checked directly on dense grids.

For random input intervals (hypothesis) and random relaxation parameters in [0, 1] (any value
there must be sound: alpha-CROWN moves freely in that box), the lines returned by
``lines(prepare(bounds), params)`` must satisfy ``lower line <= f(z) <= upper line`` for every
z of a dense grid of [l, u] (endpoints included), and IBP must contain f over the grid.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lyapverify.bounds.ops_bilinear import Bilinear
from lyapverify.bounds.ops_piecewise import Abs, Clip, ReluFamily
from lyapverify.bounds.ops_smooth import Exp, Reciprocal, Sin, Softplus, Sqrt, Square, SShaped

D = torch.float64
G = 401  # grid points per interval


def _intervals(draw, lo, hi, n, min_w=0.0, max_w=None):
    a = torch.tensor(draw(st.lists(st.floats(lo, hi), min_size=n, max_size=n)), dtype=D)
    if max_w is None:
        max_w = hi - lo
    w = torch.tensor(draw(st.lists(st.floats(min_w, max_w), min_size=n, max_size=n)), dtype=D)
    return a, a + w


def _check_unary(atom, l, u, f, tol=1e-9, seed=0):
    """l, u: [n] intervals. Checks IBP and relaxations for default and random params."""
    g = torch.Generator().manual_seed(seed)
    n = l.shape[0]
    B = 1
    L, U = l.reshape(B, n), u.reshape(B, n)
    t = torch.linspace(0, 1, G, dtype=D)
    z = L.unsqueeze(-1) + (U - L).unsqueeze(-1) * t  # [B, n, G]
    fz = f(z)
    lo, hi = atom.ibp([(L, U)])
    finite = torch.isfinite(fz)
    assert bool((lo.unsqueeze(-1) <= fz + tol)[finite].all()), "IBP lower bound violated"
    assert bool((hi.unsqueeze(-1) >= fz - tol)[finite].all()), "IBP upper bound violated"
    ctx = atom.prepare([(L.unsqueeze(1), U.unsqueeze(1))])
    R = 5
    params = [{k: v.unsqueeze(1) for k, v in atom.default_params([(L, U)]).items()}]
    for _ in range(3):
        params.append({k: torch.rand(B, R, n, generator=g, dtype=D) for k in atom.params})
    params.append({k: torch.zeros(B, R, n, dtype=D) for k in atom.params})
    params.append({k: torch.ones(B, R, n, dtype=D) for k in atom.params})
    for p in params:
        for v in p.values():
            assert bool(((v >= 0) & (v <= 1)).all())
        sl, bl, su, bu = atom.lines(ctx, p)
        zz = z.unsqueeze(1)  # [B, 1, n, G]
        low = sl[0].unsqueeze(-1) * zz + (0 if bl is None else bl.unsqueeze(-1))
        up = su[0].unsqueeze(-1) * zz + (0 if bu is None else bu.unsqueeze(-1))
        fz1 = fz.unsqueeze(1)
        scale = tol * (1 + fz1.abs())
        ok = torch.isfinite(fz1)
        assert bool(((low <= fz1 + scale) | ~ok | torch.isnan(low)).all()), "lower line violated"
        assert bool(((up >= fz1 - scale) | ~ok | torch.isnan(up)).all()), "upper line violated"
        assert not bool(torch.isnan(low[ok.expand_as(low)]).any())


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_relu_family(data):
    l, u = _intervals(data.draw, -5, 5, 6)
    for a in (0.0, 0.01, 0.3):
        atom = ReluFamily(a)
        _check_unary(atom, l, u, lambda z, a=a: torch.where(z >= 0, z, a * z))


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_abs(data):
    l, u = _intervals(data.draw, -5, 5, 6)
    _check_unary(Abs(), l, u, torch.abs)


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_clip(data):
    l, u = _intervals(data.draw, -8, 8, 6)
    lo = torch.tensor(data.draw(st.lists(st.floats(-3, 3), min_size=6, max_size=6)), dtype=D)
    span = torch.tensor(data.draw(st.lists(st.floats(0, 4), min_size=6, max_size=6)), dtype=D)
    hi = lo + span
    atom = Clip(lo, hi)
    _check_unary(atom, l, u, lambda z: torch.minimum(torch.maximum(z, lo[:, None]), hi[:, None]))


@pytest.mark.parametrize("fn", ["tanh", "sigmoid"])
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_s_shaped(fn, data):
    l, u = _intervals(data.draw, -10, 10, 6)
    f = torch.tanh if fn == "tanh" else torch.sigmoid
    _check_unary(SShaped(fn), l, u, f)


@pytest.mark.parametrize("shift", [0.0, math.pi / 2])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_sin_cos_any_width(shift, data):
    # includes intervals wider than 2 pi and far from 0
    l, u = _intervals(data.draw, -30, 30, 6, max_w=15.0)
    f = torch.sin if shift == 0.0 else torch.cos
    _check_unary(Sin(shift), l, u, f)


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_sin_narrow(data):
    l, u = _intervals(data.draw, -13, 13, 6, max_w=0.05)
    _check_unary(Sin(0.0), l, u, torch.sin)


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_square_exp_softplus(data):
    l, u = _intervals(data.draw, -6, 6, 6)
    _check_unary(Square(), l, u, lambda z: z * z)
    _check_unary(Exp(), l, u, torch.exp)
    _check_unary(Softplus(), l, u, torch.nn.functional.softplus)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_reciprocal(data):
    l, u = _intervals(data.draw, 0.05, 6, 4)
    _check_unary(Reciprocal(), l, u, torch.reciprocal)
    _check_unary(Reciprocal(), -u, -l, torch.reciprocal)
    # an interval containing 0: unbounded, but still no violation
    lo, hi = Reciprocal().ibp([(torch.tensor([[-1.0]], dtype=D), torch.tensor([[2.0]], dtype=D))])
    assert lo.item() == -math.inf and hi.item() == math.inf


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_sqrt(data):
    l, u = _intervals(data.draw, 0.0, 9, 6)
    _check_unary(Sqrt(), l, u, torch.sqrt)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_bilinear(data):
    n = 5
    lx, ux = _intervals(data.draw, -4, 4, n)
    ly, uy = _intervals(data.draw, -4, 4, n)
    atom = Bilinear()
    B, K = 1, 31
    t = torch.linspace(0, 1, K, dtype=D)
    X = lx[:, None, None] + (ux - lx)[:, None, None] * t[None, :, None]
    Y = ly[:, None, None] + (uy - ly)[:, None, None] * t[None, None, :]
    H = X * Y  # [n, K, K]
    L = [(lx.reshape(B, n), ux.reshape(B, n)), (ly.reshape(B, n), uy.reshape(B, n))]
    lo, hi = atom.ibp(L)
    assert bool(
        (lo[0][:, None, None] <= H + 1e-12).all() and (hi[0][:, None, None] >= H - 1e-12).all()
    )
    ctx = atom.prepare([(a.unsqueeze(1), b.unsqueeze(1)) for a, b in L])
    g = torch.Generator().manual_seed(1)
    for p in (
        {k: v.unsqueeze(1) for k, v in atom.default_params(L).items()},
        {k: torch.rand(B, 3, n, generator=g, dtype=D) for k in atom.params},
    ):
        (sx, sy), bl, (tx, ty), bu = atom.lines(ctx, p)
        low = sx[0][..., None, None] * X + sy[0][..., None, None] * Y + bl[0][..., None, None]
        up = tx[0][..., None, None] * X + ty[0][..., None, None] * Y + bu[0][..., None, None]
        assert bool((low <= H + 1e-9).all()), "McCormick lower violated"
        assert bool((up >= H - 1e-9).all()), "McCormick upper violated"


def test_float32_padding_sin():
    """float32 relaxations of sin are still sound at float64-evaluated points (padding)."""
    g = torch.Generator().manual_seed(0)
    l = (torch.rand(1, 200, generator=g) * 24 - 12).to(torch.float32)
    u = l + torch.rand(1, 200, generator=g).to(torch.float32) * 0.5
    atom = Sin(0.0)
    ctx = atom.prepare([(l.unsqueeze(1), u.unsqueeze(1))])
    p = {k: torch.rand(1, 4, 200, generator=g) for k in atom.params}
    sl, bl, su, bu = atom.lines(ctx, p)
    t = torch.linspace(0, 1, 101, dtype=D)
    z = l.double().unsqueeze(-1) + (u - l).double().unsqueeze(-1) * t
    fz = torch.sin(z).unsqueeze(1)
    zz = z.unsqueeze(1)
    assert bool((sl[0].double().unsqueeze(-1) * zz + bl.double().unsqueeze(-1) <= fz).all())
    assert bool((su[0].double().unsqueeze(-1) * zz + bu.double().unsqueeze(-1) >= fz).all())
