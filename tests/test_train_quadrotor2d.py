"""tools/train_quadrotor2d.py (the quadrotor's PGD + volume-target recipe) and the trained
quadrotor specs it writes (specs/quadrotor2d_M<M>.yaml)."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch
import yaml
from conftest import REPO
from test_verify_spec import _sublevel_points

from lyapverify.attack import find_counterexamples, recheck_by_simulation
from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec, validate_spec
from lyapverify.systems import system_class

TRAINED = [REPO / "specs" / f"quadrotor2d_M{M}.yaml" for M in (1, 2, 3)]  # Yang et al.'s plant
# the stop-21..23 rows on the default plant (dt 0.05, explicit Euler), moved in stop 24
TRAINED += [REPO / "specs" / "candidates" / f"quadrotor2d_dt005_M{M}.yaml" for M in (1, 2, 3)]
# trained pairs whose proof did not finish yet (docs/synthesis.md): the same sampled checks
TRAINED += [REPO / "specs" / "candidates" / f"quadrotor2d_M{M}.yaml" for M in (1, 2, 3)]
# the stop-15 M = 1 pair, the start of the shipped ones (verified, docs/reports/candidates/)
TRAINED += [REPO / "specs" / "candidates" / "quadrotor2d_M1_base.yaml"]
# the stop-24 M = 1 row (Yang et al.'s plant, guard margin 0.03), the start of the stop-25 row
TRAINED += [REPO / "specs" / "candidates" / "quadrotor2d_M1_yang_stop24.yaml"]


# a trained pair on the trainer's default plant (the default --lqr-spec's)
DEFAULT_PLANT_M1 = REPO / "specs" / "candidates" / "quadrotor2d_dt005_M1.yaml"


def _tool():
    path = REPO / "tools" / "train_quadrotor2d.py"
    spec = importlib.util.spec_from_file_location("train_quadrotor2d", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pairs(bias):
    """A biased-pair controller for a random gain, ``x: [20000, 6]`` uniform in X, and the
    pre-activations of its pair units 0..3 there."""
    tool = _tool()
    system = system_class("quadrotor2d")({})
    g = torch.Generator().manual_seed(0)
    K = torch.randn(2, 6, generator=g)
    ctrl = tool.biased_pair_controller(system, K, 8, bias, g)
    lo, up = system.domain_lower.reshape(-1).float(), system.domain_upper.reshape(-1).float()
    x = lo + (up - lo) * torch.rand(20000, 6, generator=g)
    pre = x @ ctrl.net.layers[0].weight[:4].T + ctrl.net.layers[0].bias[:4]
    return system, K, ctrl, x, pre


def test_biased_pairs_hold_the_saturated_linear_gain_exactly_over_X():
    system, K, ctrl, x, pre = _pairs(1.0)
    want = torch.clamp(system.u_eq.reshape(1, -1) - x @ K.T, system.u_lower, system.u_upper)
    # the 4 free units start with output weights 1e-4: the gain is exact up to them
    assert torch.allclose(ctrl(x), want.float(), atol=5e-3)
    # no kink of the pairs inside X: the pre-activations of units 0..3 stay positive
    assert bool((pre > 0).all())


def test_bias_below_one_puts_kinks_inside_X():
    """The check above can fail: with bias 0.3 some pair pre-activation changes sign on X."""
    *_, pre = _pairs(0.3)
    assert bool((pre < 0).any())


def test_tool_writes_a_loadable_verify_spec(tmp_path):
    tool = _tool()
    rc = tool.main(
        [
            "--steps",
            "2",
            "--quiet",
            "--models",
            str(tmp_path / "m"),
            "--spec",
            str(tmp_path / "q.yaml"),
        ]
    )
    assert rc == 0
    meta = json.loads((tmp_path / "m" / "train.json").read_text())
    assert meta["step"] in (0, 1) and meta["volume"] >= 0
    p = problem_from_spec(load_spec(tmp_path / "q.yaml").model)
    assert p.M == 1 and p.rho == pytest.approx(0.8)
    assert hasattr(p.lyapunov, "Q")  # quadratic: the exact-V bounds apply


@pytest.mark.parametrize("spec_file", TRAINED, ids=lambda f: f.parent.name + "/" + f.stem)
def test_trained_quadrotor_spec_has_no_counterexample_in_its_sublevel_set(spec_file):
    if not spec_file.is_file():
        pytest.skip("spec not shipped")
    spec = load_spec(spec_file).model
    p = problem_from_spec(spec)
    x = _sublevel_points(p, 200_000, seed=7)  # the M = 3 ellipsoid is 86 % outside X
    assert len(x) > 10_000
    assert not bool(recheck_by_simulation(p, x).confirmed.any())
    # above the sampled clean level of training, PGD falsifies (the check can fail)
    models = REPO / "models" / spec_file.relative_to(REPO / "specs").parent / spec_file.stem
    meta = json.loads((models / "train.json").read_text())
    high = max(1.25 * meta["clean_level"], 1.1 * p.rho)
    assert len(find_counterexamples(p.with_rho(high), seed=0)) > 0


@pytest.mark.slow
def test_trained_quadrotor_M1_spec_verifies():
    from lyapverify import verify

    f = REPO / "specs" / "quadrotor2d_M1.yaml"
    if not f.is_file():
        pytest.skip("spec not shipped")
    r = verify(f, roa_samples=100_000, roa_trials=1)
    assert r.status == "verified" and r.roa["volume"] > 40


def _midpoint_lqr_spec(path):
    """The shipped LQR reference spec on the midpoint plant (dt 0.01): a valid --lqr-spec."""
    text = (REPO / "specs" / "quadrotor2d_lqr_M1.yaml").read_text()
    plant = "{name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}"
    path.write_text(text.replace("{name: quadrotor2d}", plant))
    return path


def test_lqr_spec_sets_the_plant_of_training_and_of_the_written_spec(tmp_path):
    tool = _tool()
    ref = _midpoint_lqr_spec(tmp_path / "ref.yaml")
    out = ["--models", str(tmp_path / "m"), "--spec", str(tmp_path / "q.yaml")]
    assert tool.main(["--steps", "1", "--quiet", "--lqr-spec", str(ref), *out]) == 0
    p = problem_from_spec(load_spec(tmp_path / "q.yaml").model)
    assert p.system.params["dt"] == 0.01
    assert p.system.params["position_integration"] == "midpoint"


def test_midpoint_plant_has_no_uncontrolled_rows_and_no_face_term():
    tool = _tool()
    system = system_class("quadrotor2d")({"dt": 0.01, "position_integration": "midpoint"})
    assert tool.uncontrolled_rows(system) == []  # q+ depends on u through v+


def test_uncontrolled_rows_are_the_position_euler_steps():
    tool = _tool()
    system = system_class("quadrotor2d")({})
    dt = float(system.params["dt"])
    assert tool.uncontrolled_rows(system) == [(0, 3, dt), (1, 4, dt), (2, 5, dt)]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_face_level_is_the_exit_qp_minimum(seed):
    """face_level against cvxpy on min x^T Q x s.t. x_j + k x_v >= h, x_j <= h (both cases:
    the half-space minimiser inside or beyond the face, by scaling Q's (j, j) entry)."""
    import cvxpy as cp
    import numpy as np

    tool = _tool()
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, 6, generator=g, dtype=torch.float64)
    Q = A @ A.T + 0.5 * torch.eye(6, dtype=torch.float64)
    Q[1, 1] += 5.0 * seed  # larger seeds push the minimiser beyond x_1 = h
    j, v, k, h = 1, 4, 0.05, torch.tensor(0.75, dtype=torch.float64)
    x = cp.Variable(6)
    Qn = Q.numpy()
    prob = cp.Problem(
        cp.Minimize(cp.quad_form(x, 0.5 * (Qn + Qn.T))), [x[j] + k * x[v] >= 0.75, x[j] <= 0.75]
    )
    prob.solve()
    want = float(prob.value)
    got = float(tool.face_level(Q, j, v, k, h))
    assert np.isclose(got, want, rtol=1e-4, atol=1e-7), (got, want)


@pytest.mark.parametrize(
    "flag,value,message",
    [
        ("--clip", "theta_dott", "--clip: unknown state 'theta_dott'"),
        ("--guard-margin", "3.5", "--guard-margin: expected a margin in [0, 3)"),
        (
            "--attack-face-starts",
            "1.5",
            "--attack-face-starts: expected a share in [0, 1], got 1.5",
        ),
        ("--attack-starts", "0", "--attack-starts: expected a positive count, got 0"),
        ("--witness", "README.md", "--witness README.md: not a falsified verify report"),
        ("--witness-width", "0", "--witness-width: expected a share in (0, 1], got 0.0"),
        ("--witness-starts", "1.5", "--witness-starts: expected a share in [0, 1], got 1.5"),
    ],
)
def test_bad_flag_is_one_line_exit_2_before_any_work(tmp_path, capsys, flag, value, message):
    tool = _tool()
    with pytest.raises(SystemExit) as e:
        tool.main([flag, value, "--models", str(tmp_path / "m")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert not (tmp_path / "m").exists()


def test_guard_margin_writes_a_guarded_spec(tmp_path):
    tool = _tool()
    args = ["--steps", "1", "--quiet", "--guard-margin", "0.03"]
    args += ["--models", str(tmp_path / "m"), "--spec", str(tmp_path / "q.yaml")]
    assert tool.main(args) == 0
    p = problem_from_spec(load_spec(tmp_path / "q.yaml").model)
    assert p.controller.guard is not None and p.controller.guard.margin == pytest.approx(0.03)


def test_find_counterexamples_rejects_a_face_share_outside_0_1():
    tool = _tool()
    system = system_class("quadrotor2d")({})
    _, tr = _trainer()
    cond = tool.UnrolledCondition(system, tr.controller, tr.V, 1, [1.0], 0.001, tr.lo, tr.up)
    with pytest.raises(ValueError, match="face_starts"):
        find_counterexamples(cond, face_starts=-0.1)


def _trainer(*args):
    tool = _tool()
    return tool, tool.Trainer(tool.parser().parse_args(list(args)))


def test_attacked_level_finds_the_verifier_attack_violations_below_a_level():
    """The LQR start pair fails the condition below level 10 (its proven level is 1): the
    verifier's attack at 10 lowers the level to a V where a violation is float64-confirmed;
    a level below the pair's clean level (0.5) stays where it is (the check can fail)."""
    tool, tr = _trainer("--level", "exact")
    with torch.no_grad():
        tr.V.R.mul_(0.3)  # V / 11: the proven level 1 becomes ~0.09, violations below 10
    assert len(tr.buffer) == 0
    got = tr.attacked_level(10.0)
    assert got < 10.0
    assert len(tr.buffer) > 0  # the attack's counterexamples join the training data D
    with torch.no_grad():
        V0, F, e = tr.terms(tr.buffer, 0.001)
    assert bool((((F > 0) | (e > 0)) & (V0 < 10.0)).all())
    cond = tool.UnrolledCondition(
        tr.system, tr.controller, tr.V, 1, [1.0], 0.001, tr.lo, tr.up, rho=got * 1.001
    )
    ce = find_counterexamples(cond, origin_box=0.01, seed=0)
    assert len(ce) > 0
    with torch.no_grad():
        V0, F, e = tr.terms(ce.x, 0.001)
    assert bool(((F > 0) | (e > 0)).any())
    assert tr.attacked_level(0.05) == 0.05


def test_exact_level_is_capped_by_the_face_levels():
    tool, tr = _trainer("--level", "exact")
    clean, vol = tr.evaluate(20_000)
    assert clean <= float(tr.face_levels().detach().min()) + 1e-6
    assert 0.0 < vol < tool.VOLUME_X


def test_spread_pgd_levels_find_violations_below_the_top_level():
    """With per-start levels in [0.3, 1 + delta] PGD returns violators well below the top
    level, where a search at the top level alone settles near it (shrunk LQR pair)."""
    found = {}
    for mode in ("top", "spread"):
        _, tr = _trainer("--pgd-levels", mode)
        with torch.no_grad():
            tr.V.R.mul_(0.3)
        x = tr.pgd(2048, 20)
        with torch.no_grad():
            V0, F, e = tr.terms(x, 0.001)
        bad = (F > 0) | (e > 0)
        found[mode] = int((bad & (V0 < 0.6)).sum())
    assert found["spread"] > found["top"]


def _run(tool, tmp_path, *args):
    out = tmp_path / "m"
    rc = tool.main(
        ["--steps", "3", "--quiet", "--models", str(out), "--spec", str(tmp_path / "q.yaml"), *args]
    )
    assert rc == 0
    return torch.load(out / "controller.pt"), torch.load(out / "lyapunov.pt")


def test_init_with_frozen_lyapunov_keeps_the_pair_V_and_trains_the_controller(tmp_path):
    """``--init SPEC --freeze-lyapunov`` starts from the spec's pair and leaves its V as it
    is; without ``--freeze-lyapunov`` V moves (the check can fail)."""
    tool = _tool()
    f = DEFAULT_PLANT_M1
    p = problem_from_spec(load_spec(f).model)
    ctrl, V = _run(tool, tmp_path, "--init", str(f), "--freeze-lyapunov", "--lr", "0.01")
    assert torch.equal(V["R"], p.lyapunov.state_dict()["R"].float())
    moved = [not torch.equal(ctrl[k], v.float()) for k, v in p.controller.state_dict().items()]
    assert any(moved)
    _, V2 = _run(tool, tmp_path, "--init", str(f), "--lr", "0.01")
    assert not torch.equal(V2["R"], V["R"])
    # --lyapunov-scale c starts from c V: the pair's level 1/c is the training level 1
    _, V4 = _run(tool, tmp_path, "--init", str(f), "--freeze-lyapunov", "--lyapunov-scale", "4")
    Q = p.lyapunov.Q().detach().float()
    Q4 = V4["eps"] * torch.eye(6) + V4["R"].T @ V4["R"]
    assert torch.allclose(Q4, 4 * Q, rtol=1e-5, atol=1e-7)


def test_lyapunov_file_replaces_V(tmp_path):
    tool = _tool()
    from lyapverify import nets

    P = torch.diag(torch.tensor([4.0, 4.0, 1.0, 0.2, 0.2, 0.3], dtype=torch.float64))
    V = nets.QuadraticLyapunov.from_matrix(P.numpy(), [0.0] * 6, eps=1e-3)
    torch.save({k: v.float() for k, v in V.state_dict().items()}, tmp_path / "V.pt")
    _, got = _run(tool, tmp_path, "--lyapunov", str(tmp_path / "V.pt"), "--freeze-lyapunov")
    Q = got["eps"] * torch.eye(6) + got["R"].T @ got["R"]
    assert torch.allclose(Q.double(), P, atol=1e-5)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--freeze-lyapunov"], "--freeze-lyapunov: needs --init or --lyapunov"),
        (["--init", "specs/pendulum_M1.yaml"], "expected a quadrotor2d pair with a quadratic V"),
        (
            ["--init", "specs/candidates/quadrotor2d_dt005_M1.yaml", "--hidden", "16"],
            "controller.hidden must be [16]",
        ),
        (["--init", "nope.yaml"], "--init nope.yaml"),
        (["--lyapunov", "README.md"], "--lyapunov README.md: not a quadratic V state dict"),
        (["--lyapunov-scale", "0"], "--lyapunov-scale: expected a positive factor, got 0.0"),
        (["--lqr-spec", "README.md"], "--lqr-spec README.md: not a quadrotor LQR reference spec"),
        (
            [
                "--lqr-spec",
                "{tmp}/midpoint.yaml",
                "--init",
                "specs/candidates/quadrotor2d_dt005_M1.yaml",
            ],
            "system.params.dt differs from the plant of --lqr-spec",
        ),
        (["--init", "{tmp}/heavy.yaml"], "system.params.m differs from the plant of --lqr-spec"),
    ],
)
def test_bad_start_is_one_line_exit_2(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(REPO)
    tool = _tool()
    # {tmp}/heavy.yaml: the shipped M = 1 pair on a plant the trainer does not train
    text = DEFAULT_PLANT_M1.read_text()
    text = text.replace("{name: quadrotor2d}", "{name: quadrotor2d, params: {m: 1.0}}")
    (tmp_path / "heavy.yaml").write_text(text.replace("../../models/", f"{REPO / 'models'}/"))
    _midpoint_lqr_spec(tmp_path / "midpoint.yaml")
    args = [arg.format(tmp=tmp_path) for arg in args]
    with pytest.raises(SystemExit) as e:
        tool.main([*args, "--models", str(tmp_path / "m")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert not (tmp_path / "m").exists()


def test_pocket_boxes_are_the_pocket_and_its_mirror_inside_X():
    """``--pocket-boxes`` adds two boxes to the selection attack: theta, z_dot, theta_dot
    confined to POCKETS (theta and theta_dot negated in the mirror), the rest all of X."""
    tool, plain = _trainer()
    assert plain.selection_boxes() == [None]
    _, tr = _trainer("--pocket-boxes")
    boxes = tr.selection_boxes()
    assert boxes[0] is None and len(boxes) == 3
    (lo1, up1), (lo2, up2) = boxes[1], boxes[2]
    for lo, up in boxes[1:]:
        assert bool((lo >= tr.lo).all() and (up <= tr.up).all() and (lo < up).all())
    for j in range(6):
        if j not in tool.POCKETS:
            assert lo1[j] == tr.lo[j] and up2[j] == tr.up[j]
    assert (float(lo1[2]), float(up1[2])) == pytest.approx((0.5, 1.1))
    assert (float(lo2[2]), float(up2[2])) == pytest.approx((-1.1, -0.5))
    assert (float(lo2[4]), float(up2[4])) == pytest.approx((-2.0, -0.5))  # z_dot not mirrored
    assert (float(lo2[5]), float(up2[5])) == pytest.approx((2.5, 3.0))


def test_command_line_writes_flags_as_typed():
    """The spec's comment replays the run: a store_true flag is written bare, others with
    their value, defaults left out."""
    tool = _tool()
    a = tool.parser().parse_args(["--M", "2", "--pocket-boxes", "--clip", "theta_dot"])
    line = tool.command_line(a)
    assert "--M 2" in line and "--pocket-boxes" in line
    assert "--pocket-boxes True" not in line and "--clip" not in line  # theta_dot is the default
    assert tool.parser().parse_args(line.split()[2:]).pocket_boxes is True


def test_lqr_tool_writes_the_plant_into_its_specs(tmp_path):
    """tools/make_quadrotor2d_lqr.py --plant yang: the written spec verifies on Yang et al.'s
    benchmark plant (dt 0.01, midpoint positions), the default one on the default plant."""
    path = REPO / "tools" / "make_quadrotor2d_lqr.py"
    spec = importlib.util.spec_from_file_location("make_quadrotor2d_lqr", path)
    lqr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lqr)
    K, P = [[0.0] * 6, [0.0] * 6], torch.eye(6).tolist()
    for plant, dt, mode in (("default", 0.05, "explicit_euler"), ("yang", 0.01, "midpoint")):
        params, prefix = lqr.PLANTS[plant]
        (tmp_path / "s.yaml").write_text(lqr.spec_text(K, P, 1, "1.0", 60, params))
        p = problem_from_spec(load_spec(tmp_path / "s.yaml").model)
        assert p.system.params["dt"] == dt and p.system.params["position_integration"] == mode
        assert prefix.startswith("quadrotor2d_")


def test_rate_guard_at_margin_0_leaves_X_by_rounding_on_the_shipped_M1_pair(tmp_path):
    """The M = 1 row proves its guard at margin 0.01 (stop 25). At margin 0 the guard puts
    theta_dot+ on X's face exactly, and rounding takes it out: the float64 recheck must call
    that an exit (no tolerance on X), not a pass. The same search at the shipped margin finds
    no counterexample below the shipped rho."""
    f = REPO / "specs" / "quadrotor2d_M1.yaml"
    if not f.is_file():
        pytest.skip("spec not shipped")
    raw = yaml.safe_load(f.read_text())
    shipped = problem_from_spec(load_spec(f).model)
    raw["controller"]["guard"]["margin"] = 0.0
    p = problem_from_spec(validate_spec(raw, where=str(f), base_dir=f.parent).model)
    rho = shipped.rho
    ce = find_counterexamples(p.with_rho(rho), seed=0, n_starts=8192, steps=100)
    rc = recheck_by_simulation(p, ce.x, rho=rho)
    reasons = [r for r, ok in zip(rc.reasons, rc.confirmed.tolist(), strict=True) if ok]
    assert any("theta_dot" in r and "leaves the domain" in r for r in reasons)
    ce = find_counterexamples(shipped, seed=0, n_starts=8192, steps=100)
    assert not bool(recheck_by_simulation(shipped, ce.x).confirmed.any())


def _witness_report(path, x):
    path.write_text(json.dumps({"status": "falsified", "counterexample": {"x": x}}))
    return path


@pytest.mark.parametrize("plant", [{}, {"dt": 0.01, "position_integration": "midpoint"}])
def test_mirror_is_a_symmetry_of_the_plant(plant):
    """MIRROR (the witness boxes' mirror image) maps the step onto itself with u1 <-> u2."""
    tool = _tool()
    system = system_class("quadrotor2d")(plant)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(64, 6, generator=g, dtype=torch.float64)
    u = 3.0 * torch.rand(64, 2, generator=g, dtype=torch.float64)
    m = tool.MIRROR.double()
    assert torch.allclose(system(x * m, u.flip(1)), system(x, u) * m, atol=1e-12)
    assert not torch.allclose(system(x * m, u), system(x, u) * m, atol=1e-6)  # u must swap


def test_witness_boxes_hold_the_witness_and_its_mirror_inside_X(tmp_path):
    tool = _tool()
    a = tool.parser().parse_args(
        ["--witness", str(_witness_report(tmp_path / "r.json", [0.74, 0.1, 0.2, 1.0, 2.0, -2.99]))]
    )
    points = tool.load_witnesses(tool.parser(), a, {})
    trainer = tool.Trainer(a, witnesses=points)
    boxes = trainer.witness_boxes
    assert len(boxes) == 2
    for (lo, up), c in zip(boxes, (points[0], points[0] * tool.MIRROR.double()), strict=True):
        assert bool((lo <= c.float()).all() and (c.float() <= up).all())
        assert bool((lo >= trainer.lo).all() and (up <= trainer.up).all())  # clipped to X
    assert float(boxes[0][1][0]) == pytest.approx(0.75)  # x's face
    assert float(boxes[0][0][0]) == pytest.approx(0.74 - 0.05 * 0.75)
    # a share --witness-starts of the PGD's starts lies in the boxes (0 steps: the starts)
    x = trainer.pgd(4000, 0)
    inside = torch.zeros(len(x), dtype=torch.bool)
    for lo, up in boxes:
        inside |= ((x >= lo) & (x <= up)).all(1)
    assert int(inside[:1000].sum()) == 1000 and int(inside[1000:].sum()) < 30
    assert len(trainer.selection_boxes()) == 3  # X and the two witness boxes


def test_witness_outside_X_is_one_line_exit_2(tmp_path, capsys):
    tool = _tool()
    bad = _witness_report(tmp_path / "r.json", [0.9, 0, 0, 0, 0, 0])
    with pytest.raises(SystemExit) as e:
        tool.main(["--witness", str(bad), "--models", str(tmp_path / "m")])
    assert e.value.code == 2
    assert (
        "counterexample.x is not a state in X" in capsys.readouterr().err.strip().splitlines()[-1]
    )
    assert not (tmp_path / "m").exists()


def test_witness_run_writes_its_paths_into_train_json_and_the_command(tmp_path):
    tool = _tool()
    r = _witness_report(tmp_path / "r.json", [0.1, 0.1, 0.2, 1.0, 2.0, -2.99])
    out = ["--models", str(tmp_path / "m"), "--spec", str(tmp_path / "q.yaml")]
    assert tool.main(["--steps", "1", "--quiet", "--witness", str(r), *out]) == 0
    meta = json.loads((tmp_path / "m" / "train.json").read_text())
    assert meta["args"]["witness"] == [str(r)]
    assert f"--witness {r}" in (tmp_path / "q.yaml").read_text()
