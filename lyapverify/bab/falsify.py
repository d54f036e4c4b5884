"""Falsification inside the search, and the sampled check of a verdict.

Falsification: PGD before the search (the caller), the centre of every open box (one forward
pass of the same graph, free), and :func:`lyapverify.attack.attack_boxes` on the worst open
boxes every ``attack_interval`` iterations. A candidate counts only after
:func:`lyapverify.attack.recheck_by_simulation` confirms it in float64 by plain simulation.
The problem may supply its own float64 re-simulation as ``problem.recheck(x, rho=, tol=)``
(same result type as :func:`lyapverify.attack.recheck_by_simulation`, which is used
otherwise), e.g. for conditions whose weights depend on the state.

The in-search attacks are the methods of :class:`InSearchFalsifier`, a base of
:class:`lyapverify.bab.search.BranchAndBound`; they read its ``problem``, ``graph``,
``config`` and ``tol``, and keep the PGD condition module of the current level in
``_attack_problem`` / ``_attack_cond``. :func:`region_sample_check` re-checks a verdict at
uniform float64 samples of the region.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from lyapverify.bab.boxes import Boxes
    from lyapverify.bab.state import BaBState


class InSearchFalsifier:
    """Candidates at the open boxes' centres and PGD in the worst open boxes, each confirmed
    by float64 re-simulation (the methods of :class:`~lyapverify.bab.search.BranchAndBound`
    that falsify)."""

    def _check_points(
        self, state: BaBState, x: torch.Tensor, y: torch.Tensor, rho: float, offset: float
    ) -> dict[str, Any] | None:
        """Candidates among points ``x`` whose graph outputs ``y`` violate the condition;
        the worst float64-confirmed one, or None."""
        from lyapverify.unroll import violation

        yy = y.double().clone()
        yy[:, -1] = yy[:, -1] + offset
        v = violation(yy, self.tol)
        cand = (v > 0).nonzero().reshape(-1)
        if cand.numel() == 0:
            return None
        state.stats["centre_candidates"] += int(cand.numel())
        order = torch.argsort(v[cand], descending=True)[:256]
        return self._confirm(x[cand[order]], rho, "box centre")

    def _recheck(self, x: torch.Tensor, rho: float):
        """Float64 re-simulation: the problem's own ``recheck`` if it has one."""
        own = getattr(self.problem, "recheck", None)
        if own is not None:
            return own(x.detach(), rho=rho, tol=self.tol)
        from lyapverify.attack import recheck_by_simulation

        return recheck_by_simulation(self.problem, x.detach(), rho=rho, tol=self.tol)

    def _check_points_all(
        self, state: BaBState, x: torch.Tensor, y: torch.Tensor, rho: float, offset: float
    ) -> tuple[list[dict[str, Any]], torch.Tensor]:
        """Continue mode: every candidate among ``x [B, n]`` re-checked in float64. Returns
        the confirmed ones (worst first, at most ``max_counterexamples``) and a ``[B]`` mask."""
        from lyapverify.unroll import violation

        yy = y.double().clone()
        yy[:, -1] = yy[:, -1] + offset
        cand = (violation(yy, self.tol) > 0).nonzero().reshape(-1)
        mask = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        if cand.numel() == 0:
            return [], mask
        state.stats["centre_candidates"] += int(cand.numel())
        return self._confirm_all(x, cand, rho, "box centre", mask)

    def _confirm_all(self, x, cand, rho, how, mask):
        rc = self._recheck(x[cand], rho)
        ok = rc.confirmed.to(mask.device)
        mask[cand[ok]] = True
        found = []
        idx = torch.nonzero(rc.confirmed).reshape(-1)
        order = idx[torch.argsort(rc.violation[idx], descending=True)]
        for i in order[: int(self.config.max_counterexamples)].tolist():
            found.append(
                {
                    "x": rc.x[i].tolist(),
                    "reason": rc.reasons[i],
                    "V": float(rc.V[i]),
                    "F": float(rc.F[i]),
                    "violation": float(rc.violation[i]),
                    "found_by": how,
                    "rho": float(rho),
                }
            )
        return found, mask

    def _pgd_in_boxes(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        """PGD in the ``attack_boxes`` worst open boxes. Returns ``(idx [k], x [k, n], v [k])``
        (box indices, the best point found in each, its violation; > 0: a candidate), or
        ``None`` when there is no box."""
        from lyapverify.attack import attack_boxes

        cfg = self.config
        k = min(int(cfg.attack_boxes), len(boxes))
        if k == 0:
            return None
        idx = torch.argsort(badness, descending=True)[:k]
        cond = self._condition(rho)
        dt = cond.lower.dtype
        x, v = attack_boxes(
            cond,
            boxes.lo[idx].to(dt),
            boxes.up[idx].to(dt),
            steps=cfg.attack_steps,
            restarts=cfg.attack_restarts,
            tol=self.tol,
            seed=cfg.seed + state.stats["iterations"],
        )
        state.stats["attacks"] += 1
        return idx, x, v

    def _attack_all(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        """Continue mode: PGD in the worst boxes; all confirmed points and a ``[B]`` mask."""
        t0 = time.perf_counter()
        mask = torch.zeros(len(boxes), dtype=torch.bool, device=boxes.lo.device)
        run = self._pgd_in_boxes(state, boxes, badness, rho)
        if run is None:
            return [], mask
        idx, x, v = run
        found: list[dict[str, Any]] = []
        hit = (v > 0).nonzero().reshape(-1)
        if hit.numel() > 0:
            sub = torch.zeros(len(idx), dtype=torch.bool, device=mask.device)
            found, sub = self._confirm_all(x, hit, rho, "PGD in a box", sub)
            mask[idx[sub]] = True
        state.stats["attack_s"] += time.perf_counter() - t0
        return found, mask

    def _confirm(self, x: torch.Tensor, rho: float, how: str) -> dict[str, Any] | None:
        rc = self._recheck(x, rho)
        first = rc.first()
        if first is not None:
            first["found_by"] = how
            first["rho"] = float(rho)
        return first

    def _attack(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        t0 = time.perf_counter()
        run = self._pgd_in_boxes(state, boxes, badness, rho)
        if run is None:
            return None
        _, x, v = run
        cex = None
        if bool((v > 0).any()):
            cex = self._confirm(x[v > 0], rho, "PGD in a box")
        state.stats["attack_s"] += time.perf_counter() - t0
        return cex

    def _condition(self, rho: float):
        key = float(rho)
        if key not in self._attack_cond:
            if self._attack_problem is None:
                self._attack_problem = self.problem.to(device=self.graph.device)
            self._attack_cond = {key: self._attack_problem.condition_module(key).eval()}
        return self._attack_cond[key]


def region_sample_check(
    problem: Any, rho: float, n: int = 100_000, seed: int = 0
) -> dict[str, Any]:
    """Sampled sanity check of a verdict: violations of eq:verifier_condition at ``n``
    uniform float64 points of X minus the origin box (plain simulation)."""
    from lyapverify.attack import recheck_by_simulation, sample_region

    p64 = problem.to(device="cpu", dtype=torch.float64)
    g = torch.Generator().manual_seed(int(seed))
    x = sample_region(int(n), p64.lower, p64.upper, p64.origin_box, p64.x_eq, g)
    own = getattr(problem, "recheck", None)
    rc = own(x, rho=rho) if own is not None else recheck_by_simulation(problem, x, rho=rho)
    k = int(rc.confirmed.sum())
    return {
        "samples": int(n),
        "violations": k,
        "max_violation": float(rc.violation.max()) if n > 0 else None,
        "first": rc.first() if k > 0 else None,
    }
