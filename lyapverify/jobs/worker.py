"""What a task *does*, in the worker (:func:`execute`): ``kind`` ``"spec"`` runs a whole
job spec (:func:`lyapverify.run.run_spec`); the ``"verify-*"`` kinds are the phases of one
verify spec whose branch-and-bound sub-domains are spread over the workers
(:mod:`lyapverify.jobs.subdomains`). :func:`guarded` is what the worker loops of
:mod:`lyapverify.jobs.pool` call: it turns every exception into a message.
"""

from __future__ import annotations

import time
import traceback
from typing import Any

from lyapverify.errors import UserError
from lyapverify.jobs.subdomains import state_from_chunks, state_frontier
from lyapverify.jobs.task import Task


def guarded(task: Task, cache: dict) -> tuple:
    """Run :func:`execute` and turn every exception into a message (workers never raise)."""
    try:
        return ("ok", execute(task, cache), "", "")
    except UserError as err:
        return ("user_error", None, str(err), "")
    except BaseException as err:  # a bug: report it with its traceback, keep the worker
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        msg = f"{type(err).__name__}: {first}" if first else type(err).__name__
        return ("error", None, msg, traceback.format_exc())


def execute(task: Task, cache: dict) -> Any:
    """Do one task in a worker (``cache`` persists across the worker's tasks)."""
    if task.kind == "spec":
        return _execute_spec(task.payload)
    return execute_verify_task(task.kind, task.payload, cache)


def _execute_spec(p: dict[str, Any]) -> dict[str, Any]:
    from pathlib import Path

    from lyapverify.run import run_spec
    from lyapverify.tasks import RunContext

    ctx = RunContext(
        spec_path=Path(p["spec"]),
        device=p.get("device", "cpu"),
        seed=p.get("seed"),
        timeout=p.get("timeout"),
        json_out=None,
        out_dir=Path(p["artifacts"]) if p.get("artifacts") else None,
        resume=False,
        progress=False,
    )
    ctx.resume = _has_verify_checkpoint(ctx)
    report, _ = run_spec(ctx.spec_path, ctx)
    return report


def _has_verify_checkpoint(ctx: Any) -> bool:
    """A verify spec resumes from the checkpoint its earlier run (an interrupted batch, or
    a worker that died) left for this very spec; any other task starts afresh."""
    if ctx.out_dir is None:
        return False
    from lyapverify.spec import load_spec

    loaded = load_spec(ctx.spec_path)
    if loaded.task != "verify":
        return False
    from lyapverify.verifier import checkpoint_path, spec_hash

    return checkpoint_path(ctx, spec_hash(loaded.model)).is_file()


def bab_on_boxes(bab: Any, rho: float, chunks: list[dict[str, Any]], seconds: float) -> dict:
    """Run ``bab`` (a :class:`lyapverify.bab.BranchAndBound`) on these boxes only, for at
    most ``seconds``; the adapter the sub-domain distribution needs.

    Returns ``{status, proven_volume, leaves, input_volume, frontier, counterexample,
    stats, reason}``: ``status`` verified (every box proven), falsified (a float64-confirmed
    counterexample in one of them) or unknown (time is up: ``frontier`` holds the open boxes).
    The proven leaves stay here; only their volume and count go back.
    """
    g = bab.graph
    st = state_from_chunks(chunks, g.n, g.K, bab.work_dtype, g.device)
    vin = st.region_volume
    res, st = bab.run(float(rho), st, deadline=time.perf_counter() + float(seconds), progress=False)
    frontier = state_frontier(st)
    return {
        "status": res.status,
        "proven_volume": float(st.proven_volume()),
        "leaves": int(st.leaf_count()),
        "input_volume": float(vin),
        "frontier": frontier,
        "counterexample": res.counterexample,
        "stats": dict(res.stats),
        "reason": res.reason,
    }


def _verify_setup(p: dict[str, Any], cache: dict) -> dict[str, Any]:
    """The spec's problem, exported graph and BaB engine, built once per worker and level,
    exactly as :func:`lyapverify.verifier.verify` builds them for a fixed rho."""
    key = ("verify", p["spec"], p["fingerprint"], p["device"], float(p["rho"]))
    if key in cache:
        return cache[key]
    for k in [k for k in cache if k[0] == "verify"]:  # keep one problem per worker
        del cache[k]
    import torch

    from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    spec = load_spec(p["spec"]).model
    seed = int(spec.seed if p.get("seed") is None else p["seed"])
    problem = problem_from_spec(spec)
    dev = torch.device(p["device"])
    domain = (spec.domain.lower, spec.domain.upper) if spec.domain is not None else None
    cfg = BaBConfig.from_spec(spec.verifier, seed=seed)
    graph = ConditionGraph(
        problem, float(p["rho"]), device=dev, path=p.get("onnx_path"), seed=seed, domain=domain
    )
    entry = {
        "spec": spec,
        "seed": seed,
        "device": dev,
        "problem": problem,
        "pdev": problem.to(device=dev) if dev.type != "cpu" else problem,
        "config": cfg,
        "graph": graph,
        "bab": BranchAndBound(graph, cfg),
    }
    cache[key] = entry
    return entry


def execute_verify_task(kind: str, p: dict[str, Any], cache: dict) -> dict[str, Any]:
    """The phases of a verify spec spread by sub-domains (driver: ``batch.SubdomainJob``).

    - ``verify-prepare``: PGD before the search (as :mod:`lyapverify.verifier` does); the
      root boxes (X minus the origin box, rounded outward, presplit) as chunks.
    - ``verify-boxes``: :func:`bab_on_boxes` on the chunks for ``seconds``.
    - ``verify-finish``: the merged verdict's report (:class:`lyapverify.finalize.VerifyResult`):
      the sampled float64 re-check of a proof, the Monte Carlo volume, the plot.
    """
    t0 = time.perf_counter()
    ctx = _verify_setup(p, cache)
    rho = float(p["rho"])
    if kind == "verify-prepare":
        return _prepare(ctx, rho, t0)
    if kind == "verify-boxes":
        out = bab_on_boxes(ctx["bab"], rho, p["chunks"], float(p["seconds"]))
        out["seconds"] = time.perf_counter() - t0
        return out
    if kind == "verify-finish":
        return _finish(ctx, rho, p)
    raise ValueError(f"unknown task kind {kind!r}")


def _prepare(ctx: dict[str, Any], rho: float, t0: float) -> dict[str, Any]:
    from lyapverify.attack import falsify_before_search
    from lyapverify.bab import BaBState

    spec, problem, graph = ctx["spec"], ctx["problem"], ctx["graph"]
    v = spec.verifier
    t1 = time.perf_counter()
    pgd_kw = {"n_starts": int(v.pgd_starts), "steps": int(v.pgd_steps)}
    cex, falsifier = falsify_before_search(problem, ctx["pdev"], rho, ctx["seed"], pgd_kw)
    pgd_s = time.perf_counter() - t1
    st = BaBState.initial(graph, ctx["config"])
    return {
        "counterexample": cex,
        "falsifier": falsifier,
        "pgd_s": pgd_s,
        "frontier": state_frontier(st),
        "region_volume": float(st.region_volume),
        "export_s": t1 - t0,
        "seconds": time.perf_counter() - t0,
    }


def _finish(ctx: dict[str, Any], rho: float, p: dict[str, Any]) -> dict[str, Any]:
    """The report of the merged search (``p["merged"]``: status, counts, counterexample), by
    the one end-of-proof path of :mod:`lyapverify.finalize` (a worker's counterexample is
    re-checked in float64 here first)."""
    from pathlib import Path

    from lyapverify.finalize import finish_proof, format_result, result

    spec, problem, graph, cfg = ctx["spec"], ctx["problem"], ctx["graph"], ctx["config"]
    m = p["merged"]
    timing = dict(m["timing"])
    notes = list(problem.notes)
    end = finish_proof(
        problem,
        ctx["pdev"],
        m["status"],
        rho,
        m["counterexample"],
        sample_check=int(spec.verifier.sample_check),
        roa_spec=spec.roa,
        seed=ctx["seed"],
        device=ctx["device"],
        art=Path(p["artifacts"]) if p.get("artifacts") else None,
        onnx_path=p.get("onnx_path"),
        timing=timing,
        notes=notes,
        recheck_counterexample=True,
    )
    bab = dict(m["bab"])
    bab.update({"method": cfg.method, "batch_size": cfg.batch_size})
    res = result(
        problem,
        graph,
        cfg,
        end,
        rho=rho,
        bab=bab,
        timing=timing,
        falsifier=m.get("falsifier") or {},
        notes=notes,
        onnx_path=p.get("onnx_path"),
    )
    return {"report": res.report(), "table": format_result(res)}
