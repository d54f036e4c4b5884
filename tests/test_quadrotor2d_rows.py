"""The trained 2D-quadrotor pairs shipped as verify specs (specs/quadrotor2d_yang_M<M>.yaml on
Yang et al.'s plant, specs/quadrotor2d_M<M>.yaml on the plant Appendix F states): sampled checks
of their sublevel sets, the Yang M = 1 row's rate guard, and the slow proof of that row."""

from __future__ import annotations

import json

import pytest
import yaml
from conftest import REPO
from test_verify_spec import _sublevel_points

from lyapverify.attack import find_counterexamples, recheck_by_simulation
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec, validate_spec

# the shipped trained pairs: Yang et al.'s plant, and the plant Appendix F states
TRAINED = sorted((REPO / "specs").glob("quadrotor2d_yang_M?.yaml"))
TRAINED += sorted((REPO / "specs").glob("quadrotor2d_M?.yaml"))


def test_the_shipped_quadrotor_rows_are_checked():
    assert {f.stem for f in TRAINED} >= {
        "quadrotor2d_yang_M1",
        "quadrotor2d_yang_M2",
        "quadrotor2d_yang_M3",
        "quadrotor2d_M1",
    }


@pytest.mark.parametrize("spec_file", TRAINED, ids=lambda f: f.stem)
def test_trained_quadrotor_spec_has_no_counterexample_in_its_sublevel_set(spec_file):
    spec = load_spec(spec_file).model
    p = problem_from_spec(spec)
    x = _sublevel_points(p, 200_000, seed=7)  # the M = 3 ellipsoid is 86 % outside X
    assert len(x) > 10_000
    assert not bool(recheck_by_simulation(p, x).confirmed.any())
    # above the sampled clean level of training, PGD falsifies (the check can fail)
    models = REPO / "models" / spec_file.stem
    meta = json.loads((models / "train.json").read_text())
    high = max(1.25 * meta["clean_level"], 1.1 * p.rho)
    assert len(find_counterexamples(p.with_rho(high), seed=0)) > 0


@pytest.mark.slow
def test_trained_quadrotor_M1_spec_verifies():
    from lyapverify import verify

    f = REPO / "specs" / "quadrotor2d_yang_M1.yaml"
    r = verify(f, roa_samples=100_000, roa_trials=1)
    assert r.status == "verified" and r.roa["volume"] > 40


def test_rate_guard_at_margin_0_leaves_X_by_rounding_on_the_shipped_M1_pair():
    """The M = 1 row proves its guard at margin 0.01. At margin 0 the guard puts theta_dot+ on
    X's face exactly, and rounding takes it out: the float64 recheck must call that an exit (no
    tolerance on X), not a pass. The same search at the shipped margin finds no counterexample
    below the shipped rho."""
    f = REPO / "specs" / "quadrotor2d_yang_M1.yaml"
    raw = yaml.safe_load(f.read_text())
    shipped = problem_from_spec(load_spec(f).model)
    # the row's weights (models/quadrotor2d_yang_M1/controller.pt) with the guard at margin 0
    raw["controller"] = {
        "state_dict": "../models/quadrotor2d_yang_M1/controller.pt",
        "hidden": [8],
        "activation": "leaky_relu",
        "guard": {"state": "theta_dot", "margin": 0.0},
    }
    p = problem_from_spec(validate_spec(raw, where=str(f), base_dir=f.parent).model)
    rho = shipped.rho
    ce = find_counterexamples(p.with_rho(rho), seed=0, n_starts=8192, steps=100)
    rc = recheck_by_simulation(p, ce.x, rho=rho)
    reasons = [r for r, ok in zip(rc.reasons, rc.confirmed.tolist(), strict=True) if ok]
    assert any("theta_dot" in r and "leaves the domain" in r for r in reasons)
    ce = find_counterexamples(shipped, seed=0, n_starts=8192, steps=100)
    assert not bool(recheck_by_simulation(shipped, ce.x).confirmed.any())
