"""The command line contract: version, usage errors, spec validation errors (exit 2, one line)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lyapverify import __version__
from lyapverify.cli import main


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lyapverify", *args], capture_output=True, text=True, cwd=cwd
    )


def test_version():
    r = run_cli("--version")
    assert r.returncode == 0
    assert __version__ in r.stdout


def test_help_lists_run():
    r = run_cli("--help")
    assert r.returncode == 0 and "run" in r.stdout


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def test_missing_spec_file(capsys, tmp_path):
    assert main(["run", str(tmp_path / "nope.yaml")]) == 2
    err = _one_line_error(capsys)
    assert "nope.yaml" in err and "not found" in err


def test_malformed_yaml(capsys, tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("task: lqr\nsystem: {A: [[1.0]\n")
    assert main(["run", str(p)]) == 2
    err = _one_line_error(capsys)
    assert "bad.yaml" in err and "malformed YAML" in err and "line" in err


def test_unknown_task(capsys, tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("task: fly\n")
    assert main(["run", str(p)]) == 2
    err = _one_line_error(capsys)
    assert "task" in err and "fly" in err


def test_not_a_mapping(capsys, tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("- 1\n- 2\n")
    assert main(["run", str(p)]) == 2
    assert "mapping" in _one_line_error(capsys)


def test_bad_flag_is_one_line():
    r = run_cli("run", "x.yaml", "--device", "tpu")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--device" in r.stderr


@pytest.mark.parametrize("timeout", ["0", "-3"])
def test_nonpositive_timeout(capsys, tmp_path, timeout):
    p = tmp_path / "t.yaml"
    p.write_text("task: lqr\nsystem: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}\n")
    assert main(["run", str(p), "--timeout", timeout]) == 2
    assert "--timeout" in _one_line_error(capsys)
