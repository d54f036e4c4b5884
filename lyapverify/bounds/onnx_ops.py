"""Torch implementations of the ONNX operators the bound engine accepts (forward values).

One function per operator: ``fn(node, inputs) -> list[Tensor]``. ``inputs`` holds one entry per
node input (``None`` for an omitted optional input, or for a batch-dependent shape tensor that the
loader replaced by ``node.out_feat``). The same functions serve four uses:

- probing shapes and constant-folding at load time (full ONNX semantics, concrete shapes);
- :class:`GraphModule`'s forward (batched, any dtype/device, differentiable, traceable by
  ``torch.onnx.export``: shape-changing ops use ``x.shape[0]`` plus the per-sample output shape
  ``node.out_feat`` recorded at load time, so a re-export keeps the dynamic batch axis);
- evaluating parameter-derived constants (e.g. ``Transpose(weight)``) with live parameters;
- extracting the matrix of an affine operator by evaluating it on a basis (see ``plan.py``).

Data tensors are always batch-leading ``[B, *feat]``; the loader checks this.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# ONNX TensorProto data types -> torch dtypes (the ones exported graphs use).
ONNX_DTYPES = {
    1: torch.float32,
    2: torch.uint8,
    3: torch.int8,
    5: torch.int16,
    6: torch.int32,
    7: torch.int64,
    9: torch.bool,
    10: torch.float16,
    11: torch.float64,
    16: torch.bfloat16,
}
FLOAT_TYPES = {1, 10, 11, 16}

INT64_MAX = 2**63 - 1


def ints(t) -> list[int]:
    """A constant int tensor / list / scalar as a list of Python ints."""
    if t is None:
        return []
    if isinstance(t, torch.Tensor):
        return [int(v) for v in t.reshape(-1).tolist()]
    if isinstance(t, (list, tuple)):
        return [int(v) for v in t]
    return [int(t)]


def _feat(node, i: int = 0):
    f = node.out_feat[i] if node.out_feat and i < len(node.out_feat) else None
    return None if f is None else tuple(f)


def _same_float(a: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Cast float constant ``a`` to the float dtype/device of ``ref`` (data) when both are float."""
    if a.is_floating_point() and ref.is_floating_point():
        if a.dtype != ref.dtype or a.device != ref.device:
            return a.to(dtype=ref.dtype, device=ref.device)
    elif a.device != ref.device:
        return a.to(ref.device)
    return a


def _align(*xs):
    """Bring float operands of an elementwise op to a common float dtype and device."""
    fl = [x for x in xs if isinstance(x, torch.Tensor) and x.is_floating_point()]
    if len(fl) < 2:
        return xs
    dtype = max((t.dtype for t in fl), key=lambda d: torch.finfo(d).bits)
    dev = next((t.device for t in fl if t.device.type != "cpu"), fl[0].device)
    out = []
    for x in xs:
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            if x.dtype != dtype or x.device != dev:
                x = x.to(dtype=dtype, device=dev)
        out.append(x)
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# arithmetic


def op_add(node, x):
    a, b = _align(x[0], x[1])
    return [a + b]


def op_sub(node, x):
    a, b = _align(x[0], x[1])
    return [a - b]


def op_mul(node, x):
    a, b = _align(x[0], x[1])
    return [a * b]


def op_div(node, x):
    a, b = _align(x[0], x[1])
    if not a.is_floating_point() and not b.is_floating_point():
        return [torch.div(a, b, rounding_mode="trunc")]
    return [a / b]


def op_sum(node, x):
    xs = _align(*x)
    out = xs[0]
    for t in xs[1:]:
        out = out + t
    return [out]


def op_neg(node, x):
    return [-x[0]]


def op_identity(node, x):
    return [x[0]]


def op_reciprocal(node, x):
    return [torch.reciprocal(x[0])]


def op_pow(node, x):
    a, b = _align(x[0], x[1])
    if b.dim() == 0 or b.numel() == 1:
        e = float(b.reshape(-1)[0]) if not b.requires_grad else b
        if isinstance(e, float) and e == 2.0:
            return [a * a]
        return [torch.pow(a, e)]
    return [torch.pow(a, b)]


def op_gemm(node, x):
    a, b = x[0], x[1]
    c = x[2] if len(x) > 2 else None
    if node.attrs.get("transA", 0):
        a = a.transpose(0, 1)
    if node.attrs.get("transB", 0):
        b = b.transpose(0, 1)
    a, b = _align(a, b)
    y = a @ b
    alpha = float(node.attrs.get("alpha", 1.0))
    if alpha != 1.0:
        y = y * alpha
    if c is not None:
        beta = float(node.attrs.get("beta", 1.0))
        c = _same_float(c, y)
        y = y + (c * beta if beta != 1.0 else c)
    return [y]


def op_matmul(node, x):
    a, b = _align(x[0], x[1])
    return [torch.matmul(a, b)]


# ---------------------------------------------------------------------------------------------
# elementwise nonlinearities


def op_relu(node, x):
    return [torch.relu(x[0])]


def op_leaky_relu(node, x):
    return [torch.nn.functional.leaky_relu(x[0], float(node.attrs.get("alpha", 0.01)))]


def op_tanh(node, x):
    return [torch.tanh(x[0])]


def op_sigmoid(node, x):
    return [torch.sigmoid(x[0])]


def op_sin(node, x):
    return [torch.sin(x[0])]


def op_cos(node, x):
    return [torch.cos(x[0])]


def op_abs(node, x):
    return [torch.abs(x[0])]


def op_exp(node, x):
    return [torch.exp(x[0])]


def op_sqrt(node, x):
    return [torch.sqrt(x[0])]


def op_softplus(node, x):
    return [torch.nn.functional.softplus(x[0])]


def clip_bounds(node, x):
    lo = x[1] if len(x) > 1 else None
    hi = x[2] if len(x) > 2 else None
    if lo is None and "min" in node.attrs:  # opset < 11
        lo = torch.tensor(float(node.attrs["min"]))
    if hi is None and "max" in node.attrs:
        hi = torch.tensor(float(node.attrs["max"]))
    return lo, hi


def op_clip(node, x):
    y = x[0]
    lo, hi = clip_bounds(node, x)
    if lo is not None:
        y = torch.maximum(y, _same_float(lo, y))
    if hi is not None:
        y = torch.minimum(y, _same_float(hi, y))
    return [y]


def op_max(node, x):
    xs = _align(*x)
    y = xs[0]
    for t in xs[1:]:
        y = torch.maximum(y, t)
    return [y]


def op_min(node, x):
    xs = _align(*x)
    y = xs[0]
    for t in xs[1:]:
        y = torch.minimum(y, t)
    return [y]


def op_softmax(node, x):
    return [torch.softmax(x[0], dim=int(node.attrs.get("axis", -1)))]


# ---------------------------------------------------------------------------------------------
# reductions


def _reduce_axes(node, x):
    if len(x) > 1 and x[1] is not None:
        axes = ints(x[1])
    else:
        axes = [int(a) for a in node.attrs.get("axes", [])]
    return axes


def op_reduce_sum(node, x):
    axes = _reduce_axes(node, x)
    keep = bool(node.attrs.get("keepdims", 1))
    if not axes:
        if node.attrs.get("noop_with_empty_axes", 0):
            return [x[0]]
        axes = list(range(x[0].dim()))
    return [torch.sum(x[0], dim=axes, keepdim=keep)]


def op_reduce_mean(node, x):
    axes = _reduce_axes(node, x)
    keep = bool(node.attrs.get("keepdims", 1))
    if not axes:
        if node.attrs.get("noop_with_empty_axes", 0):
            return [x[0]]
        axes = list(range(x[0].dim()))
    return [torch.mean(x[0], dim=axes, keepdim=keep)]


# ---------------------------------------------------------------------------------------------
# shape and indexing


def op_concat(node, x):
    xs = [t for t in x if t is not None]
    if any(t.is_floating_point() for t in xs):
        xs = list(_align(*xs))
        ref = next(t for t in xs if t.is_floating_point())
        xs = [t.to(ref.dtype) for t in xs]
    return [torch.cat(xs, dim=int(node.attrs["axis"]))]


def op_slice(node, x):
    data = x[0]
    starts, ends = ints(x[1]), ints(x[2])
    axes = ints(x[3]) if len(x) > 3 and x[3] is not None else list(range(len(starts)))
    steps = ints(x[4]) if len(x) > 4 and x[4] is not None else [1] * len(starts)
    y = data
    for s, e, a, st in zip(starts, ends, axes, steps, strict=True):
        a = a + data.dim() if a < 0 else a
        if a == 0 and node.out_feat:
            continue  # run time on a validated graph: a slice over the batch axis is full
        n = int(data.shape[a])
        if st > 0:
            s = s + n if s < 0 else s
            e = e + n if e < 0 else e
            s, e = min(max(s, 0), n), min(max(e, 0), n)
            idx = [slice(None)] * a + [slice(s, e, st)]
            y = y[tuple(idx)]
        else:
            s = s + n if s < 0 else s
            e = e + n if e < 0 else e
            s, e = min(max(s, -1), n - 1), min(max(e, -1), n - 1)
            ids = list(range(s, e, st))
            y = torch.index_select(y, a, torch.tensor(ids, dtype=torch.long, device=y.device))
    return [y]


def op_gather(node, x):
    data, idx = x[0], x[1]
    axis = int(node.attrs.get("axis", 0))
    axis = axis + data.dim() if axis < 0 else axis
    n = int(data.shape[axis])
    idx = idx.to(torch.long)
    ids = idx.reshape(-1)
    ids = torch.where(ids < 0, ids + n, ids).to(data.device)
    y = torch.index_select(data, axis, ids)
    shp = list(data.shape[:axis]) + list(idx.shape) + list(data.shape[axis + 1 :])
    return [y.reshape(shp)]


def _reshape_target(data, shape, allowzero):
    shape = list(shape)
    out = []
    for i, s in enumerate(shape):
        if s == 0 and not allowzero:
            out.append(int(data.shape[i]))
        else:
            out.append(s)
    return out


def op_reshape(node, x):
    f = _feat(node)
    if f is not None:
        return [x[0].reshape((x[0].shape[0],) + f)]
    tgt = _reshape_target(x[0], ints(x[1]), node.attrs.get("allowzero", 0))
    return [x[0].reshape(tgt)]


def op_flatten(node, x):
    f = _feat(node)
    if f is not None:
        return [x[0].reshape((x[0].shape[0],) + f)]
    axis = int(node.attrs.get("axis", 1))
    axis = axis + x[0].dim() if axis < 0 else axis
    a = int(np.prod(x[0].shape[:axis])) if axis > 0 else 1
    return [x[0].reshape(a, -1)]


def op_squeeze(node, x):
    f = _feat(node)
    if f is not None:
        return [x[0].reshape((x[0].shape[0],) + f)]
    axes = ints(x[1]) if len(x) > 1 and x[1] is not None else node.attrs.get("axes")
    if axes is None or len(axes) == 0:
        return [x[0].squeeze()]
    y = x[0]
    for a in sorted((a + y.dim() if a < 0 else a for a in axes), reverse=True):
        y = y.squeeze(a)
    return [y]


def op_unsqueeze(node, x):
    f = _feat(node)
    if f is not None:
        return [x[0].reshape((x[0].shape[0],) + f)]
    axes = ints(x[1]) if len(x) > 1 and x[1] is not None else list(node.attrs.get("axes", []))
    r = x[0].dim() + len(axes)
    y = x[0]
    for a in sorted(a + r if a < 0 else a for a in axes):
        y = y.unsqueeze(a)
    return [y]


def op_transpose(node, x):
    perm = node.attrs.get("perm")
    if perm is None:
        perm = list(range(x[0].dim()))[::-1]
    return [x[0].permute(*[int(p) for p in perm])]


def op_expand(node, x):
    f = _feat(node)
    if f is not None:
        return [x[0].expand((x[0].shape[0],) + f)]
    shape = ints(x[1])
    d = x[0]
    r = max(d.dim(), len(shape))
    ds = [1] * (r - d.dim()) + list(d.shape)
    ss = [1] * (r - len(shape)) + shape
    tgt = [max(a, b) if b != 1 else a for a, b in zip(ds, ss, strict=True)]
    return [d.reshape(ds).expand(tgt)]


def op_tile(node, x):
    f = _feat(node)
    if f is not None:
        reps = [int(a // b) for a, b in zip(f, x[0].shape[1:], strict=True)]
        return [x[0].repeat([1] + reps)]
    return [x[0].repeat(ints(x[1]))]


def op_shape(node, x):
    shp = list(x[0].shape)
    start = int(node.attrs.get("start", 0))
    end = node.attrs.get("end")
    shp = shp[start:] if end is None else shp[start : int(end)]
    return [torch.tensor(shp, dtype=torch.int64)]


def op_constant_of_shape(node, x):
    val = node.attrs.get("value")
    if val is None:
        val = torch.zeros(1, dtype=torch.float32)
    return [torch.full(ints(x[0]), val.reshape(-1)[0].item(), dtype=val.dtype)]


def op_cast(node, x):
    to = int(node.attrs["to"])
    t = x[0]
    if t.is_floating_point() and to in FLOAT_TYPES:
        return [t]  # keep the working float dtype (float32 / float64) of the bound engine
    return [t.to(ONNX_DTYPES[to])]


def op_dropout(node, x):
    return [x[0]] if len(node.outputs) == 1 else [x[0], torch.ones_like(x[0], dtype=torch.bool)]


def op_split(node, x):
    axis = int(node.attrs.get("axis", 0))
    if len(x) > 1 and x[1] is not None:
        sizes = ints(x[1])
    elif "split" in node.attrs:
        sizes = [int(s) for s in node.attrs["split"]]
    else:
        n = int(x[0].shape[axis])
        k = len(node.outputs)
        sizes = [math.ceil(n / k)] * (k - 1)
        sizes.append(n - sum(sizes))
    return list(torch.split(x[0], sizes, dim=axis))


def op_constant(node, x):
    a = node.attrs
    if "value" in a:
        return [a["value"]]
    if "value_float" in a:
        return [torch.tensor(float(a["value_float"]), dtype=torch.float32)]
    if "value_floats" in a:
        return [torch.tensor([float(v) for v in a["value_floats"]], dtype=torch.float32)]
    if "value_int" in a:
        return [torch.tensor(int(a["value_int"]), dtype=torch.int64)]
    if "value_ints" in a:
        return [torch.tensor([int(v) for v in a["value_ints"]], dtype=torch.int64)]
    raise ValueError("Constant without a supported value attribute")


def _cmp(fn):
    def op(node, x):
        a, b = _align(x[0], x[1])
        return [fn(a, b)]

    return op


def op_where(node, x):
    c, a, b = x[0], x[1], x[2]
    a, b = _align(a, b)
    return [torch.where(c.to(torch.bool), a, b)]


def op_not(node, x):
    return [torch.logical_not(x[0])]


def op_range(node, x):
    start, limit, delta = (t.reshape(()).item() for t in x)
    return [torch.arange(start, limit, delta, dtype=x[0].dtype)]


# Integer / boolean operators exported inside shape computations: accepted only where they do
# not touch a bounded tensor (the loader checks this).
SHAPE_ONLY = {
    "Equal": _cmp(torch.eq),
    "Less": _cmp(torch.lt),
    "Greater": _cmp(torch.gt),
    "LessOrEqual": _cmp(torch.le),
    "GreaterOrEqual": _cmp(torch.ge),
    "And": _cmp(torch.logical_and),
    "Or": _cmp(torch.logical_or),
    "Not": op_not,
    "Where": op_where,
    "Range": op_range,
}

OPS = {
    "Add": op_add,
    "Sub": op_sub,
    "Mul": op_mul,
    "Div": op_div,
    "Sum": op_sum,
    "Neg": op_neg,
    "Identity": op_identity,
    "Reciprocal": op_reciprocal,
    "Pow": op_pow,
    "Gemm": op_gemm,
    "MatMul": op_matmul,
    "Relu": op_relu,
    "LeakyRelu": op_leaky_relu,
    "Tanh": op_tanh,
    "Sigmoid": op_sigmoid,
    "Sin": op_sin,
    "Cos": op_cos,
    "Abs": op_abs,
    "Exp": op_exp,
    "Sqrt": op_sqrt,
    "Softplus": op_softplus,
    "Clip": op_clip,
    "Max": op_max,
    "Min": op_min,
    "Softmax": op_softmax,
    "ReduceSum": op_reduce_sum,
    "ReduceMean": op_reduce_mean,
    "Concat": op_concat,
    "Slice": op_slice,
    "Gather": op_gather,
    "Reshape": op_reshape,
    "Flatten": op_flatten,
    "Squeeze": op_squeeze,
    "Unsqueeze": op_unsqueeze,
    "Transpose": op_transpose,
    "Expand": op_expand,
    "Tile": op_tile,
    "Shape": op_shape,
    "ConstantOfShape": op_constant_of_shape,
    "Cast": op_cast,
    "Dropout": op_dropout,
    "Split": op_split,
    "Constant": op_constant,
}

# Operators that change only the layout of a data tensor: at run time they use node.out_feat.
LAYOUT_OPS = {"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Expand", "Tile"}

# Inputs (by position) that must be constants for the op to be supported on data.
CONST_INPUTS = {
    "Reshape": (1,),
    "Slice": (1, 2, 3, 4),
    "Gather": (1,),
    "Squeeze": (1,),
    "Unsqueeze": (1,),
    "ReduceSum": (1,),
    "ReduceMean": (1,),
    "Expand": (1,),
    "Tile": (1,),
    "Clip": (1, 2),
    "Pow": (1,),
    "Split": (1,),
}

OPS.update(SHAPE_ONLY)
SUPPORTED = frozenset(OPS)


def run_node(node, inputs):
    out = OPS[node.op](node, inputs)
    return out if isinstance(out, list) else [out]
