"""Gymnasium's ``Pendulum-v1`` as a batched torch system (paper §5, "Inverted Pendulum Swingup").

The update is exactly Gymnasium's (``gymnasium/envs/classic_control/pendulum.py``)::

    u        = clip(u, -max_torque, max_torque)
    thdot'   = clip(thdot + (3 g / (2 l) sin(th) + 3 / (m l^2) u) dt, -max_speed, max_speed)
    th'      = th + thdot' dt                      (semi-implicit Euler, th not wrapped)

with g = 10, m = 1, l = 1, dt = 0.05, max_torque = 2, max_speed = 8 and θ = 0 upright.
The state is ``x = (θ, θ̇)``; the policy observation is ``(cos θ, sin θ, θ̇)``
(:meth:`GymPendulum.observe`). The domain is Gymnasium's state space [−π, π) × [−8, 8].
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch

from lyapverify.systems.base import System


class GymPendulum(System):
    """``x: [B, 2] = (θ, θ̇)``, ``u: [B, 1]`` torque."""

    name: ClassVar[str] = "gym_pendulum"
    state_names: ClassVar[tuple[str, ...]] = ("theta", "theta_dot")
    control_names: ClassVar[tuple[str, ...]] = ("u",)
    obs_names: ClassVar[tuple[str, ...]] = ("cos_theta", "sin_theta", "theta_dot")
    periodic: ClassVar[tuple[int, ...]] = (0,)  # state indices that are angles
    defaults: ClassVar[dict] = {
        "g": 10.0,
        "m": 1.0,
        "l": 1.0,
        "dt": 0.05,
        "max_torque": 2.0,
        "max_speed": 8.0,
    }

    def __init__(self, params=None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        self.set_limits(
            x_eq=[0.0, 0.0],
            u_eq=[0.0],
            u_lower=[-p["max_torque"]],
            u_upper=[p["max_torque"]],
            domain_lower=[-math.pi, -p["max_speed"]],
            domain_upper=[math.pi, p["max_speed"]],
        )

    @property
    def obs_dim(self) -> int:
        return 3

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, 2]``, ``u: [B, 1]`` -> ``x_next: [B, 2]`` (Gymnasium's update)."""
        p = self.params
        th, thdot = x[:, 0:1], x[:, 1:2]
        u = torch.clamp(u, -p["max_torque"], p["max_torque"])
        acc = 3.0 * p["g"] / (2.0 * p["l"]) * torch.sin(th) + 3.0 / (p["m"] * p["l"] ** 2) * u
        new_thdot = torch.clamp(thdot + acc * p["dt"], -p["max_speed"], p["max_speed"])
        new_th = th + new_thdot * p["dt"]
        return torch.cat([new_th, new_thdot], dim=1)

    def observe(self, x: torch.Tensor) -> torch.Tensor:
        """``x: [B, 2]`` -> ``obs: [B, 3] = (cos θ, sin θ, θ̇)`` (Gymnasium's observation)."""
        return torch.cat([torch.cos(x[:, 0:1]), torch.sin(x[:, 0:1]), x[:, 1:2]], dim=1)

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """The same state with θ wrapped into [−π, π)."""
        th = torch.remainder(x[:, 0:1] + math.pi, 2 * math.pi) - math.pi
        return torch.cat([th, x[:, 1:2]], dim=1)
