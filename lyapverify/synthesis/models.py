"""Networks for joint synthesis (Appendix F) and their LQR initialisation.

- :func:`linearise`: ``A = df/dx``, ``B = df/du`` at the equilibrium (autograd, float64).
- :func:`lqr_gain`: the gain and quadratic certificate of a spec's ``init`` section (LQR,
  optionally improved by :func:`search_gain`).
- :func:`set_linear`: set an MLP controller's weights so that ``net(x) - net(x*) = -K (x - x*)``
  exactly (LeakyReLU pairs ``lrelu(v) - lrelu(-v) = (1 + a) v``), plus small noise on the
  unused units so that they can learn.
- :func:`fit_lyapunov`: regress a certificate onto ``c (x - x*)^T P (x - x*)`` (a quadratic V
  is set exactly; a neural V's ``phi`` is fitted).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg as sla
import torch
from torch import nn

from lyapverify import nets
from lyapverify.lqr import LQRSolverError, dlqr


def linearise(system: nn.Module) -> tuple[np.ndarray, np.ndarray]:
    """``(A [n, n], B [n, m])`` of ``f`` at ``(x*, u*)`` in float64."""
    import copy

    s = copy.deepcopy(system).to(torch.float64)
    x0, u0 = s.x_eq.reshape(1, -1), s.u_eq.reshape(1, -1)
    n, m = x0.shape[1], u0.shape[1]
    A = torch.autograd.functional.jacobian(lambda x: s(x, u0), x0).reshape(n, n)
    B = torch.autograd.functional.jacobian(lambda u: s(x0, u), u0).reshape(n, m)
    return A.numpy(), B.numpy()


def closed_loop_lyapunov(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: Any) -> np.ndarray:
    """``P`` with ``A_cl^T P A_cl - P = -Q`` for ``A_cl = A - B K`` (a given gain's certificate)."""
    Acl = A - B @ K
    P = sla.solve_discrete_lyapunov(Acl.T, np.atleast_2d(np.asarray(Q, float)))
    return 0.5 * (P + P.T)


def build_controller(
    system: nn.Module,
    hidden: Sequence[int],
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
    clamp: str = "relu",
) -> nets.Controller:
    return nets.make_controller(system, hidden, activation, negative_slope, clamp)


def build_lyapunov(
    system: nn.Module,
    kind: str,
    hidden: Sequence[int] | None,
    eps: float,
    R_rows: int | None,
    activation: str = "leaky_relu",
    negative_slope: float = 0.01,
    generator: torch.Generator | None = None,
) -> nn.Module:
    n = system.n
    r = int(R_rows or (n + 1 if kind == "neural" else n))
    if kind == "quadratic":
        R = torch.zeros(r, n)
        R[: min(r, n), : min(r, n)] = torch.eye(min(r, n))
        return nets.QuadraticLyapunov(R, system.x_eq, eps=eps)
    phi = nets.MLP(n, hidden or (16, 16, 8), 1, activation, negative_slope)
    R = 0.1 * torch.randn(r, n, generator=generator)
    return nets.NeuralLyapunov(phi, system.x_eq, R=R, eps=eps)


@torch.no_grad()
def set_linear(
    controller: nets.Controller,
    K: np.ndarray,
    noise: float = 0.01,
    generator: torch.Generator | None = None,
) -> None:
    """Make ``controller.net`` compute ``-K x + const`` exactly (before saturation).

    Layer 1 puts ``v = -K x`` on units ``0..m-1`` and ``-v`` on ``m..2m-1``; each hidden layer
    passes ``(h_+ - h_-) / (1 + a)`` on as ``(+v, -v)``; the output is ``(h_+ - h_-) / (1 + a)``.
    The other units get weights of size ``noise`` (into them) and ``noise^2`` (out of them).
    """
    net = controller.net
    lins = [m for m in net.layers if isinstance(m, nn.Linear)]
    a = float(net.negative_slope) if net.activation == "leaky_relu" else 0.0
    m = K.shape[0]
    if any(lin.out_features < 2 * m for lin in lins[:-1]):
        raise ValueError(f"hidden widths must be at least 2 m = {2 * m} to hold a linear gain")
    if net.activation not in ("relu", "leaky_relu"):
        raise ValueError("set_linear needs a ReLU or LeakyReLU network")
    Kt = torch.as_tensor(K, dtype=lins[0].weight.dtype)
    g = generator

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=lins[0].weight.dtype)

    for i, lin in enumerate(lins):
        W = torch.zeros_like(lin.weight)
        b = torch.zeros_like(lin.bias)
        out_n, in_n = W.shape
        if i == 0:
            W[:m] = -Kt
            W[m : 2 * m] = Kt
            W[2 * m :] = noise * rnd(out_n - 2 * m, in_n)
        else:
            eye = torch.eye(m, dtype=W.dtype) / (1.0 + a)
            pas = torch.cat([eye, -eye], dim=1)  # (h+ - h-) / (1 + a)
            if i == len(lins) - 1:
                W[:, : 2 * m] = pas
            else:
                W[:m, : 2 * m] = pas
                W[m : 2 * m, : 2 * m] = -pas
                W[2 * m :, :] = noise * rnd(out_n - 2 * m, in_n)
            W[:, 2 * m :] += noise * noise * rnd(out_n, in_n - 2 * m)
        lin.weight.copy_(W)
        lin.bias.copy_(b)


def fit_lyapunov(
    V: nn.Module,
    P: np.ndarray,
    scale: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    steps: int = 2000,
    batch: int = 4096,
    lr: float = 3e-3,
    generator: torch.Generator | None = None,
) -> float:
    """Make ``V(x) ~ scale (x - x*)^T P (x - x*)`` on X; returns the final relative RMS error.

    A :class:`~lyapverify.nets.QuadraticLyapunov` is set exactly (``R = chol(scale P - eps I)^T``);
    a :class:`~lyapverify.nets.NeuralLyapunov` keeps a small ``R`` and fits ``phi`` by Adam
    on uniform samples of X (relative squared error).
    """
    Pt = torch.as_tensor(scale * P, dtype=lower.dtype)
    x_eq = V.x_eq.reshape(1, -1)
    if isinstance(V, nets.QuadraticLyapunov):
        eps = float(V.eps)
        L = np.linalg.cholesky(scale * P - eps * np.eye(P.shape[0]))
        with torch.no_grad():
            R = torch.zeros_like(V.R)
            r = min(R.shape[0], L.shape[0])
            R[:r] = torch.as_tensor(L.T[:r], dtype=R.dtype)
            V.R.copy_(R)
        return 0.0
    with torch.no_grad():
        V.R.mul_(0.1)
    opt = torch.optim.Adam(V.parameters(), lr=lr)
    err = float("nan")
    for _ in range(int(steps)):
        x = lower + (upper - lower) * torch.rand(
            batch, lower.numel(), generator=generator, dtype=lower.dtype, device=lower.device
        )
        d = x - x_eq
        target = (d * (d @ Pt)).sum(dim=1)
        pred = V(x).reshape(-1)
        loss = ((pred - target) ** 2).mean() / (target**2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        err = float(loss.detach().sqrt())
    return err


def _matrix(v: Any, dim: int) -> np.ndarray:
    if v is None:
        return np.eye(dim)
    a = np.asarray(v, dtype=float)
    return np.diag(a) if a.ndim == 1 else a


@torch.no_grad()
def clean_level(
    system: nn.Module,
    controller: nn.Module,
    P: np.ndarray,
    M: int,
    sigma: Sequence[float],
    alpha: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    samples: int,
    generator: torch.Generator | None = None,
) -> float:
    """Smallest ``(x - x*)^T P (x - x*)`` over uniform samples of X where the decrease side of
    eq:verifier_condition fails (+inf when it holds at every sample)."""
    from lyapverify.unroll import UnrolledCondition

    Vq = nets.QuadraticLyapunov.from_matrix(P, system.x_eq).to(lower)
    cond = UnrolledCondition(system, controller, Vq, M, sigma, alpha, lower, upper).to(lower)
    best = float("inf")
    for a in range(0, int(samples), 65536):
        b = min(65536, int(samples) - a)
        x = lower + (upper - lower) * torch.rand(
            b, lower.numel(), generator=generator, dtype=lower.dtype, device=lower.device
        )
        y = cond(x)
        fail = (-y[:, :-1]).max(dim=1).values > 0
        if bool(fail.any()):
            best = min(best, float(Vq(x[fail]).min()))
    return best


@torch.no_grad()
def clean_volume(
    system: nn.Module,
    K: np.ndarray,
    P: np.ndarray,
    M: int,
    sigma: Sequence[float],
    alpha: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    x: torch.Tensor,
) -> tuple[float, float]:
    """``(fraction, level)``: the share of the sample states ``x: [N, n]`` (uniform in X)
    inside the largest sublevel set of ``(x - x*)^T P (x - x*)`` on which the decrease side of
    eq:verifier_condition holds at every sample, for the saturated gain ``u = u* - K (x - x*)``."""
    from lyapverify.unroll import UnrolledCondition

    ctrl = nets.LinearController(K, system.u_eq, system.x_eq, system.u_lower, system.u_upper)
    Vq = nets.QuadraticLyapunov.from_matrix(P, system.x_eq)
    cond = UnrolledCondition(system, ctrl.to(lower), Vq.to(lower), M, sigma, alpha, lower, upper)
    y = cond.to(lower)(x)
    v = Vq.to(lower)(x).reshape(-1)
    fail = (-y[:, :-1]).max(dim=1).values > 0
    level = float(v[fail].min()) if bool(fail.any()) else float("inf")
    return float((v < level).double().mean()), level


def search_gain(
    system: nn.Module,
    A: np.ndarray,
    B: np.ndarray,
    K0: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    M: int,
    sigma: Sequence[float],
    alpha: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    samples: int,
    iters: int,
    generator: torch.Generator,
) -> tuple[np.ndarray, float]:
    """Nelder-Mead over the gain K (from ``K0``) maximising :func:`clean_volume` with the
    closed loop's own quadratic certificate (:func:`closed_loop_lyapunov` of ``Q + K^T R K``);
    unstable linearised loops score 0. Returns ``(K, fraction)``."""
    from scipy.optimize import minimize

    x = lower + (upper - lower) * torch.rand(
        int(samples), lower.numel(), generator=generator, dtype=lower.dtype
    )
    m, n = K0.shape

    def score(z: np.ndarray) -> float:
        K = z.reshape(m, n)
        if np.abs(np.linalg.eigvals(A - B @ K)).max() >= 1.0:
            return 1.0
        P = closed_loop_lyapunov(A, B, K, Q + K.T @ R @ K)
        if np.linalg.eigvalsh(P).min() <= 0:
            return 1.0
        return -clean_volume(system, K, P, M, sigma, alpha, lower, upper, x)[0]

    # starts: K0 and the LQR gains of scaled weights; Nelder-Mead from the best two
    starts = [K0]
    for q in (0.1, 1.0, 10.0):
        for r in (0.1, 1.0, 10.0):
            try:
                starts.append(dlqr(A, B, q * Q, r * R, method="scipy")[0])
            except (np.linalg.LinAlgError, LQRSolverError):
                continue
    scored = sorted(((score(k.reshape(-1)), i) for i, k in enumerate(starts)))
    best_f, best_z = scored[0][0], starts[scored[0][1]].reshape(-1)
    for _f, i in scored[:2]:
        r = minimize(
            score,
            starts[i].reshape(-1),
            method="Nelder-Mead",
            options={"maxiter": int(iters), "xatol": 1e-4, "fatol": 1e-6},
        )
        if r.fun < best_f:
            best_f, best_z = float(r.fun), r.x
    return best_z.reshape(m, n), -float(best_f)


def lqr_gain(
    init: Any,
    system: nn.Module,
    M: int,
    sigma: Sequence[float],
    alpha: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    generator: torch.Generator,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``(K [m, n], P [n, n], info)`` of an ``init`` spec section (:class:`InitSpec`): the
    discrete LQR gain for its ``Q``, ``R`` (or its ``K``), improved by :func:`search_gain`
    for the ``M``-step condition with ``sigma``, ``alpha`` when ``init.search_iters > 0``;
    ``P`` is the Riccati matrix, or the gain's own closed-loop certificate
    (:func:`closed_loop_lyapunov` of ``Q + K^T R K``) when the gain is not the LQR one. The
    search draws its samples from ``generator``."""
    A, B = linearise(system)
    n, m = B.shape
    Q, R = _matrix(init.Q, n), _matrix(init.R, m)
    K_lqr, P, _ = dlqr(A, B, Q, R, method="scipy")
    K = np.asarray(init.K, dtype=float) if init.K is not None else K_lqr
    searched = None
    if init.search_iters > 0:
        K, frac = search_gain(
            system,
            A,
            B,
            K,
            Q,
            R,
            int(M),
            sigma,
            alpha,
            lower,
            upper,
            int(init.level_samples),
            int(init.search_iters),
            generator,
        )
        searched = {"iters": int(init.search_iters), "fraction": frac}
    stable = bool(np.abs(np.linalg.eigvals(A - B @ K)).max() < 1.0)
    if (init.K is not None or searched is not None) and stable:
        P = closed_loop_lyapunov(A, B, K, Q + K.T @ R @ K)  # the gain's own certificate
    return K, P, {"closed_loop_stable": stable, "gain_search": searched}


def initialise(
    spec: Any,
    system: nn.Module,
    controller: nets.Controller,
    lyapunov: nn.Module,
    lower: torch.Tensor,
    upper: torch.Tensor,
    generator: torch.Generator,
) -> dict[str, Any]:
    """Apply ``spec.init`` (``lqr`` or ``random``) in place; returns what was done (for meta)."""
    init = spec.init
    if init.method == "random":
        return {"method": "random"}
    M, sigma, alpha = int(spec.condition.M), spec.sigma, spec.alpha_value_train
    K, P, info = lqr_gain(init, system, M, sigma, alpha, lower, upper, generator)
    set_linear(controller, K, float(init.noise), generator)
    level = clean_level(
        system,
        controller,
        P,
        M,
        sigma,
        alpha,
        lower,
        upper,
        int(init.level_samples),
        generator,
    )
    if not math.isfinite(level):  # the condition held everywhere sampled: fill X
        d = (upper - lower).double().cpu().numpy() / 2
        level = float(d @ P @ d)
    rho = float(spec.rho.value)
    scale = rho / (float(init.level) * level)
    err = fit_lyapunov(
        lyapunov, P, scale, lower, upper, steps=int(init.fit_steps), generator=generator
    )
    return {
        "method": "lqr",
        "K": K.tolist(),
        "closed_loop_stable": info["closed_loop_stable"],
        "gain_search": info["gain_search"],
        "P": P.tolist(),
        "clean_level": level,
        "scale": scale,
        "fit_rel_rms": err,
    }
