"""The training-time partition of X minus the origin box (CT-BaB style input splitting).

A :class:`Partition` is a set of axis-aligned boxes ``lows, ups: [N, n]`` that cover
``X \\ {max_i |x_i - x*_i| < h}`` exactly (they meet only on faces). It starts as a grid
(:func:`initial_partition`) and boxes that are not yet proven are split in two at the
midpoint of one dimension during training and at certification. Splitting never changes
what is covered, so "every box proven" proves eq:verifier_condition on X minus the hole.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from lyapverify.problem import domain_minus_hole


@dataclass
class Partition:
    """Boxes ``lows, ups: [N, n]``; ``proven: bool [N]`` and ``loss: [N]`` from the last
    bound computed on each box (stale after a parameter update; used for sampling)."""

    lows: torch.Tensor
    ups: torch.Tensor
    proven: torch.Tensor
    loss: torch.Tensor

    @classmethod
    def from_boxes(cls, lows: torch.Tensor, ups: torch.Tensor) -> Partition:
        N = lows.shape[0]
        return cls(
            lows.clone(),
            ups.clone(),
            torch.zeros(N, dtype=torch.bool, device=lows.device),
            torch.full((N,), math.inf, dtype=lows.dtype, device=lows.device),
        )

    def __len__(self) -> int:
        return int(self.lows.shape[0])

    @property
    def n(self) -> int:
        return int(self.lows.shape[1])

    def volume(self) -> torch.Tensor:
        """``[N]`` box volumes."""
        return (self.ups - self.lows).prod(dim=1)

    def split(self, idx: torch.Tensor, dims: torch.Tensor) -> None:
        """Split boxes ``idx: [K]`` at the midpoint of ``dims: [K]``; children replace them."""
        if idx.numel() == 0:
            return
        keep = torch.ones(len(self), dtype=torch.bool, device=self.lows.device)
        keep[idx] = False
        lo, up = self.lows[idx], self.ups[idx]
        ar = torch.arange(idx.numel(), device=lo.device)
        mid = 0.5 * (lo[ar, dims] + up[ar, dims])
        up_a, lo_b = up.clone(), lo.clone()
        up_a[ar, dims] = mid
        lo_b[ar, dims] = mid
        K = idx.numel()
        self.lows = torch.cat([self.lows[keep], lo, lo_b])
        self.ups = torch.cat([self.ups[keep], up_a, up])
        self.proven = torch.cat([self.proven[keep], self.proven.new_zeros(2 * K)])
        self.loss = torch.cat([self.loss[keep], self.loss[idx].repeat(2)])

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"lows": self.lows, "ups": self.ups, "proven": self.proven, "loss": self.loss}

    @classmethod
    def from_state_dict(cls, d: dict[str, torch.Tensor]) -> Partition:
        return cls(d["lows"].clone(), d["ups"].clone(), d["proven"].clone(), d["loss"].clone())


def initial_partition(
    lower: torch.Tensor,
    upper: torch.Tensor,
    hole: float,
    center: torch.Tensor,
    max_size: float | Sequence[float],
) -> Partition:
    """Grid of ``X \\ hole`` (:func:`lyapverify.problem.domain_minus_hole`) into boxes whose
    side along dimension j is at most ``max_size[j]`` (a float: the same for every j)."""
    lows, ups = domain_minus_hole(lower, upper, hole, center)
    n = lower.numel()
    size = torch.as_tensor(
        [float(max_size)] * n
        if isinstance(max_size, (int, float))
        else [float(s) for s in max_size],
        dtype=lower.dtype,
        device=lower.device,
    )
    out_lo, out_up = [], []
    for lo, up in zip(lows, ups, strict=True):
        counts = torch.clamp(torch.ceil((up - lo) / size - 1e-9), min=1).long().tolist()
        # linspace is exact at both ends, and neighbours index the same axis values
        axes = [
            torch.linspace(float(lo[j]), float(up[j]), counts[j] + 1, dtype=lower.dtype)
            for j in range(n)
        ]
        grids = torch.meshgrid(*[torch.arange(c) for c in counts], indexing="ij")
        ids = torch.stack([g.reshape(-1) for g in grids], dim=1)  # [C, n]
        blo = torch.stack([axes[j][ids[:, j]] for j in range(n)], dim=1)
        bup = torch.stack([axes[j][ids[:, j] + 1] for j in range(n)], dim=1)
        out_lo.append(blo.to(lower.device))
        out_up.append(bup.to(lower.device))
    return Partition.from_boxes(torch.cat(out_lo), torch.cat(out_up))


def widest_dims(lows: torch.Tensor, ups: torch.Tensor, widths: torch.Tensor) -> torch.Tensor:
    """For each box, the dimension of largest side relative to ``widths: [n]`` (X's sides)."""
    return ((ups - lows) / widths.reshape(1, -1)).argmax(dim=1)
