"""The sub-domain job of one verify spec (``lyapverify batch --split``,
:class:`SubdomainJob`): its branch-and-bound boxes travel as chunks of plain data, are
bounded in time slices by whichever worker is free (:mod:`lyapverify.jobs.worker`) and are
merged into one proof, checkpointed into ``--out`` so that a rerun resumes.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from lyapverify.files import atomic_torch_save
from lyapverify.jobs.job import Job, error_report
from lyapverify.jobs.plan import BatchOptions, SpecEntry

# --------------------------------------------------------------------------------------
# chunks: boxes as plain data
# --------------------------------------------------------------------------------------
# A chunk of boxes travels as plain numpy data: {"dtype": "float32" | "float64", "lo", "up":
# [B, n], "lb", "scale": [B, K]} (the fields of lyapverify.bab.Boxes, without the parent's
# intermediate bounds). lb holds the best lower bound of each row known on a superset of
# the box (sound to inherit: a child is a subset of its parent).


def chunk_volume(chunk: dict[str, Any]) -> float:
    import numpy as np

    lo, up = np.asarray(chunk["lo"], np.float64), np.asarray(chunk["up"], np.float64)
    return float(np.prod(up - lo, axis=1).sum()) if lo.shape[0] else 0.0


def chunk_len(chunk: dict[str, Any]) -> int:
    return int(chunk["lo"].shape[0])


def split_chunk(chunk: dict[str, Any], parts: int) -> list[dict[str, Any]]:
    """Cut a chunk into ``parts`` contiguous chunks of nearly equal size."""
    import numpy as np

    B = chunk_len(chunk)
    parts = max(1, min(int(parts), B))
    bounds = np.linspace(0, B, parts + 1).astype(int)
    keys = ("lo", "up", "lb", "scale")
    return [
        {"dtype": chunk["dtype"], **{k: chunk[k][a:b] for k in keys}}
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        if b > a
    ]


def state_frontier(state: Any) -> list[dict[str, Any]]:
    """The open boxes of a :class:`lyapverify.bab.BaBState` as chunks."""
    out = []
    for dt, q in state.queues.items():
        boxes = q.all()
        if boxes is None or len(boxes) == 0:
            continue
        s = boxes.state()
        out.append({"dtype": str(dt).replace("torch.", ""), **{k: v.numpy() for k, v in s.items()}})
    return out


def state_from_chunks(
    chunks: list[dict[str, Any]], n: int, K: int, work_dtype: Any, device: Any
) -> Any:
    """A :class:`lyapverify.bab.BaBState` whose queues hold ``chunks`` (no leaves yet)."""
    import torch

    from lyapverify.bab import BaBState, Boxes

    st = BaBState(n, K, work_dtype, device)
    for c in chunks:
        dt = getattr(torch, c["dtype"])
        if dt not in st.queues:  # a float64 chunk for a float64 search: same queue
            dt = work_dtype
        d = {k: torch.as_tensor(c[k]) for k in ("lo", "up", "lb", "scale")}
        st.queues[dt].push(Boxes.from_state(d, dt, device))
    st.region_volume = sum(chunk_volume(c) for c in chunks)
    return st


# --------------------------------------------------------------------------------------
# the job (driver side)
# --------------------------------------------------------------------------------------
class SubdomainJob(Job):
    """One verify spec whose branch-and-bound boxes are spread over the workers.

    Phases (tasks run by :func:`lyapverify.jobs.worker.execute_verify_task`): ``prepare``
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
        from lyapverify.jobs.task import Task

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
