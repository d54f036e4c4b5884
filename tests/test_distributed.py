"""Distribution: the branch-and-bound sub-domains of one verify spec spread over workers give
the verdict of a single-process run (verified, and a planted violation falsified), also
when a worker is killed mid-run; a local Ray cluster runs a batch of three specs with the
results of running each alone, also with an actor killed."""

from __future__ import annotations

import json
import math

import pytest
import torch
from batch_specs import lqr_spec, verify_spec

from lyapverify.jobs import (
    BatchOptions,
    Event,
    Outcome,
    Pool,
    Task,
    bab_on_boxes,
    chunk_len,
    chunk_volume,
    run_batch,
    split_chunk,
)
from lyapverify.jobs import pool as pool_mod
from lyapverify.jobs.worker import guarded
from lyapverify.run import run_spec
from lyapverify.tasks import RunContext


def _alone(path):
    report, _ = run_spec(path, RunContext(spec_path=path, progress=False))
    return report


def _kill_first(kind: str, killed: list):
    def hook(pool, worker, task):
        if task.kind == kind and not killed:
            killed.append(worker)
            pool.kill(worker)

    return hook


# --------------------------------------------------------------------------------------
# the adapter over lyapverify.bab: boxes in, proven volume + open boxes out, nothing lost
# --------------------------------------------------------------------------------------
def test_bab_on_boxes_conserves_volume(tmp_path):
    from lyapverify.bab import BaBConfig, BaBState, BranchAndBound, ConditionGraph
    from lyapverify.jobs import state_frontier
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    spec = load_spec(verify_spec(tmp_path, "ok", 5.0)).model
    problem = problem_from_spec(spec)
    graph = ConditionGraph(problem, 5.0, domain=(spec.domain.lower, spec.domain.upper))
    cfg = BaBConfig.from_spec(spec.verifier)
    bab = BranchAndBound(graph, cfg)
    root = state_frontier(BaBState.initial(graph, cfg))
    assert len(root) == 1
    region = chunk_volume(root[0])
    pieces = split_chunk(root[0], 3)
    assert sum(chunk_len(p) for p in pieces) == chunk_len(root[0])
    assert math.isclose(sum(chunk_volume(p) for p in pieces), region, rel_tol=1e-12)
    # a tiny time slice: the search stops with open boxes; proven + open = given
    r = bab_on_boxes(bab, 5.0, [pieces[0]], seconds=1e-9)
    vin = chunk_volume(pieces[0])
    vopen = sum(chunk_volume(c) for c in r["frontier"])
    assert r["input_volume"] == pytest.approx(vin, rel=1e-12)
    assert r["proven_volume"] + vopen == pytest.approx(vin, rel=1e-9)
    # continuing from the returned boxes finishes the proof of that piece
    total = r["proven_volume"]
    todo = r["frontier"]
    while todo:
        r = bab_on_boxes(bab, 5.0, todo, seconds=30.0)
        assert r["counterexample"] is None
        total += r["proven_volume"]
        todo = r["frontier"]
    assert total == pytest.approx(vin, rel=1e-9)


# --------------------------------------------------------------------------------------
# sub-domain distribution on local workers
# --------------------------------------------------------------------------------------
def test_subdomains_same_verdict_as_single_process_with_a_killed_worker(tmp_path):
    ok = verify_spec(tmp_path, "ok", 5.0)
    planted = verify_spec(tmp_path, "planted", 30.0, pgd_starts=1)  # only BaB can find it
    alone = {p.stem: _alone(p) for p in (ok, planted)}
    assert alone["ok"]["status"] == "verified"
    assert alone["planted"]["status"] == "falsified"
    killed: list = []
    out = tmp_path / "out"
    opts = BatchOptions(
        workers=2,
        out=out,
        split="always",
        slice_s=0.2,
        progress=False,
        on_dispatch=_kill_first("verify-boxes", killed),
    )
    res = run_batch([ok, planted], opts)
    assert killed
    assert res.summary["scheduler"]["retries"] >= 1
    assert res.exit_code == 1  # worst of verified and falsified
    rep = {p.stem: json.loads((out / f"{p.stem}.json").read_text()) for p in (ok, planted)}
    for name in ("ok", "planted"):
        assert rep[name]["batch"]["mode"] == "subdomains"
        assert rep[name]["status"] == alone[name]["status"]
    a, b = rep["ok"], alone["ok"]
    assert a["bab"]["distributed"]["tasks"] >= 2  # the search really was cut into tasks
    assert a["bab"]["open_boxes"] == 0 and a["bab"]["distributed"]["lost_tasks"] == 0
    assert a["bab"]["proven_volume"] == pytest.approx(a["bab"]["region_volume"], rel=1e-9)
    assert a["bab"]["region_volume"] == pytest.approx(b["bab"]["region_volume"], rel=1e-12)
    assert a["rho"] == b["rho"] and a["roa"]["volume"] == b["roa"]["volume"]
    assert a["counterexample"] is None
    assert a["sampled_check"]["violations"] == 0
    assert set(b) <= set(a)  # every key of the single-process report
    # the planted violation: a float64-confirmed point, found by branch-and-bound
    ce = rep["planted"]["counterexample"]
    assert ce is not None and ce["found_by"] != "PGD before the search"
    from lyapverify.attack import recheck_by_simulation
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    prob = problem_from_spec(load_spec(planted).model)
    rc = recheck_by_simulation(prob, torch.tensor([ce["x"]], dtype=torch.float64), rho=30.0)
    assert bool(rc.confirmed[0])


class InProcessPool(Pool):
    """Runs each task in this process at poll time (the driver logic without processes)."""

    backend = "in-process"

    def __init__(self, size: int = 2):
        self.size = size
        self.running: dict[int, Task] = {}
        self.cache: dict = {}

    def idle(self):
        return [w for w in range(self.size) if w not in self.running]

    def busy(self):
        return dict(self.running)

    def submit(self, worker, task):
        self.running[worker] = task

    def poll(self, timeout):
        evs = []
        for w, t in list(self.running.items()):
            del self.running[w]
            status, value, msg, tb = guarded(t, self.cache)
            evs.append(Event("done", w, t, Outcome(status, value, msg, tb)))
        return evs

    def close(self):
        pass


def test_subdomain_timeout_is_unknown_with_undecided_volume(tmp_path, monkeypatch):
    """Out of time: unknown, and what is proven + undecided covers the region."""
    monkeypatch.setattr(pool_mod, "make_pool", lambda *a, **k: InProcessPool())
    spec = verify_spec(tmp_path, "short", 5.0, timeout=0.05)
    res = run_batch(
        [spec], BatchOptions(workers=1, out=tmp_path / "o", split="always", progress=False)
    )
    rep = res.reports[str(spec)]
    assert rep["status"] == "unknown" and res.exit_code == 3
    b = rep["bab"]
    assert b["undecided_volume"] > 0
    assert b["proven_volume"] + b["undecided_volume"] == pytest.approx(b["region_volume"], rel=1e-9)
    assert rep["roa"] is None


# --------------------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_batch_of_three_equals_alone_with_a_killed_actor(ray_cluster, tmp_path):
    specs = [lqr_spec(tmp_path, 2.0), lqr_spec(tmp_path, 3.0), verify_spec(tmp_path, "ok", 5.0)]
    alone = {str(p): _alone(p) for p in specs}
    killed: list = []
    out = tmp_path / "out"
    opts = BatchOptions(
        workers=2, ray="local", out=out, progress=False, on_dispatch=_kill_first("spec", killed)
    )
    res = run_batch(specs, opts)
    assert killed and res.summary["backend"] == "ray"
    assert res.summary["scheduler"]["retries"] >= 1
    assert res.exit_code == 0
    for p in specs:
        rep = json.loads((out / f"{p.stem}.json").read_text())
        a = alone[str(p)]
        assert rep["status"] == a["status"]
        assert rep["spec"] == a["spec"]
        if rep["task"] == "lqr":
            assert rep["gamma_star"] == a["gamma_star"]
            assert rep["multi_step"] == a["multi_step"]
        else:
            assert rep["rho"] == a["rho"] and rep["roa"]["volume"] == a["roa"]["volume"]
            assert rep["bab"]["proven_volume"] == a["bab"]["proven_volume"]


@pytest.mark.slow
def test_ray_subdomains_planted_violation(ray_cluster, tmp_path):
    planted = verify_spec(tmp_path, "planted", 30.0, pgd_starts=1)
    ok = verify_spec(tmp_path, "ok", 5.0)
    killed: list = []
    res = run_batch(
        [ok, planted],
        BatchOptions(
            workers=2,
            ray="local",
            out=tmp_path / "o",
            split="always",
            slice_s=0.2,
            progress=False,
            on_dispatch=_kill_first("verify-boxes", killed),
        ),
    )
    assert killed
    assert [r["status"] for r in res.rows] == ["verified", "falsified"]
    assert res.exit_code == 1


def _assert_resumed_to_the_end(kinds: list, rep: dict, ckpt) -> None:
    """The rerun went on from the checkpoint (no new prepare), proved the whole region and
    removed the checkpoint."""
    assert "verify-prepare" not in kinds and "verify-boxes" in kinds  # resumed, not restarted
    assert rep["status"] == "verified"
    assert rep["bab"]["proven_volume"] == pytest.approx(rep["bab"]["region_volume"], rel=1e-9)
    assert not ckpt.exists()


def test_subdomain_job_resumes_after_an_interrupt(tmp_path, monkeypatch):
    """Ctrl-C mid-search checkpoints the open boxes; the rerun finishes the same proof."""
    monkeypatch.setattr(pool_mod, "make_pool", lambda *a, **k: InProcessPool(1))
    # CROWN alone: with the exact-V bounds the proof fits in one slice (nothing to interrupt)
    spec = verify_spec(tmp_path, "ok", 5.0, extra_verifier=", quadratic: off")
    out = tmp_path / "o"
    seen: list = []

    def interrupt(pool, worker, task):
        seen.append(task.kind)
        if seen.count("verify-boxes") == 2:
            raise KeyboardInterrupt

    # slices of 2 ms: a slice runs at least one BaB iteration, so the proof takes several
    # slices however fast the machine is (at 50 ms an idle machine finished it in one)
    opts = BatchOptions(workers=1, out=out, split="always", slice_s=0.002, progress=False)
    opts.on_dispatch = interrupt
    with pytest.raises(KeyboardInterrupt):
        run_batch([spec], opts)
    ckpt = out / "ok.subdomains.pt"
    assert ckpt.is_file() and not (out / "ok.json").exists()
    saved = torch.load(ckpt, weights_only=False)
    assert saved["proven_volume"] > 0 and saved["frontier"]
    again: list = []
    opts.on_dispatch = lambda pool, worker, task: again.append(task.kind)
    res = run_batch([spec], opts)
    _assert_resumed_to_the_end(again, res.reports[str(spec)], ckpt)


def test_timed_out_subdomain_job_goes_on_with_a_larger_timeout(tmp_path, monkeypatch):
    """Out of time: unknown, the open boxes stay checkpointed; a rerun with a larger
    ``--timeout`` resumes them (no new prepare) and finishes the same proof."""
    monkeypatch.setattr(pool_mod, "make_pool", lambda *a, **k: InProcessPool(1))
    spec = verify_spec(tmp_path, "ok", 5.0, extra_verifier=", quadratic: off")
    out = tmp_path / "o"
    first: list = []
    opts = BatchOptions(workers=1, out=out, split="always", slice_s=0.002, progress=False)
    opts.timeout = 0.02
    opts.on_dispatch = lambda pool, worker, task: first.append(task.kind)
    res = run_batch([spec], opts)
    assert res.reports[str(spec)]["status"] == "unknown"
    ckpt = out / "ok.subdomains.pt"
    assert ckpt.is_file()
    saved = torch.load(ckpt, weights_only=False)
    assert saved["frontier"] and saved["elapsed_s"] > 0
    # the same time limit again: the finished (unknown) report is kept, nothing runs
    again: list = []
    opts.on_dispatch = lambda pool, worker, task: again.append(task.kind)
    assert run_batch([spec], opts).reports[str(spec)]["status"] == "unknown" and not again
    opts.timeout = 120.0
    res = run_batch([spec], opts)
    _assert_resumed_to_the_end(again, res.reports[str(spec)], ckpt)
