"""Regenerate the RL policies in models/rl/ (seeded, CPU) and measure their swing-up success.

    python tools/train_rl_policies.py                 # all three
    python tools/train_rl_policies.py pendulum_ppo    # one of pendulum_ppo, pendulum_sac, cartpole_sac

Writes models/rl/<env>_<algo>.zip and models/rl/<env>_<algo>.json (training time, budget,
seed, success rate from 100 random initial states; see lyapverify.rl.train.SUCCESS).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify.rl.policies import from_sb3  # noqa: E402
from lyapverify.rl.train import SUCCESS, success_rate, train_policy  # noqa: E402
from lyapverify.systems import get_system  # noqa: E402

JOBS = {
    "pendulum_ppo": ("pendulum", "ppo", "gym_pendulum"),
    "pendulum_sac": ("pendulum", "sac", "gym_pendulum"),
    "cartpole_sac": ("cartpole", "sac", "cartpole"),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("jobs", nargs="*", default=list(JOBS), choices=list(JOBS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timesteps", type=int, default=None, help="override the budget")
    ap.add_argument("--out", type=Path, default=REPO / "models" / "rl")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for job in args.jobs:
        env, algo, system_name = JOBS[job]
        zip_path = args.out / f"{job}.zip"
        info = train_policy(
            env,
            algo,
            zip_path,
            seed=args.seed,
            timesteps=args.timesteps,
            progress=not args.no_progress,
        )
        policy = from_sb3(zip_path, algo)
        system = get_system(system_name)
        info["success"] = success_rate(system, policy, SUCCESS[env], n=100, seed=1234)
        info["file"] = zip_path.name
        info["size_bytes"] = zip_path.stat().st_size
        (args.out / f"{job}.json").write_text(json.dumps(info, indent=2) + "\n")
        print(json.dumps({job: info}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
