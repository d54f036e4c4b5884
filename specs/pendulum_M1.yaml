# Verify the jointly trained pendulum pair (M = 1), written by
# `lyapverify run synthesize_pendulum_M1.yaml` (task synthesize); see ../models/pendulum_M1/meta.json.
task: verify
system: {"name": "pendulum"}
controller: {onnx: ../models/pendulum_M1/controller.onnx}
lyapunov: {onnx: ../models/pendulum_M1/lyapunov.onnx}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 1.02204
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
