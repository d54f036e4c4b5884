"""ONNX model -> internal graph IR, and :class:`GraphModule` (the graph as a torch module).

``parse_graph(model)`` (and the validating ``lyapverify.bounds.loader.load_graph``) accepts an ``.onnx`` path, an ``onnx.ModelProto`` or a ``torch.nn.Module``
(exported first at opset 17 with ``dynamo=False, do_constant_folding=False`` and a dynamic batch
axis; its ONNX initializers are then bound to the module's live parameters/buffers by name, so
bounds follow the weights after an optimiser step).

At load time every node is validated (an unknown operator raises
``UnsupportedOperatorError(op_type, node_name)``), the graph is probed at two batch sizes to learn
the per-sample shape of every tensor, and every value gets a kind:

- ``CONST``  does not depend on the inputs (folded to a tensor);
- ``PARAM``  depends only on bound live parameters (recomputed per call, differentiable);
- ``BATCH``  depends on the batch size only (``zeros(B, 1)``); stored per sample;
- ``SHAPE``  an integer shape tensor that depends on the batch size (``Shape(x)`` chains feeding
  Reshape/Expand); dropped: the consumers use their recorded per-sample output shape instead;
- ``DATA``   depends on the input values; always batch-leading ``[B, *feat]``.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper

from lyapverify.bounds.onnx_ops import (
    CONST_INPUTS,
    FLOAT_TYPES,
    SHAPE_ONLY,
    SUPPORTED,
    run_node,
)
from lyapverify.errors import ModelError, UnsupportedOperatorError

CONST, PARAM, BATCH, SHAPE, DATA = "const", "param", "batch", "shape", "data"

# Inputs (by position) of a data node that may be a batch-dependent shape tensor.
SHAPE_INPUT_OK = {("Reshape", 1), ("Expand", 1), ("Tile", 1)}

OPSET = 17


@dataclass
class Node:
    """One ONNX node. ``out_feat[i]``: per-sample shape of output i (data outputs, after load)."""

    op: str
    name: str
    inputs: list[str]
    outputs: list[str]
    attrs: dict
    out_feat: list = field(default_factory=list)


class Graph:
    """Validated graph IR.

    Attributes:
        input_names / input_feat: graph inputs and their per-sample shapes (batch excluded).
        output_names / output_feat: graph outputs and their per-sample shapes.
        nodes: nodes evaluated at run time (``DATA`` and ``PARAM`` ones), topologically sorted.
        kind: value name -> kind (see module docstring); feat: value name -> per-sample shape
            of every ``DATA``/``BATCH`` value.
        consts: ``CONST`` values that run-time nodes or outputs read (float32/int64 tensors).
        batch_consts: ``BATCH`` values, per sample (``[*feat]``).
        param_keys: value name -> state-dict key in ``module`` (live parameter binding).
        module: the source ``torch.nn.Module`` when built from one, else ``None``.
    """

    def __init__(self):
        self.input_names: list[str] = []
        self.input_feat: list[tuple] = []
        self.output_names: list[str] = []
        self.output_feat: list[tuple] = []
        self.nodes: list[Node] = []
        self.kind: dict[str, str] = {}
        self.feat: dict[str, tuple] = {}
        self.consts: dict[str, torch.Tensor] = {}
        self.batch_consts: dict[str, torch.Tensor] = {}
        self.param_keys: dict[str, str] = {}
        self.param_init: dict[str, torch.Tensor] = {}
        self.module: torch.nn.Module | None = None
        self.source: str = "<model>"
        self.opset: int = OPSET

    # -- sizes -----------------------------------------------------------------------------
    @property
    def input_dims(self) -> list[int]:
        return [int(np.prod(f)) if f else 1 for f in self.input_feat]

    @property
    def output_dims(self) -> list[int]:
        return [int(np.prod(f)) if f else 1 for f in self.output_feat]

    @property
    def n(self) -> int:
        """Total flattened input size (inputs concatenated in graph order)."""
        return sum(self.input_dims)

    @property
    def k(self) -> int:
        """Total flattened output size (outputs concatenated in graph order)."""
        return sum(self.output_dims)

    def __repr__(self) -> str:
        ops: dict[str, int] = {}
        for nd in self.nodes:
            ops[nd.op] = ops.get(nd.op, 0) + 1
        return (
            f"Graph({self.source}: inputs {dict(zip(self.input_names, self.input_feat, strict=True))}, "
            f"outputs {dict(zip(self.output_names, self.output_feat, strict=True))}, ops {ops})"
        )

    # -- live parameters -----------------------------------------------------------------
    def live_tensors(self) -> dict[str, torch.Tensor]:
        """Value name -> the live module tensor it is bound to (empty without a module)."""
        if self.module is None or not self.param_keys:
            return {}
        return {name: _get_tensor(self.module, key) for name, key in self.param_keys.items()}

    def param_versions(self) -> tuple:
        """A cheap fingerprint of the bound parameters (changes after in-place updates)."""
        return tuple((id(t), t._version) for t in self.live_tensors().values())

    def as_module(self) -> GraphModule:
        """This graph as a ``torch.nn.Module`` (see :class:`GraphModule`)."""
        return GraphModule(self)

    def run(self, inputs: list[torch.Tensor], env: dict | None = None) -> list[torch.Tensor]:
        """Evaluate the run-time nodes on batch-leading ``inputs`` (one per graph input).

        ``env`` maps constant/param value names to tensors (defaults: ``consts`` and the live
        parameters). Returns one tensor per graph output.
        """
        env = dict(self.consts) if env is None else dict(env)
        for name, t in self.live_tensors().items():
            env.setdefault(name, t)
        ref = inputs[0]
        for name, t in zip(self.input_names, inputs, strict=True):
            env[name] = t
        for name, v in self.batch_consts.items():
            env[name] = _batch_value(v, ref.shape[0], ref)
        return run_nodes(self, env)


def _batch_value(v: torch.Tensor, batch, ref):
    if ref is not None and ref.is_floating_point() and v.is_floating_point():
        v = v.to(dtype=ref.dtype, device=ref.device)
    return v.unsqueeze(0).expand((batch,) + tuple(v.shape))


def run_nodes(graph: Graph, env: dict) -> list[torch.Tensor]:
    """Run ``graph.nodes`` in ``env`` (modified in place); returns the graph outputs."""
    for node in graph.nodes:
        ins = [env.get(i) if i else None for i in node.inputs]
        outs = run_node(node, ins)
        for name, val in zip(node.outputs, outs, strict=False):
            if name:
                env[name] = val
    return [env[o] for o in graph.output_names]


def _get_tensor(module: torch.nn.Module, key: str) -> torch.Tensor:
    obj = module
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------------------------------
# GraphModule


class GraphModule(torch.nn.Module):
    """A :class:`Graph` evaluated with torch ops.

    ``forward(*inputs)``: one batch-leading tensor per graph input (``x: [B, *feat]``); returns
    the output tensor, or a tuple when the graph has several outputs. Batched, any device and
    float dtype (``.to(...)``/``.double()`` move the constants), differentiable, and traceable by
    ``torch.onnx.export`` (the batch axis stays dynamic), so a module that contains it can be
    re-exported. Float constants are buffers; a graph built from an ``nn.Module`` keeps that
    module as the submodule ``source`` and reads its live parameters.
    """

    def __init__(self, graph: Graph):
        super().__init__()
        self.graph = graph
        self._const_attr: dict[str, str] = {}
        self._int_consts: dict[str, torch.Tensor] = {}
        for i, (name, t) in enumerate(sorted(graph.consts.items())):
            if t.is_floating_point():
                attr = f"const_{i}"
                self.register_buffer(attr, t.clone(), persistent=False)
                self._const_attr[name] = attr
            else:
                self._int_consts[name] = t
        self._batch_attr: dict[str, str] = {}
        for i, (name, t) in enumerate(sorted(graph.batch_consts.items())):
            attr = f"batch_const_{i}"
            self.register_buffer(attr, t.clone(), persistent=False)
            self._batch_attr[name] = attr
        self.source = graph.module  # registers the source module (live parameters) if any

    def forward(self, *inputs: torch.Tensor):
        g = self.graph
        if len(inputs) == 1 and isinstance(inputs[0], (tuple, list)):
            inputs = tuple(inputs[0])
        if len(inputs) != len(g.input_names):
            raise ValueError(f"expected {len(g.input_names)} inputs, got {len(inputs)}")
        env: dict = dict(self._int_consts)
        for name, attr in self._const_attr.items():
            env[name] = getattr(self, attr)
        if self.source is not None:
            for name, key in g.param_keys.items():
                env[name] = _get_tensor(self.source, key)
        for name, t in zip(g.input_names, inputs, strict=True):
            env[name] = t
        ref = inputs[0]
        for name, attr in self._batch_attr.items():
            v = getattr(self, attr)
            if v.is_floating_point() and ref.is_floating_point():
                v = v.to(ref.dtype)
            env[name] = v.unsqueeze(0).expand((ref.shape[0],) + tuple(v.shape))
        outs = run_nodes(g, env)
        return outs[0] if len(outs) == 1 else tuple(outs)


# ---------------------------------------------------------------------------------------------
# loading


def parse_graph(
    model,
    *,
    input_shapes=None,
    example_inputs=None,
) -> Graph:
    """Parse a model into a :class:`Graph` (operators checked against the evaluator's table;
    the bound rules are checked by :func:`lyapverify.bounds.loader.load_graph`).

    Arguments as :func:`lyapverify.bounds.loader.load_graph`.
    """
    if isinstance(model, Graph):
        return model
    return _load(model, input_shapes, example_inputs)


def _load(model, input_shapes, example_inputs) -> Graph:
    if isinstance(model, torch.nn.Module):
        return _load_module(model, input_shapes, example_inputs)
    if isinstance(model, (str, Path)):
        path = Path(model)
        if not path.is_file():
            raise ModelError("model file not found", where=str(path))
        try:
            proto = onnx.load(str(path))
        except Exception as e:  # noqa: BLE001 - any parse failure is the user's file
            raise ModelError(f"cannot read ONNX model: {e}", where=str(path)) from None
        return _load_proto(proto, input_shapes, source=str(path))
    if isinstance(model, onnx.ModelProto):
        return _load_proto(model, input_shapes, source="<ModelProto>")
    raise ModelError(
        f"expected an .onnx path, onnx.ModelProto or torch.nn.Module, got {type(model).__name__}"
    )


def _norm_shapes(input_shapes, names):
    if input_shapes is None:
        return None
    if isinstance(input_shapes, dict):
        return [tuple(int(d) for d in input_shapes[n]) for n in names]
    if len(names) == 1 and all(isinstance(d, (int, np.integer)) for d in input_shapes):
        return [tuple(int(d) for d in input_shapes)]
    return [tuple(int(d) for d in s) for s in input_shapes]


def _load_module(module, input_shapes, example_inputs) -> Graph:
    if example_inputs is None:
        if input_shapes is None:
            raise ModelError(
                f"{type(module).__name__}: input_shapes or example_inputs is needed to export it"
            )
        shapes = input_shapes
        if isinstance(shapes, dict):
            shapes = list(shapes.values())
        if all(isinstance(d, (int, np.integer)) for d in shapes):
            shapes = [shapes]
        example_inputs = tuple(torch.zeros((2,) + tuple(int(d) for d in s)) for s in shapes)
    if isinstance(example_inputs, torch.Tensor):
        example_inputs = (example_inputs,)
    example_inputs = tuple(example_inputs)
    try:
        p = next(iter(module.parameters()))
        example_inputs = tuple(
            t.to(device=p.device, dtype=p.dtype if t.is_floating_point() else t.dtype)
            for t in example_inputs
        )
    except StopIteration:
        pass
    n_in = len(example_inputs)
    in_names = ["x"] if n_in == 1 else [f"x{i}" for i in range(n_in)]
    with torch.no_grad():
        out = module(*example_inputs)
    n_out = 1 if isinstance(out, torch.Tensor) else len(out)
    out_names = ["y"] if n_out == 1 else [f"y{i}" for i in range(n_out)]
    dyn = {n: {0: "batch"} for n in in_names + out_names}
    buf = io.BytesIO()
    was_training = module.training
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                example_inputs,
                buf,
                dynamo=False,
                do_constant_folding=False,
                opset_version=OPSET,
                input_names=in_names,
                output_names=out_names,
                dynamic_axes=dyn,
                export_params=True,
                keep_initializers_as_inputs=False,
            )
    except Exception as e:  # noqa: BLE001
        raise ModelError(f"{type(module).__name__}: ONNX export failed: {e}") from None
    finally:
        module.train(was_training)
    proto = onnx.load_from_string(buf.getvalue())
    live = dict(module.state_dict(keep_vars=True))
    bind = {}
    for init in proto.graph.initializer:
        if init.name in live and live[init.name].is_floating_point():
            bind[init.name] = init.name
    feats = [tuple(t.shape[1:]) for t in example_inputs]
    graph = _load_proto(proto, feats, source=type(module).__name__, bind=bind)
    graph.module = module
    return graph


def _attrs(node) -> dict:
    out = {}
    for a in node.attribute:
        v = helper.get_attribute_value(a)
        if isinstance(v, onnx.TensorProto):
            v = torch.from_numpy(np.array(numpy_helper.to_array(v)))
        elif isinstance(v, bytes):
            v = v.decode()
        elif isinstance(v, list) and v and isinstance(v[0], bytes):
            v = [s.decode() for s in v]
        out[a.name] = v
    return out


def _load_proto(proto, input_shapes, source: str, bind: dict | None = None) -> Graph:  # noqa: C901 - ONNX node-by-node import with one branch per construct
    g = Graph()
    g.source = source
    bind = bind or {}
    for imp in proto.opset_import:
        if imp.domain in ("", "ai.onnx"):
            g.opset = int(imp.version)
    gr = proto.graph
    inits: dict[str, torch.Tensor] = {}
    for t in gr.initializer:
        inits[t.name] = torch.from_numpy(np.array(numpy_helper.to_array(t)))
    nodes: list[Node] = []
    for i, nd in enumerate(gr.node):
        name = nd.name or f"{nd.op_type}_{i}"
        if nd.domain not in ("", "ai.onnx") or nd.op_type not in SUPPORTED:
            raise UnsupportedOperatorError(nd.op_type, name, where=source)
        nodes.append(Node(nd.op_type, name, list(nd.input), list(nd.output), _attrs(nd)))
    g.input_names = [v.name for v in gr.input if v.name not in inits]
    g.output_names = [v.name for v in gr.output]
    if not g.input_names:
        raise ModelError("the graph has no inputs", where=source)
    shapes = _norm_shapes(input_shapes, g.input_names)
    if shapes is None:
        shapes = []
        for v in gr.input:
            if v.name in inits:
                continue
            dims = v.type.tensor_type.shape.dim
            if len(dims) < 1:
                raise ModelError(f"input {v.name!r} has no batch axis", where=source)
            feat = []
            for d in dims[1:]:
                if not d.HasField("dim_value"):
                    raise ModelError(
                        f"input {v.name!r} has a symbolic feature dimension; pass input_shapes",
                        where=source,
                    )
                feat.append(int(d.dim_value))
            shapes.append(tuple(feat))
    if len(shapes) != len(g.input_names):
        raise ModelError(
            f"expected {len(g.input_names)} input shapes, got {len(shapes)}", where=source
        )
    for v in gr.input:
        if v.name in inits or v.type.tensor_type.elem_type in FLOAT_TYPES:
            continue
        raise ModelError(f"input {v.name!r} is not a float tensor", where=source)
    g.input_feat = [tuple(s) for s in shapes]

    # topological check
    known = set(inits) | set(g.input_names) | {""}
    for nd in nodes:
        for i in nd.inputs:
            if i not in known:
                raise ModelError(
                    f"node {nd.name!r} reads {i!r} before it is defined (not topologically sorted)",
                    where=source,
                )
        known.update(nd.outputs)
    for o in g.output_names:
        if o not in known:
            raise ModelError(f"output {o!r} is never computed", where=source)

    _classify(g, nodes, inits, bind)
    return g


def _probe(g: Graph, nodes, inits, batch: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    env = dict(inits)
    for name, f in zip(g.input_names, g.input_feat, strict=True):
        env[name] = torch.randn((batch,) + tuple(f), generator=gen)
    for nd in nodes:
        ins = [env.get(i) if i else None for i in nd.inputs]
        try:
            outs = run_node(nd, ins)
        except Exception as e:  # noqa: BLE001
            raise _ProbeError(nd, e) from None
        for name, val in zip(nd.outputs, outs, strict=False):
            if name:
                env[name] = val
    return env


class _ProbeError(Exception):
    def __init__(self, node, err):
        self.node, self.err = node, err
        super().__init__(f"{node.name}: {err}")


def _classify(g: Graph, nodes: list[Node], inits: dict, bind: dict):  # noqa: C901 - value-kind inference: one case per operator family
    src = g.source
    kind: dict[str, str] = {"": CONST}
    for name in inits:
        kind[name] = PARAM if name in bind else CONST
    for name in g.input_names:
        kind[name] = DATA
    for nd in nodes:
        ks = {kind[i] for i in nd.inputs if i}
        if nd.op == "Shape":
            k = SHAPE if ks & {DATA, SHAPE, BATCH} else (PARAM if PARAM in ks else CONST)
        elif DATA in ks or (PARAM in ks and ks & {SHAPE, BATCH}):
            # batch-shaped values computed from live parameters (e.g. net(zeros_like(x)))
            # are evaluated at run time like data
            k = DATA
        elif SHAPE in ks or BATCH in ks:
            k = SHAPE
        elif PARAM in ks:
            k = PARAM
        else:
            k = CONST
        for o in nd.outputs:
            if o:
                kind[o] = k

    # probe at two batch sizes (fall back to batch 1 for graphs exported with a fixed batch)
    try:
        probes = [(2, _probe(g, nodes, inits, 2, 0)), (3, _probe(g, nodes, inits, 3, 1))]
    except _ProbeError as e2:
        try:
            probes = [(1, _probe(g, nodes, inits, 1, 0))]
        except _ProbeError:
            raise ModelError(
                f"node {e2.node.name!r} ({e2.node.op}) cannot be evaluated: {e2.err}", where=src
            ) from None
    b0, env0 = probes[0]

    def batch_feat(name):
        """Per-sample shape when the value is batch-leading in every probe, else None."""
        feats = set()
        for b, env in probes:
            t = env[name]
            if t.dim() < 1 or int(t.shape[0]) != b:
                return None
            feats.add(tuple(int(d) for d in t.shape[1:]))
        return feats.pop() if len(feats) == 1 else None

    # SHAPE values that do not actually depend on the batch size are constants.
    for name, k in list(kind.items()):
        if k != SHAPE or name not in env0:
            continue
        vals = [env[name] for _, env in probes]
        same = all(v.shape == vals[0].shape and torch.equal(v, vals[0]) for v in vals[1:])
        if same and len(probes) > 1:
            kind[name] = CONST
        elif vals[0].is_floating_point():
            f = batch_feat(name)
            rows_equal = f is not None and all(
                bool((env[name] == env[name][:1]).all()) for _, env in probes
            )
            if not rows_equal:
                raise ModelError(
                    f"value {name!r} depends on the batch size in an unsupported way", where=src
                )
            kind[name] = BATCH
            g.batch_consts[name] = env0[name][0].clone()
            g.feat[name] = f
        elif len(probes) == 1:
            kind[name] = CONST

    for nd in nodes:
        if kind.get(nd.outputs[0] if nd.outputs else "", CONST) != DATA:
            continue
        for pos, i in enumerate(nd.inputs):
            if not i:
                continue
            ki = kind[i]
            if ki == SHAPE and (nd.op, pos) not in SHAPE_INPUT_OK:
                raise UnsupportedOperatorError(
                    nd.op, nd.name, where=src, detail=f"input {pos} depends on the batch size"
                )
            if pos in CONST_INPUTS.get(nd.op, ()) and ki in (DATA, BATCH):
                raise UnsupportedOperatorError(
                    nd.op, nd.name, where=src, detail=f"input {pos} must be a constant"
                )
        if nd.op in SHAPE_ONLY:
            raise UnsupportedOperatorError(
                nd.op, nd.name, where=src, detail="only supported in shape computations"
            )
        if nd.op == "Cast" and int(nd.attrs.get("to", 1)) not in FLOAT_TYPES:
            raise UnsupportedOperatorError(
                nd.op, nd.name, where=src, detail="cast of a bounded tensor to a non-float type"
            )
        for o in nd.outputs:
            if not o:
                continue
            if not env0[o].is_floating_point():
                raise UnsupportedOperatorError(
                    nd.op, nd.name, where=src, detail="non-float result from a bounded tensor"
                )
            f = batch_feat(o)
            if f is None:
                raise ModelError(
                    f"node {nd.name!r} ({nd.op}): output {o!r} is not batch-leading "
                    "(operations across the batch axis are not supported)",
                    where=src,
                )
            g.feat[o] = f
        nd.out_feat = [g.feat.get(o) for o in nd.outputs]
    for name, f in zip(g.input_names, g.input_feat, strict=True):
        g.feat[name] = tuple(f)

    # outputs
    g.output_feat = []
    for o in g.output_names:
        k = kind[o]
        if k == SHAPE:
            raise ModelError(f"output {o!r} is a shape tensor", where=src)
        t = env0[o]
        if not t.is_floating_point():
            raise ModelError(f"output {o!r} is not a float tensor", where=src)
        if k in (DATA, BATCH):
            g.output_feat.append(g.feat[o])
        else:
            # a constant output: per sample, its full shape
            g.output_feat.append(tuple(int(d) for d in t.shape))

    # run-time nodes: DATA nodes and the PARAM nodes they (transitively) need
    needed: set[str] = set()
    for o in g.output_names:
        needed.add(o)
    runtime: list[Node] = []
    for nd in reversed(nodes):
        k = kind.get(nd.outputs[0], CONST) if nd.outputs else CONST
        if k in (DATA, PARAM) and any(o in needed for o in nd.outputs):
            runtime.append(nd)
            for i in nd.inputs:
                if i:
                    needed.add(i)
    runtime.reverse()
    g.nodes = runtime
    for name in needed:
        k = kind.get(name)
        if k == CONST and name in env0:
            g.consts[name] = env0[name] if name not in inits else inits[name]
    for name, key in bind.items():
        if name in needed:
            g.param_keys[name] = key
    g.kind = kind
