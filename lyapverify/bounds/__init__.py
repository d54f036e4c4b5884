"""Bound propagation over ONNX graphs: IBP, CROWN and alpha-CROWN (sound, batched, torch).

Public API:

- ``load_graph(model, *, input_shapes=None, example_inputs=None) -> Graph``
- ``GraphModule(graph)`` / ``graph.as_module()``: the graph as a ``torch.nn.Module``
- ``BoundedGraph(model, *, dtype=torch.float32, device="cpu")``: built once, bounds many
  batches: ``bg.bound(lower, upper, C=..., method=...) -> BoundResult``, ``bg.forward(x)``
- ``compute_bounds(model, lower, upper, method="crown", **kw) -> (lb, ub)``

Inputs are all graph inputs flattened per sample and concatenated in graph order; outputs
likewise.
"""

from __future__ import annotations

from lyapverify.bounds.engine import (
    AlphaState,
    BoundedGraph,
    BoundResult,
    Intermediate,
    compute_bounds,
)
from lyapverify.bounds.graph import Graph, GraphModule
from lyapverify.bounds.loader import load_graph

__all__ = [
    "AlphaState",
    "BoundResult",
    "BoundedGraph",
    "Graph",
    "GraphModule",
    "Intermediate",
    "compute_bounds",
    "load_graph",
]
