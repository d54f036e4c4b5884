"""Reading a user's ONNX model and checking it before any work starts.

Every problem is a one-line :class:`ModelError` naming the file: unreadable file,
NaN/inf weights, inputs or outputs whose shapes do not match the system. The torch
module that evaluates the graph comes from the bound engine's graph loader
(``lyapverify.bounds.graph``), so that what we simulate is what we bound.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from lyapverify.errors import ModelError


def read_onnx(path: str | Path, role: str = "model") -> onnx.ModelProto:
    """Load ``path`` as an ONNX model, or raise a one-line ModelError."""
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{role} file not found", where=str(p))
    try:
        model = onnx.load(str(p))
        onnx.checker.check_model(model)
    except Exception as err:  # onnx raises many types; all mean "not a usable ONNX file"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelError(f"not a valid ONNX {role}: {first}", where=str(p)) from None
    return model


def check_finite_weights(model: onnx.ModelProto, where: str) -> None:
    """Raise if any initializer or Constant tensor holds NaN or inf."""
    tensors = [(t.name, t) for t in model.graph.initializer]
    for node in model.graph.node:
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.type == onnx.AttributeProto.TENSOR:
                    tensors.append((node.name or node.output[0], a.t))
    for name, t in tensors:
        arr = numpy_helper.to_array(t)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            raise ModelError(f"weight {name!r} contains NaN or inf", where=where)


def graph_inputs(model: onnx.ModelProto) -> list[onnx.ValueInfoProto]:
    """The graph's real inputs (initializers listed as inputs by old exporters excluded)."""
    init = {t.name for t in model.graph.initializer}
    return [i for i in model.graph.input if i.name not in init]


def declared_dims(vi: onnx.ValueInfoProto) -> list[int | str | None] | None:
    tt = vi.type.tensor_type
    if not tt.HasField("shape"):
        return None
    out: list[int | str | None] = []
    for d in tt.shape.dim:
        if d.HasField("dim_value"):
            out.append(int(d.dim_value))
        elif d.HasField("dim_param"):
            out.append(d.dim_param)
        else:
            out.append(None)
    return out


def _fmt(dims: Sequence[int | str | None] | None) -> str:
    if dims is None:
        return "unknown"
    return "[" + ", ".join("?" if d is None else str(d) for d in dims) + "]"


def check_io(
    model: onnx.ModelProto,
    where: str,
    role: str,
    input_dims: Sequence[int],
    output_dim: int,
    input_labels: Sequence[str] | None = None,
) -> None:
    """Declared shapes: inputs ``[B, input_dims[i]]``, a single output ``[B, output_dim]``."""
    labels = list(input_labels or [f"input {i}" for i in range(len(input_dims))])
    ins = graph_inputs(model)
    if len(ins) != len(input_dims):
        raise ModelError(
            f"{role} has {len(ins)} inputs, expected {len(input_dims)} "
            f"({', '.join(f'{lab} [B, {d}]' for lab, d in zip(labels, input_dims, strict=True))})",
            where=where,
        )
    for vi, want, label in zip(ins, input_dims, labels, strict=True):
        dims = declared_dims(vi)
        if dims is not None and (len(dims) != 2 or dims[1] not in (want, None)):
            raise ModelError(
                f"{role} input {vi.name!r} ({label}) has shape {_fmt(dims)}, expected [B, {want}]",
                where=where,
            )
    outs = list(model.graph.output)
    if len(outs) != 1:
        raise ModelError(
            f"{role} has {len(outs)} outputs, expected 1 of shape [B, {output_dim}]", where=where
        )
    dims = declared_dims(outs[0])
    if dims is not None and (len(dims) != 2 or dims[1] not in (output_dim, None)):
        raise ModelError(
            f"{role} output {outs[0].name!r} has shape {_fmt(dims)}, expected [B, {output_dim}]",
            where=where,
        )


def torch_module(model: onnx.ModelProto | str | Path, where: str) -> nn.Module:
    """A differentiable torch module evaluating the ONNX graph (the bound engine's loader,
    so an unsupported operator is reported here, naming op type, node and file)."""
    from lyapverify.bounds.loader import load_graph  # the bound engine's parser
    from lyapverify.errors import UnsupportedOperatorError

    try:
        return load_graph(model).as_module()
    except UnsupportedOperatorError as err:
        if err.where:
            raise
        raise UnsupportedOperatorError(err.op_type, err.node_name, where=where) from None


def probe(
    module: nn.Module, where: str, role: str, input_dims: Sequence[int], output_dim: int
) -> None:
    """Run the module on a small batch and check the output shape ``[B, output_dim]``."""
    g = torch.Generator().manual_seed(0)
    B = 3
    inputs = [torch.rand(B, d, generator=g) for d in input_dims]
    try:
        with torch.no_grad():
            out = module(*inputs)
    except ModelError:
        raise
    except Exception as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelError(
            f"{role} cannot be evaluated on inputs of shape "
            f"{', '.join(f'[{B}, {d}]' for d in input_dims)}: {first}",
            where=where,
        ) from None
    if isinstance(out, (tuple, list)):
        out = out[0]
    if tuple(out.shape) != (B, output_dim):
        raise ModelError(
            f"{role} output has shape {list(out.shape)} on a batch of {B}, expected [{B}, {output_dim}]",
            where=where,
        )


def load_checked(
    path: str | Path,
    role: str,
    input_dims: Sequence[int],
    output_dim: int,
    input_labels: Sequence[str] | None = None,
) -> nn.Module:
    """Read, check (weights, declared and evaluated shapes) and wrap an ONNX model."""
    where = str(path)
    model = read_onnx(path, role)
    check_finite_weights(model, where)
    check_io(model, where, role, input_dims, output_dim, input_labels)
    module = torch_module(Path(path), where)
    probe(module, where, role, input_dims, output_dim)
    return module
