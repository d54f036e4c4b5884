"""The generalized (M-step) decrease F for constant weights sigma.

eq:lyapunov_residual / eq:generalized_loss::

    F(x_k) = (1/M) sum_{i=1..M} sigma_i V(x_{k+i}) - (1 - alpha) V(x_k),
    x_{k+i+1} = f(x_{k+i}, pi(x_{k+i})).

The condition asks F(x) <= 0; eq:weights_condition asks (1/M) sum sigma_i >= 1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn


def closed_loop_step(system: nn.Module, controller: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``x_{k+1} = f(x_k, pi(x_k))``: ``x: [B, n] -> [B, n]`` (eq:closed_loop)."""
    return system(x, controller(x))


def rollout(system: nn.Module, controller: nn.Module, x: torch.Tensor, M: int) -> torch.Tensor:
    """The M future states ``x_{k+1..k+M}`` of the closed loop: ``x: [B, n] -> [B, M, n]``."""
    states = []
    for _ in range(int(M)):
        x = closed_loop_step(system, controller, x)
        states.append(x)
    return torch.stack(states, dim=1)


def generalized_decrease(
    V: Callable[[torch.Tensor], torch.Tensor],
    xs: torch.Tensor,
    x: torch.Tensor,
    sigma: Sequence[float] | torch.Tensor,
    alpha: float,
) -> torch.Tensor:
    """``F(x): [B]`` (eq:generalized_loss) from ``xs = rollout(...): [B, M, n]`` and ``x: [B, n]``."""
    B, M, n = xs.shape
    sigma = torch.as_tensor(sigma, dtype=xs.dtype, device=xs.device).reshape(-1)
    if sigma.numel() != M:
        raise ValueError(f"sigma has {sigma.numel()} entries, the rollout has M={M} steps")
    V_future = V(xs.reshape(B * M, n)).reshape(B, M)
    V_now = V(x).reshape(B)
    return (V_future * sigma).sum(dim=1) / M - (1.0 - float(alpha)) * V_now
