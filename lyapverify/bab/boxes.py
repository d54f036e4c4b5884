"""Box storage of the search: :class:`Boxes` (boxes of one precision with their row bounds)
and :class:`Queue` (a LIFO of such chunks)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class Boxes:
    """Boxes of one precision with what is known about them.

    ``lo, up: [B, n]``; ``lb: [B, K]`` the best lower bound of each row known on the box
    (graph units: the last row is ``V - rho_g``); ``scale: [B, K]`` the magnitude scale of the
    computation that produced each ``lb`` entry (float soundness rule); ``inter``: the
    engine's :class:`~lyapverify.bounds.Intermediate` of a superset box (the parent's), or None.
    """

    lo: torch.Tensor
    up: torch.Tensor
    lb: torch.Tensor
    scale: torch.Tensor
    inter: Any = None

    def __len__(self) -> int:
        return int(self.lo.shape[0])

    def select(self, idx: torch.Tensor) -> Boxes:
        inter = self.inter.select(idx) if self.inter is not None else None
        return Boxes(self.lo[idx], self.up[idx], self.lb[idx], self.scale[idx], inter)

    def volume(self) -> float:
        if len(self) == 0:
            return 0.0
        return float(torch.prod(self.up.double() - self.lo.double(), dim=1).sum())

    def strip(self) -> Boxes:
        return Boxes(self.lo, self.up, self.lb, self.scale, None)

    def to(self, device: Any) -> Boxes:
        inter = self.inter.to(device) if self.inter is not None else None
        return Boxes(
            self.lo.to(device), self.up.to(device), self.lb.to(device), self.scale.to(device), inter
        )

    @staticmethod
    def empty(n: int, K: int, dtype: torch.dtype, device: Any) -> Boxes:
        z = torch.zeros(0, n, dtype=dtype, device=device)
        return Boxes(
            z,
            z.clone(),
            torch.zeros(0, K, dtype=dtype, device=device),
            torch.zeros(0, K, dtype=torch.float64, device=device),
        )

    @staticmethod
    def cat(parts: list[Boxes]) -> Boxes:
        parts = [p for p in parts if len(p) > 0] or parts[:1]
        if len(parts) == 1:
            return parts[0]
        inter = None
        if all(p.inter is not None for p in parts):
            from lyapverify.bounds import Intermediate

            inter = Intermediate.cat([p.inter for p in parts])
        return Boxes(
            torch.cat([p.lo for p in parts]),
            torch.cat([p.up for p in parts]),
            torch.cat([p.lb for p in parts]),
            torch.cat([p.scale for p in parts]),
            inter,
        )

    def state(self) -> dict[str, torch.Tensor]:
        return {
            "lo": self.lo.detach().cpu(),
            "up": self.up.detach().cpu(),
            "lb": self.lb.detach().cpu(),
            "scale": self.scale.detach().cpu(),
        }

    @staticmethod
    def from_state(d: dict[str, torch.Tensor], dtype: torch.dtype, device: Any) -> Boxes:
        return Boxes(
            d["lo"].to(device, dtype),
            d["up"].to(device, dtype),
            d["lb"].to(device, dtype),
            d["scale"].to(device, torch.float64),
        )


class Queue:
    """A LIFO of :class:`Boxes` chunks (children are pushed as one chunk)."""

    def __init__(self, chunks: list[Boxes] | None = None):
        self.chunks = [c for c in (chunks or []) if len(c) > 0]

    def __len__(self) -> int:
        return sum(len(c) for c in self.chunks)

    def push(self, boxes: Boxes) -> None:
        if len(boxes) > 0:
            self.chunks.append(boxes)

    def pop(self, k: int) -> Boxes | None:
        """Up to ``k`` boxes from the top (mixed parent-bound availability is stripped)."""
        taken: list[Boxes] = []
        need = int(k)
        while need > 0 and self.chunks:
            c = self.chunks[-1]
            if len(c) <= need:
                taken.append(self.chunks.pop())
                need -= len(c)
            else:
                cut = len(c) - need
                idx_keep = torch.arange(cut, device=c.lo.device)
                idx_take = torch.arange(cut, len(c), device=c.lo.device)
                taken.append(c.select(idx_take))
                self.chunks[-1] = c.select(idx_keep)
                need = 0
        if not taken:
            return None
        if len({t.inter is None for t in taken}) > 1:
            taken = [t.strip() for t in taken]
        return Boxes.cat(taken)

    def volume(self) -> float:
        return sum(c.volume() for c in self.chunks)

    def all(self) -> Boxes | None:
        if not self.chunks:
            return None
        return Boxes.cat([c.strip() for c in self.chunks])
