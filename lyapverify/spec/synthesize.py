"""The ``synthesize`` task's spec: jointly train a controller and a generalized Lyapunov
certificate (paper §6), verify them, and write the models.

.. code-block:: yaml

    task: synthesize
    system: {name: pendulum}                 # a built-in system (and params overrides)
    domain: {lower: [-12, -12], upper: [12, 12]}   # default: the system's domain
    condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012}  # verified
    alpha_train: 0.01                        # kappa in the training losses (>= condition.alpha)
    controller: {hidden: [8, 8, 8]}          # default: Appendix F (LeakyReLU)
    lyapunov: {type: neural, hidden: [16, 16, 8], eps: 0.01}   # default: Appendix F
    init: {method: lqr, Q: [1, 1], R: [1]}   # or method: random
    train:
      method: certified                      # certified (CROWN bounds + PGD) | pgd (PGD only)
      steps: 2000                            # first round; later rounds: retrain_steps
      lr: 0.005
      size: {target: 0.95}                   # explicit target fraction of X inside {V <= rho}
      local: {weight: 0.0}                   # scale-free decrease near x* (LocalSpec)
    certified: {batch_boxes: 512, init_box_size: 1.5, split: {max_boxes: 100000}}
    rho: {mode: fixed, value: 1.0}           # or mode: boundary (Yang et al.'s multiplier)
    loop: {rounds: 4}                        # train -> verify -> add counterexamples -> grow rho
    certify: {max_boxes: 400000, time_limit: 600}
    verifier: {method: crown, timeout: 600}  # the formal verifier's settings (task verify)
    roa: {samples: 1000000, trials: 10}
    output: {dir: ../models/pendulum_M3, verify_spec: ../specs/pendulum_M3.yaml}
    seed: 0

Every section forbids unknown keys; a bad value is one line naming the field.
``condition`` and ``verifier``/``roa`` are the ``verify`` task's own sections.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from lyapverify.errors import SpecError
from lyapverify.spec.common import (
    Domain,
    FiniteFloat,
    Matrix,
    NonNegativeFloat,
    OutPath,
    PositiveFloat,
    StrictModel,
    field_error,
)
from lyapverify.spec.verify import ConditionSpec, GuardSpec, RoaSpec, SystemSpec, VerifierSpec


def _positive_int(v: int) -> int:
    if v < 1:
        raise ValueError(f"must be at least 1, got {v}")
    return v


class ControllerArch(StrictModel):
    """``u = sat(net(x) - net(x*) + u*)`` (lyapverify.nets.Controller)."""

    hidden: list[int] | None = None  # default: Appendix F for the system
    activation: Literal["relu", "leaky_relu", "tanh"] = "leaky_relu"
    negative_slope: FiniteFloat = 0.01
    clamp: Literal["relu", "clip"] = "relu"
    # lyapverify.nets.RateGuard, e.g. {state: theta_dot, margin: 0.03}
    guard: GuardSpec | None = None

    @field_validator("hidden")
    @classmethod
    def _hidden(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (len(v) == 0 or any(h < 1 for h in v)):
            raise ValueError("expected a non-empty list of positive widths")
        return v


class LyapunovArch(StrictModel):
    """``neural``: ``|phi(x) - phi(x*)| + ||(eps I + R^T R)(x - x*)||_1``;
    ``quadratic``: ``(x - x*)^T (eps I + R^T R)(x - x*)``."""

    type: Literal["neural", "quadratic"] | None = None  # default: Appendix F
    hidden: list[int] | None = None  # neural only; default [16, 16, 8]
    eps: PositiveFloat = 0.01
    R_rows: int | None = None  # default n + 1 (neural), n (quadratic)
    activation: Literal["relu", "leaky_relu", "tanh"] = "leaky_relu"
    negative_slope: FiniteFloat = 0.01

    @model_validator(mode="after")
    def _check(self) -> LyapunovArch:
        if self.hidden is not None:
            if self.type == "quadratic":
                raise field_error("hidden", "only for a neural lyapunov")
            if len(self.hidden) == 0 or any(h < 1 for h in self.hidden):
                raise field_error("hidden", "expected a non-empty list of positive widths")
        if self.R_rows is not None and self.R_rows < 1:
            raise field_error("R_rows", f"must be at least 1, got {self.R_rows}")
        return self


class InitSpec(StrictModel):
    """Initial networks: ``lqr`` (controller = the LQR gain exactly, V fitted to the Riccati
    quadratic scaled so that {V <= rho} is ``level`` x the largest sampled-clean level) or
    ``random`` (PyTorch's default initialisation). ``search_iters > 0`` first improves the
    gain by Nelder-Mead on the sampled volume of its own quadratic certificate's clean
    sublevel set (the M-step condition of this spec); the certificate is then the closed
    loop's Lyapunov matrix for ``Q + K^T R K``."""

    method: Literal["lqr", "random"] = "lqr"
    Q: list[FiniteFloat] | Matrix | None = None  # diagonal or matrix; default identity
    R: list[FiniteFloat] | Matrix | None = None
    K: Matrix | None = None  # use this gain instead of the LQR one
    noise: NonNegativeFloat = 0.01  # weights of the controller's unused units
    level: float = Field(0.9, gt=0, le=1)
    level_samples: int = 100_000
    search_iters: int = Field(0, ge=0)  # Nelder-Mead iterations over K (0: keep LQR / K)
    fit_steps: int = 1500  # Adam steps fitting a neural V to the quadratic

    @field_validator("level_samples", "fit_steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class DatasetSpec(StrictModel):
    samples: int = 16384  # uniform states of X minus the origin box
    capacity: int = 65536  # counterexample buffer (oldest dropped first)
    counterexample_share: float = Field(0.5, ge=0, le=1)  # of each batch, when there are any
    near_origin: float = Field(0.25, ge=0, le=1)  # share of samples at log-uniform distances

    @field_validator("samples", "capacity")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class PGDSpec(StrictModel):
    """``find_counterexamples`` every ``every`` steps; its points join the dataset."""

    every: int = 50
    starts: int = 4096
    steps: int = 30

    @field_validator("every", "starts", "steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class RegionSpec(StrictModel):
    """Candidates of the region loss: boundary samples and PGD minimisers of V on ∂X."""

    samples: int = 512
    pgd_steps: int = 10
    every: int = 50

    @field_validator("samples", "every")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class SizeSpec(StrictModel):
    """Explicit target for the fraction of X inside {V <= rho} (certified training)."""

    target: float = Field(0.9, ge=0, le=1)
    weight: NonNegativeFloat = 1.0
    samples: int = 4096

    @field_validator("samples")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class LocalSpec(StrictModel):
    """Scale-free decrease near x*. F and V both shrink like |x - x*|^2 there, so the
    absolute eq:stability_loss vanishes while the verifier still needs F < 0 at the hole's
    edge. ``linear`` (quadratic V = x^T P x only): ``weight * sum relu(eig(C^-1 G C^-T))``
    with ``G = (1/M) sum_i sigma_i (A^i)^T P A^i - (1 - alpha) P``, A the closed loop's
    Jacobian at each of ``points`` states near x* (its linear piece), P = C C^T (the
    linearisation of max F/V), averaged over the states; ``samples``: ``weight * mean
    relu(F(x) / V(x))`` on ``samples`` states with ``max_i |x_i - x*_i|`` uniform in
    ``radius`` x origin_box, drawn afresh each step; ``vertices`` (neural V): the same mean
    at the vertices of V's local unit ball ``{d : ||G d||_1 <= 1}`` (V = ||G (x - x*)||_1 near
    x*), where the linearised condition is worst, at three radii in ``radius`` x origin_box;
    ``auto``: linear for a quadratic V, vertices for a neural one. Training alpha
    throughout."""

    weight: NonNegativeFloat = 0.0
    mode: Literal["auto", "linear", "samples", "vertices"] = "auto"
    samples: int = 2048
    points: int = 16  # linear: states near x* whose Jacobians are used
    radius: tuple[PositiveFloat, PositiveFloat] = (1.0, 4.0)

    @field_validator("samples", "points")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)

    @model_validator(mode="after")
    def _check(self) -> LocalSpec:
        if self.radius[1] < self.radius[0]:
            raise field_error(
                "radius", f"expected [low, high] with low <= high, got {list(self.radius)}"
            )
        return self


class TrainSpec(StrictModel):
    method: Literal["certified", "pgd"] = "certified"
    steps: int = 2000  # first round
    retrain_steps: int = 500  # each later round
    lr: PositiveFloat = 5e-3
    lr_decay: float = Field(0.95, gt=0, le=1)
    lr_decay_every: int = 200
    grad_clip: PositiveFloat = 10.0
    batch: int = 1024  # dataset states per step
    c0: NonNegativeFloat = 1.0  # weight of H in eq:stability_loss
    c1: NonNegativeFloat = 0.0  # region loss
    c2: NonNegativeFloat = 0.0  # L1 regularisation
    point_weight: NonNegativeFloat = 1.0  # eq:stability_loss on D
    dataset: DatasetSpec = Field(default_factory=DatasetSpec)
    pgd: PGDSpec = Field(default_factory=PGDSpec)
    region: RegionSpec = Field(default_factory=RegionSpec)
    size: SizeSpec = Field(default_factory=SizeSpec)
    local: LocalSpec = Field(default_factory=LocalSpec)
    checkpoint_every: int = 100
    consolidate_steps: int = Field(100, ge=0)  # after each round: steps on the open boxes only
    time_limit: PositiveFloat | None = None  # seconds of training over all rounds

    @field_validator("steps", "lr_decay_every", "batch", "checkpoint_every")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)

    @field_validator("retrain_steps")
    @classmethod
    def _nonneg(cls, v: int) -> int:
        if v < 0:
            raise ValueError(f"must be at least 0, got {v}")
        return v


class SplitSpec(StrictModel):
    """Training-time input splitting of the boxes that are not yet proven."""

    start: int = 0  # first step that splits
    every: int = 1
    stop: int | None = None  # last step that splits (default: never stop)
    max_boxes: int = 100_000
    rule: Literal["best", "widest"] = "widest"  # best: bound both halves for every dimension

    @field_validator("every", "max_boxes")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class CertifiedSpec(StrictModel):
    """CT-BaB-style certified training on CROWN bounds of the unrolled M-step condition."""

    method: Literal["ibp", "crown", "alpha-crown"] = "crown"
    batch_boxes: int = 512
    weight: NonNegativeFloat = 1.0  # the box loss
    init_box_size: PositiveFloat | list[PositiveFloat] = 1.0
    hard_share: float = Field(0.5, ge=0, le=1)  # of each batch from boxes not yet proven
    scale_min: PositiveFloat = 1e-8  # F is normalised by clamp(V(centre), scale_min rho, rho)
    split: SplitSpec = Field(default_factory=SplitSpec)

    @field_validator("batch_boxes")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class RhoSpec(StrictModel):
    """The level rho: ``fixed`` at ``value`` (V's scale is learned; CT-BaB) or ``boundary``
    (``multiplier x min V`` over boundary candidates, differentiable; Yang et al.).
    After each round the verifier grows rho by ``growth`` and bisects ``bisect`` times."""

    mode: Literal["fixed", "boundary"] = "fixed"
    value: PositiveFloat = 1.0
    boundary_multiplier: PositiveFloat = 2.0
    growth: float = Field(1.1, gt=1)
    bisect: int = Field(3, ge=0)
    max_probes: int = Field(12, ge=1)
    min_fraction: float = Field(0.5, gt=0, le=1)  # shrink rho at most to this x the training level
    target_step: NonNegativeFloat = 0.01  # raise the size target by this after a proof
    target_max: float = Field(0.99, ge=0, le=1)


class LoopSpec(StrictModel):
    """train -> verify at rho -> add counterexamples -> retrain -> grow rho, for at most
    ``rounds`` rounds, until the certified volume grows by less than ``tol`` (relative)."""

    rounds: int = 4
    tol: NonNegativeFloat = 0.002
    patience: int = 1  # rounds without growth before stopping

    @field_validator("rounds", "patience")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class CertifySpec(StrictModel):
    """The check after each round. ``backend: verifier``: the project's verifier
    (``lyapverify.verifier``, ``rho: auto``, within ``time_limit``; ``verifier_overrides`` are
    its ``verifier:`` settings); ``partition``: CROWN on every box of the training partition,
    split the unproven, PGD inside them (``verified`` only when every box of X minus the hole
    is proven); ``auto``: the verifier. ``formal``: the same choice for the final check of the
    exported models (``auto``: the verifier, the partition check if that stage fails)."""

    backend: Literal["auto", "partition", "verifier"] = "auto"
    rho_rtol: PositiveFloat = 0.005
    verifier_overrides: dict[str, Any] = Field(default_factory=dict)
    method: Literal["ibp", "crown", "alpha-crown"] = "crown"
    max_boxes: int = 400_000
    time_limit: PositiveFloat = 600.0
    batch_boxes: int = 4096
    pgd_steps: int = 10
    rule: Literal["best", "widest"] = "best"
    formal: Literal["auto", "partition", "verifier"] = (
        "auto"  # final check (auto: verifier, partition check if it fails)
    )

    @field_validator("max_boxes", "batch_boxes", "pgd_steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class OutputSpec(StrictModel):
    dir: OutPath  # controller.{pt,onnx}, lyapunov.{pt,onnx}, meta.json
    verify_spec: OutPath | None = None  # write the task-verify spec of the models here
    overwrite: bool = False  # False: refuse to replace models that certify a larger ROA


class SynthesizeSpec(StrictModel):
    task: Literal["synthesize"] = "synthesize"
    system: SystemSpec
    domain: Domain | None = None
    condition: ConditionSpec
    alpha_train: FiniteFloat | None = None  # default: 10 x condition.alpha (at most 0.1)
    controller: ControllerArch = Field(default_factory=ControllerArch)
    lyapunov: LyapunovArch = Field(default_factory=LyapunovArch)
    init: InitSpec = Field(default_factory=InitSpec)
    train: TrainSpec = Field(default_factory=TrainSpec)
    certified: CertifiedSpec = Field(default_factory=CertifiedSpec)
    rho: RhoSpec = Field(default_factory=RhoSpec)
    loop: LoopSpec = Field(default_factory=LoopSpec)
    certify: CertifySpec = Field(default_factory=CertifySpec)
    verifier: VerifierSpec = Field(default_factory=lambda: VerifierSpec())
    roa: RoaSpec = Field(default_factory=RoaSpec)
    output: OutputSpec
    seed: int = 0
    timeout: PositiveFloat | None = None  # seconds for the whole job (CLI --timeout overrides)
    threads: int | None = Field(1, ge=1)
    dtype: Literal["float32", "float64"] = "float32"

    _spec_file: str = PrivateAttr(default="spec")

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> SynthesizeSpec:
        self._spec_file = str((info.context or {}).get("spec_file", "spec"))
        if self.system.name is None:
            raise field_error("system.onnx", "synthesis needs a built-in system (system.name)")
        system = self.system.build()
        n, m = int(system.n), int(system.m)
        if self.domain is not None:
            for key in ("lower", "upper"):
                got = len(getattr(self.domain, key))
                if got != n:
                    raise field_error(
                        f"domain.{key}",
                        f"expected {n} entries (system {self.system.name} has {n} states), got {got}",
                    )
        a = self.alpha_value_train
        if not (self.condition.alpha <= a < 1.0):
            raise field_error(
                "alpha_train",
                f"must lie in [condition.alpha={self.condition.alpha:g}, 1), got {a:g}",
            )
        self._check_arch(system)
        self._check_init(n, m)
        if (
            isinstance(self.certified.init_box_size, list)
            and len(self.certified.init_box_size) != n
        ):
            raise field_error(
                "certified.init_box_size",
                f"expected {n} entries (one per state), got {len(self.certified.init_box_size)}",
            )
        return self

    def _check_arch(self, system: Any) -> None:
        from lyapverify.nets import APPENDIX_F_CONTROLLER, APPENDIX_F_LYAPUNOV

        name = self.system.name
        if self.controller.hidden is None and name not in APPENDIX_F_CONTROLLER:
            raise field_error(
                "controller.hidden", f"required: Appendix F has no controller for {name!r}"
            )
        if self.lyapunov.type is None and name not in APPENDIX_F_LYAPUNOV:
            raise field_error(
                "lyapunov.type", f"required: Appendix F has no certificate for {name!r}"
            )
        if self.init.method == "lqr":
            hidden = self.controller_hidden
            if self.controller.activation not in ("relu", "leaky_relu"):
                raise field_error(
                    "init.method", "lqr initialisation needs a relu or leaky_relu controller"
                )
            if min(hidden) < 2 * int(system.m):
                raise field_error(
                    "controller.hidden",
                    f"lqr initialisation needs widths >= 2 m = {2 * int(system.m)}, got {hidden}",
                )
        if self.controller.guard is not None:  # the rate channel and margin, before any work
            from lyapverify.nets import rate_guard

            g = self.controller.guard
            try:
                rate_guard(system, g.state, g.margin)
            except SpecError as e:  # re-raised as the field's error of this spec
                raise field_error(e.where or "controller.guard", e.message) from None
        need = {"linear": "quadratic", "vertices": "neural"}.get(self.train.local.mode)
        if need is not None and self.lyapunov_type != need:
            raise field_error(
                "train.local.mode",
                f"{self.train.local.mode} needs a {need} lyapunov, got {self.lyapunov_type}",
            )

    def _check_init(self, n: int, m: int) -> None:
        import numpy as np

        for key, dim in (("Q", n), ("R", m)):
            v = getattr(self.init, key)
            if v is None:
                continue
            arr = np.asarray(v, dtype=float)
            if arr.ndim == 1:
                if arr.shape[0] != dim:
                    raise field_error(
                        f"init.{key}", f"expected {dim} diagonal entries, got {arr.shape[0]}"
                    )
                if (arr < 0).any() or (key == "R" and (arr <= 0).any()):
                    raise field_error(f"init.{key}", "diagonal entries must be positive")
            else:
                if arr.shape != (dim, dim):
                    raise field_error(
                        f"init.{key}",
                        f"expected a {dim}x{dim} matrix, got {arr.shape[0]}x{arr.shape[1]}",
                    )
                if not np.allclose(arr, arr.T) or np.linalg.eigvalsh(arr).min() < (
                    1e-12 if key == "R" else -1e-12
                ):
                    raise field_error(
                        f"init.{key}",
                        "must be symmetric positive "
                        + ("definite" if key == "R" else "semidefinite"),
                    )
        if self.init.K is not None:
            K = np.asarray(self.init.K, dtype=float)
            if K.shape != (m, n):
                raise field_error(
                    "init.K",
                    f"expected a [{m}, {n}] matrix (controls x states), got {K.shape[0]}x{K.shape[1]}",
                )

    # -- resolved values ---------------------------------------------------------------
    @property
    def spec_file(self) -> str:
        return self._spec_file

    @property
    def alpha_value_train(self) -> float:
        if self.alpha_train is not None:
            return float(self.alpha_train)
        return float(min(10.0 * self.condition.alpha, 0.1)) if self.condition.alpha > 0 else 0.01

    @property
    def controller_hidden(self) -> list[int]:
        from lyapverify.nets import APPENDIX_F_CONTROLLER

        if self.controller.hidden is not None:
            return list(self.controller.hidden)
        return list(APPENDIX_F_CONTROLLER[self.system.name])

    @property
    def lyapunov_type(self) -> str:
        from lyapverify.nets import APPENDIX_F_LYAPUNOV

        if self.lyapunov.type is not None:
            return self.lyapunov.type
        return APPENDIX_F_LYAPUNOV[self.system.name][0]

    @property
    def lyapunov_hidden(self) -> list[int] | None:
        if self.lyapunov_type != "neural":
            return None
        return list(self.lyapunov.hidden or (16, 16, 8))

    @property
    def sigma(self) -> tuple[float, ...]:
        return tuple(float(s) for s in self.condition.sigma)

    @property
    def total_timeout(self) -> float:
        return math.inf if self.timeout is None else float(self.timeout)
