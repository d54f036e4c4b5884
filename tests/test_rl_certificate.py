"""§5 certificate pieces: eq:practical_V, eq:lyapunov_residual (all M states), the practical
equilibrium, the satisfied fraction (Table 1), step-weight bins (Table 2), training + resume."""

from __future__ import annotations

import math
from typing import ClassVar

import pytest
import torch
from torch import nn

from lyapverify.rl.certificate import (
    Certificate,
    Rollouts,
    StepWeights,
    TrainConfig,
    collect_rollouts,
    estimate_equilibrium,
    lyapunov_residual,
    residual_batched,
    sample_states,
    satisfied_fraction,
    train_certificate,
    weight_bins,
)
from lyapverify.rl.policies import from_callables
from lyapverify.systems import get_system
from lyapverify.systems.base import System


class Halving(System):
    """x+ = x / 2 on [−1, 1] (the control is ignored); obs = x."""

    name: ClassVar[str] = "halving"
    state_names: ClassVar[tuple[str, ...]] = ("x",)
    defaults: ClassVar[dict] = {}

    def __init__(self):
        super().__init__({})
        self.set_limits(
            x_eq=[0.0],
            u_eq=[0.0],
            u_lower=[-1.0],
            u_upper=[1.0],
            domain_lower=[-1.0],
            domain_upper=[1.0],
        )

    obs_dim = 1

    def step(self, x, u):
        return 0.5 * x


def zero_policy(obs_dim: int, value=None):
    return from_callables(
        lambda o: torch.zeros(o.shape[0], 1),
        value or (lambda o: torch.zeros(o.shape[0], 1)),
        obs_dim,
        [-2.0],
        [2.0],
    )


# -- eq:lyapunov_residual ----------------------------------------------------------------
def test_residual_uses_all_M_future_states():
    M = 5
    V = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 10.0]])  # only V(x_{k+M}) is large
    sigma = torch.ones(1, M)
    F = lyapunov_residual(V, sigma, alpha=0.02)
    assert float(F) == pytest.approx(10.0 / M - 0.98)
    assert float(F) > 0  # with M−1 future states it would be −0.98
    # the M-th weight alone decides it
    sigma = torch.tensor([[1.25, 1.25, 1.25, 1.25, 0.0]])
    assert float(lyapunov_residual(V, sigma, 0.02)) == pytest.approx(-0.98)
    with pytest.raises(ValueError):
        lyapunov_residual(V[:, :-1], torch.ones(1, M), 0.02)


def test_rollouts_hold_M_plus_one_states():
    system = Halving()
    x0 = torch.tensor([[0.8], [-0.4]])
    data = collect_rollouts(system, zero_policy(1), x0, M=4)
    assert data.obs.shape == (2, 5, 1)
    assert torch.allclose(data.obs[0, :, 0], torch.tensor([0.8, 0.4, 0.2, 0.1, 0.05]))


# -- eq:practical_V -------------------------------------------------------------------------
def test_practical_V_zero_at_equilibrium_positive_elsewhere():
    torch.manual_seed(0)
    value = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 1))
    obs_eq = torch.tensor([math.cos(0.08), math.sin(0.08), 0.0])
    with torch.no_grad():
        J_eq = float(value(obs_eq[None]))
    cert = Certificate(value, obs_eq, J_eq, beta=0.01)
    assert float(cert(obs_eq[None]).detach()) == pytest.approx(0.0, abs=1e-7)
    th = torch.rand(5000) * 2 * math.pi - math.pi
    obs = torch.stack([torch.cos(th), torch.sin(th), torch.rand(5000) * 16 - 8], dim=1)
    V = cert(obs).squeeze(1)
    dist2 = ((obs - obs_eq) ** 2).sum(1)
    assert (V >= 0.01 * dist2 - 1e-6).all() and (V[dist2 > 1e-6] > 0).all()
    # Kaiming init with zero biases
    for m in cert.phi:
        if isinstance(m, nn.Linear):
            assert torch.count_nonzero(m.bias) == 0
    # 3 hidden layers of 64, LeakyReLU
    assert sum(isinstance(m, nn.LeakyReLU) for m in cert.phi) == 3
    assert cert.phi[0].out_features == 64


def test_step_weights_are_M_softmax():
    sig = StepWeights(3, 15)
    s = sig(torch.randn(100, 3))
    assert s.shape == (100, 15) and (s >= 0).all()
    assert torch.allclose(s.sum(1) / 15, torch.ones(100), atol=1e-6)


# -- the practical equilibrium ---------------------------------------------------------------
def test_equilibrium_rollout_starts_at_upright():
    # Zero torque: upright is an (unstable) equilibrium. A rollout that starts there stays
    # there; one that started from a reset state would end hanging down at θ = π.
    system = get_system("gym_pendulum").double()
    x_eq, info = estimate_equilibrium(system, zero_policy(3), steps=300, tail=50)
    assert info["start"] == [0.0, 0.0]
    assert x_eq.tolist() == [0.0, 0.0]
    assert info["spread"] == 0.0


def test_equilibrium_follows_the_policy_offset():
    # u = 0.1 − 10 sin θ − 2 θ̇ settles where 15 sin θ + 3 (0.1 − 10 sin θ) = 0: sin θ = 0.02
    system = get_system("gym_pendulum").double()
    pol = from_callables(
        lambda o: torch.full((o.shape[0], 1), 0.1) - 10.0 * o[:, 1:2] - 2.0 * o[:, 2:3],
        lambda o: torch.zeros(o.shape[0], 1),
        3,
        [-2.0],
        [2.0],
    )
    x_eq, info = estimate_equilibrium(system, pol, steps=2000, tail=100)
    assert float(x_eq[0]) == pytest.approx(math.asin(0.02), abs=1e-6)
    assert info["spread"] < 1e-6


# -- Table 1 on a planted certificate -------------------------------------------------------
class PlantedV(Certificate):
    """V(x) = w(x) x² with w = 0.1 on [0.5, 1] and 1 elsewhere: under x+ = x/2, F > 0
    exactly for x ∈ [0.5, 1] (M = 1, σ = 1, ᾱ = 0.02)."""

    def from_J(self, obs, J):
        w = torch.where(obs >= 0.5, torch.full_like(obs, 0.1), torch.ones_like(obs))
        return w * obs * obs


class OneWeight(nn.Module):
    M = 1

    def forward(self, obs):
        return torch.ones(obs.shape[0], 1, dtype=obs.dtype)


def test_satisfied_fraction_drops_on_planted_violation():
    system = Halving()
    delta = 0.05
    g = torch.Generator().manual_seed(0)
    x = sample_states(system, 20000, delta, g)
    assert (x.abs() >= delta).all()
    data = collect_rollouts(system, zero_policy(1), x, M=1)
    cert = PlantedV(None, torch.zeros(1), 0.0, beta=0.0)
    F = residual_batched(data, cert, OneWeight(), alpha=0.02)
    frac = satisfied_fraction(F)
    expected = 1 - 0.5 / (2 - 2 * delta)  # F > 0 on [0.5, 1] only
    assert frac == pytest.approx(expected, abs=4 * math.sqrt(expected * (1 - expected) / 20000))
    assert ((F > 0) == (x[:, 0] >= 0.5)).all()

    # and a certificate without the planted region satisfies everywhere
    class Plain(PlantedV):
        def from_J(self, obs, J):
            return obs * obs

    assert (
        satisfied_fraction(
            residual_batched(data, Plain(None, torch.zeros(1), 0.0, 0.0), OneWeight(), 0.02)
        )
        == 1.0
    )


# -- Table 2 -----------------------------------------------------------------------------
def test_weight_bins():
    assert weight_bins(torch.ones(7, 15)) == pytest.approx([0.2] * 5)
    last = torch.zeros(3, 15)
    last[:, -1] = 15
    assert weight_bins(last) == pytest.approx([0, 0, 0, 0, 1])
    assert weight_bins(torch.ones(4, 1)) == pytest.approx([0.2] * 5)
    w = torch.zeros(1, 3)
    w[0, 0] = 3  # step 1 covers the first third: bins 0 (0.2) and 1 (0.1333)
    assert weight_bins(w) == pytest.approx([0.6, 0.4, 0, 0, 0])
    assert sum(weight_bins(torch.rand(50, 20) * 20)) == pytest.approx(1.0)


# -- training and resume ---------------------------------------------------------------------
def _toy_problem(seed=0):
    system = get_system("gym_pendulum")
    policy = from_callables(
        lambda o: -5 * o[:, 1:2] - 1.0 * o[:, 2:3],
        lambda o: -(1 - o[:, 0:1]) - 0.1 * o[:, 2:3] ** 2,
        3,
        [-2.0],
        [2.0],
    )
    g = torch.Generator().manual_seed(seed)
    x = sample_states(system, 512, 0.05, g)
    data = collect_rollouts(system, policy, x, M=5)
    torch.manual_seed(seed)
    cert = Certificate(None, torch.tensor([1.0, 0.0, 0.0]), 0.0, beta=0.01)
    sigma = StepWeights(3, 5)
    return data, cert, sigma


def test_training_lowers_the_loss():
    data, cert, sigma = _toy_problem()
    r = train_certificate(cert, sigma, data, TrainConfig(epochs=8, lr=5e-3), progress=False)
    assert len(r.history) == 8
    assert r.history[-1] < r.history[0]


def test_resume_gives_the_uninterrupted_result(tmp_path):
    cfg = TrainConfig(epochs=4, checkpoint_every=2)
    data, c1, s1 = _toy_problem()
    train_certificate(c1, s1, data, cfg, seed=3, progress=False)
    data, c2, s2 = _toy_problem()
    ck = tmp_path / "ck.pt"
    train_certificate(
        c2,
        s2,
        data,
        TrainConfig(epochs=2, checkpoint_every=2),
        seed=3,
        progress=False,
        checkpoint=ck,
    )
    data, c3, s3 = _toy_problem()
    r = train_certificate(c3, s3, data, cfg, seed=3, progress=False, checkpoint=ck, resume=True)
    assert r.resumed_from == 2 and len(r.history) == 4
    for a, b in zip(
        [*c1.phi.parameters(), *s1.parameters()],
        [*c3.phi.parameters(), *s3.parameters()],
        strict=True,
    ):
        assert torch.equal(a, b)


def test_rollouts_slice_is_a_shorter_rollout():
    data, _, _ = _toy_problem()
    short = Rollouts(data.obs[:, :2], data.J[:, :2], data.x0)
    assert short.M == 1 and data.M == 5


def test_resume_refuses_a_mismatched_checkpoint(tmp_path):
    from lyapverify.errors import UserError

    data, c, s = _toy_problem()
    ck = tmp_path / "ck.pt"
    train_certificate(c, s, data, TrainConfig(epochs=2), progress=False, checkpoint=ck)
    with pytest.raises(UserError, match="epochs=1"):
        train_certificate(
            c, s, data, TrainConfig(epochs=1), progress=False, checkpoint=ck, resume=True
        )
    short = Rollouts(data.obs[:100], data.J[:100], data.x0[:100])
    with pytest.raises(UserError, match="100 of M=5"):
        train_certificate(
            c, s, short, TrainConfig(epochs=3), progress=False, checkpoint=ck, resume=True
        )


# -- the robust recipe ---------------------------------------------------------------------
def _toy_sampler():
    from lyapverify.rl.certificate import StateSampler

    system = get_system("gym_pendulum")
    policy = from_callables(
        lambda o: -5 * o[:, 1:2] - 1.0 * o[:, 2:3],
        lambda o: -(1 - o[:, 0:1]) - 0.1 * o[:, 2:3] ** 2,
        3,
        [-2.0],
        [2.0],
    )
    return StateSampler(system, policy, M=5, delta=0.05)


def _robust_cfg(**kw):
    base = dict(
        recipe="robust",
        epochs=4,
        n_train=256,
        batch_size=128,
        margin=0.01,
        mine_every=2,
        mine_pool=512,
        mine_keep=64,
        mine_local=2,
        checkpoint_every=2,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_robust_recipe_draws_fresh_states_and_mines():
    sampler = _toy_sampler()
    seen = []

    class Recording:
        def __call__(self, n, g):
            d = sampler(n, g)
            seen.append(d.x0)
            return d

        def near(self, x0, k, scale, g):
            d = sampler.near(x0, k, scale, g)
            assert d.x0.shape[0] <= k * x0.shape[0]
            return d

    torch.manual_seed(0)
    cert = Certificate(None, torch.tensor([1.0, 0.0, 0.0]), 0.0, beta=0.01)
    sigma = StepWeights(3, 5)
    r = train_certificate(cert, sigma, None, _robust_cfg(), sampler=Recording(), progress=False)
    # 4 fresh training draws + 2 mining pools, all different, none from the test seed
    assert len(seen) == 6 and len(r.mining) == 2
    assert all(not torch.equal(seen[0], s) for s in seen[1:])
    g_test = torch.Generator().manual_seed(1)  # the test set of seed 0 (certify: seed + 1)
    x_test = sample_states(sampler.system, 256, 0.05, g_test)
    assert not any(torch.isclose(s[:, None], x_test[None]).all(-1).any() for s in seen)
    assert all(set(m) >= {"pool_violations", "hard_violations"} for m in r.mining)
    # the margin is F evaluated at alpha + margin
    assert TrainConfig(recipe="robust", margin=0.01).train_alpha == pytest.approx(0.03)
    assert TrainConfig(recipe="paper", margin=0.01).train_alpha == pytest.approx(0.02)


def test_robust_resume_gives_the_uninterrupted_result(tmp_path):
    sampler = _toy_sampler()

    def fresh():
        torch.manual_seed(0)
        return Certificate(None, torch.tensor([1.0, 0.0, 0.0]), 0.0, beta=0.01), StepWeights(3, 5)

    c1, s1 = fresh()
    train_certificate(c1, s1, None, _robust_cfg(epochs=6), sampler=sampler, progress=False)
    c2, s2 = fresh()
    ck = tmp_path / "ck.pt"
    train_certificate(
        c2, s2, None, _robust_cfg(epochs=2), sampler=sampler, progress=False, checkpoint=ck
    )
    c3, s3 = fresh()
    r = train_certificate(
        c3,
        s3,
        None,
        _robust_cfg(epochs=6),
        sampler=sampler,
        progress=False,
        checkpoint=ck,
        resume=True,
    )
    assert r.resumed_from == 2 and len(r.history) == 6
    for a, b in zip(
        [*c1.phi.parameters(), *s1.parameters()],
        [*c3.phi.parameters(), *s3.parameters()],
        strict=True,
    ):
        assert torch.equal(a, b)


def test_near_states_stay_in_the_domain_outside_the_ball():
    sampler = _toy_sampler()
    g = torch.Generator().manual_seed(0)
    x0 = torch.tensor([[3.1, 7.9], [0.06, 0.0], [-3.1, -7.9]])
    d = sampler.near(x0, 200, 0.05, g)
    x = d.x0
    assert x.shape[0] > 300
    assert (x[:, 0] >= -math.pi).all() and (x[:, 0] < math.pi).all()
    assert (x[:, 1].abs() <= 8.0).all()
    assert (x.norm(dim=1) >= 0.05).all()
