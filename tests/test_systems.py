"""Built-in plants: equilibria, Appendix F formulas, the external cases' dynamics, ONNX plants."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest
import torch
from conftest import EXTERNAL, EXTERNAL_CASES

from lyapverify.errors import ModelError, SpecError
from lyapverify.export import run_onnxruntime, to_onnx
from lyapverify.systems import get_system

BUILTIN = ["pendulum", "path_tracking", "quadrotor2d"]


def _box_samples(system, n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, up = system.domain_lower.to(dtype), system.domain_upper.to(dtype)
    return lo + (up - lo) * torch.rand(n, lo.numel(), generator=g, dtype=dtype)


def _controls(system, n, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, up = system.u_lower.to(dtype), system.u_upper.to(dtype)
    return lo + (up - lo) * torch.rand(n, lo.numel(), generator=g, dtype=dtype)


@pytest.mark.parametrize("name", BUILTIN)
def test_equilibrium_and_shapes(name):
    s = get_system(name)
    x = s.x_eq[None].repeat(3, 1)
    u = s.u_eq[None].repeat(3, 1)
    assert torch.allclose(s(x, u), x, atol=1e-6)
    assert s(_box_samples(s, 5).float(), _controls(s, 5).float()).shape == (5, s.n)
    assert len(s.state_names) == s.n and len(s.control_names) == s.m
    # float64 and back
    s64 = get_system(name).double()
    assert s64(_box_samples(s, 4), _controls(s, 4)).dtype == torch.float64


def test_appendix_f_parameters_and_limits():
    p = get_system("pendulum")
    assert p.params["g"] == 9.81 and p.params["m"] == 0.15 and p.params["l"] == 0.5
    assert p.params["beta"] == 0.1 and p.params["dt"] == 0.05
    assert p.u_upper.tolist() == [6.0] and p.domain_upper.tolist() == [12.0, 12.0]
    t = get_system("path_tracking")
    assert t.u_upper.item() == pytest.approx(0.84) and t.domain_lower.tolist() == [-3.0, -3.0]
    assert t.u_eq.item() == pytest.approx(1.0 / (2.0 * 10.0))  # L / (v R), paper form
    assert get_system("path_tracking", {"curvature_form": "yang"}).u_eq.item() == pytest.approx(0.1)
    q = get_system("quadrotor2d")
    ueq = 0.486 * 9.81 / 2
    assert q.u_eq.tolist() == pytest.approx([ueq, ueq])
    assert q.u_lower.tolist() == [0.0, 0.0] and q.u_upper.tolist() == pytest.approx([2.5 * ueq] * 2)
    assert q.domain_upper.tolist() == pytest.approx([0.75, 0.75, math.pi / 2, 4, 4, 3])


def test_pendulum_formula_uses_old_state():
    s = get_system("pendulum").double()
    x = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    u = torch.tensor([[0.7]], dtype=torch.float64)
    th, w = 0.3, -1.2
    ml2 = 0.15 * 0.25
    w_dot = 9.81 / 0.5 * math.sin(th) - 0.1 / ml2 * w + 0.7 / ml2
    want = [th + 0.05 * w, w + 0.05 * w_dot]
    assert s(x, u)[0].tolist() == pytest.approx(want, rel=1e-12)


def test_path_tracking_paper_formula():
    s = get_system("path_tracking").double()
    d, th, u = 0.7, -0.4, 0.2
    x = torch.tensor([[d, th]], dtype=torch.float64)
    want = [d + 0.05 * 2 * math.sin(th), th + 0.05 * (2 * u / 1 - math.cos(th) / (10 - d))]
    assert s(x, torch.tensor([[u]], dtype=torch.float64))[0].tolist() == pytest.approx(
        want, rel=1e-12
    )


def test_quadrotor_formula():
    s = get_system("quadrotor2d").double()
    x = torch.tensor([[0.1, -0.2, 0.3, 0.5, -0.4, 1.0]], dtype=torch.float64)
    u = torch.tensor([[2.0, 3.0]], dtype=torch.float64)
    m, l, I, g, dt = 0.486, 0.25, 0.00383, 9.81, 0.05
    acc = [-math.sin(0.3) * 5 / m, math.cos(0.3) * 5 / m - g, l / I * (2 - 3)]
    vel = [0.5, -0.4, 1.0]
    want = [p + dt * v for p, v in zip([0.1, -0.2, 0.3], vel, strict=True)]
    want += [v + dt * a for v, a in zip(vel, acc, strict=True)]
    assert s(x, u)[0].tolist() == pytest.approx(want, rel=1e-12)


def test_quadrotor_midpoint_formula():
    """``position_integration: midpoint`` (Yang et al.'s plant): q+ = q + dt (v + v+) / 2."""
    s = get_system("quadrotor2d", {"dt": 0.01, "position_integration": "midpoint"}).double()
    x = torch.tensor([[0.1, -0.2, 0.3, 0.5, -0.4, 1.0]], dtype=torch.float64)
    u = torch.tensor([[2.0, 3.0]], dtype=torch.float64)
    m, l, I, g, dt = 0.486, 0.25, 0.00383, 9.81, 0.01
    acc = [-math.sin(0.3) * 5 / m, math.cos(0.3) * 5 / m - g, l / I * (2 - 3)]
    vel = [0.5, -0.4, 1.0]
    vel_next = [v + dt * a for v, a in zip(vel, acc, strict=True)]
    want = [p + dt * (v + w) / 2 for p, v, w in zip([0.1, -0.2, 0.3], vel, vel_next, strict=True)]
    assert s(x, u)[0].tolist() == pytest.approx(want + vel_next, rel=1e-12)


def test_quadrotor_unknown_position_integration_names_the_field():
    with pytest.raises(SpecError) as e:
        get_system("quadrotor2d", {"position_integration": "rk4"})
    msg = str(e.value)
    assert "position_integration" in msg and "rk4" in msg and "\n" not in msg


def test_parameter_override_and_unknown():
    s = get_system("pendulum", {"u_max": 0.75, "m": 0.2})
    assert s.u_upper.item() == 0.75 and s.params["m"] == 0.2
    with pytest.raises(SpecError) as e:
        get_system("pendulum", {"mass": 1.0})
    msg = str(e.value)
    assert "mass" in msg and "system.params" in msg and "\n" not in msg
    with pytest.raises(SpecError, match="curvature_form"):
        get_system("path_tracking", {"curvature_form": "circle"})


def test_linear_system():
    A = [[1.0, 0.1], [0.0, 0.9]]
    B = [[0.0], [0.1]]
    s = get_system("linear", {"A": A, "B": B, "u_lower": [-1.0], "u_upper": [1.0]})
    assert (s.n, s.m) == (2, 1)
    x = torch.tensor([[1.0, 2.0]])
    u = torch.tensor([[0.5]])
    assert s(x, u)[0].tolist() == pytest.approx([1.2, 1.85])
    assert s.domain_lower.tolist() == [-1.0, -1.0]
    assert get_system("linear", {"A": A, "B": B}).u_upper.tolist() == [math.inf]
    with pytest.raises(SpecError, match="A: required"):
        get_system("linear", {"B": B})
    with pytest.raises(SpecError, match="B: expected 2 rows"):
        get_system("linear", {"A": A, "B": [[1.0]]})
    with pytest.raises(SpecError, match="square"):
        get_system("linear", {"A": [[1.0, 2.0]], "B": [[1.0]]})


@pytest.mark.parametrize("name", BUILTIN + ["linear"])
def test_onnx_export_of_plant(name, tmp_path):
    params = {"A": [[1.0, 0.1], [0.0, 0.9]], "B": [[0.0], [0.1]]} if name == "linear" else None
    s = get_system(name, params)
    x, u = (
        _box_samples(s, 256).float(),
        _controls(s, 256).float() if name != "linear" else torch.rand(256, 1),
    )
    model = to_onnx(
        s, (x[:2], u[:2]), tmp_path / "f.onnx", input_names=["x", "u"], output_names=["x_next"]
    )
    ops = {n.op_type for n in model.graph.node}
    assert ops <= {
        "Slice",
        "Sin",
        "Cos",
        "Mul",
        "Add",
        "Sub",
        "Div",
        "Concat",
        "MatMul",
        "Neg",
        "Gemm",
    }
    got = run_onnxruntime(model, x, u)
    assert np.allclose(got, s(x, u).numpy(), atol=1e-5, rtol=1e-5)


# --------------------------------------------------------------------------------------
# the external cases' dynamics (reference.py's numpy formulas, float64)
# --------------------------------------------------------------------------------------
def _reference_module():
    spec = importlib.util.spec_from_file_location("ext_reference", EXTERNAL / "reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _our_system(case):
    p = case["dynamics_parameters"]
    if case["system"] == "pendulum":
        params = {"m": p["m"], "l": p["l"], "beta": p["beta"], "g": p["g"], "dt": case["dt"]}
        params["u_max"] = case["u_upper"][0]
        return get_system("pendulum", params)
    params = {
        "speed": p["speed"],
        "length": p["length"],
        "radius": p["radius"],
        "dt": case["dt"],
        "curvature_form": "yang",
        "u_max": case["u_upper"][0],
    }
    return get_system("path_tracking", params)


@pytest.mark.parametrize("case_name", EXTERNAL_CASES)
def test_matches_external_reference_dynamics(external_dir, case_name):
    case = json.loads((external_dir / case_name / "case.json").read_text())
    ref = _reference_module()
    s = _our_system(case).double()
    rng = np.random.default_rng(3)
    lo, up = np.array(case["box_lower"]), np.array(case["box_upper"])
    x = rng.uniform(lo, up, size=(2000, 2))
    u = rng.uniform(case["u_lower"][0], case["u_upper"][0], size=(2000, 1))
    want = ref.dynamics(case, x, u)
    got = s(torch.from_numpy(x), torch.from_numpy(u)).numpy()
    assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert s.u_eq.tolist() == pytest.approx(case["u_equilibrium"], rel=1e-6)
    assert (
        s.domain_lower.tolist() == case["box_lower"]
        and s.domain_upper.tolist() == case["box_upper"]
    )


# --------------------------------------------------------------------------------------
# ONNX plants
# --------------------------------------------------------------------------------------
def test_onnx_plant_roundtrip_and_shape_errors(tmp_path):
    from lyapverify.systems.onnx_plant import OnnxPlant

    s = get_system("pendulum")
    x, u = _box_samples(s, 64).float(), _controls(s, 64).float()
    path = tmp_path / "pend.onnx"
    to_onnx(s, (x[:2], u[:2]), path, input_names=["x", "u"], output_names=["x_next"])
    plant = OnnxPlant(
        path, u_lower=[-6.0], u_upper=[6.0], domain_lower=[-12, -12], domain_upper=[12, 12]
    )
    assert (plant.n, plant.m) == (2, 1)
    assert torch.allclose(plant(x, u), s(x, u), atol=1e-5)
    with pytest.raises(ModelError) as e:
        OnnxPlant(path, x_eq=[0.0, 0.0, 0.0])
    msg = str(e.value)
    assert str(path) in msg and "[B, 3]" in msg and "\n" not in msg
    with pytest.raises(ModelError, match="1 inputs, expected 2"):
        single = tmp_path / "single.onnx"
        to_onnx(torch.nn.Linear(2, 2), x[:2], single)
        OnnxPlant(single)


@pytest.mark.parametrize("case_name", [c for c in EXTERNAL_CASES if "small" not in c])
def test_external_dynamics_onnx_equals_builtin(external_dir, case_name):
    from lyapverify.systems.onnx_plant import OnnxPlant

    d = external_dir / case_name
    case = json.loads((d / "case.json").read_text())
    plant = OnnxPlant(d / "dynamics.onnx")
    s = _our_system(case)
    x, u = _box_samples(s, 500).float(), _controls(s, 500).float()
    assert torch.allclose(plant(x, u), s(x, u), atol=1e-5)
