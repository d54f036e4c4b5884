"""Bounds on eq:verifier_condition's decrease and level rows for a quadratic certificate.

For ``V(x) = d^T Q d`` with ``d = x - x*``, linear relaxation of V (CROWN on the unrolled
graph) loses ``O(||Q|| w^2)`` on a box of width ``w``, while ``-F`` near the equilibrium is
only ``O(mu |d|^2)`` (``mu`` the relative decrease per step): boxes must shrink with
``|d|``, and in 6-D the shells around the origin box need millions of boxes. Here V's
quadratic is kept exact and only the closed-loop states are relaxed:

1. CROWN on the states graph ``x -> [x_{k+1}, ..., x_{k+M}]`` gives, per box and step,
   ``lA_i x + lb_i <= x_{k+i} <= uA_i x + ub_i``. With the midpoint ``P_i, p_i`` and the
   half-gap, ``x_{k+i} - x* = z_i(x) + e_i`` with ``z_i = P_i x + p_i - x*`` and
   ``|e_i| <= Delta_i`` on the box (elementwise; the half-gap's maximum over the box).
2. ``F = sum_i s_i V(x_{k+i}) - (1 - alpha) V(x)``, ``s_i = sigma_i / M``
   (eq:generalized_loss), so
   ``F = q(x) + sum_i s_i (2 (Q z_i)^T e_i + e_i^T Q e_i)`` with ``q`` the exact quadratic
   ``sum_i s_i z_i^T Q z_i - (1 - alpha) d^T Q d``.
3. ``max_box q``: ``q = [q - l |x - c|^2] + l |x - c|^2`` with ``l >= lambda_max(Hess q / 2)^+``;
   the bracket is concave, so its tangent plane at any point ``x0`` bounds it from above and
   the plane's maximum over the box is a sound bound (tight when ``x0`` is the maximiser,
   found by projected accelerated gradient). The cross terms are bounded by interval
   products, ``e^T Q e <= Delta^T |Q| Delta``.
4. The level row: ``V`` is convex, so its tangent plane at the (approximate) minimiser bounds
   ``min_box V`` from below.

5. Conditional rows (eq:verifier_condition is a disjunction: the decrease rows are needed only
   where ``V(x) <= rho``): for a row ``r(x) >= l(x)`` (``l`` linear for the domain margins,
   ``-q - cross`` for ``-F``) and any ``lambda >= 0``,
   ``r(x) >= l(x) + lambda (V(x) - rho)`` on ``box ∩ {V <= rho}``, so
   ``min_box [l + lambda (V - rho)]`` (a concave quadratic maximisation again, the
   S-procedure) is a lower bound of the row over the box's part inside the level set. A box
   that straddles the level set is proven when every row's conditional bound is >= 0, without
   splitting it along the level set's surface. ``lambda = 0`` is the plain bound; the dual
   ``lambda -> min_box [l + lambda (V - rho)]`` is concave, so the best ``lambda`` is found
   per row on ``lambda_0 2^t``, ``lambda_0 = relu(-l_min) / (V_max - rho)``: a grid
   ``t = -9, -6, ..., 15`` (tried from 3 outwards), refined around its best by ``+- 1.5``,
   ``+- 0.75`` and ``+- 0.375`` unless the grid left the row far below 0
   (:func:`dual_search`). Only rows not yet proven are searched, only in boxes
   that straddle the level set, and a box's other margin rows only once ``-F`` and its worst
   margin row came out proven (a box is proven only if all its rows are). Every
   ``lambda >= 0`` gives a sound bound and each row keeps its best, so the search decides
   tightness, not soundness.

Step 1's linear bounds may also come from the condition graph's own CROWN pass (its margin
rows are the states minus or from X's bounds, :meth:`QuadraticDecrease.lines_from_margins`),
which saves the states graph's pass; they are then as exact as that pass's precision.

Near the equilibrium the states graph is almost affine, ``Delta`` is ``O(w^2 + w |d|)``, and
the bound on ``-F`` keeps ``-F``'s own ``|d|^2`` scale: boxes of width comparable to ``|d|``
are proven. Every quantity is computed in float64; :meth:`QuadraticDecrease.bound` returns a
magnitude scale for the caller's float-margin rule.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class QuadraticBounds:
    """Per box (``[B]`` float64): ``neg_F_lb <= -F(x)``, ``V_lb <= V(x)`` on the box, and the
    magnitude ``scale`` of the computation (rounding error is about ``eps * scale``)."""

    neg_F_lb: torch.Tensor
    V_lb: torch.Tensor
    scale: torch.Tensor
    # with a level rho: lower bounds of the rows [-F, margins of x_{k+1..k+M}] ([B, 1 + 2 M n],
    # the condition graph's order) over box ∩ {V <= rho}, and their magnitude scale
    cond_lb: torch.Tensor | None = None
    cond_scale: torch.Tensor | None = None
    # the multiplier each conditional row's bound was taken at (0: the plain bound)
    cond_lambda: torch.Tensor | None = None


def concave_box_max(
    H: torch.Tensor,
    g: torch.Tensor,
    c: torch.Tensor,
    lo: torch.Tensor,
    up: torch.Tensor,
    iters: int,
) -> torch.Tensor:
    """Upper bound on ``max_{lo <= x <= up} x^T H x + g^T x + c`` for ``H: [B, n, n]``
    negative semidefinite, ``g, lo, up: [B, n]``, ``c: [B]`` -> ``[B]``.

    Sound for any number of iterations (the tangent plane of a concave function lies above
    it); ``iters`` steps of projected FISTA only make it tight.
    """
    H2 = 2.0 * H
    x = 0.5 * (lo + up)
    if int(iters) > 0:
        # step 1/L, L = 2 lambda_max(-H) <= 2 max row sum (Gershgorin; no eigensolve)
        step = 1.0 / H2.abs().sum(dim=2).amax(dim=1).clamp(min=1e-30)[:, None]  # [B, 1]
        y, t = x, 1.0
        for _ in range(int(iters)):
            grad = torch.bmm(H2, y.unsqueeze(2)).squeeze(2) + g
            x_new = torch.minimum(torch.maximum(y + step * grad, lo), up)
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y = x_new + ((t - 1.0) / t_new) * (x_new - x)
            x, t = x_new, t_new
    Hx = torch.bmm(H, x.unsqueeze(2)).squeeze(2)
    grad = 2.0 * Hx + g
    val = (x * Hx).sum(dim=1) + (g * x).sum(dim=1) + c
    return val + torch.maximum(grad * (lo - x), grad * (up - x)).sum(dim=1)


def quadratic_box_max(
    H: torch.Tensor,
    g: torch.Tensor,
    c: torch.Tensor,
    lo: torch.Tensor,
    up: torch.Tensor,
    iters: int,
) -> torch.Tensor:
    """Upper bound on ``max_box x^T H x + g^T x + c`` for any symmetric ``H: [B, n, n]``.

    Splits off ``l |x - m|^2`` (``m`` the box centre, ``l`` above ``lambda_max(H)^+`` with a
    float margin) so that the rest is concave (:func:`concave_box_max`), and bounds the split
    part by ``l |up - lo|^2 / 4``.
    """
    n = H.shape[-1]
    lam = torch.linalg.eigvalsh(H).amax(dim=1)  # [B]
    norm = H.abs().sum(dim=(1, 2))
    lp = lam.clamp(min=0.0) + 1e-12 * (1.0 + norm)  # eigvalsh errors are ~eps * ||H||
    m, r = 0.5 * (lo + up), 0.5 * (up - lo)
    eye = torch.eye(n, dtype=H.dtype, device=H.device)
    Hc = H - lp[:, None, None] * eye
    gc = g + 2.0 * lp[:, None] * m
    cc = c - lp * (m * m).sum(dim=1)
    return concave_box_max(Hc, gc, cc, lo, up, iters) + lp * (r * r).sum(dim=1)


# the multiplier search of step 5: log2 grid of lambda / lambda_0 in the order tried (a row
# leaves once proven, and on the quadrotor M = 3 pair nearly all rows proven on the grid are
# proven at 3 or 6; the set decides which rows are proven, the order only how soon), then
# refinement half-widths
LAMBDA_GRID = (3.0, 6.0, 0.0, 9.0, -3.0, 12.0, -6.0, 15.0, -9.0)
LAMBDA_REFINE = (1.5, 0.75, 0.375)
# rows the grid left below -REFINE_GIVE_UP * |plain bound| are not refined: on the quadrotor
# M = 3 pair that is 35 % of the refined rows and 0.5 % of the rows refinement proves
REFINE_GIVE_UP = 0.7
# the earlier search, four multiples 0.5, 1, 2, 4 of lambda_0 (a baseline for benchmarks)
FOUR_MULTIPLES = ((-1.0, 0.0, 1.0, 2.0), ())


def at_multipliers(
    evaluate: Any, lam: torch.Tensor, start: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows' bounds at given multipliers ``lam: [T]`` (no search; 0 keeps ``start``), with
    :func:`dual_search`'s ``evaluate`` (refining precision) and return value."""
    best = start.clone()
    sel = (lam > 0).nonzero().reshape(-1)
    if len(sel) > 0:
        val = torch.nan_to_num(evaluate(lam[sel], sel, True), nan=-math.inf)
        take = val > best[sel]
        best[sel[take]] = val[take]
    return best, torch.where(best > start, lam, torch.zeros_like(lam))


def dual_search(
    evaluate: Any,
    lam0: torch.Tensor,
    start: torch.Tensor,
    grid: Sequence[float] = LAMBDA_GRID,
    refine: Sequence[float] = LAMBDA_REFINE,
    give_up: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best of the multipliers ``lambda = lam0 2^t`` (step 5), per row: ``[T]`` each.

    ``evaluate(lam: [S], sel: [S] long, refining: bool) -> [S]``: a sound lower bound of
    rows ``sel`` at ``lambda = lam`` (``refining``: a refinement step, which may be computed
    more tightly). ``start: [T]`` is the bound already held (``lambda = 0``). ``t`` runs over
    ``grid``, then ``t_best +- h`` for each ``h`` in ``refine``; a row leaves the search once
    its bound is > 0 (proven). ``give_up``: rows whose grid bound is still below
    ``-give_up * |start|`` are not refined (None: every row is). Returns
    ``(best bound, its lambda)`` (lambda 0 where ``start`` stayed best).
    """
    best = start.clone()
    best_t = torch.full_like(lam0, math.nan)

    def attempt(t: torch.Tensor, sel: torch.Tensor, refining: bool = False) -> None:
        if len(sel) == 0:
            return
        val = evaluate(lam0[sel] * torch.exp2(t), sel, refining)
        val = torch.nan_to_num(val, nan=-math.inf)
        take = val > best[sel]
        best[sel[take]] = val[take]
        best_t[sel[take]] = t[take]

    def active() -> torch.Tensor:
        return (best <= 0).nonzero().reshape(-1)

    for t in grid:
        sel = active()
        attempt(torch.full((len(sel),), float(t), dtype=lam0.dtype, device=lam0.device), sel)
    hopeless = torch.zeros_like(best, dtype=torch.bool)
    if give_up is not None:
        hopeless = ~(best >= -float(give_up) * start.abs())
    for h in refine:
        sel = active()
        sel = sel[~torch.isnan(best_t[sel]) & ~hopeless[sel]]
        centre = best_t[sel].clone()
        attempt(centre - h, sel, True)
        attempt(centre + h, sel, True)
    lam = torch.where(torch.isnan(best_t), torch.zeros_like(lam0), lam0 * torch.exp2(best_t))
    return best, lam


class QuadraticDecrease:
    """Bounds on ``-F`` and ``V`` over boxes for ``V(x) = (x - x*)^T Q (x - x*)``.

    ``states``: a :class:`~lyapverify.bounds.BoundedGraph` (float64) of
    ``x: [B, n] -> [x_{k+1}, ..., x_{k+M}]: [B, M n]`` (step-major); ``Q: [n, n]``
    symmetric positive definite; ``x_eq: [n]``; ``sigma`` (M weights) and ``alpha`` as in
    eq:generalized_loss. ``iters``: FISTA steps of the box maximisations;
    ``search_iters``: FISTA steps for each multiplier of the grid (the refinement uses ``iters``);
    ``lambda_grid``, ``lambda_refine``, ``refine_give_up``: the conditional rows' multiplier
    search (:func:`dual_search`; :data:`FOUR_MULTIPLES` is the earlier search).
    """

    def __init__(
        self,
        states: Any,
        Q: torch.Tensor,
        x_eq: torch.Tensor,
        sigma: Sequence[float],
        alpha: float,
        *,
        method: str = "crown",
        iters: int = 50,
        lower: torch.Tensor | None = None,
        upper: torch.Tensor | None = None,
        search_iters: int = 20,
        lambda_grid: Sequence[float] = LAMBDA_GRID,
        lambda_refine: Sequence[float] = LAMBDA_REFINE,
        refine_give_up: float | None = REFINE_GIVE_UP,
    ):
        self.states = states
        self.M = len(sigma)
        dev = states.device
        f64 = torch.float64
        Q = torch.as_tensor(Q, dtype=f64, device=dev)
        self.Q = 0.5 * (Q + Q.T)
        self.Qabs = self.Q.abs()
        self.n = int(self.Q.shape[0])
        self.x_eq = torch.as_tensor(x_eq, dtype=f64, device=dev).reshape(-1)
        self.s = torch.tensor([float(v) / self.M for v in sigma], dtype=f64, device=dev)
        self.alpha = float(alpha)
        self.method = method
        self.iters = int(iters)
        self.search_iters = int(search_iters)
        # X of the condition graph's margin rows (x_{k+i} - lower, upper - x_{k+i})
        self.lower = (
            None if lower is None else torch.as_tensor(lower, dtype=f64, device=dev).reshape(-1)
        )
        self.upper = (
            None if upper is None else torch.as_tensor(upper, dtype=f64, device=dev).reshape(-1)
        )
        self.lambda_grid = tuple(float(t) for t in lambda_grid)
        self.lambda_refine = tuple(float(h) for h in lambda_refine)
        self.refine_give_up = refine_give_up

    def V_upper(self, lo: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
        """``[B]``: the interval bound ``max_box V <= sum_jk |Q_jk| d_j d_k`` with
        ``d = max(|lo - x*|, |up - x*|)`` (float64); a part of :meth:`bound`'s scale."""
        d = torch.maximum((lo.double() - self.x_eq).abs(), (up.double() - self.x_eq).abs())
        return ((d @ self.Qabs) * d).sum(dim=1)

    def lines_from_margins(
        self, A: torch.Tensor, bias: torch.Tensor, magnitude: torch.Tensor | None
    ) -> tuple:
        """Step 1's linear bounds read off the condition graph's own CROWN pass instead of the
        states graph's: its margin rows ``x_{k+i} - lower >= A x + bias`` and
        ``upper - x_{k+i} >= A x + bias`` (``A: [B, 2 M n, n]``, ``bias: [B, 2 M n]``, the
        graph's order, any float dtype) give ``lA x + lb <= x_{k+i} <= uA x + ub``.
        Returns ``(lA [B, M, n, n], lb [B, M, n], uA, ub, magnitude)`` in float64 for
        :meth:`bound`'s ``lines``. The bounds are as exact as the pass that made them (a
        float32 pass: the float32 rule applies to what is built on them)."""
        if self.lower is None or self.upper is None:
            raise ValueError("lines_from_margins needs the domain (lower, upper)")
        B, n, M = A.shape[0], self.n, self.M
        A = A.to(torch.float64).reshape(B, M, 2, n, n)
        bias = bias.to(torch.float64).reshape(B, M, 2, n)
        lA, lb = A[:, :, 0], bias[:, :, 0] + self.lower
        uA, ub = -A[:, :, 1], self.upper - bias[:, :, 1]
        return lA, lb, uA, ub, magnitude

    def bound(
        self,
        lo: torch.Tensor,
        up: torch.Tensor,
        rho: float | None = None,
        lines: tuple | None = None,
        lambdas: torch.Tensor | None = None,
    ) -> QuadraticBounds:
        """``lo, up: [B, n]`` (any float dtype; bounded in float64) -> :class:`QuadraticBounds`;
        with ``rho`` (and ``lower``/``upper`` given) also the conditional rows (step 5).
        ``lines``: step 1's linear bounds (:meth:`lines_from_margins`) instead of CROWN on
        the states graph. ``lambdas: [B, 1 + 2 M n]``: the conditional rows' multipliers
        (e.g. an earlier result's ``cond_lambda``) instead of the search."""
        f64 = torch.float64
        lo, up = lo.to(f64), up.to(f64)
        B, n, M = lo.shape[0], self.n, self.M
        if lines is None:
            res = self.states.bound(
                lo, up, method=self.method, return_A=True, return_magnitude=True
            )
            lA, uA = res.lA.reshape(B, M, n, n), res.uA.reshape(B, M, n, n)
            lb, ub = res.lbias.reshape(B, M, n), res.ubias.reshape(B, M, n)
            magnitude = res.magnitude
        else:
            lA, lb, uA, ub, magnitude = lines
        m, r = 0.5 * (lo + up), 0.5 * (up - lo)  # [B, n]
        P, p = 0.5 * (lA + uA), 0.5 * (lb + ub) - self.x_eq  # z_i = P_i x + p_i
        dA, db = 0.5 * (uA - lA), 0.5 * (ub - lb)
        delta = (  # max over the box of the half-gap  dA_i x + db_i  (>= |e_i|)
            torch.einsum("bmij,bj->bmi", dA, m) + torch.einsum("bmij,bj->bmi", dA.abs(), r) + db
        ).clamp(min=0.0)
        Q, s, a = self.Q, self.s, self.alpha
        # q(x) = sum_i s_i z_i^T Q z_i - (1 - a) (x - x*)^T Q (x - x*) = x^T H x + g^T x + c
        H = torch.einsum("m,bmki,kl,bmlj->bij", s, P, Q, P) - (1.0 - a) * Q
        H = 0.5 * (H + H.transpose(1, 2))
        Qx = Q @ self.x_eq
        g = 2.0 * torch.einsum("m,bmki,kl,bml->bi", s, P, Q, p) + 2.0 * (1.0 - a) * Qx
        c = torch.einsum("m,bmk,kl,bml->b", s, p, Q, p) - (1.0 - a) * float(self.x_eq @ Qx)
        q_max = quadratic_box_max(H, g, c, lo, up, self.iters)
        # cross terms: 2 (Q z_i)^T e_i + e_i^T Q e_i, by interval products
        zc = torch.einsum("bmij,bj->bmi", P, m) + p
        zr = torch.einsum("bmij,bj->bmi", P.abs(), r)
        Qz = (zc @ Q).abs() + zr @ self.Qabs  # max |(Q z_i)_j| on the box
        cross = (2.0 * Qz * delta + (delta @ self.Qabs) * delta).sum(dim=2)  # [B, M]
        F_ub = q_max + (cross * s).sum(dim=1)
        # V >= tangent plane at the minimiser (V convex): -max(-V)
        d_lo, d_hi = lo - self.x_eq, up - self.x_eq
        negQ = (-Q).expand(B, n, n)
        zero = torch.zeros(B, n, dtype=f64, device=lo.device)
        V_lb = -concave_box_max(negQ, zero, zero[:, 0], d_lo, d_hi, self.iters)
        # magnitude: |z|_Q^2-sized terms, |V| on the box and the engine's intermediates
        zmax = zc.abs() + zr + delta
        vz = ((zmax @ self.Qabs) * zmax).sum(dim=2)  # [B, M]
        v0 = self.V_upper(lo, up)
        scale = 1.0 + (vz * s).sum(dim=1) + v0 + (cross * s).sum(dim=1)
        if magnitude is not None:
            scale = torch.maximum(scale, magnitude.to(f64).reshape(-1))
        out = QuadraticBounds(neg_F_lb=-F_ub, V_lb=V_lb.clamp(min=0.0), scale=scale)
        if rho is not None and self.lower is not None and self.upper is not None:
            V_ub = v0  # >= max_box V (interval bound)
            quad = (H, g, c, (cross * s).sum(dim=1))
            out.cond_lb, out.cond_scale, out.cond_lambda = self._conditional(
                lo, up, float(rho), quad, (lA, lb, uA, ub), -F_ub, V_ub, scale, lambdas
            )
        return out

    def _conditional(self, lo, up, rho, quad, lin, neg_F_lb, V_ub, scale, lambdas=None):
        """Step 5: ``([B, 1 + 2 M n],) * 3``: conditional lower bounds, scales and multipliers
        (searched, or the given ``lambdas``)."""
        B, n, M = lo.shape[0], self.n, self.M
        H, g, c, cross = quad
        lA, lb, uA, ub = lin  # [B, M, n, n], [B, M, n]
        Q, Qx = self.Q, self.Q @ self.x_eq
        v0 = float(self.x_eq @ Qx)
        # margin rows r = a x + b (lower bounds), in the condition graph's order per step:
        # x_{k+i} - lower (n rows), then upper - x_{k+i} (n rows)
        a = torch.stack([lA, -uA], dim=2).reshape(B, 2 * M * n, n)
        b = torch.stack([lb - self.lower, self.upper - ub], dim=2).reshape(B, 2 * M * n)
        m, r = 0.5 * (lo + up), 0.5 * (up - lo)
        plain = (a * m[:, None]).sum(2) - (a.abs() * r[:, None]).sum(2) + b  # min_box a x + b
        gap = (V_ub - rho).clamp(min=1e-12)  # [B]
        best, lam_used = plain.clone(), torch.zeros_like(plain)
        bestF, lamF = neg_F_lb.clone(), torch.zeros_like(neg_F_lb)
        grid = self.lambda_grid, self.lambda_refine, self.refine_give_up

        def search(evaluate, lam0, start, bi, ri):
            """Rows ``(bi, ri)`` of ``lambdas``' layout: searched, or at the given multipliers."""
            if lambdas is None:
                return dual_search(evaluate, lam0, start, *grid)
            return at_multipliers(evaluate, lambdas[bi, ri].to(start), start)

        def steps(refining: bool) -> int:
            return self.iters if refining else self.search_iters

        def margin_rows(bi: torch.Tensor, ri: torch.Tensor) -> None:
            """Search the multipliers of margin rows ``(bi, ri)`` (box, row), in place."""
            if len(bi) == 0:
                return
            ai, bb = a[bi, ri], b[bi, ri]

            def value(lam, sel, refining):
                # min_box a x + b + lam (V - rho) = -max_box[-lam x^T Q x + (2 lam Q x* - a) x]
                #                                    + b + lam x*^T Q x* - lam rho
                box = bi[sel]
                Hh = -lam[:, None, None] * Q
                gg = 2.0 * lam[:, None] * Qx - ai[sel]
                cm = concave_box_max(
                    Hh, gg, torch.zeros_like(lam), lo[box], up[box], steps(refining)
                )
                return -cm + bb[sel] + lam * (v0 - rho)

            best[bi, ri], lam_used[bi, ri] = search(
                value, -plain[bi, ri] / gap[bi], plain[bi, ri], bi, ri + 1
            )

        # -F: -F >= -(q + cross); min_box[-q - cross + lam (V - rho)]
        #   = -max_box[x^T (H - lam Q) x + (g + 2 lam Q x*) x + c - lam x*^T Q x*] - cross - lam rho
        # a box inside the level set (V <= V_ub <= rho) gains nothing from any lambda > 0
        straddles = V_ub > rho
        fi = ((neg_F_lb < 0) & straddles).nonzero().reshape(-1)
        if len(fi) > 0:

            def decrease_row(lam, sel, refining):
                box = fi[sel]
                qm = quadratic_box_max(
                    H[box] - lam[:, None, None] * Q,
                    g[box] + 2.0 * lam[:, None] * Qx,
                    c[box] - lam * v0,
                    lo[box],
                    up[box],
                    steps(refining),
                )
                return -qm - cross[box] - lam * rho

            bestF[fi], lamF[fi] = search(
                decrease_row, -neg_F_lb[fi] / gap[fi], neg_F_lb[fi], fi, torch.zeros_like(fi)
            )
        # A box is proven only if every row is: search each box's worst margin row first, and
        # the rest only for boxes whose searched rows all came out >= 0 (the others keep their
        # plain bounds, which are sound, only looser).
        boxes = torch.arange(B, device=lo.device)
        worst = plain.argmin(dim=1)
        first = (plain[boxes, worst] < 0) & straddles
        margin_rows(boxes[first], worst[first])
        alive = (bestF >= 0) & (best[boxes, worst] >= 0) & straddles
        rest = (plain < 0) & alive[:, None]
        rest[boxes, worst] = False
        todo = rest.nonzero()
        margin_rows(todo[:, 0], todo[:, 1])
        cond = torch.cat([bestF[:, None], best], dim=1)
        lam_all = torch.cat([lamF[:, None], lam_used], dim=1)
        xmax = torch.maximum(lo.abs(), up.abs())
        lin_mag = (a.abs() * xmax[:, None]).sum(2) + b.abs()  # |a x| + |b| on the box
        mag = torch.cat([scale[:, None], scale[:, None] + lin_mag], dim=1)
        cond_scale = mag + lam_all * (V_ub + abs(rho) + abs(v0))[:, None]
        return cond, cond_scale, lam_all
