"""Path tracking of a circular path at constant speed (Appendix F), explicit Euler dt = 0.05.

State ``x = [d_e, theta_e]`` (lateral distance, heading error), control ``u`` (steering).
Two curvature terms are available (``curvature_form``):

- ``paper`` (default, Appendix F)::

      d_e_dot     = v sin(theta_e)
      theta_e_dot = v u / L - cos(theta_e) / (R - d_e)

  equilibrium ``u_eq = L / (v R)`` (0.05 for the defaults);

- ``yang`` (Yang et al.'s code, the external cases' ``case.json`` / ``reference.py``)::

      theta_e_dot = v u / L - cos(theta_e) / (R / v - sin(theta_e))

  equilibrium ``u_eq = L / R`` (0.1 for the defaults).

``x_next = x + dt * [d_e_dot, theta_e_dot]``. The origin is the equilibrium in both forms.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from lyapverify.errors import SpecError
from lyapverify.systems.base import System

CURVATURE_FORMS = ("paper", "yang")


class PathTracking(System):
    name = "path_tracking"
    state_names = ("d_e", "theta_e")
    control_names = ("u",)
    defaults = {
        "speed": 2.0,  # v [m/s]
        "length": 1.0,  # wheelbase L [m]
        "radius": 10.0,  # path radius R [m]
        "dt": 0.05,
        "u_max": 0.84,  # |u| <= u_max
        "x_max": 3.0,  # default domain X = [-x_max, x_max]^2
        "curvature_form": "paper",  # paper | yang
    }

    def __init__(self, params: Mapping[str, Any] | None = None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        form = p["curvature_form"]
        if form not in CURVATURE_FORMS:
            raise SpecError(
                f"curvature_form must be one of {', '.join(CURVATURE_FORMS)}, got {form!r}",
                where=where,
            )
        self._v, self._L, self._R = float(p["speed"]), float(p["length"]), float(p["radius"])
        self._dt = float(p["dt"])
        self._form = form
        # u_eq: theta_e_dot = 0 at the origin.
        u_eq = self._L / (self._v * self._R) if form == "paper" else self._L / self._R
        u_max, x_max = float(p["u_max"]), float(p["x_max"])
        self.set_limits(
            x_eq=[0.0, 0.0],
            u_eq=[u_eq],
            u_lower=[-u_max],
            u_upper=[u_max],
            domain_lower=[-x_max, -x_max],
            domain_upper=[x_max, x_max],
        )

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, 2]``, ``u: [B, 1]`` -> ``x_next: [B, 2]``."""
        d, th = x[:, 0:1], x[:, 1:2]
        if self._form == "paper":
            curv = torch.cos(th) / (self._R - d)
        else:
            curv = torch.cos(th) / (self._R / self._v - torch.sin(th))
        d_dot = self._v * torch.sin(th)
        th_dot = (self._v / self._L) * u - curv
        return torch.cat([d + self._dt * d_dot, th + self._dt * th_dot], dim=1)
