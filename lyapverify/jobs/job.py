"""A job of ``lyapverify batch``: one spec's work (:class:`Job`); :class:`SpecJob` runs the
whole spec on one worker. The sub-domain job of a verify spec is
:class:`lyapverify.jobs.subdomains.SubdomainJob`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from lyapverify.jobs.plan import BatchOptions, SpecEntry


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
        from lyapverify.jobs.task import Task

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
