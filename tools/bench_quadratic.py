#!/usr/bin/env python3
"""Exact-V bounds (``verifier.quadratic: auto``) against CROWN alone (``off``), same run.

    python tools/bench_quadratic.py [--repeat 1] [--baseline off|bounds|search4|search-full|states]
        [--specs a,b] [--lines auto|graph|float64|states] [--rho R] [--timeout S] [--json OUT]

``--baseline bounds`` compares against the exact-V bounds without their conditional rows
(``quadratic: bounds``), i.e. measures what the rows over ``box ∩ {V <= rho}`` add.
``--baseline search4`` compares against the conditional rows with the earlier multiplier
search (the four multiples 0.5, 1, 2, 4 of lambda_0 instead of :func:`dual_search`'s grid and
refinement), i.e. measures what the search adds.
``--baseline search-full`` compares against the grid tried in ascending order with every
row refined (before ``REFINE_GIVE_UP`` and the grid's order), i.e. measures what those save.
``--baseline states`` compares against ``quadratic_lines: states`` (the states' linear bounds
from a float64 pass over the states graph for every box, instead of the condition graph's own
CROWN pass), i.e. measures what reading them off the condition graph saves; ``--lines`` sets
the compared run's ``quadratic_lines`` (default: the spec's, ``auto``).

Runs the shipped verify specs whose certificate is quadratic (path tracking M = 1, 2, 3, the
LQR pendulum M = 3, and the 6-D quadrotor LQR pair M = 1), once with ``quadratic: auto`` and
once with ``off``, in-process (ROA Monte Carlo cut to 10^5 samples; ``--timeout`` caps each
run). A certificate given as ONNX is read as ``type: quadratic`` from its state dict so that
the verifier knows V is quadratic. Prints, per spec, status, BaB domains and verify time of
both, and the ratios off / auto (a lower bound when ``off`` ends ``unknown``).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SPECS = [
    "path_tracking_M1",
    "path_tracking_M2",
    "path_tracking_M3",
    "pendulum_lqr_M3",
    "quadrotor2d_lqr_M1",
]


def bench_text(text: str, key: str, value: str) -> str:
    """A spec's text with absolute model paths, the ROA cut to 10^5 samples and
    ``verifier.<key>: <value>`` (replacing the key's old value)."""
    text = text.replace("../models/", f"{(REPO / 'models').resolve()}/")
    text = re.sub(r"(?m)^roa:.*$", "roa: {samples: 100000, trials: 1, plot: false}", text)
    m = re.search(r"(?m)^verifier: \{(.*)\}$", text)
    inner = m.group(1) if m else ""
    inner = re.sub(rf'"?{key}"?:\s*[^,}}]+,?\s*', "", inner).strip().rstrip(",")
    inner = (inner + ", " if inner else "") + f"{key}: {value}"
    if m:
        return text[: m.start()] + f"verifier: {{{inner}}}" + text[m.end() :]
    return text + f"\nverifier: {{{inner}}}\n"


def quadratic_spec(
    name: str, mode: str, out_dir: Path, lines: str | None = None, rho: float | None = None
) -> Path:
    """``specs/<name>.yaml`` with V from ``lyapunov.pt`` as ``type: quadratic`` and
    ``verifier.quadratic: <mode>`` (and ``quadratic_lines: <lines>`` if given), written to
    ``out_dir`` (absolute model paths)."""
    src = (REPO / "specs" / f"{name}.yaml").read_text()
    model = (REPO / "models" / name).resolve()
    text = re.sub(
        r"(?m)^lyapunov: \{onnx:.*$",
        f"lyapunov: {{type: quadratic, state_dict: {model}/lyapunov.pt}}",
        src,
    )
    text = bench_text(text, "quadratic", mode)
    if lines is not None:
        text = bench_text(text, "quadratic_lines", lines)
    if rho is not None:
        text = re.sub(r"(?m)^rho:.*$", f"rho: {rho}", text)
    path = out_dir / f"{name.replace('/', '_')}_{mode}{'_' + lines if lines else ''}.yaml"
    path.write_text(text)
    return path


def run_one(path: Path, timeout: float | None, search: str | None = None) -> dict:
    """One in-process verify run; ``search``: an earlier multiplier search of the conditional
    rows, set on the run's :class:`QuadraticDecrease` through ``ConditionGraph.quadratic``:
    ``search4`` (four multiples of lambda_0) or ``search-full`` (the grid in ascending order,
    every row refined)."""
    from lyapverify import verify
    from lyapverify.bab import ConditionGraph
    from lyapverify.bounds.quadratic import FOUR_MULTIPLES

    kw = {"timeout": timeout} if timeout else {}
    if search is None:
        r = verify(path, **kw)
    else:
        build = ConditionGraph.quadratic

        def quadratic(self, method="crown"):
            q = build(self, method)
            if q is not None and search == "search4":
                q.lambda_grid, q.lambda_refine = FOUR_MULTIPLES
            elif q is not None:
                q.lambda_grid, q.refine_give_up = tuple(sorted(q.lambda_grid)), None
            return q

        ConditionGraph.quadratic = quadratic
        try:
            r = verify(path, **kw)
        finally:
            ConditionGraph.quadratic = build
    return {
        "status": r.status,
        "domains": int(r.bab.get("domains", 0)),
        "quadratic_domains": int(r.bab.get("quadratic_domains", 0)),
        "quadratic_float64": int(r.bab.get("quadratic_float64", 0)),
        "verify_s": float(r.timing.get("verify_s", float("nan"))),
        "roa": None if r.roa is None else float(r.roa["volume"]),
    }


def median_of(runs: list[dict]) -> dict:
    """The first run's counts (deterministic) with the median verify time of all."""
    best = dict(runs[0])
    best["verify_s"] = statistics.median(r["verify_s"] for r in runs)
    return best


def ratio_row(name: str, new: dict, base: dict, **labels) -> dict:
    """One result row: both runs and the ratios base / new of domains and verify time."""
    return {
        "spec": name,
        **labels,
        "domain_ratio": base["domains"] / max(new["domains"], 1),
        "time_ratio": base["verify_s"] / max(new["verify_s"], 1e-9),
    }


def row_line(name: str, new_label: str, new: dict, base_label: str, base: dict, row: dict) -> str:
    """``name  new: status domains s | base: status domains s | base/new ratios``."""

    def run(label, r):
        return f"{label}: {r['status']:8s} {r['domains']:>9d} domains {r['verify_s']:7.2f} s"

    return (
        f"{name:20s} {run(new_label, new)} | {run(base_label, base)}"
        f" | {base_label}/{new_label} domains {row['domain_ratio']:.2f}x time {row['time_ratio']:.2f}x"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--specs", default=",".join(SPECS))
    ap.add_argument("--timeout", type=float, default=None, help="seconds per run")
    ap.add_argument(
        "--baseline", choices=("off", "bounds", "search4", "search-full", "states"), default="off"
    )
    ap.add_argument(
        "--lines",
        choices=("auto", "graph", "float64", "states"),
        default=None,
        help="quadratic_lines of the compared run (default: the spec's)",
    )
    ap.add_argument("--rho", type=float, default=None, help="replace the specs' rho")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.specs.split(","):
            res = {}
            for mode in ("auto", args.baseline):
                search = mode if mode in ("search4", "search-full") else None
                base = "auto" if mode in ("search4", "search-full", "states") else mode
                lines = "states" if mode == "states" else args.lines
                spec = quadratic_spec(name, base, Path(tmp), lines, args.rho)
                runs = [run_one(spec, args.timeout, search) for _ in range(args.repeat)]
                res[mode] = median_of(runs)
            a, o = res["auto"], res[args.baseline]
            row = ratio_row(name, a, o, baseline=args.baseline, auto=a, **{args.baseline: o})
            rows.append(row)
            print(row_line(name, "auto", a, args.baseline, o, row), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
