#!/usr/bin/env python3
"""Table 3 of the paper next to ours: certified ROA volume and verification time per
system and M, from the shipped models (``specs/<system>_M<M>.yaml``, task verify).

Each row runs the project's verifier (``lyapverify.verifier``) on the shipped spec at its
level rho: branch-and-bound proof of eq:verifier_condition on X minus the origin box, then
the Monte Carlo volume of {V <= rho} (10^6 samples x 10 seeds: mean +- std over the 10
sampling seeds). With ``--train-seeds N`` it also retrains each row's synthesis spec with
seeds 0..N-1 (long: about 10-30 min per pendulum model on 2 CPU cores) and reports the mean
+- std over training seeds of the certified volume (flagged as such).

``--reports`` takes saved reports of ``lyapverify run specs/<system>_M<M>.yaml --json R``
(the quadrotor rows take 12-70 min each on this CPU). A report stands in for a row only if it
says ``verified`` and its exported condition graph has the same SHA-256 as the shipped spec's
graph at the spec's rho (same models, condition, domain and level); otherwise the row is
verified here. Such rows say ``from_report`` (and ``resumed`` when the report's run went on from
a checkpoint: its times are that run's alone).

usage:
  python tools/reproduce_table3.py [--systems pendulum path_tracking quadrotor2d quadrotor2d_yang] [--M 1 2 3]
                                   [--timeout S] [--json OUT] [--train-seeds N]
                                   [--reports R.json ...]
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
# the quadrotor rows on both plants against the paper's one set of quadrotor rows: `quadrotor2d`
# is the plant Appendix F states (dt 0.05, explicit Euler), `quadrotor2d_yang` Yang et al.'s
# benchmark plant (dt 0.01, midpoint positions)
PAPER.update({("quadrotor2d_yang", M): PAPER[("quadrotor2d", M)] for M in (1, 2, 3)})
DOMAIN = {
    "pendulum": 576.0,
    "path_tracking": 36.0,
    "quadrotor2d": 2714.3,
    "quadrotor2d_yang": 2714.3,
}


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


def read_reports(paths: list[Path]) -> list[tuple[Path, dict]]:
    """The verified ``lyapverify run --json`` reports among ``paths``, each read once."""
    saved = []
    for path in paths:
        rep = json.loads(path.read_text())
        if rep.get("task") == "verify" and rep.get("status") == "verified":
            saved.append((path, rep))
    return saved


def graph_sha256(spec: Path) -> str | None:
    """SHA-256 of the condition graph that ``lyapverify run spec`` exports and proves (None
    when rho is not fixed: the graph's level row is then not known before the search)."""
    from lyapverify.bab import ConditionGraph
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    model = load_spec(spec).model
    if model.rho_value is None:
        return None
    domain = None if model.domain is None else (model.domain.lower, model.domain.upper)
    problem = problem_from_spec(model)
    return ConditionGraph(problem, float(model.rho_value), seed=model.seed, domain=domain).sha256


def report_row(spec: Path, saved: list[tuple[Path, dict]]) -> dict | None:
    """The row from the first of ``saved`` (:func:`read_reports`) that verified exactly this
    spec's graph, else None (a report of other models or another level never stands in)."""
    sha = graph_sha256(spec) if saved else None
    if sha is None:
        return None
    for path, rep in saved:
        if (rep.get("export") or {}).get("sha256") != sha:
            continue
        roa, timing = rep.get("roa") or {}, rep.get("timing") or {}
        return {
            "status": rep["status"],
            "rho": rep.get("rho"),
            "volume": roa.get("volume"),
            "std": roa.get("std"),
            "trials": roa.get("trials"),
            "verify_s": timing.get("verify_s"),
            "total_s": timing.get("total_s"),
            "from_report": str(path),
            # a resumed run's times are its own, not the earlier runs' of the same tree
            "resumed": bool(rep.get("resumed")),
            # `lyapverify batch --split`: verify_s is wall time over this many workers
            "workers": int(((rep.get("bab") or {}).get("distributed") or {}).get("workers", 1)),
        }
    return None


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
    ap.add_argument(
        "--systems",
        nargs="+",
        default=["pendulum", "path_tracking", "quadrotor2d", "quadrotor2d_yang"],
    )
    ap.add_argument("--M", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--timeout", type=float, default=None, help="verifier seconds per row")
    ap.add_argument("--train-seeds", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--reports",
        nargs="+",
        type=Path,
        default=[],
        help="saved `lyapverify run <spec> --json` reports to use for matching rows",
    )
    args = ap.parse_args(argv)
    for path in args.reports:  # one line, exit 2, before any work
        try:
            rep = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            ap.error(f"--reports: cannot read {path}: {type(err).__name__}")
        if not isinstance(rep, dict):
            ap.error(f"--reports: {path} is not a `lyapverify run --json` report")
    saved = read_reports(args.reports)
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
                row.update(report_row(spec, saved) or verify_row(spec, args.timeout))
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
        + (f" (from report {r['from_report']})" if r.get("from_report") else "")
        + (" (a resumed run: its own time only)" if r.get("resumed") else "")
        + (f" (wall time, {r['workers']} workers)" if r.get("workers", 1) > 1 else "")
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
                fmt(r.get("verify_s"))
                + (" (resumed run)" if r.get("resumed") else "")
                + (f" ({r['workers']} workers)" if r.get("workers", 1) > 1 else ""),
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
        "verify s (CPU)",
        "paper s (GPU)",
        "ours over train seeds",
    ]
    vol = ", ".join(f"{k} {v:g}" for k, v in DOMAIN.items())
    return format_table(body, head) + f"\n(volumes in state-space units; domain volumes: {vol})"


if __name__ == "__main__":
    raise SystemExit(main())
