"""The ``rl-certify`` task's spec: learn a generalized Lyapunov certificate for a fixed RL
policy and evaluate it (paper §5: Tables 1–2, Figures 3–5).

.. code-block:: yaml

    task: rl-certify
    env: pendulum                      # pendulum (Gymnasium Pendulum-v1) | cartpole (DMC swing-up)
    system_params: {}                  # overrides of the system's parameters
    policy:
      algo: ppo                        # ppo | sac (SB3 zip) | onnx | callable
      file: ../models/rl/pendulum_ppo.zip            # ppo | sac
      # onnx:     {algo: onnx, policy: pi.onnx, value: J.onnx}   (obs -> action, obs -> J)
      # callable: {algo: callable, factory: "my_pkg.agent:make_policy"}
    M: 15
    alpha: 0.02
    beta: 0.01
    delta: 0.05                        # excluded ball around the origin (default 0.05; cartpole 0.5)
    baseline_M: 1                      # one-step baseline trained the same way (null: none)
    train: {recipe: paper,             # paper (default: Appendix D exactly) | robust
            n_train: 20000, epochs: 1000, batch_size: 256, lr: 5.0e-4,
            plateau_factor: 0.5, plateau_patience: 500, grad_clip: 5.0, width: 64, depth: 3}
    # recipe: robust adds margin: 0.01, resample_every: 1, mine_every: 10, mine_pool: 100000,
    #   mine_keep: 2000, mine_local: 4, mine_local_scale: 0.01 (robust only)
    certificate: null                  # a stored certificate (.pt) to evaluate instead of training
    n_test: 10000
    equilibrium: {steps: 1000, tail: 100}
    figures: true
    exports: true
    threads: 1                         # torch CPU threads (null: torch's default)
    formal: null                       # or {budget_s: 600, method: crown-forward, min_width: 1.0e-4,
                                       #     batch_size: 2048, presplit: 1024, check_samples: 20000}
    seed: 0

Paths are relative to the spec file. Whether a policy file loads, and whether its
observation size matches the environment, is checked when the job starts (exit 2).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from lyapverify.spec.common import (
    NonNegativeFloat,
    PositiveFloat,
    SpecPath,
    StrictModel,
    field_error,
)

ENV_SYSTEMS = {"pendulum": "gym_pendulum", "cartpole": "cartpole"}
DEFAULT_DELTA = {"pendulum": 0.05, "cartpole": 0.5}  # Appendix D


class PolicySpec(StrictModel):
    algo: Literal["ppo", "sac", "onnx", "callable"]
    file: SpecPath | None = None  # ppo | sac
    policy: SpecPath | None = None  # onnx: obs -> action
    value: SpecPath | None = None  # onnx: obs -> J
    factory: str | None = None  # callable: "module:function"

    @model_validator(mode="after")
    def _check(self) -> PolicySpec:
        need = {
            "ppo": ("file",),
            "sac": ("file",),
            "onnx": ("policy", "value"),
            "callable": ("factory",),
        }[self.algo]
        for k in ("file", "policy", "value", "factory"):
            given = getattr(self, k) is not None
            if k in need and not given:
                raise field_error(k, f"required for algo {self.algo!r}")
            if k not in need and given:
                raise field_error(k, f"not used with algo {self.algo!r}")
        return self


class TrainSpec(StrictModel):
    """Training of φ and σ. ``recipe: paper`` (default) is eq:training_loss over ``n_train``
    fixed rollouts (Appendix D exactly); ``recipe: robust`` keeps Appendix D's loss and
    optimiser but draws ``n_train`` fresh states every ``resample_every`` epochs, trains with
    ReLU(F + margin·V) and mines the ``mine_keep`` worst of ``mine_pool`` fresh states every
    ``mine_every`` epochs (all from the training seed, never the test seed)."""

    recipe: Literal["paper", "robust"] = "paper"
    n_train: int = Field(20000, ge=1)
    epochs: int = Field(1000, ge=0)
    batch_size: int = Field(256, ge=1)
    lr: PositiveFloat = 5e-4
    plateau_factor: float = Field(0.5, gt=0, lt=1)
    plateau_patience: int = Field(500, ge=0)
    grad_clip: PositiveFloat = 5.0
    width: int = Field(64, ge=1)
    depth: int = Field(3, ge=1)
    checkpoint_every: int = Field(25, ge=1)
    margin: NonNegativeFloat = 0.01
    resample_every: int = Field(1, ge=1)
    mine_every: int = Field(10, ge=0)
    mine_pool: int = Field(100_000, ge=1)
    mine_keep: int = Field(2000, ge=0)
    mine_local: int = Field(4, ge=0)
    mine_local_scale: PositiveFloat = 0.01

    @model_validator(mode="after")
    def _check(self) -> TrainSpec:
        if self.recipe == "paper":
            for k in ROBUST_ONLY:
                if k in self.model_fields_set:
                    raise field_error(k, "only used with recipe: robust")
        return self


ROBUST_ONLY = (
    "margin",
    "resample_every",
    "mine_every",
    "mine_pool",
    "mine_keep",
    "mine_local",
    "mine_local_scale",
)


class FormalSpec(StrictModel):
    """Formal proof of F <= 0 (lyapverify.rl.formal): branch and bound on the exported M-step
    graph (σ's softmax inside) over X minus the open box max_i |x_i| < delta."""

    budget_s: PositiveFloat = 600.0
    method: Literal["crown-forward", "crown", "alpha-crown", "ibp"] = "crown-forward"
    batch_size: int = Field(2048, ge=1)
    presplit: int = Field(1024, ge=1)
    min_width: float = Field(1e-4, ge=0, lt=1)  # fraction of X's width per dimension
    dtype: Literal["float32", "float64"] = "float32"
    attack_interval: int = Field(8, ge=0)
    check_samples: int = Field(20000, ge=0)  # re-simulated states inside the proven boxes
    max_counterexamples: int = Field(100, ge=1)


class EquilibriumSpec(StrictModel):
    steps: int = Field(1000, ge=1)
    tail: int = Field(100, ge=1)

    @model_validator(mode="after")
    def _check(self) -> EquilibriumSpec:
        if self.tail > self.steps:
            raise field_error("tail", f"must be at most steps ({self.steps}), got {self.tail}")
        return self


class RLCertifySpec(StrictModel):
    task: Literal["rl-certify"]
    env: Literal["pendulum", "cartpole"]
    system_params: dict[str, Any] = Field(default_factory=dict)
    policy: PolicySpec
    M: int = 15
    alpha: float = Field(0.02, gt=0, lt=1)
    beta: PositiveFloat = 0.01
    delta: NonNegativeFloat | None = None  # default: Appendix D's 0.05 (pendulum), 0.5 (cartpole)
    baseline_M: int | None = 1
    train: TrainSpec = Field(default_factory=TrainSpec)
    certificate: SpecPath | None = None
    n_test: int = Field(10000, ge=1)
    test_chunk: int = Field(50000, ge=1)
    equilibrium: EquilibriumSpec = Field(default_factory=EquilibriumSpec)
    formal: FormalSpec | None = None  # prove F <= 0 on the state space (beyond the paper)
    figures: bool = True
    exports: bool = True
    trajectories: int = Field(6, ge=1)  # initial states in Figure 3
    figure_grid: int = Field(121, ge=2)  # points per axis in Figures 4-5
    dtype: Literal["float32", "float64"] = "float32"
    seed: int = 0
    threads: int | None = Field(1, ge=1)  # torch CPU threads for this job (null: leave as is)
    timeout: PositiveFloat | None = None  # seconds; accepted for uniformity, not enforced

    @model_validator(mode="after")
    def _check(self) -> RLCertifySpec:
        if self.delta is None:
            self.delta = DEFAULT_DELTA[self.env]
        if self.M < 1:
            raise field_error("M", f"must be at least 1, got {self.M}")
        if self.baseline_M is not None and self.baseline_M < 1:
            raise field_error("baseline_M", f"must be at least 1, got {self.baseline_M}")
        from lyapverify.systems import system_class

        cls = system_class(ENV_SYSTEMS[self.env])
        unknown = sorted(set(self.system_params) - set(cls.defaults))
        if unknown:
            raise field_error(
                "system_params",
                f"unknown parameter {unknown[0]!r}; expected one of {', '.join(sorted(cls.defaults))}",
            )
        return self

    @property
    def system_name(self) -> str:
        return ENV_SYSTEMS[self.env]
