"""Public bound API: :class:`BoundedGraph`, :class:`BoundResult`, :func:`compute_bounds`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from lyapverify.bounds.crown import Alpha, Propagation, alpha_init, alpha_layout
from lyapverify.bounds.graph import Graph
from lyapverify.bounds.loader import load_graph
from lyapverify.bounds.plan import Plan, compile_plan
from lyapverify.errors import UserError

METHODS = {
    "ibp": "ibp",
    "crown": "crown",
    "alpha-crown": "alpha-crown",
    "alpha_crown": "alpha-crown",
    "alphacrown": "alpha-crown",
    "crown-forward": "crown-forward",  # CROWN, forward-mode intermediate bounds (bounds/forward.py)
}


# ---------------------------------------------------------------------------------------------
# states that branch-and-bound carries from a parent box to its children


class _BatchState:
    """Base of per-box states: ``select(idx)``, ``repeat_interleave(r)``, ``cat``, ``len``."""

    def _map(self, fn):
        raise NotImplementedError

    def select(self, idx) -> _BatchState:
        """Boxes ``idx`` (index tensor, list or bool mask over the batch)."""
        if isinstance(idx, (list, tuple, np.ndarray)):
            idx = torch.as_tensor(np.asarray(idx))
        return self._map(lambda t: t[idx.to(t.device)])

    def repeat_interleave(self, repeats) -> _BatchState:
        """Each box repeated ``repeats`` times in place (children of a split: ``2``)."""
        if isinstance(repeats, torch.Tensor):
            return self._map(lambda t: t.repeat_interleave(repeats.to(t.device), dim=0))
        return self._map(lambda t: t.repeat_interleave(int(repeats), dim=0))

    def to(self, device) -> _BatchState:
        return self._map(lambda t: t.to(device))


@dataclass
class Intermediate(_BatchState):
    """Pre-activation bounds of every deduplicated atom input ("slot") of a plan.

    ``bounds[s] = (l, u)``, each ``[B, d_s]``; pass back as ``ref_bounds`` for sub-boxes
    (children intersect their own bounds with them: sound since child ⊂ parent).
    """

    bounds: list
    signature: tuple

    def _map(self, fn):
        return Intermediate(
            [None if b is None else (fn(b[0]), fn(b[1])) for b in self.bounds], self.signature
        )

    def __len__(self):
        return next((int(b[0].shape[0]) for b in self.bounds if b is not None), 0)

    @staticmethod
    def cat(parts: list) -> Intermediate:
        bounds = []
        for s in range(len(parts[0].bounds)):
            if any(p.bounds[s] is None for p in parts):
                bounds.append(None)
            else:
                bounds.append(
                    (
                        torch.cat([p.bounds[s][0] for p in parts]),
                        torch.cat([p.bounds[s][1] for p in parts]),
                    )
                )
        return Intermediate(bounds, parts[0].signature)


@dataclass
class AlphaState(_BatchState):
    """alpha-CROWN parameters per box, ``theta: [B, P]`` in [0, 1], with their layout.

    Valid warm start for the same graph, C row count and ``optimize_intermediate`` setting;
    a mismatching state is ignored (fresh CROWN initialisation).
    """

    theta: torch.Tensor
    signature: tuple

    def _map(self, fn):
        return AlphaState(fn(self.theta), self.signature)

    def __len__(self):
        return int(self.theta.shape[0])

    @staticmethod
    def cat(parts: list) -> AlphaState:
        return AlphaState(torch.cat([p.theta for p in parts]), parts[0].signature)


@dataclass
class BoundResult:
    """Bounds on ``C y`` over input boxes.

    Attributes:
        lb, ub: ``[B, S]`` (``S`` = rows of C, or k outputs when C is None). With
            ``need_upper=False`` ``ub`` is an IBP bound (over the tightened intermediate
            intervals): cheap, sound, looser.
        lA, lbias, uA, ubias: (``return_A``) linear bounds w.r.t. the flattened, concatenated
            input: ``lA [B, S, n]``, ``lbias [B, S]`` with ``lA x + lbias <= C y <= uA x + ubias``
            for every x in the box (``uA``/``ubias`` None without upper bounds; all None for IBP).
            ``lb`` may be tighter than the minimum of the linear bound (it is intersected with
            IBP).
        intermediate: (``return_intermediate``) :class:`Intermediate`.
        alpha_state: (alpha-CROWN) :class:`AlphaState` of the last iterate.
        magnitude: (``return_magnitude``) ``[B]`` the largest |value| of any intermediate
            interval of the box (see
            "Float soundness" in the README: rounding errors are about
            ``eps * width * magnitude``; a float32 margin much below that needs float64).
        method: the method used; stats: e.g. ``{"iterations": 20, "backward_passes": ...}``.
    """

    lb: torch.Tensor
    ub: torch.Tensor
    lA: torch.Tensor | None = None
    lbias: torch.Tensor | None = None
    uA: torch.Tensor | None = None
    ubias: torch.Tensor | None = None
    intermediate: Intermediate | None = None
    alpha_state: AlphaState | None = None
    magnitude: torch.Tensor | None = None
    method: str = "crown"
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------


class BoundedGraph:
    """A model prepared for bound propagation; built once, reused for many batches.

    Args:
        model: ``.onnx`` path, ``onnx.ModelProto``, ``torch.nn.Module`` or :class:`Graph`.
        dtype, device: working precision and device of every bound computation.
        input_shapes, example_inputs: see :func:`load_graph` (needed for modules).

    Inputs are the graph inputs flattened and concatenated (``n = sum of their sizes``);
    outputs likewise (``k``), in graph order. When built from an ``nn.Module``, bounds are
    differentiable w.r.t. its parameters (the plan is rebuilt from the live weights whenever
    they change, e.g. after an optimiser step).
    """

    def __init__(
        self,
        model,
        *,
        dtype=torch.float32,
        device="cpu",
        input_shapes=None,
        example_inputs=None,
    ):
        self.graph: Graph = load_graph(
            model, input_shapes=input_shapes, example_inputs=example_inputs
        )
        self.dtype = dtype
        self.device = torch.device(device)
        self._cache: tuple | None = None
        self.plan(grad=False)  # validate every node now (UnsupportedOperatorError at load)

    # -- sizes -----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.graph.n

    @property
    def k(self) -> int:
        return self.graph.k

    @property
    def input_dims(self) -> list[int]:
        return self.graph.input_dims

    @property
    def output_dims(self) -> list[int]:
        return self.graph.output_dims

    def __repr__(self) -> str:
        p = self.plan(grad=False)
        kinds: dict = {}
        for a in p.atoms[1:]:
            kinds[a.kind] = kinds.get(a.kind, 0) + a.d
        return f"BoundedGraph(n={self.n}, k={self.k}, atoms={kinds}, slots={len(p.slots)})"

    # -- plan ------------------------------------------------------------------------------
    def _needs_grad(self) -> bool:
        return torch.is_grad_enabled() and any(
            t.requires_grad for t in self.graph.live_tensors().values()
        )

    def plan(self, grad: bool | None = None) -> Plan:
        """The compiled plan (cached while the bound parameters are unchanged)."""
        if grad is None:
            grad = self._needs_grad()
        if grad:
            return compile_plan(self.graph, self.dtype, self.device)
        key = self.graph.param_versions()
        if self._cache is None or self._cache[0] != key:
            with torch.no_grad():
                self._cache = (key, compile_plan(self.graph, self.dtype, self.device))
        return self._cache[1]

    # -- inputs ----------------------------------------------------------------------------
    def _as_flat(self, v, what: str) -> torch.Tensor:
        dims = self.input_dims
        if isinstance(v, dict):
            v = [v[name] for name in self.graph.input_names]
        if isinstance(v, (list, tuple)) and len(v) == len(dims) and len(dims) > 1:
            parts = [self._tensor(p, what) for p in v]
            B = max(p.shape[0] if p.dim() > 1 else 1 for p in parts)
            parts = [
                (p.reshape(1, -1) if p.dim() == 1 else p.reshape(p.shape[0], -1)).expand(B, -1)
                for p in parts
            ]
            for p, d, name in zip(parts, dims, self.graph.input_names, strict=True):
                if p.shape[1] != d:
                    raise UserError(f"{what}: input {name!r} has size {p.shape[1]}, expected {d}")
            return torch.cat(parts, 1)
        t = self._tensor(v, what)
        if t.dim() == 1:
            t = t.unsqueeze(0)
        t = t.reshape(t.shape[0], -1)
        if t.shape[1] != self.n:
            raise UserError(f"{what}: expected {self.n} input values per box, got {t.shape[1]}")
        return t

    def flatten_inputs(self, v) -> torch.Tensor:
        """Per-input values (tuple/list/dict, or one ``[B, n]``/``[n]`` tensor) -> ``[B, n]``."""
        return self._as_flat(v, "input")

    def _tensor(self, v, what) -> torch.Tensor:
        try:
            t = torch.as_tensor(np.asarray(v)) if not isinstance(v, torch.Tensor) else v
        except Exception:  # noqa: BLE001
            raise UserError(f"{what}: not a numeric array") from None
        return t.to(dtype=self.dtype, device=self.device)

    def _boxes(self, lower, upper):
        xl = self._as_flat(lower, "lower")
        xu = self._as_flat(upper, "upper")
        if xl.shape[0] != xu.shape[0]:
            if xl.shape[0] == 1:
                xl = xl.expand_as(xu)
            elif xu.shape[0] == 1:
                xu = xu.expand_as(xl)
            else:
                raise UserError(f"lower has {xl.shape[0]} boxes, upper {xu.shape[0]}")
        if bool((xl > xu).any()):
            raise UserError("lower > upper in some box")
        if not bool(torch.isfinite(xl).all() and torch.isfinite(xu).all()):
            raise UserError("box bounds must be finite")
        return xl, xu

    # -- evaluation ------------------------------------------------------------------------
    def forward(self, x) -> torch.Tensor:
        """Concrete outputs ``[B, k]`` at points ``x`` (``[B, n]``, or one tensor per input)."""
        return self.plan().forward(self._as_flat(x, "x"))

    __call__ = forward

    # -- bounds ----------------------------------------------------------------------------
    def bound(
        self,
        lower,
        upper,
        *,
        C=None,
        method: str = "crown",
        need_upper: bool = True,
        return_A: bool = False,
        return_intermediate: bool = False,
        alpha_state: AlphaState | None = None,
        ref_bounds: Intermediate | None = None,
        alpha_iterations: int = 20,
        alpha_lr: float = 0.1,
        optimize_intermediate: bool = True,
        target=None,
        patience: int = 4,
        batch_chunk: int | None = None,
        return_magnitude: bool = False,
    ) -> BoundResult:
        """Bounds on ``C y`` for every box ``[lower, upper]``.

        Args:
            lower, upper: ``[B, n]`` or ``[n]`` (tensor/array), or one per graph input
                (tuple/list/dict) for multi-input graphs.
            C: ``[S, k]`` (shared) or ``[B, S, k]`` (per box); None = identity (all outputs).
            method: ``"ibp"``, ``"crown"`` or ``"alpha-crown"``.
            need_upper: False skips the upper rows (``ub`` is then IBP's).
            return_A: also return the linear bounds (see :class:`BoundResult`).
            return_intermediate: also return the pre-activation bounds (:class:`Intermediate`).
            alpha_state: warm start for alpha-CROWN (e.g. a parent's ``state.repeat_interleave(2)``).
            ref_bounds: an :class:`Intermediate` of a superset box per box (e.g. the parent's,
                repeated for its children); intersected with this call's bounds.
            alpha_iterations, alpha_lr, patience: Adam iterations, step size, and early stop
                after ``patience`` iterations without improvement.
            optimize_intermediate: alpha-CROWN also optimises the relaxations used for
                intermediate bounds (tighter, slower); False freezes them at CROWN's.
            target: ``[B, S]`` or ``[S]``: alpha-CROWN stops early once every ``lb > target``,
                and stops optimising rows that already exceed it.
            batch_chunk: split the batch into chunks of this size (memory); default 8192 for
                IBP/CROWN and 1024 for alpha-CROWN.
            return_magnitude: also return ``magnitude`` (float-rounding scale, see
                :class:`BoundResult`).
        """
        m = METHODS.get(str(method).lower())
        if m is None:
            raise UserError(f"unknown bound method {method!r} (expected ibp, crown or alpha-crown)")
        xl, xu = self._boxes(lower, upper)
        B = xl.shape[0]
        Cm = self._spec(C, B)
        tgt = None
        if target is not None:
            tgt = torch.as_tensor(target, dtype=self.dtype, device=self.device)
            tgt = tgt.expand(B, Cm.shape[-2]) if tgt.dim() < 2 else tgt
        chunk = batch_chunk or (1024 if m == "alpha-crown" else 8192)
        kw = dict(
            method=m,
            need_upper=need_upper,
            return_A=return_A,
            return_intermediate=return_intermediate,
            alpha_iterations=alpha_iterations,
            alpha_lr=alpha_lr,
            optimize_intermediate=optimize_intermediate,
            patience=patience,
            return_magnitude=return_magnitude,
        )
        if B <= chunk:
            return self._bound(xl, xu, Cm, alpha_state, ref_bounds, tgt, **kw)
        parts = []
        for a in range(0, B, chunk):
            sl = slice(a, min(B, a + chunk))
            idx = torch.arange(sl.start, sl.stop)
            parts.append(
                self._bound(
                    xl[sl],
                    xu[sl],
                    Cm[sl] if Cm.dim() == 3 else Cm,
                    alpha_state.select(idx) if alpha_state is not None else None,
                    ref_bounds.select(idx) if ref_bounds is not None else None,
                    tgt[sl] if tgt is not None else None,
                    **kw,
                )
            )
        return _cat_results(parts)

    def _spec(self, C, B):
        k = self.k
        if C is None:
            return torch.eye(k, dtype=self.dtype, device=self.device)
        Cm = self._tensor(C, "C")
        if Cm.dim() == 1:
            Cm = Cm.unsqueeze(0)
        if Cm.shape[-1] != k or Cm.dim() > 3 or (Cm.dim() == 3 and Cm.shape[0] != B):
            raise UserError(f"C must be [S, {k}] or [{B}, S, {k}], got {list(Cm.shape)}")
        return Cm

    def _signature(self, plan: Plan) -> tuple:
        return tuple((e.d, tuple(e.terms)) for e in plan.slots)

    def _bound(
        self,
        xl,
        xu,
        Cm,
        alpha_state,
        ref_bounds,
        tgt,
        *,
        method,
        need_upper,
        return_A,
        return_intermediate,
        alpha_iterations,
        alpha_lr,
        optimize_intermediate,
        patience,
        return_magnitude,
    ) -> BoundResult:
        grad = self._needs_grad()
        plan = self.plan(grad)
        S = Cm.shape[-2]
        Cs = torch.cat([Cm, -Cm], dim=-2) if need_upper else Cm
        ref = None
        sig = self._signature(plan)
        if ref_bounds is not None:
            has = any(b is not None for b in ref_bounds.bounds)
            if ref_bounds.signature != sig or (has and len(ref_bounds) != xl.shape[0]):
                raise UserError("ref_bounds do not match this graph / batch")
            ref = ref_bounds.bounds
        crown = method != "ibp"
        pre = None
        if crown:
            # plain IBP first: CROWN's result is intersected with it, so CROWN is never looser
            # than IBP even by rounding (the IBP inside CROWN uses the tightened intervals)
            pre = Propagation(plan, xl, xu, crown=False, ref=ref).run()
            lb_pre, _, _, _ = pre.output(Cs, False)
        prop_cls = Propagation
        if method == "crown-forward":
            from lyapverify.bounds.forward import ForwardPropagation as prop_cls
        prop = prop_cls(plan, xl, xu, crown=crown, ref=ref, best=pre.slot_lu if pre else None).run()
        lb_ibp, lb_cr, A0, bias = prop.output(Cs, crown)
        if pre is not None:
            lb_ibp = torch.fmax(lb_ibp, lb_pre)
        stats = {"backward_passes": prop.n_backward}
        state = None
        if method == "alpha-crown":
            lb_cr, A0, bias, prop, state, st = self._alpha(
                plan,
                prop,
                xl,
                xu,
                Cs,
                ref,
                lb_ibp,
                lb_cr,
                A0,
                bias,
                alpha_state,
                tgt,
                S,
                need_upper,
                alpha_iterations,
                alpha_lr,
                optimize_intermediate,
                patience,
                grad,
                return_A,
            )
            stats.update(st)
        lb_all = lb_ibp if lb_cr is None else torch.fmax(lb_cr, lb_ibp)
        lb = lb_all[:, :S]
        if need_upper:
            ub = -lb_all[:, S:]
        else:
            ub_ibp, _, _, _ = prop.output(-Cm, False)
            if pre is not None:
                ub_ibp = torch.fmax(ub_ibp, pre.output(-Cm, False)[0])
            ub = -ub_ibp
        ub = torch.where(torch.isnan(ub), torch.full_like(ub, math.inf), ub)
        res = BoundResult(lb=lb, ub=ub, method=method, stats=stats, alpha_state=state)
        if return_magnitude:
            res.magnitude = prop.magnitude()
        if return_A and A0 is not None:
            A0 = A0.expand(xl.shape[0], -1, -1) if A0.shape[0] == 1 else A0
            res.lA, res.lbias = A0[:, :S], bias[:, :S]
            if need_upper:
                res.uA, res.ubias = -A0[:, S:], -bias[:, S:]
        if return_intermediate:
            res.intermediate = Intermediate(
                [None if b is None else (b[0].detach(), b[1].detach()) for b in prop.slot_lu], sig
            )
        return res

    def _alpha(
        self,
        plan,
        prop,
        xl,
        xu,
        Cs,
        ref,
        lb_ibp,
        lb_cr,
        A0,
        bias,
        alpha_state,
        tgt,
        S,
        need_upper,
        iters,
        lr,
        optimize_intermediate,
        patience,
        grad,
        return_A,
    ):
        """Optimise relaxation parameters by Adam with projection to [0, 1] (alpha-CROWN).

        Starts at CROWN's choices (or ``alpha_state``); keeps, per row, the best bound of all
        iterates (the CROWN bound included), so the result is never looser than CROWN.
        """
        B = xl.shape[0]
        R = Cs.shape[-2]
        layout = alpha_layout(plan, R, optimize_intermediate)
        sig = (self._signature(plan), R, optimize_intermediate)
        if not layout:
            return lb_cr, A0, bias, prop, None, {"iterations": 0}
        if (
            alpha_state is not None
            and alpha_state.signature == sig
            and alpha_state.theta.shape[0] == B
        ):
            theta0 = alpha_state.theta.to(dtype=self.dtype, device=self.device)
        else:
            theta0 = alpha_init(plan, prop, layout, B)
        plan_ng = self.plan(grad=False) if grad else plan
        best_lb = torch.fmax(lb_cr, lb_ibp).detach()
        best_A = A0.detach().expand(B, -1, -1).clone() if return_A else None
        best_bias = bias.detach().clone() if return_A else None
        best_slots = [None if b is None else (b[0].detach(), b[1].detach()) for b in prop.slot_lu]
        frozen = None if optimize_intermediate else best_slots
        theta = theta0.detach().clone().requires_grad_(True)
        try:
            opt = torch.optim.Adam([theta], lr=lr, fused=True)
        except (RuntimeError, TypeError):  # fused Adam unavailable for this device/dtype
            opt = torch.optim.Adam([theta], lr=lr)
        alpha = Alpha(theta, layout)
        xl_d, xu_d = xl.detach(), xu.detach()
        active = torch.ones_like(best_lb, dtype=torch.bool)
        if tgt is not None:
            tg = torch.cat([tgt, torch.full_like(tgt, -math.inf)], 1) if need_upper else tgt
        it = 0
        stale = 0
        best_total = float(best_lb.sum())
        n_back = 0
        with torch.enable_grad():
            for it in range(1, iters + 1):
                alpha.refresh()
                p = Propagation(
                    plan_ng,
                    xl_d,
                    xu_d,
                    crown=True,
                    alpha=alpha,
                    ref=ref,
                    best=best_slots,
                    frozen=frozen,
                ).run()
                l_ibp, l_cr, A_it, b_it = p.output(Cs, True)
                n_back += p.n_backward
                with torch.no_grad():
                    lb_it = torch.fmax(l_cr, l_ibp)
                    better = lb_it > best_lb
                    best_lb = torch.where(better, lb_it, best_lb)
                    if return_A:
                        A_full = A_it.expand(B, -1, -1) if A_it.shape[0] == 1 else A_it
                        best_A = torch.where(better.unsqueeze(-1), A_full, best_A)
                        best_bias = torch.where(better, b_it, best_bias)
                    if optimize_intermediate:
                        best_slots = [
                            None
                            if b is None
                            else (
                                torch.fmax(b[0].detach(), ob[0])
                                if ob is not None
                                else b[0].detach(),
                                torch.fmin(b[1].detach(), ob[1])
                                if ob is not None
                                else b[1].detach(),
                            )
                            for b, ob in zip(p.slot_lu, best_slots, strict=True)
                        ]
                    if tgt is not None:
                        active = best_lb <= tg
                        if not bool(active[:, :S].any()):
                            break
                    total = float(best_lb.sum())
                    if total > best_total + 1e-6 * (1.0 + abs(best_total)):
                        best_total, stale = total, 0
                    else:
                        stale += 1
                if stale >= patience or it == iters:
                    break
                loss = -(torch.where(active, l_cr, torch.zeros_like(l_cr))).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if theta.grad is not None and plan_ng.has_inf:
                    theta.grad.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
                opt.step()
                with torch.no_grad():
                    theta.clamp_(0.0, 1.0)
        state = AlphaState(theta.detach(), sig)
        stats = {"iterations": it, "backward_passes": n_back}
        if grad:
            # a final differentiable pass (live parameters) at the last parameters
            alpha.theta = theta.detach()
            alpha.refresh()
            p = Propagation(
                plan, xl, xu, crown=True, alpha=alpha, ref=ref, best=best_slots, frozen=frozen
            ).run()
            l_ibp, l_cr, A_it, b_it = p.output(Cs, True)
            lb_final = torch.fmax(torch.fmax(l_cr, l_ibp), best_lb)
            return (
                lb_final,
                (best_A if return_A else A_it),
                (best_bias if return_A else b_it),
                p,
                state,
                stats,
            )
        final_prop = prop
        final_prop.slot_lu = best_slots
        return best_lb, best_A, best_bias, final_prop, state, stats


def _cat_results(parts: list) -> BoundResult:
    def cat(name):
        vals = [getattr(p, name) for p in parts]
        return None if any(v is None for v in vals) else torch.cat(vals)

    r = BoundResult(
        lb=cat("lb"),
        ub=cat("ub"),
        lA=cat("lA"),
        lbias=cat("lbias"),
        uA=cat("uA"),
        ubias=cat("ubias"),
        magnitude=cat("magnitude"),
        method=parts[0].method,
    )
    if parts[0].intermediate is not None:
        r.intermediate = Intermediate.cat([p.intermediate for p in parts])
    if parts[0].alpha_state is not None:
        r.alpha_state = AlphaState.cat([p.alpha_state for p in parts])
    r.stats = {"chunks": len(parts)}
    return r


def compute_bounds(
    model, lower, upper, method: str = "crown", *, C=None, dtype=None, device=None, **kw
):
    """Sound lower and upper bounds of a graph's outputs over input boxes.

    For every box ``b`` and every input ``x`` with ``lower[b] <= x <= upper[b]``:
    ``lb[b] <= model(x) <= ub[b]``, for the real-number semantics of the graph's weights up
    to rounding in the working precision (docs/bounds.md, "Float soundness").

    Parameters
    ----------
    model : str, pathlib.Path, onnx.ModelProto, torch.nn.Module, Graph or BoundedGraph
        An ``.onnx`` file or model, or a module (then pass ``input_shapes``, e.g. ``(2,)``,
        or ``example_inputs``; it is exported to ONNX at opset 17 and bound to its live
        parameters, so ``lb`` and ``ub`` carry gradients). A :class:`BoundedGraph` is reused
        as it is (build one to bound many batches).
    lower, upper : torch.Tensor or array-like
        ``[B, n]`` or ``[n]`` (one box); for a graph with several inputs also a
        tuple/list/dict with one entry per input.
    method : {"ibp", "crown", "alpha-crown"}, default "crown"
        The bound method.
    C : torch.Tensor, optional
        Bound ``C y`` instead of ``y``: ``[S, k]`` shared or ``[B, S, k]`` per box.
    dtype, device : optional
        Working precision and device (default: ``lower``'s if it is a float tensor, else
        float32 on CPU).
    **kw
        Passed to :meth:`BoundedGraph.bound` (``alpha_iterations``, ``need_upper``,
        ``ref_bounds``, ...), and ``input_shapes`` / ``example_inputs`` to the loader.

    Returns
    -------
    lb, ub : torch.Tensor
        ``[B, k]`` each (``[B, S]`` with ``C``); ``k`` counts all graph outputs, flattened
        per sample and concatenated in graph order.

    Raises
    ------
    lyapverify.errors.UserError
        An unknown ``method``; an ONNX operator without a bound rule raises
        ``UnsupportedOperatorError`` naming the operator and node.

    Examples
    --------
    >>> import torch
    >>> from lyapverify import compute_bounds
    >>> net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    >>> lo = torch.tensor([[-1.0, -1.0], [0.0, 0.0]])
    >>> up = torch.tensor([[1.0, 1.0], [0.5, 0.5]])
    >>> lb, ub = compute_bounds(net, lo, up, method="crown", input_shapes=(2,))
    >>> lb.shape, ub.shape
    (torch.Size([2, 1]), torch.Size([2, 1]))
    >>> x = lo[1] + (up[1] - lo[1]) * torch.rand(1000, 2)
    >>> bool(((net(x) >= lb[1]) & (net(x) <= ub[1])).all())
    True
    """
    if METHODS.get(str(method).lower()) is None:
        raise UserError(f"unknown bound method {method!r} (expected ibp, crown or alpha-crown)")
    if isinstance(model, BoundedGraph):
        bg = model
    else:
        if dtype is None:
            dtype = (
                lower.dtype
                if isinstance(lower, torch.Tensor) and lower.is_floating_point()
                else torch.float32
            )
        if device is None:
            device = lower.device if isinstance(lower, torch.Tensor) else "cpu"
        bg = BoundedGraph(
            model,
            dtype=dtype,
            device=device,
            input_shapes=kw.pop("input_shapes", None),
            example_inputs=kw.pop("example_inputs", None),
        )
    res = bg.bound(lower, upper, C=C, method=method, **kw)
    return res.lb, res.ub
