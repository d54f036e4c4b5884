"""Controllers and Lyapunov certificates (Appendix F; Yang et al. 2024 forms).

All modules map a batch ``x: [B, n]`` to ``[B, m]`` (controller) or ``[B, 1]`` (V) and use
only operators the bound engine supports (Gemm/MatMul, Add/Sub/Mul, Relu/LeakyRelu,
Abs, Clip/Min/Max with constants, ReduceSum), so that they can be exported to ONNX and
bounded. Equilibria and limits are non-persistent buffers: a state dict holds only the
trained weights (plus ``eps`` for certificates), and is loaded into a module built from
the system.

- :func:`mlp`, :class:`MLP`: ``Linear-act-...-Linear`` (a Sequential; a module holding one).
- :class:`Controller`: ``u = sat(net(x) - net(x*) + u*)``, saturated to the control limits.
- :class:`LinearController`: ``u = sat(u* - K (x - x*))`` (e.g. LQR).
- :class:`NeuralLyapunov`: ``V = |phi(x) - phi(x*)| + ||(eps I + R^T R)(x - x*)||_1``.
- :class:`QuadraticLyapunov`: ``V = (x - x*)^T (eps I + R^T R) (x - x*)``.
- :class:`OnnxController`, :class:`OnnxLyapunov`: a user's ONNX model, checked.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lyapverify.errors import ModelError, SpecError

ACTIVATIONS = ("relu", "leaky_relu", "tanh")
CLAMP_FORMS = ("relu", "clip")
ABS_FORMS = ("relu", "abs")


def _activation(name: str, negative_slope: float) -> nn.Module:
    if name == "relu":
        return nn.ReLU()
    if name == "leaky_relu":
        return nn.LeakyReLU(negative_slope)
    if name == "tanh":
        return nn.Tanh()
    raise ValueError(f"unknown activation {name!r}; expected one of {', '.join(ACTIVATIONS)}")


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
) -> nn.Sequential:
    """``Linear(in, h1) - act - ... - Linear(h_last, out)``: ``x: [B, in] -> [B, out]``, the
    Linear layers at the even indices (state-dict keys ``0.weight``, ``2.weight``, ...)."""
    dims = [int(in_dim), *(int(h) for h in hidden), int(out_dim)]
    mods: list[nn.Module] = []
    for i in range(len(dims) - 1):
        mods.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            mods.append(_activation(activation, negative_slope))
    return nn.Sequential(*mods)


class MLP(nn.Module):
    """:func:`mlp` as ``self.layers``; ``x: [B, in] -> [B, out]``.

    Linear layers sit at the even indices of ``self.layers`` (``layers.0``, ``layers.2``, ...).
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: str = "leaky_relu",
        negative_slope: float = 0.01,
    ):
        super().__init__()
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation, self.negative_slope = activation, float(negative_slope)
        self.layers = mlp(self.in_dim, self.hidden, self.out_dim, activation, negative_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def mlp_dims_from_state_dict(state: Mapping[str, torch.Tensor], prefix: str) -> list[int]:
    """``[in, h1, ..., out]`` of an :class:`MLP` saved under ``prefix`` (e.g. ``"net."``)."""
    idx = sorted(
        int(k[len(prefix) + len("layers.") :].split(".")[0])
        for k in state
        if k.startswith(prefix + "layers.") and k.endswith(".weight")
    )
    if not idx:
        raise KeyError(f"no {prefix}layers.*.weight entries")
    ws = [state[f"{prefix}layers.{i}.weight"] for i in idx]
    return [int(ws[0].shape[1])] + [int(w.shape[0]) for w in ws]


# --------------------------------------------------------------------------------------
# saturation
# --------------------------------------------------------------------------------------
class Saturation(nn.Module):
    """Clamp ``v: [B, m]`` to ``[lower, upper]`` (entries may be +-inf: that side is open).

    ``form="relu"``: ``w = lo + relu(v - lo)``, ``u = up - relu(up - w)`` (two ReLUs per side,
    as the external controllers write it); ``form="clip"``: ``Clip`` when the limits are the
    same scalar for every control, else ``Max``/``Min`` with constants.
    """

    def __init__(self, lower: Any, upper: Any, form: str = "relu"):
        super().__init__()
        if form not in CLAMP_FORMS:
            raise ValueError(
                f"unknown clamp form {form!r}; expected one of {', '.join(CLAMP_FORMS)}"
            )
        lo = torch.as_tensor(lower, dtype=torch.get_default_dtype()).reshape(-1)
        up = torch.as_tensor(upper, dtype=torch.get_default_dtype()).reshape(-1)
        self.form = form
        self.register_buffer("lower", lo, persistent=False)
        self.register_buffer("upper", up, persistent=False)
        fin_lo, fin_up = torch.isfinite(lo), torch.isfinite(up)
        # Per side: "all" finite, "none", or "mixed" (handled column by column).
        self._lo_mode = (
            "all" if bool(fin_lo.all()) else ("none" if not bool(fin_lo.any()) else "mixed")
        )
        self._up_mode = (
            "all" if bool(fin_up.all()) else ("none" if not bool(fin_up.any()) else "mixed")
        )
        self._fin_lo = [bool(b) for b in fin_lo]
        self._fin_up = [bool(b) for b in fin_up]
        self._scalar_clip = (
            self._lo_mode == "all"
            and self._up_mode == "all"
            and bool((lo == lo[0]).all())
            and bool((up == up[0]).all())
        )

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        if self._lo_mode == "mixed" or self._up_mode == "mixed":
            cols = [self._column(v[:, i : i + 1], i) for i in range(v.shape[1])]
            return torch.cat(cols, dim=1)
        lo = self.lower if self._lo_mode == "all" else None
        up = self.upper if self._up_mode == "all" else None
        return self._clamp(v, lo, up, scalar=self._scalar_clip)

    def _column(self, v: torch.Tensor, i: int) -> torch.Tensor:
        lo = self.lower[i : i + 1] if self._fin_lo[i] else None
        up = self.upper[i : i + 1] if self._fin_up[i] else None
        return self._clamp(v, lo, up, scalar=False)

    def _clamp(self, v, lo, up, scalar: bool) -> torch.Tensor:
        if self.form == "relu":
            if lo is not None:
                v = lo + torch.relu(v - lo)
            if up is not None:
                v = up - torch.relu(up - v)
            return v
        if scalar:
            return torch.clamp(v, min=float(self.lower[0]), max=float(self.upper[0]))
        if lo is not None:
            v = torch.maximum(v, lo)
        if up is not None:
            v = torch.minimum(v, up)
        return v


class RateGuard(nn.Module):
    """Hold a rate state's next value inside its limits shrunk by ``margin`` (no parameters).

    For a state with ``x+_j = x_j + kappa d``, ``d = a . u`` (:class:`RateChannel`), the part
    of ``u`` along ``a`` is clamped to ``d' in [lo, hi]``, ``lo = (lower_j + margin - x_j) /
    kappa``, ``hi = (upper_j - margin - x_j) / kappa``, so that ``x+_j`` lies in ``[lower_j +
    margin, upper_j - margin]``: ``u' = u + a (d' - d) / |a|^2``. The clamp is written with
    ReLUs, ``e = lo + relu(d - lo)``, ``d' = hi - relu(hi - e)``, so the bound engine needs no
    new operator. ``x: [B, n]``, ``u: [B, m]`` -> ``[B, m]``.

    Where ``|x_j|`` is inside the shrunk limits, ``lo <= 0 <= hi`` and d only moves towards 0;
    in the band within ``margin`` of a limit d may cross 0 by at most ``margin / kappa``. For
    the quadrotor's ``a = (1, -1)`` and equal rotor limits, the first keeps u in its box and the
    second moves each control by at most :attr:`slack`; :meth:`Controller.set_guard` therefore
    saturates ``slack`` inside the limits, and u' stays within them with no second saturation
    (which would cost the bound engine the exact ``d'`` of the rate's margin rows).

    The verifier proves the condition for the guarded controller as a whole; no bound assumes
    that the guard works.
    """

    def __init__(self, channel: Any, lower: float, upper: float, margin: float):
        super().__init__()
        if not channel.kappa > 0:
            raise ValueError(f"rate channel kappa must be positive, got {channel.kappa}")
        if not 0 <= margin < (upper - lower) / 2:
            raise ValueError(f"margin must be in [0, {(upper - lower) / 2}), got {margin}")
        dt = torch.get_default_dtype()
        a = torch.as_tensor(channel.a, dtype=dt).reshape(-1, 1)  # [m, 1]
        self.j, self.kappa, self.margin = int(channel.j), float(channel.kappa), float(margin)
        self.lower, self.upper = float(lower), float(upper)
        self.register_buffer("a", a, persistent=False)
        self.register_buffer("a_pinv", (a / (a * a).sum()).T.contiguous(), persistent=False)

    @property
    def slack(self) -> list[float]:
        """``[m]``: the most a control moves past the clamp's target in the margin band,
        ``|a_i| margin / (kappa |a|^2)``."""
        a = [float(v) for v in self.a.reshape(-1)]
        norm2 = sum(v * v for v in a)
        return [abs(v) * self.margin / (self.kappa * norm2) for v in a]

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        xj = x[:, self.j : self.j + 1]  # [B, 1]
        d = u @ self.a  # [B, 1]
        k = 1.0 / self.kappa
        lo = (self.lower + self.margin - xj) * k
        hi = (self.upper - self.margin - xj) * k
        e = lo + torch.relu(d - lo)
        d2 = hi - torch.relu(hi - e)
        return u + (d2 - d) @ self.a_pinv


def rate_guard(
    system: Any, state: str, margin: float, where: str = "controller.guard"
) -> RateGuard:
    """A :class:`RateGuard` on ``system``'s ``state`` (its rate channel and domain limits);
    an unknown channel or a margin of half the range or more is a ``SpecError`` at ``where``."""
    ch = system.rate_channel(state, where=f"{where}.state")
    lo = float(system.domain_lower.reshape(-1)[ch.j])
    up = float(system.domain_upper.reshape(-1)[ch.j])
    if not 0 <= margin < (up - lo) / 2:
        raise SpecError(
            f"must be in [0, {(up - lo) / 2:g}) (half of {state}'s range), got {margin:g}",
            where=f"{where}.margin",
        )
    return RateGuard(ch, lo, up, margin)


# --------------------------------------------------------------------------------------
# controllers
# --------------------------------------------------------------------------------------
class Controller(nn.Module):
    """``u = sat(net(x) - net(x*) + u*)``: ``x: [B, n] -> u: [B, m]``, ``pi(x*) = u*``;
    with a ``guard`` (:class:`RateGuard`), ``u = guard(x, sat(...))``."""

    def __init__(
        self,
        net: nn.Module,
        x_eq: Any,
        u_eq: Any,
        u_lower: Any,
        u_upper: Any,
        clamp: str = "relu",
        guard: RateGuard | None = None,
    ):
        super().__init__()
        self.net = net
        dt = torch.get_default_dtype()
        self.register_buffer(
            "x_eq", torch.as_tensor(x_eq, dtype=dt).reshape(1, -1), persistent=False
        )
        self.register_buffer(
            "u_eq", torch.as_tensor(u_eq, dtype=dt).reshape(1, -1), persistent=False
        )
        self.register_buffer(
            "u_lower", torch.as_tensor(u_lower, dtype=dt).reshape(-1), persistent=False
        )
        self.register_buffer(
            "u_upper", torch.as_tensor(u_upper, dtype=dt).reshape(-1), persistent=False
        )
        self.clamp = clamp
        self.set_guard(guard)

    def set_guard(self, guard: RateGuard | None) -> None:
        """Attach a :class:`RateGuard` (``None``: remove it); the saturation then holds u
        ``guard.slack`` inside its limits, so that the guarded u stays within them."""
        self.guard = guard
        s = torch.zeros_like(self.u_lower)
        if guard is not None:
            s = torch.as_tensor(guard.slack, dtype=s.dtype, device=s.device)
        self.sat = Saturation(self.u_lower + s, self.u_upper - s, self.clamp).to(s.device, s.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = self.sat(self.net(x) - self.net(self.x_eq) + self.u_eq)
        return u if self.guard is None else self.guard(x, u)


class LinearController(nn.Module):
    """``u = sat(u* - K (x - x*))``: ``x: [B, n] -> u: [B, m]``; ``K: [m, n]``."""

    def __init__(
        self,
        K: Any,
        u_eq: Any,
        x_eq: Any,
        u_lower: Any,
        u_upper: Any,
        clamp: str = "relu",
    ):
        super().__init__()
        dt = torch.get_default_dtype()
        K = torch.as_tensor(np.asarray(K, dtype=np.float64), dtype=dt)
        if K.ndim != 2:
            raise ValueError(f"K must be a matrix [m, n], got {tuple(K.shape)}")
        self.register_buffer("K", K)
        self.register_buffer(
            "x_eq", torch.as_tensor(x_eq, dtype=dt).reshape(1, -1), persistent=False
        )
        self.register_buffer(
            "u_eq", torch.as_tensor(u_eq, dtype=dt).reshape(1, -1), persistent=False
        )
        self.sat = Saturation(u_lower, u_upper, clamp)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.sat(self.u_eq - (x - self.x_eq) @ self.K.T)


def make_controller(
    system: Any,
    hidden: Sequence[int] = (8, 8, 8),
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
    clamp: str = "relu",
) -> Controller:
    """An MLP controller for ``system`` (uses its ``x_eq``, ``u_eq`` and control limits)."""
    net = MLP(system.n, hidden, system.m, activation, negative_slope)
    return Controller(net, system.x_eq, system.u_eq, system.u_lower, system.u_upper, clamp)


# Appendix F, Table "Neural network architecture": controller hidden widths.
APPENDIX_F_CONTROLLER = {"pendulum": (8, 8, 8), "path_tracking": (8, 8, 8), "quadrotor2d": (8,)}
APPENDIX_F_LYAPUNOV = {
    "pendulum": ("neural", (16, 16, 8)),
    "path_tracking": ("quadratic", None),
    "quadrotor2d": ("quadratic", None),
}


def appendix_f_controller(system: Any) -> Controller:
    """The paper's controller for a built-in system (4 layers of width 8; quadrotor 2 layers)."""
    return make_controller(system, APPENDIX_F_CONTROLLER[system.name], "leaky_relu")


def appendix_f_lyapunov(system: Any, eps: float = 0.01, R_rows: int | None = None) -> nn.Module:
    """The paper's certificate: neural [16, 16, 8] for the pendulum, quadratic otherwise."""
    kind, hidden = APPENDIX_F_LYAPUNOV[system.name]
    if kind == "neural":
        return NeuralLyapunov(
            MLP(system.n, hidden, 1, "leaky_relu"),
            system.x_eq,
            R=torch.randn(R_rows or system.n + 1, system.n) * 0.1,
            eps=eps,
        )
    return QuadraticLyapunov(torch.eye(R_rows or system.n, system.n), system.x_eq, eps=eps)


# --------------------------------------------------------------------------------------
# certificates
# --------------------------------------------------------------------------------------
def _abs(z: torch.Tensor, form: str) -> torch.Tensor:
    return torch.abs(z) if form == "abs" else torch.relu(z) + torch.relu(-z)


class NeuralLyapunov(nn.Module):
    """``V(x) = |phi(x) - phi(x*)| + ||(eps I + R^T R)(x - x*)||_1``: ``[B, n] -> [B, 1]``.

    Positive definite by construction (``eps > 0``); ``V(x*) = 0``. ``R: [r, n]`` is trained.
    ``abs_form`` writes ``|z|`` as ``Abs`` or as ``relu(z) + relu(-z)``.
    """

    def __init__(
        self, phi: nn.Module, x_eq: Any, R: Any, eps: float = 0.01, abs_form: str = "relu"
    ):
        super().__init__()
        if abs_form not in ABS_FORMS:
            raise ValueError(
                f"unknown abs form {abs_form!r}; expected one of {', '.join(ABS_FORMS)}"
            )
        dt = torch.get_default_dtype()
        self.phi = phi
        self.R = nn.Parameter(torch.as_tensor(R, dtype=dt).clone())
        self.register_buffer("eps", torch.tensor(float(eps), dtype=dt))
        self.register_buffer("eye", torch.eye(self.R.shape[1], dtype=dt), persistent=False)
        self.register_buffer(
            "x_eq", torch.as_tensor(x_eq, dtype=dt).reshape(1, -1), persistent=False
        )
        self.abs_form = abs_form

    def Q(self) -> torch.Tensor:
        """``eps I + R^T R: [n, n]`` (the identity is a buffer: no ``EyeLike`` in the graph)."""
        return self.eps * self.eye + self.R.T @ self.R

    def local_rows(self) -> torch.Tensor:
        """``G: [p + n, n]`` with ``V(x* + d) = ||G d||_1`` for small ``d``: phi's Jacobian at
        x* stacked on Q (exact while no unit of phi changes its linear piece); detached."""
        with torch.enable_grad():
            J = torch.autograd.functional.jacobian(self.phi, self.x_eq)
        n = self.x_eq.shape[1]
        return torch.cat([J.reshape(-1, n), self.Q()], dim=0).detach()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dphi = self.phi(x) - self.phi(self.x_eq)
        z = (x - self.x_eq) @ self.Q()
        return _abs(dphi, self.abs_form) + _abs(z, self.abs_form).sum(dim=1, keepdim=True)


class QuadraticLyapunov(nn.Module):
    """``V(x) = (x - x*)^T (eps I + R^T R) (x - x*)``: ``[B, n] -> [B, 1]``; ``R: [r, n]``."""

    def __init__(self, R: Any, x_eq: Any, eps: float = 0.01):
        super().__init__()
        dt = torch.get_default_dtype()
        self.R = nn.Parameter(torch.as_tensor(R, dtype=dt).clone())
        self.register_buffer("eps", torch.tensor(float(eps), dtype=dt))
        self.register_buffer("eye", torch.eye(self.R.shape[1], dtype=dt), persistent=False)
        self.register_buffer(
            "x_eq", torch.as_tensor(x_eq, dtype=dt).reshape(1, -1), persistent=False
        )

    @classmethod
    def from_matrix(cls, P: Any, x_eq: Any, eps: float = 0.0) -> QuadraticLyapunov:
        """``V = (x - x*)^T P (x - x*)`` for a symmetric positive definite ``P`` (eps < lambda_min)."""
        P = np.asarray(P, dtype=np.float64)
        P = 0.5 * (P + P.T)
        L = np.linalg.cholesky(P - eps * np.eye(P.shape[0]))  # raises if not PD
        return cls(L.T, x_eq, eps)

    def Q(self) -> torch.Tensor:
        """``eps I + R^T R: [n, n]``."""
        return self.eps * self.eye + self.R.T @ self.R

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = x - self.x_eq
        return (d * (d @ self.Q())).sum(dim=1, keepdim=True)


# --------------------------------------------------------------------------------------
# users' ONNX models
# --------------------------------------------------------------------------------------
class OnnxModel(nn.Module):
    """A user's ONNX graph ``x: [B, n] -> [B, k]``, checked on load (weights, shapes)."""

    role = "model"

    def __init__(self, path: str | Path, n: int, k: int):
        super().__init__()
        from lyapverify.onnx_io import load_checked

        self.path = Path(path)
        self.graph = load_checked(path, self.role, [n], k, ["x"])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.graph(x)


class OnnxController(OnnxModel):
    """A user's controller ``x: [B, n] -> u: [B, m]`` (saturation is the user's)."""

    role = "controller"

    def __init__(self, path: str | Path, n: int, m: int):
        super().__init__(path, n, m)


class OnnxLyapunov(OnnxModel):
    """A user's certificate ``x: [B, n] -> V: [B, 1]``."""

    role = "lyapunov"

    def __init__(self, path: str | Path, n: int):
        super().__init__(path, n, 1)


# --------------------------------------------------------------------------------------
# state dicts
# --------------------------------------------------------------------------------------
def load_state_dict_file(path: str | Path, role: str) -> dict[str, torch.Tensor]:
    """``torch.load(weights_only=True)`` with one-line errors and a NaN/inf check."""
    where = str(path)
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelError(f"cannot read the {role} state dict: {first}", where=where) from None
    if not isinstance(state, Mapping) or not all(
        isinstance(v, torch.Tensor) for v in state.values()
    ):
        raise ModelError(f"{role} file is not a state dict of tensors", where=where)
    for k, v in state.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ModelError(f"weight {k!r} contains NaN or inf", where=where)
    return dict(state)


def _check_dims(
    got: Sequence[int],
    want_in: int,
    want_out: int,
    hidden: Sequence[int] | None,
    role: str,
    where: str,
) -> None:
    if got[0] != want_in:
        raise ModelError(
            f"{role} input has {got[0]} features, the system has {want_in} states", where=where
        )
    if got[-1] != want_out:
        raise ModelError(f"{role} output has {got[-1]} features, expected {want_out}", where=where)
    if hidden is not None and list(hidden) != list(got[1:-1]):
        raise ModelError(
            f"{role} hidden widths are {list(got[1:-1])}, the spec says {list(hidden)}", where=where
        )


def _load(module: nn.Module, state: Mapping[str, torch.Tensor], role: str, where: str) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0]
        raise ModelError(
            f"{role} state dict does not fit the architecture: {first}", where=where
        ) from None


def controller_from_state_dict(
    path: str | Path,
    system: Any,
    hidden: Sequence[int] | None = None,
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
    clamp: str = "relu",
) -> Controller:
    """A :class:`Controller` whose ``net`` weights come from ``path`` (``net.layers.*``)."""
    where = str(path)
    state = load_state_dict_file(path, "controller")
    try:
        dims = mlp_dims_from_state_dict(state, "net.")
    except KeyError:
        raise ModelError("controller state dict has no net.layers.* weights", where=where) from None
    _check_dims(dims, system.n, system.m, hidden, "controller", where)
    ctrl = make_controller(system, dims[1:-1], activation, negative_slope, clamp)
    _load(ctrl, state, "controller", where)
    return ctrl


def linear_controller_from_state_dict(
    path: str | Path, system: Any, clamp: str = "relu"
) -> LinearController:
    where = str(path)
    state = load_state_dict_file(path, "controller")
    if set(state) != {"K"}:
        raise ModelError("a linear controller state dict holds exactly one entry 'K'", where=where)
    K = state["K"]
    if tuple(K.shape) != (system.m, system.n):
        raise ModelError(
            f"K has shape {list(K.shape)}, expected [{system.m}, {system.n}]", where=where
        )
    return LinearController(K, system.u_eq, system.x_eq, system.u_lower, system.u_upper, clamp)


def lyapunov_from_state_dict(
    path: str | Path,
    system: Any,
    kind: str,
    hidden: Sequence[int] | None = None,
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
    abs_form: str = "relu",
) -> nn.Module:
    """A :class:`QuadraticLyapunov` (``R``, ``eps``) or :class:`NeuralLyapunov` (``phi.*``, ``R``, ``eps``)."""
    where = str(path)
    state = load_state_dict_file(path, "lyapunov")
    if "R" not in state or state["R"].ndim != 2:
        raise ModelError("lyapunov state dict needs a matrix 'R' [r, n]", where=where)
    R = state["R"]
    if R.shape[1] != system.n:
        raise ModelError(
            f"R has {R.shape[1]} columns, the system has {system.n} states", where=where
        )
    eps = float(state.get("eps", torch.tensor(0.0)))
    if kind == "quadratic":
        V: nn.Module = QuadraticLyapunov(R, system.x_eq, eps)
    else:
        try:
            dims = mlp_dims_from_state_dict(state, "phi.")
        except KeyError:
            raise ModelError(
                "neural lyapunov state dict has no phi.layers.* weights", where=where
            ) from None
        _check_dims(dims, system.n, 1, hidden, "lyapunov phi", where)
        phi = MLP(system.n, dims[1:-1], 1, activation, negative_slope)
        V = NeuralLyapunov(phi, system.x_eq, R, eps, abs_form)
    _load(V, state, "lyapunov", where)
    return V


def count_parameters(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))
