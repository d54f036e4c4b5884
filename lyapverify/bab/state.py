"""The state of a search: :class:`BaBState` (open boxes, proven leaves, set-aside boxes),
reusable across levels rho and checkpointable (:meth:`BaBState.state_dict`)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

from lyapverify.bab.boxes import Boxes, Queue
from lyapverify.bab.branching import presplit_region
from lyapverify.bab.float_rule import margins, outward, tau_for

if TYPE_CHECKING:
    from lyapverify.bab.config import BaBConfig
    from lyapverify.bab.graph import ConditionGraph

STATE_VERSION = 1


class BaBState:
    """Open boxes (float32 and float64 queues) and proven leaves, reusable across rho.

    A leaf keeps its row bounds, so when the level moves (:meth:`reactivate`) the leaves the
    new level no longer proves go back to the queue with what is known about them.
    """

    def __init__(self, n: int, K: int, work_dtype: torch.dtype, device: Any):
        self.n, self.K = n, K
        self.work_dtype = work_dtype
        self.device = torch.device(device)
        self.queues: dict[torch.dtype, Queue] = {work_dtype: Queue()}
        if work_dtype != torch.float64:
            self.queues[torch.float64] = Queue()
        self.leaves: dict[torch.dtype, list[Boxes]] = {d: [] for d in self.queues}
        # boxes at the minimum width, not proven: (boxes [float64], falsified [bool])
        self.set_aside: list[tuple[Boxes, torch.Tensor]] = []
        self.counterexamples: list[dict[str, Any]] = []
        self.region_volume = 0.0
        # running sum of the leaves' volumes (None: recompute); add_leaves keeps it, every
        # other change to self.leaves sets it to None. Summing 5 M leaves costs about 1.5 s,
        # which the progress bar used to pay on every iteration.
        self._leaf_volume: float | None = 0.0
        self.stats: dict[str, Any] = {
            "domains": 0,
            "crown_domains": 0,
            "fp64_domains": 0,
            "iterations": 0,
            "max_frontier": 0,
            "attacks": 0,
            "centre_candidates": 0,
            "bound_s": 0.0,
            "attack_s": 0.0,
        }
        self.rho: float | None = None

    # -- construction -------------------------------------------------------------------
    @classmethod
    def initial(cls, graph: ConditionGraph, config: BaBConfig) -> BaBState:
        dtype = getattr(torch, config.dtype)
        st = cls(graph.n, graph.K, dtype, graph.device)
        lows, ups = graph.region64()
        st.region_volume = float(torch.prod(ups - lows, dim=1).sum())
        lo, up = outward(lows, ups, dtype)
        widths = (graph.upper64 - graph.lower64).to(dtype)
        lo, up = presplit_region(lo, up, int(config.presplit), widths)
        B = lo.shape[0]
        lb = torch.full((B, graph.K), -math.inf, dtype=dtype)
        scale = torch.ones(B, graph.K, dtype=torch.float64)
        st.queues[dtype].push(Boxes(lo, up, lb, scale).to(st.device))
        return st

    # -- accounting ---------------------------------------------------------------------
    def open_count(self) -> int:
        return sum(len(q) for q in self.queues.values())

    def undecided_volume(self) -> float:
        aside = sum(b.select(~f).volume() for b, f in self.set_aside if bool((~f).any()))
        return sum(q.volume() for q in self.queues.values()) + aside

    def falsified_volume(self) -> float:
        return sum(b.select(f).volume() for b, f in self.set_aside if bool(f.any()))

    def add_set_aside(self, boxes: Boxes, falsified: torch.Tensor) -> None:
        if len(boxes) > 0:
            d64 = torch.float64
            b = Boxes(boxes.lo.to(d64), boxes.up.to(d64), boxes.lb.to(d64), boxes.scale)
            self.set_aside.append((b, falsified.to(torch.bool)))
            if len(self.set_aside) > 64:
                self.set_aside = [
                    (
                        Boxes.cat([b for b, _ in self.set_aside]),
                        torch.cat([f for _, f in self.set_aside]),
                    )
                ]

    def add_counterexample(self, cex: dict[str, Any], cap: int) -> None:
        self.counterexamples.append(cex)
        self.counterexamples.sort(key=lambda c: -float(c.get("violation", 0.0)))
        del self.counterexamples[int(cap) :]

    def proven_volume(self) -> float:
        if self._leaf_volume is None:
            self._leaf_volume = sum(b.volume() for parts in self.leaves.values() for b in parts)
        return self._leaf_volume

    def leaf_count(self) -> int:
        return sum(len(b) for parts in self.leaves.values() for b in parts)

    def add_leaves(self, dtype: torch.dtype, boxes: Boxes) -> None:
        """Append proven ``boxes``; the chunk list is merged like a binary counter.

        Chunk sizes strictly decrease along the list, so it holds at most about
        log2(leaves) chunks and each leaf is copied about log2(leaves) times in all (merging
        everything every 64 iterations copied a 5 M-leaf tree, 2.8 GB at M = 3, each time).
        """
        if len(boxes) == 0:
            return
        if self._leaf_volume is not None:
            self._leaf_volume += boxes.volume()
        parts = self.leaves[dtype]
        parts.append(boxes.strip())
        while len(parts) >= 2 and len(parts[-2]) <= len(parts[-1]):
            last = parts.pop()
            parts[-1] = Boxes.cat([parts[-1], last])

    # -- level changes ------------------------------------------------------------------
    def reactivate(self, rho: float, rho_graph: float, tol: float, config: BaBConfig) -> int:
        """Move leaves that level ``rho`` does not prove back to the queues; return how many.

        Open boxes already proven by their inherited bounds at ``rho`` become leaves.
        """
        moved = 0
        cond_rho = self.stats.get("conditional_rho")
        if cond_rho is not None and float(rho) > float(cond_rho):
            # conditional lbs (over box ∩ {V <= rho'}) hold only for levels <= rho': drop every
            # decrease row's lb; the level row's lb is a plain bound and stays
            for dtype in list(self.queues):
                for b in self.leaves[dtype]:
                    b.lb[:, :-1] = -math.inf
                for b in self.queues[dtype].chunks:
                    b.lb[:, :-1] = -math.inf
            for b, _ in self.set_aside:
                b.lb[:, :-1] = -math.inf
            del self.stats["conditional_rho"]
        if self.rho is not None and float(rho) != self.rho and self.set_aside:
            # a new level: set-aside boxes are open again (bounds from scratch, float64)
            back = Boxes.cat([b for b, _ in self.set_aside])
            back.lb = torch.full_like(back.lb, -math.inf)
            self.set_aside, self.counterexamples = [], []
            self.queues[torch.float64].push(back.to(self.device))
            moved += len(back)
        for dtype in list(self.queues):
            tau = tau_for(dtype, config)
            if self.leaves[dtype]:
                allb = Boxes.cat(self.leaves[dtype])
                dec, lvl, _, _ = margins(allb.lb, allb.scale, rho_graph - rho, tol, tau)
                ok = (dec >= 0) | (lvl >= 0)
                self.leaves[dtype] = [allb.select(ok)] if bool(ok.any()) else []
                self._leaf_volume = None
                back = allb.select(~ok)
                moved += len(back)
                self.queues[dtype].push(back)
            q = self.queues[dtype]
            if len(q) > 0:
                allq = q.all()
                dec, lvl, _, _ = margins(allq.lb, allq.scale, rho_graph - rho, tol, tau)
                ok = (dec >= 0) | (lvl >= 0)
                if bool(ok.any()):
                    self.add_leaves(dtype, allq.select(ok))
                    self.queues[dtype] = Queue([allq.select(~ok)])
        self.rho = float(rho)
        return moved

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        def dname(d):
            return str(d).replace("torch.", "")

        return {
            "version": STATE_VERSION,
            "n": self.n,
            "K": self.K,
            "work_dtype": dname(self.work_dtype),
            "region_volume": self.region_volume,
            "rho": self.rho,
            "stats": dict(self.stats),
            "queues": {dname(d): [c.state() for c in q.chunks] for d, q in self.queues.items()},
            "leaves": {dname(d): [b.state() for b in parts] for d, parts in self.leaves.items()},
            "set_aside": [(b.state(), f.cpu()) for b, f in self.set_aside],
            "counterexamples": list(self.counterexamples),
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any], device: Any) -> BaBState:
        work = getattr(torch, d["work_dtype"])
        st = cls(int(d["n"]), int(d["K"]), work, device)
        st.region_volume = float(d["region_volume"])
        st.rho = d.get("rho")
        st.stats.update(d.get("stats", {}))
        for name, chunks in d["queues"].items():
            dt = getattr(torch, name)
            st.queues[dt] = Queue([Boxes.from_state(c, dt, device) for c in chunks])
        for name, parts in d["leaves"].items():
            dt = getattr(torch, name)
            st.leaves[dt] = [Boxes.from_state(b, dt, device) for b in parts]
        st._leaf_volume = None
        st.set_aside = [
            (Boxes.from_state(b, torch.float64, device), f.to(device))
            for b, f in d.get("set_aside", [])
        ]
        st.counterexamples = list(d.get("counterexamples", []))
        return st
