"""BoundedGraph API for branch-and-bound and training: warm starts, reference bounds, C,
chunking, linear bounds, differentiability (finite differences) and live parameter binding."""

from __future__ import annotations

import pytest
import torch

from lyapverify.bounds import AlphaState, BoundedGraph, Intermediate, compute_bounds
from lyapverify.bounds.examples import PendulumDecrease, random_boxes
from lyapverify.bounds.testing import check_sound


@pytest.fixture(scope="module")
def pend():
    mod = PendulumDecrease(M=1)
    return mod, BoundedGraph(mod, input_shapes=(2,))


def _split(xl, xu, dim=0):
    mid = 0.5 * (xl[:, dim] + xu[:, dim])
    l2 = xl.repeat_interleave(2, 0)
    u2 = xu.repeat_interleave(2, 0)
    u2[0::2, dim] = mid
    l2[1::2, dim] = mid
    return l2, u2


def test_shapes_and_linear_bounds(pend):
    _, bg = pend
    xl, xu = random_boxes(5, 2, seed=0)
    with torch.no_grad():
        r = bg.bound(xl, xu, return_A=True, return_intermediate=True)
    assert r.lb.shape == (5, bg.k) and r.ub.shape == (5, bg.k)
    assert r.lA.shape == (5, bg.k, 2) and r.lbias.shape == (5, bg.k)
    assert r.uA.shape == (5, bg.k, 2) and r.ubias.shape == (5, bg.k)
    assert isinstance(r.intermediate, Intermediate) and len(r.intermediate) == 5
    # a single box as [n]
    with torch.no_grad():
        r1 = bg.bound(xl[0], xu[0])
    assert r1.lb.shape == (1, bg.k) and torch.allclose(r1.lb, r.lb[:1], atol=1e-6)


def test_need_upper_false_and_C(pend):
    _, bg = pend
    xl, xu = random_boxes(6, 2, seed=1)
    C = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, -1.0]])
    with torch.no_grad():
        full = bg.bound(xl, xu, C=C)
        low = bg.bound(xl, xu, C=C, need_upper=False, return_A=True)
        ibp = bg.bound(xl, xu, C=C, method="ibp")
    assert torch.allclose(full.lb, low.lb, atol=1e-6)
    # without upper rows, ub is IBP over the CROWN-tightened intermediate intervals
    assert bool((low.ub <= ibp.ub + 1e-6).all() and (low.ub >= full.ub - 1e-6).all())
    assert low.uA is None
    assert low.lA.shape == (6, 2, 2)
    with torch.no_grad():
        check_sound(bg, xl, xu, method="crown", C=C, need_upper=False, rtol=1e-4, atol=1e-4)


def test_chunking_matches(pend):
    _, bg = pend
    xl, xu = random_boxes(37, 2, seed=2)
    with torch.no_grad():
        a = bg.bound(xl, xu, return_A=True, return_intermediate=True)
        b = bg.bound(xl, xu, return_A=True, return_intermediate=True, batch_chunk=8)
    assert torch.allclose(a.lb, b.lb, atol=1e-5) and torch.allclose(a.ub, b.ub, atol=1e-5)
    assert torch.allclose(a.lA, b.lA, atol=1e-5)
    assert len(b.intermediate) == 37


def test_alpha_warm_start_and_reference_bounds(pend):
    _, bg = pend
    xl, xu = random_boxes(6, 2, seed=3, min_exp=1, max_exp=3)
    with torch.no_grad():
        parent = bg.bound(
            xl, xu, method="alpha-crown", alpha_iterations=8, return_intermediate=True
        )
    assert isinstance(parent.alpha_state, AlphaState) and len(parent.alpha_state) == 6
    cl, cu = _split(xl, xu)
    warm = parent.alpha_state.repeat_interleave(2)
    ref = parent.intermediate.repeat_interleave(2)
    with torch.no_grad():
        cold = bg.bound(cl, cu, method="alpha-crown", alpha_iterations=3)
        hot, _, _ = check_sound(
            bg,
            cl,
            cu,
            method="alpha-crown",
            alpha_iterations=3,
            alpha_state=warm,
            ref_bounds=ref,
            return_intermediate=True,
            rtol=1e-4,
            atol=1e-4,
        )
        crown_child = bg.bound(cl, cu, method="crown", ref_bounds=ref, return_intermediate=True)
    assert hot.stats["iterations"] >= 1
    # children's intermediate bounds lie inside the parent's
    for (pl, pu), b in zip(ref.bounds, crown_child.intermediate.bounds, strict=True):
        if b is not None:
            assert bool((b[0] >= pl - 1e-6).all() and (b[1] <= pu + 1e-6).all())
    # a warm-started, reference-bounded child is overall at least as tight as a cold one
    assert float(hot.lb.sum()) >= float(cold.lb.sum()) - 1e-3
    # select keeps the per-box rows
    sub = parent.alpha_state.select(torch.tensor([4, 1]))
    assert torch.equal(sub.theta[0], parent.alpha_state.theta[4])
    sub_ref = parent.intermediate.select([0, 0, 5])
    assert len(sub_ref) == 3


def test_alpha_frozen_intermediates_and_mismatched_state(pend):
    _, bg = pend
    xl, xu = random_boxes(6, 2, seed=7)
    with torch.no_grad():
        crown = bg.bound(xl, xu)
        r, _, _ = check_sound(
            bg, xl, xu, method="alpha-crown", optimize_intermediate=False, alpha_iterations=6
        )
        assert bool((r.lb >= crown.lb).all() and (r.ub <= crown.ub).all())
        assert r.stats["backward_passes"] <= 6 + 1  # one backward pass per iteration
        # a state from another configuration is ignored (fresh start), not misapplied
        other = bg.bound(xl, xu, method="alpha-crown", alpha_iterations=2).alpha_state
        again = bg.bound(
            xl,
            xu,
            method="alpha-crown",
            optimize_intermediate=False,
            alpha_state=other,
            alpha_iterations=6,
        )
    assert torch.allclose(again.lb, r.lb, atol=1e-6)


def test_alpha_target_early_stop(pend):
    _, bg = pend
    xl, xu = random_boxes(4, 2, seed=4)
    with torch.no_grad():
        crown = bg.bound(xl, xu)
        r = bg.bound(xl, xu, method="alpha-crown", target=crown.lb - 1.0, alpha_iterations=20)
    assert r.stats["iterations"] <= 1


def test_compute_bounds_multi_input_forms():
    class Dyn(torch.nn.Module):
        def forward(self, x, u):
            return torch.cat([x[:, :1] + 0.1 * torch.sin(x[:, 1:]), x[:, 1:] + u], 1)

    m = Dyn()
    xl, xu = -torch.ones(3, 2), torch.ones(3, 2)
    ul, uu = -0.5 * torch.ones(3, 1), 0.5 * torch.ones(3, 1)
    a = compute_bounds(m, (xl, ul), (xu, uu), input_shapes=[(2,), (1,)])
    b = compute_bounds(m, torch.cat([xl, ul], 1), torch.cat([xu, uu], 1), input_shapes=[(2,), (1,)])
    c = compute_bounds(m, {"x0": xl, "x1": ul}, {"x0": xu, "x1": uu}, input_shapes=[(2,), (1,)])
    for r in (b, c):
        assert torch.allclose(a[0], r[0]) and torch.allclose(a[1], r[1])
    assert torch.allclose(a[1][:, 1], torch.full((3,), 1.5))


def test_gradients_match_finite_differences():
    torch.manual_seed(0)
    mod = torch.nn.Sequential(
        torch.nn.Linear(2, 6),
        torch.nn.Tanh(),
        torch.nn.Linear(6, 5),
        torch.nn.ReLU(),
        torch.nn.Linear(5, 2),
    ).double()

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.f = mod

        def forward(self, x):
            y = self.f(x)
            return torch.cat([y, torch.sin(y[:, :1]) * x[:, 1:]], 1)

    net = Net()
    bg = BoundedGraph(net, input_shapes=(2,), dtype=torch.float64)
    xl = torch.tensor([[-0.3, 0.2], [0.1, -0.5]], dtype=torch.float64)
    xu = xl + 0.4
    w = torch.tensor([[1.0, -2.0, 0.5], [0.3, 1.0, -1.0]], dtype=torch.float64)

    def objective():
        r = bg.bound(xl, xu, method="crown")
        return (w * r.lb).sum() + (w * r.ub).sum() * 0.5

    params = list(net.parameters())
    obj = objective()
    grads = torch.autograd.grad(obj, params)
    eps = 1e-6
    g = torch.Generator().manual_seed(1)
    checked = 0
    for p, gp in zip(params, grads, strict=True):
        flat = p.detach().view(-1)
        for idx in torch.randperm(flat.numel(), generator=g)[:3]:
            with torch.no_grad():
                flat[idx] += eps
                fp = float(objective())
                flat[idx] -= 2 * eps
                fm = float(objective())
                flat[idx] += eps
            fd = (fp - fm) / (2 * eps)
            an = float(gp.view(-1)[idx])
            assert abs(fd - an) <= 1e-5 + 1e-4 * abs(fd), (p.shape, int(idx), fd, an)
            checked += 1
    assert checked >= 12


def test_live_parameters_follow_optimizer_steps():
    mod = PendulumDecrease(M=1)
    bg = BoundedGraph(mod, input_shapes=(2,))
    xl, xu = random_boxes(8, 2, seed=5)
    opt = torch.optim.SGD(mod.parameters(), lr=0.05)
    for _ in range(2):
        r = bg.bound(xl, xu, method="crown")
        loss = -r.lb[:, 0].mean()
        opt.zero_grad()
        loss.backward()
        assert all(p.grad is not None for p in mod.controller.parameters())
        opt.step()
    with torch.no_grad():
        now = bg.bound(xl, xu)
        fresh = BoundedGraph(mod, input_shapes=(2,)).bound(xl, xu)
    assert torch.allclose(now.lb, fresh.lb, atol=1e-5) and torch.allclose(
        now.ub, fresh.ub, atol=1e-5
    )
    # alpha-CROWN is differentiable too (final pass at the optimised relaxations)
    r = bg.bound(xl, xu, method="alpha-crown", alpha_iterations=3)
    r.lb[:, 0].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in mod.phi.parameters())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    mod = PendulumDecrease(M=2, sigma=(0.4, 1.6))
    cpu = BoundedGraph(mod, input_shapes=(2,))
    gpu = BoundedGraph(mod, input_shapes=(2,), device="cuda")
    xl, xu = random_boxes(64, 2, seed=6)
    with torch.no_grad():
        for m in ("ibp", "crown", "alpha-crown"):
            a = cpu.bound(xl, xu, method=m, alpha_iterations=5)
            b = gpu.bound(xl.cuda(), xu.cuda(), method=m, alpha_iterations=5)
            assert torch.allclose(a.lb, b.lb.cpu(), atol=1e-3, rtol=1e-4)
            assert torch.allclose(a.ub, b.ub.cpu(), atol=1e-3, rtol=1e-4)
        check_sound(gpu, xl.cuda(), xu.cuda(), method="crown", rtol=1e-4, atol=1e-4)
