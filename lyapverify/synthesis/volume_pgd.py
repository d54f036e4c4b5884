"""Training method ``volume_pgd``: PGD falsification with an explicit volume target, for a
one-hidden-layer LeakyReLU controller and a quadratic certificate ``V = x^T P x``
(``train.method: volume_pgd``; the stages are run by :mod:`lyapverify.synthesis.staged`).

One stage (:class:`VolumePGD`, spec section ``volume_pgd.stages[i]``), every step:

- **stability** (eq:stability_loss with margins): ``relu(min(1 + delta - V(x), relu(F(x)) +
  relu(e(x) + exit_margin)))`` on ``batch`` uniform states and as many from the buffer D,
  with F the M-step decrease of eq:verifier_condition at the training alpha and ``e`` the
  largest exit of ``x_{k+1..k+M}`` from X in units of X's half widths (signed: negative
  inside). Training at level ``1 + delta`` and ``exit_margin`` inside X leave the verifier
  room at level 1.
- **PGD** (``pgd``): every ``pgd.every`` steps, sign-gradient ascent from uniform starts on
  ``min(L - V, max(F / V, 10 e))``, with a level L per start (``pgd_levels: spread``: uniform
  in ``[pgd_low, 1 + delta]``, since a search at one level settles on violators with V just
  below it). A ``witness.share`` of the starts lies in the witness boxes. Violators join D.
- **faces**: ``relu(1 + face_delta - face level)`` for the next-state rows that no control
  reaches (``x+_j = x_j + k x_v``, :func:`uncontrolled_rows`), whose exact exit level
  :func:`face_level` gives in closed form; their violators are slivers along X's faces.
- **volume**: :func:`lyapverify.synthesis.losses.size_loss` with ``target`` at level 1,
  weighted by lambda (``volume_weight`` at the start), which grows by ``lambda_growth`` at
  each selection where the sampled condition holds up to level 1 and halves where it does not.
- **local**: the linearisation at x* keeps the contraction rate ``local_rate``
  (:func:`lyapverify.synthesis.losses.linearised_excess`).
- **selection** (``select``): every ``select.every`` steps, uniform states and a PGD give a
  sampled clean level; with ``level: exact`` it is capped by the face levels and lowered by
  the verifier's own attack (:meth:`VolumePGD.attacked_level`) over X, the ``pocket`` box and
  its images under the plant's symmetries, and the witness boxes (the attack's
  counterexamples join D). The pair with the largest sampled volume below min(clean level, 1)
  is kept, from step ``select_from`` on.

The start pair (:func:`start_pair`) holds the LQR gain in biased LeakyReLU pairs
(:func:`biased_pair_controller`), exactly linear over X, and two free units per
``start.clip`` state clip the linear loop's next value into X (:func:`add_clip_units`).
Shapes: ``x: [B, n]``, ``u: [B, m]``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from lyapverify import nets
from lyapverify.attack import find_counterexamples
from lyapverify.certificate import closed_loop_step, decrease
from lyapverify.synthesis.losses import linearised_excess, size_loss
from lyapverify.synthesis.models import linearise
from lyapverify.unroll import UnrolledCondition

Box = tuple[torch.Tensor, torch.Tensor]  # (lo [n], up [n])


# --------------------------------------------------------------------------------------
# the start pair
# --------------------------------------------------------------------------------------
def _half_widths(x_eq: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``[n]``: the largest ``|x_i - x*_i|`` over X."""
    return torch.maximum((upper - x_eq).abs(), (lower - x_eq).abs()).reshape(-1)


def biased_pair_controller(
    system: Any,
    K: torch.Tensor,
    hidden: int,
    bias: float,
    lower: torch.Tensor,
    upper: torch.Tensor,
    negative_slope: float = 0.01,
    clamp: str = "relu",
    g: torch.Generator | None = None,
) -> nets.Controller:
    """``sat(u* - K x)`` exactly over X (``K: [m, n]``), held by biased LeakyReLU pairs
    ``(leaky(-K x + c) - leaky(K x + c)) / 2`` with ``c = bias * max_X |K x|`` (units
    ``0..2m-1``), so that their kinks sit outside X for ``bias >= 1``; the other units' small
    random weights come from ``g`` (default: torch's global RNG)."""
    m, n = K.shape
    if hidden < 2 * m:
        raise ValueError(f"hidden width must be at least {2 * m}")
    net = nets.MLP(n, [hidden], m, "leaky_relu", negative_slope)
    ctrl = nets.Controller(net, system.x_eq, system.u_eq, system.u_lower, system.u_upper, clamp)
    hw = _half_widths(system.x_eq, lower, upper).to(K.dtype)
    c = bias * (K.abs() @ hw)  # [m]: |K x| < c on X
    W1, b1 = torch.zeros(hidden, n), torch.zeros(hidden)
    W2 = torch.zeros(m, hidden)
    W1[:m], W1[m : 2 * m] = -K, K
    b1[: 2 * m] = torch.cat([c, c])
    eye = 0.5 * torch.eye(m)
    W2[:, :m], W2[:, m : 2 * m] = eye, -eye  # (h+ - h-) / 2 = -K x while |K x| < c
    W1[2 * m :] = 0.01 * torch.randn(hidden - 2 * m, n, generator=g)
    b1[2 * m :] = 0.5
    W2[:, 2 * m :] = 1e-4 * torch.randn(m, hidden - 2 * m, generator=g)
    with torch.no_grad():
        lin1, lin2 = net.layers[0], net.layers[2]
        lin1.weight.copy_(W1)
        lin1.bias.copy_(b1)
        lin2.weight.copy_(W2)
        lin2.bias.zero_()
    return ctrl


def add_clip_units(
    ctrl: nets.Controller,
    system: Any,
    K: torch.Tensor,
    j: int,
    units: tuple[int, int],
    lower: torch.Tensor,
    upper: torch.Tensor,
    margin: float,
) -> None:
    """Two LeakyReLU units (``units``) that clip the linear closed loop's next state ``x+_j =
    c x`` into ``[lo_j + margin, up_j - margin]`` of X (a rate limit): ``u += B_j^+ (relu(lo -
    c x) - relu(c x - up))`` with ``B_j^+ = B_j^T / |B_j|^2`` (A, B of the linearisation at x*)."""
    A, B = (torch.as_tensor(t, dtype=torch.float32) for t in linearise(system))
    c = (A - B @ K)[j]  # [n]: x+_j of the linear loop (exact when x+_j is linear in u)
    lo = float(lower.reshape(-1)[j]) + margin
    up = float(upper.reshape(-1)[j]) - margin
    pinv = B[j] / (B[j] @ B[j])  # [m]
    a, b = units
    with torch.no_grad():
        lin1, lin2 = ctrl.net.layers[0], ctrl.net.layers[2]
        lin1.weight[a], lin1.bias[a] = c, -up  # relu(c x - up): the excess above up
        lin1.weight[b], lin1.bias[b] = -c, lo  # relu(lo - c x): the shortfall below lo
        lin2.weight[:, a], lin2.weight[:, b] = -pinv, pinv


def start_lyapunov(P: torch.Tensor, level: float, x_eq: torch.Tensor) -> nets.QuadraticLyapunov:
    """``V = x^T P x / level`` (``P: [n, n]`` float32, as a spec stores it) with ``eps`` 1e-3 of
    its smallest eigenvalue: the start's level ``level`` becomes level 1."""
    Ps = (P.float() / float(level)).double()
    V = nets.QuadraticLyapunov.from_matrix(Ps.numpy(), x_eq, eps=0.0)
    V.eps.fill_(1e-3 * float(torch.linalg.eigvalsh(Ps).min()))
    return V


def start_pair(
    system: Any,
    K: torch.Tensor,
    P: torch.Tensor,
    level: float,
    start: Any,
    hidden: int,
    lower: torch.Tensor,
    upper: torch.Tensor,
    negative_slope: float = 0.01,
    clamp: str = "relu",
) -> tuple[nets.Controller, nets.QuadraticLyapunov]:
    """The first stage's pair for the ``volume_pgd.start`` section ``start``: the gain ``K: [m,
    n]`` in biased pairs (free units from torch's global RNG), the clip units of ``start.clip``
    at units ``2m + 2k, 2m + 2k + 1``, and :func:`start_lyapunov` of ``P: [n, n]``."""
    m = K.shape[0]
    ctrl = biased_pair_controller(
        system, K, hidden, start.bias, lower, upper, negative_slope, clamp
    )
    names = list(system.state_names)
    for k, name in enumerate(start.clip):
        units = (2 * m + 2 * k, 2 * m + 2 * k + 1)
        add_clip_units(ctrl, system, K, names.index(name), units, lower, upper, start.clip_margin)
    return ctrl, start_lyapunov(P, level, system.x_eq)


# --------------------------------------------------------------------------------------
# exact face levels, symmetric boxes
# --------------------------------------------------------------------------------------
def uncontrolled_rows(
    system: Any,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    samples: int = 256,
) -> list[tuple[int, int, float]]:
    """``(j, v, k)`` for each next-state row that is exactly ``x_j + k x_v`` for all x in X
    (default: the system's domain) and all u (the quadrotor's x, z, theta under explicit
    Euler: the position steps), checked in float64 on random states and controls (infinite
    control limits: ``u* +- 1``)."""
    A, _ = linearise(system)
    g = torch.Generator().manual_seed(0)
    lower = system.domain_lower if lower is None else lower
    upper = system.domain_upper if upper is None else upper
    lo, up = lower.reshape(-1).double(), upper.reshape(-1).double()
    x = lo + (up - lo) * torch.rand(samples, lo.numel(), generator=g, dtype=torch.float64)
    ue = system.u_eq.reshape(-1).double()
    ul = torch.where(torch.isfinite(system.u_lower.double()), system.u_lower.double(), ue - 1)
    uu = torch.where(torch.isfinite(system.u_upper.double()), system.u_upper.double(), ue + 1)
    u = ul + (uu - ul) * torch.rand(samples, ul.numel(), generator=g, dtype=torch.float64)
    y = copy.deepcopy(system).double().step(x, u)
    rows = []
    for j in range(lo.numel()):
        a = torch.as_tensor(A[j])
        others = [i for i in range(lo.numel()) if i != j and abs(float(a[i])) > 0]
        exact = torch.allclose(y[:, j], x @ a, atol=1e-12)
        if exact and abs(float(a[j]) - 1.0) < 1e-12 and len(others) == 1:
            rows.append((j, others[0], float(a[others[0]])))
    return rows


def face_level(Q: torch.Tensor, j: int, v: int, k: float, h: torch.Tensor) -> torch.Tensor:
    """``min {x^T Q x : x_j + k x_v >= h, x_j <= h}`` (``Q: [n, n]``, x* = 0; X's other faces
    ignored, so a lower bound on the level at which ``x+_j = x_j + k x_v`` leaves ``x_j <= h``).
    If the minimiser over the half-space has ``x_j <= h`` it is ``h^2 / (a^T Q^-1 a)``; else it
    lies on the face ``x_j = h`` with ``k x_v >= 0``: the 2x2 Schur complement S of (j, v)."""
    n = Q.shape[0]
    a = torch.zeros(n, dtype=Q.dtype)
    a[j], a[v] = 1.0, k
    Qi_a = torch.linalg.solve(Q, a)
    s = a @ Qi_a
    inside = h * Qi_a[j] / s <= h  # the half-space minimiser's x_j
    rest = [i for i in range(n) if i not in (j, v)]
    J = torch.tensor([j, v])
    Rr = torch.tensor(rest)
    S = Q[J][:, J] - Q[J][:, Rr] @ torch.linalg.solve(Q[Rr][:, Rr], Q[Rr][:, J])
    v_star = -S[0, 1] * h / S[1, 1]  # best x_v on the face, unconstrained
    on_face = torch.where(
        v_star * k >= 0, h * h * (S[0, 0] - S[0, 1] ** 2 / S[1, 1]), h * h * S[0, 0]
    )
    return torch.where(inside, h * h / s, on_face)


def _clip_box(box: Box, lower: torch.Tensor, upper: torch.Tensor) -> Box:
    return torch.maximum(box[0], lower), torch.minimum(box[1], upper)


def symmetric_boxes(box: Box, symmetries: Sequence[Any], lower, upper) -> list[Box]:
    """``box`` (``lo, up``, each ``[n]``) and its images under each plant symmetry
    (:class:`lyapverify.systems.base.Symmetry`), each clipped to X."""
    return [_clip_box(box, lower, upper)] + [
        _clip_box(s.box(*box), lower, upper) for s in symmetries
    ]


def witness_boxes(
    points: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, width: float, symmetries
) -> list[Box]:
    """Boxes of ``width`` x X's half widths around each of ``points: [W, n]``, clipped to X,
    and their images under the plant's symmetries: ``W (1 + len(symmetries))`` boxes."""
    half = (upper - lower) / 2 * width
    boxes: list[Box] = []
    for x in points.to(lower.dtype):
        boxes += symmetric_boxes((x - half, x + half), symmetries, lower, upper)
    return boxes


def pocket_box(pocket: Sequence[Any], names: Sequence[str], lower, upper) -> Box:
    """The box of a stage's ``pocket`` list (``{state, range}``): those states confined to
    their ranges, the others over all of X."""
    lo, up = lower.clone(), upper.clone()
    for b in pocket:
        j = b.state if isinstance(b.state, int) else list(names).index(b.state)
        lo[j], up[j] = float(b.range[0]), float(b.range[1])
    return lo, up


# --------------------------------------------------------------------------------------
# one stage
# --------------------------------------------------------------------------------------
@dataclass
class StageSetup:
    """What a stage trains with besides its spec section: the plant, X, the condition's
    weights and alphas, the verifier's origin box, the seeded generator, the boxes."""

    system: Any
    lower: torch.Tensor  # [n]
    upper: torch.Tensor  # [n]
    sigma: tuple[float, ...]
    alpha_train: float
    alpha: float  # the verification alpha (selection, PGD, attack)
    origin_box: float
    generator: torch.Generator
    witness: list[Box] = field(default_factory=list)
    pocket: list[Box] = field(default_factory=list)
    witness_share: float = 0.0


class VolumePGD:
    """Controller, V, the PGD buffer D and the training terms of one stage (module docstring).

    ``stage``: the stage's spec section (:class:`~lyapverify.spec.synthesize.VolumePGDStage`);
    ``controller``/``lyapunov`` are trained in place (float32, CPU)."""

    def __init__(self, stage: Any, setup: StageSetup, controller: nets.Controller, lyapunov):
        self.st, self.su = stage, setup
        self.system, self.controller, self.V = setup.system, controller, lyapunov
        self.M, self.sigma = int(stage.M), tuple(setup.sigma)
        self.g = setup.generator
        self.lo, self.up = setup.lower.reshape(-1).float(), setup.upper.reshape(-1).float()
        self.hw = (self.up - self.lo) / 2
        self.x_eq = self.system.x_eq.reshape(-1).float()
        self.n = self.lo.numel()
        self.volume_X = float((self.up - self.lo).double().prod())  # |X|
        self.params = [*self.controller.parameters()]
        if not stage.freeze_lyapunov:
            self.params.append(self.V.R)
        self.opt = torch.optim.Adam(self.params, lr=stage.lr)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, stage.lr_decay_every, stage.lr_decay)
        self.buffer = torch.zeros(0, self.n)
        self.faces = uncontrolled_rows(self.system, self.lo, self.up)

    # -- samples and terms -------------------------------------------------------------
    def uniform(self, k: int) -> torch.Tensor:
        """``[k, n]`` uniform states of X."""
        return self.lo + (self.up - self.lo) * torch.rand(k, self.n, generator=self.g)

    def terms(self, x: torch.Tensor, alpha: float):
        """``(V(x), F(x), e(x))``, each ``[B]``: eq:verifier_condition's F with weights sigma
        and ``alpha``; ``e`` the largest signed exit of ``x_{k+1..k+M}`` (half widths)."""
        V0 = self.V(x)[:, 0]
        xi, V_next, e = x, [], None
        for _ in range(self.M):
            xi = closed_loop_step(self.system, self.controller, xi)
            V_next.append(self.V(xi)[:, 0])
            ei = torch.maximum((xi - self.up) / self.hw, (self.lo - xi) / self.hw).amax(1)
            e = ei if e is None else torch.maximum(e, ei)
        return V0, decrease(V0, V_next, self.sigma, alpha), e

    def stability(self, x: torch.Tensor) -> torch.Tensor:
        """eq:stability_loss with the level margin ``delta`` and the exit margin: ``[B]``."""
        V0, F, e = self.terms(x, self.su.alpha_train)
        viol = torch.relu(F) + torch.relu(e + self.st.exit_margin)
        return torch.relu(torch.minimum(1.0 + self.st.delta - V0, viol))

    def _starts(self, k: int) -> torch.Tensor:
        """``[k, n]`` PGD starts: uniform, the first ``witness_share`` of them in the witness
        boxes (one box drawn per start)."""
        x = self.uniform(k)
        boxes = self.su.witness
        n = int(k * self.su.witness_share) if boxes else 0
        if n:
            lo = torch.stack([b[0] for b in boxes]).float()  # [W, n]
            up = torch.stack([b[1] for b in boxes]).float()
            i = torch.randint(0, len(lo), (n,), generator=self.g)
            x[:n] = lo[i] + (up[i] - lo[i]) * torch.rand(n, self.n, generator=self.g)
        return x

    def pgd(self, k: int, steps: int) -> torch.Tensor:
        """``[k, n]`` states after sign-gradient ascent on the signed violation below a level
        per start: ``1 + delta`` for all (``pgd_levels: top``), or uniform in ``[pgd_low, 1 +
        delta]`` (``spread``), so that violations well below the top level are sought too."""
        x = self._starts(k)
        top = 1.0 + self.st.delta
        if self.st.pgd_levels == "spread":
            low = self.st.pgd_low
            level = low + (top - low) * torch.rand(k, generator=self.g)
        else:
            level = torch.full((k,), top)
        for j in range(steps):
            x.requires_grad_(True)
            V0, F, e = self.terms(x, self.su.alpha)
            obj = torch.minimum(level - V0, torch.maximum(F / V0.clamp_min(1e-4), 10 * e))
            (gr,) = torch.autograd.grad(obj.sum(), x)
            step = 0.05 * (1 - j / steps) + 0.002
            x = x.detach() + step * (self.up - self.lo) * gr.sign()
            x = torch.minimum(torch.maximum(x, self.lo), self.up)
        return x.detach()

    def face_levels(self) -> torch.Tensor:
        """``[J]``: for each row ``x+_j = x_j + k x_v`` (no control), the smallest V at which
        x+_j leaves X from inside X (:func:`face_level`; ``[inf]`` when there is none, e.g. a
        midpoint position step, where every row depends on u)."""
        if not self.faces:
            return torch.full((1,), math.inf)
        Q = self.V.Q()
        h = torch.minimum(self.up - self.x_eq, self.x_eq - self.lo)
        return torch.stack([face_level(Q, j, v, k, h[j]) for j, v, k in self.faces])

    def local(self) -> torch.Tensor:
        """``sum relu(eig(C^-1 G C^-T))`` at x* for the contraction ``local_rate``."""
        x0 = self.system.x_eq.reshape(1, -1).float()
        A = torch.autograd.functional.jacobian(
            lambda z: closed_loop_step(self.system, self.controller, z), x0, create_graph=True
        ).reshape(self.n, self.n)
        return linearised_excess(A[None], self.V.Q(), self.sigma, self.st.local_rate)[0]

    # -- selection ---------------------------------------------------------------------
    def evaluate(self) -> tuple[float, float]:
        """``(clean level, |X| x fraction with V < min(level, 1))`` at the verification alpha.
        The level is sampled (``select.samples`` uniform states and a PGD; states within
        ``origin_box`` x X's half widths of x* do not count); with ``level: exact`` it is also
        capped by the exact face levels, whose slivers sampling misses, and lowered by
        :meth:`attacked_level`."""
        sel = self.st.select
        xu = self.uniform(sel.samples)
        xs = torch.cat([xu, self.pgd(sel.pgd_starts, sel.pgd_steps)])
        with torch.no_grad():
            V0, F, e = self.terms(xs, self.su.alpha)
            far = ((xs - self.x_eq).abs() / self.hw).amax(1) > self.su.origin_box
            bad = ((F > 0) | (e > 0)) & far
            clean = float(V0[bad].min()) if bool(bad.any()) else math.inf
            if self.st.level == "exact":
                clean = min(clean, float(self.face_levels().min()))
        if self.st.level == "exact":
            clean = self.attacked_level(min(clean, 1.0 + self.st.delta))
        vol = float((V0[: sel.samples] < min(clean, 1.0)).float().mean()) * self.volume_X
        return clean, vol

    def selection_boxes(self) -> list[Box | None]:
        """The boxes the selection attack searches: X itself (``None``), the pocket box and
        its images, and the witness boxes."""
        return [None, *self.su.pocket, *self.su.witness]

    def add_to_buffer(self, x: torch.Tensor) -> None:
        """Append ``x: [K, n]`` to D, keeping the newest ``buffer`` states."""
        self.buffer = torch.cat([self.buffer, x.float()])[-self.st.buffer :]

    def attacked_level(self, level: float) -> float:
        """``level`` lowered to the smallest V of the verifier's own attack
        (:func:`lyapverify.attack.find_counterexamples` with the stage's ``attack``) at that
        level over the boxes of :meth:`selection_boxes`, ``attack.rounds`` times; up to 1024
        counterexamples per box join D."""
        a = self.st.attack
        cond = UnrolledCondition(
            self.system,
            self.controller,
            self.V,
            self.M,
            self.sigma,
            self.su.alpha,
            self.lo,
            self.up,
        )
        for r in range(a.rounds):
            if not math.isfinite(level):
                break
            found = []
            for box in self.selection_boxes():
                ce = find_counterexamples(
                    cond,
                    *(box or (None, None)),
                    rho=level,
                    origin_box=self.su.origin_box,
                    seed=r,
                    n_starts=a.starts,
                    steps=a.steps,
                    face_starts=a.face_starts,
                )
                found.append(ce.x[:1024].float())
            x = torch.cat(found)
            if len(x) == 0:
                break
            self.add_to_buffer(x)
            with torch.no_grad():
                level = min(level, float(self.V(x)[:, 0].min()))
        return level

    # -- training ----------------------------------------------------------------------
    def loss(self, lam: float) -> torch.Tensor:
        """The step's loss (module docstring); PGD violators join D every ``pgd.every``."""
        st = self.st
        xb = self.uniform(st.batch)
        if len(self.buffer):
            pick = torch.randint(0, len(self.buffer), (st.batch,), generator=self.g)
            xb = torch.cat([xb, self.buffer[pick]])
        l_stab = st.stability_weight * self.stability(xb).mean()
        l_vol = size_loss(self.V(self.uniform(st.volume_samples))[:, 0], 1.0, st.target)
        l_face = torch.relu(1.0 + st.face_delta - self.face_levels()).sum()
        return l_stab + lam * l_vol + st.local_weight * self.local() + st.face_weight * l_face

    def step(self, k: int, lam: float) -> None:
        """Optimisation step ``k``: the PGD refresh of D, then one Adam step."""
        if k % self.st.pgd.every == 0:
            xp = self.pgd(self.st.pgd.starts, self.st.pgd.steps)
            with torch.no_grad():
                hit = self.stability(xp) > 0
            self.add_to_buffer(xp[hit])
        loss = self.loss(lam)
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        self.opt.step()
        self.sched.step()

    def train(
        self,
        deadline: float = math.inf,
        report: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Run the stage's ``steps``; returns the kept pair (``controller``, ``lyapunov`` state
        dicts, ``None`` if no selection passed ``select_from``), its ``step``, ``clean_level``,
        ``face_level``, ``volume``, and the ``log`` of every selection. Past ``deadline``
        (``time.monotonic``) the stage stops after its next selection (``stopped``)."""
        st, lam = self.st, self.st.volume_weight
        best: dict[str, Any] = {"volume": -1.0, "controller": None, "lyapunov": None}
        t0, log, stopped = time.perf_counter(), [], False
        for k in range(st.steps):
            self.step(k, lam)
            if k % st.select.every != 0 and k != st.steps - 1:
                continue
            clean, vol = self.evaluate()
            lam = lam * st.lambda_growth if clean >= 1.0 else lam / 2
            row = {
                "step": k,
                "clean_level": clean,
                "face_level": float(self.face_levels().detach().min()),
                "volume": vol,
                "seconds": time.perf_counter() - t0,
            }
            log.append(row)
            if vol > best["volume"] and (k >= st.select_from or k == st.steps - 1):
                best = {**row, "controller": _copy(self.controller), "lyapunov": _copy(self.V)}
            if report is not None:
                report({**row, "best_volume": best["volume"]})
            if time.monotonic() > deadline:
                stopped = True
                break
        return {**best, "log": log, "train_seconds": time.perf_counter() - t0, "stopped": stopped}


def _copy(mod: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in mod.state_dict().items()}
