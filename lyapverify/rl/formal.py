"""Formal proof of an RL certificate's decrease condition (beyond the paper's sampled check).

The paper (§5) only samples F ≤ 0. Here the whole M-step computation is one graph over the
*state* x = (θ, θ̇) (:class:`FormalCondition`)::

    x ─► obs(x) ─► π ─► f ─► x_{k+1} ─► … (M steps of the deterministic policy and the plant)
    V(x_{k+i}) = |J − J_eq| + |φ − φ_eq| + β ‖obs − obs_eq‖²  at every step (eq:practical_V)
    σ(x) = M · softmax(net(obs(x)))                           (inside the graph)
    F(x) = (1/M) Σ_i σ_i(x) V(x_{k+i}) − (1 − ᾱ) V(x)         (eq:lyapunov_residual)

with outputs ``y = [−F(x), V(x) − ρ]``: the layout of
:class:`lyapverify.unroll.UnrolledCondition` without box margins (the RL condition has none:
θ is an angle, θ̇ is clipped by the plant, and V, π, J only see the observation). It is
exported to ONNX, checked against onnxruntime and bounded by the bound engine, and
:class:`lyapverify.bab.BranchAndBound` proves ``−F ≥ 0`` box by box at level ρ = ∞ (the
level side is off). :class:`FormalProblem` supplies what BaB needs, including the float64
re-simulation of candidate counterexamples by the plain rollout code (not the graph).

What is claimed: F ≤ 0 on every *proven* box. The boxes cover X = [−π, π] × [−8, 8] minus
the open box ``max_i |x_i| < δ`` around the origin, which contains the δ-ball of the sampled
check, so the proven set never includes the ring between ball and box.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lyapverify.attack import Recheck  # the float64 re-simulation record BaB reads
from lyapverify.certificate import negated_decrease
from lyapverify.rl.certificate import Certificate, StepWeights, lyapunov_residual, observe
from lyapverify.rl.policies import Policy
from lyapverify.rl.train import rollout_states
from lyapverify.systems.base import System


def scaled_softmax(z: torch.Tensor, M: float) -> torch.Tensor:
    """``M * softmax(z)`` for ``z: [B, k]``, as ``M exp(z - m) / sum_j exp(z_j - m)`` with
    ``m = max_j z_j`` built from ``max(a, b) = b + relu(a - b)`` (bound-friendly: every
    intermediate stays in [0, M])."""
    cols = [z[:, i : i + 1] for i in range(z.shape[1])]
    while len(cols) > 1:
        nxt = [b + torch.relu(a - b) for a, b in zip(cols[0::2], cols[1::2], strict=False)]
        if len(cols) % 2:
            nxt.append(cols[-1])
        cols = nxt
    e = torch.exp(z - cols[0])
    return M * e / e.sum(dim=1, keepdim=True)


class FormalCondition(nn.Module):
    """``x: [B, n] -> y: [B, 2] = [−F(x), V(x) − ρ]`` with σ(x) inside (module docstring).

    ``actor``: obs -> action (deterministic, clipped); ``value``: obs -> J; ``cert`` and
    ``sigma``: the trained certificate. Buffers ``lower``, ``upper`` (X), ``x_eq`` (the centre
    of the excluded origin box) and ``rho`` as in UnrolledCondition, so the PGD attack and
    BaB use it the same way.
    """

    n_outputs = 2
    decrease_index = 0
    level_index = 1

    def __init__(
        self,
        system: System,
        actor: nn.Module,
        value: nn.Module,
        cert: Certificate,
        sigma: StepWeights,
        alpha: float,
        lower: torch.Tensor,
        upper: torch.Tensor,
        x_eq: torch.Tensor,
        rho: float = math.inf,
    ):
        super().__init__()
        self.system, self.actor, self.value = system, actor, value
        self.cert, self.sigma = cert, sigma
        self.M = int(sigma.M)
        self.alpha = float(alpha)
        self.n = int(lower.numel())
        dt = lower.dtype
        self.register_buffer("lower", lower.reshape(1, -1).clone())
        self.register_buffer("upper", upper.reshape(1, -1).to(dt).clone())
        self.register_buffer("x_eq", x_eq.reshape(-1).to(dt).clone())
        self.register_buffer("rho", torch.tensor([[float(rho)]], dtype=dt))
        names = list(getattr(system, "obs_names", ()))
        self.circle = (
            (names.index("cos_theta"), names.index("sin_theta"))
            if "cos_theta" in names and "sin_theta" in names
            else None
        )

    def step_weights(self, obs: torch.Tensor) -> torch.Tensor:
        """σ = M · softmax(z), z = the σ network's logits: ``obs [B, d] -> [B, M]``.

        Written as ``M · exp(z − m) / Σ_j exp(z_j − m)`` with ``m = max_j z_j`` (a tree of
        ``max(a, b) = b + relu(a − b)``): the same function as ``torch.softmax``, but every
        intermediate stays in [0, M]. The bound engine's Softmax rule forms exp(z_j − z_i),
        which overflows for trained σ networks (logit spreads of several hundred).
        """
        return scaled_softmax(self.sigma.net(obs), self.M)

    def V_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """eq:practical_V at observations ``obs: [B, d]`` -> ``[B, 1]``.

        Where the observation holds an angle as (cos θ, sin θ) (``circle``), the β term uses
        (cos θ − c)² + (sin θ − s)² = 1 + c² + s² − 2 (c cos θ + s sin θ): equal for every θ,
        and linear in (cos θ, sin θ), so the bounds need no squares there.
        """
        c = self.cert
        dv = obs - c.obs_eq
        if self.circle is None:
            quad = torch.sum(dv * dv, dim=-1, keepdim=True)
        else:
            i, j = self.circle
            ce, se = c.obs_eq[:, i : i + 1], c.obs_eq[:, j : j + 1]
            quad = 1.0 + ce * ce + se * se - 2.0 * (ce * obs[:, i : i + 1] + se * obs[:, j : j + 1])
            rest = [k for k in range(obs.shape[1]) if k not in (i, j)]
            for k in rest:
                quad = quad + dv[:, k : k + 1] * dv[:, k : k + 1]
        return (
            torch.abs(self.value(obs) - c.J_eq)
            + torch.abs(c.phi(obs) - c.phi(c.obs_eq))
            + c.beta * quad
        )

    def V(self, x: torch.Tensor) -> torch.Tensor:
        """eq:practical_V at states ``x: [B, n]`` -> ``[B, 1]``."""
        return self.V_obs(observe(self.system, x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        obs = observe(self.system, x)
        V0 = self.V_obs(obs)
        s = self.step_weights(obs)  # [B, M], softmax inside the graph
        steps = self._future_values(x)
        neg_F = negated_decrease(V0, steps, s, self.alpha)  # −F, eq:lyapunov_residual
        return torch.cat([neg_F, V0 - self.rho], dim=1)

    def _future_values(self, x: torch.Tensor):
        """Yields ``V(x_{k+i}): [B, 1]`` for ``i = 1..M`` under the deterministic policy."""
        xi = x
        for _ in range(self.M):
            xi = self.system.step(xi, self.actor(observe(self.system, xi)))
            yield self.V(xi)


@dataclass
class FormalProblem:
    """What :class:`lyapverify.bab.BranchAndBound` needs to prove F ≤ 0 of an RL certificate
    on ``[lower, upper]`` minus the open box ``max_i |x_i − x_eq_i| < origin_box``.

    Duck-types :class:`lyapverify.problem.VerificationProblem` (``condition_module``, ``to``,
    ``lower``, ``upper``, ``x_eq``, ``origin_box``, ``tolerance``, ``rho``) and supplies its own
    float64 re-simulation :meth:`recheck` (σ depends on the state here).
    """

    system: System
    policy: Policy
    cert: Certificate
    sigma: StepWeights
    alpha: float
    lower: torch.Tensor  # [n]
    upper: torch.Tensor  # [n]
    origin_box: float
    x_eq: torch.Tensor  # [n], centre of the excluded box (the origin, as the δ-ball)
    tolerance: float = 0.0
    rho: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.lower.numel())

    @property
    def M(self) -> int:
        return int(self.sigma.M)

    @property
    def dtype(self) -> torch.dtype:
        return self.lower.dtype

    @property
    def domain_volume(self) -> float:
        return float(torch.prod(self.upper.double() - self.lower.double()))

    def state_names(self) -> list[str]:
        return list(self.system.state_names)

    def condition_module(self, rho: float | None = None) -> FormalCondition:
        r = self.rho if rho is None else rho
        return FormalCondition(
            self.system,
            self.policy.actor,
            self.policy.value,
            self.cert,
            self.sigma,
            self.alpha,
            self.lower,
            self.upper,
            self.x_eq,
            rho=math.inf if r is None else float(r),
        ).eval()

    def to(self, device: Any = None, dtype: torch.dtype | None = None) -> FormalProblem:
        """A deep copy on ``device`` / in ``dtype`` (the policy's networks included)."""
        system, cert, sigma = copy.deepcopy((self.system, self.cert, self.sigma))
        policy = copy.deepcopy(self.policy)
        kw: dict[str, Any] = {"device": device}
        if dtype is not None:
            kw["dtype"] = dtype
        for m in (system, cert, sigma, policy.actor, policy.value):
            m.to(**kw)
        cert.value = None
        if dtype is not None:
            policy.dtype = dtype
        return replace(
            self,
            system=system,
            policy=policy,
            cert=cert,
            sigma=sigma,
            lower=self.lower.to(**kw),
            upper=self.upper.to(**kw),
            x_eq=self.x_eq.to(**kw),
            notes=list(self.notes),
        )

    @torch.no_grad()
    def recheck(
        self, x: torch.Tensor, *, rho: float | None = None, tol: float | None = None
    ) -> Recheck:
        """F at ``x: [K, n]`` by plain float64 simulation (:func:`rollout_states`, the
        certificate's own ``from_J`` and σ, :func:`lyapunov_residual`), not the graph.
        ``violation = min(F − tol, ρ − V)``; confirmed when > 0, x in X and outside the
        origin box."""
        p = self.to(device="cpu", dtype=torch.float64)
        rho = (
            math.inf
            if (rho if rho is not None else self.rho) is None
            else float(rho if rho is not None else self.rho)
        )
        tol = float(self.tolerance if tol is None else tol)
        x = x.detach().to("cpu", torch.float64).reshape(-1, p.n)
        traj = rollout_states(p.system, p.policy, x, p.M)  # [K, M+1, n]
        K = traj.shape[0]
        obs = observe(p.system, traj.reshape(K * (p.M + 1), -1))
        V = p.cert.from_J(obs, p.policy.J(obs)).reshape(K, p.M + 1)
        F = lyapunov_residual(V, p.sigma(obs.reshape(K, p.M + 1, -1)[:, 0]), p.alpha)
        viol = torch.minimum(F - tol, rho - V[:, 0])
        in_box = ((x >= p.lower) & (x <= p.upper)).all(dim=1)
        outside = (x - p.x_eq).abs().amax(dim=1) >= p.origin_box
        confirmed = (viol > 0) & in_box & outside
        reasons = [
            f"decrease fails: F(x) = {float(F[i]):.6g} > 0" if bool(confirmed[i]) else ""
            for i in range(K)
        ]
        return Recheck(x, viol, confirmed, F, V[:, 0], traj[:, 1:], reasons)

    def describe(self) -> dict[str, Any]:
        return {
            "system": self.system.describe(),
            "condition": {"M": self.M, "sigma": "state-dependent (softmax in the graph)"},
            "alpha": self.alpha,
            "domain": {"lower": self.lower.tolist(), "upper": self.upper.tolist()},
            "excluded": f"the open box max_i |x_i - {self.x_eq.tolist()}_i| < {self.origin_box:g}",
        }


# -- the proof -----------------------------------------------------------------------------
def formal_problem(
    system: System,
    policy: Policy,
    cert: Certificate,
    sigma: StepWeights,
    alpha: float,
    origin_box: float,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> FormalProblem:
    """A :class:`FormalProblem` in float32 on the CPU (the graph is exported from it)."""
    lo = (system.domain_lower if lower is None else torch.as_tensor(lower)).double().cpu()
    up = (system.domain_upper if upper is None else torch.as_tensor(upper)).double().cpu()
    return FormalProblem(
        system=system,
        policy=policy,
        cert=cert,
        sigma=sigma,
        alpha=float(alpha),
        lower=lo,
        upper=up,
        origin_box=float(origin_box),
        x_eq=torch.zeros_like(lo),
    ).to(device="cpu", dtype=torch.float32)


@dataclass
class ProofResult:
    """Outcome of :func:`prove`: volumes in units of X; ``trace`` = (seconds, proven fraction
    of the attempted region) after every iteration."""

    status: str
    proven_volume: float
    falsified_volume: float
    undecided_volume: float
    region_volume: float
    domain_volume: float
    counterexamples: list[dict[str, Any]]
    seconds: float
    stats: dict[str, Any]
    graph: dict[str, Any]
    trace: list[tuple[float, float]]
    boxes: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("boxes",)}
        d["proven_fraction_of_region"] = self.proven_volume / self.region_volume
        d["proven_fraction_of_domain"] = self.proven_volume / self.domain_volume
        d["falsified_fraction_of_region"] = self.falsified_volume / self.region_volume
        d["undecided_fraction_of_region"] = self.undecided_volume / self.region_volume
        return d


def prove(
    problem: FormalProblem,
    config: Any,
    *,
    budget_s: float,
    onnx_path: str | Path | None = None,
    progress: bool = True,
    seed: int = 0,
) -> ProofResult:
    """Branch and bound on ``−F ≥ 0`` over X minus the origin box for ``budget_s`` seconds.

    ``config``: a :class:`lyapverify.bab.BaBConfig` (``on_counterexample="continue"`` maps the
    whole region: boxes with a confirmed counterexample are set aside, the search goes on).
    """
    from lyapverify.bab import BranchAndBound, ConditionGraph

    t0 = time.perf_counter()
    graph = ConditionGraph(problem, rho_graph=0.0, path=onnx_path, seed=seed)
    bab = BranchAndBound(graph, config)
    trace: list[tuple[float, float]] = []

    def note(state) -> None:
        trace.append(
            (time.perf_counter() - t0, state.proven_volume() / max(state.region_volume, 1e-300))
        )

    res, state = bab.run(
        math.inf,
        deadline=t0 + float(budget_s),
        progress=progress,
        on_iteration=note,
        desc="formal F<=0",
    )
    boxes = region_boxes(state)
    return ProofResult(
        status=res.status,
        proven_volume=res.proven_volume,
        falsified_volume=res.falsified_volume,
        undecided_volume=res.undecided_volume,
        region_volume=res.region_volume,
        domain_volume=problem.domain_volume,
        counterexamples=res.counterexamples,
        seconds=time.perf_counter() - t0,
        stats=res.stats,
        graph={
            "sha256": graph.sha256,
            "check": graph.check,
            "file": str(onnx_path) if onnx_path is not None else None,
        },
        trace=trace,
        boxes=boxes,
    )


def region_boxes(state: Any) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """The boxes of a BaB state by outcome, float64 on the CPU: ``{"proven", "falsified",
    "undecided"}`` -> ``(lo [R, n], up [R, n])`` (undecided: open and set-aside boxes)."""

    def cat(parts: list[tuple[torch.Tensor, torch.Tensor]]):
        n = state.n
        parts = [(lo, up) for lo, up in parts if lo.shape[0] > 0]
        if not parts:
            z = torch.zeros(0, n, dtype=torch.float64)
            return z, z.clone()
        return (
            torch.cat([lo.double().cpu() for lo, _ in parts]),
            torch.cat([up.double().cpu() for _, up in parts]),
        )

    proven = [(b.lo, b.up) for parts in state.leaves.values() for b in parts]
    fals = [(b.lo[f], b.up[f]) for b, f in state.set_aside]
    und = [(b.lo[~f], b.up[~f]) for b, f in state.set_aside]
    und += [(c.lo, c.up) for q in state.queues.values() for c in q.chunks]
    return {"proven": cat(proven), "falsified": cat(fals), "undecided": cat(und)}


# -- the rl-certify task's formal section -------------------------------------------------------
def sample_in_boxes(lo: torch.Tensor, up: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    """``n`` points uniform on the union of boxes ``[R, d]`` (boxes meet only on faces)."""
    vol = torch.prod(up - lo, dim=1)
    idx = torch.multinomial(vol / vol.sum(), int(n), replacement=True, generator=g)
    u = torch.rand(int(n), lo.shape[1], generator=g, dtype=lo.dtype)
    return lo[idx] + (up[idx] - lo[idx]) * u


def draw_map(path: Path, boxes: dict[str, Any], problem: FormalProblem, cex: list, names) -> None:
    """Proven (green), falsified (red) and undecided (grey) boxes over the 2-D state space."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for key, color in (("proven", "#3a9d5d"), ("undecided", "#bbbbbb"), ("falsified", "#d62728")):
        lo, up = boxes[key]
        if lo.shape[0] == 0:
            continue
        l, u = lo[:, :2].numpy(), up[:, :2].numpy()
        verts = [
            [(a[0], a[1]), (b[0], a[1]), (b[0], b[1]), (a[0], b[1])]
            for a, b in zip(l, u, strict=True)
        ]
        ax.add_collection(
            PolyCollection(verts, facecolors=color, edgecolors="none", label=key, linewidths=0)
        )
    for c in cex[:50]:
        ax.plot(c["x"][0], c["x"][1], "kx", ms=4)
    d = problem.origin_box
    ax.add_patch(
        matplotlib.patches.Rectangle((-d, -d), 2 * d, 2 * d, fill=False, color="k", lw=0.6)
    )
    ax.set_xlim(float(problem.lower[0]), float(problem.upper[0]))
    ax.set_ylim(float(problem.lower[1]), float(problem.upper[1]))
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title("F <= 0 proven (green), counterexample boxes (red), undecided (grey)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def draw_progress(path: Path, trace: list[tuple[float, float]]) -> None:
    """Proven fraction of the attempted region against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    if trace:
        t, f = zip(*trace, strict=True)
        ax.plot(t, [100 * v for v in f], lw=1.2)
    ax.set_xlabel("seconds")
    ax.set_ylabel("% of region proven")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def formal_report(
    fspec: Any,
    system: System,
    policy: Policy,
    cert: Certificate,
    sigma: StepWeights,
    alpha: float,
    delta: float,
    out: Path,
    *,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run :func:`prove` as the spec's ``formal:`` section asks; the report's ``formal`` entry.

    Its ``status`` is the branch and bound's: ``verified`` (F ≤ 0 proven on all of X minus
    the excluded box), ``falsified`` (a float64-confirmed state with F > 0) or ``unknown``.
    """
    from lyapverify.bab import BaBConfig

    problem = formal_problem(system.cpu(), policy, cert, sigma, alpha, origin_box=delta)
    cfg = BaBConfig(
        method=fspec.method,
        batch_size=fspec.batch_size,
        presplit=fspec.presplit,
        min_frontier=fspec.batch_size,
        dtype=fspec.dtype,
        attack_interval=fspec.attack_interval,
        on_counterexample="continue",
        min_width=fspec.min_width,
        max_counterexamples=fspec.max_counterexamples,
        checkpoint_interval=math.inf,
        seed=seed,
    )
    res = prove(
        problem, cfg, budget_s=fspec.budget_s, onnx_path=out / "formal.onnx", progress=progress
    )
    d = res.summary()
    names = problem.state_names()
    # soundness sanity check: states inside the proven boxes, re-simulated in float64
    check = {"samples": 0, "violations": 0, "max_F": None}
    lo, up = res.boxes["proven"]
    if fspec.check_samples > 0 and lo.shape[0] > 0:
        g = torch.Generator().manual_seed(seed + 11)
        xs = sample_in_boxes(lo, up, fspec.check_samples, g)
        rc = problem.recheck(xs)
        check = {
            "samples": int(xs.shape[0]),
            "violations": int((rc.F > 0).sum()),
            "max_F": float(rc.F.max()),
        }
    fig = out / "fig_formal_map.png"
    draw_map(fig, res.boxes, problem, res.counterexamples, names)
    fig_t = out / "fig_formal_progress.png"
    draw_progress(fig_t, res.trace)
    trace = res.trace
    step = max(1, len(trace) // 200)
    status = res.status if res.status in ("verified", "falsified") else "unknown"
    return {
        "status": status,
        "claim": (
            f"F(x) <= 0 (eq:lyapunov_residual, M={problem.M}, alpha={alpha}, state-dependent "
            f"sigma) for every x in each proven box; the boxes lie in X = "
            f"{[list(map(float, b)) for b in zip(problem.lower.tolist(), problem.upper.tolist(), strict=True)]}"
            f" minus the open box max_i |x_i| < {delta:g} ({', '.join(names)}), which contains "
            f"the sampled check's delta-ball; proven for the real-number semantics of "
            f"formal.onnx (float32 weights), float rounding covered by BaB's margin rule"
        ),
        "excluded": f"max_i |x_i| < {delta:g}",
        "region_volume": d["region_volume"],
        "domain_volume": d["domain_volume"],
        "proven_volume": d["proven_volume"],
        "proven_fraction_of_region": d["proven_fraction_of_region"],
        "proven_fraction_of_domain": d["proven_fraction_of_domain"],
        "falsified_volume": d["falsified_volume"],
        "falsified_fraction_of_region": d["falsified_fraction_of_region"],
        "undecided_volume": d["undecided_volume"],
        "undecided_fraction_of_region": d["undecided_fraction_of_region"],
        "boxes": {k: int(v[0].shape[0]) for k, v in res.boxes.items()},
        "counterexamples": res.counterexamples[:10],
        "n_counterexamples": len(res.counterexamples),
        "check_in_proven_boxes": check,
        "method": {
            "bound": fspec.method,
            "bab": "input-split branch and bound (lyapverify.bab), on_counterexample=continue",
            "min_width": fspec.min_width,
            "dtype": fspec.dtype,
            "budget_s": fspec.budget_s,
            "batch_size": fspec.batch_size,
            "presplit": fspec.presplit,
        },
        "seconds": d["seconds"],
        "stats": d["stats"],
        "graph": d["graph"],
        "trace": [{"s": t, "proven_fraction_of_region": f} for t, f in trace[::step]],
        "figure": str(fig),
        "figure_progress": str(fig_t),
    }
