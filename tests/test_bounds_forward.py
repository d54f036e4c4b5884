"""``crown-forward`` (lyapverify/bounds/forward.py): sampled containment on random deep
compositions that alternate wide and narrow layers (so cuts, sparse refinement and the final
backward pass are all exercised), on an unrolled closed loop, and never looser than IBP."""

from __future__ import annotations

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from lyapverify.bounds import BoundedGraph
from lyapverify.bounds.testing import check_sound
from lyapverify.rl.formal import scaled_softmax

ATOMS = ["relu", "leaky", "abs", "clamp", "sin", "cos", "tanh", "square", "product", "softmax"]


class DeepNet(torch.nn.Module):
    """``x [B, 2]`` -> widths alternating 8 (wide) and 2 (narrow), one atom after each."""

    def __init__(self, atoms: list[str], seed: int):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.atoms = atoms
        self.lins = torch.nn.ModuleList()
        w = 2
        for k in range(len(atoms)):
            out = 8 if k % 2 == 0 else 2
            lin = torch.nn.Linear(w, out)
            with torch.no_grad():
                lin.weight.copy_(torch.randn(out, w, generator=g) / w**0.5)
                lin.bias.copy_(torch.randn(out, generator=g) * 0.3)
            self.lins.append(lin)
            w = out

    def forward(self, x):
        h = x
        for lin, name in zip(self.lins, self.atoms, strict=True):
            h = lin(h)
            if name == "relu":
                h = torch.relu(h)
            elif name == "leaky":
                h = torch.nn.functional.leaky_relu(h, 0.1)
            elif name == "abs":
                h = h.abs()
            elif name == "clamp":
                h = torch.clamp(h, -0.5, 0.8)
            elif name == "sin":
                h = torch.sin(h)
            elif name == "cos":
                h = torch.cos(h)
            elif name == "tanh":
                h = torch.tanh(h)
            elif name == "square":
                h = h * h
            elif name == "product":
                h = h * torch.roll(h, 1, dims=1)
            elif name == "softmax":
                h = torch.softmax(h, dim=1) * h.shape[1]
        # a skip connection to the input, as the unrolled graphs have
        return torch.cat([h, h[:, :1] * x[:, :1] + x[:, 1:2]], dim=1)


@settings(max_examples=25, deadline=None)
@given(
    atoms=st.lists(st.sampled_from(ATOMS), min_size=2, max_size=9),
    seed=st.integers(0, 1000),
    width=st.floats(0.01, 1.5),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
# x^16 then relu in float32: intermediates near 1e6..1e8, where float32 keeps only about
# eps * magnitude (0.3..6 here) of absolute accuracy, which the BaB's float rule allows for
@example(atoms=["square"] * 4 + ["relu"], seed=1, width=1.125, dtype=torch.float32)
@example(atoms=["square"] * 4 + ["relu"], seed=1, width=1.5, dtype=torch.float32)
def test_random_deep_compositions_sound(atoms, seed, width, dtype):
    bg = BoundedGraph(DeepNet(atoms, seed).to(dtype), input_shapes=(2,), dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(5, 2, generator=g, dtype=dtype)
    w = width * torch.rand(5, 2, generator=g, dtype=dtype)
    tol = 2e-4 if dtype == torch.float32 else 1e-9
    with torch.no_grad():
        # sound up to the engine's documented float rounding, mag_tol * eps * magnitude
        rf, _, _ = check_sound(
            bg, c - w, c + w, method="crown-forward", rtol=tol, atol=tol, mag_tol=16
        )
        ri = bg.bound(c - w, c + w, method="ibp")
    # intersected with IBP: never looser (up to the float rounding of the comparison)
    assert (rf.lb >= ri.lb - 1e-6 * (1 + ri.lb.abs())).all()
    assert (rf.ub <= ri.ub + 1e-6 * (1 + ri.ub.abs())).all()


class Loop(torch.nn.Module):
    """12 steps of a clipped tanh-network controller on a pendulum-like plant, then a
    quadratic of the last state: deep, 2-D input, narrow states between wide networks."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.pi = torch.nn.Sequential(
            torch.nn.Linear(3, 16), torch.nn.ReLU(), torch.nn.Linear(16, 16), torch.nn.ReLU()
        )
        self.out = torch.nn.Linear(16, 1)

    def forward(self, x):
        for _ in range(12):
            th, om = x[:, :1], x[:, 1:2]
            obs = torch.cat([torch.cos(th), torch.sin(th), om], dim=1)
            u = torch.clamp(self.out(self.pi(obs)), -2.0, 2.0)
            om = torch.clamp(om + 0.05 * (15.0 * torch.sin(th) + 3.0 * u), -8.0, 8.0)
            x = torch.cat([th + 0.05 * om, om], dim=1)
        return torch.cat([x, (x * x).sum(dim=1, keepdim=True)], dim=1)


@pytest.mark.parametrize("width", [0.003, 0.03, 0.3])
def test_unrolled_loop_sound_and_close_to_crown(width):
    bg = BoundedGraph(Loop(), input_shapes=(2,), dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    c = torch.rand(16, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [6.0, 16.0]
    ) - torch.tensor([3.0, 8.0])
    w = torch.full((16, 2), width, dtype=torch.float64)
    with torch.no_grad():
        rf, lo, hi = check_sound(bg, c - w, c + w, method="crown-forward", rtol=1e-9, atol=1e-9)
        rc = bg.bound(c - w, c + w, method="crown")
        ri = bg.bound(c - w, c + w, method="ibp")
    gap_f = float((lo - rf.lb).mean())
    gap_c = float((lo - rc.lb).mean())
    gap_i = float((lo - ri.lb).mean())
    assert gap_f <= gap_i + 1e-9
    if width <= 0.003:  # small boxes: as tight as backward CROWN to within a factor of 3
        assert gap_f <= 3 * gap_c + 1e-9


def test_plain_forward_mode_is_sound(monkeypatch):
    """``cut_width=None`` (every atom carries functions) is sound too."""
    from lyapverify.bounds import forward

    orig = forward.ForwardPropagation.__init__

    def init(self, plan, xl, xu, cut_width=None, **kw):
        orig(self, plan, xl, xu, cut_width=None, **kw)

    monkeypatch.setattr(forward.ForwardPropagation, "__init__", init)
    bg = BoundedGraph(Loop(), input_shapes=(2,), dtype=torch.float64)
    c = torch.tensor([[0.5, 1.0], [-2.0, 3.0]], dtype=torch.float64)
    with torch.no_grad():
        check_sound(bg, c - 0.01, c + 0.01, method="crown-forward", rtol=1e-9, atol=1e-9)


def _contained(module, bg, lo, hi, dtype, n=400, seed=0):
    """lb <= module(x) <= ub at ``n`` uniform points of every box, evaluated by torch itself."""
    res = bg.bound(lo, hi, method="crown-forward")
    g = torch.Generator().manual_seed(seed)
    B, d = lo.shape
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(B, n, d, generator=g, dtype=dtype)
    with torch.no_grad():
        y = module(x.reshape(B * n, d)).reshape(B, n, -1)
    tol = (2e-4 if dtype == torch.float32 else 1e-9) * (1 + y.abs())
    assert bool((res.lb[:, None] <= y + tol).all()), float((res.lb[:, None] - y).max())
    assert bool((res.ub[:, None] >= y - tol).all()), float((y - res.ub[:, None]).max())
    return res


@pytest.mark.parametrize(
    "atoms",
    [
        ["softmax", "relu", "softmax", "tanh"],
        ["leaky", "softmax", "abs", "softmax", "product"],
        ["sin", "softmax", "square", "clamp"],
        ["relu", "cos", "leaky", "softmax", "relu", "abs"],
    ],
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fixed_graphs_with_softmax_contain_random_points(atoms, dtype):
    """Sampled containment on fixed graphs that all hold a softmax, random boxes of random
    widths (from tiny to a third of the input range), points evaluated by torch."""
    net = DeepNet(atoms, seed=len(atoms)).to(dtype)
    bg = BoundedGraph(net, input_shapes=(2,), dtype=dtype)
    g = torch.Generator().manual_seed(7)
    c = 4 * torch.rand(24, 2, generator=g, dtype=dtype) - 2
    w = torch.logspace(-3, -0.5, 24, dtype=dtype)[:, None] * torch.rand(
        24, 2, generator=g, dtype=dtype
    )
    _contained(net, bg, c - w, c + w, dtype)


class SaturatedSoftmaxWeights(torch.nn.Module):
    """σ = M softmax(z) written as in :meth:`lyapverify.rl.formal.FormalCondition.step_weights`
    (a ReLU max tree, then exp(z − max)), with logits spread over hundreds (trained σ nets),
    times a positive V-like term: the shape of the formal RL graph's F."""

    def __init__(self, M: int = 5):
        super().__init__()
        torch.manual_seed(3)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(2, 16), torch.nn.LeakyReLU(0.01), torch.nn.Linear(16, M)
        )
        with torch.no_grad():
            self.net[-1].weight.mul_(60.0)
        self.M = M

    def forward(self, x):
        s = scaled_softmax(self.net(x), self.M)
        V = (x * x).sum(dim=1, keepdim=True) + torch.abs(x[:, :1])
        return torch.cat([s, (s * V).sum(dim=1, keepdim=True) / self.M - 0.98 * V], dim=1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_saturated_softmax_weights_contain_random_points(dtype):
    net = SaturatedSoftmaxWeights().to(dtype)
    bg = BoundedGraph(net, input_shapes=(2,), dtype=dtype)
    g = torch.Generator().manual_seed(11)
    c = 6 * torch.rand(32, 2, generator=g, dtype=dtype) - 3
    w = torch.logspace(-4, -1, 32, dtype=dtype)[:, None] * torch.ones(32, 2, dtype=dtype)
    res = _contained(net, bg, c - w, c + w, dtype)
    # finite despite logit spreads of hundreds (no exp overflow), and the tiny boxes tight
    assert bool(torch.isfinite(res.lb).all() and torch.isfinite(res.ub).all())
    assert float((res.ub - res.lb).detach()[:4].max()) < 0.1
