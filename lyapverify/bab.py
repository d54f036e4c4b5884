"""Input-split branch-and-bound for the disjunctive M-step condition (eq:verifier_condition).

What is proven
--------------
The exported graph ``y = g(x)`` of :class:`lyapverify.unroll.UnrolledCondition` (rows
``y_0 = -F``, the ``2 M n`` box margins, ``y_{K-1} = V - rho_g``) is the object of the proof:
:class:`ConditionGraph` exports it with :func:`lyapverify.export.to_onnx`, checks the file
against onnxruntime (:func:`lyapverify.export.check_onnx`) and builds the bound engine's
:class:`~lyapverify.bounds.BoundedGraph` from that ONNX file. On every box of X minus the
open origin box (``problem.region_boxes()``, rounded outward to the working precision) one
side of the disjunction must hold on the whole box::

    level side:     lb(y_{K-1}) + rho_g - rho >= 0                    (V >= rho on the box)
    decrease side:  lb(y_s) >= -tol for every s < K-1                 (-F >= -tol, x_{k+i} in X)

``rho`` enters only as the offset ``rho_g - rho`` of the last row, so one graph serves a whole
rho bisection (:meth:`BaBState.reactivate` re-queues the leaves a new level no longer proves).

Search
------
Boxes are bounded in large batches: IBP first (cheap, intersected with the parent's
intermediate bounds), then CROWN (or alpha-CROWN) on the boxes IBP leaves open, every row of
the disjunction in one call, ``lb = max(IBP, CROWN, parent lb)`` row by row (sound: a child is
a subset of its parent). An open box is split by a bound-sensitivity score computed from
CROWN's ``lA`` (:func:`split_scores`): the clause closest to being proven is chosen, and its
unproven rows spread their normalised gap over the input dimensions in proportion to their
linear slack ``|lA_{s,i}| w_i / 2``. When the frontier is small each box is split along
several dimensions at once (greedy on the score, halving a dimension's score when it is cut),
and the root region is presplit, so that no bound call runs on a handful of boxes.

Quadratic certificates (``quadratic: auto``): when V is a
:class:`~lyapverify.nets.QuadraticLyapunov`, the boxes CROWN leaves open also get the
exact-V bounds of :mod:`lyapverify.bounds.quadratic` on ``-F`` and ``V`` (the closed-loop
states are relaxed, V's quadratic is kept exact; float64, float64's margin rule), which stay
proportional to ``|x - x*|^2`` near the equilibrium where linear relaxations of V do not.

Falsification: PGD before the search (the caller), the centre of every open box (one forward
pass of the same graph, free), and :func:`lyapverify.attack.attack_boxes` on the worst open
boxes every ``attack_interval`` iterations. A candidate counts only after
:func:`lyapverify.attack.recheck_by_simulation` confirms it in float64 by plain simulation.

Mapping a region (``on_counterexample="continue"``)
-------------------------------------------------
By default the first confirmed counterexample ends the search (``falsified``). With
``on_counterexample="continue"`` the search goes on: confirmed counterexamples are recorded
(up to ``max_counterexamples``), the boxes holding them keep being split, and an open box whose
every side is at most ``min_width`` times X's width in that dimension is set aside (as
*falsified* when its centre or a PGD point in it is a confirmed counterexample, else as
undecided). The result then splits X minus the origin box into proven, falsified and undecided
volume: a map of where the condition provably holds, for conditions that are false somewhere.
``min_width`` also bounds the depth in the default mode. The problem may supply its own
float64 re-simulation as ``problem.recheck(x, rho=, tol=)`` (same result type as
:func:`lyapverify.attack.recheck_by_simulation`, which is used otherwise), e.g. for conditions
whose weights depend on the state.

Float soundness
---------------
The engine computes bounds in the working precision without outward rounding. A leaf proven
in float32 counts only when its proving margin exceeds ``fp32_margin * S`` row by row, ``S``
a magnitude scale of the row's computation (:func:`row_scale`: ``1 + |lb| + |ub|``, plus twice
the box's ``|V|`` bound for ``-F``, a difference of V values, and twice the domain's largest
``|bound|`` for the margins ``x_{k+i} - lo``; and never below the engine's ``magnitude``, the
largest |value| of any intermediate interval of the box). Leaves proven with a smaller margin are
re-bounded from scratch in float64 (no float32 parent bounds are reused) and count when the
float64 margin exceeds ``fp64_margin * S``; otherwise their subtree continues in float64.
Float32 and float64 boxes live in separate queues. Calibration (``tools``-free, measured on
the six external cases and the flagship, boxes of width 1e-5..1e-2): float32 CROWN/IBP lower
bounds exceeded the float64-evaluated minimum of 200 sampled points per box by at most
``1e-5 S``, so the default ``fp32_margin = 1e-3`` leaves a factor of about 100. The bounds hold
for the real-number semantics of the exported graph (its float32 weights); the region boxes
are rounded outward (``nextafter``) so that they cover X minus the spec's origin box exactly.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from lyapverify.errors import LyapverifyError

STATE_VERSION = 1


class GraphMismatchError(LyapverifyError):
    """The bound engine's evaluation of the exported graph disagrees with onnxruntime (a bug)."""


# --------------------------------------------------------------------------------------
# configuration and results
# --------------------------------------------------------------------------------------
@dataclass
class BaBConfig:
    """Branch-and-bound settings (the spec's ``verifier:`` section, :class:`VerifierSpec`)."""

    method: str = "crown"  # bound of the boxes IBP leaves open: ibp | crown | alpha-crown
    batch_size: int = 4096  # boxes per bound call
    dtype: str = "float32"  # working precision: float32 (float64 re-checks) | float64
    presplit: int = 256  # the root region is cut into about this many boxes
    min_frontier: int = 1024  # split into 2^d children so that a batch has about this many
    max_split_dims: int = 4  # at most 2^4 children per box and iteration
    split: str = "sensitivity"  # sensitivity (lA-based) | width
    parent_bounds: bool = False  # intersect children's intermediate bounds with the parent's
    attack_interval: int = 8  # PGD on the worst open boxes every N iterations (0 = off)
    attack_boxes: int = 64
    attack_steps: int = 10
    attack_restarts: int = 2
    fp32_margin: float = 1e-3  # relative margin a float32 leaf needs (else float64 re-bound)
    fp64_margin: float = 1e-12  # relative margin a float64 leaf needs
    fp64_batch: int = 256  # run the float64 queue once this many boxes wait in it
    max_frontier: int = 2_000_000  # open boxes kept at most (beyond: stop, unknown)
    # seconds between checkpoints (0: every iteration); at least 20x the last write, so
    # that writing a large tree costs at most ~5% of the search
    checkpoint_interval: float = 30.0
    seed: int = 0
    on_counterexample: str = "stop"  # stop | continue (map proven / falsified / undecided)
    min_width: float = 0.0  # set aside open boxes no wider than this fraction of X (0: never)
    max_counterexamples: int = 100  # continue mode: confirmed counterexamples kept
    # exact-V bounds when V is quadratic (bounds/quadratic.py): auto (with the conditional
    # rows over box ∩ {V <= rho}) | bounds (without them) | off
    quadratic: str = "auto"
    # where those bounds take the closed-loop states' linear bounds from: graph (the condition
    # graph's own CROWN pass; float32 passes under the float32 rule, with a float64 states pass
    # for the boxes that rule leaves near) | float64 (the graph's float64 passes only) | states
    # (a float64 states-graph pass, every box) | auto (float64 for a linear controller, else
    # graph: see quadratic_lines)
    quadratic_lines: str = "auto"
    # selective alpha-CROWN (method crown only): the boxes CROWN leaves open whose decrease
    # side is within alpha_gap (relative, see decrease_gap) of proven are re-bounded by
    # alpha-CROWN with alpha_iterations Adam steps (0: off)
    alpha_gap: float = 0.0
    alpha_iterations: int = 20

    @classmethod
    def from_spec(cls, v: Any, seed: int = 0) -> BaBConfig:
        """From a :class:`lyapverify.spec.verify.VerifierSpec`."""
        kw = {k: getattr(v, k) for k in cls.__dataclass_fields__ if hasattr(v, k)}
        kw["seed"] = int(seed)
        return cls(**kw)


@dataclass
class BaBResult:
    """Outcome of one :meth:`BranchAndBound.run` at level ``rho``.

    ``status``: verified | falsified | unknown; ``counterexample``: the float64-confirmed
    point (``{"x", "reason", "V", "F", "violation", ...}``) when falsified; volumes in the
    units of X (``proven + falsified + undecided = region`` up to rounding; set-aside boxes
    count as falsified or undecided); ``stats``: counters.
    """

    status: str
    rho: float
    counterexample: dict[str, Any] | None
    proven_volume: float
    undecided_volume: float
    region_volume: float
    stats: dict[str, Any]
    reason: str = ""
    falsified_volume: float = 0.0  # set-aside boxes holding a confirmed counterexample
    counterexamples: list[dict[str, Any]] = field(default_factory=list)  # continue mode


# --------------------------------------------------------------------------------------
# the exported graph
# --------------------------------------------------------------------------------------
def _outward(lo: torch.Tensor, up: torch.Tensor, dtype: torch.dtype):
    """Cast float64 boxes to ``dtype`` rounding lower bounds down and upper bounds up."""
    lo64, up64 = lo.double(), up.double()
    l, u = lo64.to(dtype), up64.to(dtype)
    if dtype != torch.float64:
        l = torch.where(l.double() > lo64, torch.nextafter(l, torch.full_like(l, -math.inf)), l)
        u = torch.where(u.double() < up64, torch.nextafter(u, torch.full_like(u, math.inf)), u)
    return l, u


class ConditionGraph:
    """The exported condition graph, checked, ready to bound in float32 and float64.

    ``problem``: a :class:`lyapverify.problem.VerificationProblem`; ``rho_graph``: the level
    baked into the last output (``y_{K-1} = V - rho_graph``); ``path``: where the ONNX file is
    written (optional). Attributes: ``model`` (onnx.ModelProto), ``sha256``, ``check`` (the
    onnxruntime comparison), ``K``, ``n``.
    """

    def __init__(
        self,
        problem: Any,
        rho_graph: float = 0.0,
        *,
        device: Any = "cpu",
        path: str | Path | None = None,
        check_samples: int = 2048,
        seed: int = 0,
        domain: tuple[Any, Any] | None = None,
    ):
        from lyapverify.bounds import BoundedGraph
        from lyapverify.export import check_onnx, run_onnxruntime, to_onnx

        self.problem = problem
        self.rho_graph = float(rho_graph)
        # X exactly as the spec wrote it (float64), for the region's outward rounding
        if domain is None:
            domain = (problem.lower, problem.upper)
        self.lower64 = torch.as_tensor(domain[0], dtype=torch.float64).reshape(-1).cpu()
        self.upper64 = torch.as_tensor(domain[1], dtype=torch.float64).reshape(-1).cpu()
        self.device = torch.device(device)
        p32 = problem.to(device="cpu", dtype=torch.float32)
        cond = p32.condition_module(self.rho_graph).eval()
        self.K = int(cond.n_outputs)
        self.n = int(cond.n)
        self.M = int(cond.M)
        g = torch.Generator().manual_seed(int(seed))
        lo, up = p32.lower, p32.upper
        x = lo + (up - lo) * torch.rand(check_samples, self.n, generator=g)
        corners = torch.stack([lo, up, 0.5 * (lo + up)])
        x = torch.cat([x, corners, p32.x_eq.reshape(1, -1)])
        self.model = to_onnx(cond, x[:8], path, input_names=["x"], output_names=["y"])
        self.path = Path(path) if path is not None else None
        self.sha256 = hashlib.sha256(self.model.SerializeToString()).hexdigest()
        self.check = check_onnx(self.model, cond, x)
        self._graphs: dict[torch.dtype, Any] = {}
        self._BoundedGraph = BoundedGraph
        # the bound engine evaluates the same file as onnxruntime (what we bound is what runs)
        ref = torch.as_tensor(run_onnxruntime(self.model, x), dtype=torch.float64)
        got = self.graph(torch.float32).forward(x.to(self.device)).double().cpu()
        scale = ref.abs().amax(dim=0).clamp(min=1.0)
        err = float(((got - ref).abs() / scale).max())
        self.check["engine_max_scaled_err"] = err
        if not err <= 1e-4:
            raise GraphMismatchError(
                f"bound engine and onnxruntime disagree on the exported condition graph "
                f"(max column-scaled error {err:.3g})"
            )

    def quadratic(self, method: str = "crown"):
        """:class:`lyapverify.bounds.quadratic.QuadraticDecrease` when V is a
        :class:`lyapverify.nets.QuadraticLyapunov` (else None), built once.

        Its states graph ``x -> x_{k+1..k+M}`` is exported and checked against onnxruntime
        like the condition graph; ``Q = eps I + R^T R`` is formed in float64 from V's weights.
        """
        if hasattr(self, "_quadratic"):
            return self._quadratic
        from lyapverify.nets import QuadraticLyapunov
        from lyapverify.problem import VerificationProblem

        self._quadratic = None
        # only eq:verifier_condition itself (not e.g. the RL condition with sigma(x))
        standard = isinstance(self.problem, VerificationProblem)
        V = self.problem.lyapunov if standard else None
        if isinstance(V, QuadraticLyapunov):
            from lyapverify.bounds.quadratic import QuadraticDecrease
            from lyapverify.export import check_onnx, to_onnx
            from lyapverify.unroll import UnrolledStates

            p32 = self.problem.to(device="cpu", dtype=torch.float32)
            states = UnrolledStates(p32.system, p32.controller, p32.M).eval()
            g = torch.Generator().manual_seed(1)
            lo, up = p32.lower, p32.upper
            x = lo + (up - lo) * torch.rand(512, self.n, generator=g)
            model = to_onnx(states, x[:8], None, input_names=["x"], output_names=["y"])
            self.check["states_graph"] = check_onnx(model, states, x)
            bg = self._BoundedGraph(model, dtype=torch.float64, device=self.device)
            R = V.R.detach().double()
            Q = float(V.eps) * torch.eye(R.shape[1], dtype=torch.float64) + R.T @ R
            self._quadratic = QuadraticDecrease(
                bg,
                Q.to(self.device),
                V.x_eq.detach().double().reshape(-1).to(self.device),
                self.problem.sigma,
                self.problem.alpha,
                method="crown" if method == "ibp" else method,
                lower=lo.double().to(self.device),  # the condition graph's float32 X
                upper=up.double().to(self.device),
            )
        return self._quadratic

    def graph(self, dtype: torch.dtype):
        """The :class:`BoundedGraph` in ``dtype`` (built once from the ONNX model)."""
        if dtype not in self._graphs:
            self._graphs[dtype] = self._BoundedGraph(self.model, dtype=dtype, device=self.device)
        return self._graphs[dtype]

    @property
    def level_index(self) -> int:
        return self.K - 1

    def region64(self) -> tuple[torch.Tensor, torch.Tensor]:
        """X minus the open origin box as float64 boxes ``([R, n], [R, n])``, on the CPU."""
        from lyapverify.problem import domain_minus_hole

        p = self.problem
        return domain_minus_hole(
            self.lower64, self.upper64, float(p.origin_box), p.x_eq.double().cpu()
        )


# --------------------------------------------------------------------------------------
# boxes
# --------------------------------------------------------------------------------------
@dataclass
class Boxes:
    """Boxes of one precision with what is known about them.

    ``lo, up: [B, n]``; ``lb: [B, K]`` the best lower bound of each row known on the box
    (graph units: the last row is ``V - rho_g``); ``scale: [B, K]`` the magnitude scale of the
    computation that produced each ``lb`` entry (float soundness rule); ``inter``: the
    engine's :class:`~lyapverify.bounds.Intermediate` of a superset box (the parent's), or None.
    """

    lo: torch.Tensor
    up: torch.Tensor
    lb: torch.Tensor
    scale: torch.Tensor
    inter: Any = None

    def __len__(self) -> int:
        return int(self.lo.shape[0])

    def select(self, idx: torch.Tensor) -> Boxes:
        inter = self.inter.select(idx) if self.inter is not None else None
        return Boxes(self.lo[idx], self.up[idx], self.lb[idx], self.scale[idx], inter)

    def volume(self) -> float:
        if len(self) == 0:
            return 0.0
        return float(torch.prod(self.up.double() - self.lo.double(), dim=1).sum())

    def strip(self) -> Boxes:
        return Boxes(self.lo, self.up, self.lb, self.scale, None)

    def to(self, device: Any) -> Boxes:
        inter = self.inter.to(device) if self.inter is not None else None
        return Boxes(
            self.lo.to(device), self.up.to(device), self.lb.to(device), self.scale.to(device), inter
        )

    @staticmethod
    def empty(n: int, K: int, dtype: torch.dtype, device: Any) -> Boxes:
        z = torch.zeros(0, n, dtype=dtype, device=device)
        return Boxes(
            z,
            z.clone(),
            torch.zeros(0, K, dtype=dtype, device=device),
            torch.zeros(0, K, dtype=torch.float64, device=device),
        )

    @staticmethod
    def cat(parts: list[Boxes]) -> Boxes:
        parts = [p for p in parts if len(p) > 0] or parts[:1]
        if len(parts) == 1:
            return parts[0]
        inter = None
        if all(p.inter is not None for p in parts):
            from lyapverify.bounds import Intermediate

            inter = Intermediate.cat([p.inter for p in parts])
        return Boxes(
            torch.cat([p.lo for p in parts]),
            torch.cat([p.up for p in parts]),
            torch.cat([p.lb for p in parts]),
            torch.cat([p.scale for p in parts]),
            inter,
        )

    def state(self) -> dict[str, torch.Tensor]:
        return {
            "lo": self.lo.detach().cpu(),
            "up": self.up.detach().cpu(),
            "lb": self.lb.detach().cpu(),
            "scale": self.scale.detach().cpu(),
        }

    @staticmethod
    def from_state(d: dict[str, torch.Tensor], dtype: torch.dtype, device: Any) -> Boxes:
        return Boxes(
            d["lo"].to(device, dtype),
            d["up"].to(device, dtype),
            d["lb"].to(device, dtype),
            d["scale"].to(device, torch.float64),
        )


class Queue:
    """A LIFO of :class:`Boxes` chunks (children are pushed as one chunk)."""

    def __init__(self, chunks: list[Boxes] | None = None):
        self.chunks = [c for c in (chunks or []) if len(c) > 0]

    def __len__(self) -> int:
        return sum(len(c) for c in self.chunks)

    def push(self, boxes: Boxes) -> None:
        if len(boxes) > 0:
            self.chunks.append(boxes)

    def pop(self, k: int) -> Boxes | None:
        """Up to ``k`` boxes from the top (mixed parent-bound availability is stripped)."""
        taken: list[Boxes] = []
        need = int(k)
        while need > 0 and self.chunks:
            c = self.chunks[-1]
            if len(c) <= need:
                taken.append(self.chunks.pop())
                need -= len(c)
            else:
                cut = len(c) - need
                idx_keep = torch.arange(cut, device=c.lo.device)
                idx_take = torch.arange(cut, len(c), device=c.lo.device)
                taken.append(c.select(idx_take))
                self.chunks[-1] = c.select(idx_keep)
                need = 0
        if not taken:
            return None
        if len({t.inter is None for t in taken}) > 1:
            taken = [t.strip() for t in taken]
        return Boxes.cat(taken)

    def volume(self) -> float:
        return sum(c.volume() for c in self.chunks)

    def all(self) -> Boxes | None:
        if not self.chunks:
            return None
        return Boxes.cat([c.strip() for c in self.chunks])


# --------------------------------------------------------------------------------------
# decisions (eq:verifier_condition on boxes) and the float rule
# --------------------------------------------------------------------------------------
def row_scale(
    lb: torch.Tensor, ub: torch.Tensor, rho_graph: float, domain_scale: float = 0.0
) -> torch.Tensor:
    """Magnitude scale ``S: [B, K]`` (float64) of each row's bound computation.

    ``1 + |lb| + |ub|`` per row; the decrease row adds ``2 max|V|`` on the box (``-F`` is a
    difference of V values, so its rounding error scales with V, not with ``-F``); the margin
    rows add ``2 domain_scale`` (``x_{k+i} - lo`` is a difference of state-sized numbers).
    """

    def clean(t):
        return torch.nan_to_num(t.double(), nan=0.0, posinf=0.0, neginf=0.0)

    S = 1.0 + clean(lb).abs() + clean(ub).abs()
    vmax = torch.maximum((clean(lb[:, -1]) + rho_graph).abs(), (clean(ub[:, -1]) + rho_graph).abs())
    S[:, 0] = S[:, 0] + 2.0 * vmax
    S[:, 1:-1] = S[:, 1:-1] + 2.0 * float(domain_scale)
    S[:, -1] = S[:, -1] + abs(rho_graph)
    return S


def margins(
    lb: torch.Tensor, scale: torch.Tensor, offset: float, tol: float, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per box ``(dec, lvl, dec_raw, lvl_raw)`` (float64, ``[B]``).

    ``dec_raw = min_s (lb_s + tol)`` over the decrease rows and ``lvl_raw = lb_{K-1} + offset``
    (``offset = rho_g - rho``): >= 0 means that side holds on the box by the bounds as
    computed. ``dec``/``lvl`` subtract the float margin ``tau * S`` row by row: >= 0 means
    proven under the float rule.
    """
    lb64 = torch.nan_to_num(lb.double(), nan=-math.inf)
    dec_rows = lb64[:, :-1] + tol
    dec_raw = dec_rows.min(dim=1).values
    dec = (dec_rows - tau * scale[:, :-1]).min(dim=1).values
    lvl_raw = lb64[:, -1] + offset
    lvl = lvl_raw - tau * scale[:, -1]
    return dec, lvl, dec_raw, lvl_raw


def decrease_gap(lb: torch.Tensor, scale: torch.Tensor, tol: float) -> torch.Tensor:
    """``[B]``: ``min_s (lb_s + tol) / scale_s`` over the decrease rows (``-F`` and the
    margins; ``lb, scale: [B, K]``): how far, relative to each row's magnitude, the box's
    decrease side is from holding (>= 0: it holds by the bounds as computed)."""
    lb64 = torch.nan_to_num(lb[:, :-1].double(), nan=-math.inf)
    return ((lb64 + tol) / scale[:, :-1].double()).min(dim=1).values


def split_scores(
    lA: torch.Tensor | None,
    lb: torch.Tensor,
    ub: torch.Tensor,
    y_centre: torch.Tensor,
    lo: torch.Tensor,
    up: torch.Tensor,
    widths: torch.Tensor,
    offset: float,
    tol: float,
    rule: str = "sensitivity",
    floor: float = 0.05,
) -> torch.Tensor:
    """Split score per box and input dimension, ``[B, n]`` (higher: split first).

    ``lA: [B, K, n]`` CROWN's lower linear bound of every row; ``lb, ub: [B, K]``;
    ``y_centre: [B, K]`` the graph at the box centre.

    Target clause: the level side is out when ``V(centre) < rho`` or ``ub(V) < rho``, the
    decrease side when some row is below ``-tol`` at the centre or everywhere; otherwise the
    side whose worst row has the smaller normalised gap ``share = gap / (ub - lb)``.

    Score of dim i over the target's rows s (``r_s = ub_s - lb_s``, ``w`` the box widths,
    ``wn = w / width(X)``)::

        sum_s share_s * ( |lA_{s,i}| w_i / (2 r_s)  +  floor * wn_i / sum_j wn_j )

    The first term is the slack of the linear bound that bisecting dim i removes (in units of
    the row's range, so rows of different units compare); the second stands for the
    relaxation error, which shrinks with the width of any dimension even where ``lA`` is 0.
    ``rule="width"`` (or no ``lA``): relative width only.
    """
    w = (up - lo).double()
    wn = w / widths.double().clamp(min=1e-30)
    wshare = wn / wn.sum(dim=1, keepdim=True).clamp(min=1e-30)
    if rule == "width" or lA is None:
        return wshare
    lb64, ub64 = lb.double(), ub.double()
    yc = y_centre.double()
    rng = torch.nan_to_num(ub64 - lb64, nan=math.inf, posinf=math.inf).clamp(min=1e-12)
    gap_dec = (-(lb64[:, :-1] + tol)).clamp(min=0.0)  # [B, K-1]
    share_dec = torch.nan_to_num(gap_dec / rng[:, :-1], nan=1.0).clamp(max=1.0)
    gap_lvl = (-(lb64[:, -1] + offset)).clamp(min=0.0)
    share_lvl = torch.nan_to_num(gap_lvl / rng[:, -1], nan=1.0).clamp(max=1.0)
    lvl_ok = (yc[:, -1] + offset >= 0) & (ub64[:, -1] + offset >= 0)
    dec_ok = ((yc[:, :-1] + tol) >= 0).all(dim=1) & ((ub64[:, :-1] + tol) >= 0).all(dim=1)
    q_dec = share_dec.amax(dim=1)
    use_lvl = lvl_ok & (~dec_ok | (share_lvl < q_dec))
    lin = torch.nan_to_num(lA.double().abs(), nan=0.0, posinf=0.0) * w.unsqueeze(1)  # [B,K,n]
    lin = lin / (2.0 * rng.unsqueeze(2))
    per_row = lin + floor * wshare.unsqueeze(1)  # [B, K, n]
    s_dec = (share_dec.unsqueeze(2) * per_row[:, :-1]).sum(dim=1)
    s_lvl = share_lvl.unsqueeze(1) * per_row[:, -1]
    s = torch.where(use_lvl.unsqueeze(1), s_lvl, s_dec)
    smax = s.amax(dim=1, keepdim=True)
    return torch.where(smax > 0, s, wshare)


def split_boxes(
    lo: torch.Tensor, up: torch.Tensor, score: torch.Tensor, d: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``d`` rounds of bisection: ``[B, n] -> [B * 2^d, n]`` (children of box b are rows
    ``b 2^d .. (b+1) 2^d - 1``). Each round cuts every box at the midpoint of its best-scored
    dimension and halves that dimension's score in both children."""
    s = score.clone()
    n = lo.shape[1]
    for _ in range(int(d)):
        dim = s.argmax(dim=1, keepdim=True)
        mid = 0.5 * (lo.gather(1, dim) + up.gather(1, dim))
        up_a = up.scatter(1, dim, mid)
        lo_b = lo.scatter(1, dim, mid)
        lo = torch.stack([lo, lo_b], dim=1).reshape(-1, n)
        up = torch.stack([up_a, up], dim=1).reshape(-1, n)
        s = s.scatter(1, dim, 0.5 * s.gather(1, dim)).repeat_interleave(2, dim=0)
    return lo, up


def presplit_region(
    lo: torch.Tensor, up: torch.Tensor, target: int, widths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cut the region boxes into about ``target`` boxes of similar volume (widest relative
    dimension first)."""
    total = float(torch.prod(up.double() - lo.double(), dim=1).sum())
    if target <= lo.shape[0] or total <= 0:
        return lo, up
    cap = total / float(target)
    for _ in range(64):
        vol = torch.prod(up.double() - lo.double(), dim=1)
        big = vol > cap
        if not bool(big.any()) or lo.shape[0] >= 4 * target:
            break
        wl, wu = lo[big], up[big]
        score = (wu - wl).double() / widths.double()
        cl, cu = split_boxes(wl, wu, score, 1)
        lo = torch.cat([lo[~big], cl])
        up = torch.cat([up[~big], cu])
    return lo, up


# --------------------------------------------------------------------------------------
# the state of a search
# --------------------------------------------------------------------------------------
class BaBState:
    """Open boxes (float32 and float64 queues) and proven leaves, reusable across rho.

    A leaf keeps its row bounds, so when the level moves (:meth:`reactivate`) the leaves the
    new level no longer proves go back to the queue with what is known about them.
    """

    def __init__(self, n: int, K: int, work_dtype: torch.dtype, device: Any):
        self.n, self.K = n, K
        self.work_dtype = work_dtype
        self.device = torch.device(device)
        self.queues: dict[torch.dtype, Queue] = {work_dtype: Queue()}
        if work_dtype != torch.float64:
            self.queues[torch.float64] = Queue()
        self.leaves: dict[torch.dtype, list[Boxes]] = {d: [] for d in self.queues}
        # boxes at the minimum width, not proven: (boxes [float64], falsified [bool])
        self.set_aside: list[tuple[Boxes, torch.Tensor]] = []
        self.counterexamples: list[dict[str, Any]] = []
        self.region_volume = 0.0
        # running sum of the leaves' volumes (None: recompute); add_leaves keeps it, every
        # other change to self.leaves sets it to None. Summing 5 M leaves costs about 1.5 s,
        # which the progress bar used to pay on every iteration.
        self._leaf_volume: float | None = 0.0
        self.stats: dict[str, Any] = {
            "domains": 0,
            "crown_domains": 0,
            "fp64_domains": 0,
            "iterations": 0,
            "max_frontier": 0,
            "attacks": 0,
            "centre_candidates": 0,
            "bound_s": 0.0,
            "attack_s": 0.0,
        }
        self.rho: float | None = None

    # -- construction -------------------------------------------------------------------
    @classmethod
    def initial(cls, graph: ConditionGraph, config: BaBConfig) -> BaBState:
        dtype = getattr(torch, config.dtype)
        st = cls(graph.n, graph.K, dtype, graph.device)
        lows, ups = graph.region64()
        st.region_volume = float(torch.prod(ups - lows, dim=1).sum())
        lo, up = _outward(lows, ups, dtype)
        widths = (graph.upper64 - graph.lower64).to(dtype)
        lo, up = presplit_region(lo, up, int(config.presplit), widths)
        B = lo.shape[0]
        lb = torch.full((B, graph.K), -math.inf, dtype=dtype)
        scale = torch.ones(B, graph.K, dtype=torch.float64)
        st.queues[dtype].push(Boxes(lo, up, lb, scale).to(st.device))
        return st

    # -- accounting ---------------------------------------------------------------------
    def open_count(self) -> int:
        return sum(len(q) for q in self.queues.values())

    def undecided_volume(self) -> float:
        aside = sum(b.select(~f).volume() for b, f in self.set_aside if bool((~f).any()))
        return sum(q.volume() for q in self.queues.values()) + aside

    def falsified_volume(self) -> float:
        return sum(b.select(f).volume() for b, f in self.set_aside if bool(f.any()))

    def add_set_aside(self, boxes: Boxes, falsified: torch.Tensor) -> None:
        if len(boxes) > 0:
            d64 = torch.float64
            b = Boxes(boxes.lo.to(d64), boxes.up.to(d64), boxes.lb.to(d64), boxes.scale)
            self.set_aside.append((b, falsified.to(torch.bool)))
            if len(self.set_aside) > 64:
                self.set_aside = [
                    (
                        Boxes.cat([b for b, _ in self.set_aside]),
                        torch.cat([f for _, f in self.set_aside]),
                    )
                ]

    def add_counterexample(self, cex: dict[str, Any], cap: int) -> None:
        self.counterexamples.append(cex)
        self.counterexamples.sort(key=lambda c: -float(c.get("violation", 0.0)))
        del self.counterexamples[int(cap) :]

    def proven_volume(self) -> float:
        if self._leaf_volume is None:
            self._leaf_volume = sum(b.volume() for parts in self.leaves.values() for b in parts)
        return self._leaf_volume

    def leaf_count(self) -> int:
        return sum(len(b) for parts in self.leaves.values() for b in parts)

    def add_leaves(self, dtype: torch.dtype, boxes: Boxes) -> None:
        """Append proven ``boxes``; the chunk list is merged like a binary counter.

        Chunk sizes strictly decrease along the list, so it holds at most about
        log2(leaves) chunks and each leaf is copied about log2(leaves) times in all (merging
        everything every 64 iterations copied a 5 M-leaf tree, 2.8 GB at M = 3, each time).
        """
        if len(boxes) == 0:
            return
        if self._leaf_volume is not None:
            self._leaf_volume += boxes.volume()
        parts = self.leaves[dtype]
        parts.append(boxes.strip())
        while len(parts) >= 2 and len(parts[-2]) <= len(parts[-1]):
            last = parts.pop()
            parts[-1] = Boxes.cat([parts[-1], last])

    # -- level changes ------------------------------------------------------------------
    def reactivate(self, rho: float, rho_graph: float, tol: float, config: BaBConfig) -> int:
        """Move leaves that level ``rho`` does not prove back to the queues; return how many.

        Open boxes already proven by their inherited bounds at ``rho`` become leaves.
        """
        moved = 0
        cond_rho = self.stats.get("conditional_rho")
        if cond_rho is not None and float(rho) > float(cond_rho):
            # conditional lbs (over box ∩ {V <= rho'}) hold only for levels <= rho': drop every
            # decrease row's lb; the level row's lb is a plain bound and stays
            for dtype in list(self.queues):
                for b in self.leaves[dtype]:
                    b.lb[:, :-1] = -math.inf
                for b in self.queues[dtype].chunks:
                    b.lb[:, :-1] = -math.inf
            for b, _ in self.set_aside:
                b.lb[:, :-1] = -math.inf
            del self.stats["conditional_rho"]
        if self.rho is not None and float(rho) != self.rho and self.set_aside:
            # a new level: set-aside boxes are open again (bounds from scratch, float64)
            back = Boxes.cat([b for b, _ in self.set_aside])
            back.lb = torch.full_like(back.lb, -math.inf)
            self.set_aside, self.counterexamples = [], []
            self.queues[torch.float64].push(back.to(self.device))
            moved += len(back)
        for dtype in list(self.queues):
            tau = _tau(dtype, config)
            if self.leaves[dtype]:
                allb = Boxes.cat(self.leaves[dtype])
                dec, lvl, _, _ = margins(allb.lb, allb.scale, rho_graph - rho, tol, tau)
                ok = (dec >= 0) | (lvl >= 0)
                self.leaves[dtype] = [allb.select(ok)] if bool(ok.any()) else []
                self._leaf_volume = None
                back = allb.select(~ok)
                moved += len(back)
                self.queues[dtype].push(back)
            q = self.queues[dtype]
            if len(q) > 0:
                allq = q.all()
                dec, lvl, _, _ = margins(allq.lb, allq.scale, rho_graph - rho, tol, tau)
                ok = (dec >= 0) | (lvl >= 0)
                if bool(ok.any()):
                    self.add_leaves(dtype, allq.select(ok))
                    self.queues[dtype] = Queue([allq.select(~ok)])
        self.rho = float(rho)
        return moved

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        def dname(d):
            return str(d).replace("torch.", "")

        return {
            "version": STATE_VERSION,
            "n": self.n,
            "K": self.K,
            "work_dtype": dname(self.work_dtype),
            "region_volume": self.region_volume,
            "rho": self.rho,
            "stats": dict(self.stats),
            "queues": {dname(d): [c.state() for c in q.chunks] for d, q in self.queues.items()},
            "leaves": {dname(d): [b.state() for b in parts] for d, parts in self.leaves.items()},
            "set_aside": [(b.state(), f.cpu()) for b, f in self.set_aside],
            "counterexamples": list(self.counterexamples),
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any], device: Any) -> BaBState:
        work = getattr(torch, d["work_dtype"])
        st = cls(int(d["n"]), int(d["K"]), work, device)
        st.region_volume = float(d["region_volume"])
        st.rho = d.get("rho")
        st.stats.update(d.get("stats", {}))
        for name, chunks in d["queues"].items():
            dt = getattr(torch, name)
            st.queues[dt] = Queue([Boxes.from_state(c, dt, device) for c in chunks])
        for name, parts in d["leaves"].items():
            dt = getattr(torch, name)
            st.leaves[dt] = [Boxes.from_state(b, dt, device) for b in parts]
        st._leaf_volume = None
        st.set_aside = [
            (Boxes.from_state(b, torch.float64, device), f.to(device))
            for b, f in d.get("set_aside", [])
        ]
        st.counterexamples = list(d.get("counterexamples", []))
        return st


def quadratic_lines(setting: str, controller: Any) -> str:
    """``verifier.quadratic_lines`` resolved: ``auto`` is ``float64`` for a linear controller
    (its states graph's CROWN pass is cheap next to the exact-V arithmetic, which the float32
    boxes' float64 retries would repeat) and ``graph`` otherwise (the states graph's pass of a
    neural controller is most of the exact-V cost)."""
    if setting != "auto":
        return setting
    from lyapverify.nets import LinearController

    return "float64" if isinstance(controller, LinearController) else "graph"


def _tau(dtype: torch.dtype, config: BaBConfig) -> float:
    return float(config.fp64_margin if dtype == torch.float64 else config.fp32_margin)


# --------------------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------------------
@dataclass
class _StepOut:
    leaves: dict[torch.dtype, list[Boxes]] = field(default_factory=dict)
    open: dict[torch.dtype, list[tuple[Boxes, torch.Tensor, torch.Tensor, torch.Tensor]]] = field(
        default_factory=dict
    )  # (boxes, scores, badness, holds a confirmed counterexample)
    fresh: dict[torch.dtype, list[Boxes]] = field(default_factory=dict)  # pushed unsplit
    counterexample: dict[str, Any] | None = None
    found: list[dict[str, Any]] = field(default_factory=list)  # continue mode


class BranchAndBound:
    """Input-split BaB over a :class:`ConditionGraph` (see the module docstring).

    ``problem`` supplies the float64 re-simulation of candidates and the PGD attack module.
    """

    def __init__(self, graph: ConditionGraph, config: BaBConfig | None = None):
        self.graph = graph
        self.problem = graph.problem
        self.config = config or BaBConfig()
        self.work_dtype = getattr(torch, self.config.dtype)
        self.tol = float(self.problem.tolerance)
        self.widths = (graph.upper64 - graph.lower64).to(graph.device)
        self.domain_scale = float(torch.maximum(graph.lower64.abs(), graph.upper64.abs()).max())
        self._attack_cond: dict[float, Any] = {}
        self._attack_problem = None
        self.quad = None
        if self.config.quadratic in ("auto", "bounds") and self.config.method != "ibp":
            self.quad = graph.quadratic(self.config.method)
        # (problems other than eq:verifier_condition's, e.g. the RL condition, have no
        # exact-V bounds and may have no single controller)
        ctrl = getattr(self.problem, "controller", None)
        self.lines = quadratic_lines(self.config.quadratic_lines, ctrl)

    # -- one level ----------------------------------------------------------------------
    def run(
        self,
        rho: float,
        state: BaBState | None = None,
        *,
        deadline: float | None = None,
        progress: bool = True,
        checkpoint: Callable[[BaBState], None] | None = None,
        on_iteration: Callable[[BaBState], None] | None = None,
        desc: str | None = None,
    ) -> tuple[BaBResult, BaBState]:
        """Decide eq:verifier_condition at level ``rho`` (``math.inf``: decrease side only).

        ``state``: continue a previous search (its leaves are re-checked at ``rho``).
        ``deadline``: ``time.perf_counter()`` value after which the status is ``unknown``.
        ``checkpoint(state)`` is called every ``checkpoint_interval`` seconds between
        iterations (and on KeyboardInterrupt, before re-raising); ``on_iteration(state)``
        after every iteration (tests use it to interrupt).
        """
        cfg = self.config
        g = self.graph
        if state is None:
            state = BaBState.initial(g, cfg)
        offset = g.rho_graph - float(rho)
        state.reactivate(float(rho), g.rho_graph, self.tol, cfg)
        t_last_ckpt = time.perf_counter()
        wait_ckpt = float(cfg.checkpoint_interval)
        region = state.region_volume
        bar = tqdm(
            total=100.0,
            disable=not progress,
            desc=desc or f"BaB rho={rho:.6g}",
            unit="%",
            bar_format="{desc}: {percentage:5.1f}% proven |{bar}| [{elapsed}{postfix}]",
            leave=False,
        )
        last_pct = 0.0
        status, cex, reason = "verified", None, ""
        try:
            while state.open_count() > 0:
                if deadline is not None and time.perf_counter() > deadline:
                    status, reason = "unknown", "timeout"
                    break
                if state.open_count() > cfg.max_frontier:
                    status, reason = "unknown", f"more than {cfg.max_frontier} open boxes"
                    break
                dtype = self._next_dtype(state)
                batch = state.queues[dtype].pop(cfg.batch_size)
                try:
                    out = self._step(state, batch, dtype, float(rho), offset)
                except BaseException:
                    state.queues[dtype].push(batch)  # nothing of this iteration is lost
                    raise
                if out.counterexample is not None:
                    state.queues[dtype].push(batch)
                    status, cex = "falsified", out.counterexample
                    reason = out.counterexample.get("reason", "")
                    break
                for c in out.found:
                    state.add_counterexample(c, cfg.max_counterexamples)
                self._commit(state, out, offset)
                state.stats["iterations"] += 1
                state.stats["max_frontier"] = max(state.stats["max_frontier"], state.open_count())
                pct = 100.0 * state.proven_volume() / region if region > 0 else 100.0
                bar.update(max(pct - last_pct, 0.0))
                last_pct = max(pct, last_pct)
                bar.set_postfix_str(
                    f"open {state.open_count()}, domains {state.stats['domains']}", refresh=False
                )
                if on_iteration is not None:
                    on_iteration(state)
                now = time.perf_counter()
                if checkpoint is not None and now - t_last_ckpt >= wait_ckpt:
                    checkpoint(state)
                    t_last_ckpt = time.perf_counter()
                    if cfg.checkpoint_interval > 0:
                        wait_ckpt = max(cfg.checkpoint_interval, 20.0 * (t_last_ckpt - now))
        except KeyboardInterrupt:
            if checkpoint is not None:
                # a large tree takes a while to write: say so, so that Ctrl-C is not pressed again
                print(
                    f"\ninterrupted: writing the checkpoint ({state.open_count()} open boxes, "
                    f"{state.leaf_count()} proven leaves) ...",
                    file=sys.stderr,
                    flush=True,
                )
                checkpoint(state)
            raise
        finally:
            bar.close()
        if status != "falsified" and state.counterexamples:
            status, cex = "falsified", state.counterexamples[0]
            reason = cex.get("reason", "")
        if status == "verified" and (state.open_count() > 0 or state.set_aside):
            status = "unknown"
            reason = reason or "boxes at the minimum width are undecided"
        res = BaBResult(
            status=status,
            rho=float(rho),
            counterexample=cex,
            proven_volume=state.proven_volume(),
            undecided_volume=state.undecided_volume(),
            region_volume=region,
            stats=dict(state.stats),
            reason=reason,
            falsified_volume=state.falsified_volume(),
            counterexamples=list(state.counterexamples) or ([cex] if cex is not None else []),
        )
        return res, state

    def _next_dtype(self, state: BaBState) -> torch.dtype:
        """The work precision while its queue has boxes; float64 boxes (near-margin leaves
        re-bounded from scratch, and their subtrees) once a batch of them has gathered, or
        when nothing else is left (few large calls instead of many small ones)."""
        q64 = state.queues.get(torch.float64)
        qw = state.queues[self.work_dtype]
        if self.work_dtype == torch.float64 or q64 is None:
            return self.work_dtype
        if len(qw) == 0 or len(q64) >= self.config.fp64_batch:
            return torch.float64 if len(q64) > 0 else self.work_dtype
        return self.work_dtype

    # -- bounding ------------------------------------------------------------------------
    def _bound(self, dtype: torch.dtype, boxes: Boxes, method: str, want_A: bool):
        gph = self.graph.graph(dtype)
        ref = boxes.inter if self.config.parent_bounds else None
        t0 = time.perf_counter()
        res = gph.bound(
            boxes.lo,
            boxes.up,
            method=method,
            need_upper=False,
            return_A=want_A and method != "ibp",
            return_intermediate=self.config.parent_bounds and method != "ibp",
            ref_bounds=ref,
            return_magnitude=True,
        )
        self._bound_s += time.perf_counter() - t0
        return res

    def _combine(
        self, boxes: Boxes, lb_new: torch.Tensor, ub: torch.Tensor, magnitude: torch.Tensor | None
    ) -> None:
        """``lb = max(lb, lb_new)`` row by row, with the scale of whichever produced it.

        The scale is at least the engine's ``magnitude`` (the largest |value| of any
        intermediate interval of the box): rounding in the engine's affine arithmetic grows
        with that, which can exceed the output rows' own size (e.g. a large pre-clamp value).
        """
        S_new = row_scale(lb_new, ub, self.graph.rho_graph, self.domain_scale)
        if magnitude is not None:
            S_new = torch.maximum(S_new, magnitude.to(S_new).reshape(-1, 1))
        lb_new = torch.nan_to_num(lb_new, nan=-math.inf)
        take = lb_new >= boxes.lb
        boxes.lb = torch.where(take, lb_new, boxes.lb)
        boxes.scale = torch.where(take, S_new, boxes.scale)

    def _quadratic_pass(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        dtype,
        rho: float,
        offset: float,
        main: Any = None,
    ) -> None:
        """Raise ``lb`` of the decrease row and the level row of ``boxes[idx]`` (in place) by
        the exact-V bounds (:mod:`lyapverify.bounds.quadratic`, float64).

        With ``quadratic: auto`` and a finite ``rho``, the decrease and margin rows may also
        take their conditional bounds over ``box ∩ {V <= rho}`` (step 5 there): what the
        disjunction needs, valid at every level <= rho; ``stats["conditional_rho"]`` records
        the lowest such rho so that :meth:`BaBState.reactivate` can drop them for a higher one.
        They are taken only in boxes whose decrease side they prove outright: in the other
        boxes they would steer :func:`split_scores` by bounds that ignore the part of the box
        above the level (on the quadrotor LQR pair at M = 2 that turned a 2.6 M-domain proof
        into one unknown after 4.9 M domains).

        The closed-loop states' linear bounds (step 1 there) come from the float64 states
        graph (``stats["quadratic_float64"]`` counts those boxes), or, with
        ``quadratic_lines: graph`` and ``main`` (the condition graph's CROWN result on
        ``boxes``: ``lA``, ``lbias``, ``magnitude``), from that pass's margin rows, which saves
        the states graph's CROWN pass (most of this pass's cost on a neural controller). A
        float64 ``main`` is used as it is (``quadratic_lines: float64`` uses only those). A
        float32 one makes bounds that are only float32-exact: they are judged by the float32
        rule; the boxes that rule cannot pass (``-F`` at the centre, inside the level set,
        is below ``tau max(1 + max_box V, magnitude)``, a lower bound of the rule's margin) go to the
        float64 states graph at once, and those it leaves near (held before the margin) are
        bounded again there, at the conditional rows' multipliers found in the first pass.

        With float64 linear bounds the float rule is float64's: the stored scale is
        ``S * fp64_margin / tau(dtype)`` so that :func:`margins` subtracts
        ``fp64_margin * S``. The level row's bound never reads the linear bounds, so it always
        takes float64's rule. A bound replaces the row's when it proves more under the two
        rules (``lb - tau * scale``), not merely when it is larger.
        """
        cond = self.config.quadratic == "auto" and math.isfinite(rho)
        at = rho if cond else None
        k = self.graph.level_index
        state.stats["quadratic_domains"] = state.stats.get("quadratic_domains", 0) + len(idx)
        use = self.lines == "graph" or (self.lines == "float64" and dtype == torch.float64)
        if not (use and main is not None and main.lA is not None):
            self._float64_states(state, boxes, idx, dtype, at, rho)
            return
        if dtype != torch.float64:
            # boxes whose -F cannot pass the float32 rule go to the float64 states graph at
            # once: with the centre c in the level set, every bound of -F (plain or
            # conditional) is <= -F(c), and the scale is >= 1 + max_box V and >= the
            # magnitude of the pass the lines come from
            t0 = time.perf_counter()
            lo, up = boxes.lo[idx], boxes.up[idx]
            with torch.no_grad():
                yc = self.graph.graph(dtype).forward(0.5 * (lo + up)).double()
            inside = yc[:, -1] + (self.graph.rho_graph - rho) <= 0
            floor = 1.0 + self.quad.V_upper(lo, up)
            if main.magnitude is not None:  # (the lines' scale is >= the pass's magnitude)
                floor = torch.maximum(floor, main.magnitude[idx].double())
            floor = _tau(dtype, self.config) * floor
            short = inside & (yc[:, 0] + self.tol < floor)
            self._bound_s += time.perf_counter() - t0
            if bool(short.any()):
                self._float64_states(state, boxes, idx[short], dtype, at, rho)
                idx = idx[~short]  # (main's rows are boxes' rows: idx still indexes both)
                if len(idx) == 0:
                    return
        t0 = time.perf_counter()
        mag = None if main.magnitude is None else main.magnitude[idx]
        lines = self.quad.lines_from_margins(main.lA[idx, 1:k], main.lbias[idx, 1:k], mag)
        q = self.quad.bound(boxes.lo[idx], boxes.up[idx], rho=at, lines=lines)
        self._bound_s += time.perf_counter() - t0
        exact = dtype == torch.float64
        self._take_quadratic(state, boxes, idx, q, dtype, rho, exact)
        if exact:
            return
        # near: the decrease side holds by the raw bounds (the float32 rule may have kept
        # them out of the rows, whose rule-adjusted value they did not raise)
        rows = torch.nan_to_num(boxes.lb[idx, :k].double(), nan=-math.inf)
        rows[:, 0] = torch.maximum(rows[:, 0], torch.nan_to_num(q.neg_F_lb, nan=-math.inf))
        if q.cond_lb is not None:
            rows = torch.maximum(rows, torch.nan_to_num(q.cond_lb, nan=-math.inf))
        holds = (rows + self.tol).min(dim=1).values >= 0
        proven, _, _ = self._decide(boxes.select(idx), dtype, offset)
        again = holds & ~proven
        if bool(again.any()):
            # at the multipliers the float32 pass found (the search would find about the same)
            lam = None if q.cond_lambda is None else q.cond_lambda[again]
            self._float64_states(state, boxes, idx[again], dtype, at, rho, lam)

    def _float64_states(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        dtype,
        at: float | None,
        rho: float,
        lambdas: torch.Tensor | None = None,
    ) -> None:
        """The exact-V bounds of ``boxes[idx]`` on the float64 states graph (float64's rule),
        the conditional rows at level ``at`` (None: none), searched or at ``lambdas``."""
        t0 = time.perf_counter()
        q = self.quad.bound(boxes.lo[idx], boxes.up[idx], rho=at, lambdas=lambdas)
        self._bound_s += time.perf_counter() - t0
        state.stats["quadratic_float64"] = state.stats.get("quadratic_float64", 0) + len(idx)
        self._take_quadratic(state, boxes, idx, q, dtype, rho, True)

    def _take_quadratic(
        self,
        state: BaBState,
        boxes: Boxes,
        idx: torch.Tensor,
        q: Any,
        dtype,
        rho: float,
        exact: bool,
    ) -> None:
        """Write the exact-V bounds ``q`` of ``boxes[idx]`` into their rows where they prove
        more (see :meth:`_quadratic_pass`); ``exact``: ``q`` was built on float64 linear bounds
        (float64's rule), else on float32 ones (the float32 rule)."""
        tau = _tau(dtype, self.config)
        ratio64 = float(self.config.fp64_margin) / max(tau, 1e-300)
        ratio = ratio64 if exact else 1.0
        k = self.graph.level_index

        def improve(rows, new: torch.Tensor, S: torch.Tensor, r: float, closing: bool = False):
            """Take ``new`` (scale ``S``, stored as ``r S`` so that the rule subtracts
            ``tau r S``) where it proves more than the row's bound held, i.e. where
            ``new - tau r S > lb - tau scale`` (a larger lb with a much larger rounding scale
            can prove less). ``closing`` (rows ``[T, k]``): only in boxes whose decrease side
            it then proves outright."""
            new, _ = _outward(new, new, boxes.lb.dtype)  # a float32 lb rounds down
            S = S.to(boxes.scale.dtype) * r
            old, old_S = boxes.lb[idx, rows], boxes.scale[idx, rows]
            eff_new = new.double() - tau * S.double()
            eff_old = old.double() - tau * old_S.double()
            take = eff_new > eff_old
            if closing:
                eff = torch.where(take, eff_new, eff_old)
                take &= ((eff + self.tol) >= 0).all(dim=1, keepdim=True)
            boxes.lb[idx, rows] = torch.where(take, new, old)
            boxes.scale[idx, rows] = torch.where(take, S, old_S)
            return take

        improve(0, q.neg_F_lb, q.scale, ratio)
        rg = self.graph.rho_graph
        improve(k, q.V_lb - rg, q.scale + abs(rg), ratio64)
        if q.cond_lb is not None:
            # the conditional rows close boxes but do not steer the split of the others
            # (their bounds hold only inside the level set; the split score reads lb)
            if bool(improve(slice(0, k), q.cond_lb, q.cond_scale, ratio, closing=True).any()):
                prev = state.stats.get("conditional_rho")
                state.stats["conditional_rho"] = rho if prev is None else min(float(prev), rho)

    def _alpha_pass(
        self, state: BaBState, boxes: Boxes, idx: torch.Tensor, ub: torch.Tensor, dtype
    ) -> None:
        """Raise ``lb`` of ``boxes[idx]`` (in place) by alpha-CROWN (``alpha_gap``): each
        row keeps the larger of its bound and alpha-CROWN's. Rows stop once past what the
        float rule needs (``tau * scale - tol``); the level row is not optimised (these
        boxes are picked for their decrease side). Intermediate bounds stay CROWN's: on the
        quadrotor's open boxes that proves as many boxes at about 0.7x the cost, and on the
        small graphs it cuts the per-call cost several times (docs/verify.md).
        ``ub: [len(boxes), K]`` sets the scale."""
        tau = _tau(dtype, self.config)
        target = (tau * boxes.scale[idx].double() - self.tol).to(boxes.lb.dtype)
        target[:, -1] = -math.inf
        gph = self.graph.graph(dtype)
        t0 = time.perf_counter()
        res = gph.bound(
            boxes.lo[idx],
            boxes.up[idx],
            method="alpha-crown",
            need_upper=False,
            alpha_iterations=int(self.config.alpha_iterations),
            optimize_intermediate=False,
            target=target,
            return_magnitude=True,
        )
        self._bound_s += time.perf_counter() - t0
        sel = boxes.select(idx)
        self._combine(sel, res.lb, ub[idx], res.magnitude)
        boxes.lb[idx], boxes.scale[idx] = sel.lb, sel.scale
        state.stats["alpha_domains"] = state.stats.get("alpha_domains", 0) + len(idx)

    def _decide(self, boxes: Boxes, dtype: torch.dtype, offset: float):
        tau = _tau(dtype, self.config)
        dec, lvl, dec_raw, lvl_raw = margins(boxes.lb, boxes.scale, offset, self.tol, tau)
        proven = (dec >= 0) | (lvl >= 0)
        near = ~proven & ((dec_raw >= 0) | (lvl_raw >= 0))
        return proven, near, torch.maximum(dec_raw, lvl_raw)

    def _step(self, state: BaBState, batch: Boxes, dtype: torch.dtype, rho: float, offset: float):  # noqa: C901 - one search iteration: bound, float rule, split, attack in one loop body
        cfg = self.config
        self._bound_s = 0.0
        out = _StepOut(
            leaves={d: [] for d in state.queues},
            open={d: [] for d in state.queues},
            fresh={d: [] for d in state.queues},
        )
        B = len(batch)
        state.stats["domains"] += B
        if dtype == torch.float64 and self.work_dtype != torch.float64:
            state.stats["fp64_domains"] += B
        # IBP (intersected with the parent's intermediate bounds); float64 boxes sit near a
        # margin, where IBP does not decide, so they go straight to CROWN (whose lb >= IBP's)
        if dtype == torch.float64 and self.work_dtype != torch.float64 and cfg.method != "ibp":
            ub = torch.full_like(batch.lb, math.inf)
            proven = torch.zeros(B, dtype=torch.bool, device=batch.lo.device)
            near = proven.clone()
        else:
            r = self._bound(dtype, batch, "ibp", False)
            ub = r.ub
            self._combine(batch, r.lb, r.ub, r.magnitude)
            proven, near, _ = self._decide(batch, dtype, offset)
        open_boxes, open_ub, lA = batch, ub, None
        if cfg.method != "ibp":
            todo = ~proven
            if bool(todo.any()):
                idx = todo.nonzero().reshape(-1)
                sub = batch.select(idx)
                r2 = self._bound(dtype, sub, cfg.method, True)
                state.stats["crown_domains"] += len(sub)
                sub_ub = torch.minimum(ub[idx], r2.ub)
                self._combine(sub, r2.lb, sub_ub, r2.magnitude)
                sub.inter = r2.intermediate if cfg.parent_bounds else None
                p2, n2, _ = self._decide(sub, dtype, offset)
                if self.quad is not None and bool((~p2).any()):
                    self._quadratic_pass(
                        state, sub, (~p2).nonzero().reshape(-1), dtype, rho, offset, r2
                    )
                    p2, n2, _ = self._decide(sub, dtype, offset)
                if cfg.alpha_gap > 0 and cfg.method == "crown":
                    gap = decrease_gap(sub.lb, sub.scale, self.tol)
                    pick = ~p2 & ~n2 & (gap >= -float(cfg.alpha_gap))
                    if bool(pick.any()):
                        self._alpha_pass(state, sub, pick.nonzero().reshape(-1), sub_ub, dtype)
                        p2, n2, _ = self._decide(sub, dtype, offset)
                done = batch.select(proven.nonzero().reshape(-1))
                if len(done) > 0:
                    out.leaves[dtype].append(done)
                near_b = sub.select(n2.nonzero().reshape(-1))
                keep = ~p2 & ~n2
                if bool(p2.any()):
                    out.leaves[dtype].append(sub.select(p2.nonzero().reshape(-1)))
                kidx = keep.nonzero().reshape(-1)
                open_boxes = sub.select(kidx)
                open_ub = sub_ub[kidx]
                lA = r2.lA[kidx] if r2.lA is not None else None
            else:
                out.leaves[dtype].append(batch)
                near_b = batch.select(torch.zeros(0, dtype=torch.long, device=batch.lo.device))
                open_boxes = near_b
                open_ub = ub[:0]
        else:
            out.leaves[dtype].append(batch.select(proven.nonzero().reshape(-1)))
            near_b = batch.select(near.nonzero().reshape(-1))
            keep = ~proven & ~near
            kidx = keep.nonzero().reshape(-1)
            open_boxes = batch.select(kidx)
            open_ub = ub[kidx]
        state.stats["bound_s"] += self._bound_s
        # near-margin leaves: float32 -> float64 from scratch
        if len(near_b) > 0:
            if dtype == torch.float64:  # cannot happen with a float64 rule of its own; keep open
                open_boxes = Boxes.cat([open_boxes, near_b])
                open_ub = torch.cat([open_ub, torch.full_like(near_b.lb, math.inf)])
                lA = None
            else:  # re-bound from scratch in float64 (batched through the float64 queue)
                d64 = torch.float64
                out.fresh[d64].append(
                    Boxes(
                        near_b.lo.to(d64),
                        near_b.up.to(d64),
                        torch.full(near_b.lb.shape, -math.inf, dtype=d64, device=near_b.lo.device),
                        torch.ones_like(near_b.scale),
                    )
                )
        if len(open_boxes) == 0:
            return out
        # falsification at the centres (free: one forward pass)
        centre = 0.5 * (open_boxes.lo + open_boxes.up)
        with torch.no_grad():
            yc = self.graph.graph(dtype).forward(centre)
        flagged = torch.zeros(len(open_boxes), dtype=torch.bool, device=open_boxes.lo.device)
        if cfg.on_counterexample == "continue":
            found, flagged = self._check_points_all(state, centre, yc, rho, offset)
            out.found.extend(found)
        else:
            cex = self._check_points(state, centre, yc, rho, offset)
            if cex is not None:
                out.counterexample = cex
                return out
        score = split_scores(
            lA,
            open_boxes.lb,
            open_ub,
            yc,
            open_boxes.lo,
            open_boxes.up,
            self.widths.to(open_boxes.lo.dtype),
            offset,
            self.tol,
            "width" if cfg.split == "width" else "sensitivity",
        )
        _, _, dec_raw, lvl_raw = margins(open_boxes.lb, open_boxes.scale, offset, self.tol, 0.0)
        badness = -torch.maximum(dec_raw, lvl_raw)
        # PGD on the worst open boxes
        it = state.stats["iterations"]
        if cfg.attack_interval > 0 and it % cfg.attack_interval == 0:
            if cfg.on_counterexample == "continue":
                found, hit = self._attack_all(state, open_boxes, badness, rho)
                out.found.extend(found)
                flagged = flagged | hit
            else:
                cex = self._attack(state, open_boxes, badness, rho)
                if cex is not None:
                    out.counterexample = cex
        out.open[dtype].append((open_boxes, score, badness, flagged))
        return out

    def _commit(self, state: BaBState, out: _StepOut, offset: float) -> None:
        for dt, parts in out.leaves.items():
            for b in parts:
                state.add_leaves(dt, b)
        for dt, parts in out.fresh.items():
            for b in parts:
                state.queues[dt].push(b)
        if self.config.min_width > 0:  # set aside boxes at the minimum width
            for dt, parts in out.open.items():
                kept = []
                for b, score, bad, flag in parts:
                    rel = (b.up - b.lo).double() / self.widths.double()
                    small = rel.amax(dim=1) <= self.config.min_width
                    if bool(small.any()):
                        idx = small.nonzero().reshape(-1)
                        state.add_set_aside(b.select(idx).strip(), flag[idx])
                        keep = (~small).nonzero().reshape(-1)
                        b, score, bad, flag = b.select(keep), score[keep], bad[keep], flag[keep]
                    kept.append((b, score, bad, flag))
                out.open[dt] = kept
        total_open = state.open_count() + sum(
            len(b) for parts in out.open.values() for b, _, _, _ in parts
        )
        cfg = self.config
        d = 1
        if total_open > 0:
            d = (
                int(math.floor(math.log2(max(cfg.min_frontier, 2) / total_open)))
                if (total_open < cfg.min_frontier)
                else 1
            )
            d = max(1, min(d, cfg.max_split_dims))
        for dt, parts in out.open.items():
            for b, score, _, _ in parts:
                if len(b) == 0:
                    continue
                clo, cup = split_boxes(b.lo, b.up, score, d)
                r = 2**d
                inter = b.inter.repeat_interleave(r) if b.inter is not None else None
                child = Boxes(
                    clo,
                    cup,
                    b.lb.repeat_interleave(r, dim=0),
                    b.scale.repeat_interleave(r, dim=0),
                    inter,
                )
                state.queues[dt].push(child)

    # -- falsification -------------------------------------------------------------------
    def _check_points(
        self, state: BaBState, x: torch.Tensor, y: torch.Tensor, rho: float, offset: float
    ) -> dict[str, Any] | None:
        """Candidates among points ``x`` whose graph outputs ``y`` violate the condition;
        the worst float64-confirmed one, or None."""
        from lyapverify.unroll import violation

        yy = y.double().clone()
        yy[:, -1] = yy[:, -1] + offset
        v = violation(yy, self.tol)
        cand = (v > 0).nonzero().reshape(-1)
        if cand.numel() == 0:
            return None
        state.stats["centre_candidates"] += int(cand.numel())
        order = torch.argsort(v[cand], descending=True)[:256]
        return self._confirm(x[cand[order]], rho, "box centre")

    def _recheck(self, x: torch.Tensor, rho: float):
        """Float64 re-simulation: the problem's own ``recheck`` if it has one."""
        own = getattr(self.problem, "recheck", None)
        if own is not None:
            return own(x.detach(), rho=rho, tol=self.tol)
        from lyapverify.attack import recheck_by_simulation

        return recheck_by_simulation(self.problem, x.detach(), rho=rho, tol=self.tol)

    def _check_points_all(
        self, state: BaBState, x: torch.Tensor, y: torch.Tensor, rho: float, offset: float
    ) -> tuple[list[dict[str, Any]], torch.Tensor]:
        """Continue mode: every candidate among ``x [B, n]`` re-checked in float64. Returns
        the confirmed ones (worst first, at most ``max_counterexamples``) and a ``[B]`` mask."""
        from lyapverify.unroll import violation

        yy = y.double().clone()
        yy[:, -1] = yy[:, -1] + offset
        cand = (violation(yy, self.tol) > 0).nonzero().reshape(-1)
        mask = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        if cand.numel() == 0:
            return [], mask
        state.stats["centre_candidates"] += int(cand.numel())
        return self._confirm_all(x, cand, rho, "box centre", mask)

    def _confirm_all(self, x, cand, rho, how, mask):
        rc = self._recheck(x[cand], rho)
        ok = rc.confirmed.to(mask.device)
        mask[cand[ok]] = True
        found = []
        idx = torch.nonzero(rc.confirmed).reshape(-1)
        order = idx[torch.argsort(rc.violation[idx], descending=True)]
        for i in order[: int(self.config.max_counterexamples)].tolist():
            found.append(
                {
                    "x": rc.x[i].tolist(),
                    "reason": rc.reasons[i],
                    "V": float(rc.V[i]),
                    "F": float(rc.F[i]),
                    "violation": float(rc.violation[i]),
                    "found_by": how,
                    "rho": float(rho),
                }
            )
        return found, mask

    def _pgd_in_boxes(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        """PGD in the ``attack_boxes`` worst open boxes. Returns ``(idx [k], x [k, n], v [k])``
        (box indices, the best point found in each, its violation; > 0: a candidate), or
        ``None`` when there is no box."""
        from lyapverify.attack import attack_boxes

        cfg = self.config
        k = min(int(cfg.attack_boxes), len(boxes))
        if k == 0:
            return None
        idx = torch.argsort(badness, descending=True)[:k]
        cond = self._condition(rho)
        dt = cond.lower.dtype
        x, v = attack_boxes(
            cond,
            boxes.lo[idx].to(dt),
            boxes.up[idx].to(dt),
            steps=cfg.attack_steps,
            restarts=cfg.attack_restarts,
            tol=self.tol,
            seed=cfg.seed + state.stats["iterations"],
        )
        state.stats["attacks"] += 1
        return idx, x, v

    def _attack_all(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        """Continue mode: PGD in the worst boxes; all confirmed points and a ``[B]`` mask."""
        t0 = time.perf_counter()
        mask = torch.zeros(len(boxes), dtype=torch.bool, device=boxes.lo.device)
        run = self._pgd_in_boxes(state, boxes, badness, rho)
        if run is None:
            return [], mask
        idx, x, v = run
        found: list[dict[str, Any]] = []
        hit = (v > 0).nonzero().reshape(-1)
        if hit.numel() > 0:
            sub = torch.zeros(len(idx), dtype=torch.bool, device=mask.device)
            found, sub = self._confirm_all(x, hit, rho, "PGD in a box", sub)
            mask[idx[sub]] = True
        state.stats["attack_s"] += time.perf_counter() - t0
        return found, mask

    def _confirm(self, x: torch.Tensor, rho: float, how: str) -> dict[str, Any] | None:
        rc = self._recheck(x, rho)
        first = rc.first()
        if first is not None:
            first["found_by"] = how
            first["rho"] = float(rho)
        return first

    def _attack(self, state: BaBState, boxes: Boxes, badness: torch.Tensor, rho: float):
        t0 = time.perf_counter()
        run = self._pgd_in_boxes(state, boxes, badness, rho)
        if run is None:
            return None
        _, x, v = run
        cex = None
        if bool((v > 0).any()):
            cex = self._confirm(x[v > 0], rho, "PGD in a box")
        state.stats["attack_s"] += time.perf_counter() - t0
        return cex

    def _condition(self, rho: float):
        key = float(rho)
        if key not in self._attack_cond:
            if self._attack_problem is None:
                self._attack_problem = self.problem.to(device=self.graph.device)
            self._attack_cond = {key: self._attack_problem.condition_module(key).eval()}
        return self._attack_cond[key]


def region_sample_check(
    problem: Any, rho: float, n: int = 100_000, seed: int = 0
) -> dict[str, Any]:
    """Sampled sanity check of a verdict: violations of eq:verifier_condition at ``n``
    uniform float64 points of X minus the origin box (plain simulation)."""
    from lyapverify.attack import recheck_by_simulation, sample_region

    p64 = problem.to(device="cpu", dtype=torch.float64)
    g = torch.Generator().manual_seed(int(seed))
    x = sample_region(int(n), p64.lower, p64.upper, p64.origin_box, p64.x_eq, g)
    own = getattr(problem, "recheck", None)
    rc = own(x, rho=rho) if own is not None else recheck_by_simulation(problem, x, rho=rho)
    k = int(rc.confirmed.sum())
    return {
        "samples": int(n),
        "violations": k,
        "max_violation": float(rc.violation.max()) if n > 0 else None,
        "first": rc.first() if k > 0 else None,
    }


def as_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()
