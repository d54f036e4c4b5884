"""A fixed policy π and its value function J, as plain torch modules (paper §5).

Every source ends up as a :class:`Policy` holding two modules over the observation:

* ``actor``: ``obs [B, d] -> action [B, m]``, deterministic, clipped to the action bounds;
* ``value``: ``obs [B, d] -> J [B, 1]``.

Sources:

* Stable-Baselines3 PPO (:func:`from_sb3`): the actor's mean action, clipped as SB3's
  ``predict(deterministic=True)`` clips it; J is the critic.
* Stable-Baselines3 SAC: the actor's deterministic action ``tanh(μ(obs))`` rescaled to the
  bounds; J = min(Q1, Q2)(obs, a) at that **deterministic** action ``a`` (the squashed
  action in [−1, 1], the one SAC's critics are trained on).
* ONNX files (:func:`from_onnx`): ``policy.onnx`` (obs -> action) and ``value.onnx``
  (obs -> J), run with onnxruntime.
* Callables (:func:`from_callables`): any ``obs -> action`` and ``obs -> J`` functions on
  torch tensors (a TD-MPC agent, your own RL code).

SB3 networks are rebuilt from ``Linear``/activation layers only (no Concat, Min or Clip:
``min(a, b) = (a + b − |a − b|) / 2``, clipping through two ReLUs), so the exports stay
inside the bound engine's operator set. SB3 itself is only needed to read the zip file.
"""

from __future__ import annotations

import copy
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lyapverify.errors import ModelError


# -- building blocks (export-friendly) ---------------------------------------------------
class Clip(nn.Module):
    """``clip(x, lo, hi) = lo + relu(x − lo) − relu(x − hi)`` (exact, ReLU only). ``x: [B, m]``."""

    def __init__(self, low: Any, high: Any):
        super().__init__()
        self.register_buffer(
            "low", torch.as_tensor(np.asarray(low, dtype=np.float32)).reshape(1, -1)
        )
        self.register_buffer(
            "high", torch.as_tensor(np.asarray(high, dtype=np.float32)).reshape(1, -1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.low + torch.relu(x - self.low) - torch.relu(x - self.high)


class Affine(nn.Module):
    """``y = scale * x + shift`` elementwise (SAC's rescaling of [−1, 1] to the bounds)."""

    def __init__(self, scale: Any, shift: Any):
        super().__init__()
        self.register_buffer(
            "scale", torch.as_tensor(np.asarray(scale, dtype=np.float32)).reshape(1, -1)
        )
        self.register_buffer(
            "shift", torch.as_tensor(np.asarray(shift, dtype=np.float32)).reshape(1, -1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.shift


class SplitInputMLP(nn.Module):
    """An MLP on ``concat(obs, act)`` with the first layer split into two Gemms (no Concat).

    ``obs: [B, d]``, ``act: [B, m]`` -> ``[B, 1]``.
    """

    def __init__(self, seq: nn.Sequential, obs_dim: int):
        super().__init__()
        first = seq[0]
        if not isinstance(first, nn.Linear):
            raise ModelError(f"critic starts with {type(first).__name__}, expected Linear")
        w = first.weight.detach().clone()
        self.obs_layer = nn.Linear(obs_dim, first.out_features)
        self.act_layer = nn.Linear(first.in_features - obs_dim, first.out_features, bias=False)
        with torch.no_grad():
            self.obs_layer.weight.copy_(w[:, :obs_dim])
            self.obs_layer.bias.copy_(first.bias.detach())
            self.act_layer.weight.copy_(w[:, obs_dim:])
        self.rest = copy.deepcopy(nn.Sequential(*list(seq)[1:]))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.rest(self.obs_layer(obs) + self.act_layer(act))


class MinQValue(nn.Module):
    """SAC's value at the deterministic action: ``min(Q1, Q2)(obs, squashed_actor(obs))``.

    ``obs: [B, d]`` -> ``[B, 1]``; ``min(a, b) = (a + b − |a − b|) / 2``.
    """

    def __init__(self, squashed_actor: nn.Module, q1: SplitInputMLP, q2: SplitInputMLP):
        super().__init__()
        self.squashed_actor = squashed_actor
        self.q1, self.q2 = q1, q2

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.squashed_actor(obs)
        q1, q2 = self.q1(obs, a), self.q2(obs, a)
        return 0.5 * (q1 + q2) - 0.5 * torch.abs(q1 - q2)


class CallableModule(nn.Module):
    """Wraps a plain ``obs -> tensor`` function as a module (not exportable)."""

    def __init__(self, fn: Callable[[torch.Tensor], Any], out_dim: int | None = None):
        super().__init__()
        self.fn = fn
        self.out_dim = out_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        y = torch.as_tensor(self.fn(obs), dtype=obs.dtype, device=obs.device)
        return y.reshape(obs.shape[0], -1)


class OnnxModule(nn.Module):
    """Runs an ONNX ``obs [B, d] -> y [B, k]`` model with onnxruntime (no gradient)."""

    def __init__(self, path: Path):
        super().__init__()
        import onnxruntime as ort

        self.path = Path(path)
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises several types
            raise ModelError(f"cannot load ONNX model: {_one_line(err)}", where=str(path)) from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"expected one input (obs), found {len(inputs)}", where=str(path))
        self.input_name = inputs[0].name
        shape = inputs[0].shape
        self.in_dim = shape[-1] if shape and isinstance(shape[-1], int) else None

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.detach().cpu().numpy().astype(np.float32)
        y = self.session.run(None, {self.input_name: x})[0]
        return torch.as_tensor(np.asarray(y), dtype=obs.dtype, device=obs.device).reshape(
            obs.shape[0], -1
        )


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return (text[:200] + "...") if len(text) > 200 else (text or type(err).__name__)


# -- the policy ------------------------------------------------------------------------
@dataclass
class Policy:
    """π and J over observations. ``actor(obs [B, d]) -> [B, m]``, ``value(obs) -> [B, 1]``."""

    actor: nn.Module
    value: nn.Module
    obs_dim: int
    act_dim: int
    action_low: list[float]
    action_high: list[float]
    source: dict[str, Any] = field(default_factory=dict)  # what it was loaded from (report)

    dtype: torch.dtype = torch.float32  # the networks' dtype; inputs are cast to it and back

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action, ``obs: [B, d] -> [B, m]`` (in ``obs``'s dtype)."""
        return self.actor(obs.to(self.dtype)).to(obs.dtype)

    @torch.no_grad()
    def J(self, obs: torch.Tensor) -> torch.Tensor:
        """Value function, ``obs: [B, d] -> [B, 1]`` (in ``obs``'s dtype)."""
        return self.value(obs.to(self.dtype)).to(obs.dtype)

    @property
    def exportable(self) -> bool:
        """True when both modules are plain torch graphs (exportable with torch.onnx)."""
        return not any(
            isinstance(m, (CallableModule, OnnxModule))
            for m in (*self.actor.modules(), *self.value.modules())
        )

    def to(self, device: str | torch.device, dtype: torch.dtype | None = None) -> Policy:
        for m in (self.actor, self.value):
            if not isinstance(m, (CallableModule, OnnxModule)):
                m.to(device=device, dtype=dtype)
        return self


def _action_bounds(space: Any) -> tuple[np.ndarray, np.ndarray]:
    low = np.asarray(getattr(space, "low", None), dtype=np.float64).reshape(-1)
    high = np.asarray(getattr(space, "high", None), dtype=np.float64).reshape(-1)
    return low, high


def _check_flatten(extractor: Any, path: Path) -> None:
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if not isinstance(extractor, FlattenExtractor):
        raise ModelError(
            f"unsupported feature extractor {type(extractor).__name__} (expected an MLP policy)",
            where=str(path),
        )


def from_sb3(path: str | Path, algo: str) -> Policy:
    """Load an SB3 ``ppo`` or ``sac`` zip file as a :class:`Policy` (CPU, float32)."""
    path = Path(path)
    algo = algo.lower()
    try:
        sb3 = importlib.import_module("stable_baselines3")
    except ImportError:
        raise ModelError(
            "stable-baselines3 is not installed (pip install 'lyapverify[rl]')", where=str(path)
        ) from None
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC}.get(algo)
    if cls is None:
        raise ModelError(f"unknown SB3 algorithm {algo!r}; expected ppo or sac", where=str(path))
    try:
        model = cls.load(str(path), device="cpu")
    except Exception as err:  # SB3 raises many types for a bad file
        raise ModelError(
            f"cannot load {algo.upper()} policy: {_one_line(err)}", where=str(path)
        ) from None
    obs_space = model.observation_space
    if len(getattr(obs_space, "shape", ()) or ()) != 1:
        raise ModelError(f"expected a flat Box observation space, got {obs_space}", where=str(path))
    obs_dim = int(obs_space.shape[0])
    low, high = _action_bounds(model.action_space)
    pol = model.policy
    if algo == "ppo":
        _check_flatten(pol.features_extractor, path)
        if getattr(pol, "squash_output", False):
            raise ModelError("PPO with squashed output is not supported", where=str(path))
        actor = nn.Sequential(
            copy.deepcopy(pol.mlp_extractor.policy_net),
            copy.deepcopy(pol.action_net),
            Clip(low, high),
        )
        value = nn.Sequential(
            copy.deepcopy(pol.mlp_extractor.value_net), copy.deepcopy(pol.value_net)
        )
    else:
        _check_flatten(pol.actor.features_extractor, path)
        _check_flatten(pol.critic.features_extractor, path)
        squashed = nn.Sequential(
            copy.deepcopy(pol.actor.latent_pi), copy.deepcopy(pol.actor.mu), nn.Tanh()
        )
        # SB3's unscale_action: low + 0.5 (a + 1) (high − low)
        actor = nn.Sequential(
            squashed, Affine(0.5 * (high - low), low + 0.5 * (high - low)), Clip(low, high)
        )
        qs = list(pol.critic.q_networks)
        if len(qs) != 2:
            raise ModelError(f"expected 2 SAC critics, found {len(qs)}", where=str(path))
        value = MinQValue(squashed, SplitInputMLP(qs[0], obs_dim), SplitInputMLP(qs[1], obs_dim))
    actor.eval()
    value.eval()
    for p in (*actor.parameters(), *value.parameters()):
        p.requires_grad_(False)
    return Policy(
        actor=actor.float(),
        value=value.float(),
        obs_dim=obs_dim,
        act_dim=int(low.shape[0]),
        action_low=low.tolist(),
        action_high=high.tolist(),
        source={"kind": "sb3", "algo": algo, "file": str(path)},
    )


def from_onnx(policy_path: str | Path, value_path: str | Path, action_low, action_high) -> Policy:
    """A policy from ``policy.onnx`` (obs -> action) and ``value.onnx`` (obs -> J)."""
    actor, value = OnnxModule(Path(policy_path)), OnnxModule(Path(value_path))
    obs_dim = actor.in_dim or value.in_dim
    if actor.in_dim and value.in_dim and actor.in_dim != value.in_dim:
        raise ModelError(
            f"policy takes {actor.in_dim} observations but value takes {value.in_dim}",
            where=str(value_path),
        )
    if obs_dim is None:
        raise ModelError(
            "the observation size is not fixed in the ONNX input", where=str(policy_path)
        )
    return Policy(
        actor=nn.Sequential(actor, Clip(action_low, action_high)),
        value=value,
        obs_dim=int(obs_dim),
        act_dim=len(action_low),
        action_low=list(action_low),
        action_high=list(action_high),
        source={"kind": "onnx", "policy": str(policy_path), "value": str(value_path)},
    )


def from_callables(
    actor: Callable[[torch.Tensor], Any],
    value: Callable[[torch.Tensor], Any],
    obs_dim: int,
    action_low,
    action_high,
    name: str = "callable",
) -> Policy:
    """A policy from two functions on torch tensors: ``obs -> action`` and ``obs -> J``.

    ``nn.Module`` arguments are used as they are (and can then be exported); other
    callables are wrapped. The action is clipped to ``[action_low, action_high]``.
    """
    a = actor if isinstance(actor, nn.Module) else CallableModule(actor)
    v = value if isinstance(value, nn.Module) else CallableModule(value)
    return Policy(
        actor=nn.Sequential(a, Clip(action_low, action_high)),
        value=v,
        obs_dim=int(obs_dim),
        act_dim=len(action_low),
        action_low=list(action_low),
        action_high=list(action_high),
        source={"kind": "callable", "name": name},
    )


def from_factory(spec: str, where: str) -> Policy:
    """``"package.module:function"`` returning a :class:`Policy` (or ``(actor, value, obs_dim,
    action_low, action_high)``)."""
    if ":" not in spec:
        raise ModelError(f"expected 'module:function', got {spec!r}", where=where)
    mod, fn = spec.split(":", 1)
    try:
        obj = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as err:
        raise ModelError(f"cannot import {spec!r}: {_one_line(err)}", where=where) from None
    out = obj()
    if isinstance(out, Policy):
        return out
    try:
        actor, value, obs_dim, low, high = out
    except (TypeError, ValueError):
        raise ModelError(
            f"{spec} must return a Policy or (actor, value, obs_dim, action_low, action_high)",
            where=where,
        ) from None
    return from_callables(actor, value, obs_dim, low, high, name=spec)
