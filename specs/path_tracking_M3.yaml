# Verify the jointly trained path_tracking pair (M = 3), written by
# `lyapverify run synthesize_path_tracking_M3.yaml` (task synthesize); see ../models/path_tracking_M3/meta.json.
task: verify
system: {"name": "path_tracking"}
controller: {onnx: ../models/path_tracking_M3/controller.onnx}
lyapunov: {onnx: ../models/path_tracking_M3/lyapunov.onnx}
condition: {M: 3, sigma: [1.2, 1.2, 0.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.909313
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
