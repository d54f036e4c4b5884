"""tools/oracle_quadratic.py: the best admissible control per state for a quadratic V (M = 1).

The oracle must be a relaxation of every controller: where it says no admissible u satisfies
eq:verifier_condition, the spec's own controller must fail there too, and a verified level
can never lie above an oracle-bad state's V."""

from __future__ import annotations

import copy
import importlib.util
import math
import sys

import pytest
import torch
from conftest import REPO

from lyapverify.problem import problem_from_spec
from lyapverify.spec import load_spec
from lyapverify.unroll import violation

M1 = REPO / "specs" / "quadrotor2d_M1.yaml"  # the Appendix F plant, M = 1


def _tool():
    sys.path.insert(0, str(REPO / "tools"))
    path = REPO / "tools" / "oracle_quadratic.py"
    spec = importlib.util.spec_from_file_location("oracle_quadratic", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def oracle():
    return _tool().Oracle(problem_from_spec(load_spec(M1).model))


@pytest.mark.parametrize("seed", [0, 1])
def test_polygon_qp_matches_a_control_grid(oracle, seed):
    """q* against V(x+) on a 161 x 161 grid of admissible u with x+ in X: never above the
    grid's minimum, its minimiser admissible, and empty exactly where the grid finds nothing
    (random positive definite P, states near X's faces as well)."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, 6, generator=g, dtype=torch.float64)
    oracle = copy.copy(oracle)  # the fixture's P stays the spec's
    oracle.P = A @ A.T + 0.1 * torch.eye(6, dtype=torch.float64)
    x = oracle.samples(60, g, face_share=0.5)
    q, u = oracle.best_next_V(x)
    lo, up = oracle.u_lower, oracle.u_upper
    k = 161
    grid = torch.cartesian_prod(
        *[torch.linspace(float(lo[i]), float(up[i]), k, dtype=torch.float64) for i in range(2)]
    )
    Xlo, Xup = oracle.lower.double(), oracle.upper.double()
    for b in range(x.shape[0]):
        xn = oracle.system.step(x[b].expand(grid.shape[0], 6), grid)
        ok = ((xn >= Xlo) & (xn <= Xup)).all(1)
        if not ok.any():
            continue  # the grid may miss a thin polygon; checked below when q* is finite
        best = float(oracle.V(xn[ok]).min())
        assert float(q[b]) <= best + 1e-9
        assert float(q[b]) >= best - 0.05 * (1.0 + best)  # the grid is fine enough to be close
    finite = torch.isfinite(q)
    assert finite.any() and (~finite).any()
    ub = u[finite]
    assert ((ub >= lo - 1e-7) & (ub <= up + 1e-7)).all()
    xn = oracle.system.step(x[finite], ub)
    assert ((xn >= Xlo - 1e-7) & (xn <= Xup + 1e-7)).all()
    assert torch.allclose(oracle.V(xn), q[finite], rtol=1e-9, atol=1e-9)


def test_oracle_is_a_relaxation_of_the_shipped_controller(oracle):
    """On 20 000 states: oracle-bad => the spec's own controller violates the condition, and
    the verified rho lies below every oracle-bad V and every face level."""
    p = oracle.p
    g = torch.Generator().manual_seed(3)
    x = oracle.samples(20000, g)
    bad, V = oracle.bad(x)
    assert bad.any()
    cond = p.condition_module(rho=math.inf)
    with torch.no_grad():
        ctrl_bad = violation(cond(x), p.tolerance) > 0
    assert not (bad & ~ctrl_bad).any()
    assert float(V[bad].min()) >= p.rho
    assert min(oracle.face_levels().values()) >= p.rho


def test_planted_exit_state_is_bad(oracle):
    """z on its upper face moving up: z+ leaves X for every u (a row no control reaches)."""
    x = torch.zeros(1, 6, dtype=torch.float64)
    x[0, 1], x[0, 4] = 0.75, 1.0
    q, _ = oracle.best_next_V(x)
    bad, _ = oracle.bad(x)
    assert math.isinf(float(q[0])) and bool(bad[0])
    x[0, 4] = -1.0  # moving down from the face: some u keeps x+ in X
    q, _ = oracle.best_next_V(x)
    assert math.isfinite(float(q[0]))


def test_non_affine_plant_is_refused(oracle):
    tool = _tool()
    system = oracle.system

    class Squared(type(system)):
        def step(self, x, u):
            return super().step(x, u * u / system.u_upper.reshape(1, -1).double())

    bent = Squared({}).double()
    x = oracle.samples(16, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="not affine"):
        tool.affine_in_u(bent, x)


def test_cli_bad_input_is_one_line(capsys):
    tool = _tool()
    with pytest.raises(SystemExit) as e:
        tool.main([str(REPO / "specs" / "quadrotor2d_yang_M2.yaml"), "--samples", "10"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "condition.M" in err and "quadrotor2d_yang_M2.yaml" in err


CANDIDATE = REPO / "tests" / "data" / "quadrotor2d" / "thin_bad_set_M1" / "verify.yaml"


@pytest.fixture(scope="module")
def candidate():
    return _tool().Oracle(problem_from_spec(load_spec(CANDIDATE).model))


def test_attack_finds_bad_states_below_the_sampled_level(candidate):
    """The candidate V's bad set is thin: 2048 x 40 attack steps plus the pull along rays reach
    a lower oracle-bad V than 100 000 samples (the check can fail: a search that climbs the
    wrong way, or a pull that leaves the bad set, does not get below the samples)."""
    tool = _tool()
    g = torch.Generator().manual_seed(0)
    sampled, _ = tool.lowest_bad(candidate, candidate.samples(100_000, g))
    top = 1.5 * min(candidate.face_levels().values())
    xa = candidate.attack(2048, 40, g, top)
    lo, up = candidate.lower.double(), candidate.upper.double()
    assert ((xa >= lo) & (xa <= up)).all()
    attacked, witness = tool.lowest_bad(candidate, torch.cat([xa, tool.pull_in(candidate, xa)]))
    assert attacked < sampled
    # the witness is a state where the candidate's own controller violates the condition
    cond = candidate.p.condition_module(rho=math.inf)
    with torch.no_grad():
        y = cond(torch.tensor([witness], dtype=torch.float64))
    assert float(violation(y, candidate.p.tolerance)[0]) > 0


def test_pull_in_keeps_states_bad_at_lower_V(candidate):
    tool = _tool()
    g = torch.Generator().manual_seed(1)
    xa = candidate.attack(1024, 30, g, 1.5 * min(candidate.face_levels().values()))
    bad, V = candidate.bad(xa)
    xp = tool.pull_in(candidate, xa, k=64)
    assert 0 < len(xp) <= 64
    bad_p, Vp = candidate.bad(xp)
    assert bad_p.all()
    lowest = torch.sort(V[bad]).values[: len(xp)]
    assert float(Vp.min()) <= float(lowest.min()) + 1e-12
