"""The generalized (M-step) decrease F, for constant weights and for a weight network.

eq:lyapunov_residual / eq:generalized_loss::

    F(x_k) = (1/M) sum_{i=1..M} sigma_i V(x_{k+i}) - (1 - alpha) V(x_k),
    x_{k+i+1} = f(x_{k+i}, pi(x_{k+i})).

The condition asks F(x) <= 0; eq:weights_condition asks (1/M) sum sigma_i >= 1. The
weights are the constants sigma_i (§4, §6) or, for an RL certificate, a network's output
sigma(x_k) (§5): :func:`decrease` takes either, and every F in the package is computed by it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import torch
from torch import nn

Weights = Sequence[float] | torch.Tensor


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


def _stacked_sum(V_next: torch.Tensor, sigma: Weights) -> torch.Tensor:
    """``(1/M) sum_i sigma_i V_i`` for ``V_next: [B, M]``, ``sigma: [M]`` or ``[B, M]`` -> ``[B]``."""
    M = V_next.shape[-1]
    if not isinstance(sigma, torch.Tensor):
        sigma = torch.as_tensor(sigma, dtype=V_next.dtype, device=V_next.device)
    return (V_next * sigma).sum(dim=-1) / M


def _running_sum(V_next: Iterable[torch.Tensor], sigma: Weights) -> torch.Tensor:
    """``(1/M) sum_i sigma_i V_i`` with ``V_next`` one tensor per step (``[B, 1]`` or ``[B]``),
    added in step order. Constant weights (M floats) enter as the constants ``sigma_i / M``; a
    weight tensor ``sigma: [B, M]`` multiplies each step and the sum is divided by M. M is a
    Python int (no shape read), so an exported graph holds it as a constant."""
    acc = None
    if isinstance(sigma, torch.Tensor):
        steps = 0
        for i, V in enumerate(V_next):
            term = sigma[:, i : i + 1] * V
            acc = term if acc is None else acc + term
            steps = i + 1
        return acc / steps
    M = len(sigma)
    for i, V in enumerate(V_next):
        term = (float(sigma[i]) / M) * V
        acc = term if acc is None else acc + term
    return acc


def weighted_future(V_next: torch.Tensor | Iterable[torch.Tensor], sigma: Weights) -> torch.Tensor:
    """``(1/M) sum_{i=1..M} sigma_i V(x_{k+i})``, the first term of F.

    ``V_next``: ``[B, M]`` (summed over its last axis; ``sigma`` ``[M]`` or ``[B, M]``), or the
    M values ``V(x_{k+i})`` one step at a time (``[B, 1]`` or ``[B]`` each; ``sigma`` M floats
    or a tensor ``[B, M]``), consumed lazily so that an exported graph holds each step's term
    right after that step. The forms differ only in the order of the floating-point sums.
    """
    if isinstance(V_next, torch.Tensor):
        return _stacked_sum(V_next, sigma)
    return _running_sum(V_next, sigma)


def decrease(
    V_now: torch.Tensor,
    V_next: torch.Tensor | Iterable[torch.Tensor],
    sigma: Weights,
    alpha: float,
) -> torch.Tensor:
    """F (eq:generalized_loss) from ``V_now = V(x_k)`` (``[B]``, or ``[B, 1]`` with per-step
    ``[B, 1]`` values) and ``V_next`` as in :func:`weighted_future`; shaped as ``V_now``."""
    future = weighted_future(V_next, sigma)
    return future - (1.0 - float(alpha)) * V_now


def negated_decrease(
    V_now: torch.Tensor,
    V_next: torch.Tensor | Iterable[torch.Tensor],
    sigma: Weights,
    alpha: float,
) -> torch.Tensor:
    """``-F``, written ``(1 - alpha) V(x_k) - (1/M) sum_i sigma_i V(x_{k+i})``: the decrease
    column of the verified graphs (:mod:`lyapverify.unroll`, :mod:`lyapverify.rl.formal`)."""
    future = weighted_future(V_next, sigma)
    return (1.0 - float(alpha)) * V_now - future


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
    return decrease(V_now, V_future, sigma, alpha)
