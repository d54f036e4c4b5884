"""An equilibrium that is not one is bad input: the spec is refused before any work (exit 2,
one line naming system.x_eq / system.u_eq / the controller field, with the residual)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from lyapverify import nets
from lyapverify.cli import main
from lyapverify.errors import SpecError
from lyapverify.export import to_onnx
from lyapverify.problem import EQUILIBRIUM_RTOL, plant_residual, problem_from_spec
from lyapverify.spec import load_spec
from lyapverify.systems import get_system

sys.path.insert(0, str(Path(__file__).parent))
from test_bab import lqr_pendulum  # noqa: E402

FAST = "pgd_starts: 256, pgd_steps: 10, presplit: 64, min_frontier: 256, sample_check: 1000"


class AffinePlant(nn.Module):
    """``x+ = x + dt A x + B (u - u0) + c``: ``x: [B, 2]``, ``u: [B, 1]`` -> ``[B, 2]``;
    ``(0, u0)`` is an equilibrium exactly when ``c = 0``."""

    def __init__(self, u0: float, c: tuple[float, float] = (0.0, 0.0)):
        super().__init__()
        self.register_buffer("A", torch.tensor([[0.0, 1.0], [-1.0, -0.5]]))
        self.register_buffer("B", torch.tensor([[0.0, 0.05]]))
        self.register_buffer("u0", torch.tensor([[u0]]))
        self.register_buffer("c", torch.tensor([list(c)]))

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + 0.05 * (x @ self.A.T) + (u - self.u0) @ self.B + self.c


class Biased(nn.Module):
    """``x: [B, n] -> inner(x) + bias: [B, m]``."""

    def __init__(self, inner: nn.Module, bias: float):
        super().__init__()
        self.inner, self.bias = inner, bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x) + self.bias


def _export_plant(module: nn.Module, path: Path) -> Path:
    to_onnx(module, (torch.zeros(2, 2), torch.zeros(2, 1)), path, input_names=["x", "u"])
    return path


def _write(
    path: Path, system: str, controller: str | None = None, rho: float = 12.0, dom: float = 1.0
) -> Path:
    _, K, P = lqr_pendulum()
    ctrl = controller or f"{{K: {K.tolist()}, clamp: clip}}"
    path.write_text(
        "task: verify\n"
        f"system: {system}\n"
        f"domain: {{lower: [{-dom}, {-dom}], upper: [{dom}, {dom}]}}\n"
        f"controller: {ctrl}\n"
        f"lyapunov: {{type: quadratic, P: {P.tolist()}}}\n"
        "condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}\n"
        f"rho: {rho}\n"
        f"verifier: {{{FAST}}}\n"
        "roa: {samples: 2000, trials: 1, plot: false}\n"
    )
    return path


@pytest.fixture()
def pendulum_onnx(tmp_path) -> Path:
    return _export_plant(get_system("pendulum"), tmp_path / "dyn.onnx")


def _refused(spec: Path, capsys) -> str:
    """Run the CLI on ``spec``; it must exit 2 with one line and write no report."""
    out = spec.with_suffix(".json")
    assert main(["run", str(spec), "--json", str(out), "--no-progress"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert captured.out == "" and not out.exists()  # refused before any work
    assert err.startswith(f"lyapverify: error: {spec}: ")
    return err


def _pendulum_residual(x_eq: list[float], u_eq: list[float]) -> float:
    """``max |f(x*, u*) - x*|`` of the built-in pendulum in float64 (independent of ONNX)."""
    s = get_system("pendulum").double()
    x = torch.tensor([x_eq], dtype=torch.float64)
    u = torch.tensor([u_eq], dtype=torch.float64)
    with torch.no_grad():
        return float((s(x, u) - x).abs().max())


def test_shifted_x_eq_of_an_onnx_plant_is_refused(tmp_path, pendulum_onnx, capsys):
    system = (
        f"{{onnx: {pendulum_onnx}, x_eq: [0.3, 0.0], u_eq: [0.0], u_lower: [-6], u_upper: [6]}}"
    )
    err = _refused(_write(tmp_path / "bad.yaml", system), capsys)
    r = _pendulum_residual([0.3, 0.0], [0.0])
    assert r > 0.1  # gravity at theta = 0.3 moves theta_dot by dt g / l sin(0.3)
    assert f"system.x_eq: f(x*, u*) - x* = {r:.3g} (max abs)" in err
    assert "not an equilibrium of the plant" in err and "tolerance 1e-05" in err


def test_u_eq_given_alone_is_charged_to_u_eq(tmp_path, pendulum_onnx, capsys):
    system = f"{{onnx: {pendulum_onnx}, u_eq: [0.5], u_lower: [-6], u_upper: [6]}}"
    err = _refused(_write(tmp_path / "bad.yaml", system), capsys)
    r = _pendulum_residual([0.0, 0.0], [0.5])
    assert r > 0.1
    assert f"system.u_eq: f(x*, u*) - x* = {r:.3g} (max abs)" in err and "system.x_eq" not in err


def test_controller_that_misses_u_eq_is_refused(tmp_path, pendulum_onnx, capsys):
    s, K, _ = lqr_pendulum()
    ctrl = nets.LinearController(K, s.u_eq, s.x_eq, s.u_lower, s.u_upper, "clip")
    to_onnx(Biased(ctrl, 0.25), torch.zeros(4, 2), tmp_path / "biased.onnx")
    system = f"{{onnx: {pendulum_onnx}, x_eq: [0.0, 0.0], u_eq: [0.0]}}"
    spec = _write(tmp_path / "bad.yaml", system, controller=f"{{onnx: {tmp_path / 'biased.onnx'}}}")
    err = _refused(spec, capsys)
    assert "controller.onnx: pi(x*) - u* = 0.25 (max abs)" in err
    assert "does not hold the equilibrium" in err and "system.x_eq" not in err


def test_saturated_controller_with_u_eq_outside_the_limits_is_refused(tmp_path, capsys):
    """(0, u0 = 7) is an equilibrium of the plant, but a K controller saturated to [-6, 6]
    gives pi(x*) = 6: the fault is u* against the limits, not the gain."""
    plant = _export_plant(AffinePlant(7.0), tmp_path / "affine.onnx")
    system = f"{{onnx: {plant}, x_eq: [0.0, 0.0], u_eq: [7.0], u_lower: [-6], u_upper: [6]}}"
    err = _refused(_write(tmp_path / "bad.yaml", system), capsys)
    assert (
        "system.u_eq: u* = [7] lies outside the control limits u_lower = [-6], u_upper = [6]" in err
    )
    assert "pi(x*) - u* = 1 (max abs)" in err and "controller.K" not in err


@pytest.mark.parametrize("factor,ok", [(0.3, True), (3.0, False)])
def test_plant_tolerance_is_relative_to_the_equilibrium_scale(tmp_path, factor, ok):
    """A plant offset of ``factor`` times the tolerance ``1e-5 max(1, |x*|, |u*|)`` (here
    u* = 4): below it the spec builds, above it it is refused."""
    tol = EQUILIBRIUM_RTOL * 4.0
    plant = _export_plant(AffinePlant(4.0, (0.0, factor * tol)), tmp_path / "affine.onnx")
    system = f"{{onnx: {plant}, x_eq: [0.0, 0.0], u_eq: [4.0], u_lower: [-6], u_upper: [6]}}"
    spec = load_spec(_write(tmp_path / "s.yaml", system)).model
    if ok:
        p = problem_from_spec(spec)
        assert plant_residual(p.system) == pytest.approx(factor * tol, rel=1e-3)
        return
    with pytest.raises(SpecError, match=r"system\.x_eq: f\(x\*, u\*\) - x\* = 0\.00012 ") as e:
        problem_from_spec(spec)
    assert f"tolerance {tol:.3g}" in str(e.value)


def test_state_dict_controller_with_shifted_biases_still_holds_u_eq(tmp_path, pendulum_onnx):
    """A state-dict controller is anchored, ``sat(net(x) - net(x*) + u*)`` (nets.Controller),
    so its biases cannot move pi(x*): the spec builds."""
    s = get_system("pendulum")
    torch.manual_seed(0)
    c = nets.appendix_f_controller(s)
    state = {k: (v + 0.7 if k.endswith("bias") else v) for k, v in c.state_dict().items()}
    assert any(k.endswith("bias") for k in state)
    torch.save(state, tmp_path / "c.pt")
    hidden = nets.mlp_dims_from_state_dict(state, "net.")[1:-1]
    system = (
        f"{{onnx: {pendulum_onnx}, x_eq: [0.0, 0.0], u_eq: [0.0], u_lower: [-6], u_upper: [6]}}"
    )
    ctrl = f"{{state_dict: {tmp_path / 'c.pt'}, hidden: {hidden}}}"
    p = problem_from_spec(load_spec(_write(tmp_path / "s.yaml", system, controller=ctrl)).model)
    x = p.x_eq.reshape(1, -1)
    with torch.no_grad():
        assert float((p.controller.net(x) - c.net(x)).abs().max()) > 0.1  # the net did move
        assert float(p.controller(x).abs().max()) <= 1e-6


def test_a_correct_onnx_plant_spec_still_runs(tmp_path, pendulum_onnx, capsys):
    system = (
        f"{{onnx: {pendulum_onnx}, x_eq: [0.0, 0.0], u_eq: [0.0], u_lower: [-6], u_upper: [6]}}"
    )
    spec = _write(tmp_path / "ok.yaml", system)
    assert main(["run", str(spec), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "status: verified" in captured.out and captured.err.strip() == ""
    assert plant_residual(problem_from_spec(load_spec(spec).model).system) <= EQUILIBRIUM_RTOL
