"""Record the cartpole reference trajectories of tests/data/dmc_cartpole_reference.npz from
DeepMind Control (needs dm_control, which lyapverify does not depend on):

    pip install dm_control && python tools/dmc_cartpole_reference.py

Six 300-step trajectories from random states (cart in [-1.5, 1.5], any angle, speeds up to
3 and 6) under random or bang-bang controls, so that the cart also runs into the rails' soft
limits; episodes 0, 1 and 4, first 120 steps, are stored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from dm_control import suite

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "dmc_cartpole_reference.npz"


def main() -> None:
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    phys = env.physics
    rng = np.random.default_rng(0)
    eps = []
    for ep in range(6):
        env.reset()
        with phys.reset_context():
            phys.data.qpos[:] = [rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)]
            phys.data.qvel[:] = [rng.uniform(-3, 3), rng.uniform(-6, 6)]
        states, us, rews = [], [], []
        for k in range(300):
            states.append(np.r_[phys.data.qpos, phys.data.qvel].copy())
            u = rng.uniform(-1, 1) if ep < 3 else (1.0 if (k // 60) % 2 == 0 else -1.0)
            ts = env.step([u])
            us.append(u)
            rews.append(ts.reward)
        states.append(np.r_[phys.data.qpos, phys.data.qvel].copy())
        eps.append((np.array(states), np.array(us), np.array(rews)))
    idx = [0, 1, 4]
    np.savez_compressed(
        OUT,
        states=np.stack([eps[i][0][:121] for i in idx]),
        us=np.stack([eps[i][1][:120] for i in idx]),
        rews=np.stack([eps[i][2][:120] for i in idx]),
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
