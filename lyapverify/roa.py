"""The certified region of attraction: Monte Carlo volume of {x in X : V(x) <= rho}, and a plot.

:func:`roa_volume` samples ``samples`` points uniformly in X for each of ``trials`` seeds
(``seed, seed+1, ...``) and reports mean +- std of ``fraction * vol(X)`` (§6 Evaluation:
10^6 samples, 10 seeds). :func:`plot_certified_set` draws {V <= rho} over a 2-D X with a
few simulated closed-loop trajectories.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm


def roa_volume(
    V: Callable[[torch.Tensor], torch.Tensor],
    lower: Any,
    upper: Any,
    rho: float,
    samples: int = 10**6,
    trials: int = 10,
    seed: int = 0,
    batch: int = 2**17,
    device: Any = None,
    dtype: torch.dtype | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """``{volume, std, fraction, domain_volume, samples, trials, seed, dtype}``.

    ``V: [B, n] -> [B, 1]``; ``lower``, ``upper``: ``[n]``. ``volume`` is the mean over trials
    of ``fraction_t * vol(X)``, ``std`` their sample standard deviation (0 for one trial),
    ``fraction`` the mean fraction. Trial ``t`` draws from ``torch.Generator`` seeded
    ``seed + t`` on ``device`` (default: V's device, else CPU), in batches of ``batch``.
    """
    if dtype is None:
        dtype = _module_dtype(V)
    if device is None:
        device = _module_device(V)
    lo = torch.as_tensor(lower, dtype=dtype).reshape(-1).to(device)
    up = torch.as_tensor(upper, dtype=dtype).reshape(-1).to(device)
    n = lo.numel()
    dom = float(np.prod((up - lo).double().cpu().numpy()))
    fractions = []
    bar = tqdm(
        total=int(trials) * int(samples),
        disable=not progress,
        desc="ROA volume",
        unit="pt",
        unit_scale=True,
        leave=False,
    )
    with torch.no_grad():
        for t in range(int(trials)):
            g = torch.Generator(device=device)
            g.manual_seed(int(seed) + t)
            inside, done = 0, 0
            while done < samples:
                b = min(int(batch), int(samples) - done)
                x = lo + (up - lo) * torch.rand(b, n, generator=g, device=device, dtype=dtype)
                inside += int((V(x).reshape(-1) <= rho).sum())
                done += b
                bar.update(b)
            fractions.append(inside / samples)
    bar.close()
    fr = np.asarray(fractions, dtype=np.float64)
    vols = fr * dom
    return {
        "volume": float(vols.mean()),
        "std": float(vols.std(ddof=1)) if len(vols) > 1 else 0.0,
        "fraction": float(fr.mean()),
        "domain_volume": dom,
        "samples": int(samples),
        "trials": int(trials),
        "seed": int(seed),
        "dtype": str(dtype).replace("torch.", ""),
    }


def _module_dtype(V: Any) -> torch.dtype:
    if isinstance(V, torch.nn.Module):
        for t in list(V.parameters()) + list(V.buffers()):
            if t.is_floating_point():
                return t.dtype
    return torch.get_default_dtype()


def _module_device(V: Any) -> torch.device:
    if isinstance(V, torch.nn.Module):
        for t in list(V.parameters()) + list(V.buffers()):
            return t.device
    return torch.device("cpu")


def simulate(
    closed_loop: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor, steps: int
) -> torch.Tensor:
    """``x0: [B, n] -> [B, steps + 1, n]`` (x0 first)."""
    xs = [x0]
    with torch.no_grad():
        for _ in range(int(steps)):
            xs.append(closed_loop(xs[-1]))
    return torch.stack(xs, dim=1)


def plot_certified_set(
    V: Callable[[torch.Tensor], torch.Tensor],
    lower: Any,
    upper: Any,
    rho: float,
    path: str | Path,
    *,
    closed_loop: Callable[[torch.Tensor], torch.Tensor] | None = None,
    trajectories: int = 8,
    steps: int = 200,
    grid: int = 300,
    origin_box: float = 0.0,
    state_names: Sequence[str] = ("x0", "x1"),
    title: str | None = None,
    seed: int = 0,
) -> Path:
    """PNG of {V <= rho} over a 2-D X (shaded, with its boundary) plus closed-loop
    trajectories started at random points of the set; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dtype, device = _module_dtype(V), _module_device(V)
    lo = torch.as_tensor(lower, dtype=dtype).reshape(-1).to(device)
    up = torch.as_tensor(upper, dtype=dtype).reshape(-1).to(device)
    if lo.numel() != 2:
        raise ValueError(f"plot_certified_set draws 2-D systems, this one has {lo.numel()} states")
    g0 = torch.linspace(0, 1, grid, dtype=dtype, device=device)
    a = lo[0] + (up[0] - lo[0]) * g0
    b = lo[1] + (up[1] - lo[1]) * g0
    A, B = torch.meshgrid(a, b, indexing="xy")
    with torch.no_grad():
        Z = V(torch.stack([A.reshape(-1), B.reshape(-1)], dim=1)).reshape(grid, grid)
    A, B, Z = (t.double().cpu().numpy() for t in (A, B, Z))
    fig, ax = plt.subplots(figsize=(5.5, 5))
    inside = (Z <= rho).astype(float)
    ax.contourf(A, B, inside, levels=[0.5, 1.5], colors=["#9ecae1"], alpha=0.8)
    if np.any(Z <= rho) and np.any(Z > rho):
        ax.contour(A, B, Z, levels=[rho], colors=["#08519c"], linewidths=1.5)
    if origin_box > 0:
        h = origin_box
        ax.add_patch(plt.Rectangle((-h, -h), 2 * h, 2 * h, fill=False, ec="k", lw=0.8))
    if closed_loop is not None and trajectories > 0:
        g = torch.Generator(device=device)
        g.manual_seed(int(seed))
        cand = lo + (up - lo) * torch.rand(20000, 2, generator=g, device=device, dtype=dtype)
        with torch.no_grad():
            cand = cand[V(cand).reshape(-1) <= rho]
        if cand.shape[0] > 0:
            x0 = cand[: int(trajectories)]
            traj = simulate(closed_loop, x0, steps).double().cpu().numpy()
            for tr in traj:
                ax.plot(tr[:, 0], tr[:, 1], "-", color="#d94801", lw=0.9)
                ax.plot(tr[0, 0], tr[0, 1], "o", color="#d94801", ms=3)
    ax.set_xlim(float(lo[0]), float(up[0]))
    ax.set_ylim(float(lo[1]), float(up[1]))
    ax.set_xlabel(state_names[0])
    ax.set_ylabel(state_names[1])
    ax.set_title(title or f"certified set {{V <= {rho:.4g}}}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def ellipse_area(P: Any, rho: float) -> float:
    """Area of {x in R^2 : x^T P x <= rho} = pi rho / sqrt(det P) (for tests and checks)."""
    P = np.asarray(P, dtype=np.float64)
    return float(math.pi * rho / math.sqrt(np.linalg.det(P)))
