"""Writing a trained pair: its model files (state dicts and checked ONNX), the ``verify`` spec
that proves it, the project's verifier run on that spec, and the refusal to write over an
existing ``output.dir`` without ``--force``. The ``synthesize`` runners of
:mod:`lyapverify.synthesis.runner` and :mod:`lyapverify.synthesis.staged` both write here."""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch

from lyapverify.errors import UserError
from lyapverify.tasks import RunContext

MODEL_FILES = ("controller.pt", "lyapunov.pt", "controller.onnx", "lyapunov.onnx")


def export_models(syn: Any, out_dir: Path) -> dict[str, Any]:
    """controller.{pt,onnx}, lyapunov.{pt,onnx} of ``syn`` (its ``controller``, ``lyapunov``,
    ``lower``, ``upper``) in ``out_dir`` (float32, CPU), each ONNX checked against its module."""
    from lyapverify.export import check_onnx, to_onnx

    out_dir.mkdir(parents=True, exist_ok=True)
    ctrl = copy.deepcopy(syn.controller).to("cpu", torch.float32).eval()
    V = copy.deepcopy(syn.lyapunov).to("cpu", torch.float32).eval()
    torch.save(ctrl.state_dict(), out_dir / "controller.pt")
    torch.save(V.state_dict(), out_dir / "lyapunov.pt")
    lo, up = syn.lower.cpu().float(), syn.upper.cpu().float()
    g = torch.Generator()
    g.manual_seed(0)
    x = lo + (up - lo) * torch.rand(10_000, lo.numel(), generator=g)
    checks = {}
    for name, mod in (("controller", ctrl), ("lyapunov", V)):
        path = out_dir / f"{name}.onnx"
        to_onnx(mod, x[:2], path)
        checks[name] = check_onnx(path, mod, x)
    return checks


def level_text(v: float) -> str:
    """rho rounded *down* to 6 significant digits (a proven level stays proven): the floor
    of the float's exact decimal value, so ``1.0`` stays ``1.00000`` and the float read back
    is never above ``v``."""
    from decimal import ROUND_FLOOR, Decimal

    if v <= 0 or not math.isfinite(v):
        return repr(v)
    e = math.floor(math.log10(v)) - 5
    d = Decimal(v).scaleb(-e).to_integral_value(ROUND_FLOOR).scaleb(e)
    return f"{d:.{max(-e, 0)}f}"


def verify_spec_text(spec: Any, out_dir: Path, verify_spec: Path, rho: float) -> str:
    """The ``task: verify`` spec of the exported models (paths relative to ``verify_spec``)."""
    import os

    rel = Path(os.path.relpath(out_dir, verify_spec.parent))
    sysd: dict[str, Any] = {"name": spec.system.name}
    if spec.system.params:
        sysd["params"] = dict(spec.system.params)
    c = spec.condition
    lines = [
        f"# Verify the jointly trained {spec.system.name} pair (M = {c.M}), written by",
        f"# `lyapverify run {Path(spec.spec_file).name}` (task synthesize); see {rel}/meta.json.",
        "task: verify",
        f"system: {json.dumps(sysd)}",
    ]
    if spec.domain is not None:
        lines.append(
            f"domain: {{lower: {json.dumps(list(spec.domain.lower))}, upper: {json.dumps(list(spec.domain.upper))}}}"
        )
    lines += [
        f"controller: {{onnx: {rel.as_posix()}/controller.onnx}}",
        (  # a quadratic V from its state dict: the verifier then keeps V exact
            f"lyapunov: {{type: quadratic, state_dict: {rel.as_posix()}/lyapunov.pt}}"
            if spec.lyapunov_type == "quadratic"
            else f"lyapunov: {{onnx: {rel.as_posix()}/lyapunov.onnx}}"
        ),
        f"condition: {{M: {c.M}, sigma: {json.dumps(list(c.sigma))}, alpha: {c.alpha}, "
        f"origin_box: {c.origin_box}, tolerance: {c.tolerance}}}",
        f"rho: {level_text(rho)}",
        f"verifier: {json.dumps(spec.verifier.model_dump(mode='json', exclude_unset=True))}",
        f"roa: {json.dumps(spec.roa.model_dump(mode='json', exclude_unset=True))}",
        f"seed: {spec.seed}",
    ]
    return "\n".join(lines) + "\n"


def run_verifier(verify_spec: Path, ctx: RunContext, t0: float) -> dict[str, Any]:
    from lyapverify.spec import load_spec
    from lyapverify.verifier import run as verify_run

    loaded = load_spec(verify_spec)
    vctx = RunContext(
        spec_path=verify_spec,
        device=ctx.device,
        seed=None,
        timeout=None,
        out_dir=ctx.artifact_dir() / "verify",
        progress=ctx.progress,
    )
    rep = verify_run(loaded.model, vctx).report
    return {
        "by": "lyapverify.verifier",
        "status": rep.get("status"),
        "rho": rep.get("rho"),
        "seconds": time.monotonic() - t0,
        "bab": rep.get("bab"),
        "roa": rep.get("roa"),
        "timing": rep.get("timing"),
        "counterexample": rep.get("counterexample"),
        "proven": rep.get("proven"),
    }


def check_output(spec: Any, force: bool) -> None:
    """Refuse, before any work, to write a certified pair over existing files: a non-empty
    ``output.dir`` or an existing ``output.verify_spec`` is a UserError naming the field,
    unless ``force`` (``lyapverify run --force``) lets the run replace them."""
    out = Path(spec.output.dir)
    where = f"{spec.spec_file}: output.dir"
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} exists and is not a folder", where=where)
    if force:
        return
    if out.is_dir() and any(out.iterdir()):
        raise UserError(
            f"{out} exists and is not empty; a synthesize run writes into a fresh folder "
            "(name another output.dir, or pass --force to replace its files)",
            where=where,
        )
    vs = spec.output.verify_spec
    if vs is not None and Path(vs).exists():
        raise UserError(
            f"{vs} exists; a synthesize run never replaces a verify spec "
            "(name another output.verify_spec, or pass --force to replace it)",
            where=f"{spec.spec_file}: output.verify_spec",
        )


def install(spec: Any, stage: Path, rho: float, force: bool) -> tuple[Path, Path] | str:
    """Copy the staged pair (models, ``meta.json``, ``train.json`` when present) into
    ``output.dir`` and write its verify spec at ``output.verify_spec`` (default
    ``<dir>/verify.yaml``); returns ``(dir, verify spec)``, or why nothing was written when
    :func:`check_output` no longer passes (files appeared there during the run)."""
    import shutil

    try:
        check_output(spec, force)
    except UserError as err:
        return str(err)
    out_dir = Path(spec.output.dir)
    vspec = Path(spec.output.verify_spec) if spec.output.verify_spec else out_dir / "verify.yaml"
    out_dir.mkdir(parents=True, exist_ok=True)
    for f in MODEL_FILES + ("meta.json", "train.json"):
        if (stage / f).is_file():
            shutil.copyfile(stage / f, out_dir / f)
    vspec.parent.mkdir(parents=True, exist_ok=True)
    vspec.write_text(verify_spec_text(spec, out_dir, vspec, rho))
    return out_dir, vspec


def result_rows(report: dict[str, Any]) -> list[list[Any]]:
    """The terminal table's rows of a synthesize report's outcome: the certified volume, the
    final verification and where the models went."""
    rows: list[list[Any]] = []
    roa = report.get("roa")
    if roa:
        rows.append(
            [
                "certified volume",
                f"{roa['volume']:.2f} +- {roa['std']:.2f} of {roa['domain_volume']:.4g}",
            ]
        )
    v = report.get("verification")
    if v:
        rows.append(["verification", f"{v['status']} by {v['by']} in {v['seconds']:.1f} s"])
    if report.get("models"):
        rows.append(["models", report["models"]["dir"]])
    return rows


def say(progress: bool, message: str) -> None:
    """A phase line on stderr (``synthesize: ...``) when progress is shown."""
    if progress:
        print(f"synthesize: {message}", file=sys.stderr, flush=True)


def limit_text(seconds: float | None) -> str:
    """``time limit 1200 s`` or ``no time limit``."""
    return (
        "no time limit" if seconds is None or seconds == math.inf else f"time limit {seconds:g} s"
    )
