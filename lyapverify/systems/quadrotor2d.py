"""Planar (2D) quadrotor (Appendix F, ``appendix:dynamics``).

State ``x = [x, z, theta, x_dot, z_dot, theta_dot]``, controls the two rotor thrusts
``u = [u1, u2]``:

    x_ddot     = -(1/m) sin(theta) (u1 + u2)
    z_ddot     =  (1/m) cos(theta) (u1 + u2) - g
    theta_ddot =  (l / I) (u1 - u2)

Velocities always take an explicit Euler step, ``v+ = v + dt a``. The positions q take one of
two (``position_integration``), which give the two plants in use:

- ``explicit_euler`` (the default, with the default ``dt = 0.05``): ``q+ = q + dt v`` (the OLD
  velocities). This is the plant the paper states; Appendix F says: "All systems are
  discretized using explicit Euler integration with a time step of Δt = 0.05 s".
- ``midpoint``: ``q+ = q + dt (v + v+) / 2``. With ``{dt: 0.01, position_integration:
  midpoint}`` this is the 2D quadrotor benchmark plant of Yang et al. (2024), on whose systems
  the paper evaluates ("We evaluate our generalized Lyapunov synthesis approach on three
  systems presented in [Yang et al. 2024]: inverted pendulum, path tracking, and 2D
  quadrotor"); their ``create_quadrotor2d_model`` is ``SecondOrderDiscreteTimeSystem`` with
  ``dt = 0.01`` and a midpoint position step.

The hover equilibrium is explicit: ``x_eq = 0``, ``u_eq = (mg/2, mg/2)``, and ``u`` is limited
to ``[0, thrust_ratio * u_eq]`` per rotor (2.5 in the paper).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch

from lyapverify.errors import SpecError
from lyapverify.systems.base import RateChannel, Symmetry, System

POSITION_INTEGRATIONS = ("explicit_euler", "midpoint")


class Quadrotor2D(System):
    name = "quadrotor2d"
    state_names = ("x", "z", "theta", "x_dot", "z_dot", "theta_dot")
    control_names = ("u1", "u2")
    defaults = {
        "m": 0.486,  # mass [kg]
        "l": 0.25,  # arm length [m]
        "I": 0.00383,  # inertia [kg m^2]
        "g": 9.81,
        "dt": 0.05,
        "thrust_ratio": 2.5,  # u_i in [0, thrust_ratio * u_eq]
        "pos_max": 0.75,  # X: |x|, |z| <= pos_max
        "theta_max": math.pi / 2,  # |theta| <= theta_max
        "vel_max": 4.0,  # |x_dot|, |z_dot| <= vel_max
        "omega_max": 3.0,  # |theta_dot| <= omega_max
        "position_integration": "explicit_euler",  # explicit_euler | midpoint
    }

    def __init__(self, params: Mapping[str, Any] | None = None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        self._m, self._l, self._I = float(p["m"]), float(p["l"]), float(p["I"])
        self._g, self._dt = float(p["g"]), float(p["dt"])
        if p["position_integration"] not in POSITION_INTEGRATIONS:
            raise SpecError(
                "position_integration must be one of "
                f"{', '.join(POSITION_INTEGRATIONS)}, got {p['position_integration']!r}",
                where=where,
            )
        self._midpoint = p["position_integration"] == "midpoint"
        u_eq = self._m * self._g / 2.0  # hover: (u1 + u2) / m = g at theta = 0
        u_hi = float(p["thrust_ratio"]) * u_eq
        pm, tm, vm, om = (float(p[k]) for k in ("pos_max", "theta_max", "vel_max", "omega_max"))
        self.set_limits(
            x_eq=[0.0] * 6,
            u_eq=[u_eq, u_eq],
            u_lower=[0.0, 0.0],
            u_upper=[u_hi, u_hi],
            domain_lower=[-pm, -pm, -tm, -vm, -vm, -om],
            domain_upper=[pm, pm, tm, vm, vm, om],
        )

    def rate_channel(self, state: str, *, where: str = "controller.guard.state") -> RateChannel:
        """theta_dot: ``theta_dot+ = theta_dot + dt (l / I) (u1 - u2)``."""
        if state != "theta_dot":
            raise SpecError(
                f"system {self.name!r} has a rate channel for theta_dot only, not {state!r}",
                where=where,
            )
        return RateChannel(5, self._dt * self._l / self._I, (1.0, -1.0))

    def symmetries(self) -> tuple[Symmetry, ...]:
        """The mirror ``x -> -x``: x, theta, x_dot and theta_dot change sign and the rotors
        swap (u1 <-> u2); z and z_dot keep theirs (gravity). X, x* and u* are mirror-symmetric."""
        return (Symmetry((-1.0, 1.0, -1.0, -1.0, 1.0, -1.0), (1, 0)),)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, 6]``, ``u: [B, 2]`` -> ``x_next: [B, 6]``."""
        theta = x[:, 2:3]
        vel = x[:, 3:6]
        u1, u2 = u[:, 0:1], u[:, 1:2]
        thrust = (u1 + u2) * (1.0 / self._m)
        x_ddot = -torch.sin(theta) * thrust
        z_ddot = torch.cos(theta) * thrust - self._g
        theta_ddot = (self._l / self._I) * (u1 - u2)
        acc = torch.cat([x_ddot, z_ddot, theta_ddot], dim=1)
        vel_next = vel + self._dt * acc
        if self._midpoint:  # q+ = q + dt (v + v+) / 2
            return torch.cat([x[:, 0:3] + (0.5 * self._dt) * (vel + vel_next), vel_next], dim=1)
        return torch.cat([x[:, 0:3] + self._dt * vel, vel_next], dim=1)
