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
                                             # | volume_pgd (the volume_pgd: section below)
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
    output: {dir: ../lyapverify_out/pendulum_M3}   # a fresh folder (lyapverify run --force)
    seed: 0

``train.method: volume_pgd`` (one hidden layer, quadratic V, lqr init) trains in stages:

.. code-block:: yaml

    volume_pgd:
      start: {M: 1, level: verified, clip: [theta_dot]}   # the LQR pair, V = x^T P x / level
      stages:                                # in order; the last one with condition.M
        - {M: 3, steps: 6000}
        - {M: 1, steps: 2000, lr: 0.0005, guard: {state: theta_dot, margin: 0.01},
           witness: {levels: [1.08, 1.07], by: verifier, timeout: 2400}}
      rho: [1.0, 0.98]                       # proven in turn; the first proven is written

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


# --------------------------------------------------------------------------------------
# train.method volume_pgd (lyapverify/synthesis/volume_pgd.py)
# --------------------------------------------------------------------------------------
# eq:verifier_condition's weights of §6's grid search, for stages whose M is not the spec's
SECTION6_SIGMA = {1: (1.0,), 2: (0.4, 1.6), 3: (0.3, 1.5, 1.2)}


class VolumeStartSpec(StrictModel):
    """The start pair of the first stage: the LQR gain of ``init`` (its gain search run for
    the ``M``-step condition with §6's sigma) held exactly over X by biased LeakyReLU pairs,
    and its closed-loop quadratic ``x^T P x / level``. ``level: verified`` proves the
    saturated linear pair with the project's verifier (``rho: auto``, ``timeout`` seconds,
    the spec's alpha and origin box, sigma of ``M``) and takes that level rounded down to 4
    significant digits; a number is the level itself. ``clip``: states whose next value two
    free units of the controller start clipping ``clip_margin`` inside X (rate limits)."""

    M: int = 1
    level: str | float = "verified"  # "verified" or a positive number
    timeout: PositiveFloat = 900.0
    bias: PositiveFloat = 1.0  # pair bias, x max_X |K x|: no kink of the pairs inside X at >= 1
    clip: list[str] = Field(default_factory=list)
    clip_margin: NonNegativeFloat = 0.1

    @field_validator("M")
    @classmethod
    def _m(cls, v: int) -> int:
        if v not in SECTION6_SIGMA:
            raise ValueError(f"expected one of {sorted(SECTION6_SIGMA)}, got {v}")
        return v

    @field_validator("level", mode="before")
    @classmethod
    def _level(cls, v: Any) -> str | float:
        if v == "verified":
            return v
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or v <= 0:
            raise ValueError(f"expected 'verified' or a positive number, got {v!r}")
        return float(v)


class VolumePGDSearch(StrictModel):
    """Sign-gradient PGD inside training: ``starts`` x ``steps`` every ``every`` steps."""

    every: int = 10
    starts: int = 4096
    steps: int = 20

    @field_validator("every", "starts", "steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class VolumeSelectSpec(StrictModel):
    """Every ``every`` steps: ``samples`` uniform states and a ``pgd_starts`` x ``pgd_steps``
    PGD give the sampled clean level; the pair with the largest sampled volume below it is
    kept (from step ``select_from`` of the stage on)."""

    every: int = 100
    samples: int = 400_000
    pgd_starts: int = 16384
    pgd_steps: int = 60

    @field_validator("every", "samples", "pgd_starts", "pgd_steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class VolumeAttackSpec(StrictModel):
    """The verifier's own attack (``lyapverify.attack.find_counterexamples``) that lowers the
    selection's level (``level: exact``): ``starts`` x ``steps``, a ``face_starts`` share on
    X's faces, ``rounds`` times."""

    starts: int = 4096
    steps: int = 50
    face_starts: float = Field(0.125, ge=0, le=1)
    rounds: int = 2

    @field_validator("starts", "steps", "rounds")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class PocketBound(StrictModel):
    """One state of a pocket box: ``state`` (name or index) confined to ``range``."""

    state: int | str
    range: tuple[FiniteFloat, FiniteFloat]


class WitnessSpec(StrictModel):
    """Before a stage trains: the stage's start pair (with the stage's guard) is checked at
    each of ``levels`` by ``by`` (``verifier``: ``lyapverify.verifier.verify`` within
    ``timeout`` seconds per level; ``attack``: ``find_counterexamples``, ``attack_starts`` x
    ``attack_steps``). Each counterexample found and its images under the plant's symmetries
    get a box of ``width`` x X's half widths; a ``share`` of every training PGD's starts lies
    in these boxes, and the selection attack searches them."""

    levels: list[PositiveFloat] = Field(min_length=1)
    by: Literal["verifier", "attack"] = "verifier"
    timeout: PositiveFloat = 1800.0
    attack_starts: int = 16384
    attack_steps: int = 100
    width: float = Field(0.05, gt=0, le=1)
    share: float = Field(0.25, ge=0, le=1)

    @field_validator("attack_starts", "attack_steps")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class VolumePGDStage(StrictModel):
    """One training stage (lyapverify/synthesis/volume_pgd.py has every term). A stage
    starts from the previous stage's kept pair (the first from ``volume_pgd.start``), V
    scaled by ``lyapunov_scale``, and trains with the ``M``-step loss."""

    M: int
    sigma: list[PositiveFloat] | None = None  # default: condition.sigma at its M, else §6's
    steps: int
    lr: PositiveFloat = 3e-3
    lr_decay: float = Field(0.7, gt=0, le=1)
    lr_decay_every: int = 1000
    target: float = Field(0.12, gt=0, le=1)  # volume target, fraction of X inside {V <= 1}
    volume_weight: NonNegativeFloat = 0.01  # initial lambda
    lambda_growth: float = Field(1.3, ge=1)  # x lambda per selection while clean
    stability_weight: NonNegativeFloat = 10.0
    local_weight: NonNegativeFloat = 100.0
    local_rate: NonNegativeFloat = 0.02  # contraction of the linearisation at x*
    face_weight: NonNegativeFloat = 10.0
    delta: NonNegativeFloat = 0.2  # training level 1 + delta
    face_delta: NonNegativeFloat = 0.05  # face levels held at 1 + face_delta
    exit_margin: NonNegativeFloat = 0.01  # half widths of X
    level: Literal["exact", "sampled"] = "exact"
    pgd_levels: Literal["spread", "top"] = "spread"
    pgd_low: PositiveFloat = 0.3  # spread: levels uniform in [pgd_low, 1 + delta]
    batch: int = 4096  # uniform states per step (and as many from the buffer D)
    buffer: int = 60_000
    volume_samples: int = 16384
    pgd: VolumePGDSearch = Field(default_factory=VolumePGDSearch)
    select: VolumeSelectSpec = Field(default_factory=VolumeSelectSpec)
    select_from: int = Field(0, ge=0)
    attack: VolumeAttackSpec = Field(default_factory=VolumeAttackSpec)
    pocket: list[PocketBound] = Field(default_factory=list)  # one box for the attack
    guard: GuardSpec | None = None  # rate guard while training
    lyapunov_scale: PositiveFloat = 1.0  # V -> c V at the start: its level 1/c becomes 1
    freeze_lyapunov: bool = False
    witness: WitnessSpec | None = None

    @field_validator("M", "steps", "lr_decay_every", "batch", "buffer", "volume_samples")
    @classmethod
    def _pos(cls, v: int) -> int:
        return _positive_int(v)


class VolumePGDSpec(StrictModel):
    """``train.method: volume_pgd``: ``stages`` run in order from ``start``; the last one
    trains with the spec's own condition (M and sigma). The kept pair is then proven at the
    first level of ``rho`` that the verifier proves (tried in order)."""

    start: VolumeStartSpec = Field(default_factory=VolumeStartSpec)
    stages: list[VolumePGDStage] = Field(min_length=1)
    rho: list[PositiveFloat] = Field(default_factory=lambda: [1.0], min_length=1)

    @field_validator("rho", mode="before")
    @classmethod
    def _rho(cls, v: Any) -> Any:
        return [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v

    @property
    def levels(self) -> list[float]:
        return [float(r) for r in self.rho]


class TrainSpec(StrictModel):
    method: Literal["certified", "pgd", "volume_pgd"] = "certified"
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
    """Where a certified pair goes. A run refuses (before any work) an existing non-empty
    ``dir`` or an existing ``verify_spec`` unless ``lyapverify run --force`` is given."""

    dir: OutPath  # controller.{pt,onnx}, lyapunov.{pt,onnx}, meta.json
    verify_spec: OutPath | None = None  # write the task-verify spec of the models here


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
    volume_pgd: VolumePGDSpec | None = None  # train.method volume_pgd only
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
        self._check_volume_pgd(system)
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

    def _check_volume_pgd(self, system: Any) -> None:
        vp = self.volume_pgd
        if self.train.method != "volume_pgd":
            if vp is not None:
                raise field_error("volume_pgd", "only for train.method volume_pgd")
            return
        if vp is None:
            raise field_error("volume_pgd", "required for train.method volume_pgd")
        if self.lyapunov_type != "quadratic":
            raise field_error("lyapunov.type", "train.method volume_pgd needs a quadratic V")
        if self.init.method != "lqr":
            raise field_error("init.method", "train.method volume_pgd starts from the lqr gain")
        hidden, m = self.controller_hidden, int(system.m)
        need = 2 * m + 2 * len(vp.start.clip)
        if len(hidden) != 1 or hidden[0] < need:
            raise field_error(
                "controller.hidden",
                f"train.method volume_pgd needs one hidden layer of width >= {need} (2 m for the "
                f"gain, 2 per volume_pgd.start.clip state), got {hidden}",
            )
        if self.controller.activation != "leaky_relu":
            raise field_error("controller.activation", "train.method volume_pgd needs leaky_relu")
        if self.dtype != "float32":
            raise field_error("dtype", "train.method volume_pgd trains in float32")
        self._check_clip(system, vp.start.clip)
        for i, st in enumerate(vp.stages):
            self._check_stage(system, i, st, last=i == len(vp.stages) - 1)

    def _check_clip(self, system: Any, names: list[str]) -> None:
        from lyapverify.synthesis.models import linearise

        _, B = linearise(system)
        for k, name in enumerate(names):
            if name not in system.state_names:
                raise field_error(
                    f"volume_pgd.start.clip[{k}]",
                    f"unknown state {name!r}; expected one of {', '.join(system.state_names)}",
                )
            j = list(system.state_names).index(name)
            if not float((B[j] ** 2).sum()) > 0:
                raise field_error(
                    f"volume_pgd.start.clip[{k}]", f"no control moves {name}'s next value at x*"
                )

    def _check_stage(self, system: Any, i: int, st: VolumePGDStage, last: bool) -> None:
        where = f"volume_pgd.stages[{i}]"
        c = self.condition
        if last and st.M != c.M:
            raise field_error(
                f"{where}.M", f"the last stage trains the spec's own M = {c.M}, got {st.M}"
            )
        if st.sigma is not None:
            if len(st.sigma) != st.M:
                raise field_error(
                    f"{where}.sigma", f"expected M={st.M} entries, got {len(st.sigma)}"
                )
            if st.M == c.M and [float(v) for v in st.sigma] != list(self.sigma):
                raise field_error(
                    f"{where}.sigma", f"at the spec's M = {c.M} the stage uses condition.sigma"
                )
        elif st.M != c.M and st.M not in SECTION6_SIGMA:
            raise field_error(f"{where}.sigma", f"required for M = {st.M} (no default weights)")
        if st.guard is not None:
            from lyapverify.nets import rate_guard

            try:
                rate_guard(system, st.guard.state, st.guard.margin, f"{where}.guard")
            except SpecError as e:
                raise field_error(e.where or f"{where}.guard", e.message) from None
        self._check_pocket(system, where, st.pocket)

    def _check_pocket(self, system: Any, where: str, pocket: list[PocketBound]) -> None:
        names = list(system.state_names)
        lo = self.domain.lower if self.domain is not None else system.domain_lower.tolist()
        up = self.domain.upper if self.domain is not None else system.domain_upper.tolist()
        seen: set[int] = set()
        for k, b in enumerate(pocket):
            f = f"{where}.pocket[{k}]"
            j = (
                b.state
                if isinstance(b.state, int)
                else (names.index(b.state) if b.state in names else -1)
            )
            if not 0 <= j < len(names):
                raise field_error(
                    f"{f}.state",
                    f"unknown state {b.state!r}; expected an index below {len(names)} or one of "
                    f"{', '.join(names)}",
                )
            if j in seen:
                raise field_error(f"{f}.state", f"state {names[j]} is bounded twice")
            seen.add(j)
            a, z = b.range
            if not float(lo[j]) <= a < z <= float(up[j]):
                raise field_error(
                    f"{f}.range",
                    f"expected [a, b] with {float(lo[j]):g} <= a < b <= {float(up[j]):g} "
                    f"({names[j]}'s range in X), got {[a, z]}",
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

    def stage_sigma(self, stage: VolumePGDStage) -> tuple[float, ...]:
        """The weights a ``volume_pgd`` stage trains with: its own, condition.sigma at the
        spec's M, else the §6 weights of its M."""
        if stage.sigma is not None:
            return tuple(float(v) for v in stage.sigma)
        if stage.M == self.condition.M:
            return self.sigma
        return SECTION6_SIGMA[stage.M]

    @property
    def total_timeout(self) -> float:
        return math.inf if self.timeout is None else float(self.timeout)
