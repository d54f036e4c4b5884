"""Sampled soundness checks for bound results (used by the tests and the benchmark).

``check_sound(bg, xl, xu, method=...)`` bounds the boxes, samples points in each box (corners,
centre and uniform points), and asserts that every sampled ``C y`` lies in ``[lb, ub]`` and
between the returned linear bounds ``lA x + lbias`` and ``uA x + ubias``. Tolerances cover
float rounding of the sampled evaluation only (``atol + rtol |y|``).
"""

from __future__ import annotations

import itertools

import torch


def sample_box(xl: torch.Tensor, xu: torch.Tensor, n: int, seed: int = 0) -> torch.Tensor:
    """Points ``[B, P, d]`` in each box: up to 16 corners, the centre, and uniform samples."""
    g = torch.Generator().manual_seed(seed)
    B, d = xl.shape
    pts = [0.5 * (xl + xu).unsqueeze(1)]
    corners = list(itertools.product([0.0, 1.0], repeat=min(d, 4)))
    if d <= 4:
        c = torch.tensor(corners, dtype=xl.dtype)
        pts.append(xl.unsqueeze(1) + (xu - xl).unsqueeze(1) * c.to(xl.device).unsqueeze(0))
    r = torch.rand(B, n, d, generator=g, dtype=xl.dtype).to(xl.device)
    pts.append(xl.unsqueeze(1) + (xu - xl).unsqueeze(1) * r)
    return torch.cat(pts, 1)


def check_sound(
    bg,
    xl: torch.Tensor,
    xu: torch.Tensor,
    *,
    method: str = "crown",
    C: torch.Tensor | None = None,
    samples: int = 200,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    seed: int = 0,
    mag_tol: float = 0.0,
    **kw,
):
    """Bound, sample, assert containment. Returns ``(result, y_min [B, S], y_max [B, S])``.

    ``mag_tol``: also allow ``mag_tol * eps * magnitude`` per box (the engine's documented
    float rounding allowance, for graphs with huge intermediate values).
    """
    res = bg.bound(
        xl, xu, C=C, method=method, return_A=method != "ibp", return_magnitude=bool(mag_tol), **kw
    )
    xl, xu = bg.flatten_inputs(xl), bg.flatten_inputs(xu)
    if xl.shape[0] != res.lb.shape[0]:
        xl, xu = xl.expand(res.lb.shape[0], -1), xu.expand(res.lb.shape[0], -1)
    P = sample_box(xl, xu, samples, seed)
    B, Np, n = P.shape
    with torch.no_grad():
        y = bg.forward(P.reshape(B * Np, n)).reshape(B, Np, -1)
    if C is not None:
        Cm = torch.as_tensor(C, dtype=y.dtype, device=y.device)
        y = (
            torch.einsum("bpk,sk->bps", y, Cm)
            if Cm.dim() == 2
            else torch.einsum("bpk,bsk->bps", y, Cm)
        )
    lb, ub = res.lb.detach(), res.ub.detach()
    tol = atol + rtol * y.abs()
    if mag_tol and res.magnitude is not None:
        eps = torch.finfo(lb.dtype).eps
        tol = tol + (mag_tol * eps * res.magnitude.to(y.dtype)).view(-1, 1, 1)
    finite = torch.isfinite(y)
    bad_l = (lb.unsqueeze(1) > y + tol) & finite
    bad_u = (ub.unsqueeze(1) < y - tol) & finite
    assert not bool(bad_l.any()), (
        f"{method}: lower bound above a sampled value: {_worst(lb.unsqueeze(1) - y, bad_l)}"
    )
    assert not bool(bad_u.any()), (
        f"{method}: upper bound below a sampled value: {_worst(y - ub.unsqueeze(1), bad_u)}"
    )
    if res.lA is not None:
        ll = torch.einsum("bsn,bpn->bps", res.lA.detach(), P) + res.lbias.detach().unsqueeze(1)
        bad = (ll > y + tol + 1e-5 * ll.abs()) & finite
        assert not bool(bad.any()), f"{method}: linear lower bound violated: {_worst(ll - y, bad)}"
        if res.uA is not None:
            uu = torch.einsum("bsn,bpn->bps", res.uA.detach(), P) + res.ubias.detach().unsqueeze(1)
            bad = (uu < y - tol - 1e-5 * uu.abs()) & finite
            assert not bool(bad.any()), (
                f"{method}: linear upper bound violated: {_worst(y - uu, bad)}"
            )
    return res, y.min(1).values, y.max(1).values


def _worst(diff, mask):
    return float(diff[mask].max()) if bool(mask.any()) else 0.0
