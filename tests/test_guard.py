"""The rate guard (lyapverify/nets.py: RateGuard): the quadrotor's theta_dot channel, what the
guard does to the controls, its export, sound bounds through it, a planted violation that the
guard does not hide, and the spec's errors (one line, exit 2)."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from lyapverify import nets
from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph
from lyapverify.bounds import BoundedGraph
from lyapverify.bounds.testing import check_sound
from lyapverify.cli import main
from lyapverify.export import check_onnx, to_onnx
from lyapverify.problem import VerificationProblem
from lyapverify.systems import get_system
from tests.test_bab import simulate_violation

MARGIN = 0.05


def _wild_controller(seed=0, guard=True):
    """A quadrotor MLP with large weights (its theta_dot overshoots X often), guarded or not."""
    s = get_system("quadrotor2d")
    torch.manual_seed(seed)
    ctrl = nets.make_controller(s, (8,), "leaky_relu")
    with torch.no_grad():
        for p in ctrl.net.parameters():
            p.mul_(6.0)
    if guard:
        ctrl.set_guard(nets.rate_guard(s, "theta_dot", MARGIN))
    return s, ctrl


def _uniform(s, k, seed=1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    lo, up = s.domain_lower.to(dtype), s.domain_upper.to(dtype)
    return lo + (up - lo) * torch.rand(k, s.n, generator=g, dtype=dtype)


def test_theta_dot_channel_is_the_quadrotor_step():
    s = get_system("quadrotor2d").double()
    ch = s.rate_channel("theta_dot")
    x = _uniform(s, 500, dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    u = s.u_upper.double() * torch.rand(500, 2, generator=g, dtype=torch.float64)
    a = torch.tensor(ch.a, dtype=torch.float64)
    expect = x[:, ch.j] + ch.kappa * (u @ a)
    assert torch.allclose(s.step(x, u)[:, ch.j], expect, rtol=0, atol=1e-12)
    with pytest.raises(Exception, match="theta_dot only"):
        s.rate_channel("z_dot")
    with pytest.raises(Exception, match="no rate channel"):
        get_system("pendulum").rate_channel("theta_dot")


def test_guard_holds_theta_dot_inside_and_the_controls_in_their_box():
    s, guarded = _wild_controller()
    _, plain = _wild_controller(guard=False)
    x = _uniform(s, 20000)
    with torch.no_grad():
        u, u0 = guarded(x), plain(x)
        w, w0 = s(x, u)[:, 5], s(x, u0)[:, 5]
        u_eq = guarded(s.x_eq.reshape(1, -1))
    W = 3.0 - MARGIN
    assert bool((w0.abs() > 3.0).float().mean() > 0.2)  # the plain controller overshoots
    assert bool(((u >= s.u_lower - 1e-6) & (u <= s.u_upper + 1e-6)).all())
    inner = x[:, 5].abs() <= W
    assert bool((w[inner].abs() <= W + 1e-4).all())
    assert bool((w.abs() <= 3.0 + 1e-4).all())  # the margin band too
    band = x[:, 5].abs() > W  # theta_dot within the margin of X's face
    assert int(band.sum()) > 100
    # where the plain controller stays inside: untouched, up to the saturation's slack
    kept = w0.abs() <= W - 1e-3
    slack = max(guarded.guard.slack)
    assert 0 < slack < 0.01
    assert bool(kept.any()) and bool(((u[kept] - u0[kept]).abs() <= slack + 1e-5).all())
    assert torch.allclose(u_eq, s.u_eq.reshape(1, -1), atol=0, rtol=0)  # pi(x*) = u*


def test_guard_attached_to_a_float64_controller_keeps_its_dtype():
    s, ctrl = _wild_controller(guard=False)
    ctrl = ctrl.double()
    ctrl.set_guard(nets.rate_guard(s, "theta_dot", MARGIN).double())
    x = _uniform(s, 64, dtype=torch.float64)
    with torch.no_grad():
        u = ctrl(x)
    assert u.dtype == torch.float64 and ctrl.sat.lower.dtype == torch.float64
    ctrl.set_guard(None)  # removed again: the plain saturation limits
    assert torch.equal(ctrl.sat.lower, s.u_lower.double())


def test_guarded_controller_exports_and_matches_onnxruntime(tmp_path):
    s, ctrl = _wild_controller()
    path = to_onnx(ctrl.eval(), torch.zeros(1, s.n), tmp_path / "controller.onnx")
    check_onnx(path, ctrl, _uniform(s, 256))


def _guarded_problem(seed=0, M=2):
    s, ctrl = _wild_controller(seed)
    R = torch.eye(6) + 0.3 * torch.randn(6, 6, generator=torch.Generator().manual_seed(seed))
    V = nets.QuadraticLyapunov(R, s.x_eq, eps=0.01)
    sigma = {1: (1.0,), 2: (0.4, 1.6)}[M]
    return VerificationProblem(
        s, ctrl, V, M, sigma, 0.001, s.domain_lower.clone(), s.domain_upper.clone()
    )


@pytest.mark.parametrize("method", ["ibp", "crown"])
@pytest.mark.parametrize("width", [0.02, 0.3])
def test_condition_bounds_through_the_guard_contain_samples(method, width):
    p = _guarded_problem()
    bg = BoundedGraph(p.condition_module(1.0), input_shapes=(p.n,))
    g = torch.Generator().manual_seed(4)
    half = (p.upper - p.lower) / 2
    c = (torch.rand(24, p.n, generator=g) * 2 - 1) * half * (1 - width)
    xl, xu = c - width * half, c + width * half
    with torch.no_grad():
        check_sound(bg, xl, xu, method=method, rtol=1e-4, atol=1e-4, samples=300, mag_tol=64.0)


def test_planted_violation_is_found_through_the_guard():
    """A guarded controller whose feedback is reversed: the guard keeps theta_dot in X, so
    the violation is a decrease or another exit, and BaB must still find it."""
    p = _guarded_problem(M=1)
    with torch.no_grad():
        p.controller.net.layers[-1].weight.mul_(-1.0)
    graph = ConditionGraph(p, rho_graph=5.0)
    cfg = BaBConfig(attack_interval=4, attack_boxes=32, presplit=64, min_frontier=256)
    res, _ = BranchAndBound(graph, cfg).run(5.0, progress=False)
    assert res.status == "falsified"
    assert simulate_violation(p, res.counterexample["x"], 5.0) > 0


def _spec(tmp_path, guard: str, controller: str | None = None) -> str:
    s, ctrl = _wild_controller(guard=False)
    sd = tmp_path / "controller.pt"
    torch.save(ctrl.state_dict(), sd)
    ctl = controller or f"{{state_dict: {sd}, hidden: [8], guard: {guard}}}"
    p = tmp_path / "g.yaml"
    p.write_text(
        "task: verify\n"
        "system: {name: quadrotor2d}\n"
        f"controller: {ctl}\n"
        "lyapunov: {type: quadratic, P: [[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],"
        "[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]]}\n"
        "condition: {M: 1, alpha: 0.001, origin_box: 0.01}\n"
        "rho: 0.001\n"
        "verifier: {method: crown, timeout: 5}\n"
        "roa: {samples: 1000, trials: 1, plot: false}\n"
    )
    return str(p)


@pytest.mark.parametrize(
    "guard,controller,field",
    [
        ("{state: z_dot, margin: 0.1}", None, "controller.guard.state"),
        ("{state: theta_dot, margin: 3.5}", None, "controller.guard.margin"),
        ("{state: theta_dot, margin: -1}", None, "controller.guard.margin"),
        ("{state: theta_dot, gap: 1}", None, "controller.guard"),
        ("{state: theta_dot}", None, "controller.guard.margin"),
        (
            "",
            "{K: [[0,0,0,0,0,0],[0,0,0,0,0,0]], guard: {state: theta_dot, margin: 0.1}}",
            "controller.guard",
        ),
    ],
)
def test_bad_guard_is_one_line_exit_2(tmp_path, capsys, guard, controller, field):
    path = _spec(tmp_path, guard, controller)
    assert main(["run", path, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err, err


def test_guard_in_a_spec_builds_the_guarded_controller(tmp_path):
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    path = _spec(tmp_path, "{state: theta_dot, margin: 0.05}")
    p = problem_from_spec(load_spec(path).model)
    assert isinstance(p.controller.guard, nets.RateGuard)
    assert math.isclose(p.controller.guard.margin, 0.05)
    plain = copy.deepcopy(p.controller)
    plain.guard = None
    _, ref = _wild_controller()
    ref.load_state_dict(plain.state_dict())
    x = _uniform(p.system, 512)
    with torch.no_grad():
        assert torch.allclose(p.controller(x), ref(x), atol=1e-6)
