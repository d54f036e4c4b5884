"""PGD falsifier for the M-step condition (eq:verifier_condition).

- :func:`find_counterexamples`: batched projected gradient ascent on
  :func:`relative_violation` from uniform starts in X minus the origin box, then finer
  rounds around the best points (:func:`refine_starts`); cheap enough for every training
  epoch.
- :func:`attack_boxes`: a few PGD steps inside each of a batch of boxes (for BaB).
- :func:`recheck_by_simulation`: re-simulate candidate points in float64 with the plain
  system / controller / V (not the exported graph) and confirm the violation.
- :func:`falsified_level`: a level rho_f such that the condition fails for every
  rho > rho_f, with its witness (the upper end of a rho bisection).

All search is seeded (``seed``) and runs on the condition's device and dtype. A
``deadline`` (a ``time.perf_counter()`` value) stops a search early, keeping what it
found: stopping early only loses counterexamples, it never makes one up.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from lyapverify.certificate import generalized_decrease, rollout
from lyapverify.unroll import UnrolledCondition, failure_reason, violation


@dataclass
class Counterexamples:
    """States where PGD found the condition violated, worst first.

    ``x: [K, n]``, ``violation: [K]`` (> 0), ``y: [K, n_outputs]`` (the condition's outputs);
    ``best_violation`` is the largest violation reached by any start (<= 0 when none was
    found: how close the search came).
    """

    x: torch.Tensor
    violation: torch.Tensor
    y: torch.Tensor
    best_violation: float
    n_starts: int
    steps: int
    restarts: int
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def _as_condition(target: Any, rho: float | None) -> tuple[UnrolledCondition, Any]:
    """The condition to attack and the problem (or None); a bare condition is shallow-copied
    when ``rho`` is given, so that the caller's level is left alone."""
    from lyapverify.problem import VerificationProblem

    if isinstance(target, VerificationProblem):
        return target.condition_module(rho), target
    if rho is not None:
        target = copy.copy(target)  # shares the networks; gets its own rho buffer
        target._buffers = dict(target._buffers)
        target._buffers["rho"] = torch.full_like(target.rho, float(rho))
    return target, None


def _gen(seed: int | None, device: torch.device) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(int(seed) if seed is not None else int(torch.randint(0, 2**31 - 1, (1,))))
    return g


def _uniform(n: int, lo: torch.Tensor, up: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    u = torch.rand(n, lo.numel(), generator=g, device=lo.device, dtype=lo.dtype)
    return lo + (up - lo) * u


def project_out_of_hole(x: torch.Tensor, center: torch.Tensor, h: float) -> torch.Tensor:
    """Move points with ``max_i |x_i - c_i| < h`` to the nearest point of the hole's surface."""
    if h <= 0:
        return x
    d = x - center
    inside = d.abs().max(dim=1).values < h
    if not bool(inside.any()):
        return x
    j = d.abs().argmax(dim=1, keepdim=True)
    dj = d.gather(1, j)
    pushed = d.scatter(1, j, torch.where(dj >= 0, torch.full_like(dj, h), torch.full_like(dj, -h)))
    return torch.where(inside[:, None], center + pushed, x)


def sample_region(
    n: int,
    lower: torch.Tensor,
    upper: torch.Tensor,
    h: float,
    center: torch.Tensor,
    g: torch.Generator,
    max_rounds: int = 64,
) -> torch.Tensor:
    """``n`` uniform samples of ``[lower, upper]`` minus the open hole (rejection sampling)."""
    out, k = [], 0
    for _ in range(max_rounds):
        x = _uniform(max(n - k, 16) + 16, lower, upper, g)
        if h > 0:
            x = x[(x - center).abs().max(dim=1).values >= h]
        out.append(x[: n - k])
        k += out[-1].shape[0]
        if k >= n:
            break
    x = torch.cat(out)
    if x.shape[0] < n:  # hole nearly fills the box: project the rest onto its surface
        extra = project_out_of_hole(_uniform(n - x.shape[0], lower, upper, g), center, h)
        x = torch.cat([x, torch.minimum(torch.maximum(extra, lower), upper)])
    return x


def onto_faces(
    x: torch.Tensor, lo: torch.Tensor, up: torch.Tensor, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``x: [B, n]`` with one random coordinate of each row set to its bound (lower or upper,
    at random), and the ``[B, n]`` mask of those coordinates. Starts on the faces of X, held
    there by PGD: the states whose next state leaves X can form thin slivers along a face
    (a position at its bound with a small outward velocity) that starts inside X do not
    reach, since ascent on the level side pulls every coordinate inwards."""
    B, n = x.shape
    j = torch.randint(0, n, (B, 1), generator=g, device=x.device)
    side = torch.rand(B, 1, generator=g, device=x.device, dtype=x.dtype) < 0.5
    bound = torch.where(side, up.reshape(1, -1).expand(B, n), lo.reshape(1, -1).expand(B, n))
    mask = torch.zeros(B, n, dtype=torch.bool, device=x.device).scatter(1, j, True)
    return x.scatter(1, j, bound.gather(1, j)), mask


def _pgd(
    cond: nn.Module,
    x: torch.Tensor,
    lo: torch.Tensor,
    up: torch.Tensor,
    steps: int,
    step0: torch.Tensor,
    tol: float,
    method: str,
    hole: float,
    center: torch.Tensor,
    frozen: torch.Tensor | None = None,
    score: Callable[[torch.Tensor, float], torch.Tensor] = violation,
    deadline: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ascend ``score`` (default :func:`~lyapverify.unroll.violation`) from ``x: [B, n]``,
    clipped to ``[lo, up]`` (``[B, n]`` or ``[n]``); coordinates where ``frozen: [B, n]``
    (bool) is set keep their start value.

    Returns the best point of each start, its score and outputs. Step sizes decay
    geometrically from ``step0`` to ``step0 / 100``; no step starts after ``deadline``
    (a ``time.perf_counter()`` value).
    """
    best_x = x.detach().clone()
    with torch.no_grad():
        best_y = cond(best_x)
    best_v = score(best_y, tol)
    m = torch.zeros_like(x)
    v2 = torch.zeros_like(x)
    decay = (0.01) ** (1.0 / max(steps - 1, 1))
    for k in range(steps):
        if _past(deadline):
            break
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            y = cond(xg)
            v = score(y, tol)
            (grad,) = torch.autograd.grad(v.sum(), xg)
        grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        if frozen is not None:
            grad = grad.masked_fill(frozen, 0.0)
        with torch.no_grad():
            better = v > best_v
            best_v = torch.where(better, v.detach(), best_v)
            best_x = torch.where(better[:, None], xg.detach(), best_x)
            best_y = torch.where(better[:, None], y.detach(), best_y)
            lr = step0 * decay**k
            if method == "adam":
                m = 0.9 * m + 0.1 * grad
                v2 = 0.999 * v2 + 0.001 * grad * grad
                mh = m / (1 - 0.9 ** (k + 1))
                vh = v2 / (1 - 0.999 ** (k + 1))
                x = x + lr * mh / (vh.sqrt() + 1e-12)
            else:
                x = x + lr * torch.sign(grad)
            x = torch.minimum(torch.maximum(x, lo), up)
            x = torch.minimum(torch.maximum(project_out_of_hole(x, center, hole), lo), up)
    with torch.no_grad():
        y = cond(x)
        v = score(y, tol)
        better = v > best_v
        best_v = torch.where(better, v, best_v)
        best_x = torch.where(better[:, None], x, best_x)
        best_y = torch.where(better[:, None], y, best_y)
    return best_x, best_v, best_y


def _past(deadline: float | None) -> bool:
    """Whether ``deadline`` (a ``time.perf_counter()`` value, or None: never) has passed."""
    return deadline is not None and time.perf_counter() > deadline


def _default(value: Any, problem: Any, attr: str, fallback: Any) -> Any:
    if value is not None:
        return value
    return getattr(problem, attr) if problem is not None else fallback


def relative_violation(rho: float) -> Callable[[torch.Tensor, float], torch.Tensor]:
    """The search score of :func:`find_counterexamples` at a finite level ``rho``: ``y -> [B]``,
    ``min(max((F - tol) / V, exits), (rho - V) / rho)`` with ``V = y[:, -1] + rho``.

    It has the sign of :func:`~lyapverify.unroll.violation` wherever ``V > 0`` (outside x*),
    but F is measured relative to V: the plain gap ``F - tol`` tends to 0 at x*, so that
    ascent on it drifts towards the origin box instead of towards a pocket where the decrease
    fails at a level near ``rho``.
    """

    def score(y: torch.Tensor, tol: float) -> torch.Tensor:
        V = (y[:, -1] + rho).clamp_min(1e-12)
        dec = (-float(tol) - y[:, 0]) / V
        exits = (-float(tol) - y[:, 1:-1]).max(dim=1).values
        return torch.minimum(torch.maximum(dec, exits), -y[:, -1] / rho)

    return score


def refine_starts(
    x: torch.Tensor,
    s: torch.Tensor,
    k: int,
    copies: int,
    lo: torch.Tensor,
    up: torch.Tensor,
    g: torch.Generator,
    cells: int = 4,
) -> torch.Tensor:
    """``[<= k * copies, n]`` starts around the best points of ``x: [B, n]`` by score
    ``s: [B]``: the best point of each cell of a grid with ``cells`` parts per axis of
    ``[lo, up]``, the ``k`` best such points, each repeated ``copies`` times and moved
    uniformly by up to 2 % of the half widths per axis. One point per cell keeps the
    starts from crowding on one local maximum (many searches end on the same face of X)."""
    cell = ((x - lo) / (up - lo) * cells).floor().clamp(0, cells - 1).long()  # [B, n]
    order = torch.argsort(s, descending=True)
    _, group = torch.unique(cell[order], dim=0, return_inverse=True)  # [B]: cell of each
    ranks = torch.arange(order.numel(), device=x.device)
    first = torch.full((int(group.max()) + 1,), order.numel(), device=x.device, dtype=torch.long)
    first = first.scatter_reduce(0, group, ranks, reduce="amin")  # best rank per cell
    best = order[torch.sort(first).values]  # one point per cell, best first
    top = x[best[: max(int(k), 1)]].repeat(int(copies), 1)
    noise = 2 * torch.rand(top.shape, generator=g, device=x.device, dtype=x.dtype) - 1
    return top + 0.01 * (up - lo) * noise


def find_counterexamples(
    target: Any,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    *,
    n_starts: int = 4096,
    steps: int = 50,
    restarts: int = 1,
    step_size: str | float = "auto",
    tol: float | None = None,
    origin_box: float | None = None,
    seed: int | None = None,
    device: Any = None,
    method: str = "sign",
    rho: float | None = None,
    max_return: int | None = None,
    face_starts: float = 0.125,
    refine: float = 0.125,
    refine_rounds: int = 4,
    relative: bool = True,
    deadline: float | None = None,
) -> Counterexamples:
    """States violating eq:verifier_condition, found by PGD, worst first.

    A falsifier, cheap enough to call every training epoch: every point it returns violates
    the condition in the condition's dtype; an empty result proves nothing.

    Parameters
    ----------
    target : VerificationProblem or UnrolledCondition
        A :class:`~lyapverify.problem.VerificationProblem`, or the
        :class:`~lyapverify.unroll.UnrolledCondition` of ``problem.condition_module()``.
    lower, upper : torch.Tensor, optional
        ``[n]``: the box to search (default: the condition's domain X).
    n_starts : int, default 4096
        PGD starts per round.
    steps : int, default 50
        PGD steps per start.
    restarts : int, default 1
        Rounds, each with fresh starts.
    step_size : "auto" or float, default "auto"
        ``"auto"``: 1/8 of each box width, decaying to 1/800.
    tol, origin_box : float, optional
        Slack of the decrease and box rows, and the excluded box around x* (default: the
        problem's; 0 for a bare condition).
    seed : int, optional
        Seed of the starts (the search is deterministic for a given seed).
    device : optional
        Run on this device (default: the problem's).
    method : {"sign", "adam"}, default "sign"
        Sign-gradient steps or Adam.
    rho : float, optional
        The level (default: the problem's / condition's; infinite: the decrease side alone).
    max_return : int, optional
        Keep at most this many points.
    face_starts : float, default 0.125
        Share of starts on a face of the box, that coordinate held at its bound.
    refine : float, default 0.125
        Share of ``n_starts`` added in each refinement round.
    refine_rounds : int, default 4
        Refinement rounds per restart (0: the search phase only).
    relative : bool, default True
        At a finite level, climb :func:`relative_violation` instead of the plain violation.
    deadline : float, optional
        A ``time.perf_counter()`` value after which no PGD step starts.

    Returns
    -------
    Counterexamples
        ``x [K, n]`` (violating states, worst first), ``violation [K]`` (> 0), ``y [K, K_out]``
        (the condition's outputs there), ``best_violation`` (the largest violation any start
        reached; <= 0 when none was found: how close the search came), ``seconds``, and
        ``extra["stopped"] == "deadline"`` when the deadline ended it.

    Notes
    -----
    Each of ``restarts`` rounds runs two phases:

    - *search*: ``n_starts`` uniform starts in the box minus the open origin box, a
      ``face_starts`` share of them on the faces of the box (:func:`onto_faces`);
      ``method`` is ``"sign"`` (sign gradient) or ``"adam"``; ``step_size="auto"`` is 1/8
      of each box width, decaying to 1/800. At a finite level and with ``relative`` the
      score is :func:`relative_violation`, else :func:`~lyapverify.unroll.violation`.
    - *refine*, ``refine_rounds`` times: a ``refine`` share of ``n_starts`` more starts,
      8 copies each of the best points of the previous phase (one per cell of a 4-part
      grid), moved by up to 2 % of the box's half widths, with steps 1/8 of the search's
      (:func:`refine_starts`). The failures of trained pairs can sit in pockets
      that a coarse step jumps over; the search's best points lie next to them.

    ``deadline`` (a ``time.perf_counter()`` value, default none) ends the search early:
    no PGD step starts after it, and ``extra["stopped"]`` is ``"deadline"``.

    The result holds only points with violation > 0 in the condition's dtype (the plain
    :func:`~lyapverify.unroll.violation`, also in ``best_violation``); confirm them with
    :func:`recheck_by_simulation` (float64, the plain modules) before calling them
    counterexamples.

    Examples
    --------
    >>> from lyapverify import find_counterexamples, nets
    >>> from lyapverify.problem import VerificationProblem
    >>> from lyapverify.systems import get_system
    >>> system = get_system("pendulum")
    >>> problem = VerificationProblem(
    ...     system, nets.appendix_f_controller(system), nets.appendix_f_lyapunov(system),
    ...     M=3, sigma=(0.3, 1.5, 1.2), alpha=0.001, lower=system.domain_lower,
    ...     upper=system.domain_upper, origin_box=0.012, rho=1.0)
    >>> ce = find_counterexamples(problem, n_starts=1024, steps=20, seed=0)
    >>> ce.x.shape[1], bool((ce.violation > 0).all())
    (2, True)
    """
    if method not in ("sign", "adam"):
        raise ValueError(f"method must be 'sign' or 'adam', got {method!r}")
    if not 0.0 <= float(face_starts) <= 1.0:
        raise ValueError(f"face_starts must be a share in [0, 1], got {face_starts!r}")
    if not float(refine) >= 0.0:
        raise ValueError(f"refine must be a share >= 0 of n_starts, got {refine!r}")
    if int(refine_rounds) < 0:
        raise ValueError(f"refine_rounds must be >= 0, got {refine_rounds!r}")
    t0 = time.perf_counter()
    cond, problem = _as_condition(target, rho)
    if device is not None and torch.device(device) != cond.lower.device:
        cond = copy.deepcopy(cond).to(device)
    dev, dtype = cond.lower.device, cond.lower.dtype
    lo = (cond.lower if lower is None else torch.as_tensor(lower)).to(dev, dtype).reshape(-1)
    up = (cond.upper if upper is None else torch.as_tensor(upper)).to(dev, dtype).reshape(-1)
    tol = float(_default(tol, problem, "tolerance", 0.0))
    hole = float(_default(origin_box, problem, "origin_box", 0.0))
    center = cond.x_eq.to(dev, dtype)
    step0 = (up - lo) / 8.0 if step_size == "auto" else torch.full_like(lo, float(step_size))
    level = float(cond.rho.reshape(-1)[0])
    use_rel = relative and math.isfinite(level) and level > 0
    score = relative_violation(level) if use_rel else violation
    n_refine = int(round(float(refine) * int(n_starts)))
    copies = 8
    g = _gen(seed, dev)
    xs, vs, ys = [], [], []
    best = -math.inf

    def run(x0: torch.Tensor, step: torch.Tensor, frozen: torch.Tensor | None):
        bx, bs, by = _pgd(
            cond, x0, lo, up, int(steps), step, tol, method, hole, center, frozen, score, deadline
        )
        bv = violation(by, tol)
        xs.append(bx[bv > 0])
        vs.append(bv[bv > 0])
        ys.append(by[bv > 0])
        return bx, bs, float(bv.max())

    for _ in range(int(restarts)):
        x0 = sample_region(int(n_starts), lo, up, hole, center, g)
        k = int(round(float(face_starts) * x0.shape[0]))
        frozen = torch.zeros_like(x0, dtype=torch.bool)
        if k > 0:  # off the hole already: the hole lies inside X, a face point is outside it
            x0[:k], frozen[:k] = onto_faces(x0[:k], lo, up, g)
        bx, bs, bv = run(x0, step0, frozen)
        best = max(best, bv)
        for _ in range(int(refine_rounds) if n_refine > 0 else 0):
            if _past(deadline):
                break
            x1 = refine_starts(bx, bs, -(-n_refine // copies), copies, lo, up, g)
            x1 = torch.minimum(torch.maximum(project_out_of_hole(x1, center, hole), lo), up)
            bx, bs, bv = run(x1, step0 / 8.0, None)
            best = max(best, bv)
        if _past(deadline):
            break
    x, v, y = torch.cat(xs), torch.cat(vs), torch.cat(ys)
    order = torch.argsort(v, descending=True)
    if max_return is not None:
        order = order[: int(max_return)]
    return Counterexamples(
        x=x[order].detach(),
        violation=v[order].detach(),
        y=y[order].detach(),
        best_violation=best,
        n_starts=int(n_starts),
        steps=int(steps),
        restarts=int(restarts),
        seconds=time.perf_counter() - t0,
        extra={"stopped": "deadline"} if _past(deadline) else {},
    )


def attack_boxes(
    condition: nn.Module,
    lows: torch.Tensor,
    ups: torch.Tensor,
    *,
    steps: int = 5,
    restarts: int = 1,
    step_size: str | float = "auto",
    tol: float = 0.0,
    seed: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-box PGD: ``lows, ups: [B, n]`` -> (best point ``[B, n]``, its violation ``[B]``).

    Restart 0 starts at the box centres, further restarts at uniform points of each box;
    every point stays in its own box. Violation > 0 means a candidate counterexample (in the
    condition's dtype; confirm with :func:`recheck_by_simulation`). Boxes are assumed to lie
    outside the origin box (as BaB's boxes do).
    """
    dev, dtype = condition.lower.device, condition.lower.dtype
    lows, ups = lows.to(dev, dtype), ups.to(dev, dtype)
    B, n = lows.shape
    R = max(int(restarts), 1)
    g = _gen(seed, dev)
    starts = [(lows + ups) / 2]
    for _ in range(R - 1):
        starts.append(lows + (ups - lows) * torch.rand(B, n, generator=g, device=dev, dtype=dtype))
    x0 = torch.cat(starts)
    lo, up = lows.repeat(R, 1), ups.repeat(R, 1)
    step0 = (up - lo) / 4.0 if step_size == "auto" else torch.full_like(lo, float(step_size))
    bx, bv, _ = _pgd(
        condition,
        x0,
        lo,
        up,
        int(steps),
        step0,
        float(tol),
        "sign",
        0.0,
        torch.zeros(n, device=dev, dtype=dtype),
    )
    bv = bv.reshape(R, B)
    bx = bx.reshape(R, B, n)
    idx = bv.argmax(dim=0)
    ar = torch.arange(B, device=dev)
    return bx[idx, ar], bv[idx, ar]


@dataclass
class Recheck:
    """Float64 re-simulation of candidate points ``x: [K, n]``.

    ``violation [K]`` (float64; > 0 iff a counterexample), ``confirmed [K]`` (violation > 0
    and x in X minus the origin box), ``F``, ``V [K]``, ``states [K, M, n]``, ``reasons``.
    """

    x: torch.Tensor
    violation: torch.Tensor
    confirmed: torch.Tensor
    F: torch.Tensor
    V: torch.Tensor
    states: torch.Tensor
    reasons: list[str]

    def first(self) -> dict[str, Any] | None:
        """The worst confirmed counterexample as ``{"x", "reason", "V", "F", "violation"}``."""
        idx = torch.nonzero(self.confirmed).reshape(-1)
        if idx.numel() == 0:
            return None
        i = int(idx[torch.argmax(self.violation[idx])])
        return {
            "x": self.x[i].tolist(),
            "reason": self.reasons[i],
            "V": float(self.V[i]),
            "F": float(self.F[i]),
            "violation": float(self.violation[i]),
            "trajectory": self.states[i].tolist(),
        }


def recheck_by_simulation(
    problem: Any, x: torch.Tensor, *, rho: float | None = None, tol: float | None = None
) -> Recheck:
    """Confirm candidates by plain float64 simulation of the problem's own modules.

    Uses copies of the system, controller and V in float64 on CPU (not the unrolled or
    exported graph): ``F`` from :func:`lyapverify.certificate.generalized_decrease`, the
    domain check of every ``x_{k+1..k+M}``, and ``V(x) < rho``.
    """
    p = problem.to(device="cpu", dtype=torch.float64)
    if rho is None:
        rho = problem.rho
    rho = math.inf if rho is None else float(rho)
    tol = float(problem.tolerance if tol is None else tol)
    x = x.detach().to("cpu", torch.float64).reshape(-1, p.n)
    with torch.no_grad():
        xs = rollout(p.system, p.controller, x, p.M)  # [K, M, n]
        F = generalized_decrease(p.lyapunov, xs, x, p.sigma, p.alpha)  # [K]
        V = p.lyapunov(x).reshape(-1)
    lo, up = p.lower.reshape(1, 1, -1), p.upper.reshape(1, 1, -1)
    box_gap = torch.maximum(lo - tol - xs, xs - up - tol).amax(dim=(1, 2))  # > 0: leaves X
    dec_gap = torch.maximum(F - tol, box_gap)
    viol = torch.minimum(dec_gap, rho - V)
    in_box = ((x >= p.lower) & (x <= p.upper)).all(dim=1)
    outside_hole = (
        (x - p.x_eq).abs().amax(dim=1) >= p.origin_box
        if p.origin_box > 0
        else torch.ones_like(in_box)
    )
    confirmed = (viol > 0) & in_box & outside_hole
    # the same layout as UnrolledCondition, to name the failing row
    margins = torch.cat(
        [torch.cat([xs[:, i] - p.lower, p.upper - xs[:, i]], dim=1) for i in range(p.M)], dim=1
    )
    y = torch.cat([-F[:, None], margins, (V - rho)[:, None]], dim=1)
    names = p.state_names()
    reasons = [
        failure_reason(y[i], tol, p.M, p.n, names) if bool(confirmed[i]) else ""
        for i in range(x.shape[0])
    ]
    return Recheck(x=x, violation=viol, confirmed=confirmed, F=F, V=V, states=xs, reasons=reasons)


@dataclass
class LevelSearch:
    """Result of :func:`falsified_level`.

    ``falsified``: a level with a float64-confirmed witness (``V(witness) = falsified``, the
    decrease side failing there), so the condition is false for every ``rho > falsified``;
    ``None`` when PGD found no failure of the decrease side at all. ``clean``: the largest
    level probed at which PGD found no counterexample (``None`` if none was), a candidate
    for the verifier. ``probes``: ``[(rho, found)]`` in order. ``timed_out``: the search
    stopped at its deadline (``falsified`` is still a confirmed level, perhaps not the
    smallest one).
    """

    falsified: float | None
    witness: dict[str, Any] | None
    clean: float | None
    probes: list[tuple[float, bool]]
    timed_out: bool = False


def falsified_level(
    problem: Any,
    *,
    rtol: float = 0.01,
    max_rounds: int = 12,
    rho_start: float = math.inf,
    deadline: float | None = None,
    **pgd: Any,
) -> LevelSearch:
    """Bisect on rho with PGD for the smallest level at which the condition is falsified.

    Start at ``rho_start`` (default: no level, i.e. the decrease side alone); each
    confirmed counterexample lowers the falsified level to its V, each clean probe raises
    the clean level; stop when they are within ``rtol``, after ``max_rounds`` probes, or
    at ``deadline`` (a ``time.perf_counter()`` value; ``timed_out`` is then set).
    ``pgd`` goes to :func:`find_counterexamples` (seeded per probe unless given).
    """
    hi, witness, lo = None, None, 0.0
    clean: float | None = None
    probes: list[tuple[float, bool]] = []
    rho = rho_start
    timed_out = False
    for r in range(int(max_rounds)):
        if _past(deadline):
            timed_out = True
            break
        ce = find_counterexamples(problem, rho=rho, deadline=deadline, **{"seed": r, **pgd})
        found = False
        if len(ce) > 0:
            rc = recheck_by_simulation(problem, ce.x, rho=math.inf)  # decrease side only
            ok = rc.confirmed & (rc.V < rho)
            if bool(ok.any()):
                found = True
                i = int(torch.nonzero(ok).reshape(-1)[torch.argmin(rc.V[ok])])
                hi = float(rc.V[i])
                witness = {
                    "x": rc.x[i].tolist(),
                    "V": hi,
                    "F": float(rc.F[i]),
                    "reason": rc.reasons[i],
                }
        probes.append((float(rho), found))
        if _past(deadline):  # a cut-short probe is not clean; its witness still counts
            timed_out = True
            break
        if not found:
            if hi is None:
                break  # the decrease side holds wherever PGD looked
            lo = max(lo, float(rho))
            clean = lo
        if hi is not None and lo > 0 and hi - lo <= rtol * hi:
            break
        rho = 0.5 * (lo + hi) if lo > 0 else 0.8 * hi
    return LevelSearch(
        falsified=hi, witness=witness, clean=clean, probes=probes, timed_out=timed_out
    )


def falsify_before_search(problem, pdev, rho, seed, pgd_kw, deadline=None):
    """PGD before the search: ``(the worst float64-confirmed counterexample or None, the
    report's falsifier block)``; ``pdev`` is ``problem`` on the search's device.
    ``deadline`` (``time.perf_counter()``) cuts the search short, keeping what it found."""
    ce = find_counterexamples(pdev, rho=rho, seed=seed, deadline=deadline, **pgd_kw)
    info = {
        "starts": ce.n_starts,
        "steps": ce.steps,
        "best_violation": ce.best_violation,
        "candidates": len(ce),
        "seconds": ce.seconds,
    }
    if ce.extra.get("stopped"):
        info["stopped"] = ce.extra["stopped"]
    if len(ce) == 0:
        return None, info
    rc = recheck_by_simulation(problem, ce.x[:256], rho=rho)
    first = rc.first()
    if first is not None:
        first["found_by"] = "PGD before the search"
        first["rho"] = float(rho)
    info["confirmed"] = int(rc.confirmed.sum())
    return first, info
