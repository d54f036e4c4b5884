"""The training set D and the candidate states of the region loss (§6).

- :class:`Dataset`: uniform samples of X minus the origin box plus a buffer of PGD
  counterexamples (``find_counterexamples`` and the verifier's) that grows as they are
  found, up to a capacity (oldest dropped first).
- :func:`boundary_samples`: uniform samples on the faces of X.
- :func:`minimise_on_boundary`: PGD minimisers of V on the faces of X (the region loss's
  "PGD to minimise V" candidates).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from lyapverify.attack import sample_region


class Dataset:
    """``base: [N0, n]`` (fixed uniform samples) and ``extra: [E, n]`` (counterexamples)."""

    def __init__(self, base: torch.Tensor, capacity: int):
        self.base = base.detach().clone()
        self.extra = base.new_zeros(0, base.shape[1])
        self.capacity = int(capacity)
        self.added = 0  # counterexamples ever added

    def __len__(self) -> int:
        return int(self.base.shape[0] + self.extra.shape[0])

    def add(self, x: torch.Tensor) -> int:
        """Append counterexamples ``x: [K, n]``; keep the newest ``capacity``. Returns K."""
        x = x.detach().reshape(-1, self.base.shape[1]).to(self.base)
        if x.shape[0] == 0:
            return 0
        self.extra = (
            torch.cat([self.extra, x])[-self.capacity :] if self.capacity > 0 else self.extra
        )
        self.added += int(x.shape[0])
        return int(x.shape[0])

    def all(self) -> torch.Tensor:
        return torch.cat([self.base, self.extra])

    def sample(self, k: int, g: torch.Generator, extra_share: float = 0.5) -> torch.Tensor:
        """``k`` states: ``extra_share`` of them from the counterexamples (when there are
        any), the rest from the uniform base; with replacement, seeded by ``g``."""
        E = self.extra.shape[0]
        ke = min(int(round(k * extra_share)), k) if E > 0 else 0
        kb = k - ke
        ib = torch.randint(0, self.base.shape[0], (kb,), generator=g, device=g.device)
        parts = [self.base[ib.to(self.base.device)]]
        if ke > 0:
            ie = torch.randint(0, E, (ke,), generator=g, device=g.device)
            parts.append(self.extra[ie.to(self.base.device)])
        return torch.cat(parts)

    def state_dict(self) -> dict:
        return {
            "base": self.base,
            "extra": self.extra,
            "capacity": self.capacity,
            "added": self.added,
        }

    @classmethod
    def from_state_dict(cls, d: dict) -> Dataset:
        ds = cls(d["base"], int(d["capacity"]))
        ds.extra = d["extra"].clone()
        ds.added = int(d["added"])
        return ds


def near_origin_samples(
    k: int,
    lower: torch.Tensor,
    upper: torch.Tensor,
    hole: float,
    center: torch.Tensor,
    g: torch.Generator,
) -> torch.Tensor:
    """``k`` states at log-uniform distances from ``center``: ``center + s z (up - lo) / 2``
    with ``z`` uniform in ``[-1, 1]^n`` and ``log s`` uniform down to the hole's scale; kept
    in X and outside the open hole (projected onto its surface)."""
    from lyapverify.attack import project_out_of_hole

    n = lower.numel()
    half = (upper - lower) / 2
    smin = max(float(hole) / float(half.min()), 1e-4)
    u = torch.rand(k, 1, generator=g, device=g.device, dtype=lower.dtype).to(lower.device)
    s = torch.exp(u * math.log(smin))  # in [smin, 1]
    z = 2 * torch.rand(k, n, generator=g, device=g.device, dtype=lower.dtype).to(lower.device) - 1
    x = center + s * z * half
    x = torch.minimum(torch.maximum(x, lower), upper)
    x = project_out_of_hole(x, center, float(hole))
    return torch.minimum(torch.maximum(x, lower), upper)


def uniform_dataset(
    n_samples: int,
    lower: torch.Tensor,
    upper: torch.Tensor,
    hole: float,
    center: torch.Tensor,
    g: torch.Generator,
    capacity: int,
    near_origin: float = 0.0,
) -> Dataset:
    """D's base: ``n_samples`` states, a ``near_origin`` share of them from
    :func:`near_origin_samples`, the rest uniform in X minus the hole."""
    k_near = int(round(float(near_origin) * int(n_samples)))
    parts = [sample_region(int(n_samples) - k_near, lower, upper, hole, center, g)]
    if k_near > 0:
        parts.append(near_origin_samples(k_near, lower, upper, hole, center, g))
    return Dataset(torch.cat(parts), capacity)


def boundary_samples(
    k: int, lower: torch.Tensor, upper: torch.Tensor, g: torch.Generator
) -> torch.Tensor:
    """``k`` uniform samples on the boundary of the box ``[lower, upper]``: ``[k, n]``.

    A face (dimension j, side lower/upper) is picked with probability proportional to its
    area; the other coordinates are uniform on it.
    """
    n = lower.numel()
    widths = upper - lower
    area = torch.stack([widths.prod() / widths[j] for j in range(n)])  # face area per dim
    p = torch.cat([area, area]) / (2 * area.sum())
    u = torch.rand(k, generator=g, device=g.device, dtype=lower.dtype).to(lower.device)
    faces = torch.searchsorted(torch.cumsum(p, 0), u).clamp(max=2 * n - 1)
    x = lower + widths * torch.rand(k, n, generator=g, device=g.device, dtype=lower.dtype)
    dim = faces % n
    upper_side = faces >= n
    val = torch.where(upper_side, upper[dim], lower[dim])
    x[torch.arange(k, device=lower.device), dim] = val
    return x


def minimise_on_boundary(
    V: nn.Module,
    x0: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    steps: int = 20,
) -> torch.Tensor:
    """Sign-gradient descent on V from boundary points ``x0: [k, n]``, staying on each point's face.

    The coordinate that lies on a face of X is held there; the others move within X.
    Returns the minimisers ``[k, n]`` (detached).
    """
    on_lo = (x0 - lower).abs() <= 1e-9 * (upper - lower)
    on_up = (upper - x0).abs() <= 1e-9 * (upper - lower)
    fixed = on_lo | on_up
    x = x0.detach().clone()
    step0 = (upper - lower) / 16.0
    for k in range(int(steps)):
        xg = x.requires_grad_(True)
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(V(xg).sum(), xg)
        with torch.no_grad():
            lr = step0 * (0.1 ** (k / max(int(steps) - 1, 1)))
            x = x - lr * torch.sign(grad) * (~fixed)
            x = torch.minimum(torch.maximum(x, lower), upper)
    return x.detach()
