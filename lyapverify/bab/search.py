"""The search: :class:`BranchAndBound` decides eq:verifier_condition at a level rho.

Each iteration pops a batch of boxes (from the working precision's queue; from the float64
queue once a batch of it has gathered or nothing else is left), bounds it
(:mod:`lyapverify.bab.passes`), decides every box by the float rule
(:mod:`lyapverify.bab.float_rule`), sends float32 leaves proven with too small a margin to
float64, tries the open boxes' centres and PGD (:mod:`lyapverify.bab.falsify`) and splits the
open boxes (:mod:`lyapverify.bab.branching`).

Mapping a region (``on_counterexample="continue"``)
-------------------------------------------------
By default the first confirmed counterexample ends the search (``falsified``). With
``on_counterexample="continue"`` the search goes on: confirmed counterexamples are recorded
(up to ``max_counterexamples``), the boxes holding them keep being split, and an open box whose
every side is at most ``min_width`` times X's width in that dimension is set aside (as
*falsified* when its centre or a PGD point in it is a confirmed counterexample, else as
undecided). The result then splits X minus the origin box into proven, falsified and undecided
volume: a map of where the condition provably holds, for conditions that are false somewhere.
``min_width`` also bounds the depth in the default mode.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from tqdm import tqdm

from lyapverify.bab.boxes import Boxes
from lyapverify.bab.branching import split_boxes, split_depth, split_scores
from lyapverify.bab.config import BaBConfig
from lyapverify.bab.falsify import InSearchFalsifier
from lyapverify.bab.float_rule import decrease_gap, margins
from lyapverify.bab.graph import ConditionGraph
from lyapverify.bab.passes import BoundingPasses, quadratic_lines
from lyapverify.bab.state import BaBState


@dataclass
class BaBResult:
    """Outcome of one :meth:`BranchAndBound.run` at level ``rho``.

    ``status``: verified | falsified | unknown; ``counterexample``: the float64-confirmed
    point (``{"x", "reason", "V", "F", "violation", ...}``) when falsified; volumes in the
    units of X (``proven + falsified + undecided = region`` up to rounding; set-aside boxes
    count as falsified or undecided); ``stats``: counters.
    """

    status: str
    rho: float
    counterexample: dict[str, Any] | None
    proven_volume: float
    undecided_volume: float
    region_volume: float
    stats: dict[str, Any]
    reason: str = ""
    falsified_volume: float = 0.0  # set-aside boxes holding a confirmed counterexample
    counterexamples: list[dict[str, Any]] = field(default_factory=list)  # continue mode


@dataclass
class _StepOut:
    leaves: dict[torch.dtype, list[Boxes]] = field(default_factory=dict)
    open: dict[torch.dtype, list[tuple[Boxes, torch.Tensor, torch.Tensor, torch.Tensor]]] = field(
        default_factory=dict
    )  # (boxes, scores, badness, holds a confirmed counterexample)
    fresh: dict[torch.dtype, list[Boxes]] = field(default_factory=dict)  # pushed unsplit
    counterexample: dict[str, Any] | None = None
    found: list[dict[str, Any]] = field(default_factory=list)  # continue mode


class BranchAndBound(BoundingPasses, InSearchFalsifier):
    """Input-split BaB over a :class:`ConditionGraph` (see :mod:`lyapverify.bab`).

    ``problem`` supplies the float64 re-simulation of candidates and the PGD attack module.
    """

    def __init__(self, graph: ConditionGraph, config: BaBConfig | None = None):
        self.graph = graph
        self.problem = graph.problem
        self.config = config or BaBConfig()
        self.work_dtype = getattr(torch, self.config.dtype)
        self.tol = float(self.problem.tolerance)
        self.widths = (graph.upper64 - graph.lower64).to(graph.device)
        self.domain_scale = float(torch.maximum(graph.lower64.abs(), graph.upper64.abs()).max())
        self._attack_cond: dict[float, Any] = {}
        self._attack_problem = None
        self.quad = None
        if self.config.quadratic in ("auto", "bounds") and self.config.method != "ibp":
            self.quad = graph.quadratic(self.config.method)
        # (problems other than eq:verifier_condition's, e.g. the RL condition, have no
        # exact-V bounds and may have no single controller)
        ctrl = getattr(self.problem, "controller", None)
        self.lines = quadratic_lines(self.config.quadratic_lines, ctrl)

    # -- one level ----------------------------------------------------------------------
    def run(
        self,
        rho: float,
        state: BaBState | None = None,
        *,
        deadline: float | None = None,
        progress: bool = True,
        checkpoint: Callable[[BaBState], None] | None = None,
        on_iteration: Callable[[BaBState], None] | None = None,
        desc: str | None = None,
    ) -> tuple[BaBResult, BaBState]:
        """Decide eq:verifier_condition at level ``rho`` (``math.inf``: decrease side only).

        ``state``: continue a previous search (its leaves are re-checked at ``rho``).
        ``deadline``: ``time.perf_counter()`` value after which the status is ``unknown``.
        ``checkpoint(state)`` is called every ``checkpoint_interval`` seconds between
        iterations (and on KeyboardInterrupt, before re-raising); ``on_iteration(state)``
        after every iteration (tests use it to interrupt).
        """
        cfg = self.config
        g = self.graph
        if state is None:
            state = BaBState.initial(g, cfg)
        offset = g.rho_graph - float(rho)
        state.reactivate(float(rho), g.rho_graph, self.tol, cfg)
        t_last_ckpt = time.perf_counter()
        wait_ckpt = float(cfg.checkpoint_interval)
        region = state.region_volume
        bar = tqdm(
            total=100.0,
            disable=not progress,
            desc=desc or f"BaB rho={rho:.6g}",
            unit="%",
            bar_format="{desc}: {percentage:5.1f}% proven |{bar}| [{elapsed}{postfix}]",
            leave=False,
        )
        last_pct = 0.0
        status, cex, reason = "verified", None, ""
        try:
            while state.open_count() > 0:
                if deadline is not None and time.perf_counter() > deadline:
                    status, reason = "unknown", "timeout"
                    break
                if state.open_count() > cfg.max_frontier:
                    status, reason = "unknown", f"more than {cfg.max_frontier} open boxes"
                    break
                dtype = self._next_dtype(state)
                batch = state.queues[dtype].pop(cfg.batch_size)
                try:
                    out = self._step(state, batch, dtype, float(rho), offset)
                except BaseException:
                    state.queues[dtype].push(batch)  # nothing of this iteration is lost
                    raise
                if out.counterexample is not None:
                    state.queues[dtype].push(batch)
                    status, cex = "falsified", out.counterexample
                    reason = out.counterexample.get("reason", "")
                    break
                for c in out.found:
                    state.add_counterexample(c, cfg.max_counterexamples)
                self._commit(state, out, offset)
                state.stats["iterations"] += 1
                state.stats["max_frontier"] = max(state.stats["max_frontier"], state.open_count())
                pct = 100.0 * state.proven_volume() / region if region > 0 else 100.0
                bar.update(max(pct - last_pct, 0.0))
                last_pct = max(pct, last_pct)
                bar.set_postfix_str(
                    f"open {state.open_count()}, domains {state.stats['domains']}", refresh=False
                )
                if on_iteration is not None:
                    on_iteration(state)
                now = time.perf_counter()
                if checkpoint is not None and now - t_last_ckpt >= wait_ckpt:
                    checkpoint(state)
                    t_last_ckpt = time.perf_counter()
                    if cfg.checkpoint_interval > 0:
                        wait_ckpt = max(cfg.checkpoint_interval, 20.0 * (t_last_ckpt - now))
        except KeyboardInterrupt:
            if checkpoint is not None:
                # a large tree takes a while to write: say so, so that Ctrl-C is not pressed again
                print(
                    f"\ninterrupted: writing the checkpoint ({state.open_count()} open boxes, "
                    f"{state.leaf_count()} proven leaves) ...",
                    file=sys.stderr,
                    flush=True,
                )
                checkpoint(state)
            raise
        finally:
            bar.close()
        if status != "falsified" and state.counterexamples:
            status, cex = "falsified", state.counterexamples[0]
            reason = cex.get("reason", "")
        if status == "verified" and (state.open_count() > 0 or state.set_aside):
            status = "unknown"
            reason = reason or "boxes at the minimum width are undecided"
        res = BaBResult(
            status=status,
            rho=float(rho),
            counterexample=cex,
            proven_volume=state.proven_volume(),
            undecided_volume=state.undecided_volume(),
            region_volume=region,
            stats=dict(state.stats),
            reason=reason,
            falsified_volume=state.falsified_volume(),
            counterexamples=list(state.counterexamples) or ([cex] if cex is not None else []),
        )
        return res, state

    def _next_dtype(self, state: BaBState) -> torch.dtype:
        """The work precision while its queue has boxes; float64 boxes (near-margin leaves
        re-bounded from scratch, and their subtrees) once a batch of them has gathered, or
        when nothing else is left (few large calls instead of many small ones)."""
        q64 = state.queues.get(torch.float64)
        qw = state.queues[self.work_dtype]
        if self.work_dtype == torch.float64 or q64 is None:
            return self.work_dtype
        if len(qw) == 0 or len(q64) >= self.config.fp64_batch:
            return torch.float64 if len(q64) > 0 else self.work_dtype
        return self.work_dtype

    def _step(self, state: BaBState, batch: Boxes, dtype: torch.dtype, rho: float, offset: float):  # noqa: C901 - one search iteration: bound, float rule, split, attack in one loop body
        cfg = self.config
        self._bound_s = 0.0
        out = _StepOut(
            leaves={d: [] for d in state.queues},
            open={d: [] for d in state.queues},
            fresh={d: [] for d in state.queues},
        )
        B = len(batch)
        state.stats["domains"] += B
        if dtype == torch.float64 and self.work_dtype != torch.float64:
            state.stats["fp64_domains"] += B
        # IBP (intersected with the parent's intermediate bounds); float64 boxes sit near a
        # margin, where IBP does not decide, so they go straight to CROWN (whose lb >= IBP's)
        if dtype == torch.float64 and self.work_dtype != torch.float64 and cfg.method != "ibp":
            ub = torch.full_like(batch.lb, math.inf)
            proven = torch.zeros(B, dtype=torch.bool, device=batch.lo.device)
            near = proven.clone()
        else:
            r = self._bound(dtype, batch, "ibp", False)
            ub = r.ub
            self._combine(batch, r.lb, r.ub, r.magnitude)
            proven, near, _ = self._decide(batch, dtype, offset)
        open_boxes, open_ub, lA = batch, ub, None
        if cfg.method != "ibp":
            todo = ~proven
            if bool(todo.any()):
                idx = todo.nonzero().reshape(-1)
                sub = batch.select(idx)
                r2 = self._bound(dtype, sub, cfg.method, True)
                state.stats["crown_domains"] += len(sub)
                sub_ub = torch.minimum(ub[idx], r2.ub)
                self._combine(sub, r2.lb, sub_ub, r2.magnitude)
                sub.inter = r2.intermediate if cfg.parent_bounds else None
                p2, n2, _ = self._decide(sub, dtype, offset)
                if self.quad is not None and bool((~p2).any()):
                    self._quadratic_pass(
                        state, sub, (~p2).nonzero().reshape(-1), dtype, rho, offset, r2
                    )
                    p2, n2, _ = self._decide(sub, dtype, offset)
                if cfg.alpha_gap > 0 and cfg.method == "crown":
                    gap = decrease_gap(sub.lb, sub.scale, self.tol)
                    pick = ~p2 & ~n2 & (gap >= -float(cfg.alpha_gap))
                    if bool(pick.any()):
                        self._alpha_pass(state, sub, pick.nonzero().reshape(-1), sub_ub, dtype)
                        p2, n2, _ = self._decide(sub, dtype, offset)
                done = batch.select(proven.nonzero().reshape(-1))
                if len(done) > 0:
                    out.leaves[dtype].append(done)
                near_b = sub.select(n2.nonzero().reshape(-1))
                keep = ~p2 & ~n2
                if bool(p2.any()):
                    out.leaves[dtype].append(sub.select(p2.nonzero().reshape(-1)))
                kidx = keep.nonzero().reshape(-1)
                open_boxes = sub.select(kidx)
                open_ub = sub_ub[kidx]
                lA = r2.lA[kidx] if r2.lA is not None else None
            else:
                out.leaves[dtype].append(batch)
                near_b = batch.select(torch.zeros(0, dtype=torch.long, device=batch.lo.device))
                open_boxes = near_b
                open_ub = ub[:0]
        else:
            out.leaves[dtype].append(batch.select(proven.nonzero().reshape(-1)))
            near_b = batch.select(near.nonzero().reshape(-1))
            keep = ~proven & ~near
            kidx = keep.nonzero().reshape(-1)
            open_boxes = batch.select(kidx)
            open_ub = ub[kidx]
        state.stats["bound_s"] += self._bound_s
        # near-margin leaves: float32 -> float64 from scratch
        if len(near_b) > 0:
            if dtype == torch.float64:  # cannot happen with a float64 rule of its own; keep open
                open_boxes = Boxes.cat([open_boxes, near_b])
                open_ub = torch.cat([open_ub, torch.full_like(near_b.lb, math.inf)])
                lA = None
            else:  # re-bound from scratch in float64 (batched through the float64 queue)
                d64 = torch.float64
                out.fresh[d64].append(
                    Boxes(
                        near_b.lo.to(d64),
                        near_b.up.to(d64),
                        torch.full(near_b.lb.shape, -math.inf, dtype=d64, device=near_b.lo.device),
                        torch.ones_like(near_b.scale),
                    )
                )
        if len(open_boxes) == 0:
            return out
        # falsification at the centres (free: one forward pass)
        centre = 0.5 * (open_boxes.lo + open_boxes.up)
        with torch.no_grad():
            yc = self.graph.graph(dtype).forward(centre)
        flagged = torch.zeros(len(open_boxes), dtype=torch.bool, device=open_boxes.lo.device)
        if cfg.on_counterexample == "continue":
            found, flagged = self._check_points_all(state, centre, yc, rho, offset)
            out.found.extend(found)
        else:
            cex = self._check_points(state, centre, yc, rho, offset)
            if cex is not None:
                out.counterexample = cex
                return out
        score = split_scores(
            lA,
            open_boxes.lb,
            open_ub,
            yc,
            open_boxes.lo,
            open_boxes.up,
            self.widths.to(open_boxes.lo.dtype),
            offset,
            self.tol,
            "width" if cfg.split == "width" else "sensitivity",
        )
        _, _, dec_raw, lvl_raw = margins(open_boxes.lb, open_boxes.scale, offset, self.tol, 0.0)
        badness = -torch.maximum(dec_raw, lvl_raw)
        # PGD on the worst open boxes
        it = state.stats["iterations"]
        if cfg.attack_interval > 0 and it % cfg.attack_interval == 0:
            if cfg.on_counterexample == "continue":
                found, hit = self._attack_all(state, open_boxes, badness, rho)
                out.found.extend(found)
                flagged = flagged | hit
            else:
                cex = self._attack(state, open_boxes, badness, rho)
                if cex is not None:
                    out.counterexample = cex
        out.open[dtype].append((open_boxes, score, badness, flagged))
        return out

    def _commit(self, state: BaBState, out: _StepOut, offset: float) -> None:
        for dt, parts in out.leaves.items():
            for b in parts:
                state.add_leaves(dt, b)
        for dt, parts in out.fresh.items():
            for b in parts:
                state.queues[dt].push(b)
        if self.config.min_width > 0:  # set aside boxes at the minimum width
            for dt, parts in out.open.items():
                kept = []
                for b, score, bad, flag in parts:
                    rel = (b.up - b.lo).double() / self.widths.double()
                    small = rel.amax(dim=1) <= self.config.min_width
                    if bool(small.any()):
                        idx = small.nonzero().reshape(-1)
                        state.add_set_aside(b.select(idx).strip(), flag[idx])
                        keep = (~small).nonzero().reshape(-1)
                        b, score, bad, flag = b.select(keep), score[keep], bad[keep], flag[keep]
                    kept.append((b, score, bad, flag))
                out.open[dt] = kept
        total_open = state.open_count() + sum(
            len(b) for parts in out.open.values() for b, _, _, _ in parts
        )
        cfg = self.config
        d = split_depth(total_open, cfg.min_frontier, cfg.max_split_dims)
        for dt, parts in out.open.items():
            for b, score, _, _ in parts:
                if len(b) == 0:
                    continue
                clo, cup = split_boxes(b.lo, b.up, score, d)
                r = 2**d
                inter = b.inter.repeat_interleave(r) if b.inter is not None else None
                child = Boxes(
                    clo,
                    cup,
                    b.lb.repeat_interleave(r, dim=0),
                    b.scale.repeat_interleave(r, dim=0),
                    inter,
                )
                state.queues[dt].push(child)
