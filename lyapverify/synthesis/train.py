"""Joint training of a controller and a generalized Lyapunov certificate (§6).

:class:`Synthesizer` holds the networks, the optimiser, the dataset D, the partition of X
minus the origin box, the random generator and the step counter, so that a checkpoint
(:meth:`Synthesizer.state_dict`) resumes the run exactly. One :meth:`Synthesizer.step`:

- eq:stability_loss (mean over a batch of D), H over all M steps;
- the region loss (§6) on boundary samples of X and PGD minimisers of V on ∂X;
- the L1 penalty on every weight;
- with ``method: certified``, the box loss on CROWN bounds of the unrolled M-step
  condition over a batch of boxes (:func:`lyapverify.synthesis.losses.box_loss`) and the
  explicit target fraction of X inside {V <= rho} (:func:`~lyapverify.synthesis.losses.size_loss`);
  the boxes of the batch that are not proven are split afterwards;
- every ``pgd.every`` steps, ``find_counterexamples`` adds its points to D.

The objective is §6's ``sum_D L_stab + c1 L_region + c2 ||theta, phi||_1`` divided by |D|
(a mean over mini-batches; ``c1``, ``c2`` are relative to that mean), plus the certified
terms.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from lyapverify import nets
from lyapverify.attack import find_counterexamples
from lyapverify.certificate import closed_loop_step
from lyapverify.synthesis import losses
from lyapverify.synthesis.boxes import Partition, initial_partition
from lyapverify.synthesis.certify import choose_split_dims
from lyapverify.synthesis.data import (
    Dataset,
    boundary_samples,
    minimise_on_boundary,
    uniform_dataset,
)
from lyapverify.unroll import UnrolledCondition


@torch.no_grad()
def bounded_graph(module: nn.Module, n: int, dtype: torch.dtype, device: Any):
    """:class:`lyapverify.bounds.BoundedGraph` of ``module`` (input ``[B, n]``) bound to its
    live weights, with every trainable parameter checked to be bound.

    The ONNX exporter merges initializers with equal values (e.g. two zero biases after an
    LQR initialisation), which would tie one parameter's bounds to another's value. So the
    graph is exported while the parameters hold distinct random values, then restored
    (buffers are left alone: some alias constants of the graph); a parameter, or the level
    buffer ``rho``, that still ends up unbound raises.
    """
    from lyapverify.bounds import BoundedGraph

    params = [p for p in module.parameters() if p.is_floating_point()]
    saved = [p.detach().clone() for p in params]
    g = torch.Generator(device="cpu").manual_seed(0)
    try:
        for p in params:
            p.copy_(torch.rand(p.shape, generator=g, dtype=torch.float64).to(p) + 0.5)
        bg = BoundedGraph(
            module, dtype=dtype, device=device, example_inputs=torch.zeros(2, n, dtype=dtype)
        )
    finally:
        for p, v in zip(params, saved, strict=True):
            p.copy_(v)
    bound = set(bg.graph.param_keys.values())
    need = [k for k, v in module.named_parameters() if v.requires_grad]
    need += ["rho"] if "rho" in dict(module.named_buffers()) else []
    missing = [k for k in need if k not in bound]
    if missing:
        raise RuntimeError(f"bound graph does not follow {missing}")
    return bg


class Synthesizer:
    """Training state and steps. ``spec``: a validated :class:`SynthesizeSpec`.

    ``system``, ``controller``, ``lyapunov`` are modules on ``device`` in ``dtype``;
    ``lower``, ``upper``: ``[n]`` the domain X.
    """

    def __init__(
        self,
        spec: Any,
        system: nn.Module,
        controller: nn.Module,
        lyapunov: nn.Module,
        lower: torch.Tensor,
        upper: torch.Tensor,
        *,
        seed: int = 0,
        progress: bool = False,
    ):
        self.spec = spec
        self.system, self.controller, self.lyapunov = system, controller, lyapunov
        self.lower, self.upper = lower, upper
        self.device, self.dtype = lower.device, lower.dtype
        self.M, self.sigma = int(spec.condition.M), spec.sigma
        self.alpha_train = spec.alpha_value_train
        self.alpha_verify = float(spec.condition.alpha)
        self.hole = float(spec.condition.origin_box)
        self.tol = float(spec.condition.tolerance)
        self.center = system.x_eq.to(lower)
        self.progress = progress
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed))
        self.seed = int(seed)
        self.step_count = 0
        self.rho = float(spec.rho.value)
        self.target = float(spec.train.size.target)
        self.params = [p for mod in (controller, lyapunov) for p in mod.parameters()]
        self.round_weights()
        self.opt = torch.optim.Adam(self.params, lr=spec.train.lr)
        self.sched = torch.optim.lr_scheduler.StepLR(
            self.opt, step_size=spec.train.lr_decay_every, gamma=spec.train.lr_decay
        )
        self.data: Dataset = uniform_dataset(
            spec.train.dataset.samples,
            lower,
            upper,
            self.hole,
            self.center,
            self.gen,
            spec.train.dataset.capacity,
            spec.train.dataset.near_origin,
        )
        self.candidates = boundary_samples(spec.train.region.samples, lower, upper, self.gen)
        self.partition: Partition = initial_partition(
            lower, upper, self.hole, self.center, spec.certified.init_box_size
        )
        self.cond = self._condition(self.alpha_train, self.rho)
        self._bg = None
        self.consolidating = False
        if spec.train.method == "certified":  # build now: it touches the weights in place
            _ = self.bounded
        self.last: dict[str, float] = {}
        self.history: list[dict[str, float]] = []

    # -- graphs -------------------------------------------------------------------------
    def _condition(self, alpha: float, rho: float) -> UnrolledCondition:
        return UnrolledCondition(
            self.system,
            self.controller,
            self.lyapunov,
            self.M,
            self.sigma,
            alpha,
            self.lower,
            self.upper,
            rho=rho,
            x_eq=self.center,
        ).to(self.device, self.dtype)

    @property
    def bounded(self):
        """The training condition as a :class:`lyapverify.bounds.BoundedGraph` (built once;
        follows the live weights, differentiable w.r.t. them)."""
        if self._bg is None:
            self._bg = bounded_graph(self.cond, self.lower.numel(), self.dtype, self.device)
        return self._bg

    def set_rho(self, rho: float) -> None:
        self.rho = float(rho)
        self.cond.set_rho(self.rho)

    # -- the level ----------------------------------------------------------------------
    def _level(self) -> torch.Tensor | float:
        """rho for this step: fixed, or ``multiplier x min V`` over the boundary candidates."""
        if self.spec.rho.mode == "fixed":
            return self.rho
        V = self.lyapunov(self.candidates).reshape(-1)
        return float(self.spec.rho.boundary_multiplier) * V.min()

    # -- losses -------------------------------------------------------------------------
    def _terms(self, x: torch.Tensor):
        """``(F, H, V)`` of :func:`losses.condition_terms` at ``x: [B, n]`` (training alpha)."""
        return losses.condition_terms(
            self.system,
            self.controller,
            self.lyapunov,
            x,
            self.M,
            self.sigma,
            self.alpha_train,
            self.lower,
            self.upper,
        )

    def point_loss(self, x: torch.Tensor, rho: Any) -> torch.Tensor:
        """Mean eq:stability_loss over ``x: [B, n]`` (training alpha)."""
        F, H, V = self._terms(x)
        return losses.stability_loss(F, H, V, rho, self.spec.train.c0).mean()

    def local_loss(self) -> torch.Tensor:
        """Decrease near x* (``train.local``; see LocalSpec): linearised or sampled."""
        lc = self.spec.train.local
        quad = isinstance(self.lyapunov, nets.QuadraticLyapunov)
        rows = hasattr(self.lyapunov, "local_rows")
        mode = lc.mode
        if mode == "auto":
            mode = "linear" if quad else "vertices" if rows else "samples"
        if mode == "linear" and not quad:
            raise ValueError("train.local.mode linear needs a quadratic lyapunov")
        if mode == "vertices" and not rows:
            raise ValueError("train.local.mode vertices needs a neural lyapunov")
        if mode == "linear":
            return self._local_linear()
        x = self._local_vertices() if mode == "vertices" else self._local_points(int(lc.samples))
        F, _, V = self._terms(x)
        return torch.relu(F / V.clamp_min(1e-30)).mean()

    def _local_vertices(self) -> torch.Tensor:
        """``[3 K, n]``: the K vertices of V's local unit ball (:func:`losses.l1_ball_vertices`
        of ``local_rows``), each at three radii spaced geometrically over ``radius`` x
        origin_box. The linearised condition is worst at a vertex, and a vertex is a
        direction that uniform samples of the hole's edge almost never hit."""
        lc = self.spec.train.local
        D = losses.l1_ball_vertices(self.lyapunov.local_rows())  # [K, n]
        lo, hi = (float(r) * max(self.hole, 1e-3) for r in lc.radius)
        r = torch.logspace(math.log10(lo), math.log10(hi), 3, dtype=D.dtype, device=D.device)
        return self.center.reshape(1, -1) + (r.reshape(-1, 1, 1) * D).reshape(-1, D.shape[1])

    def _local_points(self, k: int) -> torch.Tensor:
        """``[k, n]`` states with ``max_i |x_i - x*_i|`` uniform in ``radius`` x origin_box."""
        lc = self.spec.train.local
        n = self.lower.numel()
        kw = {"generator": self.gen, "device": self.device, "dtype": self.dtype}
        d = 2.0 * torch.rand(k, n, **kw) - 1.0
        d = d / d.abs().amax(dim=1, keepdim=True).clamp_min(1e-12)  # max_i |d_i| = 1
        lo, hi = (float(r) * max(self.hole, 1e-3) for r in lc.radius)
        r = lo + (hi - lo) * torch.rand(k, 1, **kw)
        return self.center.reshape(1, -1) + r * d

    def _local_linear(self) -> torch.Tensor:
        """``mean_k sum relu(eig(C^-1 G_k C^-T))``: eq:verifier_condition linearised at
        ``train.local.points`` states near x* (a piecewise-linear controller can have a kink
        through x*: each state gives the Jacobian A_k of its own linear piece)."""
        lc = self.spec.train.local
        x = self._local_points(int(lc.points)).requires_grad_(True)  # [K, n]
        y = closed_loop_step(self.system, self.controller, x)  # [K, n]
        rows = [
            torch.autograd.grad(y[:, j].sum(), x, create_graph=True)[0] for j in range(y.shape[1])
        ]
        A = torch.stack(rows, dim=1)  # [K, n, n]: A[k, j, :] = d y_j / d x at x_k
        P = self.lyapunov.Q()
        return losses.linearised_excess(A, P, self.sigma[: self.M], self.alpha_train).mean()

    def _sample_boxes(self, k: int) -> torch.Tensor:
        N = len(self.partition)
        k = min(k, N)
        hard = torch.nonzero(self.partition.loss > 0).reshape(-1)
        share = 1.0 if self.consolidating else float(self.spec.certified.hard_share)
        kh = min(int(round(k * share)), hard.numel())
        parts = []
        if kh > 0:
            perm = torch.randperm(hard.numel(), generator=self.gen, device=self.device)[:kh]
            parts.append(hard[perm])
        ku = k - kh
        if ku > 0:
            parts.append(torch.randint(0, N, (ku,), generator=self.gen, device=self.device))
        return torch.unique(torch.cat(parts))

    def box_terms(self, idx: torch.Tensor, rho: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss [B], lb [B, K])`` of boxes ``idx`` under the training condition."""
        P = self.partition
        lo, up = P.lows[idx], P.ups[idx]
        if not isinstance(rho, float):
            self.cond.set_rho(float(rho))
        res = self.bounded.bound(lo, up, method=self.spec.certified.method, need_upper=False)
        lb = res.lb
        with torch.no_grad():
            s = self.lyapunov(0.5 * (lo + up)).reshape(-1)
            r = float(rho)
            scale = s.clamp(min=float(self.spec.certified.scale_min) * r, max=r)
        loss = losses.box_loss(lb, scale, r, self.spec.train.c0, self.cond.margin_slice)
        return loss, lb

    # -- one step -----------------------------------------------------------------------
    def step(self) -> dict[str, float]:
        sp, tr = self.spec, self.spec.train
        k = self.step_count
        if k % tr.pgd.every == 0:
            self.refresh_counterexamples()
        if k % tr.region.every == 0:
            self.refresh_candidates()
        rho = self._level()
        terms: dict[str, torch.Tensor] = {}
        x = self.data.sample(tr.batch, self.gen, tr.dataset.counterexample_share)
        terms["stab"] = tr.point_weight * self.point_loss(x, rho)
        if tr.c1 > 0:
            Vc = self.lyapunov(self.candidates).reshape(-1)
            terms["region"] = tr.c1 * losses.region_loss(Vc, rho) / Vc.numel()
        if tr.local.weight > 0:
            terms["local"] = tr.local.weight * self.local_loss()
        if tr.c2 > 0:
            terms["l1"] = tr.c2 * losses.l1_penalty([self.controller, self.lyapunov])
        idx = None
        if tr.method == "certified":
            xs = self._uniform(tr.size.samples)
            Vs = self.lyapunov(xs).reshape(-1)
            terms["size"] = tr.size.weight * losses.size_loss(Vs, rho, self.target)
            idx = self._sample_boxes(sp.certified.batch_boxes)
            box_l, lb = self.box_terms(idx, rho)
            terms["box"] = sp.certified.weight * box_l.mean()
        loss = sum(terms.values())
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        for p in self.params:
            if p.grad is not None:
                p.grad = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        torch.nn.utils.clip_grad_norm_(self.params, tr.grad_clip)
        self.opt.step()
        self.sched.step()
        self.round_weights()
        out = {k2: float(v.detach()) for k2, v in terms.items()}
        out["loss"] = float(loss.detach())
        out["rho"] = float(rho)
        if idx is not None:
            with torch.no_grad():
                P = self.partition
                P.loss[idx] = box_l.detach()
                proven = losses.proven_by_bounds(lb.detach(), self.cond.margin_slice, self.tol)
                P.proven[idx] = proven
                out["batch_proven"] = float(proven.double().mean())
                out["boxes"] = float(len(P))
            self._maybe_split(idx, proven)
        self.step_count += 1
        self.last = out
        return out

    @torch.no_grad()
    def round_weights(self) -> None:
        """In float64, keep every weight float32-representable: the exported (float32) models
        are then exactly the ones trained and checked."""
        if self.dtype == torch.float64:
            for p in self.params:
                p.copy_(p.float().double())

    def _uniform(self, k: int) -> torch.Tensor:
        u = torch.rand(
            k, self.lower.numel(), generator=self.gen, device=self.device, dtype=self.dtype
        )
        return self.lower + (self.upper - self.lower) * u

    def _maybe_split(self, idx: torch.Tensor, proven: torch.Tensor) -> None:
        sp = self.spec.certified.split
        k = self.step_count
        if k < sp.start or (sp.stop is not None and k > sp.stop) or (k - sp.start) % sp.every:
            return
        room = sp.max_boxes - len(self.partition)
        todo = idx[~proven]
        if room <= 0 or todo.numel() == 0:
            return
        if todo.numel() > room:
            # split the largest-loss boxes first
            order = torch.argsort(self.partition.loss[todo], descending=True)
            todo = todo[order[:room]]
        dims = self.choose_dims(todo, sp.rule, self.cond)
        self.partition.split(todo, dims)

    def choose_dims(self, idx: torch.Tensor, rule: str, cond: UnrolledCondition) -> torch.Tensor:
        """Split dimension per box ``idx`` (:func:`~lyapverify.synthesis.certify.choose_split_dims`)."""
        P = self.partition
        return choose_split_dims(
            self.bounded,
            cond,
            self.lyapunov,
            P.lows[idx],
            P.ups[idx],
            self.upper - self.lower,
            rule,
            self.spec.certified.method,
            self.spec.train.c0,
            float(self.spec.certified.scale_min),
        )

    # -- data refresh -------------------------------------------------------------------
    @torch.no_grad()
    def refresh_counterexamples(self) -> int:
        """``find_counterexamples`` on the training condition at the current level; adds to D."""
        p = self.spec.train.pgd
        rho = float(self._level())
        self.cond.set_rho(rho)
        ce = find_counterexamples(
            self.cond,
            n_starts=p.starts,
            steps=p.steps,
            tol=0.0,
            origin_box=self.hole,
            seed=self.seed * 1_000_003 + self.step_count,
            rho=rho,
        )
        self.last_pgd = {"found": len(ce), "best_violation": ce.best_violation}
        return self.data.add(ce.x)

    @torch.no_grad()
    def refresh_partition(self, batch: int = 4096) -> int:
        """Bound every box of the partition at the current weights (training condition):
        fresh ``loss`` / ``proven`` for sampling. Returns the number of unproven boxes."""
        P = self.partition
        rho = float(self._level())
        self.cond.set_rho(rho)
        for a in range(0, len(P), batch):
            idx = torch.arange(a, min(a + batch, len(P)), device=self.device)
            loss, lb = self.box_terms(idx, rho)
            P.loss[idx] = torch.nan_to_num(loss, nan=math.inf)
            P.proven[idx] = losses.proven_by_bounds(lb, self.cond.margin_slice, self.tol)
        return int((~P.proven).sum())

    def mark_points(self, x: torch.Tensor, jitter: int = 63, radius: float = 0.01) -> int:
        """Counterexamples from a check: add ``x: [K, n]`` and ``jitter`` copies of each within
        ``radius`` x X's widths to D, and flag the partition boxes that hold them as unproven."""
        x = x.to(self.device, self.dtype).reshape(-1, self.lower.numel())
        if x.shape[0] == 0:
            return 0
        w = (self.upper - self.lower) * float(radius)
        noise = torch.rand(
            x.shape[0], jitter, x.shape[1], generator=self.gen, device=self.device, dtype=self.dtype
        )
        near = (x[:, None] + (2 * noise - 1) * w).reshape(-1, x.shape[1])
        near = torch.minimum(torch.maximum(near, self.lower), self.upper)
        from lyapverify.attack import project_out_of_hole

        near = project_out_of_hole(near, self.center, self.hole)
        pts = torch.cat([x, near])
        P = self.partition
        chunk = max(1, 2**24 // max(len(P) * P.n, 1))  # bounded memory for the containment test
        for a in range(0, pts.shape[0], chunk):
            q = pts[a : a + chunk]
            inside = ((q[:, None] >= P.lows[None]) & (q[:, None] <= P.ups[None])).all(dim=2)
            hit = inside.any(dim=0)
            P.loss[hit] = math.inf
            P.proven[hit] = False
        return self.data.add(pts)

    def refresh_candidates(self) -> None:
        """Region-loss candidates: boundary samples, then PGD minimisers of V on their faces."""
        r = self.spec.train.region
        x0 = boundary_samples(r.samples, self.lower, self.upper, self.gen)
        self.candidates = minimise_on_boundary(
            self.lyapunov, x0, self.lower, self.upper, r.pgd_steps
        )

    # -- training loop ------------------------------------------------------------------
    def train(
        self,
        steps: int,
        *,
        deadline: float = math.inf,
        checkpoint: Callable[[], None] | None = None,
        desc: str = "train",
    ) -> int:
        """Run up to ``steps`` steps (stopping at ``deadline``, a ``time.monotonic()`` value);
        calls ``checkpoint()`` every ``train.checkpoint_every`` steps. Returns steps done."""
        from tqdm import tqdm

        done = 0
        bar = tqdm(total=int(steps), desc=desc, disable=not self.progress, leave=False)
        try:
            for _ in range(int(steps)):
                if time.monotonic() > deadline:
                    break
                out = self.step()
                done += 1
                bar.update(1)
                if self.step_count % 10 == 0:
                    self.history.append({"step": self.step_count, **out})
                    bar.set_postfix(
                        {
                            k: f"{v:.3g}"
                            for k, v in out.items()
                            if k in ("loss", "box", "batch_proven", "boxes")
                        }
                    )
                if (
                    checkpoint is not None
                    and self.step_count % self.spec.train.checkpoint_every == 0
                ):
                    checkpoint()
        finally:
            bar.close()
        return done

    # -- checkpoint ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "controller": self.controller.state_dict(),
            "lyapunov": self.lyapunov.state_dict(),
            "opt": self.opt.state_dict(),
            "sched": self.sched.state_dict(),
            "data": self.data.state_dict(),
            "candidates": self.candidates,
            "partition": self.partition.state_dict(),
            "gen": self.gen.get_state(),
            "step": self.step_count,
            "rho": self.rho,
            "target": self.target,
            "history": list(self.history),
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.controller.load_state_dict(d["controller"])
        self.lyapunov.load_state_dict(d["lyapunov"])
        self.opt.load_state_dict(d["opt"])
        self.sched.load_state_dict(d["sched"])
        self.data = Dataset.from_state_dict(d["data"])
        self.candidates = d["candidates"].clone()
        self.partition = Partition.from_state_dict(d["partition"])
        self.gen.set_state(d["gen"])
        self.step_count = int(d["step"])
        self.set_rho(float(d["rho"]))
        self.target = float(d["target"])
        self.history = list(d["history"])
