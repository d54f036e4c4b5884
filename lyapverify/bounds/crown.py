"""IBP, CROWN and alpha-CROWN over a compiled :class:`Plan`.

One forward sweep over the atoms computes, for every deduplicated input expression ("slot"),
its interval: IBP from the atom intervals (exact for expressions of the input alone), intersected
with any reference bounds (a parent box's), then - for CROWN - tightened by a backward linear
pass restricted to the rows whose relaxation is inexact (e.g. unstable ReLUs; rows of smooth
atoms always). The output rows ``C y`` (and ``-C y`` for the upper bound) get one final backward
pass; the result is intersected with IBP, so CROWN is never looser than IBP.

Backward pass (CROWN, eq. of Zhang et al. 2018 in matrix form): with ``A_j: [B, R, d_j]``
the coefficients on atom ``h_j``, processing atoms in reverse topological order,
``A_z = A+ * sl + A- * su`` on each input ``z`` of atom ``k``, ``A_j += A_z @ W_kj``,
``bias += A_z @ b_k + sum(A+ * bl + A- * bu)``; at the input, concretise over the box:
``lb = bias + A_0 @ center - |A_0| @ radius``. Lower bounds only: an upper bound of ``c.y``
is minus the lower bound of ``-c.y`` (so upper rows get their own alpha-CROWN relaxations).
Coefficients stay batch-shared (``[1, R, d]``) until the first relaxation.
"""

from __future__ import annotations

import math

import torch

from lyapverify.bounds.plan import Plan


def _concretize(A: torch.Tensor, c: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """min over the box of ``A x``: ``A: [B|1, R, n]``, ``c, r: [B, n]`` -> ``[B, R]``."""
    if A.shape[0] == 1:
        A0 = A[0]
        return c @ A0.transpose(0, 1) - r @ A0.abs().transpose(0, 1)
    return torch.bmm(A, c.unsqueeze(-1)).squeeze(-1) - torch.bmm(A.abs(), r.unsqueeze(-1)).squeeze(
        -1
    )


def _concretize_lu(A: torch.Tensor, l: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """min over ``[l, u]`` of ``A h`` from the endpoints (``A+ l + A- u``; no centre-radius
    cancellation): ``A: [B|1, R, d]``, ``l, u: [B, d]`` -> ``[B, R]``."""
    Ap, An = A.clamp(min=0), A.clamp(max=0)
    if A.shape[0] == 1:
        return l @ Ap[0].transpose(0, 1) + u @ An[0].transpose(0, 1)
    return (torch.bmm(Ap, l.unsqueeze(-1)) + torch.bmm(An, u.unsqueeze(-1))).squeeze(-1)


def tighten(l, u, ol, ou, nan: bool = True):
    """Intersect [l, u] with [ol, ou]; ties keep (l, u) (and their gradients). ``nan``: also
    replace NaN entries of (l, u) (only plans with unbounded atoms can produce them)."""
    if nan:
        l = torch.where((ol > l) | torch.isnan(l), ol, l)
        u = torch.where((ou < u) | torch.isnan(u), ou, u)
    else:
        l = torch.where(ol > l, ol, l)
        u = torch.where(ou < u, ou, u)
    return l, u


def _nan_to(x: torch.Tensor, val: float) -> torch.Tensor:
    return torch.where(torch.isnan(x), torch.full_like(x, val), x)


def _rowdot(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum_d A * b`` for ``A: [B|1, R, d]``, ``b: [B|1, R|1, d]`` -> ``[B, R]``."""
    if b.shape[1] == 1 and not (torch.is_grad_enabled() and (A.requires_grad or b.requires_grad)):
        return torch.matmul(A, b.transpose(1, 2)).squeeze(-1)  # fast, but slow to backprop
    return (A * b).sum(-1)


def prep_lines(lines):
    """``(sl, bl, su, bu)`` -> ``(sl, su - sl, bl, bu - bl, bu)`` for the backward step
    (``None`` intercepts are zero; ``bu`` is kept for plans with infinite intercepts)."""
    sl, bl, su, bu = lines
    dsl = [b - a for a, b in zip(sl, su, strict=True)]
    if bl is None:
        dbl = bu
    elif bu is None:
        dbl = -bl
    else:
        dbl = bu - bl
    return sl, dsl, bl, dbl, bu


def _mul_bias(A: torch.Tensor, b: torch.Tensor, finite: bool) -> torch.Tensor:
    """``sum_d A * b`` (``b`` may hold +-inf where A is 0 when not ``finite``)."""
    p = A * b
    if not finite:
        p = torch.where(A == 0, torch.zeros_like(p), p)
    return p.sum(-1)


class Alpha:
    """alpha-CROWN relaxation parameters of one call, stored flat as ``theta: [B, P]``.

    ``layout``: list of ``(start, k, name, R, d, offset)``; ``start`` is a slot index or
    ``"out"``. The per-(start, atom) tensors are views ``[B, R, d]`` of ``theta``.
    """

    def __init__(self, theta: torch.Tensor, layout: list):
        self.theta = theta
        self.layout = layout
        self.views: dict = {}

    def refresh(self):
        th, B = self.theta, self.theta.shape[0]
        # one split (its backward is a single concatenation, unlike per-view slicing)
        parts = th.split([R * d for _s, _k, _n, R, d, _o in self.layout], dim=1)
        views: dict = {}
        for (start, k, name, R, d, _off), v in zip(self.layout, parts, strict=True):
            views.setdefault((start, k), {})[name] = v.reshape(B, R, d)
        self.views = views


class Propagation:
    """State of one bound computation over a plan (see module docstring)."""

    def __init__(
        self,
        plan: Plan,
        xl: torch.Tensor,
        xu: torch.Tensor,
        *,
        crown: bool,
        alpha: Alpha | None = None,
        ref: list | None = None,
        best: list | None = None,
        frozen: list | None = None,
    ):
        self.plan = plan
        self.B = xl.shape[0]
        self.xl, self.xu = xl, xu
        self.c0, self.r0 = (xl + xu) * 0.5, (xu - xl) * 0.5
        self.crown = crown
        self.alpha = alpha
        self.ref = ref
        self.best = best
        self.frozen = frozen  # slot bounds to reuse as they are (alpha with frozen intermediates)
        K = len(plan.atoms) - 1
        self.atom_lu: list = [(xl, xu)] + [None] * K  # per atom: its interval
        self.bnds: list = [None] * (K + 1)  # per atom: list of (l, u) [B, d] for its inputs
        self.ctx: list = [None] * (K + 1)  # same, unsqueezed to [B, 1, d]
        self.lines: list = [None] * (K + 1)  # CROWN's lines per atom ([B, 1, d])
        self.slot_lu: list = [None] * len(plan.slots)
        self.unbounded: list = [None] * (K + 1)  # per atom: [B, 1, d] mask of unbounded inputs
        self.n_backward = 0

    # -- IBP of an expression --------------------------------------------------------------
    def ibp_expr(self, e):
        """Interval ``(lo, hi)`` of ``e`` from the atom intervals' endpoints (``[B, d]`` each):
        ``lo = sum_j l_j W+ + u_j W-``, ``hi = sum_j u_j W+ + l_j W-``. Not centre +- radius:
        that form rounds relative to the interval's width, and an atom such as exp on a wide
        input has ``u >> l``, so ``c - r`` lost ``l`` in float32 (a 3 % error in a softmax
        bound, found by test_operator_containment)."""
        lo = None
        hi = None
        unb = None
        for j, P in e.WposT.items():
            lj, uj = self.atom_lu[j]
            if self.plan.has_inf:
                # unbounded entries (e.g. 1/z with 0 in [l, u]) make exactly the rows that
                # read them unbounded, instead of NaN-poisoning the whole product
                inf = ~(torch.isfinite(lj) & torch.isfinite(uj))
                if bool(inf.any()):
                    lj = torch.where(inf, torch.zeros_like(lj), lj)
                    uj = torch.where(inf, torch.zeros_like(uj), uj)
                    hit = inf.to(lj.dtype) @ (e.WT[j] != 0).to(lj.dtype)
                    unb = hit > 0 if unb is None else unb | (hit > 0)
            N = e.WnegT[j]
            tl = torch.addmm(lj @ P, uj, N)
            th = torch.addmm(uj @ P, lj, N)
            lo = tl if lo is None else lo + tl
            hi = th if hi is None else hi + th
        if lo is None:
            z = e.b.expand(self.B, -1)
            return z, z
        lo, hi = lo + e.b, hi + e.b
        if unb is not None:
            lo = torch.where(unb, torch.full_like(lo, -math.inf), lo)
            hi = torch.where(unb, torch.full_like(hi, math.inf), hi)
        return lo, hi

    # -- the forward sweep -----------------------------------------------------------------
    def run(self):
        plan = self.plan
        for k in range(1, len(plan.atoms)):
            atom = plan.atoms[k]
            bnds = []
            for e in atom.inputs:
                s = e.slot
                if self.slot_lu[s] is None:
                    self.slot_lu[s] = self.slot_bounds(s)
                l, u = self.slot_lu[s]
                bnds.append((-u, -l) if e.neg else (l, u))
            self.bnds[k] = bnds
            lo, hi = atom.ibp(bnds)
            self.atom_lu[k] = (lo, hi)
            if self.crown:
                if plan.has_inf:
                    fin = None
                    for l, u in bnds:
                        f = torch.isfinite(l) & torch.isfinite(u)
                        fin = f if fin is None else fin & f
                    if bool(fin.all()):
                        fin = None
                    else:  # relax unbounded positions trivially (slope 0, bias +-inf)
                        bnds = [
                            (
                                torch.where(fin, l, torch.zeros_like(l)),
                                torch.where(fin, u, torch.zeros_like(u)),
                            )
                            for l, u in bnds
                        ]
                    self.unbounded[k] = None if fin is None else ~fin.unsqueeze(1)
                ctx = atom.prepare([(l.unsqueeze(1), u.unsqueeze(1)) for l, u in bnds])
                self.ctx[k] = ctx
                if self.alpha is None or not atom.params:
                    p = {n: v.unsqueeze(1) for n, v in atom.default_params(bnds).items()}
                    self.lines[k] = prep_lines(self._trivial(k, atom.lines(ctx, p)))
        return self

    def magnitude(self) -> torch.Tensor:
        """``[B]``: the largest finite |value| of any interval of this computation (input box,
        atom inputs and outputs). Float rounding in the engine's affine arithmetic is of the
        order ``eps * (expression length) * magnitude``; this is what a caller needs to decide
        whether a float32 margin is safe (e.g. sin of an argument of size 1e6)."""
        parts = [torch.maximum(self.xl.abs(), self.xu.abs()).amax(1)]
        for lu in self.slot_lu:
            if lu is not None:
                m = torch.maximum(lu[0].abs(), lu[1].abs())
                parts.append(torch.where(torch.isfinite(m), m, torch.zeros_like(m)).amax(1))
        for lu in self.atom_lu[1:]:
            if lu is not None:
                m = torch.maximum(lu[0].abs(), lu[1].abs())
                parts.append(torch.where(torch.isfinite(m), m, torch.zeros_like(m)).amax(1))
        return torch.stack([p.detach() for p in parts], 1).amax(1)

    def slot_bounds(self, s: int):
        plan = self.plan
        if self.frozen is not None and self.frozen[s] is not None:
            return self.frozen[s]
        e = plan.slots[s]
        l, u = self.ibp_expr(e)
        if self.ref is not None and self.ref[s] is not None:
            l, u = tighten(l, u, *self.ref[s], nan=plan.has_inf)
        if self.best is not None and self.best[s] is not None:
            l, u = tighten(l, u, *self.best[s], nan=plan.has_inf)
        if not self.crown or e.exact:
            return l, u
        rows = None
        need = None
        every = False
        for k, i in plan.slot_users[s]:
            atom = plan.atoms[k]
            m = None
            if atom.n_inputs == 1:
                ee = atom.inputs[i]
                m = atom.unstable([(-u, -l) if ee.neg else (l, u)])
            if m is None:
                every = True
                break
            need = m if need is None else need | m
        if not every:
            rows = need.any(0).nonzero().reshape(-1)
            if rows.numel() == 0:
                return l, u
            if rows.numel() == e.d:
                rows = None
        if rows is None:
            terms0 = {j: torch.cat([W, -W], 0).unsqueeze(0) for j, W in e.terms.items()}
            bias0 = torch.cat([e.b, -e.b]).unsqueeze(0)
            S = e.d
        else:
            terms0 = {j: torch.cat([W[rows], -W[rows]], 0).unsqueeze(0) for j, W in e.terms.items()}
            bias0 = torch.cat([e.b[rows], -e.b[rows]]).unsqueeze(0)
            S = int(rows.numel())
        get = self._getter(s, rows, e.d)
        A0, bias = self.backward(terms0, bias0, plan.slot_atoms[s], get)
        lb = bias + _concretize(A0, self.c0, self.r0) if A0 is not None else bias.expand(self.B, -1)
        nl, nu = lb[:, :S], -lb[:, S:]
        if rows is None:
            nl, nu = tighten(nl, nu, l, u, nan=plan.has_inf)
            if need is not None and not every:  # see below
                nl, nu = torch.where(need, nl, l), torch.where(need, nu, u)
            return nl, nu
        lr, ur = l.index_select(1, rows), u.index_select(1, rows)
        nl, nu = tighten(nl, nu, lr, ur, plan.has_inf)
        # use the refined rows only where that box needs them, so a box's bounds do not
        # depend on which other boxes share its batch
        m = need.index_select(1, rows)
        nl, nu = torch.where(m, nl, lr), torch.where(m, nu, ur)
        return l.index_copy(1, rows, nl), u.index_copy(1, rows, nu)

    def _trivial(self, k, lines):
        m = self.unbounded[k]
        if m is None:
            return lines
        sl, bl, su, bu = lines
        inf = torch.full_like(m, math.inf, dtype=sl[0].dtype)
        zero = torch.zeros_like(inf)
        sl = [torch.where(m, zero, s) for s in sl]
        su = [torch.where(m, zero, s) for s in su]
        bl = torch.where(m, -inf, zero if bl is None else bl)
        bu = torch.where(m, inf, zero if bu is None else bu)
        return sl, bl, su, bu

    def _getter(self, start, rows, d_start):
        if self.alpha is None:
            return lambda k: self.lines[k]
        views = self.alpha.views
        if rows is not None:
            full = torch.cat([rows, rows + d_start])

        def get(k):
            p = views.get((start, k))
            if p is None:
                return self.lines[k]
            if rows is not None:
                p = {n: v.index_select(1, full) for n, v in p.items()}
            return prep_lines(self._trivial(k, self.plan.atoms[k].lines(self.ctx[k], p)))

        return get

    # -- backward pass ---------------------------------------------------------------------
    def backward(self, terms0: dict, bias0: torch.Tensor, atom_order, get_lines):
        """Backward linear pass. ``terms0[j]: [B|1, R, d_j]``, ``bias0: [B|1, R]``.

        Returns ``(A_0 [B|1, R, n] or None, bias [B|1, R])``.
        """
        self.n_backward += 1
        atoms = self.plan.atoms
        acc: dict = dict(terms0)
        bias = bias0
        finite = not self.plan.has_inf
        for k in atom_order:
            A = acc.pop(k, None)
            if A is None:
                continue
            atom = atoms[k]
            sl, dsl, bl, dbl, bu = get_lines(k)
            # A+ s_l + A- s_u = A s_l + min(A, 0) (s_u - s_l): no sign masks, fused ops
            An = A.clamp(max=0)
            for i, e in enumerate(atom.inputs):
                Az = torch.addcmul(A * sl[i], An, dsl[i])
                for j, W in e.terms.items():
                    t = Az @ W
                    acc[j] = t if j not in acc else acc[j] + t
                bias = bias + Az @ e.b
            if finite:
                if bl is not None:
                    bias = bias + _rowdot(A, bl)
                if dbl is not None:
                    bias = bias + _rowdot(An, dbl)
            elif bl is not None or dbl is not None:
                # +-inf intercepts (unbounded atoms): count them only where A != 0
                Ap = A - An
                if bl is not None:
                    bias = bias + _mul_bias(Ap, bl, False)
                if bu is not None:
                    bias = bias + _mul_bias(An, bu, False)
        return acc.get(0), bias

    # -- the output rows -------------------------------------------------------------------
    def output(self, Cs: torch.Tensor, want_crown: bool):
        """Bounds of rows ``Cs y`` (``Cs: [R, k]`` or ``[B, R, k]``).

        Returns ``(lb_ibp [B, R], lb_crown [B, R] or None, A_0, bias)``.
        """
        out = self.plan.out
        if Cs.dim() == 2:
            Cs = Cs.unsqueeze(0)
        terms0 = {j: Cs @ W for j, W in out.terms.items()}
        bias0 = Cs @ out.b
        lb_ibp = bias0.expand(self.B, -1)
        for j, A in terms0.items():
            lj, uj = self.atom_lu[j]
            unb = None
            if self.plan.has_inf:
                inf = ~(torch.isfinite(lj) & torch.isfinite(uj))
                if bool(inf.any()):
                    lj = torch.where(inf, torch.zeros_like(lj), lj)
                    uj = torch.where(inf, torch.zeros_like(uj), uj)
                    nz = (A != 0).to(lj.dtype)
                    unb = (torch.matmul(nz, inf.to(lj.dtype).unsqueeze(-1)).squeeze(-1)) > 0
            lb_ibp = lb_ibp + _concretize_lu(A, lj, uj)
            if unb is not None:
                lb_ibp = torch.where(unb, torch.full_like(lb_ibp, -math.inf), lb_ibp)
        lb_ibp = _nan_to(lb_ibp, -math.inf)
        if not want_crown:
            return lb_ibp, None, None, None
        get = self._getter("out", None, 0)
        A0, bias = self.backward(terms0, bias0, self.plan.out_atoms, get)
        if A0 is None:
            A0 = torch.zeros(
                Cs.shape[0], Cs.shape[1], self.plan.n, dtype=Cs.dtype, device=Cs.device
            )
        bias = bias.expand(self.B, -1) if bias.shape[0] == 1 else bias
        lb = bias + _concretize(A0, self.c0, self.r0)
        return lb_ibp, _nan_to(lb, -math.inf), A0, bias


# ---------------------------------------------------------------------------------------------
# alpha-CROWN


def alpha_layout(plan: Plan, R_out: int, optimize_intermediate: bool) -> list:
    """Parameter layout: per start (slot or "out") and atom it crosses, ``R x d`` per name."""
    layout = []
    off = 0
    starts = []
    if optimize_intermediate:
        starts = [(s, 2 * e.d, plan.slot_atoms[s]) for s, e in enumerate(plan.slots) if not e.exact]
    starts.append(("out", R_out, plan.out_atoms))
    for start, R, order in starts:
        for k in sorted(order):
            atom = plan.atoms[k]
            for name in atom.params:
                layout.append((start, k, name, R, atom.d, off))
                off += R * atom.d
    return layout


def alpha_init(plan: Plan, prop: Propagation, layout: list, B: int) -> torch.Tensor:
    """theta: ``[B, P]`` initialised at CROWN's choices (from a CROWN propagation)."""
    P = layout[-1][5] + layout[-1][3] * layout[-1][4] if layout else 0
    theta = torch.empty(B, P, dtype=prop.c0.dtype, device=prop.c0.device)
    cache: dict = {}
    for _start, k, name, R, d, off in layout:
        if k not in cache:
            cache[k] = plan.atoms[k].default_params(prop.bnds[k])
        v = cache[k][name]  # [B, d]
        theta[:, off : off + R * d] = v.detach().unsqueeze(1).expand(B, R, d).reshape(B, R * d)
    return torch.nan_to_num(theta, nan=0.5).clamp_(0.0, 1.0)  # (NaN: from unbounded inputs)
