"""Generalized Lyapunov certificates for a fixed RL policy (paper §5, Appendix D).

V's input is the policy's observation ``obs = observe(x)`` — (cos θ, sin θ, θ̇) for the
pendulum, (x, cos θ, sin θ, ẋ, θ̇) for the cartpole (§5's state representation) — so V is
continuous and 2π-periodic in θ and sees what J sees. Over it (eq:practical_V)::

    V(x) = |J(x) − J(x_eq)| + |φ(x) − φ(x_eq)| + β ‖obs(x) − obs(x_eq)‖²

with x_eq the *practical* equilibrium: where the closed loop settles when it starts exactly
at the upright state (:func:`estimate_equilibrium`). V(x_eq) = 0 and V > 0 wherever
obs(x) ≠ obs(x_eq) (for the pendulum ‖obs − obs_eq‖² = 2 − 2 cos(θ − θ_eq) + (θ̇ − θ̇_eq)²).

The step-weight network σ(x) ∈ R^M_{≥0} ends in ``M · softmax`` so (1/M) Σ σ_i = 1, and
(eq:lyapunov_residual)::

    F(x_k) = (1/M) Σ_{i=1..M} σ_i(x_k) V(x_{k+i}) − (1 − ᾱ) V(x_k)

uses **all** M future states. Training minimises (eq:training_loss) mean ReLU(F) over
rollouts of the fixed policy that start outside the δ-ball around the origin
(Remark rem:remove_origin_ball). Since π (and so J along a rollout) is fixed, the rollouts
and their J values are computed once, batched, before training.

Networks are Gemm + LeakyRelu (+ Abs, Mul, ReduceSum, Softmax): inside the bound engine's
operator set, so the exported certificate can later be proven formally.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lyapverify.errors import UserError
from lyapverify.rl.policies import Policy
from lyapverify.rl.train import rollout_states, wrap_states
from lyapverify.systems.base import System


# -- networks -----------------------------------------------------------------------------
def mlp(
    in_dim: int, out_dim: int, width: int = 64, depth: int = 3, slope: float = 0.01
) -> nn.Sequential:
    """``depth`` hidden layers of ``width`` with LeakyReLU, then a linear output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, width), nn.LeakyReLU(slope)]
        d = width
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def kaiming_init(net: nn.Sequential, slope: float = 0.01) -> None:
    """Kaiming-normal weights (fan-in, leaky ReLU gain), zero biases (Appendix D)."""
    for m in net.modules():
        if isinstance(m, nn.Linear):
            nn.init.kaiming_normal_(m.weight, a=slope, nonlinearity="leaky_relu")
            nn.init.zeros_(m.bias)


class StepWeights(nn.Module):
    """σ(x) = M · softmax(net(obs)): ``obs [B, d] -> [B, M]``, (1/M) Σ σ_i = 1."""

    def __init__(self, obs_dim: int, M: int, width: int = 64, depth: int = 3):
        super().__init__()
        self.M = int(M)
        self.net = mlp(obs_dim, self.M, width, depth)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.M * torch.softmax(self.net(obs), dim=-1)


class Certificate(nn.Module):
    """V of eq:practical_V: ``obs [B, d] -> V [B, 1]`` (J inside, for export).

    ``value``: J as a module (may be ``None`` when only :meth:`from_J` is used);
    ``obs_eq [d]``: observation of the practical equilibrium; ``J_eq``: J(obs_eq).
    """

    def __init__(
        self,
        value: nn.Module | None,
        obs_eq: torch.Tensor,
        J_eq: float,
        beta: float,
        width: int = 64,
        depth: int = 3,
    ):
        super().__init__()
        d = int(obs_eq.shape[-1])
        self.value = value
        self.phi = mlp(d, 1, width, depth)
        kaiming_init(self.phi)
        self.register_buffer("obs_eq", obs_eq.detach().reshape(1, d).clone())
        self.register_buffer("J_eq", torch.as_tensor(float(J_eq)).reshape(1, 1))
        self.beta = float(beta)

    def from_J(self, obs: torch.Tensor, J: torch.Tensor) -> torch.Tensor:
        """V given precomputed ``J: [B, 1]`` at ``obs: [B, d]`` -> ``[B, 1]``."""
        phi_eq = self.phi(self.obs_eq)
        dx = obs - self.obs_eq
        return (
            torch.abs(J - self.J_eq)
            + torch.abs(self.phi(obs) - phi_eq)
            + self.beta * torch.sum(dx * dx, dim=-1, keepdim=True)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.value is None:
            raise RuntimeError("this certificate has no value module; use from_J")
        return self.from_J(obs, self.value(obs))


def lyapunov_residual(V_traj: torch.Tensor, sigma: torch.Tensor, alpha: float) -> torch.Tensor:
    """eq:lyapunov_residual. ``V_traj: [B, M+1]`` = V(x_k), V(x_{k+1}), …, V(x_{k+M});
    ``sigma: [B, M]`` -> ``F: [B]``. Every one of the M future states is used."""
    M = sigma.shape[-1]
    if V_traj.shape[-1] != M + 1:
        raise ValueError(f"V_traj has {V_traj.shape[-1]} states, expected M + 1 = {M + 1}")
    return (sigma * V_traj[:, 1:]).sum(dim=-1) / M - (1.0 - alpha) * V_traj[:, 0]


# -- the equilibrium and the data ----------------------------------------------------------
def observe(system: System, x: torch.Tensor) -> torch.Tensor:
    """The policy's observation of ``x: [B, n]`` (the state itself for systems without one)."""
    fn = getattr(system, "observe", None)
    return fn(x) if fn is not None else x


@torch.no_grad()
def estimate_equilibrium(
    system: System, policy: Policy, steps: int = 1000, tail: int = 100
) -> tuple[torch.Tensor, dict[str, Any]]:
    """The practical equilibrium: roll the policy out from the upright state ``system.x_eq``
    itself (no reset in between) and average the last ``tail`` states.

    Returns ``x_eq [n]`` and ``{"start", "steps", "tail", "spread"}`` (spread: max distance of a
    tail state from the average; small when the closed loop really settles there).
    """
    x0 = system.x_eq.reshape(1, -1).clone()
    traj = wrap_states(system, rollout_states(system, policy, x0, steps))[0]
    last = traj[-tail:]
    x_eq = last.mean(dim=0)
    spread = float((last - x_eq).norm(dim=-1).max())
    return x_eq, {
        "start": x0[0].tolist(),
        "steps": steps,
        "tail": tail,
        "spread": spread,
        "x_eq": x_eq.tolist(),
    }


def sample_states(
    system: System, n: int, delta: float, generator: torch.Generator, dtype=None
) -> torch.Tensor:
    """``n`` states uniform on the domain box outside the δ-ball around the origin: ``[n, n_x]``.

    The ball is in state coordinates (θ wrapped), centred at 0 (Remark rem:remove_origin_ball).
    """
    lo = system.domain_lower.to(dtype or system.domain_lower.dtype).cpu()
    hi = system.domain_upper.to(lo.dtype).cpu()
    origin = torch.zeros_like(lo)
    out: list[torch.Tensor] = []
    have = 0
    while have < n:
        x = lo + (hi - lo) * torch.rand(
            max(2 * (n - have), 16), lo.shape[0], generator=generator, dtype=lo.dtype
        )
        keep = (wrap_states(system, x) - origin).norm(dim=-1) >= delta
        out.append(x[keep])
        have += int(keep.sum())
    return torch.cat(out)[:n]


@dataclass
class Rollouts:
    """Precomputed closed-loop data: ``obs [N, M+1, d]``, ``J [N, M+1]``, ``x0 [N, n]``."""

    obs: torch.Tensor
    J: torch.Tensor
    x0: torch.Tensor

    @property
    def M(self) -> int:
        return self.obs.shape[1] - 1

    def to(self, device) -> Rollouts:
        return Rollouts(self.obs.to(device), self.J.to(device), self.x0.to(device))


@torch.no_grad()
def collect_rollouts(
    system: System, policy: Policy, x0: torch.Tensor, M: int, chunk: int = 65536
) -> Rollouts:
    """Batched rollouts of M steps from ``x0 [N, n]`` and J along them (chunks of ``chunk``)."""
    obs_all, J_all = [], []
    for s in range(0, x0.shape[0], chunk):
        traj = rollout_states(system, policy, x0[s : s + chunk], M)  # [B, M+1, n]
        B = traj.shape[0]
        obs = observe(system, traj.reshape(B * (M + 1), -1))
        J = policy.J(obs.float()).to(obs.dtype).reshape(B, M + 1)
        obs_all.append(obs.reshape(B, M + 1, -1))
        J_all.append(J)
    return Rollouts(torch.cat(obs_all), torch.cat(J_all), x0)


def residual_on(
    data: Rollouts, cert: Certificate, sigma: StepWeights, alpha: float
) -> torch.Tensor:
    """F at each start of ``data`` (differentiable in φ and σ): ``[N]``."""
    N, K, d = data.obs.shape
    V = cert.from_J(data.obs.reshape(N * K, d), data.J.reshape(N * K, 1)).reshape(N, K)
    return lyapunov_residual(V, sigma(data.obs[:, 0]), alpha)


@torch.no_grad()
def residual_batched(
    data: Rollouts, cert: Certificate, sigma: StepWeights, alpha: float, chunk: int = 16384
) -> torch.Tensor:
    """:func:`residual_on` in chunks, no gradient: ``[N]``."""
    out = []
    for s in range(0, data.obs.shape[0], chunk):
        part = Rollouts(data.obs[s : s + chunk], data.J[s : s + chunk], data.x0[s : s + chunk])
        out.append(residual_on(part, cert, sigma, alpha))
    return torch.cat(out)


# -- training (eq:training_loss, Appendix D) ---------------------------------------------
@dataclass
class TrainConfig:
    alpha: float = 0.02
    epochs: int = 1000
    batch_size: int = 256
    lr: float = 5e-4
    plateau_factor: float = 0.5
    plateau_patience: int = 500
    grad_clip: float = 5.0
    checkpoint_every: int = 25  # epochs


@dataclass
class TrainResult:
    history: list[float] = field(default_factory=list)  # mean training loss per epoch
    train_s: float = 0.0
    epochs_done: int = 0
    resumed_from: int = 0


def train_certificate(
    cert: Certificate,
    sigma: StepWeights,
    data: Rollouts,
    cfg: TrainConfig,
    *,
    seed: int = 0,
    progress: bool = True,
    checkpoint: Path | None = None,
    resume: bool = False,
    desc: str = "certificate",
) -> TrainResult:
    """Adam on mean ReLU(F) over mini-batches of ``data`` (eq:training_loss).

    Per epoch: one pass over a seeded permutation of the rollouts. ReduceLROnPlateau steps on
    the epoch's mean loss. With ``checkpoint``, the nets, optimiser, scheduler, permutation
    generator and history are saved every ``cfg.checkpoint_every`` epochs and at the end;
    ``resume=True`` continues from there.
    """
    from tqdm import tqdm

    params = [p for p in (*cert.phi.parameters(), *sigma.parameters())]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=cfg.plateau_factor, patience=cfg.plateau_patience
    )
    gen = torch.Generator().manual_seed(seed)
    result = TrainResult()
    start = 0
    if resume and checkpoint is not None and Path(checkpoint).is_file():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        shape = list(ck.get("data_shape", data.obs.shape[:2]))
        if shape != list(data.obs.shape[:2]) or int(ck["epoch"]) > cfg.epochs:
            raise UserError(
                f"checkpoint is for {shape[0]} rollouts of M={shape[1] - 1} at epoch {ck['epoch']}; "
                f"this run has {data.obs.shape[0]} of M={data.M} and epochs={cfg.epochs} "
                "(remove the checkpoint or match the spec)",
                where=str(checkpoint),
            )
        cert.phi.load_state_dict(ck["phi"])
        sigma.load_state_dict(ck["sigma"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        gen.set_state(ck["gen"])
        result.history = list(ck["history"])
        result.train_s = float(ck["train_s"])
        start = result.resumed_from = int(ck["epoch"])
    N = data.obs.shape[0]
    t0 = time.perf_counter() - result.train_s

    def save(epoch: int) -> None:
        if checkpoint is None:
            return
        tmp = Path(str(checkpoint) + ".tmp")
        torch.save(
            {
                "phi": cert.phi.state_dict(),
                "sigma": sigma.state_dict(),
                "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "gen": gen.get_state(),
                "history": result.history,
                "train_s": time.perf_counter() - t0,
                "epoch": epoch,
                "data_shape": list(data.obs.shape[:2]),
            },
            tmp,
        )
        tmp.replace(checkpoint)

    bar = tqdm(
        range(start, cfg.epochs), desc=desc, disable=not progress, initial=start, total=cfg.epochs
    )
    for epoch in bar:
        perm = torch.randperm(N, generator=gen).to(data.obs.device)
        total, count = 0.0, 0
        for s in range(0, N, cfg.batch_size):
            idx = perm[s : s + cfg.batch_size]
            batch = Rollouts(data.obs[idx], data.J[idx], data.x0[idx])
            loss = torch.relu(residual_on(batch, cert, sigma, cfg.alpha)).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            total += float(loss.detach()) * idx.shape[0]
            count += idx.shape[0]
        epoch_loss = total / max(count, 1)
        sched.step(epoch_loss)
        result.history.append(epoch_loss)
        bar.set_postfix(loss=f"{epoch_loss:.3g}", lr=f"{opt.param_groups[0]['lr']:.2g}")
        if (epoch + 1) % cfg.checkpoint_every == 0:
            save(epoch + 1)
    result.epochs_done = cfg.epochs
    result.train_s = time.perf_counter() - t0
    save(cfg.epochs)
    return result


# -- evaluation ------------------------------------------------------------------------
def weight_bins(sigma_values: torch.Tensor, bins: int = 5) -> list[float]:
    """Table 2: fraction of the total step weight in ``bins`` equal parts of the horizon.

    ``sigma_values: [N, M]``; step i (1-based) covers [(i−1)/M, i/M] of the horizon and its
    weight is split over the bins it overlaps. Averaged over states; sums to 1.
    """
    w = (sigma_values / sigma_values.sum(dim=-1, keepdim=True)).mean(dim=0).double()
    M = w.shape[0]
    out = []
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        frac = 0.0
        for i in range(M):
            a, c = i / M, (i + 1) / M
            overlap = max(0.0, min(hi, c) - max(lo, a))
            frac += float(w[i]) * overlap * M
        out.append(frac)
    return out


def satisfied_fraction(F: torch.Tensor) -> float:
    """Table 1: fraction of test states with F ≤ 0."""
    return float((F <= 0).double().mean())


def pi_wrap(t: float) -> float:
    return (t + math.pi) % (2 * math.pi) - math.pi
