"""Whole-graph soundness: the external graphs, the benchmark graphs, and random compositions.

Every method's bounds contain sampled outputs (and the linear bounds hold at the samples);
CROWN is never looser than IBP; alpha-CROWN never looser than CROWN.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import EXTERNAL_CASES
from hypothesis import given, settings
from hypothesis import strategies as st

from lyapverify.bounds import BoundedGraph, compute_bounds
from lyapverify.bounds.examples import (
    PathTrackingQuadratic,
    PendulumDecrease,
    TanhBilinear,
    random_boxes,
)
from lyapverify.bounds.testing import check_sound


def _three(bg, xl, xu, tol=1e-4, alpha_iterations=5, **kw):
    """IBP, CROWN and alpha-CROWN: sound at samples; CROWN >= IBP, alpha >= CROWN."""
    ri, _, _ = check_sound(bg, xl, xu, method="ibp", rtol=tol, atol=tol, **kw)
    rc, _, _ = check_sound(bg, xl, xu, method="crown", rtol=tol, atol=tol, **kw)
    ra, _, _ = check_sound(
        bg,
        xl,
        xu,
        method="alpha-crown",
        rtol=tol,
        atol=tol,
        alpha_iterations=alpha_iterations,
        **kw,
    )
    assert bool((rc.lb >= ri.lb).all() and (rc.ub <= ri.ub).all()), "CROWN looser than IBP"
    assert bool((ra.lb >= rc.lb).all() and (ra.ub <= rc.ub).all()), "alpha-CROWN looser than CROWN"
    return ri, rc, ra


@pytest.mark.parametrize("case", EXTERNAL_CASES)
def test_external_graphs_sound(external_dir, case):
    d = external_dir / case
    info = json.loads((d / "case.json").read_text())
    lo = torch.tensor(info["box_lower"], dtype=torch.float32)
    hi = torch.tensor(info["box_upper"], dtype=torch.float32)
    g = torch.Generator().manual_seed(1)
    B = 12
    span = hi - lo
    half = span / 2 * 2.0 ** -(1 + 5 * torch.rand(B, 2, generator=g))
    c = lo + half + (span - 2 * half) * torch.rand(B, 2, generator=g)
    xl, xu = c - half, c + half
    for part in ("controller", "lyapunov"):
        bg = BoundedGraph(d / f"{part}.onnx")
        tol = 1e-4 if part == "controller" else 3e-5
        ri, rc, ra = _three(bg, xl, xu, tol=tol)
        if part == "lyapunov":  # CROWN pays here
            assert bool((rc.ub - rc.lb).mean() < (ri.ub - ri.lb).mean())
    dyn = BoundedGraph(d / "dynamics.onnx")
    ul, uu = torch.tensor(info["u_lower"]), torch.tensor(info["u_upper"])
    _three(dyn, (xl, ul.expand(B, -1)), (xu, uu.expand(B, -1)))


@pytest.mark.parametrize(
    "name,make,n,lo,hi,B",
    [
        ("pendulum_M1", lambda: PendulumDecrease(M=1), 2, -12, 12, 24),
        ("pendulum_M3", lambda: PendulumDecrease(M=3, sigma=(0.3, 1.5, 1.2)), 2, -12, 12, 8),
        ("path_tracking", lambda: PathTrackingQuadratic(), 2, -3, 3, 24),
        ("tanh_bilinear", lambda: TanhBilinear(), 3, -2, 2, 24),
    ],
)
def test_benchmark_graphs_sound(name, make, n, lo, hi, B):
    mod = make()
    bg = BoundedGraph(mod, input_shapes=(n,))
    xl, xu = random_boxes(B, n, lo, hi, seed=2)
    with torch.no_grad():
        _three(bg, xl, xu, tol=1e-4, alpha_iterations=4 if name == "pendulum_M3" else 6)
        # C rows: F and a combination of the next state, per box and shared
        C = torch.zeros(2, bg.k)
        C[0, 0] = 1.0
        C[1, 1:] = torch.linspace(-1, 1, bg.k - 1)
        check_sound(bg, xl, xu, method="crown", C=C, rtol=1e-4, atol=1e-4)
        Cb = C.unsqueeze(0).repeat(B, 1, 1) * torch.rand(B, 1, 1)
        check_sound(bg, xl, xu, method="crown", C=Cb, rtol=1e-4, atol=1e-4)


def test_float64_tighter_and_sound():
    mod = PendulumDecrease(M=1).double()
    bg = BoundedGraph(mod, input_shapes=(2,), dtype=torch.float64)
    xl, xu = random_boxes(16, 2, seed=3, dtype=torch.float64)
    with torch.no_grad():
        r, _, _ = check_sound(bg, xl, xu, method="crown", rtol=1e-10, atol=1e-10)
    assert r.lb.dtype == torch.float64
    lb, ub = compute_bounds(mod, xl, xu, method="crown", input_shapes=(2,))
    assert lb.dtype == torch.float64 and torch.allclose(lb, r.lb.detach())


# ---------------------------------------------------------------------------------------------
# random compositions

LAYERS = [
    "linear",
    "relu",
    "leaky",
    "tanh",
    "sigmoid",
    "sin",
    "cos",
    "abs",
    "clamp",
    "square",
    "product",
    "softmax",
    "sum_concat",
    "max_const",
    "div",
    "sqrt",
    "exp",
]


class RandomNet(torch.nn.Module):
    def __init__(self, layers, seed):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.layers = list(layers)
        self.lins = torch.nn.ModuleList()
        w = 3
        for name in self.layers:
            if name == "linear":
                lin = torch.nn.Linear(w, 4)
                with torch.no_grad():
                    lin.weight.copy_(torch.randn(4, w, generator=g))
                    lin.bias.copy_(torch.randn(4, generator=g) * 0.5)
                self.lins.append(lin)
                w = 4
            elif name == "sum_concat":
                w = w + 1

    def forward(self, x):  # noqa: C901 - a test graph exercising many operators
        h = x
        li = 0
        for name in self.layers:
            if name == "linear":
                h = self.lins[li](h)
                li += 1
            elif name == "relu":
                h = torch.relu(h)
            elif name == "leaky":
                h = torch.nn.functional.leaky_relu(h, 0.05)
            elif name == "tanh":
                h = torch.tanh(h)
            elif name == "sigmoid":
                h = torch.sigmoid(h)
            elif name == "sin":
                h = torch.sin(h)
            elif name == "cos":
                h = torch.cos(h)
            elif name == "abs":
                h = h.abs()
            elif name == "clamp":
                h = torch.clamp(h, -1.0, 0.7)
            elif name == "square":
                h = h**2
            elif name == "product":
                h = h * torch.roll(h, 1, dims=1)
            elif name == "softmax":
                h = torch.softmax(h, dim=1) * h.shape[1]
            elif name == "sum_concat":
                h = torch.cat([h, h.sum(dim=1, keepdim=True)], dim=1)
            elif name == "max_const":
                h = torch.maximum(h, torch.tensor(0.2))
            elif name == "div":
                h = h / (1.5 + torch.cos(h))
            elif name == "sqrt":
                h = torch.sqrt(h * h + 0.25)
            elif name == "exp":
                h = torch.exp(torch.clamp(h, -3.0, 3.0))
        return torch.cat([h, x[:, :1] * h[:, :1]], dim=1)


@settings(max_examples=25, deadline=None)
@given(
    layers=st.lists(st.sampled_from(LAYERS), min_size=2, max_size=6),
    seed=st.integers(0, 1000),
    width=st.floats(0.01, 2.0),
)
def test_random_compositions(layers, seed, width):
    mod = RandomNet(["linear"] + layers, seed)
    bg = BoundedGraph(mod, input_shapes=(3,))
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(3, 3, generator=g)
    w = width * torch.rand(3, 3, generator=g)
    with torch.no_grad():
        _three(bg, c - w, c + w, tol=2e-4, alpha_iterations=4, mag_tol=256)


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(
    layers=st.lists(st.sampled_from(LAYERS), min_size=2, max_size=8),
    seed=st.integers(0, 10**6),
    width=st.sampled_from([0.01, 0.1, 0.5, 1.0, 3.0]),
)
def test_random_compositions_many(layers, seed, width):
    mod = RandomNet(["linear"] + layers, seed)
    bg = BoundedGraph(mod, input_shapes=(3,))
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(6, 3, generator=g)
    w = width * torch.rand(6, 3, generator=g)
    with torch.no_grad():
        _three(bg, c - w, c + w, tol=2e-4, alpha_iterations=8, mag_tol=256)


def test_huge_intermediate_values_float64_and_magnitude():
    """sin of squares of squares (arguments ~1e6): float32 affine rounding (~eps * 1e6) shows
    in the bounds, which ``magnitude`` reports; in float64 the bounds hold tightly."""
    mod = RandomNet(["linear", "square", "square", "square", "sin"], 27016)
    g = torch.Generator().manual_seed(27016)
    c = torch.randn(6, 3, generator=g)
    w = 0.01 * torch.rand(6, 3, generator=g)
    bg32 = BoundedGraph(mod, input_shapes=(3,))
    with torch.no_grad():
        r32 = bg32.bound(c - w, c + w, return_magnitude=True)
    assert float(r32.magnitude.max()) > 1e5
    bg64 = BoundedGraph(mod, input_shapes=(3,), dtype=torch.float64)
    with torch.no_grad():
        check_sound(bg64, (c - w).double(), (c + w).double(), method="crown", rtol=1e-9, atol=1e-9)
        check_sound(bg32, c - w, c + w, method="crown", rtol=2e-4, atol=2e-4, mag_tol=256)
