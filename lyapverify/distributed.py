"""Worker pools and the task scheduler behind ``lyapverify batch``.

Two backends with one interface (:class:`Pool`):

- :class:`LocalPool`: ``N`` persistent worker processes on this machine (``spawn`` start
  method, one torch thread each, SIGINT ignored so that the driver handles Ctrl-C). Each
  worker talks to the driver over its own pipe, so a worker that dies corrupts nothing that
  other workers share; the driver notices the death through the process sentinel.
- :class:`RayPool`: ``N`` Ray actors (the optional ``dist`` extra, imported lazily), on a
  cluster given by address, or ``"local"``: a Ray instance started on this machine.

:func:`run_tasks` hands tasks to idle workers and gives every outcome to a handler that
may add tasks. A task whose worker dies is re-queued (another worker takes it) up to
``max_retries`` times, so no finished task is lost and no unfinished one is dropped.

What a task *does* is :func:`execute` (in the worker): ``kind`` ``"spec"`` runs a whole
job spec (:func:`lyapverify.run.run_spec`); the ``"verify-*"`` kinds are the phases of one
verify spec whose branch-and-bound sub-domains are spread over the workers
(:mod:`lyapverify.batch`).
"""

from __future__ import annotations

import itertools
import os
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from lyapverify.errors import UserError

MAX_RETRIES = 3  # times a task is re-queued after its worker died


# --------------------------------------------------------------------------------------
# tasks and outcomes
# --------------------------------------------------------------------------------------
@dataclass
class Task:
    """One unit of work: ``kind`` selects the handler in :func:`execute`; ``payload`` is
    plain data (numbers, strings, numpy arrays) so that it pickles cheaply everywhere."""

    kind: str
    job: str  # which job (spec) it belongs to
    payload: dict[str, Any]
    key: int = field(default_factory=lambda: next(_task_ids))
    attempts: int = 0  # how many workers died on it so far


_task_ids = itertools.count()


@dataclass
class Outcome:
    """What came back: ``status`` ok | user_error | error | lost (worker died too often)."""

    status: str
    value: Any = None
    message: str = ""
    traceback: str = ""


def _threads_env(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)


def _guarded(task: Task, cache: dict) -> tuple:
    """Run :func:`execute` and turn every exception into a message (workers never raise)."""
    try:
        return ("ok", execute(task, cache), "", "")
    except UserError as err:
        return ("user_error", None, str(err), "")
    except BaseException as err:  # a bug: report it with its traceback, keep the worker
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        msg = f"{type(err).__name__}: {first}" if first else type(err).__name__
        return ("error", None, msg, traceback.format_exc())


def execute(task: Task, cache: dict) -> Any:
    """Do one task in a worker (``cache`` persists across the worker's tasks)."""
    if task.kind == "spec":
        return _execute_spec(task.payload)
    return execute_verify_task(task.kind, task.payload, cache)


def _execute_spec(p: dict[str, Any]) -> dict[str, Any]:
    from pathlib import Path

    from lyapverify.run import run_spec
    from lyapverify.tasks import RunContext

    ctx = RunContext(
        spec_path=Path(p["spec"]),
        device=p.get("device", "cpu"),
        seed=p.get("seed"),
        timeout=p.get("timeout"),
        json_out=None,
        out_dir=Path(p["artifacts"]) if p.get("artifacts") else None,
        resume=False,
        progress=False,
    )
    ctx.resume = _has_verify_checkpoint(ctx)
    report, _ = run_spec(ctx.spec_path, ctx)
    return report


def _has_verify_checkpoint(ctx: Any) -> bool:
    """A verify spec resumes from the checkpoint its earlier run (an interrupted batch, or
    a worker that died) left for this very spec; any other task starts afresh."""
    if ctx.out_dir is None:
        return False
    from lyapverify.spec import load_spec

    loaded = load_spec(ctx.spec_path)
    if loaded.task != "verify":
        return False
    from lyapverify.verifier import checkpoint_path, spec_hash

    return checkpoint_path(ctx, spec_hash(loaded.model)).is_file()


# --------------------------------------------------------------------------------------
# pools
# --------------------------------------------------------------------------------------
@dataclass
class Event:
    """A pool's report: ``kind`` done (``outcome`` set) or lost (the worker died)."""

    kind: str
    worker: int
    task: Task
    outcome: Outcome | None = None


class Pool:
    """Interface of the backends: workers by id, one task each at a time."""

    backend = "pool"
    size = 0

    def idle(self) -> list[int]:
        raise NotImplementedError

    def submit(self, worker: int, task: Task) -> None:
        raise NotImplementedError

    def poll(self, timeout: float) -> list[Event]:
        raise NotImplementedError

    def kill(self, worker: int) -> None:
        """Kill a worker abruptly (fault-injection tests; the pool replaces it)."""
        raise NotImplementedError

    def busy(self) -> dict[int, Task]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _local_worker_main(conn, threads: int) -> None:
    """Entry point of a local worker process: receive tasks, send outcomes, until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C
    _threads_env(threads)
    import torch

    torch.set_num_threads(threads)
    cache: dict = {}
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        out = _guarded(task, cache)
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            return


class _main_without_missing_file:
    """``spawn`` re-imports the parent's ``__main__`` from its file; a main read from stdin
    (``python - <<EOF``) has ``__file__ == '<stdin>'``, which would kill every worker at
    start-up. Hide such a ``__file__`` while a worker starts (as for an interactive main)."""

    def __enter__(self):
        import sys

        self.main = sys.modules.get("__main__")
        self.file = getattr(self.main, "__file__", None)
        self.hidden = self.file is not None and not os.path.isfile(self.file)
        if self.hidden:
            del self.main.__file__
        return self

    def __exit__(self, *exc):
        if self.hidden:
            self.main.__file__ = self.file


@dataclass
class _Proc:
    proc: Any
    conn: Any
    task: Task | None = None


class LocalPool(Pool):
    """``workers`` spawned processes on this machine (see the module docstring)."""

    backend = "local"

    def __init__(self, workers: int, threads: int = 1):
        import multiprocessing as mp

        if workers < 1:
            raise UserError(f"--workers: must be at least 1, got {workers}")
        self._mp = mp.get_context("spawn")
        self.threads = int(threads)
        self.size = int(workers)
        self._procs: dict[int, _Proc] = {}
        self._ids = itertools.count()
        self.deaths = 0
        for _ in range(self.size):
            self._spawn()

    def _spawn(self) -> int:
        parent, child = self._mp.Pipe(duplex=True)
        proc = self._mp.Process(
            target=_local_worker_main,
            args=(child, self.threads),
            daemon=True,
            name="lyapverify-worker",
        )
        with _main_without_missing_file():
            proc.start()
        child.close()
        wid = next(self._ids)
        self._procs[wid] = _Proc(proc, parent)
        return wid

    def pids(self) -> dict[int, int]:
        return {w: p.proc.pid for w, p in self._procs.items()}

    def idle(self) -> list[int]:
        return [w for w, p in self._procs.items() if p.task is None]

    def busy(self) -> dict[int, Task]:
        return {w: p.task for w, p in self._procs.items() if p.task is not None}

    def submit(self, worker: int, task: Task) -> None:
        p = self._procs[worker]
        assert p.task is None, "worker is busy"
        p.task = task
        try:
            p.conn.send(task)
        except (BrokenPipeError, OSError):
            pass  # the death shows up at the next poll

    def kill(self, worker: int) -> None:
        p = self._procs.get(worker)
        if p is not None and p.proc.is_alive():
            os.kill(p.proc.pid, signal.SIGKILL)

    def poll(self, timeout: float) -> list[Event]:
        from multiprocessing.connection import wait

        busy = {w: p for w, p in self._procs.items() if p.task is not None}
        if not busy:
            time.sleep(min(timeout, 0.05))
            return []
        objs = [p.conn for p in busy.values()] + [p.proc.sentinel for p in busy.values()]
        ready = set(wait(objs, timeout))
        events = []
        for w, p in busy.items():
            if p.conn in ready:
                try:
                    status, value, msg, tb = p.conn.recv()
                except Exception:  # EOF or a torn message: the worker died
                    events.append(self._lost(w))
                    continue
                task, p.task = p.task, None
                events.append(Event("done", w, task, Outcome(status, value, msg, tb)))
            elif p.proc.sentinel in ready:
                events.append(self._lost(w))
        return events

    def _lost(self, worker: int) -> Event:
        p = self._procs.pop(worker)
        task = p.task
        try:
            p.conn.close()
        except OSError:
            pass
        p.proc.join(timeout=1.0)
        self.deaths += 1
        self._spawn()
        return Event("lost", worker, task)

    def close(self) -> None:
        for p in self._procs.values():
            try:
                p.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        deadline = time.monotonic() + 5.0
        for p in self._procs.values():
            p.proc.join(timeout=max(deadline - time.monotonic(), 0.0))
            if p.proc.is_alive():
                p.proc.terminate()
                p.proc.join(timeout=2.0)
            try:
                p.conn.close()
            except OSError:
                pass
        self._procs.clear()


def import_ray():
    """``ray``, or a one-line UserError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(
            "--ray: Ray is not installed; install the optional extra: pip install 'lyapverify[dist]'"
        ) from None
    return ray


class _RayWorker:
    """A Ray actor: the same task loop as a local worker (its cache lives in the actor)."""

    def __init__(self, threads: int = 1):
        _threads_env(threads)
        import torch

        torch.set_num_threads(threads)
        self.cache: dict = {}

    def pid(self) -> int:
        return os.getpid()

    def run(self, task: Task) -> tuple:
        return _guarded(task, self.cache)


class RayPool(Pool):
    """``workers`` Ray actors. ``address``: ``"local"`` starts Ray on this machine
    (``num_cpus=workers``) unless Ray is already initialised in this process; anything
    else is passed to ``ray.init(address=...)`` (``auto``, ``ray://host:port``, ...)."""

    backend = "ray"

    def __init__(
        self, address: str, workers: int | None = None, device: str = "cpu", threads: int = 1
    ):
        ray = import_ray()
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            try:
                import logging

                quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
                if address == "local":
                    ray.init(
                        num_cpus=int(workers or os.cpu_count() or 1),
                        include_dashboard=False,
                        **quiet,
                    )
                else:
                    ray.init(address=address, **quiet)
            except (ConnectionError, ValueError, RuntimeError) as err:
                first = str(err).strip().splitlines()[0] if str(err).strip() else ""
                raise UserError(f"--ray {address}: cannot connect to Ray: {first}") from None
            self._owns = True
        res = ray.cluster_resources()
        cpus = int(res.get("CPU", 1))
        self.size = int(workers or max(cpus, 1))
        if self.size < 1:
            raise UserError(f"--workers: must be at least 1, got {workers}")
        opts: dict[str, Any] = {"num_cpus": 1, "max_restarts": 0}
        if device == "cuda":
            gpus = float(res.get("GPU", 0))
            if gpus <= 0:
                raise UserError("--device cuda: the Ray cluster has no GPU")
            opts["num_gpus"] = min(1.0, gpus / self.size)
        self._actor_cls = ray.remote(**opts)(_RayWorker)
        self.threads = int(threads)
        self._actors: dict[int, Any] = {}
        self._tasks: dict[int, Task] = {}
        self._refs: dict[Any, int] = {}
        self._ids = itertools.count()
        self.deaths = 0
        for _ in range(self.size):
            self._spawn()

    def _spawn(self) -> int:
        wid = next(self._ids)
        self._actors[wid] = self._actor_cls.remote(self.threads)
        return wid

    def idle(self) -> list[int]:
        return [w for w in self._actors if w not in self._tasks]

    def busy(self) -> dict[int, Task]:
        return dict(self._tasks)

    def submit(self, worker: int, task: Task) -> None:
        assert worker not in self._tasks, "worker is busy"
        self._tasks[worker] = task
        self._refs[self._actors[worker].run.remote(task)] = worker

    def kill(self, worker: int) -> None:
        a = self._actors.get(worker)
        if a is not None:
            self._ray.kill(a, no_restart=True)

    def poll(self, timeout: float) -> list[Event]:
        if not self._refs:
            time.sleep(min(timeout, 0.05))
            return []
        ready, _ = self._ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        if ready:  # collect whatever else is ready too, without waiting
            more, _ = self._ray.wait(list(self._refs), num_returns=len(self._refs), timeout=0)
            ready = list(dict.fromkeys(list(ready) + list(more)))
        events = []
        for ref in ready:
            w = self._refs.pop(ref)
            task = self._tasks.pop(w)
            try:
                status, value, msg, tb = self._ray.get(ref)
            except Exception:  # the actor or its node died: replace it, re-queue the task
                self._actors.pop(w, None)
                self.deaths += 1
                self._spawn()
                events.append(Event("lost", w, task))
                continue
            events.append(Event("done", w, task, Outcome(status, value, msg, tb)))
        return events

    def close(self) -> None:
        for a in self._actors.values():
            try:
                self._ray.kill(a, no_restart=True)
            except Exception:
                pass
        self._actors.clear()
        if self._owns:
            self._ray.shutdown()


def make_pool(
    workers: int | None, ray_address: str | None, device: str = "cpu", threads: int = 1
) -> Pool:
    """A :class:`RayPool` when ``ray_address`` is given, else a :class:`LocalPool`."""
    if ray_address:
        return RayPool(ray_address, workers, device=device, threads=threads)
    return LocalPool(int(workers or os.cpu_count() or 1), threads=threads)


# --------------------------------------------------------------------------------------
# scheduling
# --------------------------------------------------------------------------------------
@dataclass
class SchedulerStats:
    tasks: int = 0
    retries: int = 0
    lost: int = 0
    unstarted: list[Task] = field(default_factory=list)


def run_tasks(
    pool: Pool,
    tasks: Iterable[Task],
    handle: Callable[[Task, Outcome], Iterable[Task] | None],
    *,
    max_retries: int = MAX_RETRIES,
    should_stop: Callable[[], bool] = lambda: False,
    skip: Callable[[Task], bool] = lambda t: False,
    on_dispatch: Callable[[Pool, int, Task], None] | None = None,
    on_tick: Callable[[], None] | None = None,
    poll_s: float = 0.25,
) -> SchedulerStats:
    """Run ``tasks`` (and every task ``handle`` returns) on ``pool`` until none is left.

    ``handle(task, outcome)`` is called in the driver, once per task, in completion order.
    A task whose worker died goes back to the front of the queue; after ``max_retries``
    deaths it is handed to ``handle`` as ``Outcome("lost")``. When ``should_stop()`` turns
    true no new task is started; tasks in flight are waited for and handled, and the queued
    ones are returned in ``stats.unstarted``. A queued task for which ``skip(task)`` is true
    (its job is already decided) is not started but handed to ``handle`` as
    ``Outcome("cancelled")``.
    """
    queue: deque[Task] = deque(tasks)
    stats = SchedulerStats()
    while True:
        stop = should_stop()
        if not stop:
            for w in pool.idle():
                if not queue:
                    break
                t = queue.popleft()
                while t is not None and skip(t):
                    queue.extend(handle(t, Outcome("cancelled")) or [])
                    t = queue.popleft() if queue else None
                if t is None:
                    break
                pool.submit(w, t)
                stats.tasks += 1
                if on_dispatch is not None:
                    on_dispatch(pool, w, t)
        if not pool.busy() and (stop or not queue):
            break
        for ev in pool.poll(poll_s):
            if ev.kind == "lost":
                ev.task.attempts += 1
                stats.lost += 1
                if ev.task.attempts <= max_retries:
                    stats.retries += 1
                    queue.appendleft(ev.task)
                    continue
                ev.outcome = Outcome(
                    "lost", message=f"a worker died {ev.task.attempts} times on this task"
                )
            new = handle(ev.task, ev.outcome)
            if new:
                queue.extend(new)
        if on_tick is not None:
            on_tick()
    stats.unstarted = list(queue)
    return stats


# --------------------------------------------------------------------------------------
# sub-domain branch-and-bound (worker side)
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


def bab_on_boxes(bab: Any, rho: float, chunks: list[dict[str, Any]], seconds: float) -> dict:
    """Run ``bab`` (a :class:`lyapverify.bab.BranchAndBound`) on these boxes only, for at
    most ``seconds``; the adapter the sub-domain distribution needs.

    Returns ``{status, proven_volume, leaves, input_volume, frontier, counterexample,
    stats, reason}``: ``status`` verified (every box proven), falsified (a float64-confirmed
    counterexample in one of them) or unknown (time is up: ``frontier`` holds the open boxes).
    The proven leaves stay here; only their volume and count go back.
    """
    g = bab.graph
    st = state_from_chunks(chunks, g.n, g.K, bab.work_dtype, g.device)
    vin = st.region_volume
    res, st = bab.run(float(rho), st, deadline=time.perf_counter() + float(seconds), progress=False)
    frontier = state_frontier(st)
    return {
        "status": res.status,
        "proven_volume": float(st.proven_volume()),
        "leaves": int(st.leaf_count()),
        "input_volume": float(vin),
        "frontier": frontier,
        "counterexample": res.counterexample,
        "stats": dict(res.stats),
        "reason": res.reason,
    }


def _verify_setup(p: dict[str, Any], cache: dict) -> dict[str, Any]:
    """The spec's problem, exported graph and BaB engine, built once per worker and level,
    exactly as :func:`lyapverify.verifier.verify` builds them for a fixed rho."""
    key = ("verify", p["spec"], p["fingerprint"], p["device"], float(p["rho"]))
    if key in cache:
        return cache[key]
    for k in [k for k in cache if k[0] == "verify"]:  # keep one problem per worker
        del cache[k]
    import torch

    from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    spec = load_spec(p["spec"]).model
    seed = int(spec.seed if p.get("seed") is None else p["seed"])
    problem = problem_from_spec(spec)
    dev = torch.device(p["device"])
    domain = (spec.domain.lower, spec.domain.upper) if spec.domain is not None else None
    cfg = BaBConfig.from_spec(spec.verifier, seed=seed)
    graph = ConditionGraph(
        problem, float(p["rho"]), device=dev, path=p.get("onnx_path"), seed=seed, domain=domain
    )
    entry = {
        "spec": spec,
        "seed": seed,
        "device": dev,
        "problem": problem,
        "pdev": problem.to(device=dev) if dev.type != "cpu" else problem,
        "config": cfg,
        "graph": graph,
        "bab": BranchAndBound(graph, cfg),
    }
    cache[key] = entry
    return entry


def execute_verify_task(kind: str, p: dict[str, Any], cache: dict) -> dict[str, Any]:
    """The phases of a verify spec spread by sub-domains (driver: ``batch.SubdomainJob``).

    - ``verify-prepare``: PGD before the search (as :mod:`lyapverify.verifier` does); the
      root boxes (X minus the origin box, rounded outward, presplit) as chunks.
    - ``verify-boxes``: :func:`bab_on_boxes` on the chunks for ``seconds``.
    - ``verify-finish``: the merged verdict's report (:class:`lyapverify.finalize.VerifyResult`):
      the sampled float64 re-check of a proof, the Monte Carlo volume, the plot.
    """
    t0 = time.perf_counter()
    ctx = _verify_setup(p, cache)
    rho = float(p["rho"])
    if kind == "verify-prepare":
        return _prepare(ctx, rho, t0)
    if kind == "verify-boxes":
        out = bab_on_boxes(ctx["bab"], rho, p["chunks"], float(p["seconds"]))
        out["seconds"] = time.perf_counter() - t0
        return out
    if kind == "verify-finish":
        return _finish(ctx, rho, p)
    raise ValueError(f"unknown task kind {kind!r}")


def _prepare(ctx: dict[str, Any], rho: float, t0: float) -> dict[str, Any]:
    from lyapverify.attack import falsify_before_search
    from lyapverify.bab import BaBState

    spec, problem, graph = ctx["spec"], ctx["problem"], ctx["graph"]
    v = spec.verifier
    t1 = time.perf_counter()
    pgd_kw = {"n_starts": int(v.pgd_starts), "steps": int(v.pgd_steps)}
    cex, falsifier = falsify_before_search(problem, ctx["pdev"], rho, ctx["seed"], pgd_kw)
    pgd_s = time.perf_counter() - t1
    st = BaBState.initial(graph, ctx["config"])
    return {
        "counterexample": cex,
        "falsifier": falsifier,
        "pgd_s": pgd_s,
        "frontier": state_frontier(st),
        "region_volume": float(st.region_volume),
        "export_s": t1 - t0,
        "seconds": time.perf_counter() - t0,
    }


def _finish(ctx: dict[str, Any], rho: float, p: dict[str, Any]) -> dict[str, Any]:
    """The report of the merged search (``p["merged"]``: status, counts, counterexample), by
    the one end-of-proof path of :mod:`lyapverify.finalize` (a worker's counterexample is
    re-checked in float64 here first)."""
    from pathlib import Path

    from lyapverify.finalize import finish_proof, format_result, result

    spec, problem, graph, cfg = ctx["spec"], ctx["problem"], ctx["graph"], ctx["config"]
    m = p["merged"]
    timing = dict(m["timing"])
    notes = list(problem.notes)
    end = finish_proof(
        problem,
        ctx["pdev"],
        m["status"],
        rho,
        m["counterexample"],
        sample_check=int(spec.verifier.sample_check),
        roa_spec=spec.roa,
        seed=ctx["seed"],
        device=ctx["device"],
        art=Path(p["artifacts"]) if p.get("artifacts") else None,
        onnx_path=p.get("onnx_path"),
        timing=timing,
        notes=notes,
        recheck_counterexample=True,
    )
    bab = dict(m["bab"])
    bab.update({"method": cfg.method, "batch_size": cfg.batch_size})
    res = result(
        problem,
        graph,
        cfg,
        end,
        rho=rho,
        bab=bab,
        timing=timing,
        falsifier=m.get("falsifier") or {},
        notes=notes,
        onnx_path=p.get("onnx_path"),
    )
    return {"report": res.report(), "table": format_result(res)}
