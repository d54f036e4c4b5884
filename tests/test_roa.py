"""Monte Carlo ROA volume against an analytic area, report keys, and the certified-set plot."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lyapverify import nets
from lyapverify.roa import ellipse_area, plot_certified_set, roa_volume
from lyapverify.systems import get_system

DESIGN_KEYS = {"volume", "std", "fraction", "domain_volume", "samples"}


def test_ellipse_volume_matches_analytic_area():
    P = np.array([[2.0, 0.6], [0.6, 1.0]])
    V = nets.QuadraticLyapunov.from_matrix(P, [0.0, 0.0])
    rho = 1.5
    r = roa_volume(
        V, [-2.0, -2.0], [2.0, 2.0], rho, samples=200_000, trials=5, seed=0, batch=50_000
    )
    assert DESIGN_KEYS <= set(r)
    assert (
        r["domain_volume"] == pytest.approx(16.0) and r["samples"] == 200_000 and r["trials"] == 5
    )
    area = ellipse_area(P, rho)  # the ellipse lies inside the box (semi-axes < 2)
    assert r["std"] > 0
    assert abs(r["volume"] - area) <= 3 * r["std"]
    assert r["fraction"] == pytest.approx(r["volume"] / 16.0)


def test_volume_is_seeded_and_clipped_to_the_domain():
    V = nets.QuadraticLyapunov.from_matrix(np.eye(2), [0.0, 0.0])
    a = roa_volume(V, [-1, -1], [1, 1], 0.5, samples=50_000, trials=2, seed=3)
    b = roa_volume(V, [-1, -1], [1, 1], 0.5, samples=50_000, trials=2, seed=3)
    assert a == b
    # a level set larger than X covers all of it
    full = roa_volume(V, [-1, -1], [1, 1], 10.0, samples=10_000, trials=2)
    assert full["fraction"] == 1.0 and full["volume"] == pytest.approx(4.0) and full["std"] == 0.0
    one = roa_volume(V, [-1, -1], [1, 1], 0.5, samples=10_000, trials=1)
    assert one["std"] == 0.0 and one["volume"] == pytest.approx(math.pi / 2, rel=0.05)


def test_volume_float64():
    V = nets.QuadraticLyapunov.from_matrix(np.eye(3), [0.0, 0.0, 0.0]).double()
    r = roa_volume(V, [-1] * 3, [1] * 3, 1.0, samples=100_000, trials=3)
    assert r["dtype"] == "float64"
    assert abs(r["volume"] - 4 / 3 * math.pi) <= 3 * r["std"] + 1e-9


def test_plot_certified_set(tmp_path):
    s = get_system("pendulum")
    c = nets.LinearController([[1.4, 0.5]], s.u_eq, s.x_eq, s.u_lower, s.u_upper)
    V = nets.QuadraticLyapunov.from_matrix([[1.0, 0.1], [0.1, 0.2]], s.x_eq)
    path = plot_certified_set(
        V,
        s.domain_lower,
        s.domain_upper,
        50.0,
        tmp_path / "roa.png",
        closed_loop=lambda x: s(x, c(x)),
        trajectories=4,
        steps=50,
        grid=80,
        origin_box=0.5,
        state_names=s.state_names,
    )
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    with pytest.raises(ValueError, match="2-D"):
        plot_certified_set(
            nets.QuadraticLyapunov.from_matrix(np.eye(3), [0, 0, 0]),
            [-1] * 3,
            [1] * 3,
            1.0,
            tmp_path / "x.png",
        )
    assert torch.isfinite(V(torch.zeros(1, 2))).all()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_volume_on_cuda():
    V = nets.QuadraticLyapunov.from_matrix(np.eye(2), [0.0, 0.0]).to("cuda")
    r = roa_volume(V, [-1, -1], [1, 1], 0.5, samples=100_000, trials=3)
    assert abs(r["volume"] - math.pi / 2) <= 3 * r["std"] + 1e-3
