"""Partition-based check of eq:verifier_condition (the training-time branch-and-bound).

:func:`certify_partition` bounds every box of a :class:`~lyapverify.synthesis.boxes.Partition`
with CROWN under the *verification* condition (its alpha and tolerance), runs PGD inside the
boxes it cannot prove (``attack_boxes``; candidates are re-simulated in float64 with
``recheck_by_simulation``), splits them, and repeats. The answer is

- ``verified``: every box is proven, so the condition holds on X minus the origin box;
- ``falsified``: a float64-confirmed counterexample (returned);
- ``unknown``: the box or time budget ran out first.

The partition it leaves behind warm-starts the next check. :func:`choose_split_dims` is
shared with training.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from lyapverify.attack import attack_boxes, recheck_by_simulation
from lyapverify.synthesis import losses
from lyapverify.synthesis.boxes import Partition, widest_dims


@torch.no_grad()
def choose_split_dims(
    bg: Any,
    cond: Any,
    lyapunov: Any,
    lo: torch.Tensor,
    up: torch.Tensor,
    widths: torch.Tensor,
    rule: str = "best",
    method: str = "crown",
    c0: float = 1.0,
    scale_min: float = 1e-3,
) -> torch.Tensor:
    """Split dimension per box ``lo, up: [K, n]`` -> ``[K]``.

    ``widest``: largest side relative to ``widths`` (X's sides). ``best``: bound both halves
    for every dimension with ``bg`` (the bounded ``cond``) and keep the dimension whose
    halves have the smallest summed :func:`~lyapverify.synthesis.losses.box_loss` (ties go
    to the widest).
    """
    wide = widest_dims(lo, up, widths)
    if rule == "widest" or lo.shape[0] == 0:
        return wide
    K, n = lo.shape
    mid = 0.5 * (lo + up)
    los, ups = [], []
    for j in range(n):
        ua, lb_ = up.clone(), lo.clone()
        ua[:, j] = mid[:, j]
        lb_[:, j] = mid[:, j]
        los += [lo, lb_]
        ups += [ua, up]
    L, U = torch.cat(los), torch.cat(ups)
    rho = float(cond.rho)
    res = bg.bound(L, U, method=method, need_upper=False)
    s = lyapunov(0.5 * (L + U)).reshape(-1)
    scale = s.clamp(min=scale_min * rho, max=rho) if math.isfinite(rho) else s.clamp(min=1e-6)
    score = losses.box_loss(
        res.lb, scale, rho if math.isfinite(rho) else 1.0, c0, cond.margin_slice
    )
    score = torch.nan_to_num(score, nan=math.inf).reshape(n, 2, K).sum(dim=1)  # [n, K]
    best = score.argmin(dim=0)
    tie = score.min(dim=0).values >= score.gather(0, wide[None]).reshape(-1)
    return torch.where(tie, wide, best)


@dataclass
class CertifyResult:
    status: str  # verified | falsified | unknown
    rho: float
    boxes: int
    rounds: int
    seconds: float
    counterexample: dict[str, Any] | None = None
    hard_points: torch.Tensor | None = None  # PGD points of unproven boxes (for D)
    partition: Partition | None = None
    reason: str = ""
    stats: dict[str, Any] = field(default_factory=dict)


@torch.no_grad()
def certify_partition(
    problem: Any,
    bg: Any,
    cond: Any,
    partition: Partition,
    rho: float,
    *,
    method: str = "crown",
    batch: int = 4096,
    max_boxes: int = 400_000,
    time_limit: float = 600.0,
    pgd_steps: int = 10,
    rule: str = "best",
    seed: int = 0,
    progress: bool = False,
) -> CertifyResult:
    """Prove eq:verifier_condition at level ``rho`` on the boxes of ``partition`` (copied).

    ``problem``: the :class:`~lyapverify.problem.VerificationProblem` (verification alpha,
    tolerance, origin box) whose float64 re-simulation confirms counterexamples; ``cond``:
    its unrolled condition and ``bg`` a :class:`~lyapverify.bounds.BoundedGraph` of it (the
    level is set here). Every box must lie in X outside the origin box.
    """
    from tqdm import tqdm

    t0 = time.monotonic()
    cond.set_rho(float(rho))
    P = Partition.from_state_dict(partition.state_dict())
    P.proven[:] = False
    tol = float(problem.tolerance)
    widths = problem.upper.to(P.lows) - problem.lower.to(P.lows)
    hard: list[torch.Tensor] = []
    rounds = 0
    bar = tqdm(desc=f"certify rho={rho:.4g}", disable=not progress, leave=False, unit="box")
    try:
        while True:
            todo = torch.nonzero(~P.proven).reshape(-1)
            if todo.numel() == 0:
                return _result("verified", rho, P, rounds, t0, hard)
            if time.monotonic() - t0 > time_limit:
                return _result("unknown", rho, P, rounds, t0, hard, reason="time limit")
            rounds += 1
            proven = torch.zeros(todo.numel(), dtype=torch.bool, device=todo.device)
            for a in range(0, todo.numel(), batch):
                sl = todo[a : a + batch]
                lb = bg.bound(P.lows[sl], P.ups[sl], method=method, need_upper=False).lb
                proven[a : a + batch] = losses.proven_by_bounds(lb, cond.margin_slice, tol)
                bar.update(int(sl.numel()))
            P.proven[todo] = proven
            rem = todo[~proven]
            bar.set_postfix(boxes=len(P), open=int(rem.numel()))
            if rem.numel() == 0:
                continue
            if len(P) + rem.numel() > max_boxes:
                return _result("unknown", rho, P, rounds, t0, hard, reason="box limit")
            # PGD inside the open boxes: a confirmed violation ends the search
            bx, bv = attack_boxes(
                cond, P.lows[rem], P.ups[rem], steps=pgd_steps, tol=tol, seed=seed + rounds
            )
            cand = bx[bv > 0]
            if cand.shape[0] > 0:
                rc = recheck_by_simulation(problem, cand, rho=rho)
                ce = rc.first()
                if ce is not None:
                    hard.append(cand[rc.confirmed.to(cand.device)])
                    return _result("falsified", rho, P, rounds, t0, hard, counterexample=ce)
            order = torch.argsort(bv, descending=True)[:4096]
            hard.append(bx[order])
            dims = choose_split_dims(
                bg, cond, problem.lyapunov, P.lows[rem], P.ups[rem], widths, rule, method
            )
            P.split(rem, dims)
    finally:
        bar.close()


def _result(status, rho, P, rounds, t0, hard, reason="", counterexample=None) -> CertifyResult:
    pts = torch.cat(hard)[-16384:] if hard else None
    return CertifyResult(
        status=status,
        rho=float(rho),
        boxes=len(P),
        rounds=rounds,
        seconds=time.monotonic() - t0,
        counterexample=counterexample,
        hard_points=pts,
        partition=P,
        reason=reason,
    )
