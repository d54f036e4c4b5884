#!/usr/bin/env python3
"""Figures 6 and 7: certified ROAs {V <= rho} of the jointly trained models for M = 1, 2, 3,
overlaid (pendulum: ``docs/figures/fig6_pendulum_roa.png``; path tracking:
``docs/figures/fig7_path_tracking_roa.png``).

Each curve is the boundary of {x in X : V(x) <= rho} of ``specs/<system>_M<M>.yaml`` (its
ONNX certificate and its level rho, as verified by ``tools/reproduce_table3.py``); the
legend gives the Monte Carlo volume (10^6 samples) of each set.

usage: python tools/fig_certified_roas.py [--systems pendulum path_tracking] [--grid 400]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FIG = {"pendulum": "fig6_pendulum_roa.png", "path_tracking": "fig7_path_tracking_roa.png"}
TITLE = {
    "pendulum": "Certified ROAs, inverted pendulum",
    "path_tracking": "Certified ROAs, path tracking",
}
COLORS = {1: "#1f77b4", 2: "#ff7f0e", 3: "#2ca02c"}


def draw(system: str, Ms: list[int], grid: int, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from lyapverify.problem import problem_from_spec
    from lyapverify.roa import roa_volume
    from lyapverify.spec import load_spec

    fig, ax = plt.subplots(figsize=(5.6, 5.2))
    handles = []
    lo = up = None
    for M in Ms:
        spec = REPO / "specs" / f"{system}_M{M}.yaml"
        if not spec.is_file():
            print(f"  {spec.name}: missing, skipped")
            continue
        vs = load_spec(spec).model
        p = problem_from_spec(vs)
        rho = vs.rho_value
        lo, up = p.lower.double(), p.upper.double()
        a = torch.linspace(float(lo[0]), float(up[0]), grid)
        b = torch.linspace(float(lo[1]), float(up[1]), grid)
        A, B = torch.meshgrid(a, b, indexing="xy")
        with torch.no_grad():
            Z = p.lyapunov(torch.stack([A.reshape(-1), B.reshape(-1)], 1)).reshape(grid, grid)
        vol = roa_volume(p.lyapunov, p.lower, p.upper, rho, samples=10**6, trials=1)["volume"]
        ax.contourf(
            A.numpy(),
            B.numpy(),
            (Z <= rho).double().numpy(),
            levels=[0.5, 1.5],
            colors=[COLORS.get(M, "k")],
            alpha=0.12,
        )
        ax.contour(
            A.numpy(),
            B.numpy(),
            Z.numpy(),
            levels=[rho],
            colors=[COLORS.get(M, "k")],
            linewidths=1.8,
        )
        handles.append(
            Line2D([0], [0], color=COLORS.get(M, "k"), lw=2, label=f"M = {M}: volume {vol:.1f}")
        )
    if lo is None:
        plt.close(fig)
        return None
    names = p.state_names()
    ax.set_xlim(float(lo[0]), float(up[0]))
    ax.set_ylim(float(lo[1]), float(up[1]))
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    dom = float(np.prod((up - lo).numpy()))
    ax.set_title(f"{TITLE.get(system, system)} (X volume {dom:g})")
    ax.legend(handles=handles, loc="upper right", fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["pendulum", "path_tracking"])
    ap.add_argument("--M", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--grid", type=int, default=400)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "figures")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for s in args.systems:
        path = draw(s, args.M, args.grid, args.out / FIG.get(s, f"{s}_roa.png"))
        print(f"{s}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
