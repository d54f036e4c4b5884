"""The verify spec: the flagship loads and builds; every bad input is one line naming its field."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml
from conftest import REPO
from onnx import numpy_helper

from lyapverify import nets
from lyapverify.cli import main
from lyapverify.errors import ModelError, SpecError
from lyapverify.export import to_onnx
from lyapverify.problem import domain_minus_hole, problem_from_spec
from lyapverify.spec import load_spec, validate_spec
from lyapverify.systems import get_system

FLAGSHIP = REPO / "specs" / "pendulum_M3.yaml"


@pytest.fixture()
def models(tmp_path):
    """A pendulum controller / certificate pair as ONNX and state dicts in tmp_path."""
    torch.manual_seed(0)
    s = get_system("pendulum")
    c = nets.appendix_f_controller(s)
    V = nets.appendix_f_lyapunov(s)
    ex = torch.zeros(2, 2)
    to_onnx(c, ex, tmp_path / "controller.onnx", output_names=["u"])
    to_onnx(V, ex, tmp_path / "lyapunov.onnx", output_names=["V"])
    torch.save(c.state_dict(), tmp_path / "controller.pt")
    torch.save(V.state_dict(), tmp_path / "lyapunov.pt")
    return tmp_path


def _base():
    return {
        "task": "verify",
        "system": {"name": "pendulum"},
        "domain": {"lower": [-12, -12], "upper": [12, 12]},
        "controller": {"onnx": "controller.onnx"},
        "lyapunov": {"onnx": "lyapunov.onnx"},
        "condition": {
            "M": 3,
            "sigma": [0.3, 1.5, 1.2],
            "alpha": 0.001,
            "origin_box": 0.012,
            "tolerance": 0.0,
        },
        "rho": "auto",
        "verifier": {"method": "crown", "timeout": 600},
        "roa": {"samples": 1000000, "trials": 10},
    }


def _validate(data, base_dir):
    return validate_spec(data, where="t.yaml", base_dir=Path(base_dir))


def _error(data, base_dir) -> str:
    with pytest.raises(SpecError) as e:
        _validate(data, base_dir)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("t.yaml: ")
    return msg


def test_issue_example_validates_and_builds(models):
    loaded = _validate(_base(), models)
    spec = loaded.model
    assert spec.rho_value is None and spec.condition.sigma == [0.3, 1.5, 1.2]
    p = problem_from_spec(spec)
    assert (p.n, p.m, p.M) == (2, 1, 3) and p.origin_box == 0.012 and p.rho is None
    cond = p.condition_module(100.0)
    assert cond(torch.zeros(4, 2) + 1.0).shape == (4, 14)
    lows, ups = p.region_boxes()
    assert lows.shape == (4, 2)
    assert loaded.dump()["condition"]["M"] == 3


@pytest.mark.parametrize("variant", ["state_dict", "inline_K", "quadratic_P", "defaults"])
def test_other_model_forms(models, variant):
    d = _base()
    if variant == "state_dict":
        d["controller"] = {"state_dict": "controller.pt", "hidden": [8, 8, 8]}
        d["lyapunov"] = {"type": "neural", "state_dict": "lyapunov.pt"}
    elif variant == "inline_K":
        d["controller"] = {"K": [[1.4, 0.5]], "clamp": "clip"}
    elif variant == "quadratic_P":
        d["lyapunov"] = {"type": "quadratic", "P": [[1.0, 0.1], [0.1, 0.5]]}
    else:
        del d["domain"], d["rho"], d["verifier"], d["roa"]
        d["condition"] = {"M": 2}
    spec = _validate(d, models).model
    p = problem_from_spec(spec)
    assert p.condition_module(10.0)(torch.ones(3, 2)).shape == (3, 2 + 2 * p.M * 2)
    if variant == "defaults":
        assert (
            p.sigma == (1.0, 1.0)
            and p.lower.tolist() == [-12.0, -12.0]
            and spec.roa.samples == 10**6
        )


def test_onnx_plant_spec(models):
    s = get_system("pendulum")
    to_onnx(s, (torch.zeros(2, 2), torch.zeros(2, 1)), models / "dyn.onnx", input_names=["x", "u"])
    d = _base()
    d["system"] = {"onnx": "dyn.onnx", "u_lower": [-6], "u_upper": [6]}
    p = problem_from_spec(_validate(d, models).model)
    x = torch.rand(5, 2)
    assert torch.allclose(p.system(x, torch.ones(5, 1)), s(x, torch.ones(5, 1)), atol=1e-5)
    del d["domain"]
    assert "domain: required" in _error(d, models)


@pytest.mark.parametrize(
    "edit,field,words",
    [
        (lambda d: d["domain"].update(lower=[-12, 12]), "domain.lower", "below upper"),
        (
            lambda d: d["domain"].update(lower=[-1, -1, -1], upper=[1, 1, 1]),
            "domain.lower",
            "expected 2",
        ),
        (lambda d: d["condition"].update(sigma=[1.0, 2.0]), "condition.sigma", "M=3"),
        (lambda d: d["condition"].update(sigma=[0.3, 1.5, 1.1]), "condition.sigma", "sum"),
        (lambda d: d["condition"].update(sigma=[-0.5, 2.0, 1.5]), "condition.sigma", "negative"),
        (lambda d: d["condition"].update(M=0, sigma=None), "condition.M", "at least 1"),
        (lambda d: d["condition"].update(alpha=1.5), "condition.alpha", "[0, 1)"),
        (lambda d: d["condition"].update(origin_box=-0.1), "condition.origin_box", ""),
        (lambda d: d.update(rho=0), "rho", "positive"),
        (lambda d: d.update(rho=-3.0), "rho", "positive"),
        (lambda d: d.update(rho="big"), "rho", "expected 'auto' or a positive number"),
        (
            lambda d: d.update(lyapunov={"type": "quadratic"}),
            "lyapunov",
            "needs exactly one of P, state_dict",
        ),
        (lambda d: d["condition"].update(M=2.5), "condition.M", "integer"),
        (lambda d: d["controller"].update(onnx="missing.onnx"), "controller.onnx", "not found"),
        (lambda d: d["lyapunov"].update(onnx="nope/V.onnx"), "lyapunov.onnx", "not found"),
        (lambda d: d["system"].update(params={"mass": 2}), "system.params", "mass"),
        (lambda d: d["system"].update(name="rocket"), "system.name", "rocket"),
        (lambda d: d.update(extra=1), "extra", "unknown key"),
        (lambda d: d["verifier"].update(method="mip"), "verifier.method", ""),
        (lambda d: d["roa"].update(samples=0), "roa.samples", "at least 1"),
        (lambda d: d["controller"].update(K=[[1, 2]]), "controller", "exactly one"),
        (lambda d: d["lyapunov"].update(type="quadratic"), "lyapunov.type", "not allowed"),
        (
            lambda d: d.update(lyapunov={"type": "quadratic", "P": [[1, 0], [0, -1]]}),
            "lyapunov.P",
            "positive definite",
        ),
        (lambda d: d.update(lyapunov={"type": "neural"}), "lyapunov.state_dict", "required"),
    ],
)
def test_bad_inputs_one_line_naming_the_field(models, edit, field, words):
    d = _base()
    edit(d)
    msg = _error(d, models)
    assert f"t.yaml: {field}" in msg, msg
    assert words in msg, msg


def _onnx_plant(models: Path, declared: bool = True) -> None:
    """The pendulum as an ONNX plant ``dyn.onnx`` (x [B, 2], u [B, 1]); with ``declared``
    False its input widths are left out, so only the spec fields give them."""
    s = get_system("pendulum")
    path = models / "dyn.onnx"
    to_onnx(s, (torch.zeros(2, 2), torch.zeros(2, 1)), path, input_names=["x", "u"])
    if not declared:
        m = onnx.load(path)
        for vi in m.graph.input:
            vi.type.tensor_type.shape.dim[1].Clear()  # neither a value nor a name
        onnx.save(m, path)


@pytest.mark.parametrize(
    "system,domain,field,words",
    [
        ({"x_eq": [0, 0, 0]}, None, "system.x_eq", "expected 2 entries (the plant dyn.onnx"),
        ({"u_eq": [0, 0]}, None, "system.u_eq", "expected 1 entry (the plant dyn.onnx"),
        ({"u_lower": [-6, -6], "u_upper": [6, 6]}, None, "system.u_lower", "expected 1 entry"),
        ({"u_eq": [0], "u_lower": [-6], "u_upper": [6, 7]}, None, "system.u_upper", "1 entries"),
        ({"state_names": ["theta"]}, None, "system.state_names", "expected 2 entries"),
        ({}, ([-1, -1, -1], [1, 1, 1]), "domain.lower", "expected 2 entries"),
    ],
)
def test_onnx_plant_field_lengths_name_the_spec_field(models, system, domain, field, words):
    _onnx_plant(models)
    d = _base()
    d["system"] = {"onnx": "dyn.onnx", **system}
    if domain is not None:
        d["domain"] = {"lower": domain[0], "upper": domain[1]}
    msg = _error(d, models)
    assert f"t.yaml: {field}: " in msg, msg
    assert words in msg, msg
    assert "dyn.onnx:" not in msg  # the spec field is at fault, not the plant file


def test_undeclared_plant_widths_come_from_the_domain(models):
    _onnx_plant(models, declared=False)
    d = _base()
    d["system"] = {"onnx": "dyn.onnx", "x_eq": [0, 0, 0], "u_eq": [0]}
    msg = _error(d, models)
    assert "t.yaml: system.x_eq: expected 2 entries (like domain.lower), got 3" in msg, msg
    d["system"] = {"onnx": "dyn.onnx", "u_eq": [0], "u_lower": [-6, -6], "u_upper": [6, 6]}
    assert "t.yaml: system.u_lower: expected 1 entry (like system.u_eq)" in _error(d, models)
    d["system"] = {"onnx": "dyn.onnx", "x_eq": [0, 0], "u_eq": [0]}  # consistent: validates
    assert _validate(d, models).model.system.x_eq == [0.0, 0.0]


def test_model_shape_and_weight_errors_at_build(models):
    d = _base()
    d["controller"] = {"K": [[1.0, 2.0, 3.0]]}
    with pytest.raises(SpecError, match=r"t.yaml: controller.K: expected a \[1, 2\]"):
        problem_from_spec(_validate(d, models).model)
    # an ONNX controller with 3 inputs for a 2-state system
    to_onnx(nets.MLP(3, (4,), 1), torch.zeros(2, 3), models / "c3.onnx")
    d = _base()
    d["controller"] = {"onnx": "c3.onnx"}
    with pytest.raises(ModelError) as e:
        problem_from_spec(_validate(d, models).model)
    assert "c3.onnx" in str(e.value) and "[B, 2]" in str(e.value) and "\n" not in str(e.value)
    # a certificate with two outputs
    to_onnx(nets.MLP(2, (4,), 2), torch.zeros(2, 2), models / "v2.onnx")
    d = _base()
    d["lyapunov"] = {"onnx": "v2.onnx"}
    with pytest.raises(ModelError, match=r"v2.onnx.*\[B, 1\]"):
        problem_from_spec(_validate(d, models).model)
    # NaN weights
    m = onnx.load(models / "controller.onnx")
    init = m.graph.initializer[0]
    arr = numpy_helper.to_array(init).copy()
    arr.flat[0] = np.nan
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    onnx.save(m, models / "nan.onnx")
    d = _base()
    d["controller"] = {"onnx": "nan.onnx"}
    with pytest.raises(ModelError, match="nan.onnx.*NaN or inf"):
        problem_from_spec(_validate(d, models).model)


def test_cli_bad_spec_exit_2_one_line(models, capsys):
    d = _base()
    d["condition"]["sigma"] = [0.3, 1.5]
    p = models / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    assert main(["run", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "condition.sigma" in err and "Traceback" not in err


def test_domain_minus_hole_boxes():
    lo, up = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0])
    lows, ups = domain_minus_hole(lo, up, 0.1)
    assert lows.shape == (4, 2)
    g = torch.Generator().manual_seed(0)
    x = lo + (up - lo) * torch.rand(20000, 2, generator=g)
    inside = ((x[:, None] >= lows) & (x[:, None] <= ups)).all(-1)
    in_hole = x.abs().max(1).values < 0.1
    assert torch.equal(inside.any(1), ~in_hole)  # union is X minus the open hole
    vol = float(torch.prod(ups - lows, 1).sum())
    assert vol == pytest.approx(8.0 - 0.04, rel=1e-6)  # disjoint up to faces
    assert domain_minus_hole(lo, up, 0.0)[0].shape == (1, 2)


# the flagship (jointly trained pair) and the LQR-based reference pair, both M = 3
SHIPPED_M3 = [FLAGSHIP, REPO / "specs" / "pendulum_lqr_M3.yaml"]


@pytest.mark.parametrize("spec_file", SHIPPED_M3, ids=lambda f: f.stem)
def test_shipped_M3_spec_loads_and_uses_only_repo_files(spec_file):
    if not spec_file.is_file():
        pytest.skip("spec not shipped")
    spec = load_spec(spec_file).model
    for path in (spec.controller.onnx, spec.lyapunov.onnx):
        assert path is not None and REPO in Path(path).resolve().parents
    assert spec.condition.M == 3 and spec.condition.sigma == [0.3, 1.5, 1.2]
    p = problem_from_spec(spec)
    assert p.rho is not None and p.notes == []


def _sample_check(spec_file, n):
    from lyapverify.attack import recheck_by_simulation

    p = problem_from_spec(load_spec(spec_file).model)
    g = torch.Generator().manual_seed(2024)
    x = p.lower.double() + (p.upper - p.lower).double() * torch.rand(
        n, 2, generator=g, dtype=torch.float64
    )
    x = x[x.abs().max(dim=1).values >= p.origin_box]
    rc = recheck_by_simulation(p, x)
    return p, rc


@pytest.mark.parametrize("spec_file", SHIPPED_M3, ids=lambda f: f.stem)
def test_shipped_M3_has_no_sampled_counterexample_fast(spec_file):
    if not spec_file.is_file():
        pytest.skip("spec not shipped")
    p, rc = _sample_check(spec_file, 50_000)
    assert not bool(rc.confirmed.any())
    # but a level 10% above the shipped one does have one (the check can fail)
    from lyapverify.attack import find_counterexamples

    assert len(find_counterexamples(p.with_rho(p.rho * 1.1), seed=0)) > 0


@pytest.mark.slow
@pytest.mark.parametrize("spec_file", SHIPPED_M3, ids=lambda f: f.stem)
def test_shipped_M3_has_no_sampled_counterexample_1e6(spec_file):
    if not spec_file.is_file():
        pytest.skip("spec not shipped")
    _, rc = _sample_check(spec_file, 1_000_000)
    assert not bool(rc.confirmed.any())


QUADROTOR_LQR = [REPO / "specs" / f"quadrotor2d_lqr_M{M}.yaml" for M in (1, 2, 3)]


def _sublevel_points(p, n, seed):
    """``[k, 6]`` float64 points of {V <= rho} inside X (uniform in the ellipsoid, clipped)."""
    g = torch.Generator().manual_seed(seed)
    Q = p.lyapunov.Q().detach().double()
    L = torch.linalg.cholesky(Q)  # V = |L^T d|^2
    u = torch.randn(n, 6, generator=g, dtype=torch.float64)
    u = (
        u
        / u.norm(dim=1, keepdim=True)
        * torch.rand(n, 1, generator=g, dtype=torch.float64) ** (1 / 6)
    )
    d = torch.linalg.solve_triangular(L.T, (u * math.sqrt(p.rho)).T, upper=True).T
    x = d + p.x_eq.double()
    inside = ((x >= p.lower.double()) & (x <= p.upper.double())).all(dim=1)
    return x[inside & (d.abs().amax(dim=1) >= p.origin_box)]


@pytest.mark.parametrize("spec_file", QUADROTOR_LQR, ids=lambda f: f.stem)
def test_quadrotor_lqr_spec_has_no_counterexample_in_its_sublevel_set(spec_file):
    from lyapverify.attack import find_counterexamples, recheck_by_simulation

    spec = load_spec(spec_file).model
    assert spec.lyapunov.type == "quadratic" and spec.controller.K is not None
    p = problem_from_spec(spec)
    x = _sublevel_points(p, 50_000, seed=7)
    assert len(x) > 10_000
    assert not bool(recheck_by_simulation(p, x).confirmed.any())
    # a level 10% higher is falsified by PGD (the check can fail)
    assert len(find_counterexamples(p.with_rho(p.rho * 1.1), seed=0)) > 0


@pytest.mark.slow
def test_quadrotor_lqr_M3_spec_verifies():
    from lyapverify import verify

    r = verify(REPO / "specs" / "quadrotor2d_lqr_M3.yaml", roa_samples=100_000, roa_trials=1)
    assert r.status == "verified" and r.bab["quadratic_domains"] > 0
