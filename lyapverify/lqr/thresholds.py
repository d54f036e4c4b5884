r"""Section 2 of :mod:`lyapverify.lqr`: thresholds on gamma by scan + bisection, with
non-monotonicity reported, and gamma*.

2. gamma* (the exact threshold)
-------------------------------
``gamma*`` is the infimum of the interval of gamma's, ending at gamma = 1, on which
``rho(F_gamma) < 1``. It is found by a scan of ``gamma_grid + 1`` points of [0, 1] and a
bisection of the last stable/unstable bracket. gamma -> rho(F_gamma) need not be
monotone: the scan reports every stable interval it sees (``gamma_star_monotone: false``
when there is more than one, or an unstable grid point above a stable one) instead of
assuming it away. Scalar example 3.2: F_gamma = 2/(1 + p), p = gamma P_gamma, p = 1 at
gamma = 1/3, so gamma* = 1/3.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lyapverify.lqr.errors import check_deadline
from lyapverify.lqr.riccati import ClosedLoop, LQRSystemData, closed_loop


@dataclass
class Threshold:
    """Where a gamma-property holds on [0, 1].

    ``value``: infimum of the interval ending at gamma = 1 on which it holds (None when it
    fails at gamma = 1); ``intervals``: every interval [lo, hi] seen on the scan grid,
    ends refined by bisection; ``monotone``: the grid saw a single interval ending at 1.
    """

    value: float | None
    monotone: bool
    intervals: list[tuple[float, float]]
    holds_at_one: bool

    def as_dict(self, prefix: str) -> dict[str, Any]:
        return {
            f"{prefix}monotone": self.monotone,
            f"{prefix}intervals": [list(iv) for iv in self.intervals],
        }


def _bisect(
    passes: Callable[[float], bool], lo: float, hi: float, tol: float
) -> tuple[float, float]:
    """``passes(lo)`` false, ``passes(hi)`` true -> a bracket of width <= tol."""
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if passes(mid):
            hi = mid
        else:
            lo = mid
    return lo, hi


def scan_threshold(
    passes: Callable[[float], bool],
    grid: np.ndarray,
    tol: float,
    known: Sequence[bool] | None = None,
) -> Threshold:
    """Scan ``grid`` (increasing, ending at 1) and refine each boundary by bisection.

    ``known[k]`` may give ``passes(grid[k])`` already. The reported side of a bracket is
    always a point where ``passes`` holds (``hi`` of a lower end, ``lo`` of an upper end).
    """
    ok = [bool(v) for v in known] if known is not None else [passes(float(g)) for g in grid]
    intervals: list[tuple[float, float]] = []
    k = 0
    N = len(grid)
    while k < N:
        if not ok[k]:
            k += 1
            continue
        start = k
        while k + 1 < N and ok[k + 1]:
            k += 1
        lo = (
            float(grid[start])
            if start == 0
            else _bisect(passes, grid[start - 1], grid[start], tol)[1]
        )
        if k == N - 1:
            hi = float(grid[k])
        else:  # passes at grid[k], fails at grid[k+1]: bisect the falling edge
            a, b = float(grid[k]), float(grid[k + 1])
            while b - a > tol:
                mid = 0.5 * (a + b)
                if passes(mid):
                    a = mid
                else:
                    b = mid
            hi = a
        intervals.append((float(lo), float(hi)))
        k += 1
    holds_at_one = bool(ok[-1])
    value = intervals[-1][0] if holds_at_one and intervals else None
    monotone = holds_at_one and len(intervals) == 1
    return Threshold(value, monotone, intervals, holds_at_one)


def gamma_grid(points: int) -> np.ndarray:
    """``points + 1`` equally spaced gammas on [0, 1]."""
    return np.linspace(0.0, 1.0, int(points) + 1)


class ClosedLoopGrid:
    """Closed loops on a fixed gamma grid, computed once per run (``grid [N+1]``)."""

    def __init__(self, sys: LQRSystemData, grid: np.ndarray, deadline: float | None = None):
        self.sys = sys
        self.grid = grid
        self.loops: list[ClosedLoop] = []
        for g in grid:
            check_deadline(deadline)
            self.loops.append(closed_loop(sys, float(g)))

    def at(self, gamma: float) -> ClosedLoop:
        k = int(np.searchsorted(self.grid, gamma))
        if k < len(self.grid) and self.grid[k] == gamma:
            return self.loops[k]
        return closed_loop(self.sys, gamma)


def gamma_star(sys: LQRSystemData, cache: ClosedLoopGrid, tol: float) -> Threshold:
    """Exact stability threshold of ``F_gamma`` (eq:linear_lqr_closed_loop), see section 2."""

    def stable(g: float) -> bool:
        return cache.at(g).rho < 1.0

    return scan_threshold(stable, cache.grid, tol, known=[cl.rho < 1.0 for cl in cache.loops])
