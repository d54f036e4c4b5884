"""Inverted pendulum (Appendix F), explicit Euler with dt = 0.05.

State ``x = [theta, theta_dot]`` (upright at ``theta = 0``), control ``u`` (torque):

    theta_ddot     = (g / l) sin(theta) - beta / (m l^2) theta_dot + u / (m l^2)
    theta_next     = theta     + dt * theta_dot      (OLD velocity: plain explicit Euler)
    theta_dot_next = theta_dot + dt * theta_ddot

This is the formula of the external cases (``case.json``, ``reference.py``) and of
Yang et al.'s ``SecondOrderDiscreteTimeSystem`` with both integrations ExplicitEuler.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from lyapverify.systems.base import System


class Pendulum(System):
    name = "pendulum"
    state_names = ("theta", "theta_dot")
    control_names = ("u",)
    defaults = {
        "g": 9.81,  # gravity [m/s^2]
        "m": 0.15,  # mass [kg]
        "l": 0.5,  # length [m]
        "beta": 0.1,  # damping
        "dt": 0.05,  # Euler step [s]
        "u_max": 6.0,  # |u| <= u_max [Nm]
        "x_max": 12.0,  # default domain X = [-x_max, x_max]^2
    }

    def __init__(self, params: Mapping[str, Any] | None = None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        u_max, x_max = float(p["u_max"]), float(p["x_max"])
        self.set_limits(
            x_eq=[0.0, 0.0],
            u_eq=[0.0],
            u_lower=[-u_max],
            u_upper=[u_max],
            domain_lower=[-x_max, -x_max],
            domain_upper=[x_max, x_max],
        )
        ml2 = float(p["m"]) * float(p["l"]) ** 2
        self._g_over_l = float(p["g"]) / float(p["l"])
        self._damp = float(p["beta"]) / ml2
        self._inv_ml2 = 1.0 / ml2
        self._dt = float(p["dt"])

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, 2]``, ``u: [B, 1]`` -> ``x_next: [B, 2]``."""
        theta, theta_dot = x[:, 0:1], x[:, 1:2]
        theta_ddot = self._g_over_l * torch.sin(theta) - self._damp * theta_dot + self._inv_ml2 * u
        return torch.cat([theta + self._dt * theta_dot, theta_dot + self._dt * theta_ddot], dim=1)
