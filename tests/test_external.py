"""External check: the six cases of tests/data/external (trained by another group) verify with
tolerance 1e-6 as alpha-beta-CROWN used, and their independent reference finds no sampled
counterexample."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from conftest import EXTERNAL_CASES

from lyapverify.spec.verify import case_dir_spec
from lyapverify.verifier import verify

SLOW_CASES = {  # the path-tracking graphs take a few seconds each: run with -m slow
    "path_tracking_state_feedback",
    "path_tracking_state_feedback_small_torque",
    "path_tracking_state_feedback_quadratic",
}


def external_spec(case_dir: Path, M: int = 1, sigma=None, rho=None) -> str:
    extra = "verifier: {timeout: 300}\nroa: {samples: 100000, trials: 2, plot: false}\n"
    return case_dir_spec(case_dir, M, sigma, rho, extra)


def reference_module(external: Path):
    spec = importlib.util.spec_from_file_location("external_reference", external / "reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _params():
    out = []
    for name in EXTERNAL_CASES:
        marks = [pytest.mark.slow] if name in SLOW_CASES else []
        out.append(pytest.param(name, marks=marks, id=name))
    return out


@pytest.mark.parametrize("name", _params())
def test_external_case_verifies(name, external_dir, tmp_path):
    case = external_dir / name
    c = json.loads((case / "case.json").read_text())
    spec = tmp_path / f"{name}.yaml"
    spec.write_text(external_spec(case))
    res = verify(spec, artifact_dir=tmp_path)
    assert res.status == "verified", (res.bab, res.counterexample)
    assert res.rho == c["rho"] and res.condition["tolerance"] == 1e-6
    assert res.bab["undecided_volume"] == 0.0
    assert res.sampled_check["violations"] == 0
    # the certified fraction {V <= rho} agrees with the reference's sampled fraction
    ref = reference_module(external_dir)
    _, out = ref.evaluate(str(case), n=100_000, seed=0)
    assert out["safe_on_samples"], out
    assert res.roa["fraction"] == pytest.approx(out["frac_V_le_rho"], abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("M,sigma", [(2, [0.4, 1.6]), (3, [0.3, 1.5, 1.2])])
@pytest.mark.parametrize("rho", [672.0, 700.0])
def test_external_pendulum_multistep(external_dir, tmp_path, M, sigma, rho):
    case = external_dir / "pendulum_state_feedback"
    spec = tmp_path / "ms.yaml"
    spec.write_text(external_spec(case, M, sigma, rho))
    res = verify(spec, artifact_dir=tmp_path)
    assert res.status == "verified", res.bab
    assert res.sampled_check["violations"] == 0


def test_external_pendulum_above_its_largest_level_is_falsified(external_dir, tmp_path):
    """case.json: sampled violations appear from V ~ 700-710 on; at rho = 760 the verifier must
    return a counterexample that the group's own reference (numpy + onnxruntime) confirms."""
    import numpy as np

    case = external_dir / "pendulum_state_feedback"
    spec = tmp_path / "hi.yaml"
    spec.write_text(external_spec(case, rho=760.0))
    res = verify(spec, artifact_dir=tmp_path)
    assert res.status == "falsified"
    ref = reference_module(external_dir)
    c = json.loads((case / "case.json").read_text())
    sc, sv = ref.sessions(str(case))
    x = np.asarray([res.counterexample["x"]], dtype=np.float64)
    u = ref.run(sc, x.astype(np.float32))
    V = ref.run(sv, x.astype(np.float32))[:, 0]
    xn = ref.dynamics(c, x, u)
    Vn = ref.run(sv, xn.astype(np.float32))[:, 0]
    decrease_fails = Vn - (1 - c["kappa"]) * V >= 1e-6
    leaves = np.any((xn < np.array(c["box_lower"]) - 1e-6) | (xn > np.array(c["box_upper"]) + 1e-6))
    assert V[0] < 760.0 and (bool(decrease_fails[0]) or bool(leaves))
