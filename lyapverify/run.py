"""Running one job: validate a spec file, run the task its ``task:`` names (the runner the
registry :mod:`lyapverify.tasks` gives) and build the JSON report. The CLI, the batch workers
and ``lyapverify.run_spec`` all come here."""

from __future__ import annotations

import importlib
import time
from pathlib import Path

from lyapverify.errors import UserError
from lyapverify.tasks import TASKS, RunContext, TaskResult


def check_device(device: str) -> None:
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device is available on this machine")


def run_spec(spec_path: Path, ctx: RunContext) -> tuple[dict, TaskResult]:
    """Validate a spec, run its task and return (full report, runner result)."""
    from lyapverify.report import build_report
    from lyapverify.spec import load_spec

    t0 = time.perf_counter()
    if ctx.timeout is not None and not ctx.timeout > 0:
        raise UserError(f"--timeout: must be positive, got {ctx.timeout}")
    loaded = load_spec(spec_path)
    check_device(ctx.device)
    module, name = TASKS[loaded.task].runner.split(":")
    runner = getattr(importlib.import_module(module), name)
    result: TaskResult = runner(loaded.model, ctx)
    report = build_report(loaded.task, result.report, loaded.dump(), time.perf_counter() - t0)
    return report, result
