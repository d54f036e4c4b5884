#!/usr/bin/env python3
"""Benchmark the verifier on the external cases against alpha-beta-CROWN's measured times.

    python tools/bench_verify.py [--repeat 3] [--cases pendulum_state_feedback,...] [--json OUT]
                                 [--cases-dir DIR]

For each case in ``--cases-dir`` (default ``tests/data/external``: the six external cases, one
folder each with ``case.json`` and its ONNX files; M = 1, the case's rho, tolerance 1e-6 as
alpha-beta-CROWN used, alpha = kappa, the case's origin hole) and for the pendulum case at
M = 2 (sigma 0.4, 1.6) and M = 3 (sigma 0.3, 1.5, 1.2) at rho 672 and 700, a spec is written
to a temporary folder (the external files are referenced where they lie, never copied) and
run as a fresh ``python -m lyapverify run SPEC --json OUT`` process, so imports, export and
graph building are included in the process time. The ROA Monte Carlo, which alpha-beta-CROWN
does not compute, is cut to one trial of 10^5 samples and the plot is off.

alpha-beta-CROWN itself is not installable here; its figures come from each case.json
(``abcrown.wall_s_median``, ``abcrown_multistep.runs[*].wall_s``: process wall time on the
same 2-core CPU). If ``ABCROWN_CMD`` is set, ``$ABCROWN_CMD CASE_DIR`` is timed in the same
run as well. Target: at least 2x faster than alpha-beta-CROWN's whole-process time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXTERNAL = REPO / "tests" / "data" / "external"
MULTISTEP = [
    (2, [0.4, 1.6], 672.0),
    (3, [0.3, 1.5, 1.2], 672.0),
    (2, [0.4, 1.6], 700.0),
    (3, [0.3, 1.5, 1.2], 700.0),
]


def external_spec(case_dir: Path, M: int = 1, sigma=None, rho=None, extra: str = "") -> str:
    """The verify spec of an external case (paths point into ``case_dir``)."""
    from lyapverify.spec.verify import case_dir_spec

    roa = "roa: {samples: 100000, trials: 1, plot: false}\n"
    return case_dir_spec(case_dir, M, sigma, rho, roa + extra)


def jobs(ext: Path, names: list[str] | None):
    """``(label, case_dir, M, sigma, rho, abcrown_wall_s)`` for every benchmark run."""
    out = []
    for d in sorted(p for p in ext.iterdir() if (p / "case.json").is_file()):
        if names and d.name not in names:
            continue
        c = json.loads((d / "case.json").read_text())
        out.append((d.name, d, 1, [1.0], c["rho"], c["abcrown"]["wall_s_median"]))
        ms = c.get("abcrown_multistep")
        if ms:
            for M, sigma, rho in MULTISTEP:
                ref = [r for r in ms["runs"] if r["M"] == M and r["rho"] == rho]
                if ref:
                    out.append((f"{d.name} M={M} rho={rho:g}", d, M, sigma, rho, ref[0]["wall_s"]))
    return out


def run_once(spec: Path, out: Path, env: dict) -> tuple[float, float, dict, int]:
    """``(wall s, CPU s (user + sys), report, exit code)`` of one fresh process."""
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "lyapverify", "run", str(spec), "--json", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
        cwd=str(REPO),
    )
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    rep = json.loads(out.read_text()) if out.is_file() else {"status": f"error: {r.stderr[-300:]}"}
    return wall, cpu, rep, r.returncode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs per case (median reported)")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--no-multistep", action="store_true", help="skip the M = 2, 3 runs")
    ap.add_argument("--json", type=Path, default=None, help="write the table as JSON here")
    ap.add_argument(
        "--cases-dir",
        type=Path,
        default=EXTERNAL,
        help="folder holding one folder per case (default: tests/data/external)",
    )
    a = ap.parse_args()
    if not a.cases_dir.is_dir():
        print(f"bench_verify: {a.cases_dir} is not a folder; nothing to benchmark", file=sys.stderr)
        return 2
    names = a.cases.split(",") if a.cases else None
    todo = jobs(a.cases_dir, names)
    if not todo:
        print(
            f"bench_verify: no case.json under {a.cases_dir}; nothing to benchmark", file=sys.stderr
        )
        return 2
    if a.no_multistep:
        todo = [j for j in todo if j[2] == 1]
    abcrown = os.environ.get("ABCROWN_CMD")
    if not abcrown:
        print(
            "alpha-beta-CROWN is not installed here (set ABCROWN_CMD to time it in this run); "
            "comparing with the process times recorded in case.json"
        )
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="lyapverify_bench_"))
    for k, (label, d, M, sigma, rho, ref_wall) in enumerate(todo):
        spec = tmp / f"case{k}.yaml"
        spec.write_text(external_spec(d, M, sigma, rho))
        walls, cpus, verifies, statuses, domains = [], [], [], [], []
        for i in range(max(1, a.repeat)):
            out = tmp / f"case{k}_{i}.json"
            wall, cpu, rep, rc = run_once(spec, out, env)
            walls.append(wall)
            cpus.append(cpu)
            statuses.append(rep.get("status"))
            verifies.append((rep.get("timing") or {}).get("verify_s", float("nan")))
            domains.append((rep.get("bab") or {}).get("domains"))
        ab_now = None
        if abcrown:
            t0 = time.perf_counter()
            subprocess.run(shlex.split(abcrown) + [str(d)], capture_output=True)
            ab_now = time.perf_counter() - t0
        w, v, cpu = statistics.median(walls), statistics.median(verifies), statistics.median(cpus)
        ref = ab_now if ab_now is not None else ref_wall
        rows.append(
            {
                "case": label,
                "M": M,
                "rho": rho,
                "status": ",".join(sorted(set(map(str, statuses)))),
                "process_s": w,
                "process_cpu_s": cpu,
                "verify_s": v,
                "domains": domains[0],
                "abcrown_process_s": ref,
                "abcrown_source": "this run" if ab_now is not None else "case.json",
                "speedup": ref / w if w > 0 else None,
                "target_2x": bool(ref / w >= 2.0) if w > 0 else False,
            }
        )
        r = rows[-1]
        print(
            f"{label:48s} {r['status']:9s} process {w:6.2f} s (cpu {cpu:5.2f})  verify {v:6.2f} s  "
            f"abcrown {ref:6.2f} s  x{r['speedup']:.2f}  {'ok' if r['target_2x'] else 'MISSED'}",
            flush=True,
        )
    print()
    hdr = (
        f"{'case':48s} {'status':9s} {'ours s':>7s} {'cpu s':>6s} {'verify s':>8s} "
        f"{'a,b-CROWN s':>11s} {'ratio':>6s}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r['case']:48s} {r['status']:9s} {r['process_s']:7.2f} {r['process_cpu_s']:6.2f} "
            f"{r['verify_s']:8.2f} "
            f"{r['abcrown_process_s']:11.2f} {r['speedup']:6.2f}"
        )
    ok = all(r["status"] == "verified" for r in rows)
    fast = all(r["target_2x"] for r in rows)
    print(
        f"\nall verified: {ok}; 2x target (process wall) met on every case: {fast}; "
        f"load average at the end: {os.getloadavg()[0]:.2f}"
    )
    print(
        "ratio = alpha-beta-CROWN process wall (idle machine) / ours (median of this run); "
        "cpu = our user + sys seconds, comparable when the CPUs are shared"
    )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
