"""The ``verify`` task: prove eq:verifier_condition by branch-and-bound and report the ROA.

``lyapverify run spec.yaml`` calls :func:`run`; the library entry point is :func:`verify`,
which returns a :class:`VerifyResult` whose fields are the JSON report's keys.

Steps: build the problem from the spec (:func:`lyapverify.problem.problem_from_spec`);
export the unrolled condition to ONNX and check it (:class:`lyapverify.bab.ConditionGraph`);
PGD before the search; input-split BaB (:class:`lyapverify.bab.BranchAndBound`); for
``rho: auto`` a bisection between a proven and a falsified level, reusing the search tree
across levels; the Monte Carlo volume of {V <= rho} (:func:`lyapverify.roa.roa_volume`);
a sampled float64 re-check of the verdict; for 2-D systems a PNG of the certified set.

Checkpoints: every ``verifier.checkpoint_interval`` seconds the open boxes, proven leaves
and the rho search are written (atomically) to ``<json or artifact dir>/<stem>.<spec
hash>.ckpt``; ``--resume`` continues from it and refuses, in one line, a checkpoint written
for another spec or another exported graph. A finished (verified / falsified) run removes
its checkpoint; an ``unknown`` run keeps it, so ``--resume --timeout LONGER`` goes on.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

from lyapverify.attack import falsify_before_search
from lyapverify.errors import UserError
from lyapverify.files import atomic_torch_save
from lyapverify.finalize import VerifyResult, finish_proof, format_result, result

CKPT_VERSION = 1


# --------------------------------------------------------------------------------------
# entry points
# --------------------------------------------------------------------------------------
def run(spec: Any, ctx: Any):
    """Runner of task ``verify`` (``lyapverify.tasks``): ``(VerifySpec, RunContext) -> TaskResult``."""
    from lyapverify.tasks import TaskResult

    seed = spec.seed if ctx.seed is None else int(ctx.seed)
    torch.set_num_threads(int(spec.verifier.threads))
    ckpt = checkpoint_path(ctx, spec_hash(spec))
    res = _verify_spec(
        spec,
        device=ctx.device,
        timeout=ctx.timeout,
        seed=seed,
        progress=ctx.progress,
        artifact_dir=ctx.artifact_dir(),
        checkpoint=ckpt,
        resume=bool(ctx.resume),
    )
    return TaskResult(report=res.report(), table=format_result(res), extra={"result": res})


def verify(target: Any, **overrides: Any) -> VerifyResult:
    """Prove eq:verifier_condition and measure the certified region, as ``lyapverify run``.

    Proves that for every x in X minus the open origin box, V(x) >= rho or the M-step
    condition holds (-F(x) >= -tolerance and x_{k+1..k+M} in X), by branch-and-bound on the
    exported ONNX graph of the condition; then {V <= rho} is a certified inner approximation
    of the region of attraction. Nothing is written to disk unless ``artifact_dir`` or
    ``checkpoint`` is given.

    Parameters
    ----------
    target : str, pathlib.Path, VerifySpec or VerificationProblem
        A ``task: verify`` spec file, a validated
        :class:`lyapverify.spec.verify.VerifySpec`, or a
        :class:`lyapverify.problem.VerificationProblem` built in Python (its ``rho``, ``None``
        meaning ``auto``, is the level unless ``rho`` is given).
    **overrides
        ``rho`` : float or "auto"
            The level to prove; ``"auto"`` searches the largest provable level.
        ``timeout`` : float
            Seconds before the result is ``unknown`` (default: the spec's
            ``verifier.timeout``, 600 for a problem).
        ``device`` : str
            ``"cpu"`` (default) or ``"cuda"``.
        ``seed`` : int
            Seed of PGD and of the Monte Carlo volume (default: the spec's, 0 for a problem).
        ``progress`` : bool
            Progress bars on stderr (default False).
        ``artifact_dir`` : str or Path
            Folder for ``condition.onnx`` and, for 2-D systems, ``certified_set.png``.
        ``checkpoint`` : str or Path, and ``resume`` : bool
            Checkpoint file of the search, and whether to continue from it.
        ``roa_samples``, ``roa_trials`` : int
            Monte Carlo samples per trial and trials (default 10**6 and 10).
        ``plot`` : bool
            Write ``certified_set.png`` for 2-D systems (needs ``artifact_dir``).
        any ``verifier:`` setting
            ``method``, ``batch_size``, ``dtype``, ``quadratic``, ``alpha_gap``, ...
            (docs/spec-reference.md).

    Returns
    -------
    VerifyResult
        Its fields are the JSON report's keys: ``status`` (``"verified"``, ``"falsified"``
        or ``"unknown"``), ``rho`` (the proven level), ``roa`` (``volume``, ``std``,
        ``fraction``, ``domain_volume``, ...; None unless verified), ``bab`` (``domains``,
        ``proven_volume``, ``undecided_volume``, ...), ``counterexample`` (None, or ``x``,
        ``reason``, ``V``, ``F``, confirmed by float64 simulation), ``proven`` (the claim in
        words), ``timing``, ``precision``, ``export``; ``report()`` gives the dict.

    Raises
    ------
    lyapverify.errors.UserError
        A bad spec, model or setting (one line naming the field), before any search.

    Examples
    --------
    >>> from lyapverify import verify
    >>> res = verify("specs/pendulum_M3.yaml", roa_samples=10**5, roa_trials=1)
    >>> res.status, res.rho
    ('verified', 1.01248)

    A problem built in Python, at a level searched by the verifier:

    >>> from lyapverify import nets
    >>> from lyapverify.problem import VerificationProblem
    >>> from lyapverify.systems import get_system
    >>> system = get_system("pendulum")
    >>> problem = VerificationProblem(
    ...     system, nets.appendix_f_controller(system), nets.appendix_f_lyapunov(system),
    ...     M=3, sigma=(0.3, 1.5, 1.2), alpha=0.001, lower=system.domain_lower,
    ...     upper=system.domain_upper, origin_box=0.012)
    >>> res = verify(problem, rho="auto", timeout=60)  # doctest: +SKIP
    """
    from lyapverify.spec.verify import RoaSpec, VerifierSpec

    kw = dict(overrides)
    run_kw = {
        k: kw.pop(k)
        for k in ("timeout", "device", "seed", "progress", "artifact_dir", "checkpoint", "resume")
        if k in kw
    }
    run_kw.setdefault("progress", False)
    roa_kw = {}
    for k_in, k_out in (("roa_samples", "samples"), ("roa_trials", "trials"), ("plot", "plot")):
        if k_in in kw:
            roa_kw[k_out] = kw.pop(k_in)
    rho = kw.pop("rho", None)
    if isinstance(target, (str, Path)):
        from lyapverify.spec import load_spec

        loaded = load_spec(target)
        if loaded.task != "verify":
            raise UserError(f"expected a verify spec, got task {loaded.task!r}", where=str(target))
        target = loaded.model
    from lyapverify.problem import VerificationProblem

    if isinstance(target, VerificationProblem):
        vspec = VerifierSpec(**kw)
        roa = RoaSpec(**roa_kw)
        r = target.rho if rho is None else (None if rho == "auto" else float(rho))
        if r is not None and not (math.isfinite(r) and r > 0):
            raise UserError(f"rho: must be positive or 'auto', got {r}")
        run_kw.setdefault("seed", 0)
        return _verify_problem(target, vspec, roa, r, **run_kw)
    spec = target
    updates: dict[str, Any] = {}
    if kw:
        updates["verifier"] = spec.verifier.model_copy(update=kw)
    if roa_kw:
        updates["roa"] = spec.roa.model_copy(update=roa_kw)
    if rho is not None:
        updates["rho"] = rho if rho == "auto" else float(rho)
    if updates:
        spec = spec.model_copy(update=updates)
    return _verify_spec(spec, **run_kw)


def _verify_spec(spec: Any, **kw: Any) -> VerifyResult:
    from lyapverify.problem import problem_from_spec

    problem = problem_from_spec(spec)
    domain = None
    if spec.domain is not None:
        domain = (spec.domain.lower, spec.domain.upper)
    kw.setdefault("seed", spec.seed)
    return _verify_problem(
        problem, spec.verifier, spec.roa, spec.rho_value, exact_domain=domain, **kw
    )


# --------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------
def spec_hash(spec: Any) -> str:
    """SHA-256 of the validated spec without settings that do not change the proof, and
    without the level ``rho``: one search tree serves every level (``BaBState.reactivate``),
    so ``--resume`` may go on at another rho (lower: what is proven stays proven)."""
    data = spec.model_dump(mode="json")
    data.pop("roa", None)
    data.pop("rho", None)
    ver = dict(data.get("verifier") or {})
    # alpha_gap / alpha_iterations / quadratic_lines choose which sound bounds close a box,
    # not what a proven box means: a tree grown without them goes on with them (and back)
    for k in (
        "timeout",
        "checkpoint_interval",
        "threads",
        "sample_check",
        "alpha_gap",
        "alpha_iterations",
        "quadratic_lines",
    ):
        ver.pop(k, None)
    data["verifier"] = ver
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def checkpoint_path(ctx: Any, digest: str) -> Path:
    """``<dir>/<stem>.<hash12>.ckpt``: beside ``--json`` when given, else in the artifact dir."""
    if ctx.json_out is not None:
        d, stem = Path(ctx.json_out).parent, Path(ctx.json_out).name
    else:
        d, stem = ctx.artifact_dir(), "verify"
    return d / f"{stem}.{digest[:12]}.ckpt"


def _load_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (None if there is none); one-line UserError if it belongs to
    another spec or cannot be read (its graph is checked by :func:`_check_graph`)."""
    if not path.is_file():
        stem = path.name.rsplit(".", 2)[0]
        others = sorted(p for p in path.parent.glob(f"{stem}.*.ckpt") if p != path)
        if others:
            raise UserError(
                f"--resume: checkpoint {others[0]} was written for a different spec "
                "(its hash differs); rerun without --resume"
            )
        return None
    try:
        ck = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - a damaged file is the user's to delete
        raise UserError(f"--resume: cannot read checkpoint {path}: {type(err).__name__}") from None
    if not isinstance(ck, dict) or ck.get("version") != CKPT_VERSION:
        raise UserError(
            f"--resume: checkpoint {path} has an unknown format; rerun without --resume"
        )
    return ck


def _check_graph(ck: dict[str, Any], path: Path, graph_sha: str) -> None:
    if ck.get("graph_sha256") != graph_sha:
        raise UserError(
            f"--resume: checkpoint {path} was written for a different exported graph "
            "(the models changed); rerun without --resume"
        )


# --------------------------------------------------------------------------------------
# the job
# --------------------------------------------------------------------------------------
def _verify_problem(  # noqa: C901 - the verify job's phases in order (export, resume, PGD, BaB or rho search)
    problem: Any,
    vspec: Any,
    roa_spec: Any,
    rho: float | None,
    *,
    device: str = "cpu",
    timeout: float | None = None,
    seed: int = 0,
    progress: bool = False,
    artifact_dir: str | Path | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    exact_domain: tuple[Any, Any] | None = None,
) -> VerifyResult:
    from lyapverify.bab import BaBConfig, BaBState, BranchAndBound, ConditionGraph

    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    timeout = float(vspec.timeout if timeout is None else timeout)
    if not timeout > 0:
        raise UserError(f"--timeout: must be positive, got {timeout}")
    deadline = t_start + timeout
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available on this machine")
    art = Path(artifact_dir) if artifact_dir is not None else None
    notes = list(problem.notes)

    # -- the graph that is proven (at the checkpoint's level when resuming) --------------
    ckpt_path = Path(checkpoint) if checkpoint is not None else None
    ck = _load_checkpoint(ckpt_path) if (resume and ckpt_path) else None
    t0 = time.perf_counter()
    rho_graph = float(rho) if rho is not None else 0.0
    if ck is not None:  # the tree's bounds are offsets from the level it was exported at
        rho_graph = float(ck["rho_graph"])
    onnx_path = art / "condition.onnx" if art is not None else None
    graph = ConditionGraph(
        problem, rho_graph, device=dev, path=onnx_path, seed=seed, domain=exact_domain
    )
    timing["export_s"] = time.perf_counter() - t0
    if ck is not None:
        _check_graph(ck, ckpt_path, graph.sha256)
        if rho is None or rho_graph != float(rho):
            notes.append(
                f"resumed tree: the exported graph's level row is V - {rho_graph:.6g} (the "
                "level it was exported at); the search ran at the spec's rho"
            )
    cfg = BaBConfig.from_spec(vspec, seed=seed)
    bab = BranchAndBound(graph, cfg)
    pdev = problem.to(device=dev) if dev.type != "cpu" else problem

    # -- resume ------------------------------------------------------------------------
    resumed = None
    state: BaBState | None = None
    search: dict[str, Any] = {}
    if ck is not None:
        state = BaBState.from_state_dict(ck["bab_state"], dev)
        search = dict(ck.get("search") or {})
        resumed = {
            "checkpoint": str(ckpt_path),
            "proven_volume": state.proven_volume(),
            "undecided_volume": state.undecided_volume(),
            "iterations": state.stats.get("iterations", 0),
        }
    elif resume:
        notes.append("--resume: no checkpoint found, started from scratch")
    elif ckpt_path is not None:  # a fresh run replaces earlier checkpoints of this output
        stem = ckpt_path.name.rsplit(".", 2)[0]
        for old in ckpt_path.parent.glob(f"{stem}.*.ckpt"):
            old.unlink()

    def save(st: BaBState) -> None:
        if ckpt_path is None:
            return
        atomic_torch_save(
            ckpt_path,
            {
                "version": CKPT_VERSION,
                "graph_sha256": graph.sha256,
                "rho_graph": rho_graph,
                "search": search,
                "bab_state": st.state_dict(),
            },
        )

    # -- falsifier before the search, then BaB ------------------------------------------------
    pgd_kw = {"n_starts": int(vspec.pgd_starts), "steps": int(vspec.pgd_steps)}
    falsifier: dict[str, Any] = {}
    rho_search = None
    cex = None
    t_bab = 0.0
    if rho is not None:
        t0 = time.perf_counter()
        cex, falsifier = falsify_before_search(problem, pdev, rho, seed, pgd_kw, deadline)
        timing["pgd_s"] = time.perf_counter() - t0
        if cex is not None:
            status, final_rho, bres = "falsified", rho, None
            state = state or BaBState.initial(graph, cfg)
        else:
            t0 = time.perf_counter()
            bres, state = bab.run(
                rho,
                state,
                deadline=deadline,
                progress=progress,
                checkpoint=save,
                desc=f"verify rho={rho:.6g}",
            )
            t_bab = time.perf_counter() - t0
            status, final_rho, cex = bres.status, rho, bres.counterexample
    else:
        status, final_rho, cex, bres, state, rho_search, falsifier, tt = _search_rho(
            problem,
            pdev,
            graph,
            bab,
            cfg,
            state,
            search,
            deadline,
            progress,
            save,
            seed,
            pgd_kw,
            float(vspec.rho_rtol),
        )
        timing["pgd_s"] = tt["pgd_s"]
        t_bab = tt["bab_s"]
    timing["bab_s"] = t_bab
    timing["verify_s"] = time.perf_counter() - t_start

    # -- the end of the proof: float64 re-checks, ROA (lyapverify.finalize) ------------------
    end = finish_proof(
        problem,
        pdev,
        status,
        float(final_rho) if final_rho is not None else final_rho,
        cex,
        sample_check=int(vspec.sample_check),
        roa_spec=roa_spec,
        seed=seed,
        device=dev,
        art=art,
        onnx_path=onnx_path,
        timing=timing,
        notes=notes,
        progress=progress,
    )
    status, cex, artifacts = end["status"], end["counterexample"], end["artifacts"]

    # -- checkpoint housekeeping ----------------------------------------------------------
    if ckpt_path is not None:
        if status in ("verified", "falsified"):
            if ckpt_path.exists():
                ckpt_path.unlink()
        else:
            save(state)
            artifacts["checkpoint"] = str(ckpt_path)

    src = bres.stats if bres is not None else (state.stats if state is not None else {})
    bab_report = {
        "domains": int(src.get("domains", 0)),
        "iterations": int(src.get("iterations", 0)),
        "proven_volume": bres.proven_volume if bres is not None else 0.0,
        "undecided_volume": bres.undecided_volume if bres is not None else None,
        "region_volume": state.region_volume if state is not None else None,
        "method": cfg.method,
        "batch_size": cfg.batch_size,
        "reason": bres.reason if bres is not None else ("PGD counterexample" if cex else ""),
    }
    for k in (
        "crown_domains",
        "quadratic_domains",
        "quadratic_float64",
        "alpha_domains",
        "fp64_domains",
        "max_frontier",
        "attacks",
        "bound_s",
        "attack_s",
    ):
        if k in src:
            bab_report[k] = src[k]
    if state is not None:
        bab_report["open_boxes"] = state.open_count()
        bab_report["leaves"] = state.leaf_count()
    timing["verify_total_s"] = time.perf_counter() - t_start
    return result(
        problem,
        graph,
        cfg,
        end,
        rho=final_rho,
        bab=bab_report,
        timing=timing,
        falsifier=falsifier,
        notes=notes,
        onnx_path=onnx_path,
        rho_search=rho_search,
        resumed=resumed,
    )


def _level_range(graph, cfg) -> tuple[float, float]:
    """``(min, max)`` of V over X minus the origin box, by bounds on the presplit region."""
    from lyapverify.bab import BaBState

    st = BaBState.initial(graph, cfg)
    boxes = st.queues[st.work_dtype].all()
    g = graph.graph(st.work_dtype)
    r = g.bound(
        boxes.lo,
        boxes.up,
        method="crown",
        need_upper=True,
        C=torch.eye(graph.K, dtype=st.work_dtype)[-1:],
    )
    lo = float(r.lb.min()) + graph.rho_graph
    hi = float(r.ub.max()) + graph.rho_graph
    return lo, hi


def _pgd_bracket(search, pdev, rtol, pgd_kw, deadline) -> None:
    """The upper end of the rho bisection by PGD (:func:`lyapverify.attack.falsified_level`),
    written into ``search``, and the first level to try. A level search cut short by the
    deadline is marked ``timed_out`` and run again by ``--resume``; the lowest confirmed
    level of both runs is kept (each has a float64-confirmed witness)."""
    from lyapverify.attack import falsified_level

    ls = falsified_level(pdev, rtol=rtol, max_rounds=10, deadline=deadline, **pgd_kw)
    search["falsified_level"] = {
        "falsified": ls.falsified,
        "clean": ls.clean,
        "probes": [list(p) for p in ls.probes],
        "timed_out": ls.timed_out,
    }
    search.setdefault("lo", search["v_min"])
    search.setdefault("hi_falsified", None)
    search.setdefault("hi_unknown", None)
    search.setdefault("probes", [])
    old = search["hi_falsified"]
    if ls.falsified is not None and (old is None or ls.falsified < old):
        search["hi_falsified"], search["witness"] = ls.falsified, ls.witness
    search.setdefault("witness", None)
    uppers = [h for h in (search["hi_falsified"], search["hi_unknown"]) if h is not None]
    if uppers:
        search["current"] = max(search["lo"], min(uppers) * (1.0 - 0.5 * rtol))
    else:
        search["current"] = search["v_max"]


def _search_rho(
    problem, pdev, graph, bab, cfg, state, search, deadline, progress, save, seed, pgd_kw, rtol
):
    """rho: auto. Bisection between a proven and a falsified level, one search tree."""
    from lyapverify.bab import BaBState

    tt = {"pgd_s": 0.0, "bab_s": 0.0}
    if state is None:
        state = BaBState.initial(graph, cfg)
    if "v_min" not in search:
        search["v_min"], search["v_max"] = _level_range(graph, cfg)
    if "falsified_level" not in search or search["falsified_level"].get("timed_out"):
        t0 = time.perf_counter()
        _pgd_bracket(search, pdev, rtol, pgd_kw, deadline)
        tt["pgd_s"] = time.perf_counter() - t0
    cex_best = search.get("witness")
    bres = best = None
    while True:
        rho = float(search["current"])
        t0 = time.perf_counter()
        bres, state = bab.run(
            rho,
            state,
            deadline=deadline,
            progress=progress,
            checkpoint=save,
            desc=f"rho={rho:.6g}",
        )
        tt["bab_s"] += time.perf_counter() - t0
        probe = {"rho": rho, "status": bres.status}
        if bres.reason and bres.status == "unknown":
            probe["reason"] = bres.reason
        search["probes"].append(probe)
        if bres.status == "verified":
            if rho >= search["lo"]:
                search["lo"], best = rho, bres
        elif bres.status == "falsified":
            v = float(bres.counterexample.get("V", rho))
            if search["hi_falsified"] is None or v < search["hi_falsified"]:
                search["hi_falsified"] = v
                cex_best = bres.counterexample
                search["witness"] = cex_best
        else:
            prev = search["hi_unknown"]
            search["hi_unknown"] = rho if prev is None else min(prev, rho)
            if bres.reason == "timeout" or time.perf_counter() > deadline:
                break  # out of time: keep the best proven level
            # undecided with time left (the frontier cap): a lower level may be decided; its
            # search starts afresh, since the capped frontier would stop it at once
            state = BaBState.initial(graph, cfg)
        lo = search["lo"]
        uppers = [h for h in (search["hi_falsified"], search["hi_unknown"]) if h is not None]
        if not uppers:
            break  # verified at the top level: all of X
        hi = min(uppers)
        if hi - lo <= rtol * hi or time.perf_counter() > deadline:
            break
        search["current"] = 0.5 * (lo + hi)
    lo = search["lo"]
    nontrivial = lo > search["v_min"] * (1.0 + 1e-9)
    if nontrivial:
        status, final_rho, cex = "verified", lo, None
        bres = best if best is not None else bres  # the complete search at the proven level
    elif search["hi_falsified"] is not None and (
        search["hi_falsified"] <= search["v_min"] * (1.0 + rtol) or search["hi_unknown"] is None
    ):
        status, final_rho, cex = "falsified", None, cex_best
    else:
        status, final_rho, cex = "unknown", None, None
    rho_search = {
        "method": "bisection between a proven and a falsified level (one search tree)",
        "proven": lo if nontrivial else None,
        "falsified": search["hi_falsified"],
        "not_proven": search["hi_unknown"],
        "bracket": [
            lo,
            min(
                h for h in (search["hi_falsified"], search["hi_unknown"], math.inf) if h is not None
            ),
        ],
        "rtol": rtol,
        "trivial_level": search["v_min"],
        "top_level": search["v_max"],
        "probes": search["probes"],
        "pgd_levels": search["falsified_level"],
    }
    falsifier = {"falsified_level": search["falsified_level"], "witness": search.get("witness")}
    return status, final_rho, cex, bres, state, rho_search, falsifier, tt


# --------------------------------------------------------------------------------------
# what was proven, and the terminal table
# --------------------------------------------------------------------------------------
