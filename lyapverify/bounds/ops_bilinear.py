"""Product of two bounded tensors (elementwise), relaxed by McCormick envelopes.

``h = x y`` with x in [lx, ux], y in [ly, uy]:

    lower:  lam (ly x + lx y - lx ly) + (1 - lam) (uy x + ux y - ux uy)
    upper:  mu  (uy x + lx y - lx uy) + (1 - mu)  (ly x + ux y - ux ly)

Each plane is valid on the box, hence so is every convex combination; ``lam, mu`` in [0, 1]
are alpha-optimisable (CROWN: 0.5, which has the same mean gap over the box as either plane).
MatMul of two bounded tensors is lowered to these products plus a sum (see ``plan.py``).
"""

from __future__ import annotations

import torch

from lyapverify.bounds.ops_base import Atom


class Bilinear(Atom):
    kind = "bilinear"
    params = ("l", "u")
    n_inputs = 2

    def value(self, zs):
        return zs[0] * zs[1]

    def ibp(self, bnds):
        (lx, ux), (ly, uy) = bnds
        c = torch.stack([lx * ly, lx * uy, ux * ly, ux * uy])
        return c.min(0).values, c.max(0).values

    def default_params(self, bnds):
        lx = bnds[0][0]
        return {"l": torch.full_like(lx, 0.5), "u": torch.full_like(lx, 0.5)}

    def prepare(self, bnds):
        (lx, ux), (ly, uy) = bnds
        # every coefficient is affine in lam (lower) / mu (upper): c0 + c1 * param
        return (
            (uy, ly - uy),  # sl_x
            (ux, lx - ux),  # sl_y
            (-(ux * uy), ux * uy - lx * ly),  # bl
            (ly, uy - ly),  # su_x
            (ux, lx - ux),  # su_y
            (-(ux * ly), ux * ly - lx * uy),  # bu
        )

    def lines(self, ctx, params):
        lam, mu = params["l"], params["u"]
        (a0, a1), (b0, b1), (c0, c1), (d0, d1), (e0, e1), (f0, f1) = ctx
        return (
            [a0 + a1 * lam, b0 + b1 * lam],
            c0 + c1 * lam,
            [d0 + d1 * mu, e0 + e1 * mu],
            f0 + f1 * mu,
        )
