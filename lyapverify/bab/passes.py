"""The bounding passes of a batch of boxes: IBP, CROWN / alpha-CROWN, exact-V bounds.

Boxes are bounded in large batches: IBP first (cheap, intersected with the parent's
intermediate bounds), then CROWN (or alpha-CROWN) on the boxes IBP leaves open, every row of
the disjunction in one call, ``lb = max(IBP, CROWN, parent lb)`` row by row (sound: a child is
a subset of its parent). The float rule then decides the boxes
(:mod:`lyapverify.bab.float_rule`).

Quadratic certificates (``quadratic: auto``): when V is a
:class:`~lyapverify.nets.QuadraticLyapunov`, the boxes CROWN leaves open also get the
exact-V bounds of :mod:`lyapverify.bounds.quadratic` on ``-F`` and ``V`` (the closed-loop
states are relaxed, V's quadratic is kept exact; float64, float64's margin rule), which stay
proportional to ``|x - x*|^2`` near the equilibrium where linear relaxations of V do not.

The passes are the methods of :class:`BoundingPasses`, a base of
:class:`lyapverify.bab.search.BranchAndBound`; they read its ``graph``, ``config``, ``tol``,
``domain_scale``, ``quad`` and ``lines`` and add their bound time to ``_bound_s``.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import torch

from lyapverify.bab.boxes import Boxes
from lyapverify.bab.float_rule import decide, outward, row_scale, tau_for

if TYPE_CHECKING:
    from lyapverify.bab.state import BaBState


def quadratic_lines(setting: str, controller: Any) -> str:
    """``verifier.quadratic_lines`` resolved: ``auto`` is ``float64`` for a linear controller
    (its states graph's CROWN pass is cheap next to the exact-V arithmetic, which the float32
    boxes' float64 retries would repeat) and ``graph`` otherwise (the states graph's pass of a
    neural controller is most of the exact-V cost)."""
    if setting != "auto":
        return setting
    from lyapverify.nets import LinearController

    return "float64" if isinstance(controller, LinearController) else "graph"


class BoundingPasses:
    """IBP / CROWN / alpha-CROWN and the exact-V bounds on boxes, their rows combined and
    decided by the float rule (the methods of :class:`~lyapverify.bab.search.BranchAndBound`
    that bound)."""

    def _decide(self, boxes: Boxes, dtype: torch.dtype, offset: float):
        return decide(boxes.lb, boxes.scale, offset, self.tol, tau_for(dtype, self.config))

    def _bound(self, dtype: torch.dtype, boxes: Boxes, method: str, want_A: bool):
        gph = self.graph.graph(dtype)
        ref = boxes.inter if self.config.parent_bounds else None
        t0 = time.perf_counter()
        res = gph.bound(
            boxes.lo,
            boxes.up,
            method=method,
            need_upper=False,
            return_A=want_A and method != "ibp",
            return_intermediate=self.config.parent_bounds and method != "ibp",
            ref_bounds=ref,
            return_magnitude=True,
        )
        self._bound_s += time.perf_counter() - t0
        return res

    def _combine(
        self, boxes: Boxes, lb_new: torch.Tensor, ub: torch.Tensor, magnitude: torch.Tensor | None
    ) -> None:
        """``lb = max(lb, lb_new)`` row by row, with the scale of whichever produced it.

        The scale is at least the engine's ``magnitude`` (the largest |value| of any
        intermediate interval of the box): rounding in the engine's affine arithmetic grows
        with that, which can exceed the output rows' own size (e.g. a large pre-clamp value).
        """
        S_new = row_scale(lb_new, ub, self.graph.rho_graph, self.domain_scale)
        if magnitude is not None:
            S_new = torch.maximum(S_new, magnitude.to(S_new).reshape(-1, 1))
        lb_new = torch.nan_to_num(lb_new, nan=-math.inf)
        take = lb_new >= boxes.lb
        boxes.lb = torch.where(take, lb_new, boxes.lb)
        boxes.scale = torch.where(take, S_new, boxes.scale)

    def _quadratic_pass(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        dtype,
        rho: float,
        offset: float,
        main: Any = None,
    ) -> None:
        """Raise ``lb`` of the decrease row and the level row of ``boxes[idx]`` (in place) by
        the exact-V bounds (:mod:`lyapverify.bounds.quadratic`, float64).

        With ``quadratic: auto`` and a finite ``rho``, the decrease and margin rows may also
        take their conditional bounds over ``box ∩ {V <= rho}`` (step 5 there): what the
        disjunction needs, valid at every level <= rho; ``stats["conditional_rho"]`` records
        the lowest such rho so that :meth:`BaBState.reactivate` can drop them for a higher one.
        They are taken only in boxes whose decrease side they prove outright: in the other
        boxes they would steer :func:`split_scores` by bounds that ignore the part of the box
        above the level (on the quadrotor LQR pair at M = 2 that turned a 2.6 M-domain proof
        into one unknown after 4.9 M domains).

        The closed-loop states' linear bounds (step 1 there) come from the float64 states
        graph (``stats["quadratic_float64"]`` counts those boxes), or, with
        ``quadratic_lines: graph`` and ``main`` (the condition graph's CROWN result on
        ``boxes``: ``lA``, ``lbias``, ``magnitude``), from that pass's margin rows, which saves
        the states graph's CROWN pass (most of this pass's cost on a neural controller). A
        float64 ``main`` is used as it is (``quadratic_lines: float64`` uses only those). A
        float32 one makes bounds that are only float32-exact: they are judged by the float32
        rule; the boxes that rule cannot pass (``-F`` at the centre, inside the level set,
        is below ``tau max(1 + max_box V, magnitude)``, a lower bound of the rule's margin) go to the
        float64 states graph at once, and those it leaves near (held before the margin) are
        bounded again there, at the conditional rows' multipliers found in the first pass.

        With float64 linear bounds the float rule is float64's: the stored scale is
        ``S * fp64_margin / tau(dtype)`` so that :func:`margins` subtracts
        ``fp64_margin * S``. The level row's bound never reads the linear bounds, so it always
        takes float64's rule. A bound replaces the row's when it proves more under the two
        rules (``lb - tau * scale``), not merely when it is larger.
        """
        cond = self.config.quadratic == "auto" and math.isfinite(rho)
        at = rho if cond else None
        k = self.graph.level_index
        state.stats["quadratic_domains"] = state.stats.get("quadratic_domains", 0) + len(idx)
        use = self.lines == "graph" or (self.lines == "float64" and dtype == torch.float64)
        if not (use and main is not None and main.lA is not None):
            self._float64_states(state, boxes, idx, dtype, at, rho)
            return
        if dtype != torch.float64:
            # boxes whose -F cannot pass the float32 rule go to the float64 states graph at
            # once: with the centre c in the level set, every bound of -F (plain or
            # conditional) is <= -F(c), and the scale is >= 1 + max_box V and >= the
            # magnitude of the pass the lines come from
            t0 = time.perf_counter()
            lo, up = boxes.lo[idx], boxes.up[idx]
            with torch.no_grad():
                yc = self.graph.graph(dtype).forward(0.5 * (lo + up)).double()
            inside = yc[:, -1] + (self.graph.rho_graph - rho) <= 0
            floor = 1.0 + self.quad.V_upper(lo, up)
            if main.magnitude is not None:  # (the lines' scale is >= the pass's magnitude)
                floor = torch.maximum(floor, main.magnitude[idx].double())
            floor = tau_for(dtype, self.config) * floor
            short = inside & (yc[:, 0] + self.tol < floor)
            self._bound_s += time.perf_counter() - t0
            if bool(short.any()):
                self._float64_states(state, boxes, idx[short], dtype, at, rho)
                idx = idx[~short]  # (main's rows are boxes' rows: idx still indexes both)
                if len(idx) == 0:
                    return
        t0 = time.perf_counter()
        mag = None if main.magnitude is None else main.magnitude[idx]
        lines = self.quad.lines_from_margins(main.lA[idx, 1:k], main.lbias[idx, 1:k], mag)
        q = self.quad.bound(boxes.lo[idx], boxes.up[idx], rho=at, lines=lines)
        self._bound_s += time.perf_counter() - t0
        exact = dtype == torch.float64
        self._take_quadratic(state, boxes, idx, q, dtype, rho, exact)
        if exact:
            return
        # near: the decrease side holds by the raw bounds (the float32 rule may have kept
        # them out of the rows, whose rule-adjusted value they did not raise)
        rows = torch.nan_to_num(boxes.lb[idx, :k].double(), nan=-math.inf)
        rows[:, 0] = torch.maximum(rows[:, 0], torch.nan_to_num(q.neg_F_lb, nan=-math.inf))
        if q.cond_lb is not None:
            rows = torch.maximum(rows, torch.nan_to_num(q.cond_lb, nan=-math.inf))
        holds = (rows + self.tol).min(dim=1).values >= 0
        proven, _, _ = self._decide(boxes.select(idx), dtype, offset)
        again = holds & ~proven
        if bool(again.any()):
            # at the multipliers the float32 pass found (the search would find about the same)
            lam = None if q.cond_lambda is None else q.cond_lambda[again]
            self._float64_states(state, boxes, idx[again], dtype, at, rho, lam)

    def _float64_states(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        dtype,
        at: float | None,
        rho: float,
        lambdas: torch.Tensor | None = None,
    ) -> None:
        """The exact-V bounds of ``boxes[idx]`` on the float64 states graph (float64's rule),
        the conditional rows at level ``at`` (None: none), searched or at ``lambdas``."""
        t0 = time.perf_counter()
        q = self.quad.bound(boxes.lo[idx], boxes.up[idx], rho=at, lambdas=lambdas)
        self._bound_s += time.perf_counter() - t0
        state.stats["quadratic_float64"] = state.stats.get("quadratic_float64", 0) + len(idx)
        self._take_quadratic(state, boxes, idx, q, dtype, rho, True)

    def _take_quadratic(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        q: Any,
        dtype,
        rho: float,
        exact: bool,
    ) -> None:
        """Write the exact-V bounds ``q`` of ``boxes[idx]`` into their rows where they prove
        more (see :meth:`_quadratic_pass`); ``exact``: ``q`` was built on float64 linear bounds
        (float64's rule), else on float32 ones (the float32 rule)."""
        tau = tau_for(dtype, self.config)
        ratio64 = float(self.config.fp64_margin) / max(tau, 1e-300)
        ratio = ratio64 if exact else 1.0
        k = self.graph.level_index

        def improve(rows, new: torch.Tensor, S: torch.Tensor, r: float, closing: bool = False):
            """Take ``new`` (scale ``S``, stored as ``r S`` so that the rule subtracts
            ``tau r S``) where it proves more than the row's bound held, i.e. where
            ``new - tau r S > lb - tau scale`` (a larger lb with a much larger rounding scale
            can prove less). ``closing`` (rows ``[T, k]``): only in boxes whose decrease side
            it then proves outright."""
            new, _ = outward(new, new, boxes.lb.dtype)  # a float32 lb rounds down
            S = S.to(boxes.scale.dtype) * r
            old, old_S = boxes.lb[idx, rows], boxes.scale[idx, rows]
            eff_new = new.double() - tau * S.double()
            eff_old = old.double() - tau * old_S.double()
            take = eff_new > eff_old
            if closing:
                eff = torch.where(take, eff_new, eff_old)
                take &= ((eff + self.tol) >= 0).all(dim=1, keepdim=True)
            boxes.lb[idx, rows] = torch.where(take, new, old)
            boxes.scale[idx, rows] = torch.where(take, S, old_S)
            return take

        improve(0, q.neg_F_lb, q.scale, ratio)
        rg = self.graph.rho_graph
        improve(k, q.V_lb - rg, q.scale + abs(rg), ratio64)
        if q.cond_lb is not None:
            # the conditional rows close boxes but do not steer the split of the others
            # (their bounds hold only inside the level set; the split score reads lb)
            if bool(improve(slice(0, k), q.cond_lb, q.cond_scale, ratio, closing=True).any()):
                prev = state.stats.get("conditional_rho")
                state.stats["conditional_rho"] = rho if prev is None else min(float(prev), rho)

    def _alpha_pass(
        self, state: BaBState, boxes: Boxes, idx: torch.Tensor, ub: torch.Tensor, dtype
    ) -> None:
        """Raise ``lb`` of ``boxes[idx]`` (in place) by alpha-CROWN (``alpha_gap``): each
        row keeps the larger of its bound and alpha-CROWN's. Rows stop once past what the
        float rule needs (``tau * scale - tol``); the level row is not optimised (these
        boxes are picked for their decrease side). Intermediate bounds stay CROWN's: on the
        quadrotor's open boxes that proves as many boxes at about 0.7x the cost, and on the
        small graphs it cuts the per-call cost several times (docs/verify.md).
        ``ub: [len(boxes), K]`` sets the scale."""
        tau = tau_for(dtype, self.config)
        target = (tau * boxes.scale[idx].double() - self.tol).to(boxes.lb.dtype)
        target[:, -1] = -math.inf
        gph = self.graph.graph(dtype)
        t0 = time.perf_counter()
        res = gph.bound(
            boxes.lo[idx],
            boxes.up[idx],
            method="alpha-crown",
            need_upper=False,
            alpha_iterations=int(self.config.alpha_iterations),
            optimize_intermediate=False,
            target=target,
            return_magnitude=True,
        )
        self._bound_s += time.perf_counter() - t0
        sel = boxes.select(idx)
        self._combine(sel, res.lb, ub[idx], res.magnitude)
        boxes.lb[idx], boxes.scale[idx] = sel.lb, sel.scale
        state.stats["alpha_domains"] = state.stats.get("alpha_domains", 0) + len(idx)
