#!/usr/bin/env python3
"""Selective alpha-CROWN (``verifier.alpha_gap``) against CROWN alone, same run.

    python tools/bench_alpha.py [--gap 0.1] [--specs a,b] [--repeat 1] [--timeout S] [--json OUT]

Runs shipped verify specs in-process, once with ``alpha_gap: <gap>`` and once with
``alpha_gap: 0`` (everything else as shipped; ROA Monte Carlo cut to 10^5 samples;
``--timeout`` caps each run). Prints, per spec, status, BaB domains, alpha-CROWN boxes and
verify time of both, and the ratios baseline / alpha (a lower bound when the baseline ends
``unknown``). Spec names are relative to ``specs/``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from bench_quadratic import bench_text, median_of, ratio_row, row_line  # tools/ is sys.path[0]

REPO = Path(__file__).resolve().parents[1]
SPECS = ["pendulum_M3", "path_tracking_M3", "quadrotor2d_lqr_M1", "quadrotor2d_M1"]


def alpha_spec(name: str, gap: float, out_dir: Path) -> Path:
    """``specs/<name>.yaml`` with ``verifier.alpha_gap: <gap>``, written to ``out_dir``."""
    text = bench_text((REPO / "specs" / f"{name}.yaml").read_text(), "alpha_gap", str(gap))
    path = out_dir / f"{name.replace('/', '_')}_gap{gap}.yaml"
    path.write_text(text)
    return path


def run_one(path: Path, timeout: float | None) -> dict:
    from lyapverify import verify

    r = verify(path, **({"timeout": timeout} if timeout else {}))
    return {
        "status": r.status,
        "domains": int(r.bab.get("domains", 0)),
        "alpha_domains": int(r.bab.get("alpha_domains", 0)),
        "verify_s": float(r.timing.get("verify_s", float("nan"))),
        "roa": None if r.roa is None else float(r.roa["volume"]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gap", type=float, default=0.1, help="alpha_gap of the alpha run (> 0)")
    ap.add_argument("--specs", default=",".join(SPECS))
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=None, help="seconds per run")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not args.gap > 0:
        ap.error(f"--gap must be > 0, got {args.gap}")
    import torch

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.specs.split(","):
            if not (REPO / "specs" / f"{name}.yaml").is_file():
                ap.error(f"--specs: no specs/{name}.yaml")
            res = {}
            for key, gap in (("alpha", args.gap), ("crown", 0.0)):
                spec = alpha_spec(name, gap, Path(tmp))
                res[key] = median_of([run_one(spec, args.timeout) for _ in range(args.repeat)])
            a, c = res["alpha"], res["crown"]
            row = ratio_row(name, a, c, gap=args.gap, alpha=a, crown=c)
            rows.append(row)
            line = row_line(name, "alpha", a, "crown", c, row)
            print(f"{line} ({a['alpha_domains']} alpha boxes)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
