"""The plant interface every system implements.

A :class:`System` is a discrete-time plant ``x_{k+1} = f(x_k, u_k)`` (eq:controlled_system),
written with torch ops only so that it can be batched, differentiated, exported to ONNX
and bounded by the bound engine. Built-in systems use explicit Euler with ``dt``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from lyapverify.errors import SpecError


@dataclass(frozen=True)
class RateChannel:
    """``x+_j = x_j + kappa (a . u)`` for every state and control: ``j`` the state's index,
    ``a: [m]`` the combination of controls that drives it."""

    j: int
    kappa: float
    a: tuple[float, ...]


@dataclass(frozen=True)
class Symmetry:
    """A linear symmetry of the plant: ``f(S x, P u) = S f(x, u)`` for every x, u, with
    ``S = diag(state_signs)`` (``[n]``, each +-1) and ``P`` the permutation ``u -> u[:,
    control_order]`` (``[m]`` indices). It maps the equilibrium, the control box and the domain
    X onto themselves, so the image of a state of X (or of a box inside X) lies in X."""

    state_signs: tuple[float, ...]
    control_order: tuple[int, ...]

    def states(self, x: torch.Tensor) -> torch.Tensor:
        """``S x``: ``x: [B, n]`` (or ``[n]``) -> the same shape."""
        return x * torch.as_tensor(self.state_signs, dtype=x.dtype, device=x.device)

    def controls(self, u: torch.Tensor) -> torch.Tensor:
        """``P u``: ``u: [B, m]`` -> ``[B, m]``."""
        return u[..., list(self.control_order)]

    def box(self, lo: torch.Tensor, up: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The image ``(lo', up')`` (each ``[n]``) of the box ``[lo, up]`` under ``S``."""
        a, b = self.states(lo), self.states(up)
        return torch.minimum(a, b), torch.maximum(a, b)


class System(nn.Module):
    """Discrete-time plant ``f(x, u)``.

    Subclasses set the class attributes, define ``defaults`` (the parameters, each
    overridable from the spec) and implement :meth:`step`.

    Buffers (float tensors, moved with ``.to(device, dtype)``):
      ``x_eq [n]``, ``u_eq [m]``: the equilibrium, ``f(x_eq, u_eq) = x_eq``;
      ``u_lower [m]``, ``u_upper [m]``: control limits (may be +-inf);
      ``domain_lower [n]``, ``domain_upper [n]``: the default domain X.
    """

    name: ClassVar[str] = "system"
    state_names: ClassVar[tuple[str, ...]] = ()
    control_names: ClassVar[tuple[str, ...]] = ()
    defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, params: Mapping[str, Any] | None = None, *, where: str = "system.params"):
        super().__init__()
        params = dict(params or {})
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise SpecError(
                f"unknown parameter {unknown[0]!r} for system {self.name!r}; "
                f"expected one of {', '.join(sorted(self.defaults))}",
                where=where,
            )
        self.params: dict[str, Any] = {**self.defaults, **params}

    # -- to implement -------------------------------------------------------------------
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, n]``, ``u: [B, m]`` -> ``x_next: [B, n]``."""
        raise NotImplementedError

    def rate_channel(self, state: str, *, where: str = "controller.guard.state") -> RateChannel:
        """The control channel of ``state`` when its step is ``x+_j = x_j + kappa (a . u)``
        exactly (a rate state driven by one combination of the controls); systems that have
        one override this. Used by :class:`lyapverify.nets.RateGuard`."""
        raise SpecError(
            f"system {self.name!r} has no rate channel for state {state!r}", where=where
        )

    def symmetries(self) -> tuple[Symmetry, ...]:
        """The plant's linear symmetries other than the identity (:class:`Symmetry`); none by
        default. Training uses them to search the images of the verifier's counterexamples."""
        return ()

    # -- common -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.x_eq.shape[0])

    @property
    def m(self) -> int:
        return int(self.u_eq.shape[0])

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(x, u)

    def set_limits(
        self,
        *,
        x_eq: Any,
        u_eq: Any,
        u_lower: Any,
        u_upper: Any,
        domain_lower: Any,
        domain_upper: Any,
    ) -> None:
        """Register the equilibrium, control limits and default domain as buffers."""
        for key, val in dict(
            x_eq=x_eq,
            u_eq=u_eq,
            u_lower=u_lower,
            u_upper=u_upper,
            domain_lower=domain_lower,
            domain_upper=domain_upper,
        ).items():
            self.register_buffer(key, torch.as_tensor(val, dtype=torch.get_default_dtype()))

    def describe(self) -> dict[str, Any]:
        """JSON-safe description for reports."""
        return {
            "name": self.name,
            "params": {k: v for k, v in self.params.items()},
            "state_names": list(self.state_names),
            "x_eq": self.x_eq.tolist(),
            "u_eq": self.u_eq.tolist(),
            "u_lower": self.u_lower.tolist(),
            "u_upper": self.u_upper.tolist(),
            "domain_lower": self.domain_lower.tolist(),
            "domain_upper": self.domain_upper.tolist(),
        }
