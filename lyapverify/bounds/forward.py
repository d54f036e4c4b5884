"""CROWN with forward-mode intermediate bounds cut at narrow atoms (method ``"crown-forward"``).

For graphs with few inputs and many layers (an M-step closed loop unrolled over a 2-D state)
backward CROWN's intermediate bounds cost ``O(depth²)``: every unstable row of every layer is
propagated back to the input. Here the intermediate bounds cost ``O(depth)``:

* *Narrow* atoms (``d <= cut_width``, e.g. the sin/cos/clip of a plant state, an Abs of a
  scalar V term) carry two linear functions of the input ``x`` per box::

      Al_k x + al_k  <=  h_k(x)  <=  Au_k x + au_k            Al_k, Au_k: [B, d_k, n]

  from their relaxation lines (``h >= sl z + bl``: ``sl+`` takes the lower, ``sl-`` the upper
  function of the input ``z``; the mirror for ``h <= su z + bu``).
* The functions of an atom's input ``z`` come from a backward CROWN pass that stops at the
  nearest narrow atoms (and the input) and substitutes their functions (``A+ Al + A- Au``):
  through the wide atoms of one network evaluation, not through the whole unrolled graph.
* A wide atom's input only needs an interval, and only where the atom is unstable: those
  (box, neuron) pairs are refined, each as one item of a virtual batch (so the cost follows
  the unstable neurons of each box, not their union over the batch).
* The output rows get the usual full backward CROWN pass over these intermediate bounds
  (``lA``/``lbias`` are CROWN's); every interval is intersected with IBP, as in
  :class:`~lyapverify.bounds.crown.Propagation`.

Soundness: every line is valid on the interval of its input (which encloses the input), a
backward pass gives valid linear bounds of its rows in terms of the atoms where it stops, and
substituting valid function pairs of those atoms (by the sign of the coefficient) keeps them
valid; concretising over the box gives intervals that enclose the value. ``cut_width=None``
gives plain forward mode (every atom carries functions; much looser through depth, since
``|W|``-products amplify the gaps). No alpha variant.
"""

from __future__ import annotations

import math

import torch

from lyapverify.bounds.crown import Propagation, tighten


def _scale(s: torch.Tensor, t: torch.Tensor, inf_ok: bool) -> torch.Tensor:
    """``s * t`` with ``0 * inf = 0`` when ``inf_ok`` (unbounded intercepts)."""
    p = s * t
    if inf_ok and not bool(torch.isfinite(t).all()):
        p = torch.where(s == 0, torch.zeros_like(p), p)
    return p


def _affine_bias(W: torch.Tensor, b: torch.Tensor, inf_ok: bool) -> torch.Tensor:
    """``b @ W^T`` for ``W: [d, d_j]`` (entries >= 0 or <= 0), ``b: [B, d_j]`` possibly ±inf:
    infinite entries count only where W != 0 (no NaN)."""
    if not inf_ok:
        return b @ W.transpose(0, 1)
    fin = torch.isfinite(b)
    if bool(fin.all()):
        return b @ W.transpose(0, 1)
    out = torch.where(fin, b, torch.zeros_like(b)) @ W.transpose(0, 1)
    nz = (W != 0).to(b.dtype).transpose(0, 1)
    pos = ((b == math.inf).to(b.dtype) @ nz) > 0
    neg = ((b == -math.inf).to(b.dtype) @ nz) > 0
    out = torch.where(pos, torch.full_like(out, math.inf), out)
    return torch.where(neg, torch.full_like(out, -math.inf), out)


class ForwardPropagation(Propagation):
    """:class:`Propagation` whose intermediate (slot) bounds come from forward-mode linear
    functions instead of backward passes (module docstring). Only for ``crown=True``."""

    def __init__(self, plan, xl, xu, cut_width: int | None = 4, **kw):
        super().__init__(plan, xl, xu, **kw)
        self.cut_width = cut_width
        B, n = xl.shape
        eye = torch.eye(n, dtype=xl.dtype, device=xl.device).expand(B, n, n)
        zero = torch.zeros(B, n, dtype=xl.dtype, device=xl.device)
        K = len(plan.atoms)
        # per atom output: (Al [B, d, n], al [B, d], Au, au); atom 0 is the input itself
        self.fwd: list = [None] * K
        self.fwd[0] = (eye, zero, eye, zero)
        self.slot_fwd: list = [None] * len(plan.slots)
        self._split: dict = {}
        self.inf_ok = bool(plan.has_inf)

    def _pos_neg(self, s: int):
        if s not in self._split:
            e = self.plan.slots[s]
            self._split[s] = {j: (W.clamp(min=0), W.clamp(max=0)) for j, W in e.terms.items()}
        return self._split[s]

    def _expr_functions(self, s: int):
        """Forward functions of slot ``s``'s expression ``z = sum_j W_j h_j + b``."""
        e = self.plan.slots[s]
        Lz = Uz = None
        lz = e.b.expand(self.B, -1)
        uz = lz
        for j, (Wp, Wn) in self._pos_neg(s).items():
            Al, al, Au, au = self._atom_functions(j)
            tl = torch.matmul(Wp, Al) + torch.matmul(Wn, Au)  # [B, d, n]
            tu = torch.matmul(Wp, Au) + torch.matmul(Wn, Al)
            Lz = tl if Lz is None else Lz + tl
            Uz = tu if Uz is None else Uz + tu
            lz = lz + _affine_bias(Wp, al, self.inf_ok) + _affine_bias(Wn, au, self.inf_ok)
            uz = uz + _affine_bias(Wp, au, self.inf_ok) + _affine_bias(Wn, al, self.inf_ok)
        if Lz is None:
            Lz = torch.zeros(self.B, e.d, self.xl.shape[1], dtype=lz.dtype, device=lz.device)
            Uz = Lz
        return Lz, lz, Uz, uz

    def _atom_functions(self, k: int):
        """Forward functions of atom ``k``'s output from its lines and its inputs' functions."""
        if self.fwd[k] is not None:
            return self.fwd[k]
        atom = self.plan.atoms[k]
        sl, dsl, bl, dbl, bu = self.lines[k]
        Al = Au = None
        al = au = None
        for i, e in enumerate(atom.inputs):
            Lz, lz, Uz, uz = self.slot_fwd[e.slot]
            if e.neg:
                Lz, lz, Uz, uz = -Uz, -uz, -Lz, -lz
            s_l = sl[i].squeeze(1)  # [B, d]
            s_u = (sl[i] + dsl[i]).squeeze(1)
            lp, ln = s_l.clamp(min=0), s_l.clamp(max=0)
            up, un = s_u.clamp(min=0), s_u.clamp(max=0)
            tAl = lp.unsqueeze(-1) * Lz + ln.unsqueeze(-1) * Uz
            tAu = up.unsqueeze(-1) * Uz + un.unsqueeze(-1) * Lz
            tal = _scale(lp, lz, self.inf_ok) + _scale(ln, uz, self.inf_ok)
            tau = _scale(up, uz, self.inf_ok) + _scale(un, lz, self.inf_ok)
            Al = tAl if Al is None else Al + tAl
            Au = tAu if Au is None else Au + tAu
            al = tal if al is None else al + tal
            au = tau if au is None else au + tau
        low = bl.squeeze(1) if bl is not None else None
        upb = bu.squeeze(1) if bu is not None else None
        if low is not None:
            al = al + low
        if upb is not None:
            au = au + upb
        self.fwd[k] = (Al, al, Au, au)
        return self.fwd[k]

    def slot_bounds(self, s: int):
        plan = self.plan
        e = plan.slots[s]
        l, u = self.ibp_expr(e)
        if self.ref is not None and self.ref[s] is not None:
            l, u = tighten(l, u, *self.ref[s], nan=plan.has_inf)
        if self.best is not None and self.best[s] is not None:
            l, u = tighten(l, u, *self.best[s], nan=plan.has_inf)
        if not self.crown:
            return l, u
        rows, need = None, None
        if self.cut_width is None:
            self.slot_fwd[s] = self._expr_functions(s)
        elif e.d <= self.cut_width:
            self.slot_fwd[s] = self._cut_functions(s)
        else:  # a wide slot: only its interval is used, and only where a user is unstable
            rows, need = self._needed_rows(s, l, u)
            if rows is not None and rows.numel() == 0:
                return l, u
            if need is not None and not e.exact:
                return self._sparse_bounds(s, l, u, need)
        if e.exact:
            return l, u
        if self.slot_fwd[s] is not None and rows is None and need is None:
            Lz, lz, Uz, uz = self.slot_fwd[s]
        else:
            Lz, lz, Uz, uz = self._cut_functions(s, rows)
        c, r = self.c0.unsqueeze(-1), self.r0.unsqueeze(-1)  # [B, n, 1]
        fl = lz + (torch.bmm(Lz, c) - torch.bmm(Lz.abs(), r)).squeeze(-1)
        fu = uz + (torch.bmm(Uz, c) + torch.bmm(Uz.abs(), r)).squeeze(-1)
        fl = torch.where(torch.isnan(fl), torch.full_like(fl, -math.inf), fl)
        fu = torch.where(torch.isnan(fu), torch.full_like(fu, math.inf), fu)
        if rows is None:
            nl, nu = tighten(fl, fu, l, u, nan=plan.has_inf)
            if need is not None:
                nl, nu = torch.where(need, nl, l), torch.where(need, nu, u)
            return nl, nu
        lr, ur = l.index_select(1, rows), u.index_select(1, rows)
        nl, nu = tighten(fl, fu, lr, ur, nan=plan.has_inf)
        # refined rows only where that box needs them: a box's bounds do not depend on
        # which other boxes share its batch
        m = need.index_select(1, rows)
        nl, nu = torch.where(m, nl, lr), torch.where(m, nu, ur)
        return l.index_copy(1, rows, nl), u.index_copy(1, rows, nu)

    def _sparse_bounds(self, s: int, l: torch.Tensor, u: torch.Tensor, need: torch.Tensor):
        """Refine exactly the (box, row) pairs of ``need [B, d]``: each pair is one item of a
        virtual batch (its box's lines and cut functions gathered), so the cost follows the
        number of unstable neurons per box, not their union over the batch."""
        plan = self.plan
        e = plan.slots[s]
        ib, ir = need.nonzero(as_tuple=True)  # [P]
        P = int(ib.numel())
        if P == 0:
            return l, u
        bias = torch.stack([e.b[ir], -e.b[ir]], dim=1)  # [P, 2]
        pending = {j: torch.stack([W[ir], -W[ir]], dim=1) for j, W in e.terms.items()}
        acc: dict = {}
        while pending:
            k = max(pending)
            A = pending.pop(k)  # [P, 2, d_k]
            if self._is_cut(k):
                acc[k] = A
                continue
            atom = plan.atoms[k]
            sl, dsl, bl, dbl, bu = self.lines[k]
            An = A.clamp(max=0)
            for i, ee in enumerate(atom.inputs):
                Az = torch.addcmul(A * _rows_of(sl[i], ib), An, _rows_of(dsl[i], ib))
                for j, W in ee.terms.items():
                    t = Az @ W
                    pending[j] = t if j not in pending else pending[j] + t
                bias = bias + Az @ ee.b
            Ap = A - An
            if bl is not None:
                bias = bias + _rowsum(Ap, _rows_of(bl, ib), self.inf_ok)
            if bu is not None:
                bias = bias + _rowsum(An, _rows_of(bu, ib), self.inf_ok)
        n = self.xl.shape[1]
        Ax = torch.zeros(P, 2, n, dtype=self.xl.dtype, device=self.xl.device)
        for j, A in acc.items():
            Al, al, Au, au = self._atom_functions(j)
            Al, Au = Al.index_select(0, ib), Au.index_select(0, ib)
            al, au = al.index_select(0, ib), au.index_select(0, ib)
            Ap, An = A.clamp(min=0), A.clamp(max=0)
            Ax = Ax + torch.matmul(Ap, Al) + torch.matmul(An, Au)
            bias = bias + _rowsum(Ap, al.unsqueeze(1), self.inf_ok)
            bias = bias + _rowsum(An, au.unsqueeze(1), self.inf_ok)
        c, r = self.c0.index_select(0, ib), self.r0.index_select(0, ib)  # [P, n]
        val = bias + (Ax * c.unsqueeze(1)).sum(-1) - (Ax.abs() * r.unsqueeze(1)).sum(-1)
        val = torch.where(torch.isnan(val), torch.full_like(val, -math.inf), val)
        fl, fu = val[:, 0], -val[:, 1]
        nl, nu = l.clone(), u.clone()
        nl[ib, ir] = torch.maximum(l[ib, ir], fl)
        nu[ib, ir] = torch.minimum(u[ib, ir], fu)
        return nl, nu

    def _needed_rows(self, s: int, l: torch.Tensor, u: torch.Tensor):
        """Rows of slot ``s`` some box needs refined: ``(rows, need [B, d])``; ``(None, None)``
        when every row is needed (a user without a stability test, e.g. a smooth atom)."""
        need = None
        for k, i in self.plan.slot_users[s]:
            atom = self.plan.atoms[k]
            if atom.n_inputs != 1:
                return None, None
            ee = atom.inputs[i]
            m = atom.unstable([(-u, -l) if ee.neg else (l, u)])
            if m is None:
                return None, None
            need = m if need is None else need | m
        rows = need.any(0).nonzero().reshape(-1)
        if rows.numel() == l.shape[1]:
            return None, need
        return rows, need

    # -- back-substitution to the nearest narrow atoms ---------------------------------------
    def _is_cut(self, k: int) -> bool:
        return k == 0 or self.plan.atoms[k].d <= self.cut_width

    def _cut_functions(self, s: int, rows: torch.Tensor | None = None):
        """Functions of slot ``s`` (its ``rows`` only, if given) by a backward pass that stops
        at narrow atoms (``d <= cut_width``, and the input): rows ``+z`` and ``-z`` are
        propagated back through the wide atoms between them, and the narrow atoms' forward
        functions are substituted. Returns ``(Lz [B, r, n], lz [B, r], Uz, uz)``."""
        plan = self.plan
        e = plan.slots[s] if rows is None else plan.slots[s].rows(rows)
        terms0 = {j: torch.cat([W, -W], 0).unsqueeze(0) for j, W in e.terms.items()}
        bias = torch.cat([e.b, -e.b]).unsqueeze(0)
        acc: dict = {}
        pending = dict(terms0)
        atoms = plan.atoms
        while pending:
            k = max(pending)
            A = pending.pop(k)
            if self._is_cut(k):
                acc[k] = A
                continue
            atom = atoms[k]
            sl, dsl, bl, dbl, bu = self.lines[k]
            An = A.clamp(max=0)
            for i, ee in enumerate(atom.inputs):
                Az = torch.addcmul(A * sl[i], An, dsl[i])
                for j, W in ee.terms.items():
                    t = Az @ W
                    pending[j] = t if j not in pending else pending[j] + t
                bias = bias + Az @ ee.b
            Ap = A - An
            if bl is not None:
                bias = bias + _rowsum(Ap, bl, self.inf_ok)
            if bu is not None:
                bias = bias + _rowsum(An, bu, self.inf_ok)
            elif bl is None and dbl is not None:
                bias = bias + _rowsum(An, dbl, self.inf_ok)
        B, n = self.xl.shape
        R = bias.shape[-1]
        Ax = torch.zeros(B, R, n, dtype=self.xl.dtype, device=self.xl.device)
        bias = bias.expand(B, R)
        for j, A in acc.items():
            Al, al, Au, au = self._atom_functions(j)
            Ap, An = A.clamp(min=0), A.clamp(max=0)
            Ax = Ax + torch.matmul(Ap, Al) + torch.matmul(An, Au)
            bias = bias + _rowsum(Ap, al.unsqueeze(1), self.inf_ok)
            bias = bias + _rowsum(An, au.unsqueeze(1), self.inf_ok)
        d = e.d
        return Ax[:, :d], bias[:, :d], -Ax[:, d:], -bias[:, d:]


def _rows_of(t: torch.Tensor, ib: torch.Tensor) -> torch.Tensor:
    """Per-box line tensor ``[B|1, 1, d]`` (or a scalar) -> ``[P, 1, d]`` for pairs ``ib``."""
    if not isinstance(t, torch.Tensor) or t.dim() == 0 or t.shape[0] == 1:
        return t
    return t.index_select(0, ib)


def _rowsum(A: torch.Tensor, b: torch.Tensor, inf_ok: bool) -> torch.Tensor:
    """``sum_d A * b`` (``A: [B|1, R, d]``, ``b: [B|1, 1|R, d]``), 0 * inf = 0 if ``inf_ok``."""
    if inf_ok and not bool(torch.isfinite(b).all()):
        p = A * b
        return torch.where(A == 0, torch.zeros_like(p), p).sum(-1)
    if b.shape[-2] == 1:
        return torch.matmul(A, b.transpose(-1, -2)).squeeze(-1)
    return (A * b).sum(-1)
