#!/usr/bin/env python
"""Benchmark of the bound engine: boxes/second and tightness per graph and method.

    python tools/bench_bounds.py                      # all graphs, all methods
    python tools/bench_bounds.py --graphs pendulum_M1 --methods crown --batches 1 256

For each graph and method it prints boxes per second at batch 1, 256 and 65,536 (one torch
thread; the fastest of a few repeats, wall clock) and the mean gap between the bounds and the
sampled extremes at batch 256: mean over boxes and outputs of ((min_sampled - lb) +
(ub - max_sampled)) / 2 (smaller is tighter; 0 is impossible to beat with sampling).

alpha-CROWN at batch 65,536 would take tens of minutes on a shared 2-core machine; it is
measured on as many 1,024-box chunks of the 65,536-box batch as fit in ``--budget`` seconds
(alpha-CROWN is chunked at 1,024 boxes anyway, so the per-box cost is flat) and marked ``*``.

Graphs (random weights, built here from plain torch modules, see lyapverify/bounds/examples.py):
  pendulum_M1 / pendulum_M3: outputs [F, x_{k+1..k+M}], sigma = (0.3, 1.5, 1.2) for M = 3,
      controller 2-8-8-8-1 LeakyReLU clamped to +-6, V = |phi(x) - phi(0)| + 0.01 |x|^2,
      Appendix F pendulum; boxes: random sub-boxes of [-12, 12]^2.
  path_tracking: quadratic V, external cases' path-tracking dynamics, boxes in [-3, 3]^2.
  tanh_bilinear: tanh/sigmoid layers with products of bounded tensors, boxes in [-2, 2]^3.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lyapverify.bounds import BoundedGraph  # noqa: E402
from lyapverify.bounds.examples import (  # noqa: E402
    PathTrackingQuadratic,
    PendulumDecrease,
    TanhBilinear,
    random_boxes,
)
from lyapverify.bounds.testing import sample_box  # noqa: E402

GRAPHS = {
    "pendulum_M1": (lambda: PendulumDecrease(M=1), 2, -12.0, 12.0),
    "pendulum_M3": (lambda: PendulumDecrease(M=3, sigma=(0.3, 1.5, 1.2)), 2, -12.0, 12.0),
    "path_tracking": (lambda: PathTrackingQuadratic(), 2, -3.0, 3.0),
    "tanh_bilinear": (lambda: TanhBilinear(), 3, -2.0, 2.0),
}
METHODS = ["ibp", "crown", "alpha-crown"]
# auto-LiRPA 0.7.1, one thread, 256 random boxes (from the issue; not runnable here)
AUTO_LIRPA = {
    ("pendulum_M1", "crown"): "~0.1 s",
    ("pendulum_M1", "alpha-crown"): "~7 s",
    ("pendulum_M3", "crown"): "~0.3 s",
    ("pendulum_M3", "alpha-crown"): "~36 s",
}


CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}


def _time(fn, repeats: int, budget: float, clock) -> float:
    """Fastest time of ``repeats`` calls (fewer when they exceed ``budget``)."""
    best = float("inf")
    t_total = 0.0
    for _ in range(repeats):
        t0 = clock()
        fn()
        dt = clock() - t0
        best = min(best, dt)
        t_total += dt
        if t_total > budget:
            break
    return best


def _cuda_wall(device):
    def clock():
        torch.cuda.synchronize(device)
        return time.perf_counter()

    return clock


def bench_graph(name, methods, batches, args, out_rows):
    make, n, lo, hi = GRAPHS[name]
    torch.manual_seed(0)
    mod = make().to(args.dtype)
    bg = BoundedGraph(mod, input_shapes=(n,), dtype=args.dtype, device=args.device)
    kw_alpha = dict(alpha_iterations=args.alpha_iterations)
    for m in methods:
        kw = kw_alpha if m == "alpha-crown" else {}
        row = {"graph": name, "method": m}
        for B in batches:
            xl, xu = random_boxes(B, n, lo, hi, seed=B, dtype=args.dtype)
            xl, xu = xl.to(args.device), xu.to(args.device)
            star = ""
            with torch.no_grad():
                if m == "alpha-crown" and B > 4096:
                    # as many 1024-box chunks of the big batch as fit in the budget
                    done, t0 = 0, args.clock()
                    while done < B and (done == 0 or args.clock() - t0 < args.budget):
                        sl = slice(done, done + 1024)
                        bg.bound(xl[sl], xu[sl], method=m, **kw)
                        done += 1024
                    dt = (args.clock() - t0) / done * B
                    star = "*" if done < B else ""
                else:
                    bg.bound(xl[: min(B, 8)], xu[: min(B, 8)], method=m, **kw)  # warm up
                    reps = 1 if B >= 65536 or (m == "alpha-crown" and B > 1) else args.repeats
                    call = lambda xl=xl, xu=xu, m=m, kw=kw: bg.bound(xl, xu, method=m, **kw)  # noqa: E731
                    dt = _time(call, reps, args.budget, args.clock)
            row[B] = (B / dt, star, dt)
            if B == 256:
                row["gap"] = _gap(bg, xl, xu, m, kw, args.samples)
        out_rows.append(row)
        _print_row(row, batches)


def _gap(bg, xl, xu, method, kw, samples):
    with torch.no_grad():
        r = bg.bound(xl, xu, method=method, **kw)
        P = sample_box(xl, xu, samples, seed=1)
        B, Np, n = P.shape
        y = bg.forward(P.reshape(B * Np, n)).reshape(B, Np, -1)
    gap = ((y.min(1).values - r.lb) + (r.ub - y.max(1).values)) / 2
    assert bool((y.min(1).values >= r.lb - 1e-3 * (1 + y.abs().max())).all()), "unsound bound"
    return float(gap.mean())


def _fmt_rate(v):
    rate, star, _dt = v
    return f"{rate:,.0f}{star}" if rate >= 10 else f"{rate:.2g}{star}"


def _print_row(row, batches):
    cells = [f"{row['graph']:<14}", f"{row['method']:<12}"]
    for B in batches:
        cells.append(f"{_fmt_rate(row[B]):>12}" if B in row else f"{'-':>12}")
    cells.append(f"{row.get('gap', float('nan')):>10.4g}")
    t256 = row.get(256)
    cells.append(f"{t256[2]:>9.3f}" if t256 else f"{'-':>9}")
    cells.append(f"{AUTO_LIRPA.get((row['graph'], row['method']), ''):>10}")
    print("  ".join(cells), flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--graphs", nargs="*", default=list(GRAPHS), choices=list(GRAPHS))
    p.add_argument("--methods", nargs="*", default=METHODS, choices=METHODS)
    p.add_argument("--batches", nargs="*", type=int, default=[1, 256, 65536])
    p.add_argument("--alpha-iterations", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--samples", type=int, default=256, help="sampled points per box for the gap")
    p.add_argument("--budget", type=float, default=60.0, help="seconds per measurement, about")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument(
        "--clock",
        default="cpu",
        choices=list(CLOCK),
        help="cpu: process CPU time (robust on a shared machine); wall: wall clock",
    )
    args = p.parse_args(argv)
    clock_name = args.clock
    args.clock = CLOCK[args.clock]
    if args.device != "cpu":
        clock_name = "wall"
        args.clock = _cuda_wall(args.device)
    args.dtype = getattr(torch, args.dtype)
    torch.set_num_threads(args.threads)
    print(
        f"# bound engine benchmark: torch {torch.__version__}, {args.threads} thread(s), "
        f"device {args.device}, {str(args.dtype).replace('torch.', '')}, "
        f"alpha-CROWN {args.alpha_iterations} iterations, {clock_name} clock"
    )
    head = [f"{'graph':<14}", f"{'method':<12}"]
    head += [f"{'B=' + str(B) + ' box/s':>12}" for B in args.batches]
    head += [f"{'gap@256':>10}", f"{'s@256':>9}", f"{'autoLiRPA':>10}"]
    print("  ".join(head))
    rows: list = []
    for g in args.graphs:
        bench_graph(g, args.methods, args.batches, args, rows)
    print(
        f"# box/s: boxes per second ({clock_name} time, best of repeats); * = measured on part of"
    )
    print("#   the 65,536-box batch (chunks of 1,024) within --budget; s@256: seconds per call")
    print("#   at 256 boxes; autoLiRPA: auto-LiRPA 0.7.1 at 256 boxes, one thread (issue 3).")
    return rows


if __name__ == "__main__":
    main()
