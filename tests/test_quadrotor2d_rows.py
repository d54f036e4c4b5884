"""The trained 2D-quadrotor pairs shipped as verify specs (specs/quadrotor2d_M<M>.yaml on Yang
et al.'s plant, and the pairs under specs/candidates/): sampled checks of their sublevel sets,
the M = 1 row's rate guard, and the slow proof of the M = 1 row."""

from __future__ import annotations

import json

import pytest
import yaml
from conftest import REPO
from test_verify_spec import _sublevel_points

from lyapverify.attack import find_counterexamples, recheck_by_simulation
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec, validate_spec

TRAINED = [REPO / "specs" / f"quadrotor2d_M{M}.yaml" for M in (1, 2, 3)]  # Yang et al.'s plant
# pairs on the default plant (dt 0.05, explicit Euler)
TRAINED += [REPO / "specs" / "candidates" / f"quadrotor2d_dt005_M{M}.yaml" for M in (1, 2, 3)]
# trained pairs whose proof did not finish (docs/synthesis.md): the same sampled checks
TRAINED += [REPO / "specs" / "candidates" / f"quadrotor2d_M{M}.yaml" for M in (1, 2, 3)]
# the M = 1 pair that started the default-plant rows (verified, docs/reports/candidates/)
TRAINED += [REPO / "specs" / "candidates" / "quadrotor2d_M1_base.yaml"]
# the M = 1 pair on Yang et al.'s plant (guard margin 0.03) that the M = 1 row was tuned from
TRAINED += [REPO / "specs" / "candidates" / "quadrotor2d_M1_yang_stop24.yaml"]


@pytest.mark.parametrize("spec_file", TRAINED, ids=lambda f: f.parent.name + "/" + f.stem)
def test_trained_quadrotor_spec_has_no_counterexample_in_its_sublevel_set(spec_file):
    if not spec_file.is_file():
        pytest.skip("spec not shipped")
    spec = load_spec(spec_file).model
    p = problem_from_spec(spec)
    x = _sublevel_points(p, 200_000, seed=7)  # the M = 3 ellipsoid is 86 % outside X
    assert len(x) > 10_000
    assert not bool(recheck_by_simulation(p, x).confirmed.any())
    # above the sampled clean level of training, PGD falsifies (the check can fail)
    models = REPO / "models" / spec_file.relative_to(REPO / "specs").parent / spec_file.stem
    meta = json.loads((models / "train.json").read_text())
    high = max(1.25 * meta["clean_level"], 1.1 * p.rho)
    assert len(find_counterexamples(p.with_rho(high), seed=0)) > 0


@pytest.mark.slow
def test_trained_quadrotor_M1_spec_verifies():
    from lyapverify import verify

    f = REPO / "specs" / "quadrotor2d_M1.yaml"
    if not f.is_file():
        pytest.skip("spec not shipped")
    r = verify(f, roa_samples=100_000, roa_trials=1)
    assert r.status == "verified" and r.roa["volume"] > 40


def test_rate_guard_at_margin_0_leaves_X_by_rounding_on_the_shipped_M1_pair():
    """The M = 1 row proves its guard at margin 0.01. At margin 0 the guard puts theta_dot+ on
    X's face exactly, and rounding takes it out: the float64 recheck must call that an exit (no
    tolerance on X), not a pass. The same search at the shipped margin finds no counterexample
    below the shipped rho."""
    f = REPO / "specs" / "quadrotor2d_M1.yaml"
    if not f.is_file():
        pytest.skip("spec not shipped")
    raw = yaml.safe_load(f.read_text())
    shipped = problem_from_spec(load_spec(f).model)
    # the row's weights (models/quadrotor2d_M1/controller.pt) with the guard at margin 0
    raw["controller"] = {
        "state_dict": "../models/quadrotor2d_M1/controller.pt",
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
