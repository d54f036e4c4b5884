"""The ``verify`` task's spec: prove eq:verifier_condition and report the certified ROA.

.. code-block:: yaml

    task: verify
    system: {name: pendulum}               # or {name: pendulum, params: {u_max: 0.75}}
                                           # or {onnx: dynamics.onnx, x_eq: [0, 0], u_eq: [0],
                                           #     u_lower: [-6], u_upper: [6]}
    domain: {lower: [-12, -12], upper: [12, 12]}   # default: the system's domain
    controller: {onnx: controller.onnx}    # or {state_dict: ctrl.pt, hidden: [8, 8, 8]}
                                           # or {K: [[k1, k2]]}  (u = u* - K (x - x*), saturated)
    lyapunov: {onnx: lyapunov.onnx}        # or {type: quadratic, P: [[...]]}
                                           # or {type: quadratic | neural, state_dict: V.pt}
    condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
    rho: auto                              # or a positive number
    verifier: {method: crown, timeout: 600}
    roa: {samples: 1000000, trials: 10}
    seed: 0

Paths are relative to the spec file. Every section forbids unknown keys. ``verifier`` is
owned by the branch-and-bound stage (``lyapverify/bab/``, ``lyapverify/verifier.py``):
new verifier settings are added as fields of :class:`VerifierSpec`.
Shape checks of ONNX files against the system happen when the problem is built
(:func:`lyapverify.problem.problem_from_spec`), still before any work starts.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from lyapverify.spec.common import (
    Domain,
    FiniteFloat,
    Matrix,
    NonNegativeFloat,
    PositiveFloat,
    SpecPath,
    StrictModel,
    Vector,
    field_error,
)

SUM_SIGMA_SLACK = 1e-9  # (1/M) sum sigma >= 1 up to rounding of the spec's decimals


def _exactly_one(model: StrictModel, keys: tuple[str, ...], prefix: str = "") -> str:
    given = [k for k in keys if getattr(model, k) is not None]
    if len(given) != 1:
        what = "none" if not given else " and ".join(given)
        raise ValueError(f"{prefix}needs exactly one of {', '.join(keys)}; got {what}")
    return given[0]


class SystemSpec(StrictModel):
    """A built-in plant by name (with parameter overrides), or a user's ONNX plant."""

    name: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    onnx: SpecPath | None = None
    # ONNX plant only (defaults: zeros, no control limits):
    x_eq: Vector | None = None
    u_eq: Vector | None = None
    u_lower: list[float] | None = None
    u_upper: list[float] | None = None
    state_names: list[str] | None = None

    @model_validator(mode="after")
    def _check(self) -> SystemSpec:
        kind = _exactly_one(self, ("name", "onnx"))
        onnx_only = ("x_eq", "u_eq", "u_lower", "u_upper", "state_names")
        if kind == "name":
            for k in onnx_only:
                if getattr(self, k) is not None:
                    raise field_error(k, "only for an ONNX plant (system.onnx)")
            from lyapverify.errors import SpecError
            from lyapverify.systems import SYSTEMS, system_class

            if self.name not in SYSTEMS:
                raise field_error(
                    "name",
                    f"unknown system {self.name!r}; expected one of {', '.join(sorted(SYSTEMS))}",
                )
            try:
                system_class(self.name)(self.params)
            except SpecError as err:
                raise field_error("params", err.message) from None
        else:
            if self.params:
                raise field_error("params", "only for a built-in system (system.name)")
            for a, b in (("u_lower", "u_upper"),):
                lo, up = getattr(self, a), getattr(self, b)
                if lo is not None and up is not None:
                    if len(lo) != len(up):
                        raise field_error(b, f"expected {len(lo)} entries like {a}, got {len(up)}")
                    for i, (x, y) in enumerate(zip(lo, up, strict=True)):
                        if not x < y:
                            raise field_error(a, f"entry {i}: {x} must be below {b} {y}")
        return self

    def build(self):
        """The built-in system (ONNX plants are built by ``problem_from_spec``)."""
        from lyapverify.systems import system_class

        return system_class(self.name)(self.params)


class GuardSpec(StrictModel):
    """``{state: theta_dot, margin: 0.03}``: a :class:`lyapverify.nets.RateGuard` after the
    saturation, holding that rate state's next value ``margin`` inside X's limits (systems
    with a rate channel only: the quadrotor's theta_dot)."""

    state: str
    margin: NonNegativeFloat


class ControllerSpec(StrictModel):
    """``onnx`` (x -> u), or ``state_dict`` of a :class:`lyapverify.nets.Controller` /
    ``LinearController`` (``type: mlp | linear``), or an inline gain ``K`` [m, n]."""

    onnx: SpecPath | None = None
    state_dict: SpecPath | None = None
    K: Matrix | None = None
    type: Literal["mlp", "linear"] = "mlp"
    hidden: list[int] | None = None  # checked against the state dict
    activation: Literal["relu", "leaky_relu", "tanh"] = "leaky_relu"
    negative_slope: FiniteFloat = 0.01
    clamp: Literal["relu", "clip"] = "relu"
    guard: GuardSpec | None = None  # state_dict of an mlp only

    @model_validator(mode="after")
    def _check(self) -> ControllerSpec:
        _exactly_one(self, ("onnx", "state_dict", "K"))
        if self.guard is not None and (self.state_dict is None or self.type != "mlp"):
            raise field_error("guard", "only for a state_dict controller of type mlp")
        if self.hidden is not None and any(h < 1 for h in self.hidden):
            raise field_error("hidden", "widths must be positive")
        return self


class LyapunovSpec(StrictModel):
    """``onnx`` (x -> V), or ``type: quadratic`` with ``P`` or a ``state_dict`` (``R``, ``eps``),
    or ``type: neural`` with a ``state_dict`` (``phi.*``, ``R``, ``eps``)."""

    onnx: SpecPath | None = None
    type: Literal["quadratic", "neural"] | None = None
    P: Matrix | None = None
    state_dict: SpecPath | None = None
    hidden: list[int] | None = None
    activation: Literal["relu", "leaky_relu", "tanh"] = "leaky_relu"
    negative_slope: FiniteFloat = 0.01
    abs_form: Literal["relu", "abs"] = "relu"

    @model_validator(mode="after")
    def _check(self) -> LyapunovSpec:
        if self.onnx is not None:
            for k in ("type", "P", "state_dict"):
                if getattr(self, k) is not None:
                    raise field_error(k, "not allowed together with lyapunov.onnx")
            return self
        if self.type is None:
            raise ValueError("lyapunov needs onnx, or type: quadratic | neural")
        if self.type == "quadratic":
            _exactly_one(self, ("P", "state_dict"), "type quadratic ")
        elif self.state_dict is None:
            raise field_error("state_dict", "required for a neural lyapunov")
        elif self.P is not None:
            raise field_error("P", "only for a quadratic lyapunov")
        if self.P is not None:
            P = np.asarray(self.P, dtype=np.float64)
            if P.shape[0] != P.shape[1]:
                raise field_error("P", f"expected a square matrix, got {P.shape[0]}x{P.shape[1]}")
            if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12):
                raise field_error("P", "must be symmetric")
            if np.linalg.eigvalsh(P).min() <= 0:
                raise field_error("P", "must be positive definite")
        return self


class ConditionSpec(StrictModel):
    """eq:verifier_condition: M steps, constant weights sigma, decay alpha; the excluded box
    max_i |x_i - x*_i| < origin_box and the slack ``tolerance`` on the decrease and box rows."""

    M: int
    sigma: list[FiniteFloat] | None = None  # default: all ones
    alpha: FiniteFloat = 0.001
    origin_box: NonNegativeFloat = 0.0
    tolerance: NonNegativeFloat = 0.0

    @field_validator("M")
    @classmethod
    def _m(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"must be at least 1, got {v}")
        return v

    @field_validator("alpha")
    @classmethod
    def _alpha(cls, v: float) -> float:
        if not 0.0 <= v < 1.0:
            raise ValueError(f"must lie in [0, 1), got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> ConditionSpec:
        if self.sigma is None:
            self.sigma = [1.0] * self.M
            return self
        if len(self.sigma) != self.M:
            raise field_error("sigma", f"expected M={self.M} entries, got {len(self.sigma)}")
        for i, s in enumerate(self.sigma):
            if s < 0:
                raise field_error("sigma", f"entry {i} is negative ({s}); weights must be >= 0")
        total = float(sum(self.sigma))
        if total < self.M - SUM_SIGMA_SLACK:
            raise field_error(
                "sigma",
                f"sum is {total:g} < M={self.M}; eq:weights_condition needs (1/M) sum sigma_i >= 1",
            )
        return self


class VerifierSpec(StrictModel):
    """Branch-and-bound settings. Owned by the BaB stage: add new settings here as fields.

    The verifier's defaults are written here only: :class:`lyapverify.bab.BaBConfig` takes
    the default of every setting it shares with this section from these fields."""

    method: Literal["ibp", "crown", "alpha-crown"] = "crown"
    timeout: PositiveFloat = 600.0  # seconds; the CLI's --timeout overrides it
    batch_size: int = 4096  # boxes per bound call
    dtype: Literal["float32", "float64"] = "float32"
    pgd_starts: int = 4096  # PGD falsifier before the search
    pgd_steps: int = 50
    # -- branch-and-bound (lyapverify/bab/) --
    presplit: int = 256  # the root region is cut into about this many boxes
    min_frontier: int = 1024  # small frontiers: split into 2^d children to fill a batch
    max_split_dims: int = 4  # at most 2^max_split_dims children per box and iteration
    split: Literal["sensitivity", "width"] = "sensitivity"  # split-dimension heuristic
    parent_bounds: bool = False  # children reuse the parent's intermediate bounds (no gain)
    attack_interval: int = 8  # PGD on the worst open boxes every N iterations (0: off)
    attack_boxes: int = 64
    attack_steps: int = 10
    attack_restarts: int = 2
    fp32_margin: NonNegativeFloat = 1e-3  # relative margin a float32-proven box needs
    fp64_margin: NonNegativeFloat = 1e-12  # ... and a float64-proven box
    fp64_batch: int = 256  # the float64 queue runs once this many boxes wait in it
    max_frontier: int = 2_000_000  # open boxes at most (beyond: stop with unknown)
    checkpoint_interval: NonNegativeFloat = 30.0  # seconds between checkpoints (0: always)
    rho_rtol: PositiveFloat = 0.01  # rho: auto stops when (hi - lo) <= rho_rtol * hi
    sample_check: int = 10_000  # float64 samples re-checked after a proof (0: off)
    threads: int = 1  # torch CPU threads of `lyapverify run` (OpenMP spinning hurts shared CPUs)
    # exact-V bounds when V is quadratic: auto (with conditional rows over box ∩ {V <= rho}),
    # bounds (exact-V bounds only), off
    quadratic: Literal["auto", "bounds", "off"] = "auto"
    # where the exact-V bounds take the states' linear bounds from: graph (the condition graph's
    # own CROWN pass, no second pass over the states graph) | float64 (only from its float64
    # passes) | states (the float64 states graph) | auto (float64 for a linear controller,
    # else graph)
    quadratic_lines: Literal["auto", "graph", "float64", "states"] = "auto"
    # selective alpha-CROWN (method crown): boxes CROWN leaves open within alpha_gap (relative
    # decrease gap, bab.decrease_gap) of proven get alpha_iterations of alpha-CROWN (0: off)
    alpha_gap: NonNegativeFloat = 0.0
    alpha_iterations: int = 20

    @field_validator(
        "batch_size",
        "pgd_starts",
        "pgd_steps",
        "presplit",
        "min_frontier",
        "max_split_dims",
        "attack_boxes",
        "attack_steps",
        "attack_restarts",
        "max_frontier",
        "threads",
        "fp64_batch",
        "alpha_iterations",
    )
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"must be at least 1, got {v}")
        return v

    @field_validator("quadratic", mode="before")
    @classmethod
    def _yaml_off(cls, v: Any) -> Any:
        """YAML reads a bare ``off`` as False (and ``on`` as True)."""
        if v is False:
            return "off"
        if v is True:
            return "auto"
        return v

    @field_validator("attack_interval", "sample_check")
    @classmethod
    def _non_negative(cls, v: int) -> int:
        if v < 0:
            raise ValueError(f"must be at least 0, got {v}")
        return v

    @field_validator("max_split_dims")
    @classmethod
    def _split_dims(cls, v: int) -> int:
        if v > 8:
            raise ValueError(f"must be at most 8 (2^8 children per box), got {v}")
        return v


class RoaSpec(StrictModel):
    """Monte Carlo volume of {x in X : V(x) <= rho}: ``samples`` points x ``trials`` seeds."""

    samples: int = 1_000_000
    trials: int = 10
    plot: bool = True  # PNG of the certified set for 2-D systems
    trajectories: int = 8  # simulated closed-loop trajectories in the plot

    @field_validator("samples", "trials")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"must be at least 1, got {v}")
        return v


class VerifySpec(StrictModel):
    task: Literal["verify"] = "verify"
    system: SystemSpec
    domain: Domain | None = None  # default: the system's domain
    controller: ControllerSpec
    lyapunov: LyapunovSpec
    condition: ConditionSpec
    rho: Any = "auto"  # "auto" or a positive number (checked below)
    verifier: VerifierSpec = Field(default_factory=lambda: VerifierSpec())
    roa: RoaSpec = Field(default_factory=RoaSpec)
    seed: int = 0

    _spec_file: str = PrivateAttr(default="spec")

    @field_validator("rho", mode="before")
    @classmethod
    def _rho(cls, v: Any) -> Any:
        if v == "auto":
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"expected 'auto' or a positive number, got {v!r}")
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"must be positive or 'auto', got {v}")
        return float(v)

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> VerifySpec:
        self._spec_file = str((info.context or {}).get("spec_file", "spec"))
        if self.system.name is not None and self.domain is not None:
            n = int(self.system.build().n)
            for key in ("lower", "upper"):
                got = len(getattr(self.domain, key))
                if got != n:
                    raise field_error(
                        f"domain.{key}",
                        f"expected {n} entries (system {self.system.name} has {n} states), got {got}",
                    )
        if self.system.onnx is not None and self.domain is None:
            raise field_error("domain", "required for an ONNX plant (system.onnx)")
        if self.system.onnx is not None:
            _check_plant_shapes(self.system, self.domain)
        return self

    @property
    def spec_file(self) -> str:
        return self._spec_file

    @property
    def rho_value(self) -> float | None:
        """The given rho, or None for ``auto``."""
        return None if self.rho == "auto" else float(self.rho)


def _onnx_plant_widths(path: Any) -> tuple[int | None, int | None]:
    """The widths ``(n, m)`` an ONNX plant declares for its inputs ``x: [B, n]``,
    ``u: [B, m]``; None where it declares none, or when the file cannot be read (the plant
    loader reports that, naming the file)."""
    try:
        import onnx

        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 - any unreadable file is reported when it is loaded
        return None, None
    init = {t.name for t in model.graph.initializer}
    ins = [i for i in model.graph.input if i.name not in init]
    if len(ins) != 2:
        return None, None
    widths: list[int | None] = []
    for vi in ins:
        tt = vi.type.tensor_type
        dims = list(tt.shape.dim) if tt.HasField("shape") else []
        ok = len(dims) == 2 and dims[1].HasField("dim_value")
        widths.append(int(dims[1].dim_value) if ok else None)
    return widths[0], widths[1]


def _check_plant_shapes(system: SystemSpec, domain: Domain) -> None:
    """The lengths of an ONNX plant's spec fields: ``x_eq``, ``state_names`` and the
    ``domain`` against the plant's state width, ``u_eq``, ``u_lower``, ``u_upper`` against
    its control width. The widths come from the file where it declares them, else from the
    first spec field that gives one (``domain.lower`` for the states); a mismatch names the
    spec field, not the plant file."""
    n_file, m_file = _onnx_plant_widths(system.onnx)
    plant = Path(str(system.onnx)).name
    states = [
        ("domain.lower", domain.lower),
        ("domain.upper", domain.upper),
        ("system.x_eq", system.x_eq),
        ("system.state_names", system.state_names),
    ]
    controls = [
        ("system.u_eq", system.u_eq),
        ("system.u_lower", system.u_lower),
        ("system.u_upper", system.u_upper),
    ]
    for fields, width, what in ((states, n_file, "x"), (controls, m_file, "u")):
        given = [(k, v) for k, v in fields if v is not None]
        if width is not None:
            ref = f"the plant {plant} takes {what} [B, {width}]"
        elif given:
            width, ref = len(given[0][1]), f"like {given[0][0]}"
        for key, value in given:
            if len(value) != width:
                entries = "entry" if width == 1 else "entries"
                raise field_error(key, f"expected {width} {entries} ({ref}), got {len(value)}")


def case_dir_spec(
    case_dir: Any,
    M: int = 1,
    sigma: list[float] | None = None,
    rho: float | None = None,
    extra: str = "",
) -> str:
    """The YAML text of a ``verify`` spec for a case directory in the exchange layout of
    the external cases in ``tests/data/external`` (``case.json`` + ``dynamics.onnx``,
    ``controller.onnx``, ``lyapunov.onnx``), e.g. a pair trained by another group.
    ``case_dir`` is required (there is no default location); the spec's paths point into
    it. Tolerance 1e-6 as alpha-beta-CROWN uses; ``extra`` is appended verbatim (more
    top-level keys, e.g. ``"verifier: {timeout: 300}\\n"``)."""
    import json
    from pathlib import Path

    d = Path(case_dir)
    c = json.loads((d / "case.json").read_text())
    sigma = sigma or [1.0] * M
    rho = c["rho"] if rho is None else rho
    return (
        "task: verify\n"
        f"system: {{onnx: {d / 'dynamics.onnx'}, x_eq: {c['x_equilibrium']}, "
        f"u_eq: {c['u_equilibrium']}, u_lower: {c['u_lower']}, u_upper: {c['u_upper']}}}\n"
        f"domain: {{lower: {c['box_lower']}, upper: {c['box_upper']}}}\n"
        f"controller: {{onnx: {d / 'controller.onnx'}}}\n"
        f"lyapunov: {{onnx: {d / 'lyapunov.onnx'}}}\n"
        f"condition: {{M: {M}, sigma: {sigma}, alpha: {c['kappa']!r}, "
        f"origin_box: {c['origin_hole_half_width']!r}, tolerance: 1.0e-6}}\n"
        f"rho: {float(rho)!r}\n" + extra
    )
