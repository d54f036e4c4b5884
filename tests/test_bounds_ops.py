"""Per-operator containment (hypothesis): sampled outputs lie within the IBP, CROWN and
alpha-CROWN bounds and between the returned linear bounds; CROWN is never looser than IBP
and alpha-CROWN never looser than CROWN."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from lyapverify.bounds import BoundedGraph
from lyapverify.bounds.testing import check_sound

torch.manual_seed(0)


class OpNet(torch.nn.Module):
    """``x -> fn(L1 x)`` concatenated with ``L2 fn(L1 x)``: an operator between affine layers."""

    def __init__(self, fn, n=2, width=4, seed=0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.fn = fn
        self.l1 = torch.nn.Linear(n, width)
        with torch.no_grad():
            w_out = fn(torch.zeros(1, width)).reshape(1, -1).shape[1]
        self.k = min(w_out, 4)
        self.l2 = torch.nn.Linear(self.k, 2)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g))

    def forward(self, x):
        h = self.fn(self.l1(x))
        return torch.cat(
            [h.reshape(h.shape[0], -1), self.l2(h.reshape(h.shape[0], -1)[:, : self.k])], 1
        )


def _mm(h):
    a = h.reshape(h.shape[0], 2, 2)
    return torch.matmul(a, a.transpose(1, 2) + 1.0) + torch.matmul(a, torch.tanh(a))


_QP = torch.tensor(
    [[2.0, 0.5, 0.0, -1.0], [0.3, 1.0, 0.2, 0.0], [0.0, 0.2, 0.5, 0.1], [0.0, -0.4, 0.1, 3.0]]
)
_QP2 = torch.tensor([[1.0, -2.0], [0.0, -0.5]])  # indefinite

OPS = {
    "relu": torch.relu,
    "leaky": lambda h: torch.nn.functional.leaky_relu(h, 0.1),
    "tanh": torch.tanh,
    "sigmoid": torch.sigmoid,
    "sin": torch.sin,
    "cos": torch.cos,
    "abs": torch.abs,
    "clamp": lambda h: torch.clamp(h, -0.5, 1.0),
    "clamp_min": lambda h: torch.clamp(h, min=0.3),
    "clamp_max": lambda h: torch.clamp(h, max=-0.2),
    "max_const": lambda h: torch.maximum(h, torch.tensor(0.25)),
    "min_const": lambda h: torch.minimum(h, torch.tensor([0.1, -0.3, 0.0, 2.0])),
    "max_two": lambda h: torch.cat(
        [torch.maximum(h[:, :2], h[:, 2:]), torch.minimum(h[:, :2], h[:, 2:])], 1
    ),
    "pow2": lambda h: h**2,
    "mul_self": lambda h: h * h,
    "sqrt": lambda h: torch.sqrt(h * h + 0.1),
    "exp": lambda h: torch.exp(0.5 * h),
    "reciprocal": lambda h: 1.0 / (h * h + 0.5),
    "div_bounded": lambda h: h[:, :2] / (2.0 + torch.sin(h[:, 2:])),
    "bilinear": lambda h: torch.cat([h[:, :2] * h[:, 2:], h[:, 0:1] * h], 1),
    "matmul_bilinear": _mm,
    "softmax": lambda h: torch.softmax(h, dim=-1) * 3.0,
    "reduce": lambda h: torch.cat([h.sum(1, keepdim=True), h.mean(1, keepdim=True), h], 1),
    "layout": lambda h: torch.cat(
        [
            h.reshape(-1, 2, 2).transpose(1, 2).flatten(1),
            h[:, [3, 0]],
            h[:, 1:2],
            h.unsqueeze(1).squeeze(1),
        ],
        1,
    ),
    "softplus": torch.nn.functional.softplus,
    "quadratic_form": lambda h: torch.cat(
        [
            (h * (h @ _QP)).sum(dim=1, keepdim=True),
            (h[:, :2] * (h[:, :2] @ _QP2)).sum(1, keepdim=True),
        ],
        1,
    ),
    "relu_clamp_chain": lambda h: -(torch.relu(1.5 - (torch.relu(h + 0.5) - 0.5)) - 1.5),
}

_cache: dict = {}


def _bg(name):
    if name not in _cache:
        _cache[name] = BoundedGraph(OpNet(OPS[name]), input_shapes=(2,))
    return _cache[name]


def _check_all(bg, xl, xu, tol=1e-4):
    r_ibp, _, _ = check_sound(bg, xl, xu, method="ibp", rtol=tol, atol=tol)
    r_cr, _, _ = check_sound(bg, xl, xu, method="crown", rtol=tol, atol=tol)
    r_al, _, _ = check_sound(
        bg, xl, xu, method="alpha-crown", rtol=tol, atol=tol, alpha_iterations=6
    )
    assert bool((r_cr.lb >= r_ibp.lb).all() and (r_cr.ub <= r_ibp.ub).all()), (
        "CROWN looser than IBP"
    )
    assert bool((r_al.lb >= r_cr.lb).all() and (r_al.ub <= r_cr.ub).all()), (
        "alpha looser than CROWN"
    )
    return r_ibp, r_cr, r_al


boxes = st.tuples(
    st.lists(st.floats(-3, 3), min_size=2, max_size=2),
    st.lists(st.floats(0, 1.5), min_size=2, max_size=2),
)


@pytest.mark.parametrize("name", sorted(OPS))
@settings(max_examples=6, deadline=None, derandomize=True)  # the same draws on every run
@given(box=boxes)
def test_operator_containment(name, box):
    c, w = box
    c = torch.tensor([c, [-v for v in c]], dtype=torch.float32)
    w = torch.tensor([w, w[::-1]], dtype=torch.float32)
    _check_all(_bg(name), c - w, c + w)


def test_sin_wide_intervals():
    bg = _bg("sin")
    xl = torch.tensor([[-20.0, -5.0], [0.0, 0.0], [3.0, -1.0]])
    xu = torch.tensor([[20.0, 5.0], [1e-3, 0.0], [3.5, 1.0]])
    r, _, _ = _check_all(bg, xl, xu)
    assert bool((r[0] if isinstance(r, tuple) else r).lb.isfinite().all())


def test_clamp_chain_fused_and_tight():
    """The exported ReLU clamp chain becomes one Clip atom, bounded as tightly as a Clip."""
    chain, clip = _bg("relu_clamp_chain"), _bg("clamp")
    kinds = [a.kind for a in chain.plan(False).atoms[1:]]
    assert kinds == ["clip"], kinds
    g = torch.Generator().manual_seed(3)
    xl = torch.rand(64, 2, generator=g) * 6 - 3
    xu = xl + torch.rand(64, 2, generator=g)
    a = chain.bound(xl, xu, method="crown")
    # the same function written with torch.clamp (clip to [-0.5, 1.5]) gets the same bounds
    b = BoundedGraph(OpNet(lambda h: torch.clamp(h, -0.5, 1.5)), input_shapes=(2,)).bound(xl, xu)
    assert torch.allclose(a.lb, b.lb, atol=1e-5) and torch.allclose(a.ub, b.ub, atol=1e-5)
    assert clip is not None


def test_quadratic_form_is_a_sum_of_squares():
    """sum(a * (a @ P)) with constant P becomes squares of linear forms (no McCormick)."""
    kinds = [a.kind for a in _bg("quadratic_form").plan(False).atoms[1:]]
    assert kinds == ["square", "square"], kinds


def _onnx_single(node_fn, n=3, extra_inits=(), out_shape=None):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", n])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B"] + list(out_shape or [n]))
    nodes = node_fn()
    g = helper.make_graph(nodes, "g", [x], [y], initializer=list(extra_inits))
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def _init(name, arr):
    import numpy as np

    return numpy_helper.from_array(
        np.asarray(arr, dtype=np.float32 if np.asarray(arr).dtype.kind == "f" else np.int64), name
    )


ONNX_CASES = {
    "leaky_gt1": lambda: _onnx_single(
        lambda: [helper.make_node("LeakyRelu", ["x"], ["y"], alpha=2.5)]
    ),
    "clip_inputs": lambda: _onnx_single(
        lambda: [helper.make_node("Clip", ["x", "lo", "hi"], ["y"])],
        extra_inits=[_init("lo", -0.5), _init("hi", 0.7)],
    ),
    "min_max_const": lambda: _onnx_single(
        lambda: [
            helper.make_node("Max", ["x", "c"], ["t"]),
            helper.make_node("Min", ["t", "d"], ["y"]),
        ],
        extra_inits=[_init("c", [0.1, -0.2, 0.3]), _init("d", 0.5)],
    ),
    "reciprocal_sqrt": lambda: _onnx_single(
        lambda: [
            helper.make_node("Mul", ["x", "x"], ["s"]),
            helper.make_node("Add", ["s", "one"], ["t"]),
            helper.make_node("Sqrt", ["t"], ["r"]),
            helper.make_node("Reciprocal", ["r"], ["y"]),
        ],
        extra_inits=[_init("one", 1.0)],
    ),
    "gather_squeeze": lambda: _onnx_single(
        lambda: [
            helper.make_node("Gather", ["x", "idx"], ["g"], axis=1),
            helper.make_node("Unsqueeze", ["g", "ax"], ["u"]),
            helper.make_node("Squeeze", ["u", "ax"], ["s"]),
            helper.make_node("Flatten", ["s"], ["f"], axis=1),
            helper.make_node("Exp", ["f"], ["y"]),
        ],
        extra_inits=[_init("idx", [2, 0]), _init("ax", [2])],
        out_shape=[2],
    ),
    "reducesum_axes": lambda: _onnx_single(
        lambda: [
            helper.make_node("Tanh", ["x"], ["t"]),
            helper.make_node("ReduceSum", ["t", "ax"], ["y"], keepdims=1),
        ],
        extra_inits=[_init("ax", [1])],
        out_shape=[1],
    ),
    "sub_neg_div": lambda: _onnx_single(
        lambda: [
            helper.make_node("Sigmoid", ["x"], ["s"]),
            helper.make_node("Sub", ["two", "s"], ["d"]),
            helper.make_node("Neg", ["x"], ["nx"]),
            helper.make_node("Div", ["nx", "d"], ["y"]),
        ],
        extra_inits=[_init("two", 2.0)],
    ),
}


@pytest.mark.parametrize("name", sorted(ONNX_CASES))
@settings(max_examples=5, deadline=None)
@given(
    box=st.tuples(
        st.lists(st.floats(-3, 3), min_size=3, max_size=3),
        st.lists(st.floats(0, 2), min_size=3, max_size=3),
    )
)
def test_onnx_operator_containment(name, box):
    if name not in _cache:
        _cache[name] = BoundedGraph(ONNX_CASES[name]())
    c, w = (torch.tensor([v], dtype=torch.float32) for v in box)
    _check_all(_cache[name], c - w, c + w)


def test_reciprocal_of_interval_containing_zero_is_unbounded_not_nan():
    m = _onnx_single(lambda: [helper.make_node("Reciprocal", ["x"], ["y"])])
    bg = BoundedGraph(m)
    r = bg.bound(torch.tensor([[-1.0, 0.5, 1.0]]), torch.tensor([[1.0, 2.0, 3.0]]), method="crown")
    assert r.lb[0, 0] == -math.inf and r.ub[0, 0] == math.inf
    assert torch.allclose(r.lb[0, 1:], torch.tensor([0.5, 1 / 3.0]), atol=1e-5)


def test_softmax_upper_bound_at_the_corner_found_by_hypothesis():
    """The box a random draw of test_operator_containment found in CI: row 1 of
    c = (1.75, 0.5), w = (0, 1.5), i.e. x0 in [-3.25, -0.25], x1 = -0.5 (zero width). IBP
    summed the Exp intervals as centre +- radius; with u ~ 1.6e5 >> l ~ 2 that rounding cost
    l in float32 and put the bound 3.4e-4 below the value at the corner."""
    c = torch.tensor([[-1.75, -0.5]])
    w = torch.tensor([[1.5, 0.0]])
    _check_all(_bg("softmax"), c - w, c + w)


def test_ibp_sum_of_wide_exp_intervals_keeps_the_lower_endpoint():
    """``sum_i exp(x_i)`` with ``exp(u) >> exp(l)``: the lower bound is ``sum exp(l_i)`` to float32
    precision of that value (not of the intervals' width, which a centre +- radius sum loses)."""
    bg = BoundedGraph(_Lambda(lambda x: torch.exp(x).sum(1, keepdim=True)), input_shapes=(3,))
    xl = torch.tensor([[0.81493, 1.331585, 0.619979]])
    xu = torch.tensor([[11.974287, 9.208139, 4.032927]])
    true_lo = float(torch.exp(xl.double()).sum())
    for method in ("ibp", "crown"):
        lb = float(bg.bound(xl, xu, method=method).lb[0, 0])
        assert lb <= true_lo, method
        assert lb >= true_lo * (1 - 1e-5), (method, lb, true_lo)


class _Lambda(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)
