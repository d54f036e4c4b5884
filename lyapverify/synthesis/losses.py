"""The §6 training losses and their bound-based (certified-training) counterparts.

Point losses (on states ``x: [B, n]`` of the dataset D):

- :func:`domain_violation` H (eq:stability_loss): ``sum_{i=1..M} ||relu(x_{k+i} - up) +
  relu(lo - x_{k+i})||_1`` over **all** M future states;
- :func:`stability_loss` (eq:stability_loss):
  ``relu(min(relu(F) + c0 H, rho - V))``, with F from eq:generalized_loss;
- :func:`region_loss`: ``sum_j relu(V(x_j) / rho - 1)`` over candidate states;
- :func:`l1_penalty`: ``||theta, phi||_1`` over the trainable weights.

Certified training (CT-BaB, adapted to the M-step condition): :func:`box_loss` is
eq:stability_loss with the CROWN bounds of the unrolled condition over a box in place of
the point values (upper bound of F, lower bounds of the M n box margins, lower bound of
V), so that a box with zero loss is proven. :func:`size_loss` makes the fraction of X
inside {V <= rho} an explicit target.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import nn

from lyapverify.certificate import generalized_decrease, rollout


def domain_violation(xs: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """H (eq:stability_loss): ``xs: [B, M, n]`` (the rollout ``x_{k+1..k+M}``) -> ``[B]``.

    ``sum_i ||relu(x_{k+i} - x_up) + relu(x_lo - x_{k+i})||_1``, summed over every step i.
    """
    lo, up = lower.reshape(1, 1, -1), upper.reshape(1, 1, -1)
    return (torch.relu(xs - up) + torch.relu(lo - xs)).sum(dim=(1, 2))


def stability_loss(
    F: torch.Tensor, H: torch.Tensor, V: torch.Tensor, rho: float | torch.Tensor, c0: float
) -> torch.Tensor:
    """eq:stability_loss per state: ``relu(min(relu(F) + c0 H, rho - V))``; all ``[B]``."""
    return torch.relu(torch.minimum(torch.relu(F) + float(c0) * H, rho - V))


def condition_terms(
    system: nn.Module,
    controller: nn.Module,
    lyapunov: nn.Module,
    x: torch.Tensor,
    M: int,
    sigma: Sequence[float],
    alpha: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(F [B], H [B], V(x) [B])`` at ``x: [B, n]`` by simulating the closed loop M steps."""
    xs = rollout(system, controller, x, M)  # [B, M, n]
    F = generalized_decrease(lyapunov, xs, x, sigma, alpha)
    H = domain_violation(xs, lower, upper)
    return F, H, lyapunov(x).reshape(-1)


def linearised_excess(
    A: torch.Tensor, P: torch.Tensor, sigma: Sequence[float], alpha: float
) -> torch.Tensor:
    """eq:verifier_condition linearised for ``V = x^T P x`` and closed-loop Jacobians
    ``A: [K, n, n]``: ``sum relu(eig(C^-1 G C^-T))`` per Jacobian, ``[K]``, with
    ``G = (1/M) sum_i sigma_i (A^i)^T P A^i - (1 - alpha) P`` and ``P = C C^T`` (zero iff
    the linearisation decreases V at relative rate alpha)."""
    M = len(sigma)
    G = -(1.0 - alpha) * P.expand_as(A)
    Ai = torch.eye(A.shape[1], dtype=A.dtype, device=A.device).expand_as(A)
    for i in range(M):
        Ai = A @ Ai
        G = G + (float(sigma[i]) / M) * (Ai.transpose(1, 2) @ P @ Ai)
    C = torch.linalg.cholesky(P).expand_as(A)
    S = torch.linalg.solve_triangular(C, G, upper=False)
    S = torch.linalg.solve_triangular(C, S.transpose(1, 2), upper=False)  # C^-1 G C^-T
    return torch.relu(torch.linalg.eigvalsh(0.5 * (S + S.transpose(1, 2)))).sum(1)


def l1_ball_vertices(G: torch.Tensor, rtol: float = 1e-9) -> torch.Tensor:
    """Vertices of ``{d : ||G d||_1 <= 1}`` for ``G: [r, n]`` of rank n, as directions scaled
    to ``max_i |d_i| = 1``: ``[K, n]``. A vertex lies on n - 1 independent kink planes
    ``g_i^T d = 0``, so every (n - 1)-subset of rows whose null space is a line gives ``+-d``.
    On the boundary ``||G d||_1 = 1`` the linearised eq:generalized_loss is convex in d
    (sigma >= 0), so its maximum over that boundary is at one of these vertices."""
    r, n = G.shape
    if n == 1:
        d = torch.ones(1, 1, dtype=G.dtype, device=G.device)
        return torch.cat([d, -d])
    subsets = torch.combinations(torch.arange(r, device=G.device), n - 1)  # [S, n - 1]
    _, s, Vh = torch.linalg.svd(G[subsets], full_matrices=True)  # G[subsets]: [S, n - 1, n]
    d = Vh[:, -1, :]  # [S, n]: null direction of each subset
    line = s[:, -1] > rtol * float(G.abs().max())  # the subset's rows are independent
    d = d[line]
    d = d / d.abs().amax(dim=1, keepdim=True)
    return torch.cat([d, -d])


def region_loss(V_candidates: torch.Tensor, rho: float | torch.Tensor) -> torch.Tensor:
    """§6 ``L_region = sum_j relu(V(x_j) / rho - 1)``: ``V_candidates: [N]`` -> scalar."""
    return torch.relu(V_candidates.reshape(-1) / rho - 1.0).sum()


def l1_penalty(modules: Iterable[nn.Module]) -> torch.Tensor:
    """``||theta, phi||_1``: the sum of |w| over every trainable parameter of ``modules``."""
    total = None
    for mod in modules:
        for p in mod.parameters():
            if p.requires_grad:
                t = p.abs().sum()
                total = t if total is None else total + t
    return total if total is not None else torch.zeros(())


def size_loss(V_samples: torch.Tensor, rho: float | torch.Tensor, target: float) -> torch.Tensor:
    """Explicit target for the fraction of X inside {V <= rho}.

    ``V_samples: [N]`` at uniform samples of X. If fewer than ``target * N`` of them lie in
    the set, penalise ``relu(V / rho - 1)`` (mean) on the ``ceil(target * N)`` samples of
    smallest V (the easiest ones to bring in); else 0.
    """
    v = V_samples.reshape(-1)
    k = min(int(torch.ceil(torch.tensor(float(target) * v.numel()))), v.numel())
    if k <= 0 or int((v <= rho).sum()) >= k:
        return v.sum() * 0.0
    easiest = torch.topk(v, k, largest=False).values
    return torch.relu(easiest / rho - 1.0).mean()


def box_loss(
    lb: torch.Tensor,
    scale: torch.Tensor,
    rho: float | torch.Tensor,
    c0: float,
    margin_slice: slice,
    decrease_index: int = 0,
    level_index: int = -1,
) -> torch.Tensor:
    """Certified counterpart of eq:stability_loss per box: ``[B]``.

    ``lb: [B, K]`` lower bounds of the unrolled condition's outputs over each box
    (``[-F, margins, V - rho]``, :class:`lyapverify.unroll.UnrolledCondition`), so
    ``ub(F) = -lb[:, 0]``, ``lb(V) = lb[:, -1] + rho``. ``scale: [B]`` > 0 normalises F
    (V at a point of the box, clamped). The loss is
    ``relu(min(relu(ub F) / scale + c0 sum relu(-lb margin), (rho - lb V) / rho))``:
    zero exactly when the box is proven by these bounds (decrease side or level side).
    """
    ubF = -lb[:, decrease_index]
    exits = torch.relu(-lb[:, margin_slice]).sum(dim=1)
    dec = torch.relu(ubF) / scale + float(c0) * exits
    lvl = -lb[:, level_index] / rho  # (rho - lb V) / rho
    return torch.relu(torch.minimum(dec, lvl))


def proven_by_bounds(lb: torch.Tensor, margin_slice: slice, tol: float = 0.0) -> torch.Tensor:
    """eq:verifier_condition proven on each box from ``lb: [B, K]``: bool ``[B]``.

    Level side: ``lb(V - rho) >= 0``; decrease side: ``lb(-F) >= -tol`` and every margin
    ``>= -tol``.
    """
    dec = (lb[:, 0] >= -tol) & (lb[:, margin_slice] >= -tol).all(dim=1)
    return dec | (lb[:, -1] >= 0)
