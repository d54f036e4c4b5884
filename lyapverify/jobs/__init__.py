"""``lyapverify batch``: many jobs at once, on local worker processes or a Ray cluster.

One job per module (imports go one way, top to bottom):

- :mod:`~lyapverify.jobs.task`: :class:`Task` and :class:`Outcome`, the plain data that
  travels between the driver and the workers.
- :mod:`~lyapverify.jobs.subdomains`: boxes as chunks of plain data, and the sub-domain
  job of one verify spec (:class:`SubdomainJob`) with its checkpoint.
- :mod:`~lyapverify.jobs.worker`: what a task does in a worker (:func:`execute`): a whole
  spec, or a phase of a sub-domain job.
- :mod:`~lyapverify.jobs.pool`: worker pools (:class:`LocalPool`, :class:`RayPool`).
- :mod:`~lyapverify.jobs.scheduler`: :func:`run_tasks`, the scheduler over a pool.
- :mod:`~lyapverify.jobs.plan`: :class:`BatchOptions`, the validated specs and their
  report files; :mod:`~lyapverify.jobs.job`: a spec's job (:class:`Job`, :class:`SpecJob`).
- :mod:`~lyapverify.jobs.batch`: the ``batch`` command line, :func:`run_batch` and the
  summary.
"""

from __future__ import annotations

from lyapverify.jobs.batch import (
    SEVERITY,
    SUMMARY,
    BatchResult,
    add_arguments,
    cmd_batch,
    make_job,
    run_batch,
    status_exit_code,
    summary_row,
    worst_status,
)
from lyapverify.jobs.job import Job, SpecJob, error_report
from lyapverify.jobs.plan import (
    BatchOptions,
    SpecEntry,
    complete_report,
    fingerprint,
    report_file,
    validate_specs,
)
from lyapverify.jobs.pool import Event, LocalPool, Pool, RayPool, import_ray, make_pool
from lyapverify.jobs.scheduler import MAX_RETRIES, SchedulerStats, run_tasks
from lyapverify.jobs.subdomains import (
    SubdomainJob,
    chunk_len,
    chunk_volume,
    split_chunk,
    state_from_chunks,
    state_frontier,
)
from lyapverify.jobs.task import Outcome, Task
from lyapverify.jobs.worker import bab_on_boxes, execute, execute_verify_task, guarded

__all__ = [
    "MAX_RETRIES",
    "SEVERITY",
    "SUMMARY",
    "BatchOptions",
    "BatchResult",
    "Event",
    "Job",
    "LocalPool",
    "Outcome",
    "Pool",
    "RayPool",
    "SchedulerStats",
    "SpecEntry",
    "SpecJob",
    "SubdomainJob",
    "Task",
    "add_arguments",
    "bab_on_boxes",
    "chunk_len",
    "chunk_volume",
    "cmd_batch",
    "complete_report",
    "error_report",
    "execute",
    "execute_verify_task",
    "fingerprint",
    "guarded",
    "import_ray",
    "make_job",
    "make_pool",
    "report_file",
    "run_batch",
    "run_tasks",
    "split_chunk",
    "state_frontier",
    "state_from_chunks",
    "status_exit_code",
    "summary_row",
    "validate_specs",
    "worst_status",
]
