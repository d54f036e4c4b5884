"""The sigma search of Remark 4.5: minimise a bound over the weights
``{sigma >= 0, sum sigma = M}`` (a grid for M <= 3, else candidates and a pattern search)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from lyapverify.lqr.errors import check_deadline


def simplex_grid(M: int, points: int) -> list[list[float]]:
    """Weights on ``{sigma >= 0, sum sigma = M}`` with ``points`` values per axis (M <= 3)."""
    g = points - 1
    if M == 1:
        return [[1.0]]
    if M == 2:
        return [[M * i / g, M * (g - i) / g] for i in range(g + 1)]
    if M == 3:
        return [
            [M * i / g, M * j / g, M * (g - i - j) / g]
            for i in range(g + 1)
            for j in range(g + 1 - i)
        ]
    raise ValueError("simplex_grid is for M <= 3")


def search_sigma(
    objective: Callable[[list[float]], float],
    M: int,
    *,
    grid: int,
    samples: int,
    refine: int,
    rng: np.random.Generator,
    progress: bool = False,
    desc: str = "sigma search",
    deadline: float | None = None,
) -> tuple[list[float], float, int]:
    """Minimise ``objective(sigma)`` over ``{sigma >= 0, sum = M}`` (Remark 4.5).

    Candidates: a grid for ``M <= 3``; otherwise ``(M, 0, ..., 0)``, ``(1, ..., 1)``, the
    two-step profiles ``(M - t) e_1 + t e_k`` and ``samples`` Dirichlet draws (half of them
    sparse). Then up to ``refine`` evaluations of a pattern search: move ``step`` of weight
    from one step to another, over all ordered pairs in random order, halving ``step``
    after a sweep without improvement. Returns ``(sigma, value, evaluations)``.
    """
    from tqdm import tqdm

    if M == 1:
        return [1.0], objective([1.0]), 1
    if M <= 3:
        cands = simplex_grid(M, grid)
        step = M / (grid - 1) / 2
    else:
        cands = [[float(M)] + [0.0] * (M - 1), [1.0] * M]
        for k in range(1, M):
            for t in (0.25, 0.5, 1.0):
                c = [float(M) - t] + [0.0] * (M - 1)
                c[k] = t
                cands.append(c)
        half = samples // 2
        cands += (rng.dirichlet(np.ones(M), size=samples - half) * M).tolist()
        cands += (rng.dirichlet(np.full(M, 0.3), size=half) * M).tolist()
        step = 0.25
    best_s, best_v = None, math.inf
    evals = 0
    bar = tqdm(total=len(cands) + refine, desc=desc, disable=not progress, leave=False)
    try:
        for s in cands:
            check_deadline(deadline)
            v = objective(list(s))
            evals += 1
            bar.update()
            if v < best_v:
                best_s, best_v = list(s), v
        budget = refine
        pairs = [(i, j) for i in range(M) for j in range(M) if i != j]
        while budget > 0 and step > 1e-4:
            improved = False
            for idx in rng.permutation(len(pairs)):
                i, j = pairs[idx]
                delta = min(step, best_s[j])
                if delta <= 1e-12:
                    continue
                if budget <= 0:
                    break
                check_deadline(deadline)
                s = list(best_s)
                s[i] += delta
                s[j] -= delta
                v = objective(s)
                evals += 1
                budget -= 1
                bar.update()
                if v < best_v - 1e-12:
                    best_s, best_v, improved = s, v, True
            if not improved:
                step /= 2
    finally:
        bar.close()
    return best_s, best_v, evals
