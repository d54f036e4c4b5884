"""Compile a :class:`Graph` into a flat bound-propagation plan.

Every affine ONNX operator (Gemm, MatMul/Mul/Div by constants, Add, Sub, Neg, Slice, Gather,
Concat, Reshape, ReduceSum, ...) is merged into dense affine *expressions*; only nonlinear
operators remain, as *atoms*:

    h_0 = x                                   (all graph inputs, flattened and concatenated)
    h_k = atom_k(z_k1, z_k2, ...),  z_ki = sum_j W_kij h_j + b_ki   (j < k)
    y   = sum_j W_j h_j + b                   (all graph outputs, flattened and concatenated)

The matrix of each affine operator is found by evaluating the operator itself (the same torch
code :class:`GraphModule` runs) on a basis, so every affine operator and its broadcasting
semantics are handled by one code path, and the matrices are differentiable w.r.t. live
parameters. Affine chains collapse into single matrix products, so IBP over the plan is at least
as tight as operator-by-operator IBP and the backward (CROWN) pass touches only the atoms.

Rewrites (exact): Min/Max with a constant -> ReLU; Clip with one bound -> ReLU; the ReLU clamp
chain ``c - relu(c - lo - relu(v - lo))`` exported by other groups -> one Clip atom; Div by a
bounded tensor -> Reciprocal atom times the numerator; Mul(x, x) and Pow(x, 2) -> Square;
Softmax -> Reciprocal(sum_j Exp(z_j - z_i)); a quadratic form ``sum(a * (a @ P))`` with a
constant P -> a signed sum of squares of linear forms (eigen-decomposition of sym(P) in
float64, exact up to rounding like any merged affine map).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from lyapverify.bounds.graph import BATCH, CONST, DATA, PARAM, Graph, Node
from lyapverify.bounds.onnx_ops import clip_bounds, run_node
from lyapverify.bounds.ops_bilinear import Bilinear
from lyapverify.bounds.ops_piecewise import Abs, Clip, ReluFamily
from lyapverify.bounds.ops_smooth import Exp, Reciprocal, Sin, Softplus, Sqrt, Square, SShaped
from lyapverify.errors import UnsupportedOperatorError

AFFINE_OPS = {
    "Add",
    "Sub",
    "Sum",
    "Neg",
    "Identity",
    "Reshape",
    "Flatten",
    "Squeeze",
    "Unsqueeze",
    "Concat",
    "Slice",
    "Gather",
    "Transpose",
    "Expand",
    "Tile",
    "ReduceSum",
    "ReduceMean",
    "Cast",
    "Dropout",
    "Split",
}
UNARY = {
    "Relu": lambda nd: ReluFamily(0.0),
    "Tanh": lambda nd: SShaped("tanh"),
    "Sigmoid": lambda nd: SShaped("sigmoid"),
    "Sin": lambda nd: Sin(0.0),
    "Cos": lambda nd: Sin(math.pi / 2),
    "Abs": lambda nd: Abs(),
    "Exp": lambda nd: Exp(),
    "Sqrt": lambda nd: Sqrt(),
    "Reciprocal": lambda nd: Reciprocal(),
    "Softplus": lambda nd: Softplus(),
}


class Expr:
    """Affine expression ``z = sum_j terms[j] @ h_j + b``: ``terms[j]: [d, d_j]``, ``b: [d]``."""

    __slots__ = ("terms", "b", "d", "slot", "neg", "WT", "WposT", "WnegT", "exact", "has_bias")

    def __init__(self, terms: dict, b: torch.Tensor):
        self.terms = dict(sorted(terms.items()))
        self.b = b
        self.d = int(b.shape[0])
        self.slot = -1
        self.neg = False

    def finalize(self):
        self.WT = {j: W.transpose(0, 1).contiguous() for j, W in self.terms.items()}
        # W+^T, W-^T: [d_j, d], for IBP from interval endpoints (Propagation.ibp_expr)
        self.WposT = {j: W.clamp(min=0).transpose(0, 1).contiguous() for j, W in self.terms.items()}
        self.WnegT = {j: W.clamp(max=0).transpose(0, 1).contiguous() for j, W in self.terms.items()}
        self.exact = set(self.terms) <= {0}
        self.has_bias = True

    def rows(self, idx: torch.Tensor) -> Expr:
        return Expr({j: W[idx] for j, W in self.terms.items()}, self.b[idx])

    def value(self, hs: list) -> torch.Tensor:
        """Concrete value ``[B, d]`` from atom values ``hs[j]: [B, d_j]``."""
        z = None
        for j, WT in self.WT.items():
            t = hs[j] @ WT
            z = t if z is None else z + t
        return self.b.expand(hs[0].shape[0], -1) if z is None else z + self.b


def _combine(parts: list, d: int, like: torch.Tensor) -> Expr:
    """Sum of ``(M, expr)`` pairs (``M: [d, expr.d]``) plus nothing else."""
    terms: dict = {}
    b = torch.zeros(d, dtype=like.dtype, device=like.device)
    for M, e in parts:
        for j, W in e.terms.items():
            t = M @ W
            terms[j] = t if j not in terms else terms[j] + t
        b = b + M @ e.b
    return Expr(terms, b)


class Plan:
    """The compiled plan. ``atoms[0]`` is ``None`` (the input); ``atoms[k]`` has ``.inputs``
    (list of :class:`Expr`) and ``.d``. ``out``: the output expression (``k`` rows).
    ``slots``: deduplicated input expressions (an atom input ``e`` reads slot ``e.slot``,
    negated when ``e.neg``); ``slot_users[s]``: ``(atom index, input index)`` pairs;
    ``slot_first[s]``: the first atom that reads slot ``s``; ``slot_atoms[s]``: atoms its
    backward pass crosses (descending)."""

    def __init__(self, atoms, out: Expr, n: int, dtype, device):
        self.atoms = atoms
        self.out = out
        self.n = n
        self.k = out.d
        self.dtype = dtype
        self.device = device
        self._dedup()
        self.has_inf = any(getattr(a, "may_inf", False) for a in atoms[1:])

    def _dedup(self):
        slots: list[Expr] = []
        users: list[list] = []
        for k, atom in enumerate(self.atoms):
            if atom is None:
                continue
            for i, e in enumerate(atom.inputs):
                e.finalize()
                found = False
                for s, se in enumerate(slots):
                    sign = _same_expr(se, e)
                    if sign:
                        e.slot, e.neg = s, sign < 0
                        users[s].append((k, i))
                        found = True
                        break
                if not found:
                    e.slot, e.neg = len(slots), False
                    slots.append(e)
                    users.append([(k, i)])
        self.out.finalize()
        self.slots = slots
        self.slot_users = users
        self.slot_first = [u[0][0] for u in users]
        anc = []
        for e in slots:
            seen = set()
            stack = [j for j in e.terms if j > 0]
            while stack:
                j = stack.pop()
                if j in seen:
                    continue
                seen.add(j)
                for ee in self.atoms[j].inputs:
                    stack.extend(t for t in ee.terms if t > 0)
            anc.append(sorted(seen, reverse=True))
        self.slot_atoms = anc
        seen = set()
        stack = [j for j in self.out.terms if j > 0]
        while stack:
            j = stack.pop()
            if j in seen:
                continue
            seen.add(j)
            for ee in self.atoms[j].inputs:
                stack.extend(t for t in ee.terms if t > 0)
        self.out_atoms = sorted(seen, reverse=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Concrete evaluation: ``x: [B, n]`` -> ``[B, k]``."""
        hs = [x]
        for atom in self.atoms[1:]:
            hs.append(atom.value([e.value(hs) for e in atom.inputs]))
        return self.out.value(hs)


def _same_expr(a: Expr, b: Expr) -> int:
    """+1 if ``a == b``, -1 if ``a == -b``, else 0 (exact comparison)."""
    if a.d != b.d or set(a.terms) != set(b.terms):
        return 0
    if a.b is b.b or torch.equal(a.b, b.b):
        if all(torch.equal(a.terms[j], b.terms[j]) for j in a.terms):
            return 1
    if torch.equal(a.b, -b.b) and all(torch.equal(a.terms[j], -b.terms[j]) for j in a.terms):
        return -1
    return 0


# ---------------------------------------------------------------------------------------------


class _Compiler:
    def __init__(self, graph: Graph, dtype, device, env: dict):
        self.g = graph
        self.dtype = dtype
        self.device = device
        self.env = env  # CONST / PARAM / BATCH values (working dtype)
        self.exprs: dict[str, Expr] = {}
        self.feat: dict[str, tuple] = dict(graph.feat)
        self.atoms: list = [None]
        self.tmp = 0
        self.producer = {o: nd for nd in graph.nodes for o in nd.outputs if o}
        self.consumers: dict[str, list] = {}
        for nd in graph.nodes:
            for i in nd.inputs:
                if i:
                    self.consumers.setdefault(i, []).append(nd)

    # -- helpers ---------------------------------------------------------------------------
    def fail(self, node: Node, detail: str):
        raise UnsupportedOperatorError(node.op, node.name, where=self.g.source, detail=detail)

    def zeros(self, d):
        return torch.zeros(d, dtype=self.dtype, device=self.device)

    def eye(self, d):
        return torch.eye(d, dtype=self.dtype, device=self.device)

    def is_data(self, name: str) -> bool:
        return bool(name) and name in self.exprs

    def new_tmp(self, e: Expr, feat: tuple) -> str:
        self.tmp += 1
        name = f"__tmp{self.tmp}"
        self.exprs[name] = e
        self.feat[name] = tuple(feat)
        return name

    def add_atom(self, atom, inputs: list[Expr], feat: tuple) -> str:
        atom.inputs = inputs
        atom.d = inputs[0].d if not hasattr(atom, "d") or atom.d is None else atom.d
        if all(not e.terms for e in inputs):  # constant input: fold
            v = atom.value([e.b.unsqueeze(0) for e in inputs])[0]
            return self.new_tmp(Expr({}, v), feat)
        self.atoms.append(atom)
        k = len(self.atoms) - 1
        d = atom.d
        return self.new_tmp(Expr({k: self.eye(d)}, self.zeros(d)), feat)

    def const_value(self, name: str):
        if name in self.env:
            return self.env[name]
        return None

    def affine(self, fn, names: list[str], out_feats: list[tuple]) -> list[Expr]:
        """Expressions of ``fn(*tensors)`` (affine in the data names, others fixed).

        ``names``: value names (data or constant/batch) passed to ``fn`` in order.
        ``out_feats``: per-sample shapes of ``fn``'s outputs (a list of tensors).
        """
        data = []
        for nm in names:
            if self.is_data(nm) and nm not in data:
                data.append(nm)

        def make(active, batch):
            ins = []
            for nm in names:
                if not nm:
                    ins.append(None)
                elif nm in data:
                    f = self.feat[nm]
                    d = int(np.prod(f)) if f else 1
                    if nm == active:
                        ins.append(self.eye(d).reshape((d,) + tuple(f)))
                    else:
                        ins.append(
                            torch.zeros((batch,) + tuple(f), dtype=self.dtype, device=self.device)
                        )
                elif nm in self.g.batch_consts:
                    v = self.env[nm]
                    ins.append(v.unsqueeze(0).expand((batch,) + tuple(v.shape)))
                else:
                    ins.append(self.env.get(nm))
            return ins

        outs0 = fn(*make(None, 1))
        b_ops = [o.reshape(1, -1)[0] for o in outs0]
        mats: dict[str, list] = {}
        for nm in data:
            f = self.feat[nm]
            d = int(np.prod(f)) if f else 1
            outs = fn(*make(nm, d))
            mats[nm] = [
                (o.reshape(d, -1) - b).transpose(0, 1) for o, b in zip(outs, b_ops, strict=True)
            ]
        res = []
        for oi, (b, f) in enumerate(zip(b_ops, out_feats, strict=True)):
            dout = int(np.prod(f)) if f else 1
            if b.shape[0] != dout:
                raise RuntimeError("affine lowering: unexpected output size")
            e = _combine([(mats[nm][oi], self.exprs[nm]) for nm in data], dout, b)
            e.b = e.b + b
            res.append(e)
        return res

    def node_affine(self, node: Node):
        feats = [self.feat.get(o) for o in node.outputs if o]
        outs = self.affine(lambda *ins: run_node(node, list(ins)), node.inputs, feats)
        for o, e in zip([o for o in node.outputs if o], outs, strict=True):
            self.exprs[o] = e

    def fn_affine(self, fn, names, out_feat) -> str:
        (e,) = self.affine(lambda *ins: [fn(*ins)], names, [out_feat])
        return self.new_tmp(e, out_feat)

    # -- lowering --------------------------------------------------------------------------
    def compile(self) -> Plan:
        g = self.g
        off = 0
        n = g.n
        for name, d in zip(g.input_names, g.input_dims, strict=True):
            W = torch.zeros(d, n, dtype=self.dtype, device=self.device)
            W[:, off : off + d] = self.eye(d)
            self.exprs[name] = Expr({0: W}, self.zeros(d))
            off += d
        for nd in g.nodes:
            kind = g.kind.get(nd.outputs[0]) if nd.outputs else None
            if kind == PARAM:
                outs = run_node(nd, [self.env.get(i) if i else None for i in nd.inputs])
                for o, v in zip(nd.outputs, outs, strict=False):
                    if o:
                        self.env[o] = v
                continue
            self.lower(nd)
        parts = []
        for o in g.output_names:
            if o in self.exprs:
                parts.append(self.exprs[o])
            else:  # a constant output (per sample)
                v = self.env[o].reshape(-1).to(self.dtype)
                parts.append(Expr({}, v))
        out = _concat_exprs(parts, self.dtype, self.device)
        atoms = _fuse_clip_chains(self.atoms, out)
        return Plan(atoms, out, n, self.dtype, self.device)

    def lower(self, nd: Node):  # noqa: C901 - lowering: one case per affine operator
        op = nd.op
        data_in = [i for i in nd.inputs if self.is_data(i)]
        if op in AFFINE_OPS:
            return self.node_affine(nd)
        if op in ("Mul", "MatMul", "Gemm"):
            dat = [i for i in nd.inputs[:2] if self.is_data(i)]
            if op == "Gemm" and len(nd.inputs) > 2 and self.is_data(nd.inputs[2]) and len(dat) > 1:
                self.fail(nd, "Gemm with three bounded inputs")
            if len(dat) <= 1:
                return self.node_affine(nd)
            if op == "Gemm":
                self.fail(nd, "Gemm of two bounded tensors")
            return self.lower_bilinear(nd, nd.inputs[0], nd.inputs[1], op, nd.outputs[0])
        if op == "Div":
            if not self.is_data(nd.inputs[1]):
                return self.node_affine(nd)
            den = nd.inputs[1]
            r = self.add_atom(Reciprocal(), [self.exprs[den]], self.feat[den])
            num = nd.inputs[0]
            if self.is_data(num):
                return self.lower_bilinear(nd, num, r, "Mul", nd.outputs[0])
            out = self.fn_affine(lambda a, b: a * b, [num, r], self.feat[nd.outputs[0]])
            self.exprs[nd.outputs[0]] = self.exprs[out]
            return
        if op in UNARY:
            x = nd.inputs[0]
            t = self.add_atom(UNARY[op](nd), [self.exprs[x]], self.feat[x])
            self.exprs[nd.outputs[0]] = self.exprs[t]
            return
        if op == "LeakyRelu":
            a = float(nd.attrs.get("alpha", 0.01))
            x = nd.inputs[0]
            if 0.0 <= a <= 1.0:
                t = self.add_atom(ReluFamily(a), [self.exprs[x]], self.feat[x])
                self.exprs[nd.outputs[0]] = self.exprs[t]
            else:  # leaky_relu_a(z) = a z + (1 - a) relu(z)
                t = self.add_atom(ReluFamily(0.0), [self.exprs[x]], self.feat[x])
                out = self.fn_affine(lambda z, r: a * z + (1 - a) * r, [x, t], self.feat[x])
                self.exprs[nd.outputs[0]] = self.exprs[out]
            return
        if op == "Pow":
            e = self.const_value(nd.inputs[1])
            if e is None or e.numel() != 1:
                self.fail(nd, "exponent must be a constant scalar")
            e = float(e.reshape(-1)[0])
            x = nd.inputs[0]
            f = self.feat[x]
            if e == 1.0:
                self.exprs[nd.outputs[0]] = self.exprs[x]
            elif e == 2.0:
                t = self.add_atom(Square(), [self.exprs[x]], f)
                self.exprs[nd.outputs[0]] = self.exprs[t]
            elif e == 0.5:
                t = self.add_atom(Sqrt(), [self.exprs[x]], f)
                self.exprs[nd.outputs[0]] = self.exprs[t]
            elif e == -1.0:
                t = self.add_atom(Reciprocal(), [self.exprs[x]], f)
                self.exprs[nd.outputs[0]] = self.exprs[t]
            else:
                self.fail(nd, f"exponent {e:g} (supported: 1, 2, 0.5, -1)")
            return
        if op == "Clip":
            return self.lower_clip(nd)
        if op in ("Max", "Min"):
            return self.lower_minmax(nd)
        if op == "Softmax":
            return self.lower_softmax(nd)
        if not data_in:
            self.fail(nd, "no bounded input")
        self.fail(nd, "no bound rule")

    def lower_clip(self, nd: Node):
        x = nd.inputs[0]
        ins = [self.env.get(i) if i else None for i in nd.inputs]
        lo, hi = clip_bounds(nd, [None] + ins[1:])
        f = self.feat[x]
        d = int(np.prod(f)) if f else 1
        out = nd.outputs[0]
        if lo is None and hi is None:
            self.exprs[out] = self.exprs[x]
            return
        if lo is None or hi is None:
            c = (lo if hi is None else hi).to(self.dtype).to(self.device)
            cn = self.new_const(c)
            return self._minmax_const(x, cn, "Max" if hi is None else "Min", out)
        lo_t = lo.to(self.dtype).to(self.device).expand(f).reshape(-1)
        hi_t = hi.to(self.dtype).to(self.device).expand(f).reshape(-1)
        lo_t = torch.minimum(lo_t, hi_t)
        t = self.add_atom(Clip(lo_t.clone(), hi_t.clone()), [self.exprs[x]], f)
        assert d == self.atoms[-1].d
        self.exprs[out] = self.exprs[t]

    def new_const(self, v: torch.Tensor) -> str:
        self.tmp += 1
        name = f"__const{self.tmp}"
        self.env[name] = v
        return name

    def _minmax_const(self, x: str, c: str, op: str, out: str):
        f_out = self.feat.get(out) or self.feat[x]
        if op == "Max":  # max(x, c) = c + relu(x - c)
            z = self.fn_affine(lambda a, b: (a - b).expand((a.shape[0],) + f_out), [x, c], f_out)
            r = self.add_atom(ReluFamily(0.0), [self.exprs[z]], f_out)
            o = self.fn_affine(lambda a, b: a + b, [r, c], f_out)
        else:  # min(x, c) = c - relu(c - x)
            z = self.fn_affine(lambda a, b: (b - a).expand((a.shape[0],) + f_out), [x, c], f_out)
            r = self.add_atom(ReluFamily(0.0), [self.exprs[z]], f_out)
            o = self.fn_affine(lambda a, b: b - a, [r, c], f_out)
        self.exprs[out] = self.exprs[o]

    def lower_minmax(self, nd: Node):
        data = [i for i in nd.inputs if self.is_data(i)]
        consts = [i for i in nd.inputs if i and not self.is_data(i)]
        out = nd.outputs[0]
        f_out = self.feat[out]
        fn = torch.maximum if nd.op == "Max" else torch.minimum
        cur = data[0]
        if consts:
            vals = [self.env[c] for c in consts]
            cval = vals[0]
            for v in vals[1:]:
                cval = fn(cval, v)
            cname = self.new_const(cval.to(self.dtype).to(self.device))
            if len(data) == 1:
                return self._minmax_const(cur, cname, nd.op, out)
            tmp_out = f"__mm{self.tmp}"
            self.feat[tmp_out] = f_out
            self._minmax_const(cur, cname, nd.op, tmp_out)
            cur = tmp_out
        for other in data[1:]:
            # max(a, b) = a + relu(b - a);  min(a, b) = a - relu(a - b)
            if nd.op == "Max":
                z = self.fn_affine(lambda a, b: b - a, [cur, other], f_out)
            else:
                z = self.fn_affine(lambda a, b: a - b, [cur, other], f_out)
            r = self.add_atom(ReluFamily(0.0), [self.exprs[z]], f_out)
            if nd.op == "Max":
                o = self.fn_affine(lambda a, b: a + b, [cur, r], f_out)
            else:
                o = self.fn_affine(lambda a, b: a - b, [cur, r], f_out)
            cur = o
        self.exprs[out] = self.exprs[cur]

    def quad_form(self, xa: str, xb: str, out: str) -> bool:
        """``sum_i a_i (a P)_i`` (``sum(a * (a @ P))``, P constant) -> ``sum_j lam_j (v_j.a)^2``.

        With ``S = (P + P^T) / 2 = sum_j lam_j v_j v_j^T`` (eigen-decomposition in float64) the
        quadratic form is a signed sum of squares of linear forms, each relaxed by its own
        tangent / chord: much tighter than McCormick on ``a_i`` times ``(a P)_i``, which treats
        the two factors as independent. Applied only when the product feeds nothing but one
        ReduceSum over the (single) feature axis, which is all that uses it.
        """
        g = self.g
        cons = self.consumers.get(out, [])
        if out in g.output_names or len(cons) != 1 or cons[0].op != "ReduceSum":
            return False
        rs = cons[0]
        fa = self.feat[xa]
        if len(fa) != 1 or self.feat.get(xb) != fa:
            return False
        axes = None
        if len(rs.inputs) > 1 and rs.inputs[1]:
            v = self.env.get(rs.inputs[1])
            axes = None if v is None else [int(t) for t in v.reshape(-1).tolist()]
        else:
            axes = [int(a) for a in rs.attrs.get("axes", [])]
        if axes not in ([1], [-1]):
            return False
        for a, b in ((xa, xb), (xb, xa)):
            mm = self.producer.get(b)
            if mm is None or mm.op != "MatMul" or mm.inputs[0] != a:
                continue
            pk = g.kind.get(mm.inputs[1])
            live = g.live_tensors().get(mm.inputs[1])
            if not (pk == CONST or (pk == PARAM and live is not None and not live.requires_grad)):
                continue  # trainable P: eigh gradients are unstable, keep McCormick
            P = self.env[mm.inputs[1]]
            m = fa[0]
            if P.dim() != 2 or tuple(P.shape) != (m, m):
                continue
            S = P.detach().double()
            S = 0.5 * (S + S.transpose(0, 1))
            lam, V = torch.linalg.eigh(S.cpu())
            lam = lam.to(dtype=self.dtype, device=self.device)
            V = V.to(dtype=self.dtype, device=self.device)
            z = _combine([(V.transpose(0, 1).contiguous(), self.exprs[a])], m, self.exprs[a].b)
            sq = self.add_atom(Square(), [z], (m,))
            self.exprs[out] = _combine([(torch.diag(lam), self.exprs[sq])], m, lam)
            return True
        return False

    def lower_bilinear(self, nd: Node, xa: str, xb: str, op: str, out: str):
        if op == "Mul" and self.quad_form(xa, xb, out):
            return
        fa, fb = self.feat[xa], self.feat[xb]
        da = int(np.prod(fa)) if fa else 1
        db = int(np.prod(fb)) if fb else 1
        ia = torch.arange(da).reshape((1,) + tuple(fa))
        ib = torch.arange(db).reshape((1,) + tuple(fb))
        if op == "Mul":
            if len(fa) != len(fb):
                self.fail(nd, "product of bounded tensors of different ranks")
            pa, pb = torch.broadcast_tensors(ia, ib)
            pa, pb = pa.reshape(-1), pb.reshape(-1)
            dout = pa.numel()
            red = None
        else:  # MatMul
            if len(fa) < 2 or len(fb) < 2:
                self.fail(nd, "MatMul of two bounded tensors needs matrices per sample")
            ka, kb = fa[-1], fb[-2]
            if ka != kb:
                self.fail(nd, "inner dimensions differ")
            xa_ = ia.unsqueeze(-2)  # [1, ..., m, 1, k]
            xb_ = ib.transpose(-1, -2).unsqueeze(-3)  # [1, ..., 1, n, k]
            pa, pb = torch.broadcast_tensors(xa_, xb_)
            kk = int(ka)
            pa, pb = pa.reshape(-1), pb.reshape(-1)
            dout = pa.numel() // kk
            red = torch.arange(pa.numel()) // kk
        ea, eb = self.exprs[xa], self.exprs[xb]
        f_out = self.feat[out]
        if int(np.prod(f_out) if f_out else 1) != dout:
            self.fail(nd, "unexpected output shape")
        P = pa.numel()
        if xa == xb:
            diag = pa == pb
        else:
            diag = torch.zeros(P, dtype=torch.bool)
        parts = []
        if bool(diag.any()):
            idx = diag.nonzero().reshape(-1)
            sq = self.add_atom(Square(), [ea.rows(pa[idx].to(self.device))], (int(idx.numel()),))
            parts.append((idx, sq))
        if bool((~diag).any()):
            idx = (~diag).nonzero().reshape(-1)
            bl = Bilinear()
            bl.d = int(idx.numel())
            bi = self.add_atom(
                bl, [ea.rows(pa[idx].to(self.device)), eb.rows(pb[idx].to(self.device))], (bl.d,)
            )
            parts.append((idx, bi))
        # scatter the product terms back to output positions (and sum over k for MatMul)
        rows = torch.arange(P) if red is None else red
        comb = []
        for idx, name in parts:
            M = torch.zeros(dout, int(idx.numel()), dtype=self.dtype, device=self.device)
            M[rows[idx].to(self.device), torch.arange(int(idx.numel()), device=self.device)] = 1.0
            comb.append((M, self.exprs[name]))
        e = _combine(comb, dout, ea.b)
        self.exprs[out] = e

    def lower_softmax(self, nd: Node):
        x = nd.inputs[0]
        f = self.feat[x]
        r = len(f) + 1
        axis = int(nd.attrs.get("axis", -1))
        axis = axis + r if axis < 0 else axis
        if axis == 0:
            self.fail(nd, "softmax over the batch axis")
        d = int(np.prod(f)) if f else 1
        idx = torch.arange(d).reshape(f).movedim(axis - 1, -1).reshape(-1, f[axis - 1])
        G = idx.shape[1]
        e = self.exprs[x]
        out = nd.outputs[0]
        if G == 1:
            self.exprs[out] = Expr({}, torch.ones(d, dtype=self.dtype, device=self.device))
            return
        # t_(p, j) = z_j - z_p for the G - 1 other members j of p's group
        pos_of = torch.empty(d, dtype=torch.long)
        oth = torch.empty(d, G - 1, dtype=torch.long)
        for gi in range(idx.shape[0]):
            members = idx[gi]
            for a in range(G):
                p = int(members[a])
                pos_of[p] = p
                oth[p] = torch.cat([members[:a], members[a + 1 :]])
        rows_j = oth.reshape(-1).to(self.device)
        rows_p = pos_of.repeat_interleave(G - 1).to(self.device)
        ej, ep = e.rows(rows_j), e.rows(rows_p)
        terms = dict(ej.terms)
        for jj, W in ep.terms.items():
            terms[jj] = terms[jj] - W if jj in terms else -W
        t = Expr(terms, ej.b - ep.b)
        ex = self.add_atom(Exp(), [t], (d * (G - 1),))
        S = torch.zeros(d, d * (G - 1), dtype=self.dtype, device=self.device)
        S[
            torch.arange(d, device=self.device).repeat_interleave(G - 1),
            torch.arange(d * (G - 1), device=self.device),
        ] = 1.0
        s = _combine([(S, self.exprs[ex])], d, e.b)
        s.b = s.b + 1.0
        rc = self.add_atom(Reciprocal(), [s], f)
        self.exprs[out] = self.exprs[rc]


def _concat_exprs(parts: list[Expr], dtype, device) -> Expr:
    d = sum(p.d for p in parts)
    terms: dict = {}
    dims: dict = {}
    for p in parts:
        for j, W in p.terms.items():
            dims[j] = W.shape[1]
    for j, dj in dims.items():
        rows = []
        for p in parts:
            rows.append(
                p.terms[j] if j in p.terms else torch.zeros(p.d, dj, dtype=dtype, device=device)
            )
        terms[j] = torch.cat(rows, 0)
    b = torch.cat([p.b for p in parts]) if parts else torch.zeros(0, dtype=dtype, device=device)
    e = Expr(terms, b)
    assert e.d == d
    return e


# ---------------------------------------------------------------------------------------------
# rewrites on the atom list


def _uses(atoms, out: Expr) -> dict[int, int]:
    cnt: dict[int, int] = {}
    for a in atoms[1:]:
        for e in a.inputs:
            for j in e.terms:
                cnt[j] = cnt.get(j, 0) + 1
    for j in out.terms:
        cnt[j] = cnt.get(j, 0) + 1
    return cnt


def _fuse_clip_chains(atoms: list, out: Expr) -> list:
    """``relu(c - s * relu(z))`` with s, c > 0 elementwise -> ``c - s * clip(z, 0, c / s)``.

    This is how clamps are exported by other groups (``-(relu(hi - (relu(v - lo) + lo)) - hi)``).
    The dedicated Clip relaxation (optimisable on both sides) is tighter than two stacked ReLU
    relaxations. Then drop atoms nobody reads and renumber.
    """
    uses = _uses(atoms, out)
    replace: dict[int, tuple] = {}  # k2 -> (new atom, scale [d], offset [d])
    for k2, a2 in enumerate(atoms):
        if a2 is None or not isinstance(a2, ReluFamily) or a2.neg != 0.0:
            continue
        e2 = a2.inputs[0]
        if len(e2.terms) != 1:
            continue
        (k1,) = e2.terms
        a1 = atoms[k1] if k1 > 0 else None
        if not isinstance(a1, ReluFamily) or a1.neg != 0.0 or uses.get(k1, 0) != 1 or k1 in replace:
            continue
        W = e2.terms[k1]
        if W.shape[0] != W.shape[1] or W.requires_grad or e2.b.requires_grad:
            continue
        diag = torch.diagonal(W)
        if not torch.equal(W, torch.diag(diag)):
            continue
        s, c = -diag, e2.b
        if not (bool((s > 0).all()) and bool((c > 0).all())):
            continue
        clip = Clip(torch.zeros_like(c), c / s)
        clip.inputs = [a1.inputs[0]]
        clip.d = a1.d
        replace[k2] = (clip, s, c, k1)
    if not replace:
        return _prune(atoms, out)
    dead = {v[3] for v in replace.values()}
    for k2, (clip, _s, _c, _k1) in replace.items():
        atoms[k2] = clip
    # references to k2 (value c - s * clip) are rewritten in every expression
    # A fused clip shares its input expression with the dead relu it replaces: visit each
    # expression object once, or a rewrite would be applied twice.
    exprs = [e for a in atoms[1:] if a is not None for e in a.inputs] + [out]
    exprs = list({id(e): e for e in exprs}.values())
    for e in exprs:
        for k2, (_clip, s, c, _k1) in replace.items():
            if k2 in e.terms:
                W = e.terms[k2]
                e.b = e.b + W @ c
                e.terms[k2] = W * (-s).unsqueeze(0)
    for k in dead:
        atoms[k] = _Dead()
    return _prune(atoms, out)


class _Dead:
    inputs: list = []
    d = 0


def _prune(atoms: list, out: Expr) -> list:
    """Drop atoms that no output depends on; renumber (topological order is kept)."""
    live = set()
    stack = [j for j in out.terms if j > 0]
    while stack:
        j = stack.pop()
        if j in live:
            continue
        live.add(j)
        stack.extend(t for e in atoms[j].inputs for t in e.terms if t > 0)
    keep = [0] + [k for k in range(1, len(atoms)) if k in live]
    if len(keep) == len(atoms):
        return atoms
    remap = {old: new for new, old in enumerate(keep)}
    new_atoms = [None] + [atoms[k] for k in keep[1:]]
    # atoms may share one input expression object: renumber each object exactly once
    exprs = [e for a in new_atoms[1:] for e in a.inputs] + [out]
    for e in {id(e): e for e in exprs}.values():
        e.terms = {remap[j]: W for j, W in e.terms.items()}
    return new_atoms


def env_for(graph: Graph, dtype, device) -> dict:
    """CONST / PARAM / BATCH values for compiling, in the working float dtype and device."""
    env = {}
    for name, t in graph.consts.items():
        env[name] = t.to(dtype=dtype, device=device) if t.is_floating_point() else t
    for name, t in graph.live_tensors().items():
        env[name] = t.to(dtype=dtype, device=device)
    for name, t in graph.batch_consts.items():
        env[name] = t.to(dtype=dtype, device=device) if t.is_floating_point() else t
    return env


def compile_plan(graph: Graph, dtype=torch.float32, device="cpu") -> Plan:
    """Compile ``graph`` into a :class:`Plan` (differentiable w.r.t. live parameters)."""
    comp = _Compiler(graph, dtype, torch.device(device), env_for(graph, dtype, device))
    return comp.compile()


__all__ = ["Expr", "Plan", "compile_plan", "CONST", "DATA", "BATCH"]
