#!/usr/bin/env python3
"""Train the 2D quadrotor's controller (one hidden layer of 8, LeakyReLU) and quadratic
certificate by PGD falsification with an explicit volume target; write the pair to
``models/quadrotor2d_M<M>/`` and the spec that verifies it to ``specs/quadrotor2d_M<M>.yaml``.

The recipe (docs/synthesis.md, "2D quadrotor"), every step of ``--steps``:

- **init**: the LQR reference pair of ``--lqr-spec`` (default ``specs/quadrotor2d_lqr_M1.yaml``;
  ``specs/quadrotor2d_yang_lqr_M1.yaml`` for Yang et al.'s plant): gain K, V = x^T P x scaled so
  that its proven level is 1. That spec's ``system.params`` are the plant trained on, and are
  written into the verify spec. The controller holds ``u* - K x`` in two biased
  LeakyReLU pairs ``(leaky(-Kx + c) - leaky(Kx + c)) / 2`` with ``c = bias * max_X |K x|``, so
  that it is exactly linear over X at the start and its kinks sit far from x*; the other 4
  units start near zero.
- **stability** (eq:stability_loss with margins): ``relu(min(1 + delta - V(x),
  relu(F(x)) + relu(e(x) + exit_margin)))`` on uniform states and the PGD buffer, with F the
  M-step decrease at training alpha and ``e`` the largest exit of ``x_{k+1..k+M}`` from X in
  units of X's half widths (signed: negative inside). Training at level ``1 + delta`` and
  ``exit_margin`` inside X leave the verifier room at level ``--rho`` <= 1.
- **PGD**: every 10 steps, sign-gradient ascent from uniform starts on ``min(L - V,
  max(F / V, 10 e))``, with a level L per start uniform in ``[0.3, 1 + delta]`` (a search
  at one level settles on violators with V just below it); the signed exit gives a
  gradient towards the faces of X. Violators join the buffer.
- **faces**: ``relu(1 + face_delta - face level)`` for the rows that no control reaches
  (``x+_j = x_j + dt v_j``: x, z, theta), whose exact exit level :func:`face_level` gives in
  closed form; their violators are slivers along X's faces that PGD misses.
- **volume**: :func:`lyapverify.synthesis.losses.size_loss` with target ``--target`` at level
  1, weighted by ``lambda``; every 100 steps ``lambda`` grows x1.3 (``--lambda-growth``)
  while the sampled condition holds up to level 1 and halves when it does not.
- **local**: the linearisation at x* keeps a contraction rate 0.02
  (``relu(eig(C^-1 G C^-T))``, the ``train.local`` linear loss).
- **other starts**: ``--init SPEC`` starts from a trained quadrotor pair instead (its
  controller and V; ``--lyapunov FILE`` replaces V, ``--lyapunov-scale c`` starts from c V),
  e.g. an M = 3 run from the certified M = 1 pair; ``--freeze-lyapunov`` trains the controller
  alone for that V.
- **guard**: ``--guard-margin m`` puts the theta_dot rate guard (``nets.RateGuard``) on the
  controller for training and into the written spec; the guard of an ``--init`` spec is not
  carried over without it.
- **selection**: every 100 steps, 400k uniform states and a 16384-start PGD give a sampled
  clean level, capped by the face levels and lowered by the verifier's own attack
  (:meth:`Trainer.attacked_level`: ``--attack-starts`` x ``--attack-steps``, and with
  ``--pocket-boxes`` also inside the boxes of ``POCKETS``, where the trained pairs fail
  first, and inside the witness boxes below; its counterexamples join the buffer); the pair
  with the largest volume below min(clean level, 1) is kept, and ``lambda`` follows that level.
  ``--select-from N`` keeps no pair before step N (a warm start's own pair can pass the sampled
  check for another M and would be kept).
- **the verifier's witnesses** (the loop's "add its counterexamples to D"): ``--witness
  REPORT`` (repeatable) reads the counterexample of a ``falsified`` verify report; a box of
  ``--witness-width`` x X's half widths around it and around its mirror image
  (:data:`MIRROR`) gets a share ``--witness-starts`` of every training PGD's starts and is
  searched by the selection attack. The verifier's failures sit in pockets (F ~ 1e-6 there)
  that a search over all of X rarely enters.

Seeded and single-threaded by default, so a run repeats exactly on the same machine.

usage: python tools/train_quadrotor2d.py [--M 1] [--steps 8000] [--rho 0.8] [--seed 0]
       [--lqr-spec SPEC] [--init SPEC [--lyapunov-scale C] [--freeze-lyapunov]]
       [--select-from N] [--lambda-growth G] [--witness REPORT ...]
       then: lyapverify run specs/quadrotor2d_M1.yaml
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify import nets  # noqa: E402
from lyapverify.attack import find_counterexamples  # noqa: E402
from lyapverify.certificate import closed_loop_step  # noqa: E402
from lyapverify.errors import UserError  # noqa: E402
from lyapverify.problem import problem_from_spec  # noqa: E402
from lyapverify.spec import load_spec  # noqa: E402
from lyapverify.synthesis.losses import linearised_excess, size_loss  # noqa: E402
from lyapverify.synthesis.models import linearise  # noqa: E402
from lyapverify.synthesis.runner import export_models  # noqa: E402
from lyapverify.systems import system_class  # noqa: E402
from lyapverify.unroll import UnrolledCondition  # noqa: E402

sys.path.insert(0, str(REPO / "tools"))
from make_quadrotor2d_lqr import system_line  # noqa: E402  (the spec's system: line)

SIGMA = {1: [1.0], 2: [0.4, 1.6], 3: [0.3, 1.5, 1.2]}  # the paper's sigma (Remark 6.3)
# Where every trained pair since stop 12 failed first (docs/synthesis.md): theta ~ 0.8,
# z_dot ~ -1.2, theta_dot ~ -2.9, and its mirror image (:func:`mirror_box`); state index ->
# range, the other coordinates over all of X. A search over X misses these pockets.
POCKETS = {2: (0.5, 1.1), 4: (-2.0, -0.5), 5: (-3.0, -2.5)}
# the plant's mirror x -> -x (u1 <-> u2): x, theta, x_dot and theta_dot change sign
MIRROR = torch.tensor([-1.0, 1.0, -1.0, -1.0, 1.0, -1.0])
VOLUME_X = 1.5 * 1.5 * math.pi * 8 * 8 * 6  # |X| of the quadrotor, ~2714.3


def biased_pair_controller(
    system, K: torch.Tensor, hidden: int, bias: float, g=None
) -> nets.Controller:
    """``sat(u* - K x)`` exactly over X, held by biased LeakyReLU pairs (units 0..2m-1);
    the other units' small random weights come from ``g`` (default: torch's global RNG)."""
    m, n = K.shape
    if hidden < 2 * m:
        raise ValueError(f"hidden width must be at least {2 * m}")
    net = nets.MLP(n, [hidden], m, "leaky_relu", 0.01)
    ctrl = nets.Controller(net, system.x_eq, system.u_eq, system.u_lower, system.u_upper)
    hw = torch.maximum(
        (system.domain_upper - system.x_eq).abs(), (system.domain_lower - system.x_eq).abs()
    )
    c = bias * (K.abs() @ hw.reshape(-1).to(K.dtype))  # [m]: |K x| < c on X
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
    ctrl: nets.Controller, system, K: torch.Tensor, j: int, units: tuple[int, int], margin: float
) -> None:
    """Two LeakyReLU units that clip the linear closed loop's next state ``x+_j = c x`` into
    ``[lo_j + margin, up_j - margin]`` of X (a rate limit): ``u += B_j^+ (relu(-c x - b) -
    relu(c x - b))`` with ``B_j^+ = B_j^T / |B_j|^2`` (B, c of the linearisation at x*)."""
    A, B = (torch.as_tensor(t, dtype=torch.float32) for t in linearise(system))
    c = (A - B @ K)[j]  # [n]: x+_j of the linear loop (exact when x+_j is linear in u)
    lo = float(system.domain_lower.reshape(-1)[j]) + margin
    up = float(system.domain_upper.reshape(-1)[j]) - margin
    pinv = B[j] / (B[j] @ B[j])  # [m]
    a, b = units
    with torch.no_grad():
        lin1, lin2 = ctrl.net.layers[0], ctrl.net.layers[2]
        lin1.weight[a], lin1.bias[a] = c, -up  # relu(c x - up): the excess above up
        lin1.weight[b], lin1.bias[b] = -c, lo  # relu(lo - c x): the shortfall below lo
        lin2.weight[:, a], lin2.weight[:, b] = -pinv, pinv


def uncontrolled_rows(system, samples: int = 256) -> list[tuple[int, int, float]]:
    """``(j, v, k)`` for each next-state row that is exactly ``x_j + k x_v`` for all x, u
    (the quadrotor's x, z, theta: Euler steps of the positions), checked on random states."""
    A, _ = linearise(system)
    g = torch.Generator().manual_seed(0)
    lo, up = system.domain_lower.reshape(-1).double(), system.domain_upper.reshape(-1).double()
    x = lo + (up - lo) * torch.rand(samples, lo.numel(), generator=g, dtype=torch.float64)
    ul, uu = system.u_lower.reshape(-1).double(), system.u_upper.reshape(-1).double()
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
    """``min {x^T Q x : x_j + k x_v >= h, x_j <= h}`` (x* = 0; X's other faces ignored, so a
    lower bound on the level at which ``x+_j = x_j + k x_v`` leaves ``x_j <= h``). If the
    minimiser over the half-space has ``x_j <= h`` it is ``h^2 / (a^T Q^-1 a)``; else it lies
    on the face ``x_j = h`` with ``k x_v >= 0``: the 2x2 Schur complement S of (j, v)."""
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


def mirror_box(lo: torch.Tensor, up: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The image ``(lo, up)`` (each ``[6]``) of a box under :data:`MIRROR`."""
    a, b = lo * MIRROR, up * MIRROR
    return torch.minimum(a, b), torch.maximum(a, b)


def witness_boxes(
    points: torch.Tensor, lo: torch.Tensor, up: torch.Tensor, width: float
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Boxes ``(lo, up)``, each ``[6]``, of ``width`` x X's half widths around each of
    ``points: [W, 6]``, clipped to X, and their mirror images (X is symmetric): ``2 W``
    boxes."""
    half = (up - lo) / 2 * width
    boxes = []
    for x in points:
        box = (torch.maximum(x - half, lo), torch.minimum(x + half, up))
        boxes += [box, mirror_box(*box)]
    return boxes


class Trainer:
    """Controller, V, the PGD buffer and the training terms (shapes: ``x: [B, 6]``)."""

    def __init__(
        self,
        args: argparse.Namespace,
        init=None,
        lyapunov: dict | None = None,
        ref: dict | None = None,
        witnesses: torch.Tensor | None = None,
    ):
        """``init``: a problem whose controller and V start the run; ``lyapunov``: a quadratic
        V's state dict that replaces V; ``ref``: the parsed ``--lqr-spec`` (read here when
        None; see :func:`load_starts`); ``witnesses: [W, 6]``: the verifier's counterexamples
        (:func:`load_witnesses`), whose boxes the PGD and the selection attack search."""
        self.a = args
        self.M, self.sigma = args.M, SIGMA[args.M]
        self.g = torch.Generator().manual_seed(args.seed)
        torch.manual_seed(args.seed)
        if ref is None:
            ref = yaml.safe_load(args.lqr_spec.read_text())
        self.system = system_class("quadrotor2d")(plant_params(ref))
        self.lo = self.system.domain_lower.reshape(-1).float()
        self.up = self.system.domain_upper.reshape(-1).float()
        self.hw = (self.up - self.lo) / 2
        K = torch.tensor(ref["controller"]["K"], dtype=torch.float32)
        P = (torch.tensor(ref["lyapunov"]["P"], dtype=torch.float32) / float(ref["rho"])).double()
        self.controller = biased_pair_controller(self.system, K, args.hidden, args.bias)
        for k, name in enumerate(args.clip):
            j = list(self.system.state_names).index(name)
            add_clip_units(
                self.controller, self.system, K, j, (4 + 2 * k, 5 + 2 * k), args.clip_margin
            )
        if args.guard_margin is not None:  # theta_dot's next value held inside X by the guard
            guard = nets.rate_guard(self.system, "theta_dot", args.guard_margin)
            self.controller.set_guard(guard)
        self.V = nets.QuadraticLyapunov.from_matrix(P.numpy(), self.system.x_eq, eps=0.0)
        self.V.eps.fill_(1e-3 * float(torch.linalg.eigvalsh(P).min()))
        if init is not None:  # a trained pair instead of the LQR reference
            self.controller.load_state_dict(init.controller.state_dict())
            self.V.load_state_dict(init.lyapunov.state_dict())
        if lyapunov is not None:  # a given V (level 1 = the training level)
            self.V.load_state_dict(lyapunov)
        if args.lyapunov_scale != 1.0:  # V -> c V: the start's level 1/c becomes level 1
            with torch.no_grad():
                self.V.R.mul_(args.lyapunov_scale**0.5)
                self.V.eps.mul_(args.lyapunov_scale)
        self.lyapunov, self.lower, self.upper = self.V, self.lo, self.up  # for export_models
        self.params = [*self.controller.parameters()]
        if not args.freeze_lyapunov:
            self.params.append(self.V.R)
        self.opt = torch.optim.Adam(self.params, lr=args.lr)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, args.lr_decay_every, args.lr_decay)
        self.buffer = torch.zeros(0, 6)
        self.faces = uncontrolled_rows(self.system)  # [(j, v, k)]: x+_j = x_j + k x_v
        points = torch.zeros(0, 6) if witnesses is None else witnesses.float()
        self.witness_boxes = witness_boxes(points, self.lo, self.up, args.witness_width)

    def uniform(self, k: int) -> torch.Tensor:
        return self.lo + (self.up - self.lo) * torch.rand(k, 6, generator=self.g)

    def terms(self, x: torch.Tensor, alpha: float):
        """``(V(x), F(x), e(x))``, each ``[B]``: eq:verifier_condition's F with weights sigma
        and ``alpha``; ``e`` the largest signed exit of ``x_{k+1..k+M}`` (half widths)."""
        V0 = self.V(x)[:, 0]
        xi, w, e = x, 0.0, None
        for i in range(self.M):
            xi = closed_loop_step(self.system, self.controller, xi)
            w = w + self.sigma[i] / self.M * self.V(xi)[:, 0]
            ei = torch.maximum((xi - self.up) / self.hw, (self.lo - xi) / self.hw).amax(1)
            e = ei if e is None else torch.maximum(e, ei)
        return V0, w - (1 - alpha) * V0, e

    def stability(self, x: torch.Tensor) -> torch.Tensor:
        """eq:stability_loss with the level margin ``delta`` and the exit margin: ``[B]``."""
        V0, F, e = self.terms(x, self.a.alpha_train)
        viol = torch.relu(F) + torch.relu(e + self.a.exit_margin)
        return torch.relu(torch.minimum(1.0 + self.a.delta - V0, viol))

    def pgd(self, k: int, steps: int) -> torch.Tensor:
        """``[k, 6]`` states after sign-gradient ascent on the signed violation below a level
        per start: ``1 + delta`` for all (``--pgd-levels top``), or uniform in ``[0.3, 1 +
        delta]`` (``spread``), so that violations well below the top level are sought too
        (a search at the top level alone settles on violators with V near it)."""
        x = self.uniform(k)
        n = int(k * self.a.witness_starts) if self.witness_boxes else 0
        if n:  # a share of the starts inside the witness boxes
            lo = torch.stack([b[0] for b in self.witness_boxes])  # [2W, 6]
            up = torch.stack([b[1] for b in self.witness_boxes])
            i = torch.randint(0, len(lo), (n,), generator=self.g)
            x[:n] = lo[i] + (up[i] - lo[i]) * torch.rand(n, 6, generator=self.g)
        top = 1.0 + self.a.delta
        if self.a.pgd_levels == "spread":
            level = 0.3 + (top - 0.3) * torch.rand(k, generator=self.g)
        else:
            level = torch.full((k,), top)
        for j in range(steps):
            x.requires_grad_(True)
            V0, F, e = self.terms(x, 0.001)
            obj = torch.minimum(level - V0, torch.maximum(F / V0.clamp_min(1e-4), 10 * e))
            (gr,) = torch.autograd.grad(obj.sum(), x)
            step = 0.05 * (1 - j / steps) + 0.002
            x = torch.minimum(
                torch.maximum(x.detach() + step * (self.up - self.lo) * gr.sign(), self.lo), self.up
            )
        return x.detach()

    def face_levels(self) -> torch.Tensor:
        """``[J]``: for each row with ``x+_j = x_j + k x_v`` (no control), the smallest V at
        which x+_j leaves X from inside X (see :func:`face_level`). The violating states
        form a sliver along X's face that PGD rarely hits."""
        if not self.faces:  # e.g. a midpoint position step: every row depends on u
            return torch.full((1,), math.inf)
        Q = self.V.Q()
        h = torch.minimum(self.up, -self.lo)
        return torch.stack([face_level(Q, j, v, k, h[j]) for j, v, k in self.faces])

    def local(self) -> torch.Tensor:
        """``sum relu(eig(C^-1 G C^-T))`` at x* for contraction 0.02 (``train.local`` linear)."""
        x0 = self.system.x_eq.reshape(1, -1).float()
        A = torch.autograd.functional.jacobian(
            lambda z: closed_loop_step(self.system, self.controller, z), x0, create_graph=True
        ).reshape(6, 6)
        return linearised_excess(A[None], self.V.Q(), self.sigma, 0.02)[0]

    def evaluate(self, n: int = 400_000) -> tuple[float, float]:
        """``(clean level, |X| x fraction with V < min(level, 1))`` at alpha 0.001. The level
        is sampled (uniform states and PGD); with ``--level exact`` it is also capped by the
        exact face levels of :meth:`face_levels`, whose slivers sampling misses, and lowered
        by :meth:`attacked_level`."""
        xu = self.uniform(n)
        xs = torch.cat([xu, self.pgd(16384, 60)])
        with torch.no_grad():
            V0, F, e = self.terms(xs, 0.001)
            far = (xs.abs() / self.hw).amax(1) > 0.01  # outside the origin box
            bad = ((F > 0) | (e > 0)) & far
            clean = float(V0[bad].min()) if bool(bad.any()) else math.inf
            if self.a.level == "exact":  # the face slivers' exact level bounds it too
                clean = min(clean, float(self.face_levels().min()))
        if self.a.level == "exact":
            clean = self.attacked_level(min(clean, 1.0 + self.a.delta))
        vol = float((V0[:n] < min(clean, 1.0)).float().mean()) * VOLUME_X
        return clean, vol

    def selection_boxes(self) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
        """The boxes the selection attack searches: X itself (``None``), and with
        ``--pocket-boxes`` the two mirror boxes of :data:`POCKETS`, and the witness boxes."""
        boxes: list = [None]
        if self.a.pocket_boxes:
            lo, up = self.lo.clone(), self.up.clone()
            for j, (a, b) in POCKETS.items():
                lo[j], up[j] = a, b
            boxes += [(lo, up), mirror_box(lo, up)]
        return boxes + self.witness_boxes

    def attacked_level(self, level: float, rounds: int = 2) -> float:
        """``level`` lowered to the smallest V of the verifier's own attack
        (:func:`lyapverify.attack.find_counterexamples`, ``--attack-starts`` x
        ``--attack-steps``, default 4096 x 50 as the verifier runs it before its search, a
        share ``--attack-face-starts`` of them on X's faces) at that level, over X and the
        boxes of :meth:`selection_boxes`, ``rounds`` times; its counterexamples join the
        buffer."""
        cond = UnrolledCondition(
            self.system, self.controller, self.V, self.M, self.sigma, 0.001, self.lo, self.up
        )
        for r in range(rounds):
            if not math.isfinite(level):
                break
            found = []
            for box in self.selection_boxes():
                ce = find_counterexamples(
                    cond,
                    *(box or (None, None)),
                    rho=level,
                    origin_box=0.01,
                    seed=r,
                    n_starts=self.a.attack_starts,
                    steps=self.a.attack_steps,
                    face_starts=self.a.attack_face_starts,
                )
                found.append(ce.x[:1024].float())
            x = torch.cat(found)
            if len(x) == 0:
                break
            self.buffer = torch.cat([self.buffer, x])[-60000:]  # into D
            with torch.no_grad():
                level = min(level, float(self.V(x)[:, 0].min()))
        return level

    def train(self) -> dict:
        a, lam = self.a, self.a.volume_weight
        best: dict = {"volume": -1.0}
        t0 = time.perf_counter()
        log = []
        for step in range(a.steps):
            if step % 10 == 0:
                xp = self.pgd(4096, 20)
                with torch.no_grad():
                    hit = self.stability(xp) > 0
                self.buffer = torch.cat([self.buffer, xp[hit]])[-60000:]
            xb = self.uniform(4096)
            if len(self.buffer):
                pick = torch.randint(0, len(self.buffer), (4096,), generator=self.g)
                xb = torch.cat([xb, self.buffer[pick]])
            l_stab = a.stability_weight * self.stability(xb).mean()
            l_vol = size_loss(self.V(self.uniform(16384))[:, 0], 1.0, a.target)
            l_face = torch.relu(1.0 + a.face_delta - self.face_levels()).sum()
            loss = l_stab + lam * l_vol + a.local_weight * self.local() + a.face_weight * l_face
            self.opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
            self.opt.step()
            self.sched.step()
            if step % 100 == 0 or step == a.steps - 1:
                clean, vol = self.evaluate()
                lam = lam * a.lambda_growth if clean >= 1.0 else lam / 2
                face = float(self.face_levels().detach().min())
                row = {
                    "step": step,
                    "clean_level": clean,
                    "face_level": face,
                    "volume": vol,
                    "seconds": time.perf_counter() - t0,
                }
                log.append(row)
                if vol > best["volume"] and (step >= a.select_from or step == a.steps - 1):
                    best = {**row, "controller": _copy(self.controller), "lyapunov": _copy(self.V)}
                if not a.quiet:
                    print(
                        f"step {step}: clean level {clean:.3f} (faces {face:.3f}), sampled volume {vol:.1f}, "
                        f"best {best['volume']:.1f}, {row['seconds']:.0f} s",
                        flush=True,
                    )
        best["log"], best["train_seconds"] = log, time.perf_counter() - t0
        return best


def _copy(mod: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in mod.state_dict().items()}


def command_line(a: argparse.Namespace) -> str:
    """The arguments that differ from the defaults (``--models``/``--spec`` left out)."""
    ref = vars(parser().parse_args([]))
    parts = []
    for k, v in vars(a).items():
        if k in ("models", "spec", "quiet") or v == ref[k]:
            continue
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):  # a store_true flag: its name alone
            parts.append(flag)
        else:
            parts.append(
                f"{flag} {' '.join(map(str, v))}" if isinstance(v, list) else f"{flag} {v}"
            )
    return " ".join(["python tools/train_quadrotor2d.py", *parts])


def json_args(a: argparse.Namespace) -> dict:
    """The arguments as JSON data: paths (alone or in lists, e.g. ``--witness``) as strings."""

    def plain(v):
        if isinstance(v, list):
            return [plain(x) for x in v]
        return str(v) if isinstance(v, Path) else v

    return {k: plain(v) for k, v in vars(a).items()}


def plant_params(ref: dict) -> dict:
    """The ``system.params`` of an LQR reference spec (the plant the trainer uses)."""
    return dict((ref.get("system") or {}).get("params") or {})


def spec_text(
    M: int,
    rho: float,
    hidden: int,
    note: str,
    command: str,
    guard: float | None = None,
    params: dict | None = None,
) -> str:
    g = "" if guard is None else f", guard: {{state: theta_dot, margin: {guard}}}"
    return (
        f"# 2D quadrotor, trained pair (M = {M}): controller one hidden layer of {hidden} "
        "(LeakyReLU), V = x^T P x.\n"
        f"# Written by `{command}` ({note});\n"
        "# proven with the exact-V bounds (docs/synthesis.md, 2D quadrotor).\n"
        "task: verify\n"
        f"{system_line(params or {})}"
        f"controller: {{state_dict: ../models/quadrotor2d_M{M}/controller.pt, hidden: [{hidden}], "
        f"activation: leaky_relu{g}}}\n"
        f"lyapunov: {{type: quadratic, state_dict: ../models/quadrotor2d_M{M}/lyapunov.pt}}\n"
        f"condition: {{M: {M}, sigma: {SIGMA[M]}, alpha: 0.001, origin_box: 0.01, tolerance: 0.0}}\n"
        f"rho: {rho}\n"
        "verifier: {method: crown, timeout: 3600}\n"
        "roa: {samples: 1000000, trials: 10}\n"
        "seed: 0\n"
    )


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--M", type=int, default=1, choices=(1, 2, 3))
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--rho", type=float, default=0.8, help="level written into the verify spec")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=8)
    ap.add_argument("--bias", type=float, default=1.0, help="pair bias, x max_X |K x|")
    ap.add_argument(
        "--clip",
        nargs="*",
        default=["theta_dot"],
        help="state names whose next value the free units start clipping into X (e.g. theta_dot)",
    )
    ap.add_argument("--clip-margin", type=float, default=0.1)
    ap.add_argument(
        "--guard-margin",
        type=float,
        default=None,
        help="add a theta_dot rate guard (nets.RateGuard) holding theta_dot+ this far inside X",
    )
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--lr-decay", type=float, default=0.7, help="x lr every --lr-decay-every")
    ap.add_argument("--lr-decay-every", type=int, default=1000)
    ap.add_argument("--target", type=float, default=0.12, help="volume target, fraction of X")
    ap.add_argument("--volume-weight", type=float, default=0.01, help="initial lambda")
    ap.add_argument(
        "--lambda-growth", type=float, default=1.3, help="x lambda per 100 steps while clean"
    )
    ap.add_argument("--stability-weight", type=float, default=10.0)
    ap.add_argument("--local-weight", type=float, default=100.0)
    ap.add_argument(
        "--face-weight", type=float, default=10.0, help="exact face exits (x, z, theta)"
    )
    ap.add_argument("--delta", type=float, default=0.2, help="training level 1 + delta")
    ap.add_argument("--face-delta", type=float, default=0.05, help="face levels held at 1 + this")
    ap.add_argument(
        "--level",
        choices=("sampled", "exact"),
        default="exact",
        help="clean level for selection and lambda: sampled, or also capped by the face levels "
        "and the verifier's attack",
    )
    ap.add_argument("--exit-margin", type=float, default=0.01, help="half widths of X")
    ap.add_argument(
        "--pgd-levels",
        choices=("top", "spread"),
        default="spread",
        help="PGD level per start: 1 + delta, or uniform in [0.3, 1 + delta]",
    )
    ap.add_argument(
        "--attack-starts", type=int, default=4096, help="starts of the selection attack"
    )
    ap.add_argument("--attack-steps", type=int, default=50, help="steps of the selection attack")
    ap.add_argument(
        "--pocket-boxes",
        action="store_true",
        help="the selection attack also searches the POCKETS boxes (their violators join D)",
    )
    ap.add_argument(
        "--attack-face-starts",
        type=float,
        default=0.125,
        help="share of the selection attack's starts on X's faces (as the verifier's)",
    )
    ap.add_argument("--alpha-train", type=float, default=0.01)
    ap.add_argument(
        "--init",
        type=Path,
        default=None,
        help="verify spec of a quadrotor pair (same --hidden) to start from instead of the LQR pair",
    )
    ap.add_argument(
        "--lyapunov",
        type=Path,
        default=None,
        help="lyapunov.pt of a quadratic V (level 1 = the training level) to start from",
    )
    ap.add_argument(
        "--lyapunov-scale",
        type=float,
        default=1.0,
        help="multiply the starting V by this (its level 1/c becomes the training level 1)",
    )
    ap.add_argument(
        "--freeze-lyapunov",
        action="store_true",
        help="train the controller only, for the V of --init or --lyapunov",
    )
    ap.add_argument(
        "--lqr-spec",
        type=Path,
        default=REPO / "specs" / "quadrotor2d_lqr_M1.yaml",
        help="the LQR reference pair (K, P, rho) that starts the run; its system.params are the plant",
    )
    ap.add_argument(
        "--select-from",
        type=int,
        default=0,
        help="keep no pair before this step (a warm start's own pair may pass the sampled check)",
    )
    ap.add_argument(
        "--witness",
        type=Path,
        action="extend",
        nargs="+",
        default=[],
        help="a falsified verify report (lyapverify run --json) whose counterexample's box "
        "the PGD and the selection attack search (repeatable)",
    )
    ap.add_argument(
        "--witness-width", type=float, default=0.05, help="witness box, x X's half widths"
    )
    ap.add_argument(
        "--witness-starts",
        type=float,
        default=0.25,
        help="share of the training PGD's starts inside the witness boxes",
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--models", type=Path, default=None, help="default models/quadrotor2d_M<M>")
    ap.add_argument("--spec", type=Path, default=None, help="default specs/quadrotor2d_M<M>.yaml")
    ap.add_argument("--quiet", action="store_true")
    return ap


def load_starts(ap: argparse.ArgumentParser, a: argparse.Namespace) -> tuple:
    """``(problem of --init or None, state dict of --lyapunov or None, parsed --lqr-spec)``,
    checked against the trainer's shapes and plant; a bad file is one ``ap.error`` line (exit
    2) before any work."""
    if not a.lyapunov_scale > 0:
        ap.error(f"--lyapunov-scale: expected a positive factor, got {a.lyapunov_scale}")
    if a.freeze_lyapunov and a.init is None and a.lyapunov is None:
        ap.error("--freeze-lyapunov: needs --init or --lyapunov (the V to keep)")
    init = sd = None
    try:
        ref = yaml.safe_load(a.lqr_spec.read_text())
        plant = system_class("quadrotor2d")(plant_params(ref)).params
        float(ref["rho"]), ref["controller"]["K"], ref["lyapunov"]["P"]
    except (UserError, OSError, ValueError, TypeError, KeyError, yaml.YAMLError) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0]
        ap.error(f"--lqr-spec {a.lqr_spec}: not a quadrotor LQR reference spec ({why})")
    path = a.init
    if path is not None:
        try:
            p = problem_from_spec(load_spec(path).model)
        except (UserError, OSError, ValueError) as e:
            ap.error(f"--init {path}: {e}")
        if p.system.name != "quadrotor2d" or not isinstance(p.lyapunov, nets.QuadraticLyapunov):
            ap.error(f"--init {path}: expected a quadrotor2d pair with a quadratic V")
        changed = sorted(k for k, v in p.system.params.items() if plant.get(k) != v)
        if changed:  # the trainer's plant is the LQR reference spec's
            ap.error(
                f"--init {path}: system.params.{changed[0]} differs from the plant of --lqr-spec"
            )
        first = p.controller.net.layers[0].weight.shape[0]
        if len(p.controller.net.layers) != 3 or first != a.hidden:
            ap.error(f"--init {path}: controller.hidden must be [{a.hidden}] (--hidden)")
        init = p
    path = a.lyapunov
    if path is not None:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
            ok = isinstance(sd, dict) and tuple(sd["R"].shape)[1:] == (6,)
        except Exception as e:  # torch.load raises many kinds for a file that is not its own
            ap.error(f"--lyapunov {path}: not a quadratic V state dict ({type(e).__name__})")
        if not ok or "eps" not in sd:
            ap.error(f"--lyapunov {path}: expected a state dict with R: [r, 6] and eps")
        sd = {k: v.float() for k, v in sd.items()}
    return init, sd, ref


def load_witnesses(ap: argparse.ArgumentParser, a: argparse.Namespace, ref: dict) -> torch.Tensor:
    """``[W, 6]``: the counterexamples of the ``--witness`` reports, checked against X of the
    plant of ``ref`` (the parsed ``--lqr-spec``); a file that is not a falsified verify report
    with a state in X is one ``ap.error`` line (exit 2)."""
    if not 0.0 < a.witness_width <= 1.0:
        ap.error(f"--witness-width: expected a share in (0, 1], got {a.witness_width}")
    if not 0.0 <= a.witness_starts <= 1.0:
        ap.error(f"--witness-starts: expected a share in [0, 1], got {a.witness_starts}")
    system = system_class("quadrotor2d")(plant_params(ref))
    lo, up = system.domain_lower.reshape(-1), system.domain_upper.reshape(-1)
    points = []
    for path in a.witness:
        try:
            x = torch.tensor(
                json.loads(path.read_text())["counterexample"]["x"], dtype=torch.float64
            )
            ok = x.shape == (6,) and bool(((lo <= x) & (x <= up)).all())
        except (OSError, ValueError, TypeError, KeyError, RuntimeError) as e:
            why = (str(e).splitlines() or [type(e).__name__])[0]
            ap.error(f"--witness {path}: not a falsified verify report ({why})")
        if not ok:
            ap.error(f"--witness {path}: counterexample.x is not a state in X (6 values)")
        points.append(x)
    return torch.stack(points) if points else torch.zeros(0, 6, dtype=torch.float64)


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    names = system_class("quadrotor2d").state_names
    bad = [c for c in a.clip if c not in names]
    if bad:  # one line, exit 2, before any work
        ap.error(f"--clip: unknown state {bad[0]!r}; expected one of {', '.join(names)}")
    if not 0.0 <= a.attack_face_starts <= 1.0:
        ap.error(f"--attack-face-starts: expected a share in [0, 1], got {a.attack_face_starts}")
    for flag, v in (("--attack-starts", a.attack_starts), ("--attack-steps", a.attack_steps)):
        if v < 1:
            ap.error(f"{flag}: expected a positive count, got {v}")
    if a.guard_margin is not None and not 0 <= a.guard_margin < 3.0:
        ap.error(
            f"--guard-margin: expected a margin in [0, 3) (theta_dot's half range), got {a.guard_margin}"
        )
    init, lyapunov, ref = load_starts(ap, a)
    witnesses = load_witnesses(ap, a, ref)
    torch.set_num_threads(a.threads)
    trainer = Trainer(a, init, lyapunov, ref, witnesses)
    best = trainer.train()
    out = a.models or REPO / "models" / f"quadrotor2d_M{a.M}"
    trainer.controller.load_state_dict(best.pop("controller"))
    trainer.V.load_state_dict(best.pop("lyapunov"))
    best["onnx_check"] = export_models(trainer, out)  # controller/lyapunov .pt and .onnx
    meta = {"args": json_args(a), **best}
    (out / "train.json").write_text(json.dumps(meta, indent=1))
    spec = a.spec or REPO / "specs" / f"quadrotor2d_M{a.M}.yaml"
    note = f"seed {a.seed}, {a.steps} steps, {best['train_seconds']:.0f} s"
    params = plant_params(ref)
    text = spec_text(a.M, a.rho, a.hidden, note, command_line(a), a.guard_margin, params)
    if a.models is not None:  # the spec points at the models written here
        text = text.replace(f"../models/quadrotor2d_M{a.M}", str(out.resolve()))
    spec.write_text(text)
    print(
        f"best at step {best['step']}: sampled clean level {best['clean_level']:.3f} (faces "
        f"{best['face_level']:.3f}), sampled "
        f"volume {best['volume']:.1f} of {VOLUME_X:.1f}; wrote {out} and {spec}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
