"""Small, fast job specs for the batch and distribution tests (written into tmp dirs).

- ``lqr_spec(dir, a)``: the scalar discounted LQR example with ``A = [[a]]`` (~1 s).
- ``verify_spec(dir, name, rho, ...)``: a double integrator (dt = 0.1, |u| <= 1) with its LQR
  gain and the DARE solution as quadratic V, M = 1 on [-1, 1]^2 minus a 0.01 origin box.
  At rho = 5 it is verified in well under a second of branch-and-bound; at rho = 30 the set
  {V <= 30} reaches states whose next state leaves X, so it is falsified (a planted
  violation); ``pgd_starts=1`` hides it from the PGD run before the search, so that the
  branch-and-bound itself has to find it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lyapverify.lqr import dlqr

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.0], [0.1]])


def _lqr():
    K, P, _ = dlqr(A, B, np.eye(2), np.eye(1), method="scipy")
    return K, P


def _mat(M: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.12g}" for v in row) + "]" for row in M) + "]"


def lqr_spec(d: Path, a: float, name: str | None = None) -> Path:
    p = Path(d) / (name or f"lqr_{a:g}.yaml")
    p.write_text(f"task: lqr\nsystem: {{A: [[{a}]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}}\n")
    return p


def verify_spec(
    d: Path,
    name: str,
    rho: float,
    *,
    pgd_starts: int = 256,
    timeout: float = 120.0,
    extra_verifier: str = "",
) -> Path:
    K, P = _lqr()
    p = Path(d) / f"{name}.yaml"
    p.write_text(
        "task: verify\n"
        f"system: {{name: linear, params: {{A: {_mat(A)}, B: {_mat(B)}, "
        "u_lower: [-1.0], u_upper: [1.0]}}\n"
        "domain: {lower: [-1.0, -1.0], upper: [1.0, 1.0]}\n"
        f"controller: {{K: {_mat(K)}}}\n"
        f"lyapunov: {{type: quadratic, P: {_mat(P)}}}\n"
        "condition: {M: 1, alpha: 0.001, origin_box: 0.01}\n"
        f"rho: {rho}\n"
        f"verifier: {{method: crown, timeout: {timeout}, pgd_starts: {pgd_starts}, pgd_steps: 20, "
        f"sample_check: 2000{extra_verifier}}}\n"
        "roa: {samples: 20000, trials: 2, plot: false}\n"
        "seed: 0\n"
    )
    return p
