"""Gymnasium environments for the RL benchmarks of §5 (needs the ``rl`` extra).

* ``pendulum``: Gymnasium's own ``Pendulum-v1`` (``gymnasium.make``); its dynamics are
  :class:`lyapverify.systems.gym_pendulum.GymPendulum`.
* ``cartpole``: :class:`CartpoleSwingupEnv`, DeepMind Control's cartpole swing-up
  reimplemented (:mod:`lyapverify.systems.cartpole`, checked against dm_control): the
  smooth swing-up reward summed over ``action_repeat`` physics steps, 10-second episodes
  (1000 physics steps), dm_control's initial state (cart at 0.01·N(0,1), pole hanging at
  π + 0.01·N(0,1), velocities 0.01·N(0,1)). ``reset_mode="mixed"`` starts half of the
  episodes uniformly in the certificate's domain instead (used to train the shipped policy,
  so that it recovers from every state the certificate is tested on).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lyapverify.systems.cartpole import CartpoleSwingup, swingup_reward


class CartpoleSwingupEnv(gym.Env):
    """Observation ``(x, cos θ, sin θ, ẋ, θ̇)``, action ``u ∈ [−1, 1]`` (force 10·u N)."""

    metadata = {"render_modes": []}

    def __init__(
        self, params: dict | None = None, reset_mode: str = "dmc", time_limit: float = 10.0
    ):
        self.system = CartpoleSwingup(params)
        p = self.system.params
        self.repeat = int(p["action_repeat"])
        self.max_steps = int(round(time_limit / p["timestep"])) // self.repeat
        if reset_mode not in ("dmc", "mixed"):
            raise ValueError(f"reset_mode must be 'dmc' or 'mixed', got {reset_mode!r}")
        self.reset_mode = reset_mode
        high = np.full(5, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state = np.zeros(4)
        self.t = 0

    def _obs(self) -> np.ndarray:
        x, th, xd, thd = self.state
        return np.array([x, np.cos(th), np.sin(th), xd, thd], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        if options and "state" in options:
            self.state = np.asarray(options["state"], dtype=np.float64).copy()
        elif self.reset_mode == "mixed" and rng.random() < 0.5:
            lo = self.system.domain_lower.double().numpy()
            hi = self.system.domain_upper.double().numpy()
            self.state = rng.uniform(lo, hi)
        else:
            self.state = np.array(
                [
                    0.01 * rng.standard_normal(),
                    np.pi + 0.01 * rng.standard_normal(),
                    *(0.01 * rng.standard_normal(2)),
                ]
            )
        self.t = 0
        return self._obs(), {}

    def step(self, action: Any):
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        reward = 0.0
        for _ in range(self.repeat):
            self.state = self.system.step_numpy(self.state, u, repeat=1)
            reward += swingup_reward(self.state, u)
        self.t += 1
        truncated = self.t >= self.max_steps
        return self._obs(), reward, False, truncated, {}


def make_env(name: str, reset_mode: str = "dmc") -> gym.Env:
    """``pendulum`` -> Gymnasium ``Pendulum-v1``; ``cartpole`` -> :class:`CartpoleSwingupEnv`."""
    if name == "pendulum":
        return gym.make("Pendulum-v1")
    if name == "cartpole":
        return CartpoleSwingupEnv(reset_mode=reset_mode)
    raise ValueError(f"unknown environment {name!r}")
