# 2D quadrotor on the plant the paper's Appendix F states (the default quadrotor2d: dt 0.05,
# explicit Euler), M = 1: one hidden layer of 8 LeakyReLU units with the theta_dot rate guard
# inside controller.onnx (margin 0.03), V = x^T P x (lyapunov.pt; lyapunov.onnx is the same V).
# Verified at rho 0.95: ROA 75.46 +- 0.26 of 2714 (paper Table 3: 103.5 +- 1.8, below it),
# 2286 s wall, 10.00 M domains, by `lyapverify batch specs/quadrotor2d_M1.yaml
# --workers 1 --split always` on the 2-core CPU, shared with other jobs (report
# docs/reports/quadrotor2d_M1.json).
# Training record: models/quadrotor2d_M1/train.json; the recipe as a spec:
# specs/synthesize_quadrotor2d_M1.yaml.
task: verify
system: {name: quadrotor2d}
controller: {onnx: ../models/quadrotor2d_M1/controller.onnx}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M1/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.95
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
