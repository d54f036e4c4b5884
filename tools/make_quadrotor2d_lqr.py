#!/usr/bin/env python3
"""Write and prove the 2D quadrotor's LQR reference specs ``specs/quadrotor2d_lqr_M{1,2,3}.yaml``.

The 6-D baseline the exact-V bounds (``lyapverify/bounds/quadratic.py``) make provable on
this CPU: the saturated linear feedback ``u = clamp(u* - K x, 0, 2.5 u*)`` and the quadratic
certificate ``V = x^T P x`` that ``specs/synthesize_quadrotor2d_M1.yaml`` starts from
(:func:`lyapverify.synthesis.staged.start_gain`, seed 0: discrete LQR on the linearisation and
its gain search, deterministic), with ``sigma`` = (1), (0.4, 1.6), (0.3, 1.5, 1.2), ``alpha``
0.001 and origin box 0.01.

For each M: a spec with ``rho: auto`` is run (PGD bisection, then branch-and-bound probes);
the proven level, rounded down to 4 significant digits, is written into the spec, which is
then run once more at that fixed level. Both runs' status, rho, BaB domains, times and ROA
volume are printed.

With ``--plant yang`` the plant is Yang et al.'s benchmark quadrotor (``dt: 0.01,
position_integration: midpoint``, docs/verify.md), the start of
``specs/synthesize_quadrotor2d_yang_M1.yaml``, and the specs are
``specs/quadrotor2d_yang_lqr_M{1,2,3}.yaml``. The synthesize specs compute this pair and its
level themselves (``volume_pgd.start``); these specs record it as a verified row of its own.

usage: python tools/make_quadrotor2d_lqr.py [--M 1,2,3] [--timeout 900] [--json OUT]
                                            [--plant default|yang]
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

SIGMA = {1: [1.0], 2: [0.4, 1.6], 3: [0.3, 1.5, 1.2]}
# plant name -> (system.params, spec file prefix)
PLANTS = {
    "default": ({}, "quadrotor2d_lqr"),
    "yang": ({"dt": 0.01, "position_integration": "midpoint"}, "quadrotor2d_yang_lqr"),
}
# plant name -> the synthesize spec whose start pair (volume_pgd.start) this tool proves
STARTS = {
    "default": "synthesize_quadrotor2d_M1.yaml",
    "yang": "synthesize_quadrotor2d_yang_M1.yaml",
}


def system_line(params: dict) -> str:
    """A quadrotor spec's ``system:`` line for the plant with these (non-default) params."""
    if not params:
        return "system: {name: quadrotor2d}\n"
    inner = ", ".join(f"{k}: {v}" for k, v in params.items())
    return f"system: {{name: quadrotor2d, params: {{{inner}}}}}\n"


def plant_flag(params: dict | None) -> str:
    """`` --plant NAME`` for a plant of :data:`PLANTS` other than the default ("" for it)."""
    name = next((k for k, (pp, _) in PLANTS.items() if pp == (params or {})), None)
    return "" if name in (None, "default") else f" --plant {name}"


def _matrix(a) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.17g}" for v in row) + "]" for row in a) + "]"


def spec_text(K, P, M: int, rho: str, timeout: float, params: dict | None = None) -> str:
    return (
        f"# 2D quadrotor, LQR reference pair (M = {M}): saturated linear feedback and V = x^T P x\n"
        "# of the start of the volume_pgd synthesize specs (seed 0).\n"
        f"# Written by `python tools/make_quadrotor2d_lqr.py{plant_flag(params)}`; "
        "proven with the exact-V bounds\n"
        "# (verifier.quadratic: auto, docs/verify.md). Not the paper's trained pair (docs/synthesis.md).\n"
        "task: verify\n"
        f"{system_line(params or {})}"
        f"controller: {{type: linear, K: {_matrix(K)}}}\n"
        f"lyapunov: {{type: quadratic, P: {_matrix(P)}}}\n"
        f"condition: {{M: {M}, sigma: {json.dumps(SIGMA[M])}, alpha: 0.001, origin_box: 0.01, "
        "tolerance: 0.0}\n"
        f"rho: {rho}\n"
        f"verifier: {{method: crown, timeout: {timeout:g}}}\n"
        "roa: {samples: 1000000, trials: 10}\n"
        "seed: 0\n"
    )


def _floor4(x: float) -> float:
    e = math.floor(math.log10(abs(x))) - 3
    return math.floor(x / 10**e) * 10**e


def _summary(r) -> dict:
    return {
        "status": r.status,
        "rho": r.rho,
        "domains": int(r.bab.get("domains", 0)),
        "quadratic_domains": int(r.bab.get("quadratic_domains", 0)),
        "verify_s": float(r.timing.get("verify_s", float("nan"))),
        "roa": None if r.roa is None else {k: r.roa[k] for k in ("volume", "std", "fraction")},
        "bracket": (r.rho_search or {}).get("bracket"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--M", default="1,2,3")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plant", choices=sorted(PLANTS), default="default")
    args = ap.parse_args(argv)
    import torch

    from lyapverify import verify
    from lyapverify.spec import load_spec
    from lyapverify.synthesis.staged import start_gain

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    params, prefix = PLANTS[args.plant]
    syn_spec = load_spec(REPO / "specs" / STARTS[args.plant]).model
    system = syn_spec.system.build()
    lo, up = system.domain_lower.float(), system.domain_upper.float()
    K, P, _ = start_gain(syn_spec, system, lo, up, 0)
    K, P = K.tolist(), P.tolist()
    print(f"LQR initialisation (gain search) in {time.perf_counter() - t0:.1f} s", flush=True)
    out = {}
    for M in (int(m) for m in args.M.split(",")):
        path = REPO / "specs" / f"{prefix}_M{M}.yaml"
        path.write_text(spec_text(K, P, M, "auto", args.timeout, params))
        found = verify(path, progress=True)
        row = {"auto": _summary(found)}
        print(f"M={M} rho auto: {row['auto']}", flush=True)
        if found.status != "verified":
            out[M] = row
            continue
        rho = _floor4(float(found.rho))
        path.write_text(spec_text(K, P, M, f"{rho:g}", args.timeout, params))
        fixed = verify(path, progress=True)
        row["fixed"] = _summary(fixed)
        print(f"M={M} rho {rho:g}: {row['fixed']}", flush=True)
        out[M] = row
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
