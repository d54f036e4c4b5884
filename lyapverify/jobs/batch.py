"""``lyapverify batch SPEC... [--workers N] [--ray ADDRESS] [--out DIR]``: many jobs at once.

- Every spec is validated (and a verify spec's models are loaded and checked) before any
  work starts; the first bad one is one line naming it, exit code 2.
- Whole specs are spread over the workers (:mod:`lyapverify.jobs.pool`: local processes
  by default, Ray actors with ``--ray``). A verify spec can also be spread by its
  branch-and-bound sub-domains (``--split``, :class:`lyapverify.jobs.subdomains.SubdomainJob`): a shared queue of boxes,
  bounded in time slices by whichever worker is free, merged into one proof.
- ``--out DIR`` gets one JSON report per spec (``<stem>.json``, the same report as
  ``lyapverify run --json`` plus a ``batch`` key) and ``summary.json``; a summary table is
  printed. Rerunning with the same ``--out`` skips specs whose report is complete and whose
  spec and model files are unchanged (their fingerprint matches); a sub-domain job that was
  interrupted resumes from its checkpoint. A sub-domain job that ran out of time keeps its
  checkpoint, so a rerun with a larger ``--timeout`` goes on from its open boxes (the time
  already spent counts against the new limit).
- Exit code: the worst status among the specs (error 2 > falsified 1 > unknown 3 > 0).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lyapverify.errors import UserError
from lyapverify.jobs.job import Job, SpecJob, error_report
from lyapverify.jobs.plan import (
    BatchOptions,
    SpecEntry,
    complete_report,
    report_file,
    validate_specs,
)
from lyapverify.jobs.subdomains import SubdomainJob
from lyapverify.report import exit_code, format_table, jsonable, write_json

SUMMARY = "summary.json"
# worst first: the batch's exit code is that of its worst status
SEVERITY = {
    "error": 4,
    "falsified": 3,
    "unknown": 2,
    "verified": 0,
    "certified": 0,
    "holds_on_samples": 0,
}


def status_exit_code(status: str) -> int:
    return 2 if status == "error" else exit_code(status)


def worst_status(statuses: Sequence[str]) -> str | None:
    return max(statuses, key=lambda s: SEVERITY.get(s, 2)) if statuses else None


# --------------------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``batch`` subcommand's arguments (``lyapverify.cli`` builds the parser)."""
    p.add_argument("specs", nargs="+", type=Path, metavar="SPEC", help="YAML job specs")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes (default: CPU count; with --ray: the cluster's CPUs)",
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run on a Ray cluster (needs lyapverify[dist]); 'local' starts one here",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("lyapverify_out/batch"),
        metavar="DIR",
        help="JSON reports (one per spec) and summary.json; rerun to resume",
    )
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds per spec; overrides each spec's timeout",
    )
    p.add_argument("--seed", type=int, default=None, metavar="N", help="overrides each spec's seed")
    p.add_argument(
        "--split",
        default="auto",
        choices=["auto", "always", "never"],
        help="spread a verify spec's branch-and-bound boxes over the workers "
        "(auto: when there are more workers than specs)",
    )
    p.add_argument(
        "--slice",
        type=float,
        default=20.0,
        metavar="S",
        dest="slice_s",
        help="seconds of branch-and-bound per sub-domain task (default 20)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def cmd_batch(args: argparse.Namespace) -> int:
    opts = BatchOptions(
        workers=args.workers,
        ray=args.ray,
        out=args.out,
        device=args.device,
        timeout=args.timeout,
        seed=args.seed,
        split=args.split,
        slice_s=args.slice_s,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    try:
        result = run_batch(args.specs, opts)
    except KeyboardInterrupt:
        print(
            f"lyapverify: batch interrupted; finished reports are in {opts.out}: rerun the "
            "same command to resume",
            file=sys.stderr,
        )
        return 130
    print(result.table)
    for r in result.rows:
        if r["status"] == "error":
            print(f"lyapverify: error: {r['spec']}: {r['error']}", file=sys.stderr)
    print(f"batch: {result.exit_code_line()}  ({result.total_s:.1f} s)  reports in {opts.out}")
    return result.exit_code


# --------------------------------------------------------------------------------------
# the result
# --------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    rows: list[dict[str, Any]]
    exit_code: int
    total_s: float
    summary: dict[str, Any]
    reports: dict[str, dict[str, Any]] = field(default_factory=dict)  # by spec path as given

    @property
    def table(self) -> str:
        header = ["spec", "task", "status", "rho", "volume", "time s", "mode"]
        rows = [
            [r["spec"], r["task"], r["status"], r["rho"], r["volume"], r["time_s"], r["mode"]]
            for r in self.rows
        ]
        return format_table(rows, header)

    def exit_code_line(self) -> str:
        statuses = [r["status"] for r in self.rows]
        counts = {s: statuses.count(s) for s in dict.fromkeys(statuses)}
        parts = ", ".join(f"{k} {v}" for k, v in counts.items())
        return f"{len(self.rows)} specs ({parts}); exit code {self.exit_code}"


def summary_row(entry: SpecEntry, report: dict[str, Any], mode: str) -> dict[str, Any]:
    roa = report.get("roa") or {}
    timing = report.get("timing") or {}
    return {
        "spec": str(entry.path),
        "report": f"{entry.name}.json",
        "task": entry.task,
        "status": report.get("status", "error"),
        "exit_code": status_exit_code(report.get("status", "error")),
        "rho": report.get("rho"),
        "volume": roa.get("volume") if isinstance(roa, dict) else None,
        "time_s": timing.get("total_s"),
        "mode": mode,
        "error": report.get("error"),
    }


def make_job(entry: SpecEntry, opts: BatchOptions, n_specs: int, workers: int) -> Job:
    split = opts.split == "always" or (opts.split == "auto" and workers > n_specs)
    if entry.task == "verify" and split and SubdomainJob.supports(entry):
        job = SubdomainJob(entry, opts)
        job.workers = workers
        return job
    return SpecJob(entry, opts)


# --------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------
def run_batch(paths: Sequence[Path | str], opts: BatchOptions | None = None) -> BatchResult:  # noqa: C901 - the batch driver's event loop over specs and sub-domain jobs
    """Validate every spec, run the ones without a complete report, write the reports and
    ``summary.json`` into ``opts.out``; returns rows, exit code and reports."""
    from lyapverify.jobs.pool import make_pool
    from lyapverify.jobs.scheduler import run_tasks
    from lyapverify.version import __version__

    opts = opts or BatchOptions()
    t0 = time.perf_counter()
    if opts.timeout is not None and not opts.timeout > 0:
        raise UserError(f"--timeout: must be positive, got {opts.timeout}")
    if opts.workers is not None and opts.workers < 1:
        raise UserError(f"--workers: must be at least 1, got {opts.workers}")
    if not opts.slice_s > 0:
        raise UserError(f"--slice: must be positive, got {opts.slice_s}")
    if opts.device == "cuda":
        import torch

        if not torch.cuda.is_available() and not opts.ray:
            raise UserError("--device cuda: no CUDA device is available on this machine")
    if opts.ray:
        from lyapverify.jobs.pool import import_ray

        import_ray()  # a missing extra is bad input, before any work
    entries = validate_specs([Path(p) for p in paths], opts)
    out = Path(opts.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    for e in entries:
        e.done = complete_report(report_file(out, e), e.fingerprint)
    todo = [e for e in entries if e.done is None]
    reports: dict[str, dict[str, Any]] = {}
    rows_by_name: dict[str, dict[str, Any]] = {}
    for e in entries:
        if e.done is not None:
            reports[str(e.path)] = e.done
            rows_by_name[e.name] = summary_row(e, e.done, "resumed")
    sched: dict[str, Any] = {"tasks": 0, "retries": 0, "lost": 0}
    backend, size = ("ray" if opts.ray else "local"), 0
    if todo:
        pool = make_pool(opts.workers, opts.ray, opts.device)
        backend, size = pool.backend, pool.size
        jobs = {e.name: make_job(e, opts, len(todo), pool.size) for e in todo}
        bars = _Progress(opts.progress, len(entries), len(entries) - len(todo), jobs)

        def finish(job: Job) -> None:
            rep = dict(job.report)
            rep["batch"] = {
                "fingerprint": job.entry.fingerprint,
                "mode": job.mode,
                "backend": pool.backend,
                "workers": pool.size,
            }
            rep = jsonable(rep)
            write_json(rep, report_file(out, job.entry))
            reports[str(job.entry.path)] = rep
            rows_by_name[job.entry.name] = summary_row(job.entry, rep, job.mode)
            bars.spec_done(job)

        def handle(task, outcome):
            job = jobs[task.job]
            if job.done:
                return []
            new = job.handle(task, outcome)
            if job.done:
                finish(job)
            return new

        first = [t for j in jobs.values() for t in j.start()]
        for j in jobs.values():  # a job may be decided before any task (e.g. resumed)
            if j.done:
                finish(j)
        try:
            st = run_tasks(
                pool,
                first,
                handle,
                max_retries=opts.max_retries,
                skip=lambda t: jobs[t.job].done or jobs[t.job].skip(t),
                on_dispatch=opts.on_dispatch,
                on_tick=bars.tick,
            )
            sched = {"tasks": st.tasks, "retries": st.retries, "lost": st.lost}
        except KeyboardInterrupt:
            for j in jobs.values():
                if not j.done:
                    j.interrupted()
            raise
        finally:
            bars.close()
            pool.close()
        for j in jobs.values():
            if not j.done:  # cannot happen unless a job lost track of its tasks
                j.report = error_report(j.entry, "the job ended without a result (a bug)")
                finish(j)
    rows = [rows_by_name[e.name] for e in entries]
    statuses = [r["status"] for r in rows]
    worst = worst_status(statuses)
    code = status_exit_code(worst) if worst else 0
    total = time.perf_counter() - t0
    summary = jsonable(
        {
            "lyapverify_version": __version__,
            "backend": backend,
            "workers": size,
            "device": opts.device,
            "exit_code": code,
            "status": worst,
            "timing": {"total_s": total},
            "scheduler": sched,
            "specs": rows,
        }
    )
    write_json(summary, out / SUMMARY)
    return BatchResult(rows=rows, exit_code=code, total_s=total, summary=summary, reports=reports)


class _Progress:
    """tqdm bars on stderr: specs done, and proven volume of the sub-domain jobs."""

    def __init__(self, enabled: bool, total: int, done: int, jobs: dict[str, Job]):
        from tqdm import tqdm

        self.enabled = enabled
        self.jobs = jobs
        self.specs = tqdm(
            total=total, initial=done, desc="specs", unit="spec", disable=not enabled, leave=True
        )
        self.volume = None
        if enabled and any(j.mode == "subdomains" for j in jobs.values()):
            self.volume = tqdm(
                total=100.0,
                desc="proven volume",
                unit="%",
                disable=not enabled,
                leave=False,
                bar_format="{desc}: {percentage:5.1f}% |{bar}| [{elapsed}{postfix}]",
            )
        self._last = 0.0

    def spec_done(self, job: Job) -> None:
        self.specs.update(1)
        self.specs.set_postfix_str(f"{job.entry.name}: {job.report.get('status')}")

    def tick(self) -> None:
        if self.volume is None:
            return
        region = proven = 0.0
        for j in self.jobs.values():
            if j.mode == "subdomains":
                region += getattr(j, "region_volume", 0.0) or 0.0
                proven += getattr(j, "proven_volume", 0.0) or 0.0
        pct = 100.0 * proven / region if region > 0 else 0.0
        if pct > self._last:
            self.volume.update(pct - self._last)
            self._last = pct

    def close(self) -> None:
        self.specs.close()
        if self.volume is not None:
            self.volume.close()
