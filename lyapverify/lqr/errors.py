"""The lqr task's failures: a numerical solver failed (status unknown), or the run's
deadline passed."""

from __future__ import annotations

import time
from collections.abc import Sequence


class LQRSolverError(RuntimeError):
    """A numerical solver (cvxpy backend or the Riccati solver) failed; status unknown.

    ``failures``: one ``"SOLVER: reason"`` line per SDP solver that was tried.
    """

    def __init__(self, message: str, failures: Sequence[str] = ()):
        super().__init__(message)
        self.failures = list(failures)


class LQRTimeout(RuntimeError):
    """The run's deadline passed."""


def check_deadline(deadline: float | None) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise LQRTimeout("timeout")
