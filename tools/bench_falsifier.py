#!/usr/bin/env python3
"""How low a level the PGD falsifier proves false, with and without its refinement.

For each spec, :func:`lyapverify.attack.falsified_level` runs twice on the same seeds:
``baseline`` is the search phase alone on the plain violation (``relative=False,
refine=0``, without the refinement rounds), ``default`` is :func:`find_counterexamples` as it
ships (relative score, 4 refinement rounds). A lower falsified level is a better falsifier:
every level above it is false, with a float64-confirmed witness. Prints both levels, their
ratio and the seconds of each.

usage: python tools/bench_falsifier.py SPEC [SPEC ...] [--starts 16384] [--steps 100]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify.attack import falsified_level  # noqa: E402
from lyapverify.problem import problem_from_spec  # noqa: E402
from lyapverify.spec import load_spec  # noqa: E402

VARIANTS = {"baseline": {"relative": False, "refine": 0.0}, "default": {}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="+", type=Path)
    ap.add_argument("--starts", type=int, default=16384)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rtol", type=float, default=0.005)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    print(
        f"{'spec':32s} {'baseline':>10s} {'default':>10s} {'ratio':>7s} {'s base':>7s} {'s def':>7s}"
    )
    for path in a.specs:
        spec = load_spec(path)
        problem = problem_from_spec(spec.model, base_dir=path.resolve().parent)
        levels, secs = {}, {}
        for name, kw in VARIANTS.items():
            t0 = time.perf_counter()
            ls = falsified_level(problem, rtol=a.rtol, n_starts=a.starts, steps=a.steps, **kw)
            levels[name], secs[name] = ls.falsified, time.perf_counter() - t0
        b, d = levels["baseline"], levels["default"]
        ratio = f"{d / b:.4f}" if b and d else "-"
        fmt = lambda v: f"{v:.4f}" if v is not None else "none"  # noqa: E731
        print(
            f"{path.name:32s} {fmt(b):>10s} {fmt(d):>10s} {ratio:>7s} "
            f"{secs['baseline']:7.1f} {secs['default']:7.1f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
