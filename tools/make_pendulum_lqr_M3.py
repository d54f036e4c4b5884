#!/usr/bin/env python3
"""Regenerate the LQR-based reference pendulum pair in ``models/pendulum_lqr_M3/`` (deterministic).

A saturated linear state feedback ``u = clamp(-K x, -6, 6)`` and a quadratic certificate
``V = x^T P x`` for the M = 3, sigma = (0.3, 1.5, 1.2), alpha = 0.001 condition
(eq:verifier_condition) on X = [-12, 12]^2 of the Appendix F pendulum.

1. Linearise the plant at the origin (autograd) and start from discrete LQR gains.
2. Search K (2 entries) and the shape of P (eigenvalue ratio, angle; the scale is free
   since rho scales with it) by Nelder-Mead, maximising the largest sublevel set on a
   400 x 400 grid on which the nonlinear M-step condition holds, subject to the
   linearised closed loop's M-step LMI  (1/M) sum sigma_i (A^i)^T P A^i <= (1 - alpha - delta) P
   with margin delta = 0.02 (so the decrease near the origin box is at least delta V).
3. Find the level with PGD (``lyapverify.attack.falsified_level``): the smallest V at a
   float64-confirmed violation, and the largest clean level below it.
4. rho candidate = 0.97 x the clean level (3 significant digits).
5. Checks, printed and stored in ``meta.json``: 10^6 uniform samples re-simulated in float64
   (no counterexample), PGD 16384 starts x 200 steps x 3 restarts (none), ONNX files vs
   onnxruntime, and the Monte Carlo ROA volume (10^6 samples x 10 seeds).

usage: python tools/make_pendulum_lqr_M3.py [--out models/pendulum_lqr_M3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyapverify.attack import falsified_level, find_counterexamples, recheck_by_simulation  # noqa: E402
from lyapverify.export import check_onnx, to_onnx  # noqa: E402
from lyapverify.lqr import dlqr  # noqa: E402
from lyapverify.nets import LinearController, QuadraticLyapunov  # noqa: E402
from lyapverify.problem import VerificationProblem  # noqa: E402
from lyapverify.roa import roa_volume  # noqa: E402
from lyapverify.systems import get_system  # noqa: E402
from lyapverify.unroll import UnrolledCondition  # noqa: E402

M, SIGMA, ALPHA = 3, (0.3, 1.5, 1.2), 0.001
LMI_MARGIN = 0.02
ORIGIN_BOX = 0.012
RHO_FRACTION = 0.97


def linearise(system) -> tuple[np.ndarray, np.ndarray]:
    s = get_system("pendulum", system.params).double()
    x0, u0 = s.x_eq[None], s.u_eq[None]
    A = torch.autograd.functional.jacobian(lambda x: s(x, u0), x0).reshape(2, 2)
    B = torch.autograd.functional.jacobian(lambda u: s(x0, u), u0).reshape(2, 1)
    return A.numpy(), B.numpy()


def P_of(a: float, th: float) -> np.ndarray:
    """Unit-scale P with eigenvalues (1, e^a) along the axes rotated by th."""
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, -s], [s, c]])
    return R @ np.diag([1.0, math.exp(a)]) @ R.T


def lmi_margin(A, B, K, P) -> float:
    """Largest eigenvalue of P^{-1/2} [(1/M) sum sigma_i (A_cl^i)^T P A_cl^i - (1 - alpha) P] P^{-1/2}."""
    Acl = A - B @ K
    S = (
        sum(
            SIGMA[i]
            / M
            * np.linalg.matrix_power(Acl, i + 1).T
            @ P
            @ np.linalg.matrix_power(Acl, i + 1)
            for i in range(M)
        )
        - (1 - ALPHA) * P
    )
    Li = np.linalg.inv(np.linalg.cholesky(P))
    return float(np.linalg.eigvalsh(Li @ S @ Li.T).max())


class GridObjective:
    """Volume of the largest sublevel set on which the condition holds at every grid point."""

    def __init__(self, A, B, grid: int = 400):
        self.system, self.A, self.B = get_system("pendulum").double(), A, B
        g = torch.linspace(-12, 12, grid, dtype=torch.float64)
        X, Y = torch.meshgrid(g, g, indexing="xy")
        self.pts = torch.stack([X.reshape(-1), Y.reshape(-1)], 1)
        self.evals = 0

    def models(self, z):
        K = np.array([[z[0], z[1]]])
        P = P_of(z[2], z[3])
        with torch.device("cpu"):
            torch.set_default_dtype(torch.float64)
            try:
                ctrl = LinearController(K, [0.0], [0.0, 0.0], [-6.0], [6.0])
                V = QuadraticLyapunov.from_matrix(P, [0.0, 0.0])
            finally:
                torch.set_default_dtype(torch.float32)
        return K, P, ctrl, V

    def volume(self, z) -> tuple[float, float]:
        K, P, ctrl, V = self.models(z)
        cond = UnrolledCondition(
            self.system, ctrl, V, M, SIGMA, ALPHA, [-12.0, -12.0], [12.0, 12.0]
        ).double()
        with torch.no_grad():
            y = cond(self.pts)
            Vx = V(self.pts).reshape(-1)
        fail = (-y[:, :-1]).max(dim=1).values > 0
        rho = float(Vx[fail].min()) if bool(fail.any()) else math.inf
        self.evals += 1
        return float((Vx < rho).double().mean()) * 576.0, rho

    def __call__(self, z) -> float:
        K, P, _, _ = self.models(z)
        lam = lmi_margin(self.A, self.B, K, P)
        if lam > -LMI_MARGIN:
            return 1e3 * (lam + LMI_MARGIN) + 1.0  # infeasible: push back (volume term is <= 0)
        return -self.volume(z)[0]


def search(A, B, starts: int, iters: int) -> np.ndarray:
    obj = GridObjective(A, B)
    rng = np.random.default_rng(0)
    best_z, best_f = None, math.inf
    for s in range(starts):
        Q = np.diag([10 ** rng.uniform(-1, 2), 10 ** rng.uniform(-2, 1)])
        R = np.array([[10 ** rng.uniform(-1, 1)]])
        K, Pl, _ = dlqr(A, B, Q, R, method="scipy")
        w, U = np.linalg.eigh(Pl)
        # start from the LQR's own P: eigenvalue 1 along U[:, 1], w0 / w1 along U[:, 0]
        z0 = np.array([K[0, 0], K[0, 1], math.log(w[0] / w[1]), math.atan2(U[1, 1], U[0, 1])])
        r = minimize(
            obj, z0, method="Nelder-Mead", options={"maxiter": iters, "xatol": 1e-4, "fatol": 1e-2}
        )
        print(
            f"  start {s}: LQR volume {-obj(z0):9.2f} -> {-r.fun:7.2f}  z={np.round(r.x, 4).tolist()}",
            flush=True,
        )
        if r.fun < best_f:
            best_z, best_f = r.x, r.fun
    print(f"  grid evaluations: {obj.evals}")
    return best_z


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "models" / "pendulum_M3")
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="smaller checks (for a smoke run)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    system = get_system("pendulum")
    A, B = linearise(system)
    print("linearisation A =", A.tolist(), "B =", B.tolist())

    print("search (K, P shape):")
    z = search(A, B, 2 if args.quick else args.starts, 60 if args.quick else args.iters)
    obj = GridObjective(A, B)
    K, P, _, _ = obj.models(z)
    grid_volume, grid_rho = obj.volume(z)
    lam = lmi_margin(A, B, K, P)
    print(
        f"  best: K = {K.tolist()}, P = {P.tolist()}, grid rho {grid_rho:.4f}, grid volume {grid_volume:.2f}, "
        f"LMI margin {lam:.4f}"
    )

    ctrl = LinearController(K, system.u_eq, system.x_eq, system.u_lower, system.u_upper)
    V = QuadraticLyapunov.from_matrix(P, system.x_eq)
    lower, upper = system.domain_lower.clone(), system.domain_upper.clone()
    problem = VerificationProblem(
        system, ctrl, V, M, SIGMA, ALPHA, lower, upper, origin_box=ORIGIN_BOX, tolerance=0.0
    )

    print("PGD level search:")
    n_pgd = 4096 if args.quick else 16384
    ls = falsified_level(problem, n_starts=n_pgd, steps=100, rtol=0.002, max_rounds=16)
    print(f"  falsified at {ls.falsified}, clean up to {ls.clean}; witness {ls.witness}")
    rho = float(f"{RHO_FRACTION * ls.clean:.3g}")
    problem = problem.with_rho(rho)
    print(f"  rho candidate = {rho}")

    print("checks at rho:")
    n_samples = 10**5 if args.quick else 10**6
    g = torch.Generator().manual_seed(12345)
    xs = lower.double() + (upper - lower).double() * torch.rand(
        n_samples, 2, generator=g, dtype=torch.float64
    )
    xs = xs[(xs.abs().max(dim=1).values >= ORIGIN_BOX)]
    rc = recheck_by_simulation(problem, xs)
    n_bad = int(rc.confirmed.sum())
    print(
        f"  {xs.shape[0]} float64 samples: {n_bad} counterexamples, max violation {float(rc.violation.max()):.3g}"
    )
    ce = find_counterexamples(
        problem, n_starts=n_pgd, steps=200, restarts=1 if args.quick else 3, seed=7
    )
    ce_conf = int(recheck_by_simulation(problem, ce.x).confirmed.sum()) if len(ce) else 0
    print(
        f"  PGD: {len(ce)} candidates, {ce_conf} confirmed, best violation {ce.best_violation:.3g} "
        f"({ce.seconds:.1f} s)"
    )
    roa = roa_volume(
        V, lower, upper, rho, samples=n_samples, trials=2 if args.quick else 10, seed=0
    )
    print(
        f"  ROA volume {roa['volume']:.2f} +- {roa['std']:.2f} of {roa['domain_volume']:.0f} "
        f"(fraction {roa['fraction']:.4f})"
    )
    if n_bad or ce_conf:
        print("error: the candidate rho has counterexamples", file=sys.stderr)
        return 1

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    ex = torch.zeros(4, 2)
    to_onnx(ctrl, ex, out / "controller.onnx", output_names=["u"])
    to_onnx(V, ex, out / "lyapunov.onnx", output_names=["V"])
    torch.save({"K": ctrl.K.detach().clone()}, out / "controller.pt")
    torch.save({k: v.detach().clone() for k, v in V.state_dict().items()}, out / "lyapunov.pt")
    probe = lower + (upper - lower) * torch.rand(
        10000, 2, generator=torch.Generator().manual_seed(1)
    )
    chk_u = check_onnx(out / "controller.onnx", ctrl, probe)
    chk_V = check_onnx(out / "lyapunov.onnx", V, probe)
    meta = {
        "system": "pendulum (Appendix F defaults)",
        "controller": "u = clamp(-K x, -6, 6)",
        "lyapunov": "V = x^T P x",
        "K": K.tolist(),
        "P": P.tolist(),
        "condition": {
            "M": M,
            "sigma": list(SIGMA),
            "alpha": ALPHA,
            "origin_box": ORIGIN_BOX,
            "tolerance": 0.0,
        },
        "lmi_margin": {"required": -LMI_MARGIN, "max_eig": lam},
        "grid": {"points": 400 * 400, "rho": grid_rho, "volume": grid_volume},
        "level_search": {
            "falsified": ls.falsified,
            "clean": ls.clean,
            "witness": ls.witness,
            "probes": ls.probes,
        },
        "rho_candidate": rho,
        "rho_fraction_of_clean": RHO_FRACTION,
        "sampled_check": {
            "samples": int(xs.shape[0]),
            "dtype": "float64",
            "counterexamples": n_bad,
            "max_violation": float(rc.violation.max()),
            "seed": 12345,
        },
        "pgd_check": {
            "starts": n_pgd,
            "steps": 200,
            "restarts": ce.restarts,
            "confirmed": ce_conf,
            "best_violation": ce.best_violation,
            "seconds": ce.seconds,
        },
        "roa": roa,
        "onnx_check": {"controller": chk_u, "lyapunov": chk_V},
        "command": "python tools/make_pendulum_lqr_M3.py" + (" --quick" if args.quick else ""),
        "seconds": time.perf_counter() - t0,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out} in {meta['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
