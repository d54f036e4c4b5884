"""Loading a model for the bound engine: parse it (:mod:`lyapverify.bounds.graph`) and compile
its bound plan once (:mod:`lyapverify.bounds.plan`), so that an operator without a bound rule
fails when the model is loaded, not when it is first bounded."""

from __future__ import annotations

import torch

from lyapverify.bounds.graph import Graph, parse_graph
from lyapverify.bounds.plan import compile_plan


def load_graph(
    model,
    *,
    input_shapes=None,
    example_inputs=None,
) -> Graph:
    """Load and validate a model as a :class:`Graph`.

    Args:
        model: ``.onnx`` path (str/Path), ``onnx.ModelProto``, ``torch.nn.Module`` or a
            :class:`Graph` (returned as is).
        input_shapes: per-sample input shapes (batch excluded), one per graph input: a tuple of
            ints for a single input, a list of tuples, or a dict name -> tuple. Needed for a
            module without ``example_inputs`` and for ONNX inputs whose feature dims are symbolic.
        example_inputs: for a module: a tensor or tuple of tensors (batch-leading) to export with.

    Raises:
        ModelError: unreadable model, symbolic feature dims, a value that mixes the batch axis.
        UnsupportedOperatorError: an operator (or usage of one) the bound engine has no rule for.
    """
    if isinstance(model, Graph):
        return model
    graph = parse_graph(model, input_shapes=input_shapes, example_inputs=example_inputs)
    # every node must also have a bound rule (e.g. Pow needs exponent 1, 2, 0.5 or -1)
    with torch.no_grad():
        compile_plan(graph)
    return graph
