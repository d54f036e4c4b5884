#!/usr/bin/env python3
"""Cost of one ``find_counterexamples`` call (the PGD falsifier) on the pendulum.

Prints seconds per call for 4,096 starts x 50 sign-gradient steps (the defaults), one torch
thread, float32, on: the Appendix F networks (controller 2-8-8-8-1, V = |phi(x) - phi(0)| +
||(eps I + R^T R) x||_1 with phi 2-16-16-8-1, untrained, seeded) for M = 1 and M = 3, and the
LQR reference pair of ``specs/pendulum_lqr_M3.yaml`` (M = 3). Median of ``--repeat`` calls after
one warm-up call, for the default call and for the search phase alone (``relative=False,
refine=0``, without the refinement rounds), with their ratio.

usage: python tools/bench_attack.py [--repeat 5] [--device cpu|cuda] [--starts 4096] [--steps 50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify import nets  # noqa: E402
from lyapverify.attack import find_counterexamples  # noqa: E402
from lyapverify.problem import VerificationProblem, problem_from_spec  # noqa: E402
from lyapverify.spec import load_spec  # noqa: E402
from lyapverify.systems import get_system  # noqa: E402

SIGMA = {1: (1.0,), 3: (0.3, 1.5, 1.2)}


def appendix_f_problem(M: int) -> VerificationProblem:
    torch.manual_seed(0)
    s = get_system("pendulum")
    return VerificationProblem(
        s,
        nets.appendix_f_controller(s),
        nets.appendix_f_lyapunov(s),
        M,
        SIGMA[M],
        0.001,
        s.domain_lower.clone(),
        s.domain_upper.clone(),
        origin_box=0.012,
        rho=100.0,
    )


# the search phase alone (no relative score, no refinement)
BASELINE = {"relative": False, "refine": 0.0}


def timed(problem, device, starts, steps, repeat, **kw) -> tuple[float, int]:
    p = problem.to(device)
    find_counterexamples(p, n_starts=starts, steps=steps, seed=0, **kw)  # warm-up
    if device == "cuda":
        torch.cuda.synchronize()
    ts, k = [], 0
    for r in range(repeat):
        t0 = time.perf_counter()
        ce = find_counterexamples(p, n_starts=starts, steps=steps, seed=r + 1, **kw)
        if device == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
        k = len(ce)
    return statistics.median(ts), k


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--starts", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=50)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = [(f"Appendix F nets, M={M}", appendix_f_problem(M)) for M in (1, 3)]
    rows.append(
        (
            "LQR reference pair (linear ctrl, quadratic V), M=3",
            problem_from_spec(load_spec(REPO / "specs/pendulum_lqr_M3.yaml").model),
        )
    )
    print(
        f"find_counterexamples: {args.starts} starts x {args.steps} steps, device {args.device}, "
        f"torch threads {torch.get_num_threads()}, median of {args.repeat}"
    )
    for name, prob in rows:
        base, kb = timed(prob, args.device, args.starts, args.steps, args.repeat, **BASELINE)
        sec, k = timed(prob, args.device, args.starts, args.steps, args.repeat)
        print(
            f"  {name:45s} {sec * 1000:8.1f} ms/call ({k} counterexamples in the last call); "
            f"search phase alone {base * 1000:.1f} ms ({kb}), ratio {sec / base:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
