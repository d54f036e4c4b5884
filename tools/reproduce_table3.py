#!/usr/bin/env python3
"""Table 3 of the paper next to ours: certified ROA volume and verification time per
system and M, from the shipped models (``specs/<system>_M<M>.yaml``, task verify).

Each row runs the project's verifier (``lyapverify.verifier``) on the shipped spec at its
level rho: branch-and-bound proof of eq:verifier_condition on X minus the origin box, then
the Monte Carlo volume of {V <= rho} (10^6 samples x 10 seeds: mean +- std over the 10
sampling seeds). With ``--train-seeds N`` it also retrains each row's synthesis spec with
seeds 0..N-1 (long: about 10-30 min per pendulum model on 2 CPU cores) and reports the mean
+- std over training seeds of the certified volume (flagged as such).

usage:
  python tools/reproduce_table3.py [--systems pendulum path_tracking quadrotor2d] [--M 1 2 3]
                                   [--timeout S] [--json OUT] [--train-seeds N]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# Table 3 (certified volume mean +- std, verification time in s on a GPU with alpha,beta-CROWN)
PAPER = {
    ("pendulum", 1): (42.9, 1.2, 11.7),
    ("pendulum", 2): (76.7, 1.3, 21.5),
    ("pendulum", 3): (89.2, 1.2, 39.2),
    ("path_tracking", 1): (21.8, 0.6, 8.6),
    ("path_tracking", 2): (23.6, 0.5, 19.5),
    ("path_tracking", 3): (23.9, 0.5, 36.7),
    ("quadrotor2d", 1): (103.5, 1.8, 2209.5),
    ("quadrotor2d", 2): (109.1, 2.0, 3858.7),
    ("quadrotor2d", 3): (113.7, 2.0, 5628.6),
}
# strongest published one-step results (certified training, 2025-26), from the issue
ONE_STEP = {"pendulum": 505.0, "path_tracking": 20.8, "quadrotor2d": 54.0}
DOMAIN = {"pendulum": 576.0, "path_tracking": 36.0, "quadrotor2d": 2714.3}


def verify_row(spec: Path, timeout: float | None) -> dict:
    from lyapverify.verifier import verify

    t0 = time.perf_counter()
    kw = {"progress": False}
    if timeout is not None:
        kw["timeout"] = timeout
    res = verify(spec, **kw)
    return {
        "status": res.status,
        "rho": res.rho,
        "volume": (res.roa or {}).get("volume"),
        "std": (res.roa or {}).get("std"),
        "trials": (res.roa or {}).get("trials"),
        "verify_s": res.timing.get("verify_s", time.perf_counter() - t0),
        "total_s": time.perf_counter() - t0,
    }


def train_seeds(system: str, M: int, seeds: int, timeout: float | None) -> dict:
    """Retrain the synthesis spec with seeds 0..N-1 (artifacts under lyapverify_out/table3)."""
    import numpy as np

    from lyapverify.spec import load_spec
    from lyapverify.synthesis.runner import run
    from lyapverify.tasks import RunContext

    spec = REPO / "specs" / f"synthesize_{system}_M{M}.yaml"
    if not spec.is_file():
        return {"error": f"{spec.name} missing"}
    loaded = load_spec(spec)
    vols, times, status = [], [], []
    for s in range(seeds):
        out = REPO / "lyapverify_out" / "table3" / f"{system}_M{M}_seed{s}"
        # never install over the shipped models: write into the artifact folder only
        model = loaded.model.model_copy(
            update={
                "output": loaded.model.output.model_copy(
                    update={"dir": out / "trained", "verify_spec": out / "trained" / "verify.yaml"}
                )
            }
        )
        ctx = RunContext(spec_path=spec, seed=s, timeout=timeout, out_dir=out, progress=False)
        rep = run(model, ctx).report
        status.append(rep["status"])
        vols.append((rep.get("roa") or {}).get("volume") if rep["status"] == "certified" else 0.0)
        times.append(rep["timing"]["train_s"])
    v = np.asarray(vols, dtype=float)
    return {
        "seeds": seeds,
        "status": status,
        "volume_mean": float(v.mean()),
        "volume_std": float(v.std(ddof=1)) if seeds > 1 else 0.0,
        "train_s_mean": float(np.mean(times)),
    }


def fmt(v, nd=1):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["pendulum", "path_tracking", "quadrotor2d"])
    ap.add_argument("--M", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--timeout", type=float, default=None, help="verifier seconds per row")
    ap.add_argument("--train-seeds", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    rows = []
    for system in args.systems:
        for M in args.M:
            spec = REPO / "specs" / f"{system}_M{M}.yaml"
            row = {"system": system, "M": M, "spec": str(spec.relative_to(REPO))}
            paper = PAPER.get((system, M))
            if paper:
                row.update(paper_volume=paper[0], paper_std=paper[1], paper_verify_s=paper[2])
            if spec.is_file():
                row.update(verify_row(spec, args.timeout))
            else:
                row["status"] = "not shipped"
            if args.train_seeds > 0:
                row["train_seeds"] = train_seeds(system, M, args.train_seeds, args.timeout)
            rows.append(row)
            print(_line(row), flush=True)
    print()
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str) + "\n")
    return 0


def _line(r: dict) -> str:
    return (
        f"{r['system']} M={r['M']}: {r.get('status')} rho={r.get('rho')} "
        f"volume={fmt(r.get('volume'), 2)} +- {fmt(r.get('std'), 2)} "
        f"verify {fmt(r.get('verify_s'))} s"
    )


def table(rows: list[dict]) -> str:
    from lyapverify.report import format_table

    body = []
    for r in rows:
        ts = r.get("train_seeds") or {}
        body.append(
            [
                r["system"],
                r["M"],
                r.get("status"),
                f"{fmt(r.get('volume'))} +- {fmt(r.get('std'), 2)}",
                f"{fmt(r.get('paper_volume'))} +- {fmt(r.get('paper_std'))}",
                fmt(ONE_STEP.get(r["system"])) if r["M"] == 1 else "",
                fmt(r.get("verify_s")),
                fmt(r.get("paper_verify_s")),
                f"{fmt(ts.get('volume_mean'))} +- {fmt(ts.get('volume_std'))} ({ts.get('seeds')})"
                if ts and "volume_mean" in ts
                else "",
            ]
        )
    head = [
        "system",
        "M",
        "status",
        "ours (MC 10 seeds)",
        "paper",
        "best 1-step",
        "verify s (CPU)",
        "paper s (GPU)",
        "ours over train seeds",
    ]
    vol = ", ".join(f"{k} {v:g}" for k, v in DOMAIN.items())
    return format_table(body, head) + f"\n(volumes in state-space units; domain volumes: {vol})"


if __name__ == "__main__":
    raise SystemExit(main())
