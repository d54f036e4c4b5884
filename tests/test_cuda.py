"""``--device cuda`` end to end: bound engine, branch-and-bound, PGD, Monte Carlo, batch.

Every test needs a CUDA device and is skipped without one (``-m gpu`` selects them;
``tools/gpu_check.py`` runs them on a GPU machine). Each compares the GPU run with the CPU
run of the same problem: same verdicts, bounds equal to rounding, tensors on the GPU.
"""

from __future__ import annotations

import pytest
import torch
from batch_specs import verify_spec

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def _problem(tmp_path, rho=5.0, **kw):
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    spec = load_spec(verify_spec(tmp_path, f"s{rho:g}", rho, **kw)).model
    return spec, problem_from_spec(spec)


def test_compute_bounds_on_cuda_match_cpu(tmp_path):
    from lyapverify import compute_bounds

    _, problem = _problem(tmp_path)
    cond = problem.condition_module().eval()
    g = torch.Generator().manual_seed(0)
    c = -1 + 2 * torch.rand(64, 2, generator=g)
    lo, up = c - 0.05, c + 0.05
    for method in ("ibp", "crown", "alpha-crown"):
        lb_c, ub_c = compute_bounds(cond, lo, up, method=method, input_shapes=[(2,)])
        lb_g, ub_g = compute_bounds(
            cond.cuda(), lo.cuda(), up.cuda(), method=method, input_shapes=[(2,)]
        )
        assert lb_g.device.type == "cuda" and ub_g.device.type == "cuda"
        tol = 1e-3 if method == "alpha-crown" else 1e-4  # optimised slopes: not bit-equal
        torch.testing.assert_close(lb_g.cpu(), lb_c, rtol=tol, atol=tol)
        torch.testing.assert_close(ub_g.cpu(), ub_c, rtol=tol, atol=tol)
        # sound on the GPU too: sampled values lie inside
        x = lo + (up - lo) * torch.rand(64, 2, generator=g)
        with torch.no_grad():
            y = cond.cuda()(x.cuda())
        assert bool((y >= lb_g - 1e-5).all() and (y <= ub_g + 1e-5).all())
        cond = cond.cpu()


def test_find_counterexamples_on_cuda(tmp_path):
    from lyapverify import find_counterexamples
    from lyapverify.attack import recheck_by_simulation

    _, bad = _problem(tmp_path, rho=30.0)  # planted violation
    ce = find_counterexamples(bad.to("cuda"), n_starts=1024, steps=30, seed=0)
    assert ce.x.device.type == "cuda" and len(ce) > 0
    assert bool(recheck_by_simulation(bad, ce.x[:16]).confirmed.any())
    _, ok = _problem(tmp_path, rho=5.0)
    assert len(find_counterexamples(ok, n_starts=1024, steps=30, seed=0, device="cuda")) == 0


def test_bab_state_lives_on_cuda(tmp_path):
    from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph

    spec, problem = _problem(tmp_path)
    graph = ConditionGraph(
        problem, 5.0, device="cuda", domain=(spec.domain.lower, spec.domain.upper)
    )
    bab = BranchAndBound(graph, BaBConfig.from_spec(spec.verifier))
    devices = set()

    def look(state):
        for q in state.queues.values():
            for c in q.chunks:
                devices.add(c.lo.device.type)

    res, state = bab.run(5.0, progress=False, on_iteration=look)
    assert res.status == "verified"
    assert devices <= {"cuda"} and devices
    assert res.proven_volume == pytest.approx(res.region_volume, rel=1e-9)


@pytest.mark.parametrize("rho, status", [(5.0, "verified"), (30.0, "falsified")])
def test_verify_on_cuda_same_verdict_as_cpu(tmp_path, rho, status):
    from lyapverify.verifier import verify

    path = verify_spec(tmp_path, f"v{rho:g}", rho, pgd_starts=1)  # BaB must find the violation
    cpu = verify(path, device="cpu")
    gpu = verify(path, device="cuda")
    assert cpu.status == gpu.status == status
    if status == "verified":
        assert gpu.bab["proven_volume"] == pytest.approx(cpu.bab["proven_volume"], rel=1e-9)
        # Monte Carlo on the GPU (another random stream): the same volume within noise
        assert gpu.roa["volume"] == pytest.approx(cpu.roa["volume"], abs=6 * 4 / 20000**0.5)
    else:
        from lyapverify.attack import recheck_by_simulation

        _, problem = _problem(tmp_path, rho=rho)
        x = torch.tensor([gpu.counterexample["x"]], dtype=torch.float64)
        assert bool(recheck_by_simulation(problem, x, rho=rho).confirmed[0])


def test_batch_subdomains_on_cuda(tmp_path):
    from lyapverify.jobs import BatchOptions, run_batch

    ok, bad = verify_spec(tmp_path, "ok", 5.0), verify_spec(tmp_path, "bad", 30.0, pgd_starts=1)
    res = run_batch(
        [ok, bad],
        BatchOptions(
            workers=2,
            device="cuda",
            out=tmp_path / "o",
            split="always",
            slice_s=0.5,
            progress=False,
        ),
    )
    assert [r["status"] for r in res.rows] == ["verified", "falsified"]
