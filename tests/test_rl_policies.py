"""Policies and value functions from SB3 zips, ONNX files and callables (paper §5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lyapverify.errors import ModelError
from lyapverify.rl import policies

sb3 = pytest.importorskip("stable_baselines3")
gym = pytest.importorskip("gymnasium")

MODELS = Path(__file__).resolve().parents[1] / "models" / "rl"


def _obs(n=256, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.c_[np.cos(th), np.sin(th), rng.uniform(-8, 8, n)].astype(np.float32)


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory):
    env = gym.make("Pendulum-v1")
    m = sb3.SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[32, 32]), seed=0, device="cpu")
    # move the weights away from their init so the two critics and the actor differ clearly
    with torch.no_grad():
        for p in m.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("sac") / "sac.zip"
    m.save(path)
    return path


@pytest.fixture(scope="module")
def ppo_zip(tmp_path_factory):
    env = gym.make("Pendulum-v1")
    m = sb3.PPO("MlpPolicy", env, n_steps=64, seed=0, device="cpu")
    with torch.no_grad():
        for p in m.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ppo") / "ppo.zip"
    m.save(path)
    return path


def test_ppo_action_and_critic(ppo_zip):
    pol = policies.from_sb3(ppo_zip, "ppo")
    model = sb3.PPO.load(ppo_zip, device="cpu")
    obs = _obs()
    want_a, _ = model.predict(obs, deterministic=True)
    got_a = pol.act(torch.tensor(obs)).numpy()
    assert np.abs(got_a - want_a).max() < 1e-5
    assert (np.abs(got_a) <= 2.0).all() and (np.abs(got_a) == 2.0).any()  # clipped like SB3
    with torch.no_grad():
        want_v = model.policy.predict_values(torch.tensor(obs)).numpy()
    assert np.abs(pol.J(torch.tensor(obs)).numpy() - want_v).max() < 1e-5
    assert pol.obs_dim == 3 and pol.act_dim == 1 and pol.exportable


def test_sac_value_is_min_q_at_the_deterministic_action(sac_zip):
    pol = policies.from_sb3(sac_zip, "sac")
    model = sb3.SAC.load(sac_zip, device="cpu")
    obs = torch.tensor(_obs())
    with torch.no_grad():
        a_det = model.policy.actor(obs, deterministic=True)  # squashed, in [−1, 1]
        q1, q2 = model.policy.critic(obs, a_det)
        want = torch.minimum(q1, q2)
        torch.manual_seed(0)
        a_sto = model.policy.actor(obs, deterministic=False)
        s1, s2 = model.policy.critic(obs, a_sto)
        stochastic = torch.minimum(s1, s2)
    got = pol.J(obs)
    assert torch.allclose(got, want, atol=1e-5)
    assert (got - stochastic).abs().max() > 1e-2  # the seed code's stochastic-action value differs
    want_a, _ = model.predict(obs.numpy(), deterministic=True)
    assert np.abs(pol.act(obs).numpy() - want_a).max() < 1e-5


def test_unloadable_file_names_it(tmp_path):
    bad = tmp_path / "broken.zip"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(ModelError) as e:
        policies.from_sb3(bad, "ppo")
    msg = str(e.value)
    assert "broken.zip" in msg and "\n" not in msg


def test_onnx_and_callable_policies_plug_in(tmp_path, ppo_zip):
    from lyapverify.export import to_onnx

    pol = policies.from_sb3(ppo_zip, "ppo")
    ex = torch.tensor(_obs(8))
    to_onnx(pol.actor, ex, tmp_path / "pi.onnx")
    to_onnx(pol.value, ex, tmp_path / "J.onnx")
    onx = policies.from_onnx(tmp_path / "pi.onnx", tmp_path / "J.onnx", [-2.0], [2.0])
    obs = torch.tensor(_obs(100, seed=1))
    assert torch.allclose(onx.act(obs), pol.act(obs), atol=1e-5)
    assert torch.allclose(onx.J(obs), pol.J(obs), atol=1e-4)
    assert onx.obs_dim == 3 and not onx.exportable
    cal = policies.from_callables(lambda o: pol.act(o) * 10, lambda o: pol.J(o), 3, [-2.0], [2.0])
    assert (cal.act(obs).abs() <= 2.0).all()  # our clip applies to a user's callable too
    with pytest.raises(ModelError):
        policies.from_onnx(tmp_path / "pi.onnx", tmp_path / "missing.onnx", [-2.0], [2.0])


@pytest.mark.parametrize(
    "name,algo,obs_dim",
    [("pendulum_ppo", "ppo", 3), ("pendulum_sac", "sac", 3), ("cartpole_sac", "sac", 5)],
)
def test_shipped_policies_are_small_and_load(name, algo, obs_dim):
    path = MODELS / f"{name}.zip"
    if not path.exists():
        pytest.skip(f"{path} not trained yet")
    assert path.stat().st_size < 1_000_000
    pol = policies.from_sb3(path, algo)
    assert pol.obs_dim == obs_dim
