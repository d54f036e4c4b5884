"""Graph loading and GraphModule: agreement with onnxruntime, re-export, load-time validation."""

from __future__ import annotations

import io
import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from conftest import EXTERNAL_CASES
from onnx import TensorProto, helper

from lyapverify.bounds import BoundedGraph, GraphModule, compute_bounds, load_graph
from lyapverify.bounds.examples import PathTrackingQuadratic, PendulumDecrease, TanhBilinear
from lyapverify.errors import ModelError, UnsupportedOperatorError, UserError


def _export(module, example, names=("x",)):
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            example,
            buf,
            dynamo=False,
            do_constant_folding=False,
            opset_version=17,
            input_names=list(names),
            output_names=["y"],
            dynamic_axes={**{n: {0: "B"} for n in names}, "y": {0: "B"}},
        )
    return buf.getvalue()


def _ort(model_bytes_or_path, feeds):
    sess = ort.InferenceSession(model_bytes_or_path, providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)


@pytest.mark.parametrize("case", EXTERNAL_CASES)
@pytest.mark.parametrize("part", ["controller", "lyapunov", "dynamics"])
def test_external_graphmodule_matches_onnxruntime(external_dir, case, part):
    path = external_dir / case / f"{part}.onnx"
    g = load_graph(path)
    gm = g.as_module()
    gen = torch.Generator().manual_seed(0)
    ins = [torch.rand((37,) + f, generator=gen) * 24 - 12 for f in g.input_feat]
    ref = _ort(str(path), {n: t.numpy() for n, t in zip(g.input_names, ins, strict=True)})[0]
    out = gm(*ins).detach().numpy()
    np.testing.assert_allclose(out, ref, rtol=2e-5, atol=1e-4 * (1 + np.abs(ref).max()) * 1e-2)
    # the bound engine's own evaluation agrees too
    bg = BoundedGraph(path)
    flat = torch.cat([t.reshape(37, -1) for t in ins], 1)
    np.testing.assert_allclose(bg.forward(flat).numpy(), ref.reshape(37, -1), rtol=2e-5, atol=1e-3)
    # float64
    out64 = gm.double()(*[t.double() for t in ins]).detach().numpy()
    np.testing.assert_allclose(out64, ref, rtol=2e-5, atol=1e-3)


@pytest.mark.parametrize(
    "make",
    [
        lambda: PendulumDecrease(M=2, sigma=(0.4, 1.6)),
        lambda: PathTrackingQuadratic(),
        lambda: TanhBilinear(),
    ],
)
def test_examples_graphmodule_and_reexport(make):
    mod = make()
    n = 3 if isinstance(mod, TanhBilinear) else 2
    g = load_graph(mod, input_shapes=(n,))
    gm = g.as_module()
    x = torch.randn(11, n)
    with torch.no_grad():
        ref = mod(x)
        np.testing.assert_allclose(gm(x).numpy(), ref.numpy(), rtol=1e-5, atol=1e-5)

    class Outer(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = GraphModule(load_graph(onnx.load_from_string(_export(mod, (x,)))))

        def forward(self, z):
            return 2.0 * self.inner(z) + 1.0

    outer = Outer()
    data = _export(outer, (x[:3],))
    for B in (1, 5, 23):  # dynamic batch survives the re-export
        xb = torch.randn(B, n)
        (y,) = _ort(data, {"x": xb.numpy()})
        with torch.no_grad():
            np.testing.assert_allclose(y, (2.0 * mod(xb) + 1.0).numpy(), rtol=1e-5, atol=1e-4)
    # and the re-exported graph loads and bounds
    lb, ub = compute_bounds(onnx.load_from_string(data), -torch.ones(4, n), torch.ones(4, n))
    assert lb.shape == (4, mod(x).shape[1]) and bool((lb <= ub).all())


def test_composed_closed_loop_reexport(external_dir):
    """controller + dynamics + lyapunov from ONNX, wrapped as GraphModules, re-exported."""
    case = external_dir / "pendulum_state_feedback"
    ctrl = load_graph(case / "controller.onnx").as_module()
    dyn = load_graph(case / "dynamics.onnx").as_module()
    lyap = load_graph(case / "lyapunov.onnx").as_module()

    class Step(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.ctrl, self.dyn, self.lyap = ctrl, dyn, lyap

        def forward(self, x):
            xn = self.dyn(x, self.ctrl(x))
            return torch.cat([self.lyap(xn) - 0.999 * self.lyap(x), xn], 1)

    step = Step()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(64, 2, generator=g) * 24 - 12
    data = _export(step, (x[:2],))
    (y,) = _ort(data, {"x": x.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(y, step(x).numpy(), rtol=1e-4, atol=1e-2)
    from lyapverify.bounds.testing import check_sound

    xl = torch.rand(64, 2, generator=g) * 20 - 10
    xu = xl + 0.3
    # float64: sound to rounding of the sampled evaluation
    bg64 = BoundedGraph(onnx.load_from_string(data), dtype=torch.float64)
    for m in ("ibp", "crown"):
        check_sound(bg64, xl.double(), xu.double(), method=m, rtol=1e-9, atol=1e-9)
    # float32 (no outward rounding): within the engine's documented eps * magnitude allowance;
    # V reaches ~1e4 here, so a plain relative tolerance on the output is not enough.
    bg = BoundedGraph(onnx.load_from_string(data))
    for m in ("ibp", "crown"):
        check_sound(bg, xl, xu, method=m, rtol=1e-4, atol=1e-3, mag_tol=256)


def test_batch_dependent_shapes_and_constants():
    class M(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(4, 3)

        def forward(self, x):
            z = x.reshape(x.shape[0], 2, 2).flatten(1)  # Shape/Gather/Concat -> Reshape
            ones = torch.ones(x.shape[0], 1)  # ConstantOfShape of a batch-size shape
            zz = torch.zeros_like(x[:, :1]) + self.lin(torch.zeros_like(x))[:, :1]  # param on batch
            return torch.cat([self.lin(torch.tanh(z)), ones, zz, x.unsqueeze(1).squeeze(1)], 1)

    m = M()
    g = load_graph(m, input_shapes=(4,))
    gm = g.as_module()
    for B in (1, 3, 8):
        x = torch.randn(B, 4)
        with torch.no_grad():
            np.testing.assert_allclose(gm(x).numpy(), m(x).numpy(), rtol=1e-6, atol=1e-6)
    bg = BoundedGraph(m, input_shapes=(4,))
    xl = -torch.ones(5, 4)
    lb, ub = bg.bound(xl, -xl).lb, bg.bound(xl, -xl).ub
    assert bool(torch.allclose(lb[:, 3], torch.ones(5))) and bool(
        torch.allclose(ub[:, 3], torch.ones(5))
    )
    # live binding: a parameter change shows up in the batch-shaped part too
    with torch.no_grad():
        m.lin.bias.add_(1.0)
        y = m(torch.zeros(2, 4))
    np.testing.assert_allclose(
        bg.forward(torch.zeros(2, 4)).detach().numpy(), y.numpy(), rtol=1e-6, atol=1e-6
    )


def _onnx_model(nodes, inputs, outputs, inits=()):
    g = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(inits))
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_unsupported_operator_named_at_load():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 3])
    model = _onnx_model(
        [
            helper.make_node("Relu", ["x"], ["h"], name="ok"),
            helper.make_node("Floor", ["h"], ["y"], name="my_floor"),
        ],
        [x],
        [y],
    )
    with pytest.raises(UnsupportedOperatorError) as ei:
        load_graph(model)
    msg = str(ei.value)
    assert "Floor" in msg and "my_floor" in msg and len(msg.splitlines()) == 1
    with pytest.raises(UnsupportedOperatorError):
        compute_bounds(model, torch.zeros(1, 3), torch.ones(1, 3))


def test_unsupported_usage_named_at_load():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 3])
    three = helper.make_tensor("e", TensorProto.FLOAT, [], [3.0])
    model = _onnx_model(
        [helper.make_node("Pow", ["x", "e"], ["y"], name="cube")], [x], [y], [three]
    )
    with pytest.raises(UnsupportedOperatorError, match="cube"):
        load_graph(model)  # validated when the model is loaded, not when bounded
    with pytest.raises(UnsupportedOperatorError, match="exponent 3"):
        BoundedGraph(model)


def test_user_errors():
    m = torch.nn.Linear(2, 1)
    bg = BoundedGraph(m, input_shapes=(2,))
    with pytest.raises(UserError, match="method"):
        bg.bound(torch.zeros(1, 2), torch.ones(1, 2), method="magic")
    with pytest.raises(UserError, match="lower > upper"):
        bg.bound(torch.ones(1, 2), torch.zeros(1, 2))
    with pytest.raises(UserError):
        bg.bound(torch.zeros(1, 3), torch.ones(1, 3))
    with pytest.raises(ModelError):
        load_graph(m)  # a module needs input shapes
    with pytest.raises(ModelError):
        load_graph("/nonexistent/model.onnx")
