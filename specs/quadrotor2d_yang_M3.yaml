# 2D quadrotor on Yang et al.'s benchmark plant (dt 0.01, explicit Euler velocities, midpoint
# positions), M = 3: one hidden layer of 8 LeakyReLU units with the theta_dot rate guard inside
# controller.onnx (margin 0.03), V = x^T P x (lyapunov.pt; lyapunov.onnx is the same V).
# Verified at rho 1.02: ROA 115.84 +- 0.48 of 2714 (paper Table 3: 113.7 +- 2.0), 6905 s
# wall, 6.49 M domains, by `lyapverify batch specs/quadrotor2d_yang_M3.yaml --workers 2
# --split always` on the 2-core CPU, shared with other jobs (report
# docs/reports/quadrotor2d_yang_M3.json).
# The wall time is of the three Yang rows proven together in one batch on the 2 workers.
# Training record: models/quadrotor2d_yang_M3/train.json; the recipe as a spec:
# specs/synthesize_quadrotor2d_yang_M3.yaml.
task: verify
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
controller: {onnx: ../models/quadrotor2d_yang_M3/controller.onnx}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_yang_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.02
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
