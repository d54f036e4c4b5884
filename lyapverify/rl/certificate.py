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
(Remark rem:remove_origin_ball). Since π (and so J along a rollout) is fixed, rollouts and
their J values are computed batched, outside the autograd graph: once before training
(recipe ``paper``) or for every fresh draw and mining pool (recipe ``robust``,
:class:`TrainConfig`).

Networks are Gemm + LeakyRelu (+ Abs, Mul, ReduceSum, Softmax): inside the bound engine's
operator set, so the exported certificate can later be proven formally.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lyapverify.certificate import decrease
from lyapverify.errors import UserError
from lyapverify.files import atomic_torch_save
from lyapverify.nets import mlp
from lyapverify.rl.policies import Policy
from lyapverify.rl.train import rollout_states, wrap_states
from lyapverify.systems.base import System

# -- networks -----------------------------------------------------------------------------
SLOPE = 0.01  # LeakyReLU negative slope of phi and the sigma network (Appendix D)


def kaiming_init(net: nn.Sequential, slope: float = SLOPE) -> None:
    """Kaiming-normal weights (fan-in, leaky ReLU gain), zero biases (Appendix D)."""
    for m in net.modules():
        if isinstance(m, nn.Linear):
            nn.init.kaiming_normal_(m.weight, a=slope, nonlinearity="leaky_relu")
            nn.init.zeros_(m.bias)


class StepWeights(nn.Module):
    """σ(x) = M · softmax(net(obs)): ``obs [B, d] -> [B, M]``, (1/M) Σ σ_i = 1; ``net`` has
    ``depth`` LeakyReLU hidden layers of ``width``."""

    def __init__(self, obs_dim: int, M: int, width: int = 64, depth: int = 3):
        super().__init__()
        self.M = int(M)
        self.net = mlp(obs_dim, [width] * depth, self.M, "leaky_relu", SLOPE)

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
        self.phi = mlp(d, [width] * depth, 1, "leaky_relu", SLOPE)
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
    return decrease(V_traj[:, 0], V_traj[:, 1:], sigma, alpha)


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
    """Appendix D's optimiser settings plus the ``robust`` recipe's data schedule.

    ``recipe="paper"``: eq:training_loss over the fixed rollouts passed in, as in the paper.
    ``recipe="robust"`` (needs a ``sampler``): the same loss and optimiser, but

    * fresh training states every ``resample_every`` epochs (``n_train`` of them, drawn by the
      sampler from the training generator; never the test seed);
    * a margin: ReLU(F + margin·V(x_k)), i.e. F evaluated with ᾱ + margin (F is linear in ᾱ);
    * counterexample mining: every ``mine_every`` epochs a pool of ``mine_pool`` fresh states
      is scored and the ``mine_keep`` highest scores (F + margin·V, violators first) of the
      pool and the previous hard set form the hard set, trained on in every epoch;
      ``mine_local`` perturbed copies of each violator of the previous hard set (Gaussian,
      ``mine_local_scale`` of the domain width) join the pool (violations lie in thin bands).
    """

    alpha: float = 0.02
    epochs: int = 1000
    batch_size: int = 256
    lr: float = 5e-4
    plateau_factor: float = 0.5
    plateau_patience: int = 500
    grad_clip: float = 5.0
    checkpoint_every: int = 25  # epochs
    recipe: str = "paper"  # paper | robust
    n_train: int = 20000  # robust: fresh states per draw
    margin: float = 0.0  # robust: ReLU(F + margin V(x_k))
    resample_every: int = 1  # robust: epochs between fresh draws
    mine_every: int = 10  # robust: epochs between mining rounds (0: no mining)
    mine_pool: int = 100_000  # robust: states scored per mining round
    mine_keep: int = 2000  # robust: size of the hard set
    mine_local: int = 0  # robust: perturbed copies of each hard violator scored per round
    mine_local_scale: float = 0.01  # robust: their spread, as a fraction of the domain width

    @property
    def train_alpha(self) -> float:
        """The ᾱ the loss uses: ᾱ + margin (ReLU(F_ᾱ + m V) = ReLU(F_{ᾱ+m}))."""
        return self.alpha + (self.margin if self.recipe == "robust" else 0.0)


@dataclass
class TrainResult:
    history: list[float] = field(default_factory=list)  # mean training loss per epoch
    train_s: float = 0.0
    epochs_done: int = 0
    resumed_from: int = 0
    mining: list[dict[str, float]] = field(default_factory=list)  # robust: one per round


Sampler = Callable[[int, torch.Generator], Rollouts]


class StateSampler:
    """The robust recipe's data: ``sampler(n, g)`` rolls out ``n`` uniform states outside the
    δ-ball; ``sampler.near(x0, k, scale, g)`` rolls out ``k`` Gaussian perturbations of each
    ``x0 [N, n]`` (standard deviation ``scale`` × the domain width; angles wrapped, other
    coordinates clipped to the domain, states in the δ-ball dropped). ``g`` is the caller's
    training generator (never the test seed)."""

    def __init__(
        self,
        system: System,
        policy: Policy,
        M: int,
        delta: float,
        dtype=None,
        device=None,
        chunk: int = 65536,
    ):
        self.system, self.policy, self.M, self.delta = system, policy, int(M), float(delta)
        self.dtype = dtype or system.domain_lower.dtype
        self.device = device or system.domain_lower.device
        self.chunk = int(chunk)

    def rollouts(self, x0: torch.Tensor) -> Rollouts:
        return collect_rollouts(self.system, self.policy, x0.to(self.device), self.M, self.chunk)

    def __call__(self, n: int, g: torch.Generator) -> Rollouts:
        return self.rollouts(sample_states(self.system, n, self.delta, g, self.dtype))

    def near(self, x0: torch.Tensor, k: int, scale: float, g: torch.Generator) -> Rollouts:
        lo = self.system.domain_lower.to(self.dtype).cpu()
        hi = self.system.domain_upper.to(lo.dtype).cpu()
        base = x0.detach().to("cpu", lo.dtype).repeat_interleave(int(k), dim=0)
        x = base + scale * (hi - lo) * torch.randn(base.shape, generator=g, dtype=lo.dtype)
        x = torch.minimum(torch.maximum(wrap_states(self.system, x), lo), hi)
        x = x[wrap_states(self.system, x).norm(dim=-1) >= self.delta]
        return self.rollouts(x)


def cat_rollouts(parts: list[Rollouts]) -> Rollouts:
    parts = [p for p in parts if p.obs.shape[0] > 0] or parts[:1]
    return Rollouts(
        torch.cat([p.obs for p in parts]),
        torch.cat([p.J for p in parts]),
        torch.cat([p.x0 for p in parts]),
    )


def _select(data: Rollouts, idx: torch.Tensor) -> Rollouts:
    return Rollouts(data.obs[idx], data.J[idx], data.x0[idx])


@torch.no_grad()
def mine_hard_states(
    pool: Rollouts,
    hard: Rollouts | None,
    cert: Certificate,
    sigma: StepWeights,
    alpha: float,
    keep: int,
    extra: Rollouts | None = None,
) -> tuple[Rollouts, dict[str, float]]:
    """The ``keep`` rollouts of ``pool`` ∪ ``hard`` ∪ ``extra`` with the largest F (at
    ``alpha``, the training ᾱ + margin): the hard set of the next epochs. Returns it and
    ``{"pool_violations", "pool_max_F", "hard_violations"}`` (violations: F > 0 at ``alpha``;
    ``pool_violations`` counts the uniform pool only, an unbiased violation rate)."""
    F_pool = residual_batched(pool, cert, sigma, alpha)
    info = {"pool_violations": int((F_pool > 0).sum()), "pool_max_F": float(F_pool.max())}
    cand, F = pool, F_pool
    for more in (hard, extra):
        if more is not None and more.obs.shape[0] > 0:
            cand = cat_rollouts([cand, more])
            F = torch.cat([F, residual_batched(more, cert, sigma, alpha)])
    order = torch.argsort(F, descending=True)[: int(keep)]
    out = _select(cand, order)
    info["hard_violations"] = int((F[order] > 0).sum())
    return out, info


def train_certificate(  # noqa: C901 - the certificate's training loop and its schedule
    cert: Certificate,
    sigma: StepWeights,
    data: Rollouts | None,
    cfg: TrainConfig,
    *,
    sampler: Sampler | None = None,
    seed: int = 0,
    progress: bool = True,
    checkpoint: Path | None = None,
    resume: bool = False,
    desc: str = "certificate",
) -> TrainResult:
    """Adam on mean ReLU(F) over mini-batches (eq:training_loss), recipe ``cfg.recipe``.

    ``paper``: one epoch is one pass over a seeded permutation of the fixed ``data``.
    ``robust``: ``data`` is ignored; ``sampler(n, generator) -> Rollouts`` draws fresh
    rollouts (from states outside the δ-ball) with a training generator seeded from ``seed``;
    one epoch is one pass over the current draw plus the hard set (see :class:`TrainConfig`).
    ReduceLROnPlateau steps on the epoch's mean loss. With ``checkpoint``, everything needed
    to continue (nets, optimiser, scheduler, generators, current draw, hard set, history) is
    saved every ``cfg.checkpoint_every`` epochs and at the end; ``resume=True`` continues
    from there and gives the uninterrupted result.
    """
    from tqdm import tqdm

    robust = cfg.recipe == "robust"
    if cfg.recipe not in ("paper", "robust"):
        raise ValueError(f"recipe must be 'paper' or 'robust', got {cfg.recipe!r}")
    if robust and sampler is None:
        raise ValueError("the robust recipe needs a sampler")
    if not robust and data is None:
        raise ValueError("the paper recipe needs the training rollouts")
    alpha = cfg.train_alpha
    params = [p for p in (*cert.phi.parameters(), *sigma.parameters())]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=cfg.plateau_factor, patience=cfg.plateau_patience
    )
    gen = torch.Generator().manual_seed(seed)  # mini-batch permutations
    gen_data = torch.Generator().manual_seed(10_007 * (seed + 1))  # robust: fresh states, pools
    hard: Rollouts | None = None
    shape_key = list(data.obs.shape[:2]) if data is not None else None
    result = TrainResult()
    start = 0
    if resume and checkpoint is not None and Path(checkpoint).is_file():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        want = {"recipe": ck.get("recipe", "paper"), "shape": ck.get("data_shape", shape_key)}
        if (
            want["recipe"] != cfg.recipe
            or int(ck["epoch"]) > cfg.epochs
            or (not robust and want["shape"] != shape_key)
        ):
            shape = want["shape"] or [0, 0]
            mine = f"{data.obs.shape[0]} of M={data.M}" if data is not None else "fresh draws"
            raise UserError(
                f"checkpoint is for recipe {want['recipe']} with {shape[0]} rollouts of "
                f"M={shape[1] - 1} at epoch {ck['epoch']}; this run has recipe {cfg.recipe}, "
                f"{mine} and epochs={cfg.epochs} (remove the checkpoint or match the spec)",
                where=str(checkpoint),
            )
        cert.phi.load_state_dict(ck["phi"])
        sigma.load_state_dict(ck["sigma"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        gen.set_state(ck["gen"])
        result.history = list(ck["history"])
        result.mining = list(ck.get("mining", []))
        result.train_s = float(ck["train_s"])
        start = result.resumed_from = int(ck["epoch"])
        if robust:
            gen_data.set_state(ck["gen_data"])
            dev = cert.obs_eq.device
            data = Rollouts(*(t.to(dev) for t in ck["data"]))
            hard = Rollouts(*(t.to(dev) for t in ck["hard"])) if ck["hard"] is not None else None
    t0 = time.perf_counter() - result.train_s

    def save(epoch: int) -> None:
        if checkpoint is None:
            return
        blob = {
            "phi": cert.phi.state_dict(),
            "sigma": sigma.state_dict(),
            "opt": opt.state_dict(),
            "sched": sched.state_dict(),
            "gen": gen.get_state(),
            "history": result.history,
            "mining": result.mining,
            "train_s": time.perf_counter() - t0,
            "epoch": epoch,
            "recipe": cfg.recipe,
            "data_shape": shape_key,
        }
        if robust:
            blob["gen_data"] = gen_data.get_state()
            blob["data"] = (data.obs.cpu(), data.J.cpu(), data.x0.cpu())
            blob["hard"] = (hard.obs.cpu(), hard.J.cpu(), hard.x0.cpu()) if hard else None
        atomic_torch_save(checkpoint, blob)

    bar = tqdm(
        range(start, cfg.epochs), desc=desc, disable=not progress, initial=start, total=cfg.epochs
    )
    for epoch in bar:
        if robust:
            if data is None or epoch % max(cfg.resample_every, 1) == 0:
                data = sampler(cfg.n_train, gen_data)
            if cfg.mine_every > 0 and cfg.mine_keep > 0 and epoch % cfg.mine_every == 0:
                pool = sampler(cfg.mine_pool, gen_data)
                extra = None
                if cfg.mine_local > 0 and hard is not None and hasattr(sampler, "near"):
                    with torch.no_grad():
                        bad = residual_batched(hard, cert, sigma, alpha) > 0
                    if bool(bad.any()):
                        extra = sampler.near(
                            hard.x0[bad], cfg.mine_local, cfg.mine_local_scale, gen_data
                        )
                hard, info = mine_hard_states(pool, hard, cert, sigma, alpha, cfg.mine_keep, extra)
                result.mining.append({"epoch": epoch, **info})
            epoch_data = cat_rollouts([data, hard]) if hard is not None else data
        else:
            epoch_data = data
        N = epoch_data.obs.shape[0]
        perm = torch.randperm(N, generator=gen).to(epoch_data.obs.device)
        total, count = 0.0, 0
        for s in range(0, N, cfg.batch_size):
            idx = perm[s : s + cfg.batch_size]
            batch = _select(epoch_data, idx)
            loss = torch.relu(residual_on(batch, cert, sigma, alpha)).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            total += float(loss.detach()) * idx.shape[0]
            count += idx.shape[0]
        epoch_loss = total / max(count, 1)
        sched.step(epoch_loss)
        result.history.append(epoch_loss)
        post = {"loss": f"{epoch_loss:.3g}", "lr": f"{opt.param_groups[0]['lr']:.2g}"}
        if robust and result.mining:
            post["pool_viol"] = result.mining[-1]["pool_violations"]
        bar.set_postfix(post)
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
