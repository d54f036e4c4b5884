"""What a user deploys is what was proven: every shipped verify spec names its controller by
the ONNX file a user runs (or by an inline gain ``K``, which is itself the deployed artefact),
and the condition graph the verifier exports and proves (``condition.onnx``) is, on samples
of X, the condition rebuilt from the shipped ``controller.onnx`` and ``lyapunov.onnx`` run by
onnxruntime and the plant stepped in float64 (eq:verifier_condition, eq:generalized_loss).

A shipped ONNX that differs from the proven controller (another saturation, a missing rate
guard) fails here by its difference; float32 rounding through M steps stays far below the
tolerance (measured: at most ~1e-5 of the column's scale).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
import yaml
from conftest import REPO

from lyapverify.bab import ConditionGraph
from lyapverify.export import run_onnxruntime
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec

SPECS = sorted(
    p
    for p in (REPO / "specs").glob("*.yaml")
    if yaml.safe_load(p.read_text()).get("task") == "verify"
)
# column-scaled difference allowed between condition.onnx and the rebuilt condition
SCALED_TOL = 1e-4


def _session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _run(sess: ort.InferenceSession, x: np.ndarray) -> np.ndarray:
    """``x: [B, n]`` (float64) -> the model's first output ``[B, k]`` (float64)."""
    out = sess.run(None, {sess.get_inputs()[0].name: x.astype(np.float32)})[0]
    return np.asarray(out, dtype=np.float64).reshape(x.shape[0], -1)


def deployed_condition(problem, rho: float, controller: Path, lyapunov, x: np.ndarray):
    """eq:verifier_condition's outputs ``[B, 2 + 2 M n]`` (unroll.py's layout) from the
    deployed files: ``u = controller.onnx(x_i)`` by onnxruntime, ``x_{i+1} = f(x_i, u)`` in
    float64, ``V`` = ``lyapunov(x)`` (a callable ``[B, n] -> [B, 1]``)."""
    sess = _session(controller)
    plant = problem.system.to(dtype=torch.float64)
    lo = problem.lower.double().numpy()[None]
    up = problem.upper.double().numpy()[None]
    V0 = lyapunov(x)
    weighted = np.zeros_like(V0)
    margins, xi = [], x
    for i in range(problem.M):
        u = torch.as_tensor(_run(sess, xi))
        with torch.no_grad():
            xi = plant(torch.as_tensor(xi), u).numpy()
        weighted = weighted + problem.sigma[i] / problem.M * lyapunov(xi)
        margins += [xi - lo, up - xi]
    neg_F = (1.0 - problem.alpha) * V0 - weighted
    return np.concatenate([neg_F, *margins, V0 - rho], axis=1)


def _samples(problem, k: int = 4096) -> np.ndarray:
    g = torch.Generator().manual_seed(0)
    lo, up = problem.lower.double(), problem.upper.double()
    x = lo + (up - lo) * torch.rand(k, problem.n, generator=g, dtype=torch.float64)
    return torch.cat([x, lo[None], up[None], problem.x_eq.double().reshape(1, -1)]).numpy()


def test_every_shipped_verify_spec_is_checked():
    assert len(SPECS) >= 10, [p.name for p in SPECS]


@pytest.mark.parametrize("spec", SPECS, ids=lambda p: p.stem)
def test_shipped_spec_names_the_deployed_controller(spec):
    c = load_spec(spec).model.controller
    assert c.state_dict is None, f"{spec.name}: controller by state_dict, not by its ONNX"
    assert c.onnx is not None or c.K is not None


@pytest.mark.parametrize(
    "spec",
    [p for p in SPECS if load_spec(p).model.controller.onnx is not None],
    ids=lambda p: p.stem,
)
def test_shipped_onnx_equal_the_proven_condition_graph(spec):
    model = load_spec(spec).model
    problem = problem_from_spec(model)
    rho = float(model.rho_value)
    controller = Path(model.controller.onnx)
    v_onnx = controller.parent / "lyapunov.onnx"
    assert v_onnx.is_file(), f"{spec.name}: no lyapunov.onnx beside {controller}"
    v_sess = _session(v_onnx)
    x = _samples(problem)
    # the V the verifier proves, where the spec names it by weights (the exact-V bounds need
    # the quadratic form), must be the shipped lyapunov.onnx too
    with torch.no_grad():
        v_proven = problem.lyapunov.double()(torch.as_tensor(x)).numpy().reshape(-1, 1)
    v_ship = _run(v_sess, x)
    assert np.abs(v_ship - v_proven).max() <= SCALED_TOL * max(1.0, np.abs(v_proven).max())
    ref = deployed_condition(problem, rho, controller, lambda z: _run(v_sess, z), x)
    graph = ConditionGraph(problem, rho, seed=model.seed)  # what `lyapverify run` proves
    got = np.asarray(run_onnxruntime(graph.model, torch.as_tensor(x, dtype=torch.float32)))
    assert got.shape == ref.shape
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    err = (np.abs(got - ref) / scale).max(axis=0)
    worst = int(err.argmax())
    assert err.max() <= SCALED_TOL, (
        f"{spec.name}: condition.onnx column {worst} differs from the shipped ONNX by "
        f"{err.max():.3g} of its scale"
    )


def test_a_shipped_controller_that_is_not_the_proven_one_is_caught(tmp_path):
    """The check above fails on a controller.onnx whose saturation differs from the proven
    controller's (the thrust limits halved): the rebuilt condition moves by far more than
    SCALED_TOL."""
    from lyapverify.export import to_onnx

    spec = REPO / "specs" / "quadrotor2d_yang_M2.yaml"
    model = load_spec(spec).model
    problem = problem_from_spec(model)
    x = _samples(problem, 2048)
    wrong = tmp_path / "controller.onnx"

    class HalfThrust(torch.nn.Module):
        def __init__(self, c):
            super().__init__()
            self.c = c

        def forward(self, z):
            return torch.minimum(self.c(z), 0.5 * problem.system.u_upper.to(z))

    to_onnx(
        HalfThrust(problem.controller).eval(), torch.as_tensor(x[:2], dtype=torch.float32), wrong
    )
    v_sess = _session(Path(model.controller.onnx).parent / "lyapunov.onnx")
    rho = float(model.rho_value)
    ref = deployed_condition(problem, rho, wrong, lambda z: _run(v_sess, z), x)
    got = np.asarray(
        run_onnxruntime(
            ConditionGraph(problem, rho, seed=0).model, torch.as_tensor(x, dtype=torch.float32)
        )
    )
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    assert (np.abs(got - ref) / scale).max() > 100 * SCALED_TOL
