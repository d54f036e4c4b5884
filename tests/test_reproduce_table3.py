"""tools/reproduce_table3.py: saved reports stand in for a row only for the very graph."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import reproduce_table3 as t3  # noqa: E402

from lyapverify.cli import main as cli  # noqa: E402

SPEC = REPO / "specs" / "path_tracking_M1.yaml"


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    """``lyapverify run specs/path_tracking_M1.yaml --json R`` (about 2 s of proof)."""
    out = tmp_path_factory.mktemp("t3") / "r.json"
    assert cli(["run", str(SPEC), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["status"] == "verified"
    return out


def _spec_copy(tmp_path: Path, rho: float | None = None) -> Path:
    """The shipped spec with absolute model paths (and another rho if given)."""
    text = SPEC.read_text().replace("../models/", f"{REPO / 'models'}/")
    if rho is not None:
        lines = [f"rho: {rho}" if ln.startswith("rho:") else ln for ln in text.splitlines()]
        text = "\n".join(lines) + "\n"
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_a_matching_report_stands_in_for_the_row(report, tmp_path):
    row = t3.report_row(SPEC, t3.read_reports([report]))
    rep = json.loads(report.read_text())
    assert row is not None and row["from_report"] == str(report)
    assert row["rho"] == rep["rho"] and row["volume"] == rep["roa"]["volume"]
    # the same graph from a spec elsewhere (absolute paths) matches too
    assert t3.report_row(_spec_copy(tmp_path), t3.read_reports([report])) is not None


def test_a_batch_report_says_how_many_workers_its_wall_time_is_over(report, tmp_path):
    rep = json.loads(report.read_text())
    assert t3.report_row(SPEC, t3.read_reports([report]))["workers"] == 1
    split = tmp_path / "split.json"
    bab = {**rep["bab"], "distributed": {"workers": 2, "tasks": 9, "lost_tasks": 0}}
    split.write_text(json.dumps({**rep, "bab": bab}))
    row = {"system": "path_tracking", "M": 1, **t3.report_row(SPEC, t3.read_reports([split]))}
    assert row["workers"] == 2
    assert "2 workers" in t3._line(row) and "(2 workers)" in t3.table([row])


def test_a_report_of_another_level_or_status_does_not(report, tmp_path):
    rep = json.loads(report.read_text())
    lower = _spec_copy(tmp_path, rho=0.99 * float(rep["rho"]))
    assert (
        t3.report_row(lower, t3.read_reports([report])) is None
    )  # another level row: another graph
    bad = tmp_path / "unknown.json"
    bad.write_text(json.dumps({**rep, "status": "unknown"}))
    assert t3.report_row(SPEC, t3.read_reports([bad])) is None
    forged = tmp_path / "forged.json"
    forged.write_text(json.dumps({**rep, "export": {**rep["export"], "sha256": "0" * 64}}))
    assert t3.report_row(SPEC, t3.read_reports([forged])) is None


def test_table_uses_the_report_and_bad_reports_exit_2(report, tmp_path, capsys):
    out = tmp_path / "t.json"
    argv = ["--systems", "path_tracking", "--M", "1", "--reports", str(report), "--json", str(out)]
    assert t3.main(argv) == 0
    (row,) = json.loads(out.read_text())
    assert row["from_report"] == str(report) and row["status"] == "verified"
    assert "report" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        t3.main(["--systems", "path_tracking", "--reports", str(tmp_path / "nope.json")])
    assert err.value.code == 2
    assert "--reports" in capsys.readouterr().err
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(SystemExit) as err:
        t3.main(["--systems", "path_tracking", "--reports", str(listed)])
    assert err.value.code == 2
    assert "not a `lyapverify run --json` report" in capsys.readouterr().err
