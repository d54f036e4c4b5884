"""``lyapverify batch``: bad input (exit 2, one line, no work), local worker processes give
the same reports as running each spec alone, a killed worker loses nothing, resume skips
finished specs, and the scheduler's retry rules (with a fake pool, no processes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from batch_specs import lqr_spec

from lyapverify.cli import main, run_spec
from lyapverify.jobs import (
    BatchOptions,
    Event,
    Outcome,
    Pool,
    Task,
    complete_report,
    report_file,
    run_batch,
    run_tasks,
    validate_specs,
    worst_status,
)
from lyapverify.jobs import batch as batch_mod
from lyapverify.jobs import pool as pool_mod
from lyapverify.tasks import RunContext


def _no_pool(*a, **k):
    raise AssertionError("a worker pool was started")


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


# --------------------------------------------------------------------------------------
# bad input: exit 2, one line naming the spec, nothing started, nothing written
# --------------------------------------------------------------------------------------
def test_missing_spec_among_valid(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    good = lqr_spec(tmp_path, 2.0)
    out = tmp_path / "out"
    assert main(["batch", str(good), str(tmp_path / "missing.yaml"), "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert "missing.yaml" in err and "not found" in err
    assert not out.exists()


def test_invalid_spec_among_valid(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    a, b = lqr_spec(tmp_path, 2.0), lqr_spec(tmp_path, 3.0)
    bad = tmp_path / "bad.yaml"
    bad.write_text("task: lqr\nsystem: {A: [[2.0]], B: [[1.0, 2.0]], Q: [[1.0]], R: [[1.0]]}\n")
    out = tmp_path / "out"
    assert main(["batch", str(a), str(bad), str(b), "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert "bad.yaml" in err and "system.R" in err
    assert not out.exists()


def test_bad_model_file_names_the_spec(tmp_path, capsys, monkeypatch):
    """A verify spec whose model file is broken is caught before any work (problem built)."""
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    (tmp_path / "ctrl.onnx").write_bytes(b"not onnx")
    spec = tmp_path / "v.yaml"
    spec.write_text(
        "task: verify\nsystem: {name: pendulum}\ncontroller: {onnx: ctrl.onnx}\n"
        "lyapunov: {type: quadratic, P: [[1.0, 0.0], [0.0, 1.0]]}\ncondition: {M: 1}\nrho: 1.0\n"
    )
    assert (
        main(["batch", str(lqr_spec(tmp_path, 2.0)), str(spec), "--out", str(tmp_path / "o")]) == 2
    )
    err = _one_line(capsys)
    assert "v.yaml" in err and "ctrl.onnx" in err


@pytest.mark.parametrize(
    "flags, word",
    [
        (["--workers", "0"], "--workers"),
        (["--timeout", "-1"], "--timeout"),
        (["--slice", "0"], "--slice"),
    ],
)
def test_bad_flags(tmp_path, capsys, monkeypatch, flags, word):
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    assert main(["batch", str(lqr_spec(tmp_path, 2.0)), "--out", str(tmp_path / "o"), *flags]) == 2
    assert word in _one_line(capsys)


def test_missing_ray_is_one_line(tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    code = main(
        ["batch", str(lqr_spec(tmp_path, 2.0)), "--ray", "local", "--out", str(tmp_path / "o")]
    )
    assert code == 2
    err = _one_line(capsys)
    assert "lyapverify[dist]" in err


def test_worst_status_order():
    assert worst_status(["verified", "unknown", "certified"]) == "unknown"
    assert worst_status(["unknown", "falsified", "verified"]) == "falsified"
    assert worst_status(["falsified", "error"]) == "error"
    # a sampled rl-certify pass counts as passed, never above a real unknown
    assert worst_status(["holds_on_samples", "unknown"]) == "unknown"
    assert worst_status(["unknown", "holds_on_samples"]) == "unknown"
    assert worst_status(["holds_on_samples", "verified"]) in ("holds_on_samples", "verified")
    assert [
        batch_mod.status_exit_code(s) for s in ("verified", "falsified", "unknown", "error")
    ] == [0, 1, 3, 2]


# --------------------------------------------------------------------------------------
# local worker processes: same results as alone, a killed worker, resume
# --------------------------------------------------------------------------------------
LQR_KEYS = ("status", "gamma_star")


def _alone(path: Path) -> dict:
    report, _ = run_spec(path, RunContext(spec_path=path, progress=False))
    return report


def _same_lqr(a: dict, b: dict) -> None:
    for k in LQR_KEYS:
        assert a[k] == b[k], k
    assert a["one_step"] == b["one_step"]
    assert a["multi_step"] == b["multi_step"]
    assert a["spec"] == b["spec"]


def test_local_batch_equals_alone_with_a_killed_worker_and_resumes(tmp_path, monkeypatch):
    specs = [lqr_spec(tmp_path, a) for a in (2.0, 1.5, 3.0)]
    alone = {str(p): _alone(p) for p in specs}
    killed: list[int] = []

    def kill_first(pool, worker, task):
        if not killed:  # the worker has just received its task: it cannot have finished it
            killed.append(worker)
            pool.kill(worker)

    out = tmp_path / "out"
    opts = BatchOptions(workers=2, out=out, progress=False, on_dispatch=kill_first)
    res = run_batch(specs, opts)
    assert killed, "no worker was killed"
    assert res.exit_code == 0
    assert res.summary["scheduler"]["retries"] >= 1
    assert res.summary["scheduler"]["lost"] >= 1
    for p in specs:
        rep = json.loads((out / f"{p.stem}.json").read_text())
        _same_lqr(rep, alone[str(p)])
        assert rep["batch"]["mode"] == "whole"
    summary = json.loads((out / "summary.json").read_text())
    assert [r["spec"] for r in summary["specs"]] == [str(p) for p in specs]
    assert {r["status"] for r in summary["specs"]} == {"certified"}
    assert "lqr_2" in res.table and "certified" in res.table

    # rerun with the same --out: nothing to do, no pool
    monkeypatch.setattr(pool_mod, "make_pool", _no_pool)
    again = run_batch(specs, BatchOptions(workers=2, out=out, progress=False))
    assert [r["mode"] for r in again.rows] == ["resumed"] * 3
    assert again.exit_code == 0

    # a changed spec (or a changed option) no longer matches its report: it would be rerun
    specs[1].write_text(specs[1].read_text().replace("[[1.5]]", "[[1.25]]"))
    entries = validate_specs(specs, BatchOptions(out=out))
    done = [complete_report(report_file(out, e), e.fingerprint) is not None for e in entries]
    assert done == [True, False, True]
    entries = validate_specs(specs, BatchOptions(out=out, seed=7))
    assert not any(complete_report(report_file(out, e), e.fingerprint) for e in entries)


# --------------------------------------------------------------------------------------
# the scheduler (a fake in-process pool)
# --------------------------------------------------------------------------------------
class FakePool(Pool):
    """Runs a task at poll time; ``die`` says which (task value, attempt) kills its worker."""

    backend = "fake"

    def __init__(self, size: int, die=lambda task: False):
        self.size = size
        self.die = die
        self.running: dict[int, Task] = {}

    def idle(self):
        return [w for w in range(self.size) if w not in self.running]

    def busy(self):
        return dict(self.running)

    def submit(self, worker, task):
        self.running[worker] = task

    def poll(self, timeout):
        evs = []
        for w, t in list(self.running.items()):
            del self.running[w]
            if self.die(t):
                evs.append(Event("lost", w, t))
            else:
                evs.append(Event("done", w, t, Outcome("ok", t.payload["v"] * 10)))
        return evs

    def close(self):
        pass


def test_scheduler_retries_a_lost_task_and_keeps_every_result():
    tasks = [Task("x", "j", {"v": i}) for i in range(5)]
    got = {}
    pool = FakePool(2, die=lambda t: t.payload["v"] == 3 and t.attempts < 2)
    st = run_tasks(pool, tasks, lambda t, o: got.__setitem__(t.payload["v"], o.value))
    assert got == {i: 10 * i for i in range(5)}
    assert st.lost == 2 and st.retries == 2


def test_scheduler_gives_up_after_max_retries():
    tasks = [Task("x", "j", {"v": i}) for i in range(3)]
    got = {}
    pool = FakePool(1, die=lambda t: t.payload["v"] == 1)
    st = run_tasks(pool, tasks, lambda t, o: got.__setitem__(t.payload["v"], o), max_retries=2)
    assert got[1].status == "lost" and "3 times" in got[1].message
    assert got[0].value == 0 and got[2].value == 20
    assert st.retries == 2


def test_scheduler_follow_up_tasks_and_skip():
    got = []

    def handle(t, o):
        got.append((t.payload["v"], o.status))
        if t.payload["v"] < 3 and o.status == "ok":
            return [Task("x", "j", {"v": t.payload["v"] + 1})]
        return None

    run_tasks(FakePool(1), [Task("x", "j", {"v": 0})], handle)
    assert got == [(0, "ok"), (1, "ok"), (2, "ok"), (3, "ok")]
    # a skipped task is handed over as cancelled, and what its handler returns still runs
    got.clear()
    tasks = [Task("x", "j", {"v": 10}), Task("x", "j", {"v": 11})]

    def handle2(t, o):
        got.append((t.payload["v"], o.status))
        return [Task("x", "j", {"v": 12})] if o.status == "cancelled" else None

    run_tasks(FakePool(1), tasks, handle2, skip=lambda t: t.payload["v"] == 11)
    assert got == [(10, "ok"), (11, "cancelled"), (12, "ok")]
