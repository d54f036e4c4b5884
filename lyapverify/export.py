"""Export a torch module to ONNX and check the file against onnxruntime.

``to_onnx`` uses the legacy TorchScript exporter (``dynamo=False``), opset 17, a dynamic
batch axis ``B`` and named inputs/outputs, with constant folding (so ``net(x*)`` and
``eps I + R^T R`` become constants). ``check_onnx`` evaluates the file with onnxruntime
and the module with torch on the same samples and raises when they disagree.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from lyapverify.errors import LyapverifyError


class ExportMismatchError(LyapverifyError):
    """The exported ONNX file does not compute what the torch module computes (a bug)."""


def _as_tuple(example: Any) -> tuple[torch.Tensor, ...]:
    return tuple(example) if isinstance(example, (tuple, list)) else (example,)


def to_onnx(
    module: nn.Module,
    example: torch.Tensor | Sequence[torch.Tensor],
    path: str | Path | None = None,
    opset: int = 17,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
    fold: bool = True,
) -> onnx.ModelProto:
    """Export ``module`` (evaluated on ``example``; one tensor or a tuple) and return the model.

    Every input and output gets a dynamic batch axis ``B`` (axis 0). Default names:
    ``x`` for one input (``x0, x1, ...`` for several), ``y`` for the output. When ``path``
    is given the file is written there too. ``fold`` runs :func:`fold_constants`. The export runs in float32 or float64 as the
    module and example are.
    """
    args = _as_tuple(example)
    if input_names is None:
        input_names = ["x"] if len(args) == 1 else [f"x{i}" for i in range(len(args))]
    input_names = list(input_names)
    output_names = list(output_names or ["y"])
    dynamic = {name: {0: "B"} for name in input_names + output_names}
    was_training = module.training
    module.eval()
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                args,
                buf,
                dynamo=False,
                opset_version=opset,
                do_constant_folding=True,
                input_names=input_names,
                output_names=output_names,
                dynamic_axes=dynamic,
            )
    finally:
        module.train(was_training)
    model = onnx.load_from_string(buf.getvalue())
    onnx.checker.check_model(model)
    if fold:
        model = fold_constants(model)
    if path is not None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        onnx.save(model, str(p))
    return model


def onnxruntime_session(model: onnx.ModelProto | str | Path):
    """A single-threaded CPU onnxruntime session (independent of our own evaluator)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def run_onnxruntime(
    model: onnx.ModelProto | str | Path, *inputs: np.ndarray | torch.Tensor
) -> np.ndarray:
    """Evaluate the first output with onnxruntime; inputs in graph order."""
    sess = onnxruntime_session(model)
    feeds = {}
    for spec, val in zip(sess.get_inputs(), inputs, strict=True):
        arr = val.detach().cpu().numpy() if isinstance(val, torch.Tensor) else np.asarray(val)
        want = np.float64 if spec.type == "tensor(double)" else np.float32
        feeds[spec.name] = arr.astype(want)
    return sess.run(None, feeds)[0]


def check_onnx(
    path: str | Path | onnx.ModelProto,
    module: nn.Module,
    samples: torch.Tensor | Sequence[torch.Tensor],
    atol: float = 1e-4,
    rtol: float = 1e-5,
) -> dict[str, Any]:
    """Compare onnxruntime on ``path`` with ``module`` on ``samples`` (``[N, n]`` or a tuple).

    Per entry: ``abs = |ort - torch|``; ``rel = abs / max(1, |torch|)``; and, because outputs
    like ``-F`` are differences of large terms, ``scaled = abs / max(1, max |torch| over the
    output column)``. Passes when every entry is finite where torch's is (and infinite
    alike) and ``max abs <= atol`` or ``max rel <= rtol`` or ``max scaled <= rtol``; raises
    :class:`ExportMismatchError` otherwise. Returns ``{samples, max_abs_err, max_rel_err,
    max_scaled_err, atol, rtol, passed}`` for the report.
    """
    args = _as_tuple(samples)
    with torch.no_grad():
        ref = module(*args).detach().cpu().double().numpy()
    got = run_onnxruntime(path, *args).astype(np.float64)
    if got.shape != ref.shape:
        raise ExportMismatchError(
            f"onnxruntime output shape {got.shape} != torch output shape {ref.shape}"
        )
    ref2 = ref.reshape(ref.shape[0], -1)
    got2 = got.reshape(got.shape[0], -1)
    finite = np.isfinite(ref2) & np.isfinite(got2)
    bad = ~(finite | ((~np.isfinite(ref2)) & (got2 == ref2)))
    err = np.where(finite, np.abs(got2 - ref2), 0.0)
    col_scale = np.maximum(
        1.0, np.where(np.isfinite(ref2), np.abs(ref2), 0.0).max(axis=0, initial=0.0)
    )
    max_abs = float(err.max(initial=0.0))
    max_rel = float((err / np.maximum(1.0, np.where(finite, np.abs(ref2), 1.0))).max(initial=0.0))
    max_scaled = float((err / col_scale).max(initial=0.0))
    result = {
        "samples": int(args[0].shape[0]),
        "max_abs_err": max_abs,
        "max_rel_err": max_rel,
        "max_scaled_err": max_scaled,
        "atol": float(atol),
        "rtol": float(rtol),
        "passed": bool(
            not bad.any() and (max_abs <= atol or max_rel <= rtol or max_scaled <= rtol)
        ),
    }
    if not result["passed"]:
        where = f" ({path})" if isinstance(path, (str, Path)) else ""
        raise ExportMismatchError(
            f"ONNX export{where} disagrees with torch: max abs error {max_abs:.3g}, "
            f"max relative error {max_rel:.3g}, max column-scaled error {max_scaled:.3g}, "
            f"non-finite mismatches {int(bad.sum())}"
        )
    return result


def fold_constants(model: onnx.ModelProto) -> onnx.ModelProto:
    """Evaluate every node whose inputs are all constant and store its outputs as initializers.

    The legacy exporter does not fold e.g. ``Gemm`` on a constant (``net(x*)``) or
    ``EyeLike`` (``torch.eye``); this pass does, with onnx's reference evaluator, so that
    the bound engine sees only the operators that depend on the input.
    """
    from onnx import helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    graph = model.graph
    consts: dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    opset = [o for o in model.opset_import]
    kept: list[onnx.NodeProto] = []
    for node in graph.node:
        inputs = [i for i in node.input if i]
        if node.op_type == "Constant" or (inputs and all(i in consts for i in inputs)):
            if node.op_type in (
                "RandomNormal",
                "RandomUniform",
                "RandomNormalLike",
                "RandomUniformLike",
            ):
                kept.append(node)
                continue
            sub = helper.make_model(
                helper.make_graph(
                    [node],
                    "fold",
                    [],
                    [helper.make_empty_tensor_value_info(o) for o in node.output if o],
                    initializer=[
                        numpy_helper.from_array(consts[i], i) for i in dict.fromkeys(inputs)
                    ],
                ),
                opset_imports=opset,
                ir_version=model.ir_version,
            )
            outs = ReferenceEvaluator(sub).run(None, {})
            for name, val in zip([o for o in node.output if o], outs, strict=True):
                consts[name] = np.asarray(val)
            continue
        kept.append(node)
    used = {i for n in kept for i in n.input} | {o.name for o in graph.output}
    new_init = [
        numpy_helper.from_array(np.ascontiguousarray(v), k) for k, v in consts.items() if k in used
    ]
    del graph.node[:]
    graph.node.extend(kept)
    del graph.initializer[:]
    graph.initializer.extend(new_init)
    # Graph inputs that are initializers (old exporters) must stay consistent.
    real_inputs = [i for i in graph.input if i.name not in consts]
    del graph.input[:]
    graph.input.extend(real_inputs)
    onnx.checker.check_model(model)
    return model
