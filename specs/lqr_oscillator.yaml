# A 2-state example where the value function alone is NOT a one-step Lyapunov function
# for a range of discounts above gamma*: an unstable discrete-time oscillator
# (eigenvalues 0.84 +- 0.86j, modulus 1.20), actuated on the second state only.
# Run: lyapverify run specs/lqr_oscillator.yaml --json out.json
task: lqr
system:
  A: [[0.84, 0.86], [-0.86, 0.84]]
  B: [[0.0], [1.0]]
  Q: [[1.0, 0.0], [0.0, 1.0]]
  R: [[1.0]]
multi_step:
  - {M: 2, sigma: search}
  - {M: 3, sigma: search}
  - {M: 5, sigma: search}
