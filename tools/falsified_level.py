#!/usr/bin/env python3
"""The lowest level at which PGD falsifies a verify spec's pair, with its float64-confirmed
witness: what limits the certified sublevel set {V <= rho} of that pair (no verifier can prove
a level above a confirmed counterexample's V).

usage: python tools/falsified_level.py SPEC [--starts 8192] [--steps 100] [--rtol 0.002] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from lyapverify.attack import falsified_level
from lyapverify.errors import UserError
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", type=Path)
    ap.add_argument("--starts", type=int, default=8192)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rtol", type=float, default=0.002)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        loaded = load_spec(a.spec)
        if loaded.task != "verify":
            raise UserError(f"expected a verify spec, got task {loaded.task!r}", where=str(a.spec))
        problem = problem_from_spec(loaded.model)
    except UserError as err:
        print(f"falsified_level: {err}", file=sys.stderr)
        return 2
    ls = falsified_level(
        problem, n_starts=a.starts, steps=a.steps, rtol=a.rtol, max_rounds=12, seed=a.seed
    )
    out = {"spec": str(a.spec), "falsified": ls.falsified, "clean": ls.clean, "witness": ls.witness}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
