"""A verification problem: plant, controller, certificate, and the M-step condition.

:class:`VerificationProblem` holds everything eq:verifier_condition needs;
:func:`problem_from_spec` builds one from a validated :class:`VerifySpec`, checking every
model file against the system (one-line :class:`ModelError` / :class:`SpecError`) and
refusing an equilibrium that is not one (:func:`check_plant_equilibrium`,
:func:`check_controller_equilibrium`), all before any work starts.
:meth:`VerificationProblem.condition_module` gives the graph the verifier proves.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lyapverify.errors import ModelError, SpecError
from lyapverify.systems.base import System
from lyapverify.unroll import UnrolledCondition


@dataclass
class VerificationProblem:
    """eq:verifier_condition on ``[lower, upper]`` minus the open box
    ``max_i |x_i - x*_i| < origin_box``.

    ``rho=None`` means "to be found" (spec ``rho: auto``). ``notes`` collects facts worth
    reporting (e.g. a user's V that is not 0 at the equilibrium).
    """

    system: System
    controller: nn.Module
    lyapunov: nn.Module
    M: int
    sigma: tuple[float, ...]
    alpha: float
    lower: torch.Tensor  # [n]
    upper: torch.Tensor  # [n]
    origin_box: float = 0.0
    tolerance: float = 0.0
    rho: float | None = None
    notes: list[str] = field(default_factory=list)

    # -- facts --------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.lower.numel())

    @property
    def m(self) -> int:
        return self.system.m

    @property
    def x_eq(self) -> torch.Tensor:
        return self.system.x_eq

    @property
    def device(self) -> torch.device:
        return self.lower.device

    @property
    def dtype(self) -> torch.dtype:
        return self.lower.dtype

    @property
    def domain_volume(self) -> float:
        return float(torch.prod(self.upper.double() - self.lower.double()))

    def state_names(self) -> list[str]:
        names = list(getattr(self.system, "state_names", ()) or ())
        return names if len(names) == self.n else [f"x{i}" for i in range(self.n)]

    # -- graphs -------------------------------------------------------------------------
    def condition_module(self, rho: float | None = None) -> UnrolledCondition:
        """The unrolled graph ``x -> [-F, margins, V - rho]`` (``lyapverify.unroll``).

        ``rho`` defaults to the problem's; with neither, ``+inf`` (every point must satisfy
        the decrease side), to be set later with ``set_rho``.
        """
        r = self.rho if rho is None else rho
        cond = UnrolledCondition(
            self.system,
            self.controller,
            self.lyapunov,
            self.M,
            self.sigma,
            self.alpha,
            self.lower,
            self.upper,
            rho=math.inf if r is None else float(r),
            x_eq=self.x_eq,
        )
        return cond.to(device=self.device, dtype=self.dtype)

    def closed_loop(self) -> nn.Module:
        """``x: [B, n] -> f(x, pi(x)): [B, n]``."""
        return ClosedLoop(self.system, self.controller)

    def region_boxes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """X minus the open origin box as at most 2n boxes: ``(lows [R, n], ups [R, n])``."""
        return domain_minus_hole(self.lower, self.upper, self.origin_box, self.x_eq)

    def to(self, device: Any = None, dtype: torch.dtype | None = None) -> VerificationProblem:
        """A copy on ``device`` / in ``dtype`` (modules are deep-copied; self is unchanged)."""
        mods = copy.deepcopy((self.system, self.controller, self.lyapunov))
        mods = tuple(
            m.to(device=device, dtype=dtype) if dtype is not None else m.to(device) for m in mods
        )
        kw: dict[str, Any] = {"device": device}
        if dtype is not None:
            kw["dtype"] = dtype
        return replace(
            self,
            system=mods[0],
            controller=mods[1],
            lyapunov=mods[2],
            lower=self.lower.to(**kw),
            upper=self.upper.to(**kw),
            notes=list(self.notes),
        )

    def with_rho(self, rho: float | None) -> VerificationProblem:
        return replace(self, rho=rho)

    def describe(self) -> dict[str, Any]:
        """JSON-safe summary for the report (what exactly is being proven)."""
        return {
            "system": self.system.describe(),
            "condition": {"M": self.M, "sigma": list(self.sigma), "alpha": self.alpha},
            "domain": {"lower": self.lower.tolist(), "upper": self.upper.tolist()},
            "origin_box": self.origin_box,
            "excluded": (
                f"max_i |x_i - x*_i| < {self.origin_box:g}" if self.origin_box > 0 else "nothing"
            ),
            "tolerance": self.tolerance,
            "rho": self.rho,
            "notes": list(self.notes),
        }


class ClosedLoop(nn.Module):
    """``x -> f(x, pi(x))``."""

    def __init__(self, system: nn.Module, controller: nn.Module):
        super().__init__()
        self.system, self.controller = system, controller

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.system(x, self.controller(x))


def domain_minus_hole(
    lower: torch.Tensor, upper: torch.Tensor, h: float, center: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[lower, upper] \\ {max_i |x_i - c_i| < h}`` as at most 2n boxes ``([R, n], [R, n])``.

    Box ``2k`` (``2k+1``): ``x_k >= c_k + h`` (``x_k <= c_k - h``), ``|x_j - c_j| <= h`` for
    ``j < k``, ``x_j`` free for ``j > k`` (the external cases' vnnlib order). Boxes meet only
    on faces; empty ones are dropped. ``h = 0``: the whole box.
    """
    lower, upper = lower.reshape(-1), upper.reshape(-1)
    c = torch.zeros_like(lower) if center is None else center.reshape(-1).to(lower)
    if h <= 0:
        return lower[None].clone(), upper[None].clone()
    lows, ups = [], []
    for k in range(lower.numel()):
        for side in (1, -1):
            lo, up = lower.clone(), upper.clone()
            lo[:k] = torch.maximum(lower[:k], c[:k] - h)
            up[:k] = torch.minimum(upper[:k], c[:k] + h)
            if side > 0:
                lo[k] = torch.maximum(lower[k], c[k] + h)
            else:
                up[k] = torch.minimum(upper[k], c[k] - h)
            if bool((lo < up).all()):
                lows.append(lo)
                ups.append(up)
    if not lows:
        return lower.new_zeros(0, lower.numel()), upper.new_zeros(0, lower.numel())
    return torch.stack(lows), torch.stack(ups)


# --------------------------------------------------------------------------------------
# from the spec
# --------------------------------------------------------------------------------------
def _build_system(spec: Any, where: str) -> System:
    s = spec.system
    if s.onnx is not None:
        from lyapverify.systems.onnx_plant import OnnxPlant

        return OnnxPlant(
            s.onnx,
            x_eq=s.x_eq,
            u_eq=s.u_eq,
            u_lower=s.u_lower,
            u_upper=s.u_upper,
            domain_lower=spec.domain.lower,
            domain_upper=spec.domain.upper,
            state_names=s.state_names,
        )
    from lyapverify.systems import system_class

    return system_class(s.name, where=f"{where}: system.name")(
        s.params, where=f"{where}: system.params"
    )


def _build_controller(spec: Any, system: System, where: str) -> nn.Module:
    from lyapverify import nets

    c = spec.controller
    if c.onnx is not None:
        return nets.OnnxController(c.onnx, system.n, system.m)
    if c.K is not None:
        K = np.asarray(c.K, dtype=np.float64)
        if K.shape != (system.m, system.n):
            raise SpecError(
                f"expected a [{system.m}, {system.n}] matrix (controls x states), got "
                f"{K.shape[0]}x{K.shape[1]}",
                where=f"{where}: controller.K",
            )
        return nets.LinearController(
            K, system.u_eq, system.x_eq, system.u_lower, system.u_upper, c.clamp
        )
    if c.type == "linear":
        return nets.linear_controller_from_state_dict(c.state_dict, system, c.clamp)
    ctrl = nets.controller_from_state_dict(
        c.state_dict, system, c.hidden, c.activation, c.negative_slope, c.clamp
    )
    if c.guard is not None:
        g = c.guard
        ctrl.set_guard(nets.rate_guard(system, g.state, g.margin, f"{where}: controller.guard"))
    return ctrl


def _build_lyapunov(spec: Any, system: System, where: str) -> nn.Module:
    from lyapverify import nets

    v = spec.lyapunov
    if v.onnx is not None:
        return nets.OnnxLyapunov(v.onnx, system.n)
    if v.P is not None:
        P = np.asarray(v.P, dtype=np.float64)
        if P.shape != (system.n, system.n):
            raise SpecError(
                f"expected a [{system.n}, {system.n}] matrix, got {P.shape[0]}x{P.shape[1]}",
                where=f"{where}: lyapunov.P",
            )
        return nets.QuadraticLyapunov.from_matrix(P, system.x_eq)
    return nets.lyapunov_from_state_dict(
        v.state_dict, system, v.type, v.hidden, v.activation, v.negative_slope, v.abs_form
    )


def problem_from_spec(spec: Any, base_dir: str | Path | None = None) -> VerificationProblem:
    """Build the problem of a validated :class:`lyapverify.spec.verify.VerifySpec`.

    Paths were resolved against the spec's folder at validation (``base_dir`` is accepted for
    symmetry with other tasks and unused). Raises one-line ``SpecError`` / ``ModelError``,
    among them a ``SpecError`` when ``(x*, u*)`` is not an equilibrium of the plant or the
    controller does not give ``u*`` at ``x*``.
    """
    where = getattr(spec, "spec_file", "spec")
    system = _build_system(spec, where)
    n = system.n
    if spec.domain is not None:
        for key in ("lower", "upper"):
            got = len(getattr(spec.domain, key))
            if got != n:
                raise SpecError(
                    f"expected {n} entries (the system has {n} states), got {got}",
                    where=f"{where}: domain.{key}",
                )
        lower = torch.as_tensor(spec.domain.lower, dtype=torch.get_default_dtype())
        upper = torch.as_tensor(spec.domain.upper, dtype=torch.get_default_dtype())
    else:
        lower, upper = system.domain_lower.clone(), system.domain_upper.clone()
    check_plant_equilibrium(system, _plant_field(spec, where))
    controller = _build_controller(spec, system, where)
    check_controller_equilibrium(controller, system, *_controller_fields(spec, where))
    lyapunov = _build_lyapunov(spec, system, where)
    cond = spec.condition
    problem = VerificationProblem(
        system=system,
        controller=controller,
        lyapunov=lyapunov,
        M=int(cond.M),
        sigma=tuple(float(s) for s in cond.sigma),
        alpha=float(cond.alpha),
        lower=lower,
        upper=upper,
        origin_box=float(cond.origin_box),
        tolerance=float(cond.tolerance),
        rho=spec.rho_value,
    )
    problem.notes.extend(sanity_notes(problem))
    return problem


# --------------------------------------------------------------------------------------
# the equilibrium
# --------------------------------------------------------------------------------------
EQUILIBRIUM_RTOL = 1e-5  # the residuals may be this much of max(1, |x*|, |u*|)


def equilibrium_tolerance(system: System) -> float:
    """``EQUILIBRIUM_RTOL * max(1, max_i |x*_i|, max_j |u*_j|)``: the largest residual
    ``|f(x*, u*) - x*|`` or ``|pi(x*) - u*|`` (max abs) taken for rounding."""
    scale = max(1.0, float(system.x_eq.abs().max()), float(system.u_eq.abs().max()))
    return EQUILIBRIUM_RTOL * scale


def _eval_float64(module: nn.Module, inputs: tuple[torch.Tensor, ...], what: str, where: str):
    """``module(*inputs)`` in float64 on a copy where the module allows it, else in its own
    dtype; returned in float64. A module that cannot be evaluated is a ``ModelError``."""
    with torch.no_grad():
        try:
            m64 = copy.deepcopy(module).to(torch.float64)
            return m64(*(t.to(torch.float64) for t in inputs))
        except Exception:  # e.g. a graph with a fixed float32 cast: use its own dtype below
            pass
        try:
            return module(*inputs).to(torch.float64)
        except Exception as err:
            raise ModelError(
                f"cannot evaluate the {what} at the equilibrium: {err}", where=where
            ) from None


def _vec(t: torch.Tensor) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in t.reshape(-1)) + "]"


def _at(system: System) -> str:
    return f"x* = {_vec(system.x_eq)}, u* = {_vec(system.u_eq)}"


def plant_residual(system: System) -> float:
    """``max_i |f(x*, u*)_i - x*_i|`` in float64 where the plant allows
    (eq:controlled_system at the equilibrium)."""
    x, u = system.x_eq.reshape(1, -1), system.u_eq.reshape(1, -1)
    fx = _eval_float64(system, (x, u), "plant", str(getattr(system, "path", "system")))
    return float((fx - x.to(torch.float64)).abs().max())


def controller_residual(controller: nn.Module, system: System, where: str) -> float:
    """``max_j |pi(x*)_j - u*_j|`` in float64 where the controller allows."""
    x, u = system.x_eq.reshape(1, -1), system.u_eq.reshape(1, -1)
    ux = _eval_float64(controller, (x,), "controller", where)
    if ux.shape != u.shape:
        raise ModelError(
            f"controller gives {tuple(ux.shape)} at x*, expected {tuple(u.shape)}", where=where
        )
    return float((ux - u.to(torch.float64)).abs().max())


def check_plant_equilibrium(system: System, field: str) -> None:
    """Refuse ``(x*, u*)`` unless ``|f(x*, u*) - x*| <= equilibrium_tolerance`` (max abs):
    a one-line ``SpecError`` at ``field`` with the residual."""
    r, tol = plant_residual(system), equilibrium_tolerance(system)
    if not r <= tol:  # NaN fails too
        raise SpecError(
            f"f(x*, u*) - x* = {r:.3g} (max abs) at {_at(system)}: not an equilibrium of the "
            f"plant (tolerance {tol:.3g})",
            where=field,
        )


def check_controller_equilibrium(
    controller: nn.Module, system: System, field: str, limits_field: str | None
) -> None:
    """Refuse a controller unless ``|pi(x*) - u*| <= equilibrium_tolerance`` (max abs): a
    one-line ``SpecError`` with the residual at ``field``, or at ``limits_field`` when the
    controller saturates (a ``K`` or state-dict controller) and ``u*`` lies outside the
    control limits, where it can never give ``u*``."""
    r, tol = controller_residual(controller, system, field), equilibrium_tolerance(system)
    if r <= tol:
        return
    lo, up = system.u_lower.reshape(-1), system.u_upper.reshape(-1)
    u = system.u_eq.reshape(-1)
    if limits_field is not None and not bool(((u >= lo - tol) & (u <= up + tol)).all()):
        raise SpecError(
            f"u* = {_vec(u)} lies outside the control limits u_lower = {_vec(lo)}, "
            f"u_upper = {_vec(up)}, so the "
            f"saturated controller gives pi(x*) - u* = {r:.3g} (max abs) (tolerance {tol:.3g})",
            where=limits_field,
        )
    raise SpecError(
        f"pi(x*) - u* = {r:.3g} (max abs) at {_at(system)}: the controller does not hold the "
        f"equilibrium (tolerance {tol:.3g})",
        where=field,
    )


def _plant_field(spec: Any, where: str) -> str:
    """The spec field a plant residual is charged to: for an ONNX plant ``system.x_eq``
    (the point claimed to be fixed), or ``system.u_eq`` when the spec gives ``u_eq`` and
    leaves ``x_eq`` at its default 0; for a built-in plant its ``system.params`` (or
    ``system.name`` when none are given). The message always shows both x* and u*."""
    s = spec.system
    if s.onnx is not None:
        key = "u_eq" if s.u_eq is not None and s.x_eq is None else "x_eq"
        return f"{where}: system.{key}"
    return f"{where}: system.{'params' if s.params else 'name'}"


def _controller_fields(spec: Any, where: str) -> tuple[str, str | None]:
    """``(field, limits_field)`` for :func:`check_controller_equilibrium`: the field that
    loaded the controller (``controller.guard`` when a guard is attached, the only part of a
    state-dict controller that can move pi(x*) inside the limits), and for the saturated
    controllers lyapverify builds the field that sets u* (``system.u_eq`` or
    ``system.params``)."""
    c, s = spec.controller, spec.system
    if c.onnx is not None:
        return f"{where}: controller.onnx", None
    if s.onnx is not None:
        limits = f"{where}: system.u_eq"
    else:
        limits = f"{where}: system.{'params' if s.params else 'name'}"
    if c.K is not None:
        return f"{where}: controller.K", limits
    key = "guard" if c.guard is not None else "state_dict"
    return f"{where}: controller.{key}", limits


def sanity_notes(problem: VerificationProblem) -> list[str]:
    """Facts about the models at the equilibrium that the report should state."""
    notes = []
    x = problem.x_eq.reshape(1, -1)
    with torch.no_grad():
        try:
            V0 = float(problem.lyapunov(x).reshape(-1)[0])
            x1 = problem.system(x, problem.controller(x))
        except Exception as err:  # a model that cannot be evaluated is the user's mistake
            raise ModelError(f"cannot evaluate the models at the equilibrium: {err}") from None
    if abs(V0) > 1e-5:
        notes.append(f"V(x*) = {V0:.6g}, not 0")
    drift = float((x1 - x).abs().max())
    if drift > 1e-5:
        notes.append(
            f"x* is not an equilibrium of the closed loop: |f(x*, pi(x*)) - x*| = {drift:.3g}"
        )
    if not bool((problem.x_eq >= problem.lower).all() and (problem.x_eq <= problem.upper).all()):
        notes.append("x* lies outside the domain")
    return notes
