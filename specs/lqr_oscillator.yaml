# A 2-state example where the value function alone is NOT a one-step Lyapunov function for a range
# of discounts above gamma*: an unstable discrete-time oscillator (eigenvalues 0.84 +- 0.86j,
# modulus 1.20), actuated on the second state only.
# `lyapverify run specs/lqr_oscillator.yaml --json out.json` (7-13 s, float64, CLARABEL;
# docs/lqr.md): gamma* = 0.2854; thm:classical_stability_LMI 0.8083; the sound multi-step LMI
# 0.7988 / 0.7988 / 0.7978 for M = 2 / 3 / 5; the value function alone 0.6835 at M = 1 and
# 0.4927 / 0.3592 / 0.2867 for M = 2 / 3 / 5.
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
