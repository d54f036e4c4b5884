"""The verify task end to end: CLI and library, rho search, planted violations, timeout,
checkpoint / --resume, bad input (exit 2, one line)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from lyapverify import nets
from lyapverify.bab import BranchAndBound
from lyapverify.cli import main
from lyapverify.export import to_onnx
from lyapverify.verifier import VerifyResult, format_result, verify

sys.path.insert(0, str(Path(__file__).parent))
from test_bab import WeakenedController, lqr_pendulum, simulate_violation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FAST = "pgd_starts: 512, pgd_steps: 20, presplit: 64, min_frontier: 256, sample_check: 2000"


def write_spec(
    path: Path,
    *,
    rho="auto",
    M=1,
    controller=None,
    extra_verifier="",
    dom=1.0,
    sigma=None,
    lyapunov=None,
    domain=None,
) -> Path:
    s, K, P = lqr_pendulum()
    sigma = sigma or {1: [1.0], 2: [0.4, 1.6], 3: [0.3, 1.5, 1.2]}[M]
    ctrl = controller or f"{{K: {K.tolist()}, clamp: clip}}"
    lyap = lyapunov or f"{{type: quadratic, P: {P.tolist()}}}"
    domain = domain or f"{{lower: [{-dom}, {-dom}], upper: [{dom}, {dom}]}}"
    ver = FAST + (", " + extra_verifier if extra_verifier else "")
    path.write_text(
        "task: verify\n"
        "system: {name: pendulum}\n"
        f"domain: {domain}\n"
        f"controller: {ctrl}\n"
        f"lyapunov: {lyap}\n"
        f"condition: {{M: {M}, sigma: {sigma}, alpha: 0.001, origin_box: 0.01, tolerance: 0.0}}\n"
        f"rho: {rho}\n"
        f"verifier: {{{ver}}}\n"
        "roa: {samples: 20000, trials: 2, plot: true, trajectories: 3}\n"
    )
    return path


def run_main(*args) -> tuple[int, str]:
    return main(["run", *map(str, args), "--no-progress"]), ""


def problem_of(spec: Path):
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    return problem_from_spec(load_spec(spec).model)


# --------------------------------------------------------------------------------------
# verified
# --------------------------------------------------------------------------------------
def test_lqr_verifies_with_the_report_keys_of_the_design(tmp_path, capsys):
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0)
    out = tmp_path / "out.json"
    rc = main(["run", str(spec), "--json", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    r = json.loads(out.read_text())
    for k in (
        "task",
        "status",
        "timing",
        "lyapverify_version",
        "spec",
        "rho",
        "condition",
        "roa",
        "bab",
        "counterexample",
    ):
        assert k in r, k
    assert r["task"] == "verify" and r["status"] == "verified" and r["counterexample"] is None
    assert r["rho"] == 12.0
    assert {"M", "sigma", "alpha", "origin_box", "tolerance"} <= set(r["condition"])
    assert {"volume", "std", "fraction", "domain_volume", "samples"} <= set(r["roa"])
    assert {"domains", "iterations", "undecided_volume"} <= set(r["bab"])
    assert r["bab"]["undecided_volume"] == 0.0 and r["bab"]["domains"] > 0
    assert "total_s" in r["timing"] and r["timing"]["verify_s"] > 0
    assert 0 < r["roa"]["fraction"] < 1 and math.isclose(r["roa"]["domain_volume"], 4.0)
    assert "0.01 is excluded" in r["proven"] and "float32" in r["proven"]
    assert Path(r["artifacts"]["certified_set_png"]).is_file()
    assert Path(r["artifacts"]["condition_onnx"]).is_file()
    assert r["sampled_check"]["violations"] == 0
    assert "verified" in printed and "ROA volume" in printed


def test_library_result_fields_are_the_report(tmp_path):
    res = verify(write_spec(tmp_path / "lqr.yaml", rho=12.0))
    assert isinstance(res, VerifyResult) and res.status == "verified"
    rep = res.report()
    assert set(rep) == {f.name for f in res.__dataclass_fields__.values()}
    assert rep["status"] == res.status and rep["rho"] == res.rho


def test_rho_auto_brackets_and_just_above_is_falsified(tmp_path):
    spec = write_spec(tmp_path / "lqr.yaml", rho="auto")
    res = verify(spec)
    assert res.status == "verified"
    lo, hi = res.rho_search["bracket"]
    assert res.rho == lo and lo < hi <= lo * 1.02
    assert res.rho_search["falsified"] == hi
    # the proven level verifies on its own; a level just above the falsified one does not
    again = verify(spec, rho=lo)
    assert again.status == "verified"
    bad = verify(spec, rho=hi * 1.01)
    assert bad.status == "falsified"
    x = bad.counterexample["x"]
    assert simulate_violation(problem_of(spec), x, hi * 1.01) > 0


def test_weakened_controller_is_falsified_from_the_cli(tmp_path):
    s, K, P = lqr_pendulum()
    onnx_path = tmp_path / "weak.onnx"
    to_onnx(WeakenedController(K), torch.zeros(4, 2), onnx_path)
    spec = write_spec(tmp_path / "weak.yaml", rho=12.0, controller=f"{{onnx: {onnx_path}}}")
    out = tmp_path / "weak.json"
    rc = main(["run", str(spec), "--json", str(out), "--no-progress"])
    assert rc == 1
    r = json.loads(out.read_text())
    assert r["status"] == "falsified"
    ce = r["counterexample"]
    assert ce["reason"] and len(ce["x"]) == 2
    assert simulate_violation(problem_of(spec), ce["x"], 12.0) > 0


def test_timeout_is_unknown_with_undecided_volume(tmp_path):
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0)
    out = tmp_path / "t.json"
    rc = main(["run", str(spec), "--json", str(out), "--no-progress", "--timeout", "0.001"])
    assert rc == 3
    r = json.loads(out.read_text())
    assert r["status"] == "unknown" and r["roa"] is None
    assert r["bab"]["undecided_volume"] > 0
    assert math.isclose(
        r["bab"]["undecided_volume"] + r["bab"]["proven_volume"], r["bab"]["region_volume"]
    )


FLAGSHIP = REPO / "specs" / "pendulum_M3.yaml"


def test_timeout_bounds_the_rho_search_of_the_flagship():
    """rho: auto on the flagship with timeout 0.5 s: the PGD level search before the
    bisection stops at the deadline too (it ran 30 s of PGD, ignoring it), so the job ends
    in seconds with unknown and an undecided, not a proven, lower end."""
    t0 = time.perf_counter()
    res = verify(FLAGSHIP, rho="auto", timeout=0.5)
    wall = time.perf_counter() - t0
    assert res.status == "unknown" and res.rho is None
    assert wall < 15.0, f"--timeout 0.5 ran {wall:.1f} s"
    assert res.timing["pgd_s"] < 5.0
    assert res.rho_search["pgd_levels"]["timed_out"] is True
    assert res.rho_search["proven"] is None
    assert "lower end not proven" in format_result(res)


def test_timeout_bounds_the_cli_job(tmp_path):
    spec = tmp_path / "auto.yaml"
    spec.write_text(
        FLAGSHIP.read_text()
        .replace("../models", str(REPO / "models"))
        .replace("rho: 1.01248", "rho: auto")
    )
    t0 = time.perf_counter()
    rc = main(["run", str(spec), "--timeout", "0.5", "--no-progress", "--out", str(tmp_path)])
    assert rc == 3
    assert time.perf_counter() - t0 < 15.0


def test_pgd_stops_at_its_deadline():
    from lyapverify.attack import falsified_level, find_counterexamples
    from tests.test_bab import make_problem

    p = make_problem(M=1)
    t0 = time.perf_counter()
    ce = find_counterexamples(p, n_starts=4096, steps=10**6, deadline=t0 + 0.3)
    assert time.perf_counter() - t0 < 5.0 and ce.extra["stopped"] == "deadline"
    free = find_counterexamples(p, n_starts=64, steps=5, seed=0)
    assert "stopped" not in free.extra
    t0 = time.perf_counter()
    ls = falsified_level(p, n_starts=4096, steps=10**6, deadline=t0 + 0.3)
    assert time.perf_counter() - t0 < 5.0 and ls.timed_out
    assert ls.clean is None  # a probe cut short is never called clean


# --------------------------------------------------------------------------------------
# the terminal table
# --------------------------------------------------------------------------------------
def _result(**kw) -> VerifyResult:
    base = dict(
        status="verified",
        rho=17.81139538944,
        condition={"M": 1, "sigma": [1.0], "alpha": 0.001, "origin_box": 0.01, "tolerance": 0.0},
        roa={
            "volume": 3.059,
            "std": 0.00792,
            "fraction": 0.76475,
            "domain_volume": 4.0,
            "samples": 20000,
            "trials": 2,
        },
        bab={
            "domains": 954,
            "iterations": 10,
            "method": "crown",
            "proven_volume": 3.9996,
            "region_volume": 3.9996,
            "undecided_volume": 0.0,
        },
        timing={"verify_s": 1.0, "roa_s": 0.1},
        counterexample=None,
        problem={"system": {"state_names": ["theta", "theta_dot"]}},
    )
    base.update(kw)
    return VerifyResult(**base)


def _row(table: str, label: str) -> str:
    rows = [ln for ln in table.splitlines() if ln.startswith(label + "  ")]
    assert len(rows) == 1, table
    return rows[0][len(label) :].strip()


def test_table_says_what_each_volume_is_with_units_and_rho_in_full():
    bracket = {"proven": 17.81139538944, "falsified": 17.951642590969946, "not_proven": None}
    res = _result(rho_search={**bracket, "bracket": [17.81139538944, 17.951642590969946]})
    t = format_result(res)
    assert _row(t, "rho") == "17.81139538944"  # repr, not 4 significant digits
    assert float(_row(t, "rho")) == res.rho
    assert _row(t, "proven volume of X minus the origin box").startswith("3.9996 of 3.9996")
    roa = _row(t, "ROA volume of {V <= rho} ∩ X")
    assert "3.059 +- 0.00792 of |X| = 4" in roa and "Monte Carlo" in roa and "2 trials" in roa
    assert _row(t, "volume units") == "[theta]·[theta_dot]"
    b = _row(t, "rho bracket")
    assert b.startswith("[17.81139538944, 17.951642590969946]")
    assert "lower end proven" in b and "upper end falsified" in b


def test_table_bracket_of_an_undecided_search():
    rs = {"proven": None, "falsified": None, "not_proven": 1.19, "bracket": [7.9e-07, 1.19]}
    res = _result(status="unknown", rho=None, roa=None, rho_search=rs)
    t = format_result(res)
    assert _row(t, "rho") == "-"
    b = _row(t, "rho bracket")
    assert "lower end not proven" in b and "upper end undecided" in b
    assert "lower end proven" not in b and "falsified (" not in b
    assert "ROA volume" not in t


# --------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------
def _interrupt_after(monkeypatch, n_iter: int):
    """Make BranchAndBound.run raise KeyboardInterrupt after ``n_iter`` iterations."""
    orig = BranchAndBound.run

    def run(self, rho, state=None, **kw):
        count = [0]

        def hook(st):
            count[0] += 1
            if count[0] >= n_iter:
                raise KeyboardInterrupt

        kw["on_iteration"] = hook
        return orig(self, rho, state, **kw)

    monkeypatch.setattr(BranchAndBound, "run", run)


def _ckpt(out: Path) -> Path:
    found = sorted(out.parent.glob(out.name + ".*.ckpt"))
    assert len(found) == 1, found
    return found[0]


# CROWN alone (quadratic: off): with the exact-V bounds the search ends before the interrupt
RESUME_VERIFIER = "batch_size: 48, checkpoint_interval: 0, attack_interval: 0, quadratic: off"


def test_resume_after_interrupt_loses_no_proven_box(tmp_path, monkeypatch):
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0, extra_verifier=RESUME_VERIFIER)
    ref = verify(spec)
    assert ref.status == "verified"
    out = tmp_path / "r.json"
    with monkeypatch.context() as m:
        _interrupt_after(m, 6)
        assert main(["run", str(spec), "--json", str(out), "--no-progress"]) == 130
    ck = torch.load(_ckpt(out), weights_only=True)
    from lyapverify.bab import BaBState

    st = BaBState.from_state_dict(ck["bab_state"], "cpu")
    proven0 = st.proven_volume()
    assert 0 < proven0 < st.region_volume
    assert math.isclose(proven0 + st.undecided_volume(), st.region_volume, rel_tol=1e-9)
    assert main(["run", str(spec), "--json", str(out), "--no-progress", "--resume"]) == 0
    r = json.loads(out.read_text())
    assert r["resumed"]["proven_volume"] == pytest.approx(proven0, rel=1e-12)
    assert r["status"] == ref.status and r["rho"] == ref.rho
    assert math.isclose(r["bab"]["proven_volume"], r["bab"]["region_volume"], rel_tol=1e-9)
    assert not list(tmp_path.glob("r.json.*.ckpt"))  # a finished run removes its checkpoint


def test_resume_refuses_another_spec_or_graph(tmp_path, monkeypatch, capsys):
    s, K, P = lqr_pendulum()
    ctrl = nets.LinearController(K, s.u_eq, s.x_eq, s.u_lower, s.u_upper, "clip")
    onnx_path = tmp_path / "ctrl.onnx"
    to_onnx(ctrl, torch.zeros(4, 2), onnx_path)
    spec = write_spec(
        tmp_path / "a.yaml",
        rho=12.0,
        controller=f"{{onnx: {onnx_path}}}",
        extra_verifier=RESUME_VERIFIER,
    )
    out = tmp_path / "a.json"
    with monkeypatch.context() as m:
        _interrupt_after(m, 3)
        assert main(["run", str(spec), "--json", str(out), "--no-progress"]) == 130
    capsys.readouterr()
    # same spec, other models behind the same file name: the graph hash differs
    ctrl2 = nets.LinearController(0.9 * K, s.u_eq, s.x_eq, s.u_lower, s.u_upper, "clip")
    to_onnx(ctrl2, torch.zeros(4, 2), onnx_path)
    assert main(["run", str(spec), "--json", str(out), "--no-progress", "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "different exported graph" in err
    # another spec written to the same JSON path (another rho alone is the same spec)
    write_spec(
        tmp_path / "a.yaml",
        rho=12.0,
        M=2,
        controller=f"{{onnx: {onnx_path}}}",
        extra_verifier=RESUME_VERIFIER,
    )
    assert main(["run", str(spec), "--json", str(out), "--no-progress", "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "different spec" in err


def test_resume_at_another_rho_keeps_the_tree(tmp_path, monkeypatch):
    """Interrupted at rho = 12, resumed at rho = 6: nothing proven is lost and the run is
    verified at 6; resumed above the falsified level it is falsified, not verified."""
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0, extra_verifier=RESUME_VERIFIER)
    hi = verify(write_spec(tmp_path / "auto.yaml", rho="auto")).rho_search["falsified"]
    out = tmp_path / "r.json"
    for rho, want in ((6.0, 0), (1.05 * hi, 1)):
        with monkeypatch.context() as m:
            _interrupt_after(m, 6)
            write_spec(tmp_path / "lqr.yaml", rho=12.0, extra_verifier=RESUME_VERIFIER)
            assert main(["run", str(spec), "--json", str(out), "--no-progress"]) == 130
        ck = torch.load(_ckpt(out), weights_only=True)
        from lyapverify.bab import BaBState

        proven0 = BaBState.from_state_dict(ck["bab_state"], "cpu").proven_volume()
        write_spec(tmp_path / "lqr.yaml", rho=rho, extra_verifier=RESUME_VERIFIER)
        assert main(["run", str(spec), "--json", str(out), "--no-progress", "--resume"]) == want
        r = json.loads(out.read_text())
        assert r["rho"] == pytest.approx(rho)
        if want == 0:
            assert r["status"] == "verified"
            assert r["resumed"]["proven_volume"] == pytest.approx(proven0, rel=1e-12)
            assert any("exported at" in n for n in r["notes"])
        else:
            assert r["status"] == "falsified"
            x = r["counterexample"]["x"]
            assert simulate_violation(problem_of(spec), x, rho) > 0


def test_resume_with_the_alpha_pass_keeps_the_tree(tmp_path, monkeypatch):
    """alpha_gap chooses bounds, not what a proven box means: a tree grown without it is
    resumed with it (same checkpoint, nothing proven lost), and the run is verified."""
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0, extra_verifier=RESUME_VERIFIER)
    out = tmp_path / "r.json"
    with monkeypatch.context() as m:
        _interrupt_after(m, 6)
        assert main(["run", str(spec), "--json", str(out), "--no-progress"]) == 130
    from lyapverify.bab import BaBState

    ck = torch.load(_ckpt(out), weights_only=True)
    proven0 = BaBState.from_state_dict(ck["bab_state"], "cpu").proven_volume()
    write_spec(tmp_path / "lqr.yaml", rho=12.0, extra_verifier=RESUME_VERIFIER + ", alpha_gap: 0.5")
    # a different spec hash would be refused in one line (exit 2)
    assert main(["run", str(spec), "--json", str(out), "--no-progress", "--resume"]) == 0
    r = json.loads(out.read_text())
    assert r["status"] == "verified"
    assert r["resumed"]["proven_volume"] == pytest.approx(proven0, rel=1e-12)


@pytest.mark.slow
def test_resume_after_sigkill_of_the_process(tmp_path):
    """A real kill -9 mid-run: the resumed run starts from the checkpoint and ends as an
    uninterrupted run does."""
    spec = write_spec(
        tmp_path / "lqr.yaml",
        rho=12.0,
        M=2,
        extra_verifier="batch_size: 16, checkpoint_interval: 0, attack_interval: 0",
    )
    ref = verify(spec)
    out = tmp_path / "k.json"
    cmd = [
        sys.executable,
        "-m",
        "lyapverify",
        "run",
        str(spec),
        "--json",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    t0 = time.time()
    seen = None
    while time.time() - t0 < 120 and proc.poll() is None:
        ck = list(tmp_path.glob("k.json.*.ckpt"))
        if ck:
            try:
                seen = torch.load(ck[0], weights_only=True)
            except Exception:  # noqa: BLE001 - being replaced this instant
                seen = None
            if seen is not None and seen["bab_state"]["stats"]["iterations"] >= 3:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    from lyapverify.bab import BaBState

    ck = torch.load(_ckpt(out), weights_only=True)  # the last complete checkpoint
    st = BaBState.from_state_dict(ck["bab_state"], "cpu")
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["resumed"]["proven_volume"] >= st.proven_volume() - 1e-12
    assert rep["status"] == ref.status == "verified" and rep["rho"] == ref.rho


# --------------------------------------------------------------------------------------
# bad input: exit 2, one line
# --------------------------------------------------------------------------------------
def _onnx_controller(path: Path, *, n_in=2, n_out=1, weight=None, op=None) -> Path:
    W = np.full((n_in, n_out), -0.5, dtype=np.float32) if weight is None else weight
    nodes = [helper.make_node("MatMul", ["x", "W"], ["u" if op is None else "z"])]
    if op is not None:
        nodes.append(helper.make_node(op, ["z"], ["u"], name="bad_node"))
    g = helper.make_graph(
        nodes,
        "ctrl",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", n_in])],
        [helper.make_tensor_value_info("u", TensorProto.FLOAT, ["B", n_out])],
        [numpy_helper.from_array(W, "W")],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


def _bad(tmp_path, capsys, **kw) -> str:
    spec = write_spec(tmp_path / "bad.yaml", **kw)
    rc = main(["run", str(spec), "--no-progress", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_bad_onnx_shapes(tmp_path, capsys):
    p = _onnx_controller(tmp_path / "c3.onnx", n_in=3)
    err = _bad(tmp_path, capsys, rho=1.0, controller=f"{{onnx: {p}}}")
    assert "c3.onnx" in err and "3" in err
    p = _onnx_controller(tmp_path / "c_out2.onnx", n_out=2)
    err = _bad(tmp_path, capsys, rho=1.0, controller=f"{{onnx: {p}}}")
    assert "c_out2.onnx" in err and "output" in err


def test_bad_domain_sigma_rho(tmp_path, capsys):
    err = _bad(tmp_path, capsys, rho=1.0, domain="{lower: [1, -1], upper: [1, 1]}")
    assert "domain" in err and "lower" in err
    err = _bad(tmp_path, capsys, rho=1.0, M=2, sigma=[1.0, 1.0, 1.0])
    assert "sigma" in err and "M=2" in err
    err = _bad(tmp_path, capsys, rho=1.0, M=2, sigma=[0.5, 1.0])
    assert "sigma" in err and "sum" in err
    for rho in ("0", "-3"):
        err = _bad(tmp_path, capsys, rho=rho)
        assert "rho" in err


def test_bad_weights_and_operator(tmp_path, capsys):
    p = _onnx_controller(tmp_path / "nan.onnx", weight=np.array([[np.nan], [1.0]], np.float32))
    err = _bad(tmp_path, capsys, rho=1.0, controller=f"{{onnx: {p}}}")
    assert "nan.onnx" in err and ("NaN" in err or "inf" in err)
    p = _onnx_controller(tmp_path / "erf.onnx", op="Erf")
    err = _bad(tmp_path, capsys, rho=1.0, controller=f"{{onnx: {p}}}")
    assert "Erf" in err and "bad_node" in err


def test_bad_timeout_and_device(tmp_path, capsys):
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0)
    assert main(["run", str(spec), "--timeout", "-1", "--no-progress"]) == 2
    assert "timeout" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["run", str(spec), "--device", "cuda", "--no-progress"]) == 2
        assert "cuda" in capsys.readouterr().err


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_device_verifies(tmp_path):
    spec = write_spec(tmp_path / "lqr.yaml", rho=12.0)
    res = verify(spec, device="cuda")
    assert res.status == "verified"
    cpu = verify(spec)
    assert cpu.status == "verified"
    assert res.roa["fraction"] == pytest.approx(cpu.roa["fraction"], abs=0.02)


def test_rho_search_goes_below_a_level_the_frontier_cap_leaves_undecided():
    """rho: auto with a tiny max_frontier: the first probe (just under the PGD-falsified level)
    is undecided by the cap, not by time; the search goes on below it and proves a level."""
    from tests.test_bab import make_problem

    p = make_problem(M=1)
    kw = dict(
        rho="auto",
        timeout=120,
        pgd_starts=4096,  # a falsified level close enough that the first probe is not false
        pgd_steps=50,
        presplit=64,
        min_frontier=256,
        sample_check=2000,
        roa_samples=10000,
        roa_trials=1,
        quadratic="bounds",  # with the conditional rows the capped first probe is proven
    )
    free = verify(p, max_frontier=100000, **kw)
    capped = verify(p, max_frontier=200, **kw)
    assert free.status == capped.status == "verified"
    first = capped.rho_search["probes"][0]
    assert first["status"] == "unknown" and "open boxes" in first["reason"]
    assert capped.rho <= free.rho and capped.rho >= 0.97 * free.rho
