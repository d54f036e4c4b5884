# The paper's scalar example (example:scalar_lqr): x_{k+1} = 2 x_k + u_k, l = x^2 + u^2; exact
# threshold gamma* = 1/3. `lyapverify run specs/lqr_scalar.yaml --json out.json` (7-13 s, float64,
# CLARABEL; docs/lqr.md): thm:classical_stability_LMI (one step) certifies gamma > 0.8090;
# thm:generalized_stability as printed gives 0.6229 at sigma = (1.54, 0.46) (the published value)
# and 0.2023 / 0.0349 at (0.5, 1.5) / (0.1, 1.9), below gamma*: unsound. The sound corrected theorem
# with a sigma search gives 0.7513 / 0.7297 / 0.7190 for M = 2 / 3 / 5.
task: lqr
system: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}
multi_step:
  - {M: 2, sigma: [1.54, 0.46]}   # the paper's optimum: published 0.6229
  - {M: 2, sigma: [0.5, 1.5]}     # printed Theorem 4.4 gives 0.2023 < 1/3: unsound
  - {M: 2, sigma: [0.1, 1.9]}     # printed Theorem 4.4 gives 0.0349 < 1/3: unsound
  - {M: 2, sigma: search}
  - {M: 3, sigma: search}
  - {M: 5, sigma: search}
