"""Branching: which dimensions an open box is cut along, and how many cuts per iteration.

An open box is split by a bound-sensitivity score computed from CROWN's ``lA``
(:func:`split_scores`): the clause closest to being proven is chosen, and its unproven rows
spread their normalised gap over the input dimensions in proportion to their linear slack
``|lA_{s,i}| w_i / 2``. When the frontier is small each box is split along several
dimensions at once (greedy on the score, halving a dimension's score when it is cut;
:func:`split_depth`, :func:`split_boxes`), and the root region is presplit
(:func:`presplit_region`), so that no bound call runs on a handful of boxes.
"""

from __future__ import annotations

import math

import torch


def split_scores(
    lA: torch.Tensor | None,
    lb: torch.Tensor,
    ub: torch.Tensor,
    y_centre: torch.Tensor,
    lo: torch.Tensor,
    up: torch.Tensor,
    widths: torch.Tensor,
    offset: float,
    tol: float,
    rule: str = "sensitivity",
    floor: float = 0.05,
) -> torch.Tensor:
    """Split score per box and input dimension, ``[B, n]`` (higher: split first).

    ``lA: [B, K, n]`` CROWN's lower linear bound of every row; ``lb, ub: [B, K]``;
    ``y_centre: [B, K]`` the graph at the box centre.

    Target clause: the level side is out when ``V(centre) < rho`` or ``ub(V) < rho``, the
    decrease side when some row is below ``-tol`` at the centre or everywhere; otherwise the
    side whose worst row has the smaller normalised gap ``share = gap / (ub - lb)``.

    Score of dim i over the target's rows s (``r_s = ub_s - lb_s``, ``w`` the box widths,
    ``wn = w / width(X)``)::

        sum_s share_s * ( |lA_{s,i}| w_i / (2 r_s)  +  floor * wn_i / sum_j wn_j )

    The first term is the slack of the linear bound that bisecting dim i removes (in units of
    the row's range, so rows of different units compare); the second stands for the
    relaxation error, which shrinks with the width of any dimension even where ``lA`` is 0.
    ``rule="width"`` (or no ``lA``): relative width only.
    """
    w = (up - lo).double()
    wn = w / widths.double().clamp(min=1e-30)
    wshare = wn / wn.sum(dim=1, keepdim=True).clamp(min=1e-30)
    if rule == "width" or lA is None:
        return wshare
    lb64, ub64 = lb.double(), ub.double()
    yc = y_centre.double()
    rng = torch.nan_to_num(ub64 - lb64, nan=math.inf, posinf=math.inf).clamp(min=1e-12)
    gap_dec = (-(lb64[:, :-1] + tol)).clamp(min=0.0)  # [B, K-1]
    share_dec = torch.nan_to_num(gap_dec / rng[:, :-1], nan=1.0).clamp(max=1.0)
    gap_lvl = (-(lb64[:, -1] + offset)).clamp(min=0.0)
    share_lvl = torch.nan_to_num(gap_lvl / rng[:, -1], nan=1.0).clamp(max=1.0)
    lvl_ok = (yc[:, -1] + offset >= 0) & (ub64[:, -1] + offset >= 0)
    dec_ok = ((yc[:, :-1] + tol) >= 0).all(dim=1) & ((ub64[:, :-1] + tol) >= 0).all(dim=1)
    q_dec = share_dec.amax(dim=1)
    use_lvl = lvl_ok & (~dec_ok | (share_lvl < q_dec))
    lin = torch.nan_to_num(lA.double().abs(), nan=0.0, posinf=0.0) * w.unsqueeze(1)  # [B,K,n]
    lin = lin / (2.0 * rng.unsqueeze(2))
    per_row = lin + floor * wshare.unsqueeze(1)  # [B, K, n]
    s_dec = (share_dec.unsqueeze(2) * per_row[:, :-1]).sum(dim=1)
    s_lvl = share_lvl.unsqueeze(1) * per_row[:, -1]
    s = torch.where(use_lvl.unsqueeze(1), s_lvl, s_dec)
    smax = s.amax(dim=1, keepdim=True)
    return torch.where(smax > 0, s, wshare)


def split_boxes(
    lo: torch.Tensor, up: torch.Tensor, score: torch.Tensor, d: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``d`` rounds of bisection: ``[B, n] -> [B * 2^d, n]`` (children of box b are rows
    ``b 2^d .. (b+1) 2^d - 1``). Each round cuts every box at the midpoint of its best-scored
    dimension and halves that dimension's score in both children."""
    s = score.clone()
    n = lo.shape[1]
    for _ in range(int(d)):
        dim = s.argmax(dim=1, keepdim=True)
        mid = 0.5 * (lo.gather(1, dim) + up.gather(1, dim))
        up_a = up.scatter(1, dim, mid)
        lo_b = lo.scatter(1, dim, mid)
        lo = torch.stack([lo, lo_b], dim=1).reshape(-1, n)
        up = torch.stack([up_a, up], dim=1).reshape(-1, n)
        s = s.scatter(1, dim, 0.5 * s.gather(1, dim)).repeat_interleave(2, dim=0)
    return lo, up


def presplit_region(
    lo: torch.Tensor, up: torch.Tensor, target: int, widths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cut the region boxes into about ``target`` boxes of similar volume (widest relative
    dimension first)."""
    total = float(torch.prod(up.double() - lo.double(), dim=1).sum())
    if target <= lo.shape[0] or total <= 0:
        return lo, up
    cap = total / float(target)
    for _ in range(64):
        vol = torch.prod(up.double() - lo.double(), dim=1)
        big = vol > cap
        if not bool(big.any()) or lo.shape[0] >= 4 * target:
            break
        wl, wu = lo[big], up[big]
        score = (wu - wl).double() / widths.double()
        cl, cu = split_boxes(wl, wu, score, 1)
        lo = torch.cat([lo[~big], cl])
        up = torch.cat([up[~big], cu])
    return lo, up


def split_depth(total_open: int, min_frontier: int, max_split_dims: int) -> int:
    """Bisection rounds per open box this iteration: 1, or, while fewer than
    ``min_frontier`` boxes are open, enough rounds (``2^d`` children per box, at most
    ``max_split_dims``) to bring the frontier to about ``min_frontier``."""
    d = 1
    if total_open > 0:
        d = (
            int(math.floor(math.log2(max(min_frontier, 2) / total_open)))
            if (total_open < min_frontier)
            else 1
        )
        d = max(1, min(d, max_split_dims))
    return d
