# Example 3.2 of the paper: x_{k+1} = 2 x_k + u_k, l = x^2 + u^2; exact threshold 1/3.
# Run: lyapverify run specs/lqr_scalar.yaml --json out.json
task: lqr
system: {A: [[2.0]], B: [[1.0]], Q: [[1.0]], R: [[1.0]]}
multi_step:
  - {M: 2, sigma: [1.54, 0.46]}   # the paper's optimum: published 0.6229
  - {M: 2, sigma: [0.5, 1.5]}     # printed Theorem 4.3 gives 0.2023 < 1/3: unsound
  - {M: 2, sigma: [0.1, 1.9]}     # printed Theorem 4.3 gives 0.0349 < 1/3: unsound
  - {M: 2, sigma: search}
  - {M: 3, sigma: search}
  - {M: 5, sigma: search}
