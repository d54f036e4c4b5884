#!/usr/bin/env python3
"""How far could ANY controller take a quadratic V? The oracle level of a verify spec
(M = 1, V = x^T P x, a plant with two controls that enter affinely: the 2D quadrotor).

    python tools/oracle_quadratic.py SPEC [SPEC ...] [--samples N] [--seed S] [--json OUT]
                                     [--attack ROUNDS STARTS STEPS]

For a state x the next state is affine in u: ``x+ = a(x) + B(x) u`` with ``a = f(x, 0)`` and
``B`` read off the plant's own ``step`` (checked affine on random controls). The best any
controller can do at x is the 2-D convex QP

    q*(x) = min { V(a + B u) : u_lower <= u <= u_upper, a + B u in X },

solved exactly over its polygon (interior, edge and vertex candidates, :func:`polygon_qp`).
A state is *oracle-bad* when the polygon is empty (every admissible u leaves X) or
``q*(x) > (1 - alpha) V(x)``: there eq:verifier_condition fails for every controller, the
spec's included. So no verifier can prove the spec's pair at a level above the smallest
V(x) of an oracle-bad x, whatever the controller. The tool reports, per spec:

- the exact *face levels* of the rows that no control reaches (``x+_j = x_j + k x_v``, the
  quadrotor's x, z, theta; ``face_level`` of ``lyapverify/synthesis/volume_pgd.py``);
- the smallest V of an oracle-bad state among ``--samples`` states (uniform in X, 30 % of them
  in a band of 2 % of a face's width), an upper bound of the oracle level up to sampling;
- the smallest V of an oracle-bad state that a sign-gradient search finds (``--attack``,
  :meth:`Oracle.attack`): the bad sets of trained V are thin, and sampling alone missed them
  by 4 % of the level on the M = 1 candidate (docs/synthesis.md);
- the sampled volume of {V < level} for each, and at the spec's rho.

The sampled and attacked levels are optimistic (a search may miss a thin bad set), the face
levels are exact; each is an upper bound of what any controller could prove.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify.attack import onto_faces  # noqa: E402
from lyapverify.errors import UserError  # noqa: E402
from lyapverify.problem import problem_from_spec  # noqa: E402
from lyapverify.spec import load_spec  # noqa: E402
from lyapverify.synthesis.volume_pgd import face_level, uncontrolled_rows  # noqa: E402


def affine_in_u(system, x: torch.Tensor, tol: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """``a: [B, n]``, ``Bu: [B, n, m]`` with ``step(x, u) = a + Bu u``; raises ValueError when
    the plant is not affine in u at these states (checked on random admissible controls)."""
    m = system.u_lower.numel()
    u0 = torch.zeros(x.shape[0], m, dtype=x.dtype)
    a = system.step(x, u0)
    cols = [system.step(x, u0 + torch.eye(m, dtype=x.dtype)[i]) - a for i in range(m)]
    Bu = torch.stack(cols, dim=2)
    lo, up = system.u_lower.reshape(-1).to(x.dtype), system.u_upper.reshape(-1).to(x.dtype)
    g = torch.Generator().manual_seed(0)
    u = lo + (up - lo) * torch.rand(x.shape[0], m, generator=g, dtype=x.dtype)
    err = (system.step(x, u) - a - (Bu @ u.unsqueeze(-1)).squeeze(-1)).abs().max()
    if float(err) > tol * (1.0 + float(a.abs().max())):
        raise ValueError(f"{system.name}: x+ is not affine in u (error {float(err):.2e})")
    return a, Bu


def halfplanes(a, Bu, u_lower, u_upper, x_lower, x_upper):
    """``N: [B, K, m]``, ``c: [B, K]`` with ``N u <= c``: the control box and ``x+ in X``.
    Rows of x+ that u does not reach have N = 0 (then c < 0 means they leave X)."""
    B, m = a.shape[0], Bu.shape[2]
    eye = torch.eye(m, dtype=a.dtype).expand(B, m, m)
    N = torch.cat([eye, -eye, Bu, -Bu], dim=1)
    c = torch.cat(
        [
            u_upper.expand(B, m),
            -u_lower.expand(B, m),
            x_upper.reshape(1, -1) - a,
            a - x_lower.reshape(1, -1),
        ],
        dim=1,
    )
    return N, c


def polygon_qp(H, g, c0, N, c, tol: float = 1e-9):
    """``min_w w^T H w + 2 g.w + c0`` s.t. ``N w <= c`` for 2-D ``w``, batched: ``H: [B, 2, 2]``
    (positive definite), ``g: [B, 2]``, ``c0: [B]``, ``N: [B, K, 2]``, ``c: [B, K]``.

    Returns ``(value [B], w [B, 2])``; value is +inf where the polygon is empty. The minimiser
    of a convex quadratic over a polygon is the unconstrained one when feasible, else it lies
    on an edge: on each constraint line the 1-D minimiser clamped to the interval the other
    constraints leave (empty intervals skipped)."""

    def q(w):
        return c0 + 2 * (g * w).sum(1) + torch.einsum("bi,bij,bj->b", w, H, w)

    def feasible(w):
        return (torch.einsum("bki,bi->bk", N, w) <= c + tol).all(1)

    w0 = -torch.linalg.solve(H, g)
    ok = feasible(w0)
    best = torch.where(ok, q(w0), torch.full_like(c0, math.inf))
    wbest = torch.where(ok[:, None], w0, torch.zeros_like(w0))
    K = N.shape[1]
    for i in range(K):
        ni, ci = N[:, i, :], c[:, i]
        nn2 = (ni * ni).sum(1)
        line = nn2 > 1e-24  # rows u does not reach have no edge
        p = ni * (ci / nn2.clamp_min(1e-300))[:, None]  # a point of the line
        e = torch.stack([-ni[:, 1], ni[:, 0]], 1)  # its direction
        eHe = torch.einsum("bi,bij,bj->b", e, H, e).clamp_min(1e-300)
        t = -(e * (torch.einsum("bij,bj->bi", H, p) + g)).sum(1) / eHe
        t_lo, t_hi = torch.full_like(t, -math.inf), torch.full_like(t, math.inf)
        for j in range(K):
            if j == i:
                continue
            ne = (N[:, j, :] * e).sum(1)
            r = c[:, j] - (N[:, j, :] * p).sum(1)
            up_, dn_ = ne > 1e-14, ne < -1e-14
            tb = r / torch.where(up_ | dn_, ne, torch.ones_like(ne))
            t_hi = torch.where(up_, torch.minimum(t_hi, tb), t_hi)
            t_lo = torch.where(dn_, torch.maximum(t_lo, tb), t_lo)
            parallel_out = ~up_ & ~dn_ & (r < -tol)
            t_lo = torch.where(parallel_out, torch.full_like(t_lo, math.inf), t_lo)
        edge = line & (t_lo <= t_hi + 1e-12)
        tc = torch.minimum(torch.maximum(t, t_lo), t_hi)
        w = p + torch.where(torch.isfinite(tc), tc, torch.zeros_like(tc))[:, None] * e
        v = q(w)
        better = edge & (v < best)
        best = torch.where(better, v, best)
        wbest = torch.where(better[:, None], w, wbest)
    return best, wbest


class Oracle:
    """The best admissible control per state for ``V = (x - x*)^T P (x - x*)`` (M = 1)."""

    def __init__(self, problem):
        p = problem.to(dtype=torch.float64)
        if p.M != 1:
            raise ValueError(f"condition.M: the oracle is one-step, got M = {p.M}")
        if not hasattr(p.lyapunov, "Q"):
            raise ValueError("lyapunov.type: the oracle needs a quadratic V")
        if p.system.u_lower.numel() != 2:
            raise ValueError(f"system: the oracle needs 2 controls, got {p.system.u_lower.numel()}")
        self.p, self.system = p, p.system
        self.P = p.lyapunov.Q().detach()
        self.x_eq = p.x_eq.reshape(1, -1).double()
        self.lower, self.upper = p.lower, p.upper
        self.u_lower = p.system.u_lower.reshape(-1).double()
        self.u_upper = p.system.u_upper.reshape(-1).double()

    def V(self, x: torch.Tensor) -> torch.Tensor:
        d = x - self.x_eq
        return (d * (d @ self.P)).sum(1)

    def best_next_V(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q* [B], u* [B, 2])``: the smallest V(x+) any admissible u keeping x+ in X gives."""
        a, Bu = affine_in_u(self.system, x)
        d = a - self.x_eq
        H = Bu.transpose(1, 2) @ self.P @ Bu
        g = torch.einsum("bni,bn->bi", Bu, d @ self.P)
        c0 = (d * (d @ self.P)).sum(1)
        N, c = halfplanes(a, Bu, self.u_lower, self.u_upper, self.lower, self.upper)
        return polygon_qp(H, g, c0, N, c)

    def bad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bad [B] bool, V [B])``: states outside the origin box where every controller fails
        eq:verifier_condition (``q* = inf`` or ``q* > (1 - alpha) V``)."""
        V = self.V(x)
        q, _ = self.best_next_V(x)
        hole = (x - self.x_eq).abs().max(1).values < self.p.origin_box
        return (~torch.isfinite(q) | (q > (1.0 - self.p.alpha) * V)) & ~hole, V

    def face_levels(self) -> dict[str, float]:
        """Exact exit levels of the rows no control reaches (both faces of each)."""
        names = self.p.state_names()
        out = {}
        for j, v, k in uncontrolled_rows(self.system):
            h_up = float(self.upper[j] - self.x_eq[0, j])
            h_lo = float(self.x_eq[0, j] - self.lower[j])
            lv = [
                face_level(self.P, j, v, k, torch.tensor(h, dtype=torch.float64))
                for h in (h_up, h_lo)
            ]
            out[names[j]] = min(float(x) for x in lv)
        return out

    def attack(
        self,
        k: int,
        steps: int,
        gen: torch.Generator,
        top: float,
        near: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``[k, n]`` states after sign-gradient ascent on ``min(L - V, q*/V - (1 - alpha))``
        from uniform starts, a level L per start uniform in ``[0.3 top, top]`` (a search at one
        level settles just below it); with ``near: [s, n]`` (bad states found before) half of
        the starts are those states moved by up to 1 % of X's widths, at levels up to their
        own V. The gradient holds u* fixed (the QP's envelope; the motion of the x+ in X
        constraints is ignored), so it is a heuristic direction: every state it returns is
        judged by the exact :meth:`bad`. States the polygon has no u for are bad already and
        stay where they are."""
        lo, up = self.lower.double(), self.upper.double()
        x = lo + (up - lo) * torch.rand(k, lo.numel(), generator=gen, dtype=torch.float64)
        level = top * (0.3 + 0.7 * torch.rand(k, generator=gen, dtype=torch.float64))
        if near is not None and len(near):
            h = k // 2
            pick = torch.randint(0, len(near), (h,), generator=gen)
            jitter = 0.02 * (torch.rand(h, lo.numel(), generator=gen, dtype=x.dtype) - 0.5)
            x[:h] = torch.minimum(torch.maximum(near[pick] + jitter * (up - lo), lo), up)
            level[:h] = self.V(near[pick]) * (0.9 + 0.1 * torch.rand(h, generator=gen))
        for j in range(steps):
            q, u = self.best_next_V(x)
            live = torch.isfinite(q)
            xr = x.clone().requires_grad_(True)
            V = self.V(xr)
            ratio = self.V(self.system.step(xr, u)) / V.clamp_min(1e-9)
            obj = torch.minimum(level - V, ratio - (1.0 - self.p.alpha))
            (grad,) = torch.autograd.grad(obj.sum(), xr)
            size = (0.03 * (1 - j / steps) + 0.002) * (up - lo)
            x = torch.minimum(torch.maximum(x + size * grad.sign() * live[:, None], lo), up)
        return x

    def samples(self, k: int, gen: torch.Generator, face_share: float = 0.3) -> torch.Tensor:
        """``[k, n]``: uniform in X, a share of them within 2 % of one face's width."""
        lo, up = self.lower.double(), self.upper.double()
        x = lo + (up - lo) * torch.rand(k, lo.numel(), generator=gen, dtype=torch.float64)
        kf = int(k * face_share)
        face, mask = onto_faces(x[:kf], lo, up, gen)  # the attack's own face picker
        inward = torch.sign((lo + up) / 2 - face)  # +1 on a lower face, -1 on an upper one
        depth = 0.02 * (up - lo) * torch.rand(kf, 1, generator=gen, dtype=torch.float64)
        x[:kf] = face + mask * inward * depth
        return x


def lowest_bad(oracle: Oracle, x: torch.Tensor) -> tuple[float, list | None]:
    """``(smallest V of an oracle-bad state of x: [B, n], that state)``; ``(inf, None)``."""
    bad, V = oracle.bad(x)
    if not bad.any():
        return math.inf, None
    i = int(torch.nonzero(bad)[torch.argmin(V[bad])])
    return float(V[i]), x[i].tolist()


def pull_in(oracle: Oracle, x: torch.Tensor, k: int = 256, scales: int = 41) -> torch.Tensor:
    """The ``k`` lowest-V oracle-bad states of ``x: [B, n]`` moved towards x* along their ray
    (``x* + t (x - x*)``, t on a grid in [0.8, 1]), each to the smallest t still bad: ``[k', n]``
    bad states at lower V (a bad set that touches the ray's inner part is found there)."""
    bad, V = oracle.bad(x)
    xb = x[bad][torch.argsort(V[bad])[:k]]
    if len(xb) == 0:
        return xb
    t = torch.linspace(0.8, 1.0, scales, dtype=xb.dtype)
    ray = oracle.x_eq + t[:, None, None] * (xb - oracle.x_eq)[None]  # [S, k', n]
    ray_bad, _ = oracle.bad(ray.reshape(-1, xb.shape[1]))
    first = ray_bad.reshape(scales, -1).double().argmax(0)  # smallest bad t (t = 1 is bad)
    return ray[first, torch.arange(len(xb))]


def report(
    oracle: Oracle,
    spec_path: Path,
    samples: int,
    seed: int,
    attack: tuple[int, int, int] = (8, 8192, 60),
    chunk: int = 100_000,
) -> dict:
    """The oracle's levels for one spec; ``attack``: (rounds, starts, steps) of
    :meth:`Oracle.attack`, each round at the lowest level found so far."""
    gen = torch.Generator().manual_seed(seed)
    sampled, witness = math.inf, None
    for k in range(0, samples, chunk):
        lv, w = lowest_bad(oracle, oracle.samples(min(chunk, samples - k), gen))
        if lv < sampled:
            sampled, witness = lv, w
    faces = oracle.face_levels()
    face = min(faces.values()) if faces else math.inf
    attacked, attack_witness = math.inf, None
    rounds, starts, steps = attack
    found = None  # the lowest bad states so far: half of the next round's starts
    for _ in range(rounds):
        top = 1.5 * min(face, sampled, attacked)
        if not math.isfinite(top):  # nothing bad yet: search up to the V of X's corners
            top = float(oracle.V(torch.stack([oracle.lower, oracle.upper]).double()).max())
        xa = oracle.attack(starts, steps, gen, top, near=found)
        xp = pull_in(oracle, xa)
        lv, w = lowest_bad(oracle, torch.cat([xa, xp]))
        if lv < attacked:
            attacked, attack_witness = lv, w
        if len(xp):
            found = xp if found is None else torch.cat([found, xp])
            found = found[torch.argsort(oracle.V(found))[:256]]
    level = min(face, sampled, attacked)
    gu = torch.Generator().manual_seed(seed + 1)
    lo, up = oracle.lower.double(), oracle.upper.double()
    xu = lo + (up - lo) * torch.rand(samples, lo.numel(), generator=gu, dtype=torch.float64)
    Vu = oracle.V(xu)

    def vol(level: float) -> float:
        return float((Vu < level).double().mean()) * oracle.p.domain_volume

    rho = oracle.p.rho
    return {
        "spec": str(spec_path),
        "rho": rho,
        "volume_at_rho": vol(rho) if rho is not None else None,
        "face_levels": faces,
        "volume_below_faces": vol(face),
        "oracle_sampled_level": sampled,
        "oracle_witness": witness,
        "oracle_attack_level": attacked,
        "oracle_attack_witness": attack_witness,
        "oracle_level": level,
        "volume_below_oracle": vol(level),
        "samples": samples,
        "attack": {"rounds": rounds, "starts": starts, "steps": steps},
        "seed": seed,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("specs", nargs="+", type=Path)
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--attack",
        type=int,
        nargs=3,
        default=[8, 8192, 60],
        metavar=("ROUNDS", "STARTS", "STEPS"),
        help="sign-gradient search for oracle-bad states (0 rounds: sampling only)",
    )
    a = ap.parse_args(argv)
    if a.samples < 1:
        ap.error(f"--samples: expected a positive count, got {a.samples}")
    if min(a.attack) < 0 or (a.attack[0] > 0 and min(a.attack[1:]) < 1):
        ap.error(f"--attack: expected ROUNDS >= 0 and STARTS, STEPS >= 1, got {a.attack}")
    torch.set_num_threads(1)
    oracles = []
    for path in a.specs:  # every spec is checked before any sampling starts
        try:
            oracles.append(Oracle(problem_from_spec(load_spec(path).model)))
        except (UserError, ValueError) as e:  # one line naming the spec and the field
            ap.error(f"{path}: {e}")
    rows = []
    for path, oracle in zip(a.specs, oracles, strict=True):
        r = report(oracle, path, a.samples, a.seed, tuple(a.attack))
        rows.append(r)
        faces = ", ".join(f"{k} {v:.4f}" for k, v in r["face_levels"].items())
        at_rho = (
            "no fixed rho"
            if r["rho"] is None
            else f"rho {r['rho']} (volume {r['volume_at_rho']:.2f})"
        )
        print(
            f"{path}: {at_rho}; face levels {faces} "
            f"(volume below {r['volume_below_faces']:.2f}); sampled oracle level "
            f"{r['oracle_sampled_level']:.4f}; attack level {r['oracle_attack_level']:.4f}; "
            "no controller can prove this V above "
            f"{r['oracle_level']:.4f} "
            f"(volume below {r['volume_below_oracle']:.2f})",
            flush=True,
        )
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
