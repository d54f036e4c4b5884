"""Task ``synthesize`` with ``train.method: volume_pgd``: the whole recipe, in one process.

1. **start**: the gain and quadratic certificate of the spec's ``init`` (LQR, with its gain
   search for the ``volume_pgd.start.M``-step condition; :func:`start_gain`) and the start
   level (:func:`start_level`: the verifier's ``rho: auto`` on the saturated linear pair, or
   the spec's number), so that ``V = x^T P x / level``.
2. **stages** (``volume_pgd.stages``, in order; :func:`run_stage`): each starts seeded
   (``seed``), from the previous stage's kept pair (the first from the start pair), V scaled
   by ``lyapunov_scale``, with the stage's rate guard; a ``witness`` stage first checks that
   pair at its levels by the verifier (or its attack) and trains on boxes around the
   counterexamples and their images under the plant's symmetries; then
   :class:`~lyapverify.synthesis.volume_pgd.VolumePGD` trains it and keeps its best pair.
   The last stage trains with the spec's own condition (M, sigma).
3. **proof**: the kept pair, with ``controller.guard``, is exported to ``<artifacts>/models``
   and proven by the project's verifier (task ``verify``) at the first level of
   ``volume_pgd.rho`` that it proves.

Training runs on the CPU in float32; the verifier (start level, witnesses, proof) runs on
``--device``.
4. **output**: a certified pair is copied to ``output.dir`` (a fresh folder, checked before
   any work) with its verify spec, ``meta.json`` and ``train.json`` (every stage's log).

After the start and after each stage, ``<artifacts>/volume_pgd.ckpt.pt`` records the pair;
``lyapverify run SPEC --resume`` continues after the last finished stage of the same spec
and seed.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from lyapverify import nets
from lyapverify.errors import UserError
from lyapverify.files import atomic_torch_save
from lyapverify.problem import VerificationProblem
from lyapverify.report import format_table, jsonable
from lyapverify.roa import roa_volume
from lyapverify.spec.synthesize import SECTION6_SIGMA
from lyapverify.synthesis.models import clean_level, lqr_gain
from lyapverify.synthesis.output import (
    export_models,
    install,
    level_text,
    limit_text,
    result_rows,
    run_verifier,
    say,
    verify_spec_text,
)
from lyapverify.synthesis.volume_pgd import (
    StageSetup,
    VolumePGD,
    pocket_box,
    start_pair,
    symmetric_boxes,
    witness_boxes,
)
from lyapverify.tasks import RunContext, TaskResult

PROGRESS = "volume_pgd.ckpt.pt"


# --------------------------------------------------------------------------------------
# the start
# --------------------------------------------------------------------------------------
def _floor4(x: float) -> float:
    """``x`` rounded down to 4 significant digits (a proven level stays proven)."""
    e = math.floor(math.log10(abs(x))) - 3
    return math.floor(x / 10**e) * 10**e


def start_gain(spec: Any, system: Any, lower, upper, seed: int):
    """``(K [m, n], P [n, n], info)``: :func:`~lyapverify.synthesis.models.lqr_gain` of the
    spec's ``init`` for the ``volume_pgd.start.M``-step condition (§6's sigma for that M, the
    training alpha), its gain search seeded by ``seed``."""
    M = int(spec.volume_pgd.start.M)
    g = torch.Generator().manual_seed(int(seed))
    alpha = spec.alpha_value_train
    return lqr_gain(spec.init, system, M, SECTION6_SIGMA[M], alpha, lower, upper, g)


def _start_verify_spec(spec: Any, K: np.ndarray, P: np.ndarray, seed: int) -> dict[str, Any]:
    """The ``task: verify`` spec (as data) of the saturated linear pair ``u = u* - K x``,
    ``V = x^T P x`` for the ``start.M``-step condition at ``rho: auto``."""
    st, c = spec.volume_pgd.start, spec.condition
    d: dict[str, Any] = {
        "task": "verify",
        "system": {"name": spec.system.name, "params": dict(spec.system.params)},
        "controller": {"type": "linear", "K": np.asarray(K).tolist()},
        "lyapunov": {"type": "quadratic", "P": np.asarray(P).tolist()},
        "condition": {
            "M": int(st.M),
            "sigma": list(SECTION6_SIGMA[int(st.M)]),
            "alpha": float(c.alpha),
            "origin_box": float(c.origin_box),
            "tolerance": float(c.tolerance),
        },
        "rho": "auto",
        "verifier": {**spec.verifier.model_dump(mode="json", exclude_unset=True)},
        "roa": {"samples": 1000, "trials": 1, "plot": False},
        "seed": int(seed),
    }
    d["verifier"]["timeout"] = float(st.timeout)
    if spec.domain is not None:
        d["domain"] = {"lower": list(spec.domain.lower), "upper": list(spec.domain.upper)}
    return d


def start_level(spec: Any, system: Any, K, P, lower, upper, seed: int, ctx: RunContext):
    """``(level, info)``: the spec's number, or (``level: verified``) the level the verifier
    proves for the saturated linear pair (``rho: auto``), rounded down to 4 significant
    digits. When it proves none, the sampled clean level of that pair (``init.level_samples``
    uniform states) stands in, and ``info`` says so."""
    st = spec.volume_pgd.start
    if st.level != "verified":
        return float(st.level), {"by": "volume_pgd.start.level"}
    from lyapverify.spec import validate_spec
    from lyapverify.verifier import verify

    where = f"{spec.spec_file}: volume_pgd.start (the LQR pair)"
    base = Path(spec.spec_file).parent
    loaded = validate_spec(_start_verify_spec(spec, K, P, seed), where=where, base_dir=base)
    t0 = time.monotonic()
    res = verify(loaded.model, progress=ctx.progress, device=ctx.device)
    info = {"by": "lyapverify.verifier (rho: auto)", "status": res.status, "rho": res.rho}
    info.update(seconds=time.monotonic() - t0, bracket=(res.rho_search or {}).get("bracket"))
    if res.status == "verified" and res.rho is not None and res.rho > 0:
        return _floor4(float(res.rho)), info
    ctrl = nets.LinearController(K, system.u_eq, system.x_eq, system.u_lower, system.u_upper)
    M = int(st.M)
    g = torch.Generator().manual_seed(int(seed))
    alpha = float(spec.condition.alpha)
    args = (M, SECTION6_SIGMA[M], alpha, lower, upper, int(spec.init.level_samples), g)
    level = clean_level(system, ctrl.to(lower), P, *args)
    info["fallback"] = "sampled clean level (the verifier proved no level)"
    return float(level), info


# --------------------------------------------------------------------------------------
# one stage
# --------------------------------------------------------------------------------------
def _stage_pair(spec: Any, stage: Any, start: dict[str, Any], pair: dict | None, seed: int):
    """The stage's start pair: torch seeded with ``seed``, the start pair built (its free
    units from that RNG), then the previous stage's kept ``pair`` (state dicts) loaded over
    it, V scaled by ``lyapunov_scale``, the stage's guard set."""
    torch.manual_seed(int(seed))
    system, lower, upper = start["system"], start["lower"], start["upper"]
    ctrl, V = start_pair(
        system,
        start["K"],
        start["P"],
        start["level"],
        spec.volume_pgd.start,
        spec.controller_hidden[0],
        lower,
        upper,
        spec.controller.negative_slope,
        spec.controller.clamp,
    )
    if pair is not None:
        ctrl.net.load_state_dict(pair["controller"])
        V.load_state_dict(pair["lyapunov"])
    if stage.lyapunov_scale != 1.0:  # V -> c V: the start's level 1/c becomes level 1
        with torch.no_grad():
            V.R.mul_(stage.lyapunov_scale**0.5)
            V.eps.mul_(stage.lyapunov_scale)
    if stage.guard is not None:
        ctrl.set_guard(nets.rate_guard(system, stage.guard.state, stage.guard.margin))
    return ctrl, V


def _problem(spec: Any, stage: Any, ctrl, V, lower, upper, system) -> VerificationProblem:
    c = spec.condition
    return VerificationProblem(
        system,
        ctrl,
        V,
        int(stage.M),
        spec.stage_sigma(stage),
        float(c.alpha),
        lower.clone(),
        upper.clone(),
        origin_box=float(c.origin_box),
        tolerance=float(c.tolerance),
    )


def find_witnesses(
    spec: Any, stage: Any, problem: VerificationProblem, seed: int, ctx: RunContext
) -> tuple[torch.Tensor, list[dict[str, Any]]]:
    """``(points [W, n], entries)``: the counterexample to ``problem`` (the stage's start
    pair, the stage's M-step condition) at each ``witness.levels`` level, by the verifier
    (``lyapverify.verifier.verify`` within ``witness.timeout``) or by its attack (the worst
    point of ``find_counterexamples``); a level with none adds no point."""
    from lyapverify.attack import find_counterexamples
    from lyapverify.verifier import verify

    w = stage.witness
    settings = spec.verifier.model_dump(mode="json", exclude_unset=True)
    settings.pop("timeout", None)
    points, entries = [], []
    for level in w.levels:
        t0 = time.monotonic()
        if w.by == "verifier":
            res = verify(
                problem,
                rho=float(level),
                timeout=float(w.timeout),
                seed=int(seed),
                progress=ctx.progress,
                device=ctx.device,
                roa_samples=1000,
                roa_trials=1,
                plot=False,
                **settings,
            )
            ce, status = res.counterexample, res.status
            x = None if not ce or ce.get("x") is None else torch.as_tensor([ce["x"]])
        else:
            found = find_counterexamples(
                problem,
                rho=float(level),
                seed=int(seed),
                n_starts=w.attack_starts,
                steps=w.attack_steps,
            )
            x = found.x[:1].detach().cpu() if len(found) else None
            status = "falsified by the attack" if x is not None else "no counterexample found"
        entry = {"level": float(level), "by": w.by, "status": status}
        entry["seconds"] = time.monotonic() - t0
        if x is not None:
            points.append(x.double().reshape(1, -1))
            entry["x"] = points[-1][0].tolist()
        entries.append(entry)
    n = problem.n
    return (torch.cat(points) if points else torch.zeros(0, n, dtype=torch.float64)), entries


def run_stage(
    spec: Any,
    i: int,
    start: dict[str, Any],
    pair: dict | None,
    seed: int,
    deadline: float,
    ctx: RunContext,
) -> dict[str, Any]:
    """Stage ``i`` of ``volume_pgd.stages`` from ``pair`` (None: the start pair); returns
    :meth:`VolumePGD.train`'s result (the kept pair's state dicts under ``controller``,
    ``lyapunov``) with the stage's witnesses."""
    stage = spec.volume_pgd.stages[i]
    system, lower, upper = start["system"], start["lower"], start["upper"]
    ctrl, V = _stage_pair(spec, stage, start, pair, seed)
    g = torch.Generator().manual_seed(int(seed))
    sym = system.symmetries()
    wboxes, entries = [], []
    if stage.witness is not None:
        problem = _problem(spec, stage, ctrl, V, lower, upper, system)
        points, entries = find_witnesses(spec, stage, problem, seed, ctx)
        wboxes = witness_boxes(points, lower, upper, stage.witness.width, sym)
    pockets = []
    if stage.pocket:
        box = pocket_box(stage.pocket, system.state_names, lower, upper)
        pockets = symmetric_boxes(box, sym, lower, upper)
    setup = StageSetup(
        system=system,
        lower=lower,
        upper=upper,
        sigma=spec.stage_sigma(stage),
        alpha_train=spec.alpha_value_train,
        alpha=float(spec.condition.alpha),
        origin_box=float(spec.condition.origin_box),
        generator=g,
        witness=wboxes,
        pocket=pockets,
        witness_share=0.0 if stage.witness is None else float(stage.witness.share),
    )
    trainer = VolumePGD(stage, setup, ctrl, V)

    def report(row: dict[str, Any]) -> None:
        if ctx.progress:
            print(
                f"stage {i} step {row['step']}: clean level {row['clean_level']:.3f}, sampled "
                f"volume {row['volume']:.1f}, best {row['best_volume']:.1f}, "
                f"{row['seconds']:.0f} s",
                flush=True,
            )

    best = trainer.train(deadline=deadline, report=report)
    if best["controller"] is None:  # stopped before any selection counted: the last weights
        best.update(controller=_sd(trainer.controller), lyapunov=_sd(trainer.V))
    best["controller"] = {
        k[len("net.") :]: v for k, v in best["controller"].items() if k.startswith("net.")
    }
    best["witnesses"] = entries
    return best


def _sd(mod: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in mod.state_dict().items()}


# --------------------------------------------------------------------------------------
# progress (resume after a finished stage)
# --------------------------------------------------------------------------------------
def _key(spec: Any, seed: int) -> str:
    """What a finished stage's pair depends on besides the stages themselves."""
    keep = ("system", "domain", "condition", "alpha_train", "controller", "lyapunov", "init")
    data = {k: v for k, v in spec.model_dump(mode="json").items() if k in keep}
    data["start"] = spec.volume_pgd.start.model_dump(mode="json")
    data["seed"] = int(seed)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _load_progress(path: Path, spec: Any, seed: int) -> dict[str, Any] | None:
    """The saved progress of this start and seed, kept up to the last finished stage that
    is the same stage of this spec (the later ones run again), or None without a file; a
    file of another start or seed is a UserError naming it."""
    if not path.is_file():
        return None
    try:
        d = torch.load(path, map_location="cpu", weights_only=False)
        ok = d["key"] == _key(spec, seed)
        done = d["stage_specs"]
    except Exception as err:  # a file of another version
        why = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise UserError(f"cannot resume from this file: {why}", where=str(path)) from None
    if not ok:
        raise UserError(
            "was written for another start or seed (remove it to start afresh)", where=str(path)
        )
    now = [s.model_dump(mode="json") for s in spec.volume_pgd.stages]
    k = 0
    while k < min(len(done), len(now)) and done[k] == now[k]:
        k += 1
    for key in ("stage_specs", "pairs", "rows", "logs"):
        d[key] = d[key][:k]
    return d


# --------------------------------------------------------------------------------------
# the proof and the output
# --------------------------------------------------------------------------------------
def _final_pair(spec: Any, start: dict[str, Any], pair: dict[str, Any]) -> SimpleNamespace:
    """The kept pair as modules (float32), with ``controller.guard``, as ``export_models``
    takes it."""
    ctrl, V = _stage_pair(spec, SimpleNamespace(lyapunov_scale=1.0, guard=None), start, pair, 0)
    g = spec.controller.guard
    if g is not None:
        ctrl.set_guard(nets.rate_guard(start["system"], g.state, g.margin))
    return SimpleNamespace(controller=ctrl, lyapunov=V, lower=start["lower"], upper=start["upper"])


def prove(spec: Any, pair: SimpleNamespace, stage_dir: Path, ctx: RunContext):
    """Export ``pair`` to ``stage_dir`` and run the verifier on its verify spec at each level
    of ``volume_pgd.rho`` in turn until one is proven; returns ``(rho or None, the verify
    spec path, onnx checks, [verification of each level])``."""
    checks = export_models(pair, stage_dir)
    vspec = stage_dir / "verify.yaml"
    tries = []
    for rho in spec.volume_pgd.levels:
        r = float(level_text(rho))
        vspec.write_text(verify_spec_text(spec, stage_dir, vspec, r))
        res = run_verifier(vspec, ctx, time.monotonic())
        tries.append({**res, "tried_rho": r})
        if res.get("status") == "verified":
            return r, vspec, checks, tries
    return None, vspec, checks, tries


def _stage_row(i: int, stage: Any, res: dict[str, Any]) -> dict[str, Any]:
    keep = ("step", "clean_level", "face_level", "volume", "train_seconds", "stopped")
    return (
        {"stage": i, "M": int(stage.M), "steps": int(stage.steps)}
        | {k: res.get(k) for k in keep}
        | {"witnesses": res.get("witnesses", [])}
    )


def _write_meta(spec, stage_dir: Path, report: dict[str, Any], logs: list) -> None:
    meta = {
        "written_by": f"lyapverify run {spec.spec_file} (task synthesize, train.method volume_pgd)",
        "system": {"name": spec.system.name, "params": dict(spec.system.params)},
        "condition": report["condition"],
        "architecture": {
            "controller": {"hidden": spec.controller_hidden, "activation": "leaky_relu"},
            "lyapunov": {"type": "quadratic"},
            "guard": None if spec.controller.guard is None else spec.controller.guard.model_dump(),
        },
        **{k: report.get(k) for k in ("rho", "roa", "verification", "training", "init", "seed")},
    }
    (stage_dir / "meta.json").write_text(json.dumps(jsonable(meta), indent=1) + "\n")
    (stage_dir / "train.json").write_text(json.dumps(jsonable({"stages": logs}), indent=1) + "\n")


# --------------------------------------------------------------------------------------
# the task
# --------------------------------------------------------------------------------------
def _start(spec: Any, seed: int, ctx: RunContext, saved: dict | None) -> dict[str, Any]:
    """The plant, X, K, P and the start level (recomputed, or from the saved progress)."""
    system = spec.system.build()
    if spec.domain is not None:
        lower = torch.as_tensor(spec.domain.lower, dtype=torch.float32)
        upper = torch.as_tensor(spec.domain.upper, dtype=torch.float32)
    else:
        lower, upper = system.domain_lower.clone().float(), system.domain_upper.clone().float()
    if saved is not None:
        info = saved["start"]
    else:
        K, P, gain = start_gain(spec, system, lower, upper, seed)
        level, by = start_level(spec, system, K, P, lower, upper, seed, ctx)
        info = {"method": "lqr", "K": K.tolist(), "P": P.tolist(), "level": level}
        info.update(gain=gain, level_by=by)
    K = torch.tensor(info["K"], dtype=torch.float32)
    P = torch.tensor(info["P"], dtype=torch.float32)
    start = {"system": system, "lower": lower, "upper": upper, "K": K, "P": P}
    return start | {"level": float(info["level"]), "info": info}


def run(spec: Any, ctx: RunContext) -> TaskResult:
    """The task (module docstring); ``output.dir`` was checked by the caller
    (:func:`lyapverify.synthesis.runner.run`)."""
    t_start = time.monotonic()
    torch.set_num_threads(int(spec.threads or 1))
    seed = int(ctx.seed if ctx.seed is not None else spec.seed)
    timeout = ctx.timeout if ctx.timeout is not None else spec.timeout
    deadline = t_start + (math.inf if timeout is None else float(timeout))
    art = ctx.artifact_dir()
    ppath = art / PROGRESS
    saved = _load_progress(ppath, spec, seed) if ctx.resume else None
    say(ctx.progress, f"start: the LQR pair and its level; {limit_text(timeout)} for the job")
    start = _start(spec, seed, ctx, saved)
    done = saved or {"key": _key(spec, seed), "start": start["info"]}
    for key in ("stage_specs", "pairs", "rows", "logs"):
        done.setdefault(key, [])
    resumed = len(done["stage_specs"])
    atomic_torch_save(ppath, done)
    stages = spec.volume_pgd.stages
    t_train = time.monotonic()
    for i in range(resumed, len(stages)):
        if time.monotonic() > deadline:
            break
        pair = done["pairs"][-1] if done["pairs"] else None
        say(
            ctx.progress, f"stage {i + 1}/{len(stages)}: M = {stages[i].M}, {stages[i].steps} steps"
        )
        res = run_stage(spec, i, start, pair, seed, deadline, ctx)
        if res["stopped"]:  # past the deadline: the stage is not finished
            break
        done["pairs"].append({"controller": res["controller"], "lyapunov": res["lyapunov"]})
        done["rows"].append(_stage_row(i, stages[i], res))
        done["logs"].append(res["log"])
        done["stage_specs"].append(stages[i].model_dump(mode="json"))
        atomic_torch_save(ppath, done)
    train_s = time.monotonic() - t_train
    report = _report(spec, seed, start, done, train_s)
    report["training"]["resumed_stages"] = resumed
    if len(done["stage_specs"]) < len(stages):
        report["reason"] = f"timeout after {len(done['stage_specs'])} of {len(stages)} stages"
        return TaskResult(report=report, table=_table(report))
    return _finish(spec, ctx, seed, start, done, report)


def _report(spec, seed, start, done, train_s) -> dict[str, Any]:
    c = spec.condition
    return {
        "status": "unknown",
        "condition": {
            "M": int(c.M),
            "sigma": list(spec.sigma),
            "alpha": float(c.alpha),
            "alpha_train": spec.alpha_value_train,
            "origin_box": float(c.origin_box),
            "tolerance": float(c.tolerance),
        },
        "seed": seed,
        "init": start["info"],
        "training": {"method": "volume_pgd", "stages": done["rows"], "seconds": train_s},
        "rho": None,
        "roa": None,
        "timing": {"train_s": train_s},
    }


def _finish(spec, ctx, seed, start, done, report) -> TaskResult:
    """Prove the kept pair, write it (certified: into output.dir too)."""
    art = ctx.artifact_dir()
    pair = _final_pair(spec, start, done["pairs"][-1])
    stage_dir = art / "models"
    tf = time.monotonic()
    say(
        ctx.progress,
        f"proof: the verifier at rho {', '.join(f'{r:g}' for r in spec.volume_pgd.levels)}",
    )
    rho, vspec, checks, tries = prove(spec, pair, stage_dir, ctx)
    report["timing"]["final_verify_s"] = time.monotonic() - tf
    report["verification"] = tries[-1] if tries else None
    report["verification_levels"] = [
        {k: t.get(k) for k in ("tried_rho", "status", "seconds")} for t in tries
    ]
    report["models"] = {
        "dir": str(stage_dir),
        "verify_spec": str(vspec),
        "onnx_check": checks,
        "installed": False,
    }
    if rho is not None:
        V = copy.deepcopy(pair.lyapunov)
        roa = roa_volume(
            V, pair.lower, pair.upper, rho, samples=spec.roa.samples, trials=spec.roa.trials
        )
        report.update(status="certified", rho=rho, roa=roa)
    _write_meta(spec, stage_dir, report, done["logs"])
    if rho is not None:
        out = install(spec, stage_dir, rho, ctx.force)
        if isinstance(out, str):
            report["models"]["not_installed"] = out
        else:
            report["models"].update(dir=str(out[0]), verify_spec=str(out[1]), installed=True)
    return TaskResult(report=report, table=_table(report))


def _table(report: dict[str, Any]) -> str:
    tr = report["training"]
    rows = [
        ["status", report["status"]],
        ["M / sigma", f"{report['condition']['M']} / {report['condition']['sigma']}"],
        ["training", f"volume_pgd, {len(tr['stages'])} stages, {tr['seconds']:.0f} s"],
        ["rho", report.get("rho")],
    ]
    for r in tr["stages"]:
        rows.append(
            [
                f"stage {r['stage']} (M = {r['M']})",
                f"best at step {r['step']}: sampled volume {r['volume']:.1f}, "
                f"clean level {r['clean_level']:.3f}",
            ]
        )
    rows.extend(result_rows(report))
    if report.get("reason"):
        rows.append(["reason", report["reason"]])
    return format_table(rows, ["synthesize", ""])
