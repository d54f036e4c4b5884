#!/usr/bin/env python3
"""Leaf bookkeeping of the BaB loop on a large tree: the shipped BaBState against the earlier
scheme, same run.

    python tools/bench_bab_leaves.py [--leaves 5000000] [--per-iteration 2000]
                                     [--iterations 128] [--K 38] [--json OUT]

Every iteration of :meth:`lyapverify.bab.BranchAndBound.run` stores the boxes it proved
(:meth:`BaBState.add_leaves`) and reads the proven volume for the progress bar
(:meth:`BaBState.proven_volume`). The benchmark starts from a tree of ``--leaves`` proven
leaves (K rows each: ``K = 38`` is the quadrotor at M = 3, 2 + 2 M n) and times
``--iterations`` such steps of ``--per-iteration`` new leaves each:

- *shipped*: the running volume sum and binary-counter chunk merging;
- *baseline*: the scheme before it, re-created here: the volume summed over every leaf on
  every iteration, and all chunks merged into one whenever more than 64 had gathered.

Prints seconds per iteration for both and the ratio baseline / shipped. Both end with the
same proven volume (checked, relative 1e-9) and the same leaf count.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lyapverify.bab import BaBState, Boxes  # noqa: E402


def random_boxes(B: int, n: int, K: int, g: torch.Generator) -> Boxes:
    """``B`` disjoint-looking boxes of width <= 1e-3 (float32), bounds ``[B, K]``."""
    lo = torch.rand(B, n, generator=g)
    up = lo + 1e-3 * torch.rand(B, n, generator=g)
    lb = torch.rand(B, K, generator=g)
    return Boxes(lo, up, lb, torch.ones(B, K, dtype=torch.float64))


class BaselineLeaves:
    """The earlier scheme: a plain list, merged into one chunk past 64; volume summed anew."""

    def __init__(self, first: Boxes):
        self.parts = [first]

    def add(self, boxes: Boxes) -> None:
        self.parts.append(boxes.strip())
        if len(self.parts) > 64:
            self.parts = [Boxes.cat(self.parts)]

    def volume(self) -> float:
        return sum(b.volume() for b in self.parts)

    def count(self) -> int:
        return sum(len(b) for b in self.parts)


def run(args) -> dict:
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    n, K = 6, int(args.K)
    base_tree = random_boxes(int(args.leaves), n, K, g)
    steps = [random_boxes(int(args.per_iteration), n, K, g) for _ in range(int(args.iterations))]

    st = BaBState(n, K, torch.float32, "cpu")
    st.add_leaves(torch.float32, base_tree)
    st.proven_volume()
    t0 = time.perf_counter()
    for b in steps:
        st.add_leaves(torch.float32, b)
        v_new = st.proven_volume()
    t_new = (time.perf_counter() - t0) / len(steps)

    old = BaselineLeaves(base_tree)
    t0 = time.perf_counter()
    for b in steps:
        old.add(b)
        v_old = old.volume()
    t_old = (time.perf_counter() - t0) / len(steps)

    if abs(v_new - v_old) > 1e-9 * abs(v_old) or st.leaf_count() != old.count():
        raise SystemExit(f"mismatch: volume {v_new!r} vs {v_old!r}")
    return {
        "leaves": st.leaf_count(),
        "K": K,
        "iterations": len(steps),
        "shipped_s_per_iteration": t_new,
        "baseline_s_per_iteration": t_old,
        "ratio": t_old / t_new,
        "chunks": len(st.leaves[torch.float32]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--leaves", type=int, default=5_000_000)
    ap.add_argument("--per-iteration", type=int, default=2000)
    ap.add_argument("--iterations", type=int, default=128)
    ap.add_argument("--K", type=int, default=38)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    for name in ("leaves", "per_iteration", "iterations", "K"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: expected a positive integer")
    r = run(a)
    print(
        f"{r['leaves']} leaves, K = {r['K']}, {r['iterations']} iterations: "
        f"shipped {r['shipped_s_per_iteration'] * 1e3:.1f} ms/iteration ({r['chunks']} chunks), "
        f"baseline {r['baseline_s_per_iteration'] * 1e3:.1f} ms/iteration, "
        f"baseline / shipped {r['ratio']:.1f}x"
    )
    if a.json:
        a.json.write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
