"""Paper §5 Tables 1 and 2 (and the formal proof) from rl-certify reports.

    lyapverify run specs/rl_pendulum_ppo.yaml --json out/rl_pendulum_ppo.json   # etc.
    python tools/rl_tables.py out/rl_pendulum_ppo.json out/rl_pendulum_sac.json out/rl_cartpole_sac.json

Table 1: % of the N_test sampled states (outside the δ-ball) with F ≤ 0, for M and for the
one-step baseline, with the training recipe. Table 2: % of the step weight in each fifth of
the horizon. Reports with a ``formal`` entry add the proven / falsified / undecided fractions.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _algo(r: dict) -> str:
    return r["policy"].get("algo", r["policy"].get("kind"))


def main(paths: list[str]) -> int:
    reports = [json.loads(Path(p).read_text()) for p in paths]
    print("Table 1: % of sampled states with F <= 0")
    print(
        "| env | policy | recipe | M | N_test | % F<=0 (violations) | one-step (M=1) "
        "| train s (M) | train s (M=1) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in reports:
        t = r.get("timing", {})
        base = r.get("baseline_satisfied_fraction")
        bs, ts = t.get("baseline_train_s"), t.get("train_s")
        print(
            f"| {r['env']} | {_algo(r)} | {r.get('recipe') or '-'} | {r['M']} | {r['n_test']:,} "
            f"| {100 * r['satisfied_fraction']:.2f}% ({r.get('violations', '?')}) "
            f"| {'-' if base is None else f'{100 * base:.2f}%'} "
            f"| {'-' if ts is None else f'{ts:.0f}'} | {'-' if bs is None else f'{bs:.0f}'} |"
        )
    print()
    print("Table 2: % of step weight per fifth of the horizon")
    print("| env + policy | recipe | 0-20% | 20-40% | 40-60% | 60-80% | 80-100% |")
    print("|---|---|---|---|---|---|---|")
    for r in reports:
        bins = " | ".join(f"{100 * b:.1f}" for b in r["weight_bins"])
        print(f"| {r['env']} + {_algo(r)} | {r.get('recipe') or '-'} | {bins} |")
    formal = [r for r in reports if r.get("formal")]
    if formal:
        print()
        print("Formal proof of F <= 0 (X minus the open box max|x_i| < delta)")
        print(
            "| env + policy | status | proven % of region | proven % of X | falsified % "
            "| undecided % | counterexamples | boxes | s |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for r in formal:
            f = r["formal"]
            print(
                f"| {r['env']} + {_algo(r)} | {f['status']} "
                f"| {100 * f['proven_fraction_of_region']:.3f} "
                f"| {100 * f['proven_fraction_of_domain']:.3f} "
                f"| {100 * f['falsified_fraction_of_region']:.4f} "
                f"| {100 * f['undecided_fraction_of_region']:.3f} | {f['n_counterexamples']} "
                f"| {f['stats']['domains']:,} | {f['seconds']:.0f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
