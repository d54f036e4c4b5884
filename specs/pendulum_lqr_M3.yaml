# Reference pair: proves a saturated linear pendulum controller u = clamp(-K x, -6, 6) and a
# quadratic V = x^T P x with the M = 3 condition eq:verifier_condition, sigma = (0.3, 1.5, 1.2),
# alpha 0.001. `lyapverify run specs/pendulum_lqr_M3.yaml`: verified at rho 139, 562.35 +- 0.08 of
# 576, 5100 domains, 1.85 s (docs/results.md). Models written by
# `python tools/make_pendulum_lqr_M3.py` (models/pendulum_lqr_M3/meta.json; rho = 0.97 x the largest
# level at which PGD and 10^6 float64 samples found no counterexample).
task: verify
system: {name: pendulum}
domain: {lower: [-12, -12], upper: [12, 12]}
controller: {onnx: ../models/pendulum_lqr_M3/controller.onnx}
lyapunov: {onnx: ../models/pendulum_lqr_M3/lyapunov.onnx}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 139.0
verifier: {method: crown, timeout: 600}
roa: {samples: 1000000, trials: 10}
seed: 0
