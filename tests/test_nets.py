"""Controllers and certificates: formulas, saturation, Appendix F shapes, state dicts, ONNX models."""

from __future__ import annotations

import math

import numpy as np
import onnx
import pytest
import torch
from conftest import EXTERNAL_CASES
from onnx import numpy_helper

from lyapverify import nets
from lyapverify.errors import ModelError
from lyapverify.export import run_onnxruntime, to_onnx
from lyapverify.systems import get_system


def _x(n, B=256, scale=3.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, n, generator=g) * 2 - 1) * scale


def test_mlp_architectures_of_appendix_f():
    p = get_system("pendulum")
    c = nets.appendix_f_controller(p)
    lin = [m for m in c.net.layers if isinstance(m, torch.nn.Linear)]
    assert len(lin) == 4 and [m.out_features for m in lin] == [8, 8, 8, 1]
    assert any(isinstance(m, torch.nn.LeakyReLU) for m in c.net.layers)
    V = nets.appendix_f_lyapunov(p)
    assert isinstance(V, nets.NeuralLyapunov)
    assert [m.out_features for m in V.phi.layers if isinstance(m, torch.nn.Linear)] == [
        16,
        16,
        8,
        1,
    ]
    q = get_system("quadrotor2d")
    assert [
        m.out_features
        for m in nets.appendix_f_controller(q).net.layers
        if isinstance(m, torch.nn.Linear)
    ] == [8, 2]
    assert isinstance(nets.appendix_f_lyapunov(q), nets.QuadraticLyapunov)


@pytest.mark.parametrize("name", ["pendulum", "path_tracking", "quadrotor2d"])
@pytest.mark.parametrize("clamp", ["relu", "clip"])
def test_controller_equilibrium_and_saturation(name, clamp):
    torch.manual_seed(0)
    s = get_system(name)
    c = nets.make_controller(s, (8, 8), clamp=clamp)
    with torch.no_grad():
        for m in c.net.layers:
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(20.0)  # make it saturate
        assert torch.allclose(c(s.x_eq[None]), s.u_eq[None], atol=1e-5)
        u = c(_x(s.n, scale=2.0))
    assert bool((u >= s.u_lower - 1e-6).all() and (u <= s.u_upper + 1e-6).all())
    assert bool(((u - s.u_lower).abs() < 1e-6).any() or ((u - s.u_upper).abs() < 1e-6).any())


def test_clamp_forms_agree_and_export_as_documented(tmp_path):
    x = _x(3, scale=10)
    for lo, up in [
        ([-1.0, -2.0, -1.0], [1.0, 0.5, 1.0]),
        ([-1.0] * 3, [1.0] * 3),
        ([-math.inf, -1.0, 0.0], [1.0, math.inf, 2.0]),
    ]:
        a = nets.Saturation(lo, up, "relu")(x)
        b = nets.Saturation(lo, up, "clip")(x)
        want = torch.maximum(torch.minimum(x, torch.tensor(up)), torch.tensor(lo))
        assert torch.allclose(a, want, atol=1e-6) and torch.allclose(b, want, atol=1e-6)
    relu_ops = {
        n.op_type for n in to_onnx(nets.Saturation([-1.0] * 3, [1.0] * 3, "relu"), x[:2]).graph.node
    }
    clip_ops = {
        n.op_type for n in to_onnx(nets.Saturation([-1.0] * 3, [1.0] * 3, "clip"), x[:2]).graph.node
    }
    assert "Relu" in relu_ops and "Clip" not in relu_ops
    assert "Clip" in clip_ops


def test_linear_controller():
    K = [[1.0, 2.0]]
    c = nets.LinearController(K, [0.5], [1.0, -1.0], [-2.0], [2.0])
    x = torch.tensor([[1.0, -1.0], [1.1, -1.0], [5.0, 5.0], [-5.0, -5.0]])
    assert c(x)[:, 0].tolist() == pytest.approx([0.5, 0.4, -2.0, 2.0])


def test_neural_lyapunov_formula_and_forms():
    torch.manual_seed(1)
    phi = nets.MLP(2, (16, 16, 8), 1)
    x_eq = torch.tensor([0.2, -0.1])
    R = torch.randn(3, 2)
    V = nets.NeuralLyapunov(phi, x_eq, R, eps=0.01, abs_form="relu")
    Va = nets.NeuralLyapunov(phi, x_eq, R, eps=0.01, abs_form="abs")
    x = _x(2)
    Q = 0.01 * torch.eye(2) + R.T @ R
    want = (phi(x) - phi(x_eq[None])).abs() + ((x - x_eq) @ Q).abs().sum(1, keepdim=True)
    assert torch.allclose(V(x), want, atol=1e-5) and torch.allclose(Va(x), want, atol=1e-5)
    assert float(V(x_eq[None]).detach()) == pytest.approx(0.0, abs=1e-6)
    assert bool((V(x) > 0).all())
    ops = {n.op_type for n in to_onnx(Va, x[:2]).graph.node}
    assert "Abs" in ops


def test_quadratic_lyapunov_from_matrix():
    P = np.array([[2.0, 0.3], [0.3, 0.5]])
    V = nets.QuadraticLyapunov.from_matrix(P, [1.0, 0.0], eps=0.01)
    x = _x(2).double()
    d = (x - torch.tensor([1.0, 0.0], dtype=torch.float64)).numpy()
    want = np.einsum("bi,ij,bj->b", d, P, d)
    assert np.allclose(V.double()(x).detach().numpy()[:, 0], want, rtol=1e-5)
    with pytest.raises(np.linalg.LinAlgError):
        nets.QuadraticLyapunov.from_matrix([[1.0, 0.0], [0.0, -1.0]], [0.0, 0.0])


def test_state_dict_roundtrip_and_errors(tmp_path):
    torch.manual_seed(2)
    s = get_system("pendulum")
    c = nets.appendix_f_controller(s)
    V = nets.appendix_f_lyapunov(s)
    torch.save(c.state_dict(), tmp_path / "c.pt")
    torch.save(V.state_dict(), tmp_path / "V.pt")
    assert set(c.state_dict()) == {
        f"net.layers.{i}.{w}" for i in (0, 2, 4, 6) for w in ("weight", "bias")
    }
    c2 = nets.controller_from_state_dict(tmp_path / "c.pt", s, hidden=[8, 8, 8])
    V2 = nets.lyapunov_from_state_dict(tmp_path / "V.pt", s, "neural")
    x = _x(2)
    assert torch.allclose(c(x), c2(x)) and torch.allclose(V(x), V2(x))
    # wrong architecture / system
    with pytest.raises(ModelError) as e:
        nets.controller_from_state_dict(tmp_path / "c.pt", s, hidden=[8, 8])
    assert "hidden" in str(e.value) and "c.pt" in str(e.value)
    with pytest.raises(ModelError, match="3 states|2 features"):
        nets.controller_from_state_dict(
            tmp_path / "c.pt", get_system("linear", {"A": np.eye(3).tolist(), "B": [[1.0]] * 3})
        )
    # NaN weights
    bad = c.state_dict()
    bad["net.layers.0.weight"][0, 0] = float("nan")
    torch.save(bad, tmp_path / "nan.pt")
    with pytest.raises(ModelError) as e:
        nets.controller_from_state_dict(tmp_path / "nan.pt", s)
    assert "nan.pt" in str(e.value) and "NaN" in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ModelError, match="junk.pt"):
        nets.controller_from_state_dict(tmp_path / "junk.pt", s)


def test_onnx_controller_and_lyapunov(tmp_path):
    torch.manual_seed(3)
    s = get_system("pendulum")
    c = nets.appendix_f_controller(s)
    V = nets.appendix_f_lyapunov(s)
    x = _x(2, scale=12)
    to_onnx(c, x[:2], tmp_path / "c.onnx", output_names=["u"])
    to_onnx(V, x[:2], tmp_path / "V.onnx", output_names=["V"])
    oc = nets.OnnxController(tmp_path / "c.onnx", 2, 1)
    oV = nets.OnnxLyapunov(tmp_path / "V.onnx", 2)
    assert torch.allclose(oc(x), c(x), atol=1e-5)
    assert torch.allclose(oV(x), V(x), atol=1e-4, rtol=1e-5)
    assert torch.allclose(oV.double()(x.double()).float(), V(x), atol=1e-4, rtol=1e-5)
    # shapes that do not match the system: one line naming the file
    with pytest.raises(ModelError) as e:
        nets.OnnxController(tmp_path / "c.onnx", 3, 1)
    assert "c.onnx" in str(e.value) and "[B, 3]" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ModelError, match=r"output .*\[B, 2\]"):
        nets.OnnxController(tmp_path / "c.onnx", 2, 2)


def test_onnx_nan_weights_named(tmp_path):
    c = nets.MLP(2, (4,), 1)
    model = to_onnx(c, torch.zeros(2, 2))
    init = model.graph.initializer[0]
    arr = numpy_helper.to_array(init).copy()
    arr.flat[0] = np.inf
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    onnx.save(model, tmp_path / "inf.onnx")
    with pytest.raises(ModelError) as e:
        nets.OnnxController(tmp_path / "inf.onnx", 2, 1)
    assert "inf.onnx" in str(e.value) and "NaN or inf" in str(e.value)
    (tmp_path / "junk.onnx").write_text("hello")
    with pytest.raises(ModelError, match="junk.onnx"):
        nets.OnnxLyapunov(tmp_path / "junk.onnx", 2)


@pytest.mark.parametrize("case_name", EXTERNAL_CASES)
def test_external_models_load_and_agree_with_onnxruntime(external_dir, case_name):
    d = external_dir / case_name
    c = nets.OnnxController(d / "controller.onnx", 2, 1)
    V = nets.OnnxLyapunov(d / "lyapunov.onnx", 2)
    x = _x(2, B=1000, scale=3.0 if "path" in case_name else 12.0)
    assert np.allclose(c(x).detach().numpy(), run_onnxruntime(d / "controller.onnx", x), atol=1e-5)
    v_ort = run_onnxruntime(d / "lyapunov.onnx", x)
    assert np.allclose(
        V(x).detach().numpy(),
        v_ort,
        rtol=1e-5,
        atol=1e-4 * max(1.0, float(np.abs(v_ort).max())) * 1e-2,
    )
