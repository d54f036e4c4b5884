"""Benchmark / test graphs for the bound engine, as plain torch modules (random weights).

- :class:`PendulumDecrease`: the pendulum generalized-decrease graph, outputs
  ``[F, x_{k+1}, ..., x_{k+M}]`` with ``F = (1/M) sum_i sigma_i V(x_{k+i}) - (1 - alpha) V(x)``
  (eq:verifier_condition), controller 2-8-8-8-1 LeakyReLU(0.01) clamped to +-6,
  ``V = |phi(x) - phi(0)| + 0.01 ||x||^2`` with phi 2-16-16-8-1 LeakyReLU(0.01), and the
  Appendix F pendulum (explicit Euler, dt = 0.05).
- :class:`PathTrackingQuadratic`: path tracking (dynamics of the external cases in
  ``tests/data/external``: ``f = [v sin(th), v u / L - cos(th) / (R / v - sin(th))]``),
  ReLU controller clamped to +-0.84, quadratic ``V = x^T P x``; outputs ``[F, x_{k+1..k+M}]``.
- :class:`TanhBilinear`: tanh/sigmoid layers with bilinear terms (products of bounded tensors).

These do not depend on the product's unroll module; they only exercise the engine.
"""

from __future__ import annotations

import torch
from torch import nn

from lyapverify.nets import mlp


class Pendulum(nn.Module):
    """Appendix F pendulum, explicit Euler: ``(x [B, 2], u [B, 1]) -> x_next [B, 2]``."""

    def __init__(self, g=9.81, m=0.15, l=0.5, beta=0.1, dt=0.05):
        super().__init__()
        self.g, self.m, self.l, self.beta, self.dt = g, m, l, beta, dt

    def forward(self, x, u):
        th, om = x[:, 0:1], x[:, 1:2]
        ml2 = self.m * self.l**2
        acc = self.g / self.l * torch.sin(th) - self.beta / ml2 * om + u / ml2
        return torch.cat([th + self.dt * om, om + self.dt * acc], dim=1)


class _MStepDecrease(nn.Module):
    """``x [B, n] -> [F, x_{k+1..k+M}]`` (eq:verifier_condition with constant sigma); the
    subclass supplies ``controller``, ``plant``, ``V``, ``M``, ``sigma``, ``alpha``, ``u_max``."""

    def forward(self, x):
        xs = []
        xk = x
        for _ in range(self.M):
            u = torch.clamp(self.controller(xk), -self.u_max, self.u_max)
            xk = self.plant(xk, u)
            xs.append(xk)
        F = sum(s * self.V(xi) for s, xi in zip(self.sigma, xs, strict=True)) / self.M
        F = F - (1.0 - self.alpha) * self.V(x)
        return torch.cat([F] + xs, dim=1)


class PendulumDecrease(_MStepDecrease):
    """``x [B, 2] -> [F, x_{k+1}, ..., x_{k+M}]`` (``[B, 1 + 2M]``)."""

    def __init__(self, M=1, sigma=None, alpha=0.01, seed=0, u_max=6.0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.M = M
        self.sigma = tuple(sigma) if sigma is not None else (1.0,) * M
        self.alpha = alpha
        self.u_max = u_max
        with torch.random.fork_rng():
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
            self.controller = mlp(2, [8, 8, 8], 1)
            self.phi = mlp(2, [16, 16, 8], 1)
        self.plant = Pendulum()
        self.register_buffer("x0", torch.zeros(1, 2))

    def V(self, x):
        return (self.phi(x) - self.phi(self.x0)).abs() + 0.01 * (x * x).sum(dim=1, keepdim=True)


class PathTracking(nn.Module):
    """``(x [B, 2], u [B, 1]) -> x_next``; x = (d_e, theta_e), the external cases' formula."""

    def __init__(self, speed=2.0, length=1.0, radius=10.0, dt=0.05):
        super().__init__()
        self.v, self.L, self.R, self.dt = speed, length, radius, dt

    def forward(self, x, u):
        th = x[:, 1:2]
        s = torch.sin(th)
        dd = self.v * s
        dth = self.v * u / self.L - torch.cos(th) / (self.R / self.v - s)
        return x + self.dt * torch.cat([dd, dth], dim=1)


class PathTrackingQuadratic(_MStepDecrease):
    """``x [B, 2] -> [F, x_{k+1..k+M}]`` with ``V = x^T P x``, P = 0.01 I + R^T R."""

    def __init__(self, M=1, sigma=None, alpha=0.01, seed=0, u_max=0.84):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.M = M
        self.sigma = tuple(sigma) if sigma is not None else (1.0,) * M
        self.alpha = alpha
        self.u_max = u_max
        with torch.random.fork_rng():
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
            self.controller = mlp(2, [8, 8, 8], 1, "relu")
            R = torch.randn(2, 2) * 0.5
        self.register_buffer("P", 0.01 * torch.eye(2) + R.T @ R)
        self.plant = PathTracking()

    def V(self, x):
        return (x * (x @ self.P)).sum(dim=1, keepdim=True)


class TanhBilinear(nn.Module):
    """``x [B, 3] -> [B, 4]``: tanh/sigmoid layers, their elementwise product, and x0 * x1."""

    def __init__(self, seed=0, width=16):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng():
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
            self.a = nn.Linear(3, width)
            self.b = nn.Linear(3, width)
            self.c = nn.Linear(width, width)
            self.out = nn.Linear(width, 3)

    def forward(self, x):
        h = torch.tanh(self.a(x)) * torch.sigmoid(self.b(x))
        h = torch.tanh(self.c(h))
        y = self.out(h)
        p = x[:, 0:1] * x[:, 1:2] + torch.sigmoid(y[:, 0:1]) * y[:, 1:2]
        return torch.cat([y, p], dim=1)


def random_boxes(B, n, lo=-12.0, hi=12.0, seed=0, min_exp=2.0, max_exp=8.0, dtype=torch.float32):
    """Random sub-boxes of ``[lo, hi]^n``: half-widths ``(hi - lo)/2 * 2^-U(min_exp, max_exp)``."""
    g = torch.Generator().manual_seed(seed)
    half = (hi - lo) / 2 * 2.0 ** -(min_exp + (max_exp - min_exp) * torch.rand(B, n, generator=g))
    c = lo + half + (hi - lo - 2 * half) * torch.rand(B, n, generator=g)
    return (c - half).to(dtype), (c + half).to(dtype)
