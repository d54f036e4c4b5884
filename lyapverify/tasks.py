"""The registry of job tasks: which spec model validates a task and which runner runs it.

A runner is ``run(spec, ctx: RunContext) -> TaskResult``; :func:`lyapverify.run.run_spec`
validates a spec file and runs its task. Runners live in the module of
their pipeline stage; the CLI and batch driver find them here by name, importing lazily
so that validating a spec never imports torch-heavy code it does not need.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class TaskEntry:
    spec: str  # "module:Class" of the pydantic spec model
    runner: str  # "module:function" taking (spec_model, RunContext) -> TaskResult
    summary: str


TASKS: dict[str, TaskEntry] = {
    "lqr": TaskEntry(
        "lyapverify.spec.lqr:LQRSpec",
        "lyapverify.lqr:run",
        "discounted-LQR stability thresholds and (multi-step) LMI certificates (paper §3-4)",
    ),
    "verify": TaskEntry(
        "lyapverify.spec.verify:VerifySpec",
        "lyapverify.verifier:run",
        "prove the M-step condition by branch-and-bound and report the certified ROA",
    ),
    "synthesize": TaskEntry(
        "lyapverify.spec.synthesize:SynthesizeSpec",
        "lyapverify.synthesis:run",
        "jointly train a controller and certificate, then verify them (paper §6)",
    ),
    "rl-certify": TaskEntry(
        "lyapverify.spec.rl:RLCertifySpec",
        "lyapverify.rl.certify:run",
        "learn a generalized Lyapunov certificate for a fixed RL policy (paper §5)",
    ),
}


def task_names() -> list[str]:
    return sorted(TASKS)


@dataclass
class RunContext:
    """What the command line adds to a spec: where, on what, for how long."""

    spec_path: Path
    device: str = "cpu"
    seed: int | None = None  # overrides the spec's seed when given
    timeout: float | None = None  # seconds; overrides the spec's timeout when given
    json_out: Path | None = None
    out_dir: Path | None = None  # where figures and exports go
    resume: bool = False
    progress: bool = True  # tqdm bars on stderr
    force: bool = False  # a synthesize run may replace the files of an existing output.dir

    def artifact_dir(self) -> Path:
        """Folder for figures/exports: --out, else beside the JSON, else ./lyapverify_out/<spec>."""
        if self.out_dir is not None:
            d = self.out_dir
        elif self.json_out is not None:
            d = self.json_out.parent / (self.json_out.stem + "_artifacts")
        else:
            d = Path("lyapverify_out") / self.spec_path.stem
        d.mkdir(parents=True, exist_ok=True)
        return d


@dataclass
class TaskResult:
    """A runner's answer: the task-specific report keys and a terminal table."""

    report: dict[str, Any]  # must contain "status"
    table: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # in-process objects, not serialised
