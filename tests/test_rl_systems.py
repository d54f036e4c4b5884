"""The RL benchmark plants: Gymnasium's Pendulum-v1 and DeepMind Control's cartpole swing-up."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lyapverify.systems import get_system
from lyapverify.systems.cartpole import CartpoleSwingup, capsule_inertia, swingup_reward

DATA = Path(__file__).parent / "data"


# -- Gymnasium pendulum -------------------------------------------------------------------
def test_gym_pendulum_matches_gymnasium():
    gym = pytest.importorskip("gymnasium")
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    system = get_system("gym_pendulum").double()
    rng = np.random.default_rng(0)
    # include speeds beyond the clip, torques beyond the limit, angles beyond ±π
    states = np.c_[rng.uniform(-7, 7, 400), rng.uniform(-8, 8, 400)]
    states[:50, 1] = rng.choice([-7.99, 7.99], 50)
    us = rng.uniform(-3, 3, 400)
    want_x, want_obs = [], []
    for s, u in zip(states, us, strict=True):
        env.state = s.copy()
        obs, *_ = env.step(np.array([u], dtype=np.float32))
        want_x.append(env.state.copy())
        want_obs.append(obs)
    u32 = torch.tensor(np.float32(us)).double()[:, None]  # gymnasium applies the float32 action
    x_next = system.step(torch.tensor(states), u32)
    # gymnasium multiplies the float32 torque in float32 (numpy 2 promotion): ~1e-8 apart
    assert np.abs(x_next.numpy() - np.array(want_x)).max() < 1e-6
    obs = system.observe(x_next).numpy()
    assert np.abs(obs - np.array(want_obs)).max() < 1e-6
    # the clip really happened somewhere, so the test covers it
    assert (np.abs(np.array(want_x)[:, 1]) == 8.0).any()


def test_gym_pendulum_domain_and_equilibrium():
    system = get_system("gym_pendulum")
    assert system.domain_lower.tolist() == pytest.approx([-math.pi, -8.0])
    assert system.domain_upper.tolist() == pytest.approx([math.pi, 8.0])
    x = system.x_eq.reshape(1, -1)
    assert torch.equal(system.step(x, torch.zeros(1, 1)), x)  # upright is an equilibrium
    wrapped = system.wrap(torch.tensor([[3 * math.pi / 2, 1.0], [-math.pi, 0.0]]))
    assert wrapped[:, 0].tolist() == pytest.approx([-math.pi / 2, -math.pi])


# -- cartpole -------------------------------------------------------------------------------
def test_capsule_inertia_is_mujocos():
    # MuJoCo compiles the suite's pole (capsule r=0.045, length 1, mass 0.1) to 0.00942459
    assert capsule_inertia(0.1, 0.045, 1.0) == pytest.approx(0.00942459, abs=1e-8)


def _reference():
    d = np.load(DATA / "dmc_cartpole_reference.npz")
    return d["states"], d["us"], d["rews"]


def test_cartpole_matches_recorded_dm_control_steps():
    """One physics step from every state of trajectories recorded from dm_control 1.0.52
    (tools/dmc_cartpole_reference.py), including states pushed past the rails' ends."""
    S, U, R = _reference()
    system = CartpoleSwingup({"action_repeat": 1}).double()
    for ep in range(S.shape[0]):
        nxt = system.step(torch.tensor(S[ep, :-1]), torch.tensor(U[ep])[:, None]).numpy()
        err = np.abs(nxt - S[ep, 1:]).max(axis=1)
        wall = np.abs(S[ep, :-1, 0]) > 1.8
        assert err[~wall].max() < 1e-9
        if wall.any():
            assert err[wall].max() < 1e-5  # MuJoCo's constraint solver tolerance
        rew = [swingup_reward(S[ep, k + 1], U[ep, k]) for k in range(U.shape[1])]
        assert np.abs(np.array(rew) - R[ep]).max() < 1e-12
    assert (np.abs(S[..., 0]) > 1.8).any()  # the soft rail limit is exercised


def test_cartpole_rollout_matches_recording():
    S, U, _ = _reference()
    system = CartpoleSwingup({"action_repeat": 1}).double()
    x = torch.tensor(S[1, :1])
    for k in range(U.shape[1]):
        x = system.step(x, torch.tensor([[U[1, k]]]))
    assert np.abs(x.numpy()[0] - S[1, -1]).max() < 1e-8


def test_cartpole_numpy_step_equals_torch_and_action_repeat():
    system = CartpoleSwingup().double()
    rng = np.random.default_rng(1)
    x = np.c_[
        rng.uniform(-1.9, 1.9, 20),
        rng.uniform(-4, 4, 20),
        rng.uniform(-3, 3, 20),
        rng.uniform(-6, 6, 20),
    ]
    u = rng.uniform(-1.5, 1.5, 20)
    t = system.step(torch.tensor(x), torch.tensor(u)[:, None]).numpy()
    n = np.array([system.step_numpy(xi, ui) for xi, ui in zip(x, u, strict=True)])
    assert np.abs(t - n).max() < 1e-10
    one = CartpoleSwingup({"action_repeat": 1}).double()
    y = torch.tensor(x)
    for _ in range(8):
        y = one.step(y, torch.tensor(u)[:, None])
    assert torch.allclose(y, torch.tensor(t), atol=1e-12)
    obs = system.observe(torch.tensor(x))
    assert obs.shape == (20, 5)
    assert torch.allclose(obs[:, 1] ** 2 + obs[:, 2] ** 2, torch.ones(20, dtype=obs.dtype))


def test_cartpole_against_live_dm_control():
    suite = pytest.importorskip("dm_control.suite")
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 3})
    phys = env.physics
    system = CartpoleSwingup({"action_repeat": 1}).double()
    rng = np.random.default_rng(3)
    env.reset()
    errs = []
    for _ in range(200):
        s = np.r_[phys.data.qpos, phys.data.qvel].copy()
        u = rng.uniform(-1, 1)
        ts = env.step([u])
        s1 = np.r_[phys.data.qpos, phys.data.qvel]
        errs.append(
            np.abs(system.step(torch.tensor(s[None]), torch.tensor([[u]])).numpy()[0] - s1).max()
        )
        assert swingup_reward(s1, u) == pytest.approx(ts.reward, abs=1e-12)
    assert max(errs) < 1e-6


def test_cartpole_env_reset_distribution_and_reward():
    pytest.importorskip("gymnasium")
    from lyapverify.rl.envs import CartpoleSwingupEnv

    env = CartpoleSwingupEnv()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5,)
    assert obs[1] < -0.99  # hanging down at θ ≈ π
    assert env.max_steps == 125  # 10 s at 8 × 0.01 s
    total, steps, done = 0.0, 0, False
    while not done:
        obs, r, term, trunc, _ = env.step(np.array([0.0]))
        total += r
        steps += 1
        done = term or trunc
    assert steps == 125
    assert 0 <= total < 1000 * 0.25  # hanging: upright term ~0
