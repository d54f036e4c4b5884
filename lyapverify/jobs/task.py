"""The unit of work of ``lyapverify batch``: a :class:`Task` goes to a worker, an
:class:`Outcome` comes back. Both are plain data, so that they pickle cheaply everywhere
(local worker processes, Ray actors)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Task:
    """One unit of work: ``kind`` selects the handler in
    :func:`lyapverify.jobs.worker.execute`; ``payload`` is plain data (numbers, strings,
    numpy arrays) so that it pickles cheaply everywhere."""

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
