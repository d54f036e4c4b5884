#!/usr/bin/env python3
"""Grid search over the step weights sigma of the M-step condition (Remark 6.3).

The weights stay fixed during training; this script picks them. For every sigma on a grid
of the simplex ``sum sigma_i = M`` (``sigma_i >= --min``, step ``--step``) it scores:

- ``--mode init`` (default, seconds per sigma): the synthesis initialisation of the spec
  (LQR gain searched by Nelder-Mead, its closed-loop quadratic certificate) and the Monte
  Carlo volume of its largest sampled-clean sublevel set;
- ``--mode fixed``: the models of a ``task: verify`` spec (``--spec``), largest sampled-clean
  level of their V for each sigma (no retraining);
- ``--mode train``: a short synthesis run per sigma (``--steps``, the partition check at the
  end) -- minutes per sigma; the certified volume.

usage:
  python tools/grid_sigma.py specs/synthesize_path_tracking_M2.yaml [--step 0.2] [--top 10]
  python tools/grid_sigma.py specs/pendulum_M3.yaml --mode fixed
  python tools/grid_sigma.py specs/synthesize_pendulum_M2.yaml --mode train --steps 150
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def simplex_grid(M: int, step: float, smin: float) -> list[tuple[float, ...]]:
    """Weights with ``sum = M``, each ``>= smin``, on a grid of ``step`` (rounded to 1e-9)."""
    if M == 1:
        return [(1.0,)]
    k = int(round((M - M * smin) / step))
    out = []
    for parts in itertools.product(range(k + 1), repeat=M - 1):
        if sum(parts) > k:
            continue
        w = [smin + p * step for p in parts]
        last = M - sum(w)
        if last < smin - 1e-9:
            continue
        out.append(tuple(round(v, 9) for v in [*w, last]))
    return out


def score_init(spec, sigma, samples: int, seed: int) -> dict:
    from lyapverify.lqr import dlqr
    from lyapverify.synthesis.models import (
        clean_volume,
        closed_loop_lyapunov,
        linearise,
        search_gain,
    )

    system = spec.system.build()
    lo, up = _domain(spec, system)
    A, B = linearise(system)
    n, m = B.shape
    Q = _mat(spec.init.Q, n)
    R = _mat(spec.init.R, m)
    K0 = (
        np.asarray(spec.init.K, float)
        if spec.init.K is not None
        else dlqr(A, B, Q, R, method="scipy")[0]
    )
    g = torch.Generator().manual_seed(seed)
    K, _ = search_gain(
        system,
        A,
        B,
        K0,
        Q,
        R,
        len(sigma),
        sigma,
        spec.alpha_value_train,
        lo,
        up,
        samples,
        max(spec.init.search_iters, 100),
        g,
    )
    P = closed_loop_lyapunov(A, B, K, Q + K.T @ R @ K)
    x = lo + (up - lo) * torch.rand(samples, lo.numel(), generator=g)
    frac, level = clean_volume(system, K, P, len(sigma), sigma, spec.condition.alpha, lo, up, x)
    return {"volume": frac * float(torch.prod(up - lo)), "level": level}


def score_fixed(vspec, sigma, samples: int, seed: int) -> dict:
    from lyapverify.problem import problem_from_spec
    from lyapverify.unroll import UnrolledCondition

    p = problem_from_spec(vspec)
    cond = UnrolledCondition(
        p.system, p.controller, p.lyapunov, len(sigma), sigma, p.alpha, p.lower, p.upper
    )
    g = torch.Generator().manual_seed(seed)
    x = p.lower + (p.upper - p.lower) * torch.rand(samples, p.n, generator=g)
    x = x[(x - p.x_eq).abs().max(dim=1).values >= p.origin_box]
    with torch.no_grad():
        y = cond(x)
        v = p.lyapunov(x).reshape(-1)
    fail = (-y[:, :-1]).max(dim=1).values > 0
    level = float(v[fail].min()) if bool(fail.any()) else math.inf
    return {"volume": float((v < level).double().mean()) * p.domain_volume, "level": level}


def score_train(spec_path: Path, sigma, steps: int, seed: int, out: Path) -> dict:
    from lyapverify.spec import load_spec
    from lyapverify.synthesis.runner import build, synthesize

    loaded = load_spec(spec_path)
    s = loaded.model
    cond = s.condition.model_copy(update={"M": len(sigma), "sigma": list(sigma)})
    train = s.train.model_copy(update={"steps": steps, "retrain_steps": max(steps // 4, 1)})
    loop = s.loop.model_copy(update={"rounds": 1})
    s = s.model_copy(update={"condition": cond, "train": train, "loop": loop})
    syn = build(s, seed)
    res = synthesize(syn)
    best = res["best"]
    return {
        "volume": None if best is None else best["volume"],
        "rho": None if best is None else best["rho"],
        "train_s": res["train_seconds"],
    }


def _mat(v, d):
    if v is None:
        return np.eye(d)
    a = np.asarray(v, float)
    return np.diag(a) if a.ndim == 1 else a


def _domain(spec, system):
    if spec.domain is not None:
        return torch.tensor(spec.domain.lower), torch.tensor(spec.domain.upper)
    return system.domain_lower.clone(), system.domain_upper.clone()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", type=Path, help="synthesize spec (init, train) or verify spec (fixed)")
    ap.add_argument("--mode", choices=["init", "fixed", "train"], default="init")
    ap.add_argument("--M", type=int, default=None, help="horizon (default: the spec's)")
    ap.add_argument("--step", type=float, default=0.2)
    ap.add_argument("--min", type=float, default=0.2, dest="smin")
    ap.add_argument("--samples", type=int, default=50_000)
    ap.add_argument("--steps", type=int, default=150, help="--mode train: steps per sigma")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from lyapverify.spec import load_spec

    loaded = load_spec(args.spec)
    M = args.M or int(loaded.model.condition.M)
    grid = simplex_grid(M, args.step, args.smin)
    print(
        f"{len(grid)} weight vectors for M={M} (step {args.step}, min {args.smin}), mode {args.mode}"
    )
    rows = []
    t0 = time.perf_counter()
    for sig in grid:
        t = time.perf_counter()
        if args.mode == "init":
            r = score_init(loaded.model, sig, args.samples, args.seed)
        elif args.mode == "fixed":
            r = score_fixed(loaded.model, sig, args.samples, args.seed)
        else:
            r = score_train(args.spec, sig, args.steps, args.seed, args.spec.parent)
        r.update(sigma=list(sig), seconds=time.perf_counter() - t)
        rows.append(r)
        print(f"  sigma={list(sig)}  volume={r['volume']}  ({r['seconds']:.1f} s)", flush=True)
    rows.sort(key=lambda r: -(r["volume"] or -1.0))
    print(f"\nbest {min(args.top, len(rows))} of {len(rows)} ({time.perf_counter() - t0:.0f} s):")
    for r in rows[: args.top]:
        print(f"  {r['sigma']}  {r['volume']}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
