"""Task ``synthesize``: train -> verify -> add counterexamples -> retrain -> grow rho (§6).

Round r of :func:`run`:

1. train the controller and certificate (:class:`~lyapverify.synthesis.train.Synthesizer`)
   for ``train.steps`` (first round) or ``train.retrain_steps`` steps at the level rho_r;
2. check eq:verifier_condition at rho_r with the verification alpha
   (:func:`~lyapverify.synthesis.certify.certify_partition`, warm-started from the training
   partition); if it holds, grow rho by ``rho.growth`` until a probe fails, then bisect;
   if it does not, shrink rho until it holds;
3. add every counterexample (and the PGD points of unproven boxes) to the dataset D;
4. the next round trains at the grown level, with the size target raised past the fraction
   now certified.

The loop stops when the certified volume grows by less than ``loop.tol`` (``loop.patience``
rounds in a row) or after ``loop.rounds`` rounds. The best certified pair is exported to
``<artifacts>/models`` (ONNX + state dicts + meta.json) with the ``verify`` spec that checks
it, and is re-verified there by the project's verifier (``lyapverify.verifier``;
``certify.formal: partition`` uses the partition check instead, and ``auto`` falls back to it
if the verifier stage fails); the certified ROA volume is the Monte Carlo volume of
{V <= rho} (10^6 samples x 10 seeds by default) at the proven rho. Only a certified pair is
copied to ``output.dir``, which must be a fresh folder (:func:`check_output`, before any work;
``lyapverify run --force`` lets a run replace the files there).

Checkpoints (``<artifacts>/synthesis.ckpt.pt``) are written every ``train.checkpoint_every``
steps and after each round; ``lyapverify run SPEC --resume`` continues from the last one.
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

from lyapverify import nets
from lyapverify.errors import UserError
from lyapverify.files import atomic_torch_save
from lyapverify.problem import VerificationProblem
from lyapverify.report import format_table, jsonable
from lyapverify.roa import plot_certified_set, roa_volume
from lyapverify.synthesis.boxes import Partition
from lyapverify.synthesis.certify import CertifyResult, certify_partition
from lyapverify.synthesis.models import build_controller, build_lyapunov, initialise
from lyapverify.synthesis.output import (
    check_output,
    export_models,
    install,
    level_text,
    limit_text,
    result_rows,
    run_verifier,
    say,
    verify_spec_text,
)
from lyapverify.synthesis.train import Synthesizer, bounded_graph
from lyapverify.tasks import RunContext, TaskResult

CHECKPOINT = "synthesis.ckpt.pt"


# --------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------
def build(spec: Any, seed: int, device: str = "cpu", progress: bool = False) -> Synthesizer:
    """System, Appendix F networks (initialised per ``spec.init``) and the trainer."""
    dtype = torch.float64 if spec.dtype == "float64" else torch.float32
    g = torch.Generator()
    g.manual_seed(int(seed))
    torch.manual_seed(int(seed))  # nn.Linear's default initialisation
    with _default_dtype(dtype):
        system = spec.system.build()
        lower, upper = _domain(spec, system)
        controller = build_controller(
            system,
            spec.controller_hidden,
            spec.controller.activation,
            spec.controller.negative_slope,
            spec.controller.clamp,
        )
        if spec.controller.guard is not None:  # exported inside controller.onnx
            gd = spec.controller.guard
            where = f"{spec.spec_file}: controller.guard"
            controller.set_guard(nets.rate_guard(system, gd.state, gd.margin, where))
        lyapunov = build_lyapunov(
            system,
            spec.lyapunov_type,
            spec.lyapunov_hidden,
            spec.lyapunov.eps,
            spec.lyapunov.R_rows,
            spec.lyapunov.activation,
            spec.lyapunov.negative_slope,
            generator=g,
        )
        info = initialise(spec, system, controller, lyapunov, lower, upper, g)
    dev = torch.device(device)
    system, controller, lyapunov = (m.to(dev, dtype) for m in (system, controller, lyapunov))
    syn = Synthesizer(
        spec,
        system,
        controller,
        lyapunov,
        lower.to(dev, dtype),
        upper.to(dev, dtype),
        seed=seed,
        progress=progress,
    )
    syn.init_info = info
    return syn


class _default_dtype:
    def __init__(self, dtype: torch.dtype):
        self.dtype = dtype

    def __enter__(self):
        self.old = torch.get_default_dtype()
        torch.set_default_dtype(self.dtype)

    def __exit__(self, *exc):
        torch.set_default_dtype(self.old)


def _domain(spec: Any, system: Any) -> tuple[torch.Tensor, torch.Tensor]:
    if spec.domain is not None:
        dt = torch.get_default_dtype()
        return (
            torch.as_tensor(spec.domain.lower, dtype=dt),
            torch.as_tensor(spec.domain.upper, dtype=dt),
        )
    return system.domain_lower.clone(), system.domain_upper.clone()


def verification_problem(syn: Synthesizer, rho: float | None = None) -> VerificationProblem:
    """eq:verifier_condition with the spec's verification alpha, tolerance and origin box."""
    sp = syn.spec
    return VerificationProblem(
        syn.system,
        syn.controller,
        syn.lyapunov,
        syn.M,
        syn.sigma,
        float(sp.condition.alpha),
        syn.lower.clone(),
        syn.upper.clone(),
        origin_box=float(sp.condition.origin_box),
        tolerance=float(sp.condition.tolerance),
        rho=rho,
    )


class Checker:
    """The partition check at the verification alpha, with its bounded graph built once."""

    def __init__(self, syn: Synthesizer, progress: bool = False):
        self.syn = syn
        self.problem = verification_problem(syn)
        self.cond = self.problem.condition_module(1.0)
        self.bg = bounded_graph(self.cond, syn.lower.numel(), syn.dtype, syn.device)
        self.progress = progress
        self.probes: list[dict[str, Any]] = []

    def probe(self, partition: Partition, rho: float, seed: int) -> CertifyResult:
        c = self.syn.spec.certify
        r = certify_partition(
            self.problem,
            self.bg,
            self.cond,
            partition,
            rho,
            method=c.method,
            batch=c.batch_boxes,
            max_boxes=c.max_boxes,
            time_limit=c.time_limit,
            pgd_steps=c.pgd_steps,
            rule=c.rule,
            seed=seed,
            progress=self.progress,
        )
        ce = r.counterexample or {}
        self.probes.append(
            {
                "rho": r.rho,
                "status": r.status,
                "boxes": r.boxes,
                "seconds": r.seconds,
                "reason": r.reason or ce.get("reason", ""),
                "counterexample": {"x": ce["x"], "V": ce["V"]} if ce else None,
            }
        )
        return r

    def search(self, partition: Partition, rho0: float, seed: int) -> dict[str, Any]:
        """The largest proven level near ``rho0`` and the counterexamples met on the way:
        by the project's verifier (``certify.backend``: ``rho: auto``, its bisection between
        a proven and a falsified level) or by the partition check (:meth:`search_partition`)."""
        if _backend(self.syn.spec) == "verifier":
            return self.search_verifier(partition, rho0, seed)
        return self.search_partition(partition, rho0, seed)

    def search_verifier(self, partition: Partition, rho0: float, seed: int) -> dict[str, Any]:
        """``lyapverify.verifier.verify(problem, rho="auto")`` on the float32 copy of the pair
        (the weights are float32-representable, so this is the exported pair)."""
        from lyapverify.verifier import verify

        c = self.syn.spec.certify
        problem = verification_problem(self.syn).to(dtype=torch.float32)
        t0 = time.monotonic()
        res = verify(
            problem,
            rho="auto",
            timeout=float(c.time_limit),
            seed=int(seed),
            progress=self.progress,
            roa_samples=1000,
            roa_trials=1,
            plot=False,
            sample_check=0,
            rho_rtol=float(c.rho_rtol),
            **dict(c.verifier_overrides),
        )
        pts = []
        for ce in (res.counterexample, (res.falsifier or {}).get("witness")):
            if ce and ce.get("x") is not None:
                pts.append(torch.as_tensor([ce["x"]], dtype=self.syn.dtype))
        rs = res.rho_search or {}
        entry = {
            "rho": res.rho,
            "status": res.status,
            "boxes": (res.bab or {}).get("domains"),
            "seconds": time.monotonic() - t0,
            "reason": (res.bab or {}).get("reason", ""),
            "bracket": rs.get("bracket"),
            "by": "lyapverify.verifier (rho: auto)",
            "witness": _short((res.falsifier or {}).get("witness") or res.counterexample),
        }
        self.probes.append(entry)
        ok = None
        if res.status == "verified" and res.rho is not None:
            ok = CertifyResult(
                "verified", float(res.rho), 0, 0, entry["seconds"], partition=partition
            )
        return {
            "result": ok,
            "probes": [entry],
            "rho": None if ok is None else ok.rho,
            "failed_rho": (rs.get("bracket") or [None, None])[1],
            "points": torch.cat(pts).to(self.syn.device) if pts else None,
        }

    def search_partition(self, partition: Partition, rho0: float, seed: int) -> dict[str, Any]:
        """Grow by ``rho.growth`` while proofs succeed, then bisect ``rho.bisect`` times;
        shrink (below each counterexample's V) while they fail."""
        rs = self.syn.spec.rho
        growth, probes_left = float(rs.growth), int(rs.max_probes)
        points: list[torch.Tensor] = []
        ok: CertifyResult | None = None
        bad: float | None = None

        def run(rho: float, part: Partition) -> CertifyResult:
            nonlocal probes_left
            probes_left -= 1
            r = self.probe(part, rho, seed + len(self.probes))
            if r.hard_points is not None and r.hard_points.numel() > 0:
                points.append(r.hard_points)
            return r

        first = len(self.probes)
        r = run(rho0, partition)
        if r.status == "verified":
            ok = r
            rho = rho0 * growth
            while probes_left > 0:
                r = run(rho, ok.partition)
                if r.status != "verified":
                    bad = rho
                    break
                ok, rho = r, rho * growth
        else:
            # shrink below the counterexample's V; a violation deep inside the set (V far
            # below rho) is not cured by a smaller level: leave it to retraining
            rho = rho0
            while probes_left > 0 and ok is None:
                v = (r.counterexample or {}).get("V")
                nxt = rho / growth if v is None else min(rho / growth, 0.99 * float(v))
                if nxt < float(rs.min_fraction) * rho0:
                    break
                bad, rho = rho, nxt
                r = run(rho, partition)
                if r.status == "verified":
                    ok = r
        if ok is not None and bad is not None:
            lo, hi = ok.rho, bad
            for _ in range(int(rs.bisect)):
                if probes_left <= 0:
                    break
                mid = 0.5 * (lo + hi)
                r = run(mid, ok.partition)
                if r.status == "verified":
                    ok, lo = r, mid
                else:
                    hi = mid
        return {
            "result": ok,
            "probes": self.probes[first:],
            "rho": None if ok is None else ok.rho,
            "failed_rho": bad,
            "points": torch.cat(points) if points else None,
        }


# --------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------
def _save(path: Path, syn: Synthesizer, loop: dict[str, Any]) -> None:
    atomic_torch_save(path, {"syn": syn.state_dict(), "loop": loop})


def _load(path: Path, syn: Synthesizer) -> dict[str, Any]:
    try:
        d = torch.load(path, map_location=syn.device, weights_only=False)
        syn.load_state_dict(d["syn"])
    except Exception as err:  # a checkpoint of another spec / version
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UserError(f"cannot resume from this checkpoint: {first}", where=str(path)) from None
    return d["loop"]


def _snapshot(syn: Synthesizer) -> dict[str, Any]:
    return {
        "controller": copy.deepcopy(syn.controller.state_dict()),
        "lyapunov": copy.deepcopy(syn.lyapunov.state_dict()),
    }


# --------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------
def synthesize(  # noqa: C901 - the train -> verify -> grow-rho loop
    syn: Synthesizer,
    *,
    checkpoint: Path | None = None,
    resume: bool = False,
    deadline: float = math.inf,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the rounds; returns the loop state with ``best`` (state dicts, rho, volume)."""
    sp = syn.spec
    loop: dict[str, Any] = {
        "round": 0,
        "round_steps": 0,
        "train_seconds": 0.0,
        "verify_seconds": 0.0,
        "best": None,
        "stale": 0,
        "rounds": [],
        "done": False,
    }
    if resume and checkpoint is not None and checkpoint.is_file():
        loop = _load(checkpoint, syn)
    checker = Checker(syn, progress=progress)
    t_limit = math.inf if sp.train.time_limit is None else float(sp.train.time_limit)

    def save() -> None:
        if checkpoint is not None:
            _save(checkpoint, syn, loop)

    n_rounds = int(sp.loop.rounds)
    say(
        progress,
        f"training ({sp.train.method}), up to {n_rounds} rounds; {limit_text(sp.train.time_limit)}"
        " for training",
    )
    while not loop["done"] and loop["round"] < sp.loop.rounds:
        r = loop["round"]
        steps = sp.train.steps if r == 0 else sp.train.retrain_steps
        say(progress, f"round {r + 1}/{n_rounds}: training {steps} steps at rho {syn._level():.6g}")
        t0 = time.monotonic()
        train_deadline = min(deadline, t0 + max(t_limit - loop["train_seconds"], 0.0))
        base_time = loop["train_seconds"]

        def ckpt(t0: float = t0, base_time: float = base_time) -> None:
            loop["round_steps"] = syn.step_count - loop["round_start"]
            loop["train_seconds"] = base_time + (time.monotonic() - t0)
            save()

        loop.setdefault("round_start", syn.step_count - loop["round_steps"])
        syn.train(
            steps - loop["round_steps"],
            deadline=train_deadline,
            checkpoint=ckpt,
            desc=f"round {r + 1}/{n_rounds}",
        )
        if sp.train.method == "certified" and sp.train.consolidate_steps > 0:
            # every box bounded at the final weights; train on the open ones before the check
            open_boxes = syn.refresh_partition()
            if open_boxes > 0 and time.monotonic() < train_deadline:
                syn.consolidating = True
                try:
                    syn.train(
                        sp.train.consolidate_steps, deadline=train_deadline, desc="consolidate"
                    )
                finally:
                    syn.consolidating = False
        loop["train_seconds"] = base_time + (time.monotonic() - t0)
        loop["round_steps"] = syn.step_count - loop["round_start"]
        # -- verify at the current level, grow it -------------------------------------
        tv = time.monotonic()
        rho0 = float(syn._level())
        say(progress, f"round {r + 1}/{n_rounds}: verifying at rho {rho0:.6g}")
        found = checker.search(syn.partition, rho0, seed=syn.seed * 7919 + 97 * r)
        loop["verify_seconds"] += time.monotonic() - tv
        added = 0
        if found["points"] is not None:
            added = syn.mark_points(found["points"])
        if found["rho"] is not None and found["rho"] < float(sp.rho.min_fraction) * rho0:
            found = {**found, "rho": None, "shrunk_to": found["rho"]}  # not a usable level
        entry: dict[str, Any] = {
            "round": r,
            "steps": syn.step_count,
            "train_rho": rho0,
            "certified_rho": found["rho"],
            "shrunk_to": found.get("shrunk_to"),
            "failed_rho": found["failed_rho"],
            "counterexamples_added": added,
            "probes": found["probes"],
            "dataset": len(syn.data),
            "train_seconds": loop["train_seconds"],
            "verify_seconds": loop["verify_seconds"],
        }
        if found["rho"] is not None:
            rho = float(found["rho"])
            vol = roa_volume(
                syn.lyapunov, syn.lower, syn.upper, rho, samples=200_000, trials=1, seed=r
            )
            entry.update(volume_estimate=vol["volume"], fraction=vol["fraction"])
            best = loop["best"]
            if best is None or vol["volume"] > best["volume"] * (1.0 + sp.loop.tol):
                loop["stale"] = 0
            else:
                loop["stale"] += 1
            if best is None or vol["volume"] > best["volume"]:
                loop["best"] = {
                    **_snapshot(syn),
                    "rho": rho,
                    "volume": vol["volume"],
                    "fraction": vol["fraction"],
                    "round": r,
                    "partition": found["result"].partition.state_dict(),
                }
            syn.partition = _trim(found["result"].partition, sp.certified.split.max_boxes)
            # grow: train the next round at the proven level, target past its fraction
            if sp.rho.mode == "fixed":
                syn.set_rho(rho)
            syn.target = min(
                max(syn.target, vol["fraction"]) + sp.rho.target_step, sp.rho.target_max
            )
        else:
            loop["stale"] += 1
        loop["rounds"].append(entry)
        loop["round"] = r + 1
        loop["round_steps"] = 0
        loop.pop("round_start", None)
        if loop["best"] is not None and loop["stale"] >= sp.loop.patience:
            loop["done"] = True
        if time.monotonic() > deadline or loop["train_seconds"] >= t_limit:
            loop["done"] = True
        save()
    loop["probes"] = checker.probes
    return loop


def _trim(P: Partition, max_boxes: int) -> Partition:
    """The verified partition for further training (kept whole: splits cannot be undone)."""
    return Partition.from_state_dict(P.state_dict())


# --------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------
def _short(ce: dict[str, Any] | None) -> dict[str, Any] | None:
    if not ce:
        return None
    return {k: ce.get(k) for k in ("x", "V", "F", "reason") if k in ce}


def _backend(spec: Any) -> str:
    b = spec.certify.backend
    return "verifier" if b == "auto" else b


def formal_verify(
    syn: Synthesizer, verify_spec: Path, rho: float, ctx: RunContext, partition: Partition | None
) -> dict[str, Any]:
    """The final check of the exported pair: the project's verifier (task ``verify``) when
    ``certify.formal`` allows, else (or if that stage fails under ``auto``) the partition check."""
    mode = syn.spec.certify.formal
    t0 = time.monotonic()
    error = None
    if mode in ("verifier", "auto"):
        try:
            return run_verifier(verify_spec, ctx, t0)
        except UserError:
            raise
        except Exception as err:  # the verifier stage failed: say so, fall back below
            error = f"{type(err).__name__}: {err}".splitlines()[0]
            if mode == "verifier":
                raise
    checker = Checker(syn, progress=ctx.progress)
    part = partition if partition is not None else syn.partition
    r = checker.probe(part, float(rho), seed=12345)
    return {
        "by": "partition (CROWN on every box of the training partition, split until proven)",
        "verifier_error": error,
        "status": r.status,
        "rho": r.rho,
        "seconds": r.seconds,
        "boxes": r.boxes,
        "reason": r.reason,
        "counterexample": r.counterexample,
    }


# --------------------------------------------------------------------------------------
# the task
# --------------------------------------------------------------------------------------
def run(spec: Any, ctx: RunContext) -> TaskResult:
    """Train, verify, export; see the module docstring. ``train.method: volume_pgd`` runs
    :func:`lyapverify.synthesis.staged.run` instead."""
    check_output(spec, ctx.force)
    if spec.train.method == "volume_pgd":
        from lyapverify.synthesis.staged import run as run_stages

        return run_stages(spec, ctx)
    t_start = time.monotonic()
    if spec.threads is not None:
        torch.set_num_threads(int(spec.threads))
    seed = int(ctx.seed if ctx.seed is not None else spec.seed)
    timeout = ctx.timeout if ctx.timeout is not None else spec.timeout
    deadline = t_start + (math.inf if timeout is None else float(timeout))
    art = ctx.artifact_dir()
    ckpt = art / CHECKPOINT
    syn = build(spec, seed, ctx.device, ctx.progress)
    loop = synthesize(
        syn, checkpoint=ckpt, resume=ctx.resume, deadline=deadline, progress=ctx.progress
    )
    best = loop["best"]
    report: dict[str, Any] = {
        "status": "unknown",
        "condition": {
            "M": syn.M,
            "sigma": list(syn.sigma),
            "alpha": float(spec.condition.alpha),
            "alpha_train": syn.alpha_train,
            "origin_box": float(spec.condition.origin_box),
            "tolerance": float(spec.condition.tolerance),
        },
        "seed": seed,
        "init": syn.init_info,
        "training": {
            "method": spec.train.method,
            "steps": syn.step_count,
            "seconds": loop["train_seconds"],
            "rounds": loop["rounds"],
            "boxes": len(syn.partition),
            "dataset": len(syn.data),
            "counterexamples_added": syn.data.added,
        },
        "probes": loop.get("probes", []),
        "rho": None,
        "roa": None,
        "timing": {"train_s": loop["train_seconds"], "verify_s": loop["verify_seconds"]},
    }
    if best is None:
        report["reason"] = "no level was proven in any round"
        return TaskResult(report=report, table=_table(report))
    syn.controller.load_state_dict(best["controller"])
    syn.lyapunov.load_state_dict(best["lyapunov"])
    rho = float(best["rho"])
    rho = float(level_text(rho))
    roa = roa_volume(
        syn.lyapunov,
        syn.lower,
        syn.upper,
        rho,
        samples=spec.roa.samples,
        trials=spec.roa.trials,
        seed=seed,
        progress=ctx.progress,
    )
    # stage in the artifact folder, verify there, install only what is certified
    stage = art / "models"
    checks = export_models(syn, stage)
    stage_spec = stage / "verify.yaml"
    stage_spec.write_text(verify_spec_text(spec, stage, stage_spec, rho))
    tf = time.monotonic()
    final = formal_verify(syn, stage_spec, rho, ctx, Partition.from_state_dict(best["partition"]))
    report["timing"]["final_verify_s"] = time.monotonic() - tf
    certified = final["status"] == "verified"
    report.update(
        status="certified" if certified else "unknown",
        rho=rho,
        roa=roa,
        verification=final,
        models={"staged": str(stage), "onnx_check": checks},
    )
    report["models"].update(dir=str(stage), verify_spec=str(stage_spec), installed=False)
    meta = {
        "written_by": f"lyapverify run {spec.spec_file} (task synthesize)",
        "system": spec.system.name,
        "condition": report["condition"],
        "architecture": {
            "controller": {
                "hidden": spec.controller_hidden,
                "activation": spec.controller.activation,
            },
            "lyapunov": {
                "type": spec.lyapunov_type,
                "hidden": spec.lyapunov_hidden,
                "eps": spec.lyapunov.eps,
            },
        },
        "rho": report["rho"],
        "roa": roa,
        "verification": final,
        "training": {k: v for k, v in report["training"].items()},
        "init": syn.init_info,
        "seed": seed,
        "onnx_check": checks,
    }
    (stage / "meta.json").write_text(json.dumps(jsonable(meta), indent=1) + "\n")
    if certified:
        done = install(spec, stage, rho, ctx.force)
        if isinstance(done, str):
            report["models"]["not_installed"] = done
        else:
            report["models"].update(dir=str(done[0]), verify_spec=str(done[1]), installed=True)
    if syn.lower.numel() == 2 and spec.roa.plot:
        fig = plot_certified_set(
            copy.deepcopy(syn.lyapunov).cpu().float(),
            syn.lower.cpu(),
            syn.upper.cpu(),
            report["rho"],
            art / "certified_set.png",
            closed_loop=_closed_loop(syn),
            trajectories=spec.roa.trajectories,
            origin_box=float(spec.condition.origin_box),
            state_names=syn.system.state_names,
            title=f"{spec.system.name} M={syn.M}: certified {{V <= {report['rho']:.4g}}}",
        )
        report["figure"] = str(fig)
    return TaskResult(report=report, table=_table(report))


def _closed_loop(syn: Synthesizer):
    from lyapverify.problem import ClosedLoop

    return copy.deepcopy(ClosedLoop(syn.system, syn.controller)).cpu().float()


def _table(report: dict[str, Any]) -> str:
    rows = [
        ["status", report["status"]],
        ["M / sigma", f"{report['condition']['M']} / {report['condition']['sigma']}"],
        [
            "training",
            f"{report['training']['method']}, {report['training']['steps']} steps, "
            f"{report['training']['seconds']:.0f} s",
        ],
        ["rho", report.get("rho")],
    ]
    rows.extend(result_rows(report))
    return format_table(rows, ["synthesize", ""])
