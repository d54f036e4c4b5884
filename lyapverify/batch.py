"""``lyapverify batch SPEC... [--workers N] [--ray ADDRESS] [--out DIR]``: many jobs at once.

- Every spec is validated (and a verify spec's models are loaded and checked) before any
  work starts; the first bad one is one line naming it, exit code 2.
- Whole specs are spread over the workers (:mod:`lyapverify.distributed`: local processes
  by default, Ray actors with ``--ray``). A verify spec can also be spread by its
  branch-and-bound sub-domains (``--split``, :class:`SubdomainJob`): a shared queue of boxes,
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
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lyapverify.errors import UserError
from lyapverify.files import atomic_torch_save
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
# options and the command line
# --------------------------------------------------------------------------------------
@dataclass
class BatchOptions:
    workers: int | None = None  # default: CPU count (local) / cluster CPUs (Ray)
    ray: str | None = None  # Ray address, "local", or None for local processes
    out: Path = Path("lyapverify_out/batch")
    device: str = "cpu"
    timeout: float | None = None  # per spec; overrides each spec's timeout
    seed: int | None = None
    split: str = "auto"  # sub-domain distribution of verify specs: auto | always | never
    slice_s: float = 20.0  # seconds of branch-and-bound per sub-domain task
    progress: bool = True
    max_retries: int = 3
    # test hooks: called after a task is handed to a worker / on every scheduler tick
    on_dispatch: Callable[..., None] | None = None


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
# the plan: validated specs, their report files, what is already done
# --------------------------------------------------------------------------------------
@dataclass
class SpecEntry:
    path: Path  # as given
    resolved: Path
    task: str
    name: str  # report stem in --out
    fingerprint: str
    tree_fingerprint: str = ""  # the same without the time limit: what a checkpoint must match
    spec: Any = None  # the validated spec model
    rho: float | None = None  # verify: the spec's fixed level (None: auto)
    done: dict[str, Any] | None = None  # complete report found in --out (resume)


def _file_digest(path: Path, h: Any) -> None:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def fingerprint(
    path: Path, dump: dict[str, Any], opts: BatchOptions, *, with_timeout: bool = True
) -> str:
    """sha256 of the spec file, every file it names, and the options that change results
    (``with_timeout=False``: all but the time limit, which changes no proven box)."""
    h = hashlib.sha256()
    _file_digest(path, h)
    files: list[str] = []

    def walk(v: Any) -> None:
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str) and len(v) < 4096 and ("/" in v or os.sep in v):
            p = Path(v)
            if p.is_absolute() and p.is_file():
                files.append(v)

    walk(dump)
    for f in sorted(set(files)):
        h.update(f.encode())
        _file_digest(Path(f), h)
    timeout = opts.timeout if with_timeout else None
    h.update(json.dumps([opts.device, timeout, opts.seed], default=str).encode())
    return h.hexdigest()


def validate_specs(paths: Sequence[Path], opts: BatchOptions) -> list[SpecEntry]:
    """Load and check every spec (a verify spec's problem is built: model files are read
    and checked against the system). The first bad one raises a one-line UserError that
    names it. Nothing is run."""
    from lyapverify.spec import load_spec

    if not paths:
        raise UserError("batch: no spec given")
    entries: list[SpecEntry] = []
    seen: set[Path] = set()
    for path in paths:
        loaded = load_spec(path)  # SpecError names the file
        resolved = Path(path).resolve()
        if resolved in seen:
            continue  # the same file twice: run it once
        seen.add(resolved)
        rho = None
        if loaded.task == "verify":
            rho = _check_verify_spec(loaded.model, str(path))
        entries.append(
            SpecEntry(
                path=Path(path),
                resolved=resolved,
                task=loaded.task,
                name="",
                fingerprint=fingerprint(resolved, loaded.dump(), opts),
                tree_fingerprint=fingerprint(resolved, loaded.dump(), opts, with_timeout=False),
                spec=loaded.model,
                rho=rho,
            )
        )
    _name_reports(entries)
    return entries


def _check_verify_spec(spec: Any, where: str) -> float | None:
    from lyapverify.problem import problem_from_spec

    try:
        problem_from_spec(spec)
    except UserError as err:
        msg = str(err)
        raise UserError(msg if where in msg else f"{where}: {msg}") from None
    return spec.rho_value


def _name_reports(entries: list[SpecEntry]) -> None:
    """``<stem>``, or ``<stem>-<hash of the path>`` where two specs share a stem."""
    stems: dict[str, int] = {}
    for e in entries:
        stems[e.resolved.stem] = stems.get(e.resolved.stem, 0) + 1
    for e in entries:
        stem = e.resolved.stem
        if stems[stem] > 1:
            stem += "-" + hashlib.sha256(str(e.resolved).encode()).hexdigest()[:8]
        e.name = stem


def report_file(out: Path, entry: SpecEntry) -> Path:
    return Path(out) / f"{entry.name}.json"


def complete_report(path: Path, fp: str) -> dict[str, Any] | None:
    """The report at ``path`` if it is complete and belongs to this fingerprint."""
    try:
        rep = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rep, dict) or rep.get("status") in (None, "error"):
        return None
    if not isinstance(rep.get("timing"), dict) or "total_s" not in rep["timing"]:
        return None
    if (rep.get("batch") or {}).get("fingerprint") != fp:
        return None
    return rep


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


def error_report(entry: SpecEntry, message: str, tb: str = "") -> dict[str, Any]:
    from lyapverify.version import __version__

    rep = {
        "task": entry.task,
        "status": "error",
        "error": message,
        "timing": {"total_s": None},
        "lyapverify_version": __version__,
        "spec": str(entry.resolved),
    }
    if tb:
        rep["traceback"] = tb
    return rep


# --------------------------------------------------------------------------------------
# jobs
# --------------------------------------------------------------------------------------
class Job:
    """One spec's work in the batch. ``start()`` gives its first tasks; ``handle()`` gets
    each outcome and returns follow-up tasks; when ``report`` is set the job is over."""

    mode = "whole"

    def __init__(self, entry: SpecEntry, opts: BatchOptions):
        self.entry = entry
        self.opts = opts
        self.report: dict[str, Any] | None = None
        self.t0 = time.perf_counter()

    @property
    def done(self) -> bool:
        return self.report is not None

    def start(self) -> list:
        raise NotImplementedError

    def handle(self, task: Any, outcome: Any) -> list:
        raise NotImplementedError

    def interrupted(self) -> None:
        """The batch stops before this job finished (Ctrl-C): save what can be resumed."""

    def skip(self, task: Any) -> bool:
        """True for a queued task that need not run any more."""
        return False


class SpecJob(Job):
    """A whole spec on one worker (:func:`lyapverify.run.run_spec`)."""

    def start(self) -> list:
        from lyapverify.distributed import Task

        o = self.opts
        art = Path(o.out) / f"{self.entry.name}_artifacts"
        return [
            Task(
                "spec",
                self.entry.name,
                {
                    "spec": str(self.entry.resolved),
                    "device": o.device,
                    "seed": o.seed,
                    "timeout": o.timeout,
                    "artifacts": str(art),
                },
            )
        ]

    def handle(self, task: Any, outcome: Any) -> list:
        if outcome.status == "ok":
            self.report = outcome.value
        else:
            self.report = error_report(self.entry, outcome.message, outcome.traceback)
        return []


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
    from lyapverify.distributed import make_pool, run_tasks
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
        from lyapverify.distributed import import_ray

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


class SubdomainJob(Job):
    """One verify spec whose branch-and-bound boxes are spread over the workers.

    Phases (tasks run by :func:`lyapverify.distributed.execute_verify_task`): ``prepare``
    (PGD, the root boxes), then ``boxes`` tasks (a chunk of boxes, at most ``--slice``
    seconds of branch-and-bound each; the open boxes that come back become new tasks), then
    ``finish`` (float64 re-check of a counterexample, Monte Carlo volume).

    The merged proof: the root boxes cover X minus the origin box; every task returns the
    volume it proved and its open boxes, and ``proven + open`` must equal what it was
    given. The spec is verified when no box is open and no task was lost; falsified as soon
    as any task returns a float64-confirmed counterexample (re-checked once more in
    ``finish``); otherwise unknown, with the undecided volume. Boxes of a task whose
    worker died are retried by another worker; a task lost ``max_retries`` times leaves its
    boxes undecided. The open boxes and merged counts are checkpointed into
    ``--out/<stem>.subdomains.pt``, so a rerun resumes.
    """

    mode = "subdomains"
    CHECKPOINT_S = 30.0
    VOLUME_RTOL = 1e-9

    def __init__(self, entry: SpecEntry, opts: BatchOptions):
        super().__init__(entry, opts)
        spec = entry.spec
        self.rho = float(entry.rho)
        self.seed = int(spec.seed if opts.seed is None else opts.seed)
        self.timeout = float(opts.timeout if opts.timeout is not None else spec.verifier.timeout)
        self.chunk_boxes = int(spec.verifier.batch_size)
        self.max_frontier = int(spec.verifier.max_frontier)
        self.region_volume = 0.0
        self.proven_volume = 0.0
        self.leaves = 0
        self.outstanding: dict[int, list[dict[str, Any]]] = {}  # task key -> its boxes
        self.undecided: list[dict[str, Any]] = []  # boxes no task will look at again
        self.stats: dict[str, float] = {}
        self.counterexample: dict[str, Any] | None = None
        self.decided: str | None = None  # falsified | error, once known
        self.reason = ""
        self.prep: dict[str, Any] = {}
        self.n_tasks = 0
        self.lost_tasks = 0
        self.elapsed_before = 0.0  # seconds of search before a resume
        self.verify_t0 = time.perf_counter()
        self._last_ckpt = time.perf_counter()
        self._finishing = False
        self.workers = 1

    @staticmethod
    def supports(entry: SpecEntry) -> bool:
        """A fixed rho (``rho: auto`` needs a level search: run as a whole spec)."""
        return entry.task == "verify" and entry.rho is not None

    # -- tasks -----------------------------------------------------------------------
    def _payload(self, **kw: Any) -> dict[str, Any]:
        return {
            "spec": str(self.entry.resolved),
            "fingerprint": self.entry.fingerprint,
            "device": self.opts.device,
            "seed": self.opts.seed,
            "rho": self.rho,
            **kw,
        }

    def _task(self, kind: str, **kw: Any):
        from lyapverify.distributed import Task

        return Task(kind, self.entry.name, self._payload(**kw))

    @property
    def ckpt_path(self) -> Path:
        return Path(self.opts.out) / f"{self.entry.name}.subdomains.pt"

    def start(self) -> list:
        resumed = self._load_checkpoint()
        if resumed is not None:
            self.verify_t0 = time.perf_counter()
            return self._or_finish(self._box_tasks(resumed))
        art = Path(self.opts.out) / f"{self.entry.name}_artifacts"
        art.mkdir(parents=True, exist_ok=True)
        return [self._task("verify-prepare", onnx_path=str(art / "condition.onnx"))]

    def _or_finish(self, new: list) -> list:
        """``new``, or the finish task when no box task is left anywhere."""
        if not new and not self.outstanding and not self._finishing and self.report is None:
            return [self._finish_task()]
        return new

    def remaining_s(self) -> float:
        spent = self.prep.get("seconds", 0.0) + self.elapsed_before
        return self.timeout - spent - (time.perf_counter() - self.verify_t0)

    def _box_tasks(self, chunks: list[dict[str, Any]]) -> list:
        from lyapverify.distributed import chunk_len, split_chunk

        if self.decided is not None:
            self.undecided.extend(chunks)
            return []
        left = self.remaining_s()
        if left <= 0:
            self.undecided.extend(chunks)
            if not self.reason:
                self.reason = "timeout"
            return []
        total = sum(chunk_len(c) for c in chunks)
        open_now = total + sum(chunk_len(c) for cs in self.outstanding.values() for c in cs)
        if open_now > self.max_frontier:
            self.undecided.extend(chunks)
            self.reason = f"more than {self.max_frontier} open boxes"
            return []
        # enough tasks to keep every worker busy, none much larger than a bound batch
        parts = max(
            math.ceil(total / max(self.chunk_boxes, 1)), self.workers - len(self.outstanding)
        )
        tasks = []
        pieces = [
            p
            for c in chunks
            for p in split_chunk(c, max(1, round(parts * chunk_len(c) / max(total, 1))))
        ]
        for piece in pieces:
            t = self._task("verify-boxes", chunks=[piece], seconds=min(self.opts.slice_s, left))
            self.outstanding[t.key] = [piece]
            tasks.append(t)
        self.n_tasks += len(tasks)
        return tasks

    def skip(self, task: Any) -> bool:
        return task.kind == "verify-boxes" and self.decided is not None

    # -- outcomes ----------------------------------------------------------------------
    def handle(self, task: Any, outcome: Any) -> list:
        if task.kind == "verify-prepare":
            return self._on_prepare(outcome)
        if task.kind == "verify-boxes":
            new = self._on_boxes(task, outcome)
            self._maybe_checkpoint()
            return self._or_finish(new)
        if task.kind == "verify-finish":
            self._on_finish(outcome)
        return []

    def _fail(self, outcome: Any) -> None:
        self.decided = "error"
        self.reason = outcome.message or outcome.status
        self.report = error_report(self.entry, self.reason, outcome.traceback)

    def _on_prepare(self, outcome: Any) -> list:
        if outcome.status != "ok":
            self._fail(outcome)
            return []
        v = outcome.value
        self.prep = {k: val for k, val in v.items() if k != "frontier"}
        self.region_volume = float(v["region_volume"])
        self.verify_t0 = time.perf_counter()  # the time limit is for the search
        if v["counterexample"] is not None:
            self.decided = "falsified"
            self.counterexample = v["counterexample"]
            self.undecided.extend(v["frontier"])
            return [self._finish_task()]
        return self._or_finish(self._box_tasks(v["frontier"]))

    def _on_boxes(self, task: Any, outcome: Any) -> list:
        from lyapverify.distributed import chunk_volume

        given = self.outstanding.pop(task.key, task.payload["chunks"])
        if outcome.status == "cancelled":
            self.undecided.extend(given)
            return []
        if outcome.status == "lost":
            self.lost_tasks += 1
            self.undecided.extend(given)
            self.reason = self.reason or outcome.message
            return []
        if outcome.status != "ok":
            self._fail(outcome)
            return []
        r = outcome.value
        vin = sum(chunk_volume(c) for c in given)
        vopen = sum(chunk_volume(c) for c in r["frontier"])
        if abs(r["proven_volume"] + vopen - vin) > self.VOLUME_RTOL * max(vin, 1e-300) + 1e-300:
            self.decided = "error"
            self.reason = (
                f"a sub-domain task returned proven {r['proven_volume']:.17g} + open "
                f"{vopen:.17g} != given {vin:.17g} (a bug)"
            )
            self.report = error_report(self.entry, self.reason)
            return []
        self.proven_volume += float(r["proven_volume"])
        self.leaves += int(r["leaves"])
        for k, val in r["stats"].items():
            if isinstance(val, (int, float)) and k != "max_frontier":
                self.stats[k] = self.stats.get(k, 0) + val
        self.stats["max_frontier"] = max(
            self.stats.get("max_frontier", 0), r["stats"].get("max_frontier", 0)
        )
        if r["counterexample"] is not None and self.decided is None:
            self.decided = "falsified"
            self.counterexample = r["counterexample"]
            self.undecided.extend(r["frontier"])
            return []
        if r["status"] == "unknown" and r["reason"] and r["reason"] != "timeout":
            self.reason = r["reason"]
        return self._box_tasks(r["frontier"]) if r["frontier"] else []

    def _merged(self) -> dict[str, Any]:
        """The merged search: status before the finish task's re-checks, counts, times."""
        from lyapverify.distributed import chunk_len, chunk_volume

        n_open = sum(chunk_len(c) for c in self.undecided)
        undecided = sum(chunk_volume(c) for c in self.undecided)
        complete = self.proven_volume >= self.region_volume * (1 - 1e-9)
        if self.decided == "falsified":
            status = "falsified"
        elif n_open == 0 and self.lost_tasks == 0 and complete:
            status = "verified"
        else:
            status = "unknown"
            self.reason = self.reason or "timeout"
        st = self.stats
        bab = {
            "domains": int(st.get("domains", 0)),
            "iterations": int(st.get("iterations", 0)),
            "proven_volume": self.proven_volume,
            "undecided_volume": undecided if status != "falsified" or self.n_tasks else None,
            "region_volume": self.region_volume,
            "leaves": self.leaves,
            "open_boxes": n_open,
            "reason": self.reason
            if status == "unknown"
            else ("PGD counterexample" if status == "falsified" and not self.n_tasks else ""),
        }
        for k in (
            "crown_domains",
            "fp64_domains",
            "max_frontier",
            "attacks",
            "bound_s",
            "attack_s",
        ):
            bab[k] = st.get(k)
        bab["distributed"] = {
            "tasks": self.n_tasks,
            "lost_tasks": self.lost_tasks,
            "slice_s": self.opts.slice_s,
            "workers": self.workers,
        }
        bab_s = self.elapsed_before + time.perf_counter() - self.verify_t0
        timing = {
            "export_s": self.prep.get("export_s", 0.0),
            "pgd_s": self.prep.get("pgd_s", 0.0),
            "bab_s": bab_s if self.n_tasks else 0.0,
            "verify_s": self.prep.get("seconds", 0.0) + bab_s,
        }
        return {
            "status": status,
            "counterexample": self.counterexample if status == "falsified" else None,
            "bab": bab,
            "timing": timing,
            "falsifier": self.prep.get("falsifier"),
        }

    def _finish_task(self):
        self._finishing = True
        art = Path(self.opts.out) / f"{self.entry.name}_artifacts"
        return self._task(
            "verify-finish",
            merged=self._merged(),
            artifacts=str(art),
            onnx_path=str(art / "condition.onnx"),
        )

    def _on_finish(self, outcome: Any) -> None:
        from lyapverify.report import build_report

        if outcome.status != "ok":
            self._fail(outcome)
            return
        body = outcome.value["report"]
        self.table = outcome.value["table"]
        self.report = build_report(
            "verify",
            body,
            self.entry.spec.model_dump(mode="json"),
            time.perf_counter() - self.t0,
        )
        timed_out = self.report.get("status") == "unknown" and self.reason == "timeout"
        if timed_out and self.undecided:  # a rerun with a larger --timeout goes on from here
            self.save_checkpoint()
        else:
            self._remove_checkpoint()

    # -- checkpoints -------------------------------------------------------------------
    def _maybe_checkpoint(self) -> None:
        if time.perf_counter() - self._last_ckpt >= self.CHECKPOINT_S and self.decided is None:
            self.save_checkpoint()

    def save_checkpoint(self) -> None:
        open_chunks = [c for cs in self.outstanding.values() for c in cs] + self.undecided
        state = {
            "fingerprint": self.entry.fingerprint,
            "tree_fingerprint": self.entry.tree_fingerprint,
            "rho": self.rho,
            "region_volume": self.region_volume,
            "proven_volume": self.proven_volume,
            "leaves": self.leaves,
            "stats": self.stats,
            "prep": {k: v for k, v in self.prep.items() if k != "frontier"},
            "elapsed_s": self.elapsed_before + time.perf_counter() - self.verify_t0,
            "frontier": open_chunks,
        }
        atomic_torch_save(self.ckpt_path, state)
        self._last_ckpt = time.perf_counter()

    def _load_checkpoint(self) -> list[dict[str, Any]] | None:
        import torch

        if not self.ckpt_path.is_file():
            return None
        try:
            st = torch.load(self.ckpt_path, weights_only=False)
        except Exception:
            return None
        same_tree = st.get("tree_fingerprint") == self.entry.tree_fingerprint
        if not (same_tree or st.get("fingerprint") == self.entry.fingerprint):
            return None  # (a checkpoint of before tree_fingerprint matches the full one)
        if st.get("rho") != self.rho:
            return None
        if not st.get("prep"):
            return None
        self.region_volume = float(st["region_volume"])
        self.proven_volume = float(st["proven_volume"])
        self.leaves = int(st["leaves"])
        self.stats = dict(st["stats"])
        self.prep = dict(st["prep"])
        self.elapsed_before = float(st["elapsed_s"])
        return list(st["frontier"])

    def _remove_checkpoint(self) -> None:
        try:
            self.ckpt_path.unlink()
        except FileNotFoundError:
            pass

    def interrupted(self) -> None:
        if self.decided is None and self.prep:
            self.save_checkpoint()
