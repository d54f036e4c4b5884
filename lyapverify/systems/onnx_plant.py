"""A user's plant given as an ONNX graph ``(x: [B, n], u: [B, m]) -> x_next: [B, n]``.

The graph is checked when loaded: two inputs and one output whose declared shapes match
``n`` and ``m`` (taken from the spec's ``x_eq``/``u_eq``, or from the file when the spec
gives none), finite weights, and an evaluation on a probe batch. Anything wrong is a
one-line :class:`ModelError` naming the file. ``x_eq`` defaults to 0, ``u_eq`` to 0,
control limits to none.

``(x_eq, u_eq)`` must be an equilibrium, ``f(x_eq, u_eq) = x_eq`` up to
:func:`lyapverify.problem.equilibrium_tolerance`; a verify spec whose pair is not one is
refused when its problem is built (:func:`lyapverify.problem.check_plant_equilibrium`),
naming ``system.x_eq``, or ``system.u_eq`` where the spec gives only ``u_eq``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch

from lyapverify.errors import ModelError
from lyapverify.onnx_io import (
    check_finite_weights,
    check_io,
    declared_dims,
    graph_inputs,
    probe,
    read_onnx,
    torch_module,
)
from lyapverify.systems.base import System


class OnnxPlant(System):
    name = "onnx"
    defaults: dict = {}

    def __init__(
        self,
        path: str | Path,
        *,
        x_eq: Sequence[float] | None = None,
        u_eq: Sequence[float] | None = None,
        u_lower: Sequence[float] | None = None,
        u_upper: Sequence[float] | None = None,
        domain_lower: Sequence[float] | None = None,
        domain_upper: Sequence[float] | None = None,
        state_names: Sequence[str] | None = None,
    ):
        super().__init__({})
        where = str(path)
        self.path = Path(path)
        model = read_onnx(path, "plant")
        check_finite_weights(model, where)
        ins = graph_inputs(model)
        if len(ins) != 2:
            raise ModelError(
                f"plant has {len(ins)} inputs, expected 2 (x [B, n], u [B, m])", where=where
            )
        declared = [declared_dims(i) for i in ins]
        n = len(x_eq) if x_eq is not None else _declared_width(declared[0])
        m = len(u_eq) if u_eq is not None else _declared_width(declared[1])
        if n is None or m is None:
            raise ModelError(
                "plant input shapes are not declared; give system.x_eq and system.u_eq", where=where
            )
        check_io(model, where, "plant", [n, m], n, ["x", "u"])
        self.graph = torch_module(self.path, where)
        probe(self.graph, where, "plant", [n, m], n)
        self.state_names = tuple(state_names or [f"x{i}" for i in range(n)])
        self.control_names = tuple(f"u{i}" for i in range(m))
        self.set_limits(
            x_eq=list(x_eq) if x_eq is not None else [0.0] * n,
            u_eq=list(u_eq) if u_eq is not None else [0.0] * m,
            u_lower=list(u_lower) if u_lower is not None else [-math.inf] * m,
            u_upper=list(u_upper) if u_upper is not None else [math.inf] * m,
            domain_lower=list(domain_lower) if domain_lower is not None else [-1.0] * n,
            domain_upper=list(domain_upper) if domain_upper is not None else [1.0] * n,
        )
        for key, size in (("u_lower", m), ("u_upper", m), ("domain_lower", n), ("domain_upper", n)):
            if getattr(self, key).numel() != size:
                raise ModelError(
                    f"{key} has {getattr(self, key).numel()} entries, expected {size}", where=where
                )
        self.params = {"onnx": str(self.path)}

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, n]``, ``u: [B, m]`` -> ``x_next: [B, n]``."""
        return self.graph(x, u)


def _declared_width(dims) -> int | None:
    if dims is None or len(dims) != 2 or not isinstance(dims[1], int):
        return None
    return int(dims[1])
