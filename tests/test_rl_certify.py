"""The rl-certify task end to end (tiny budget) and its bad-input contract (exit 2, one line)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lyapverify.cli import main

sb3 = pytest.importorskip("stable_baselines3")
gym = pytest.importorskip("gymnasium")

REPO = Path(__file__).resolve().parents[1]
PPO = REPO / "models" / "rl" / "pendulum_ppo.zip"
CARTPOLE_SAC = REPO / "models" / "rl" / "cartpole_sac.zip"

TINY = """
task: rl-certify
env: pendulum
policy: {policy}
M: 3
train: {{recipe: robust, n_train: 256, epochs: 2, batch_size: 128, mine_every: 1, mine_pool: 2000, mine_keep: 64}}
n_test: 300
equilibrium: {{steps: 200, tail: 20}}
figure_grid: 15
trajectories: 2
seed: 4
"""


def _spec(tmp_path: Path, policy: str, extra: str = "", name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(TINY.format(policy=policy) + extra)
    return p


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def ppo_policy() -> Path:
    if not PPO.exists():
        pytest.skip("models/rl/pendulum_ppo.zip not trained yet")
    return PPO


def test_tiny_end_to_end(tmp_path, capsys, ppo_policy):
    spec = _spec(tmp_path, f"{{algo: ppo, file: {ppo_policy}}}")
    out = tmp_path / "r.json"
    code = main(["run", str(spec), "--json", str(out), "--no-progress"])
    r = json.loads(out.read_text())
    # a sampled check is never called by a proof's word
    assert r["status"] in ("holds_on_samples", "unknown")
    assert code == (0 if r["status"] == "holds_on_samples" else 3)
    assert "not a proof" in r["claim"]
    for key in (
        "satisfied_fraction",
        "n_test",
        "M",
        "alpha",
        "delta",
        "weight_bins",
        "exports",
        "seed",
    ):
        assert key in r
    assert (
        r["n_test"] == 300
        and r["M"] == 3
        and r["alpha"] == 0.02
        and r["delta"] == 0.05
        and r["seed"] == 4
    )
    assert 0.0 <= r["satisfied_fraction"] <= 1.0
    assert r["baseline"]["M"] == 1 and 0.0 <= r["baseline_satisfied_fraction"] <= 1.0
    assert sum(r["weight_bins"]) == pytest.approx(1.0)
    assert r["equilibrium"]["start"] == [0.0, 0.0]
    assert r["dynamics"]["name"] == "gym_pendulum"
    for name in ("policy.onnx", "certificate.onnx", "weights.onnx"):
        assert r["exports"][name]["check"]["passed"], name
        assert Path(r["exports"][name]["file"]).is_file()
    # only operators the bound engine handles (Gemm/MatMul, LeakyRelu/Relu, Abs, Mul, Add,
    # Sub, ReduceSum, Softmax; Tanh in SAC actors): no Concat, Min or Clip
    import onnx

    allowed = {
        "Gemm",
        "MatMul",
        "LeakyRelu",
        "Relu",
        "Abs",
        "Mul",
        "Add",
        "Sub",
        "ReduceSum",
        "Softmax",
        "Tanh",
    }
    for name in ("policy.onnx", "certificate.onnx", "weights.onnx"):
        ops = {n.op_type for n in onnx.load(r["exports"][name]["file"]).graph.node}
        assert ops <= allowed, (name, ops - allowed)
    for key in ("fig3", "fig4", "fig5"):
        assert Path(r["figures"][key]).is_file()
    assert 0.0 <= r["policy_success_rate"] <= 1.0

    # the exports recompute V and σ without our code: policy clipped, σ sums to M
    import onnxruntime as ort

    obs = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32) * [1, 1, 8]
    a = ort.InferenceSession(r["exports"]["policy.onnx"]["file"]).run(
        None, {"obs": obs.astype(np.float32)}
    )[0]
    s = ort.InferenceSession(r["exports"]["weights.onnx"]["file"]).run(
        None, {"obs": obs.astype(np.float32)}
    )[0]
    assert a.shape == (50, 1) and (np.abs(a) <= 2.0 + 1e-6).all()
    assert s.shape == (50, 3) and np.allclose(s.sum(1), 3.0, atol=1e-4)

    # the stored certificate evaluates without training and gives the same numbers
    assert r["recipe"] == "robust" and r["train"]["mining"] and r["train"]["train_alpha"] > 0.02
    spec2 = _spec(
        tmp_path,
        f"{{algo: ppo, file: {ppo_policy}}}",
        f"certificate: {r['certificate_file']}\nfigures: false\nexports: false\n"
        "formal: {budget_s: 4, presplit: 16, batch_size: 256, min_width: 0.05, "
        "check_samples: 500}\n",
        "s2.yaml",
    )
    out2 = tmp_path / "r2.json"
    main(["run", str(spec2), "--json", str(out2), "--no-progress", "--out", str(tmp_path / "a2")])
    r2 = json.loads(out2.read_text())
    assert r2["satisfied_fraction"] == r["satisfied_fraction"]
    assert r2["baseline_satisfied_fraction"] == r["baseline_satisfied_fraction"]
    # the formal section: what was proven, in volumes that add up, soundly
    f = r2["formal"]
    assert f["status"] in ("verified", "falsified", "unknown")
    assert r2["status"] == f["status"]  # with formal:, the proof decides the status
    total = f["proven_volume"] + f["falsified_volume"] + f["undecided_volume"]
    assert total == pytest.approx(f["region_volume"], rel=1e-6)
    assert f["region_volume"] == pytest.approx(2 * np.pi * 16 - 0.1**2, rel=1e-6)
    assert f["excluded"] == "max_i |x_i| < 0.05"
    assert f["check_in_proven_boxes"]["violations"] == 0
    assert f["graph"]["check"]["passed"] and Path(f["graph"]["file"]).is_file()
    assert Path(f["figure"]).is_file()
    for c in f["counterexamples"]:
        assert c["F"] > 0

    # an ONNX policy + value pair plugs in the same way (certificate.onnx merges value.onnx)
    import torch

    from lyapverify.export import to_onnx
    from lyapverify.rl.policies import from_sb3

    pol = from_sb3(ppo_policy, "ppo")
    ex = torch.zeros(2, 3)
    to_onnx(pol.actor, ex, tmp_path / "pi.onnx", input_names=["obs"])
    to_onnx(pol.value, ex, tmp_path / "J.onnx", input_names=["obs"])
    spec3 = _spec(
        tmp_path,
        f"{{algo: onnx, policy: {tmp_path / 'pi.onnx'}, value: {tmp_path / 'J.onnx'}}}",
        "figures: false\nbaseline_M: null\n",
        "s3.yaml",
    )
    out3 = tmp_path / "r3.json"
    main(["run", str(spec3), "--json", str(out3), "--no-progress", "--out", str(tmp_path / "a3")])
    r3 = json.loads(out3.read_text())
    assert r3["satisfied_fraction"] == r["satisfied_fraction"]
    assert r3["exports"]["certificate.onnx"]["check"]["passed"]
    assert r3["baseline"] is None


def test_unloadable_policy_file(tmp_path, capsys):
    bad = tmp_path / "garbage.zip"
    bad.write_bytes(b"\x00not a policy")
    spec = _spec(tmp_path, f"{{algo: sac, file: {bad}}}")
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "garbage.zip" in err and "cannot load" in err


def test_missing_policy_file(tmp_path, capsys):
    spec = _spec(tmp_path, "{algo: ppo, file: nowhere.zip}")
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "policy.file" in err and "not found" in err


def test_observation_size_mismatch(tmp_path, capsys):
    if not CARTPOLE_SAC.exists():
        pytest.skip("models/rl/cartpole_sac.zip not trained yet")
    spec = _spec(tmp_path, f"{{algo: sac, file: {CARTPOLE_SAC}}}")  # a 5-d policy on the pendulum
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "cartpole_sac.zip" in err and "size 5" in err and "size 3" in err


def test_M_below_one(tmp_path, capsys, ppo_policy):
    spec = _spec(tmp_path, f"{{algo: ppo, file: {ppo_policy}}}")
    spec.write_text(spec.read_text().replace("M: 3", "M: 0"))
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "s.yaml: M" in err and "at least 1" in err


def test_paper_recipe_rejects_robust_fields(tmp_path, capsys, ppo_policy):
    spec = _spec(tmp_path, f"{{algo: ppo, file: {ppo_policy}}}")
    text = spec.read_text()
    for recipe in ("recipe: paper, ", ""):  # paper is the default recipe
        spec.write_text(text.replace("recipe: robust, ", f"{recipe}margin: 0.05, "))
        assert main(["run", str(spec), "--no-progress"]) == 2
        err = _one_line_error(capsys)
        assert "train.margin" in err and "recipe: robust" in err


def test_formal_needs_a_torch_policy(tmp_path, capsys, ppo_policy):
    import torch

    from lyapverify.export import to_onnx
    from lyapverify.rl.policies import from_sb3

    pol = from_sb3(ppo_policy, "ppo")
    to_onnx(pol.actor, torch.zeros(2, 3), tmp_path / "pi.onnx", input_names=["obs"])
    to_onnx(pol.value, torch.zeros(2, 3), tmp_path / "J.onnx", input_names=["obs"])
    spec = _spec(
        tmp_path,
        f"{{algo: onnx, policy: {tmp_path / 'pi.onnx'}, value: {tmp_path / 'J.onnx'}}}",
        "formal: {budget_s: 5}\n",
    )
    assert main(["run", str(spec), "--no-progress"]) == 2
    err = _one_line_error(capsys)
    assert "formal" in err and "torch policy" in err


def test_bad_algo_fields(tmp_path, capsys):
    spec = _spec(tmp_path, "{algo: onnx, file: x.zip}")
    assert main(["run", str(spec), "--no-progress"]) == 2
    _one_line_error(capsys)


@pytest.mark.parametrize("name,algo", [("pendulum_ppo", "ppo"), ("pendulum_sac", "sac")])
def test_shipped_certificate_evaluates_without_training(tmp_path, name, algo):
    cert = REPO / "models" / "rl" / f"{name}_certificate.pt"
    pol = REPO / "models" / "rl" / f"{name}.zip"
    if not (cert.exists() and pol.exists()):
        pytest.skip("shipped certificate not present")
    spec = tmp_path / "s.yaml"
    spec.write_text(
        f"task: rl-certify\nenv: pendulum\npolicy: {{algo: {algo}, file: {pol}}}\nM: 15\n"
        f"certificate: {cert}\nn_test: 2000\nfigures: false\nexports: false\nseed: 11\n"
    )
    out = tmp_path / "r.json"
    main(["run", str(spec), "--json", str(out), "--no-progress"])
    r = json.loads(out.read_text())
    # the full-length runs measured 100.00% (PPO, robust recipe) and 99.97% (SAC, paper) on
    # 10,000 states, the one-step baselines 92.35% / 92.6%: the stored M-step one stays above
    assert r["satisfied_fraction"] >= 0.99
    assert r["satisfied_fraction"] > r["baseline_satisfied_fraction"] + 0.03
    assert r["weight_bins"][-1] > 0.5  # weight concentrates at the end of the horizon


# --------------------------------------------------------------------------------------
# status words and the shipped specs
# --------------------------------------------------------------------------------------
def test_status_words_keep_sampling_apart_from_proof():
    from lyapverify.report import exit_code
    from lyapverify.rl.certify import job_status

    passed = {"satisfied_fraction": 1.0, "violations": 0}
    failed = {"satisfied_fraction": 0.99, "violations": 3}
    status, claim = job_status(passed, 100, None)
    assert status == "holds_on_samples" and exit_code(status) == 0
    assert "not a proof" in claim and "every one of the 100" in claim
    status, claim = job_status(failed, 100, None)
    assert status == "unknown" and exit_code(status) == 3 and "3 of the 100" in claim
    formal = {"n_counterexamples": 24, "proven_fraction_of_region": 0.336}
    for proof, code in (("verified", 0), ("falsified", 1), ("unknown", 3)):
        status, claim = job_status(passed, 100, {**formal, "status": proof})
        assert status == proof and exit_code(status) == code
        assert "the sampled check (not a proof)" in claim
    assert "24 float64-confirmed" in job_status(passed, 100, {**formal, "status": "falsified"})[1]
    assert "33.60%" in job_status(failed, 100, {**formal, "status": "unknown"})[1]


SHIPPED_RL = sorted((REPO / "specs").glob("rl_*.yaml"))


@pytest.mark.parametrize("spec", SHIPPED_RL, ids=[p.stem for p in SHIPPED_RL])
def test_shipped_rl_specs_load_their_certificate(spec):
    """Every shipped rl_*.yaml evaluates a shipped certificate; training is in train_rl_*."""
    from lyapverify.spec import load_spec

    m = load_spec(spec).model
    assert m.certificate is not None and m.certificate.is_file(), spec.name
    assert m.certificate.parent == (REPO / "models" / "rl").resolve()
    assert "train" not in load_spec(spec).raw
    t = load_spec(REPO / "specs" / f"train_{spec.name.replace('_formal', '')}")
    assert t.model.certificate is None and "train" in t.raw
    for key in ("env", "M", "alpha", "beta", "delta"):
        assert getattr(t.model, key) == getattr(m, key), key
    assert t.model.policy.file == m.policy.file


def test_shipped_pendulum_ppo_spec_evaluates_in_seconds(tmp_path, capsys):
    import time

    t0 = time.perf_counter()
    out = tmp_path / "r.json"
    code = main(["run", str(REPO / "specs" / "rl_pendulum_ppo.yaml"), "--json", str(out)])
    wall = time.perf_counter() - t0
    r = json.loads(out.read_text())
    assert r["train"]["loaded"] and r["baseline"]["train"]["loaded"]  # nothing was trained
    assert r["status"] == "holds_on_samples" and code == 0  # 100.00% of 10,000 states
    assert r["satisfied_fraction"] == 1.0 and r["n_test"] == 10000
    assert "not a proof" in capsys.readouterr().out
    assert wall < 120, f"{wall:.0f} s"  # 11 s measured on 2 shared cores
