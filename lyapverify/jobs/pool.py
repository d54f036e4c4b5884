"""Worker pools behind ``lyapverify batch``.

Two backends with one interface (:class:`Pool`):

- :class:`LocalPool`: ``N`` persistent worker processes on this machine (``spawn`` start
  method, one torch thread each, SIGINT ignored so that the driver handles Ctrl-C). Each
  worker talks to the driver over its own pipe, so a worker that dies corrupts nothing that
  other workers share; the driver notices the death through the process sentinel.
- :class:`RayPool`: ``N`` Ray actors (the optional ``dist`` extra, imported lazily), on a
  cluster given by address, or ``"local"``: a Ray instance started on this machine.

A worker runs each task by :func:`lyapverify.jobs.worker.guarded`; the scheduler that hands
tasks to idle workers is :func:`lyapverify.jobs.scheduler.run_tasks`.
"""

from __future__ import annotations

import itertools
import os
import signal
import time
from dataclasses import dataclass
from typing import Any

from lyapverify.errors import UserError
from lyapverify.jobs.task import Outcome, Task
from lyapverify.jobs.worker import guarded


def _threads_env(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)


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
        out = guarded(task, cache)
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
        return guarded(task, self.cache)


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
