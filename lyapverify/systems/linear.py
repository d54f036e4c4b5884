"""A discrete-time linear plant ``x_next = A x + B u`` (equilibrium at the origin).

Parameters (all from the spec's ``system.params``):

- ``A`` ``[n, n]`` and ``B`` ``[n, m]`` (required; discrete time, no ``dt``);
- ``u_lower``, ``u_upper`` ``[m]``: control limits (default none, i.e. +-inf);
- ``domain_lower``, ``domain_upper`` ``[n]``: the default domain X (default ``[-1, 1]^n``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from lyapverify.errors import SpecError
from lyapverify.systems.base import System


def _matrix(value: Any, key: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SpecError(f"{key}: expected a matrix of numbers", where=where) from None
    if a.ndim == 0:
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise SpecError(
            f"{key}: expected a matrix (list of rows), got {a.ndim} dimensions", where=where
        )
    if not np.all(np.isfinite(a)):
        raise SpecError(f"{key}: entries must be finite", where=where)
    return a


def _vector(value: Any, key: str, size: int, where: str, default: float) -> np.ndarray:
    if value is None:
        return np.full(size, default)
    a = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if a.shape != (size,):
        raise SpecError(f"{key}: expected {size} entries, got {a.size}", where=where)
    if np.any(np.isnan(a)):
        raise SpecError(f"{key}: entries must be numbers", where=where)
    return a


class LinearSystem(System):
    name = "linear"
    defaults = {
        "A": None,
        "B": None,
        "u_lower": None,
        "u_upper": None,
        "domain_lower": None,
        "domain_upper": None,
    }

    def __init__(self, params: Mapping[str, Any] | None = None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        for key in ("A", "B"):
            if p[key] is None:
                raise SpecError(f"{key}: required for the linear system", where=where)
        A, B = _matrix(p["A"], "A", where), _matrix(p["B"], "B", where)
        n = A.shape[0]
        if A.shape != (n, n):
            raise SpecError(
                f"A: expected a square matrix, got {A.shape[0]}x{A.shape[1]}", where=where
            )
        if B.shape[0] != n:
            raise SpecError(f"B: expected {n} rows like A, got {B.shape[0]}", where=where)
        m = B.shape[1]
        u_lo = _vector(p["u_lower"], "u_lower", m, where, -math.inf)
        u_up = _vector(p["u_upper"], "u_upper", m, where, math.inf)
        lo = _vector(p["domain_lower"], "domain_lower", n, where, -1.0)
        up = _vector(p["domain_upper"], "domain_upper", n, where, 1.0)
        if np.any(u_lo >= u_up):
            raise SpecError("u_lower: must be below u_upper", where=where)
        if np.any(lo >= up) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(up))):
            raise SpecError("domain_lower: must be finite and below domain_upper", where=where)
        self.state_names = tuple(f"x{i}" for i in range(n))
        self.control_names = tuple(f"u{i}" for i in range(m))
        self.set_limits(
            x_eq=np.zeros(n),
            u_eq=np.zeros(m),
            u_lower=u_lo,
            u_upper=u_up,
            domain_lower=lo,
            domain_upper=up,
        )
        dtype = torch.get_default_dtype()
        self.register_buffer("A", torch.as_tensor(A, dtype=dtype))
        self.register_buffer("B", torch.as_tensor(B, dtype=dtype))

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, n]``, ``u: [B, m]`` -> ``x_next = x A^T + u B^T: [B, n]``."""
        return x @ self.A.T + u @ self.B.T
