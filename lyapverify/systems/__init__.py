"""Built-in plants. ``get_system(name, params)`` builds one by name.

Each lives in its own module and subclasses :class:`lyapverify.systems.base.System`.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from lyapverify.errors import SpecError
from lyapverify.systems.base import System

# name -> "module:Class"; imported lazily.
SYSTEMS: dict[str, str] = {
    "pendulum": "lyapverify.systems.pendulum:Pendulum",
    "path_tracking": "lyapverify.systems.path_tracking:PathTracking",
    "quadrotor2d": "lyapverify.systems.quadrotor2d:Quadrotor2D",
    "linear": "lyapverify.systems.linear:LinearSystem",
    "gym_pendulum": "lyapverify.systems.gym_pendulum:GymPendulum",
    "cartpole": "lyapverify.systems.cartpole:CartpoleSwingup",
}


def system_class(name: str, where: str = "system.name") -> type[System]:
    if name not in SYSTEMS:
        raise SpecError(
            f"unknown system {name!r}; expected one of {', '.join(sorted(SYSTEMS))}", where=where
        )
    module, cls = SYSTEMS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def get_system(name: str, params: Mapping[str, Any] | None = None) -> System:
    return system_class(name)(params)


__all__ = ["SYSTEMS", "System", "get_system", "system_class"]
