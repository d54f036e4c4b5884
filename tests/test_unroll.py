"""The unrolled M-step graph: layout, agreement with direct simulation, ONNX export, external case."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import EXTERNAL_CASES

from lyapverify import nets
from lyapverify.certificate import generalized_decrease, rollout
from lyapverify.export import check_onnx, run_onnxruntime, to_onnx
from lyapverify.systems import get_system
from lyapverify.unroll import UnrolledCondition, condition_holds, violation

SIGMA3 = (0.3, 1.5, 1.2)


def _samples(system, B=512, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, up = system.domain_lower, system.domain_upper
    return lo + (up - lo) * torch.rand(B, lo.numel(), generator=g)


def _condition(name="pendulum", M=3, sigma=SIGMA3, rho=50.0, seed=0):
    torch.manual_seed(seed)
    s = get_system(name)
    c = nets.appendix_f_controller(s)
    V = nets.appendix_f_lyapunov(s)
    return s, UnrolledCondition(s, c, V, M, sigma, 0.001, s.domain_lower, s.domain_upper, rho=rho)


def test_layout_and_values_match_direct_simulation():
    s, cond = _condition()
    x = _samples(s)
    y = cond(x)
    M, n = 3, 2
    assert y.shape == (512, 2 + 2 * M * n) and cond.n_outputs == 14
    assert cond.decrease_index == 0 and cond.level_index == 13 and cond.margin_slice == slice(1, 13)
    xs = rollout(s, cond.controller, x, M)
    F = generalized_decrease(cond.lyapunov, xs, x, SIGMA3, 0.001)
    assert torch.allclose(y[:, 0], -F, atol=1e-4, rtol=1e-5)
    V = cond.lyapunov(x)[:, 0]
    assert torch.allclose(y[:, -1], V - 50.0, atol=1e-4)
    for i in range(1, M + 1):
        for j in range(n):
            lo_col = cond.margin_index(i, j, "lower")
            up_col = cond.margin_index(i, j, "upper")
            assert torch.allclose(y[:, lo_col], xs[:, i - 1, j] - s.domain_lower[j], atol=1e-5)
            assert torch.allclose(y[:, up_col], s.domain_upper[j] - xs[:, i - 1, j], atol=1e-5)
    assert sorted(
        cond.margin_index(i, j, side)
        for i in (1, 2, 3)
        for j in (0, 1)
        for side in ("lower", "upper")
    ) == list(range(1, 13))
    names = cond.output_names(s.state_names)
    assert (
        names[0] == "-F"
        and names[-1] == "V-rho"
        and names[cond.margin_index(2, 1, "upper")] == "up-theta_dot[k+2]"
    )
    with pytest.raises(IndexError):
        cond.margin_index(4, 0, "lower")
    cond.set_rho(7.0)
    assert torch.allclose(cond(x)[:, -1], V - 7.0, atol=1e-4)


def test_F_by_hand():
    """F = (1/M) sum sigma_i V(x_{k+i}) - (1 - alpha) V(x) on a scalar linear plant."""
    s = get_system(
        "linear", {"A": [[2.0]], "B": [[1.0]], "domain_lower": [-10], "domain_upper": [10]}
    )
    c = nets.LinearController([[1.5]], [0.0], [0.0], [-math.inf], [math.inf])  # x+ = 0.5 x
    V = nets.QuadraticLyapunov.from_matrix([[1.0]], [0.0])
    cond = UnrolledCondition(s, c, V, 2, (0.4, 1.6), 0.1, [-10.0], [10.0], rho=100.0)
    y = cond(torch.tensor([[2.0]]))
    # V(x)=4, V(x1)=1, V(x2)=0.25; F = (0.4*1 + 1.6*0.25)/2 - 0.9*4 = 0.4 - 3.6
    assert y[0].tolist() == pytest.approx([3.2, 11.0, 9.0, 10.5, 9.5, 4.0 - 100.0])


def test_condition_holds_and_violation_agree():
    g = torch.Generator().manual_seed(5)
    y = torch.randn(20000, 14, generator=g)
    for tol in (0.0, 0.3):
        holds = condition_holds(y, tol)
        v = violation(y, tol)
        assert torch.equal(holds, ~(v > 0))
        # by definition
        dec_ok = (y[:, :-1] >= -tol).all(dim=1)
        assert torch.equal(holds, dec_ok | (y[:, -1] >= 0))
    assert bool((violation(y) > 0).any()) and bool((violation(y) <= 0).any())


@pytest.mark.parametrize(
    "name,M,sigma",
    [("pendulum", 3, SIGMA3), ("path_tracking", 2, (0.4, 1.6)), ("quadrotor2d", 1, (1.0,))],
)
def test_onnx_export_agrees_with_onnxruntime_and_simulation(name, M, sigma, tmp_path):
    s, cond = _condition(name, M, sigma)
    x = _samples(s, 2000, seed=1)
    model = to_onnx(cond, x[:3], tmp_path / "cond.onnx")
    assert [i.name for i in model.graph.input] == ["x"] and [
        o.name for o in model.graph.output
    ] == ["y"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "B"
    ops = {n.op_type for n in model.graph.node}
    assert ops <= {
        "Gemm",
        "MatMul",
        "Add",
        "Sub",
        "Mul",
        "Div",
        "Neg",
        "Sin",
        "Cos",
        "Slice",
        "Concat",
        "Relu",
        "LeakyRelu",
        "ReduceSum",
    }, ops
    chk = check_onnx(tmp_path / "cond.onnx", cond, x)
    assert chk["passed"] and chk["max_rel_err"] < 1e-4
    # onnxruntime's outputs against direct simulation of the pieces
    y_ort = torch.from_numpy(run_onnxruntime(model, x))
    xs = rollout(s, cond.controller, x, M)
    F = generalized_decrease(cond.lyapunov, xs, x, sigma, 0.001).detach()
    assert torch.allclose(y_ort[:, 0], -F, rtol=1e-4, atol=1e-3)
    assert torch.allclose(
        y_ort[:, cond.margin_index(M, 0, "lower")],
        (xs[:, M - 1, 0] - s.domain_lower[0]).detach(),
        atol=1e-4,
    )
    # float64 export too
    cond64 = cond.double()
    m64 = to_onnx(cond64, x[:3].double())
    assert np.allclose(
        run_onnxruntime(m64, x.double()), cond64(x.double()).detach().numpy(), rtol=1e-8, atol=1e-8
    )


@pytest.mark.parametrize("case_name", [c for c in EXTERNAL_CASES if c.startswith("pendulum")])
def test_external_case_condition_holds_on_samples(external_dir, case_name):
    """Yang's M=1 certificates through our graph: no sampled counterexample at their rho."""
    from lyapverify.systems.onnx_plant import OnnxPlant

    d = external_dir / case_name
    case = json.loads((d / "case.json").read_text())
    plant = OnnxPlant(d / "dynamics.onnx")
    c = nets.OnnxController(d / "controller.onnx", 2, 1)
    V = nets.OnnxLyapunov(d / "lyapunov.onnx", 2)
    cond = UnrolledCondition(
        plant, c, V, 1, (1.0,), case["kappa"], case["box_lower"], case["box_upper"], rho=case["rho"]
    )
    rng = np.random.default_rng(0)
    x = torch.from_numpy(
        rng.uniform(case["box_lower"], case["box_upper"], size=(20000, 2)).astype(np.float32)
    )
    x = x[x.abs().max(dim=1).values >= case["origin_hole_half_width"]]
    with torch.no_grad():
        y = cond(x)
    assert bool(condition_holds(y, 1e-6).all())
    # the graph re-exports (user ONNX models inside) and agrees with onnxruntime
    assert check_onnx(to_onnx(cond, x[:2]), cond, x[:2000])["passed"]
    # and the decrease column is reference.py's (1 - kappa) V(x) - V(x_next)
    with torch.no_grad():
        xn = plant(x, c(x))
        ref = (1 - case["kappa"]) * V(x)[:, 0] - V(xn)[:, 0]
    assert torch.allclose(y[:, 0], ref, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", ["pendulum", "path_tracking", "quadrotor2d"])
def test_bound_engine_loads_the_condition(name, tmp_path):
    """The bound engine's graph loader accepts the unrolled graph, as a module and as ONNX."""
    from lyapverify.bounds import load_graph

    s, cond = _condition(
        name, 3 if name != "quadrotor2d" else 2, SIGMA3 if name != "quadrotor2d" else (0.4, 1.6)
    )
    x = _samples(s, 300, seed=2)
    for model in (cond, to_onnx(cond, x[:2])):
        g = (
            load_graph(model, example_inputs=x[:2])
            if isinstance(model, torch.nn.Module)
            else load_graph(model)
        )
        with torch.no_grad():
            assert torch.allclose(g.as_module()(x), cond(x), atol=1e-4, rtol=1e-5)
