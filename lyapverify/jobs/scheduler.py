"""The task scheduler behind ``lyapverify batch``: :func:`run_tasks` hands tasks to idle
workers of a :class:`lyapverify.jobs.pool.Pool` and gives every outcome to a handler that
may add tasks. A task whose worker dies is re-queued (another worker takes it) up to
``max_retries`` times, so no finished task is lost and no unfinished one is dropped.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from lyapverify.jobs.pool import Pool
from lyapverify.jobs.task import Outcome, Task

MAX_RETRIES = 3  # times a task is re-queued after its worker died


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
