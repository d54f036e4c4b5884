"""Train the shipped RL policies with Stable-Baselines3 on CPU, and measure their success.

``train_policy(env, algo, ...)`` trains one seeded policy and saves it as an SB3 zip;
``success_rate(system, policy, ...)`` rolls the deterministic policy out from random states
of the system's domain (batched, through the torch system) and counts how many end
stabilised (:data:`SUCCESS`). ``tools/train_rl_policies.py`` regenerates ``models/rl/``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from lyapverify.rl.policies import Policy
from lyapverify.systems.base import System


@dataclass(frozen=True)
class SuccessCriterion:
    """An episode of ``steps`` control steps succeeds when each of its last ``tail`` states has
    ``|wrap(x_i)| < bound_i`` for every state coordinate i (θ wrapped into [−π, π))."""

    steps: int
    tail: int
    bounds: tuple[float, ...]


# pendulum: |θ| < 0.1 rad and |θ̇| < 0.5 rad/s over the last 20 of 200 steps (10 s);
# cartpole: |x| < 0.5, |θ| < 0.2, |ẋ| < 0.5, |θ̇| < 1 over the last 25 of 250 steps (20 s).
SUCCESS: dict[str, SuccessCriterion] = {
    "pendulum": SuccessCriterion(200, 20, (0.1, 0.5)),
    "cartpole": SuccessCriterion(250, 25, (0.5, 0.2, 0.5, 1.0)),
}

# The budgets and hyperparameters of the shipped policies (CPU, one thread).
HYPERPARAMS: dict[tuple[str, str], dict[str, Any]] = {
    ("pendulum", "ppo"): dict(
        timesteps=100_000,
        n_envs=4,
        kwargs=dict(
            n_steps=1024,
            gae_lambda=0.95,
            gamma=0.9,
            n_epochs=10,
            ent_coef=0.0,
            learning_rate=1e-3,
            clip_range=0.2,
            use_sde=True,
            sde_sample_freq=4,
            policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn="relu"),
        ),
    ),
    ("pendulum", "sac"): dict(
        timesteps=20_000,
        n_envs=1,
        kwargs=dict(learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64])),
    ),
    ("cartpole", "sac"): dict(
        timesteps=60_000,
        n_envs=1,
        reset_mode="mixed",
        kwargs=dict(learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64])),
    ),
}


def _activation(kwargs: dict[str, Any]) -> dict[str, Any]:
    kwargs = {k: (dict(v) if isinstance(v, dict) else v) for k, v in kwargs.items()}
    pk = kwargs.get("policy_kwargs")
    if pk and isinstance(pk.get("activation_fn"), str):
        pk["activation_fn"] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[pk["activation_fn"]]
    return kwargs


def train_policy(
    env_name: str,
    algo: str,
    out: Path,
    *,
    seed: int = 0,
    timesteps: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``algo`` (ppo|sac) on ``env_name`` (pendulum|cartpole), save ``out`` (.zip).

    Returns ``{"train_s", "timesteps", "seed", "file"}``. Seeded: the same seed and torch
    build give the same policy.
    """
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    from lyapverify.rl.envs import make_env

    hp = HYPERPARAMS[(env_name, algo)]
    steps = int(timesteps or hp["timesteps"])
    torch.set_num_threads(1)
    reset_mode = hp.get("reset_mode", "dmc")
    venv = make_vec_env(
        lambda: make_env(env_name, reset_mode=reset_mode), n_envs=hp["n_envs"], seed=seed
    )
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC}[algo]
    model = cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **_activation(hp["kwargs"]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=False, callback=_TqdmCallback(steps, progress))
    train_s = time.perf_counter() - t0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(out))
    return {"train_s": train_s, "timesteps": steps, "seed": seed, "file": str(out)}


def _TqdmCallback(total: int, progress: bool):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Cb(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, desc="policy training", disable=not progress, unit="step")

        def _on_step(self) -> bool:
            self.bar.n = self.num_timesteps
            if self.n_calls % 200 == 0:
                self.bar.refresh()
            return True

        def _on_training_end(self) -> None:
            self.bar.n = self.num_timesteps
            self.bar.close()

    return Cb()


@torch.no_grad()
def rollout_states(system: System, policy: Policy, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """Closed-loop states, batched: ``x0: [B, n]`` -> ``[B, steps + 1, n]`` (x0 first)."""
    xs = [x0]
    x = x0
    obs_fn = getattr(system, "observe", None)
    for _ in range(steps):
        obs = obs_fn(x) if obs_fn is not None else x
        x = system.step(x, policy.act(obs).to(x.dtype))
        xs.append(x)
    return torch.stack(xs, dim=1)


def wrap_states(system: System, x: torch.Tensor) -> torch.Tensor:
    """θ wrapped into [−π, π) where the system has angles (``x: [..., n]``)."""
    wrap = getattr(system, "wrap", None)
    if wrap is None:
        return x
    shape = x.shape
    return wrap(x.reshape(-1, shape[-1])).reshape(shape)


@torch.no_grad()
def success_rate(
    system: System,
    policy: Policy,
    criterion: SuccessCriterion,
    *,
    n: int = 100,
    seed: int = 0,
) -> dict[str, Any]:
    """Fraction of ``n`` episodes from uniform random states of the domain that succeed."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = system.domain_lower, system.domain_upper
    x0 = lo + (hi - lo) * torch.rand(n, lo.shape[0], generator=g, dtype=lo.dtype).to(lo.device)
    traj = wrap_states(system, rollout_states(system, policy, x0, criterion.steps))
    tail = traj[:, -criterion.tail :, :].abs()
    ok = (
        (tail < torch.tensor(criterion.bounds, dtype=tail.dtype, device=tail.device))
        .all(dim=2)
        .all(dim=1)
    )
    return {
        "success_rate": float(ok.float().mean()),
        "n": n,
        "seed": seed,
        "criterion": {
            "steps": criterion.steps,
            "tail": criterion.tail,
            "bounds": list(criterion.bounds),
        },
    }
