"""The package's public names: ``__all__`` resolves, ``dir(lyapverify)`` lists it, and
``import lyapverify`` stays cheap (no torch until a name is used)."""

from __future__ import annotations

import subprocess
import sys

import lyapverify


def test_every_public_name_resolves():
    for name in lyapverify.__all__:
        assert getattr(lyapverify, name) is not None, name
    from lyapverify.attack import find_counterexamples
    from lyapverify.bounds import compute_bounds
    from lyapverify.errors import SpecError
    from lyapverify.verifier import VerifyResult, verify

    assert lyapverify.verify is verify and lyapverify.VerifyResult is VerifyResult
    assert lyapverify.compute_bounds is compute_bounds
    assert lyapverify.find_counterexamples is find_counterexamples
    assert lyapverify.SpecError is SpecError


def test_dir_lists_the_public_api():
    names = dir(lyapverify)
    for name in ("verify", "compute_bounds", "find_counterexamples", "load_spec", "run_spec"):
        assert name in names, name
    assert {"SpecError", "UserError", "ModelError", "VerifyResult"} <= set(names)
    assert sorted(names) == sorted(lyapverify.__all__)


def test_unknown_name_is_an_attribute_error():
    try:
        lyapverify.no_such_name  # noqa: B018
    except AttributeError as err:
        assert "no_such_name" in str(err)
    else:
        raise AssertionError("lyapverify.no_such_name resolved")


def test_import_does_not_load_torch():
    code = "import sys, lyapverify; dir(lyapverify); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_run_spec_returns_the_report(tmp_path):
    spec = tmp_path / "lqr.yaml"
    spec.write_text(
        "task: lqr\nsystem: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}\n"
        "multi_step:\n  - {M: 2, sigma: [1.54, 0.46]}\n"
    )
    report = lyapverify.run_spec(spec, out_dir=tmp_path / "out")
    assert report["task"] == "lqr" and report["status"] == "certified"
    assert abs(report["gamma_star"] - 1 / 3) < 1e-6
    assert "total_s" in report["timing"]
