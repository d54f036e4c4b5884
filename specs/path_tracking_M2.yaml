# Proves the jointly trained path-tracking pair (controller 4 x 8 LeakyReLU, |u| <= 0.84; quadratic
# V) with the M = 2 condition eq:verifier_condition, sigma = (0.4, 1.6), alpha 0.001.
# `lyapverify run specs/path_tracking_M2.yaml`: verified at rho 0.296315, 24.49 +- 0.02 of 36 (paper
# Table 3: 23.6 +- 0.5), verify 2.2 s on 2 shared CPU cores (docs/table3.json, written by
# `python tools/reproduce_table3.py --reports docs/reports/*.json --json docs/table3.json`). Pair
# and spec written by `lyapverify run specs/synthesize_path_tracking_M2.yaml` (seed 0, certified
# training, 1900 steps, 646 s; models/path_tracking_M2/meta.json records the run).
task: verify
system: {"name": "path_tracking"}
controller: {onnx: ../models/path_tracking_M2/controller.onnx}
lyapunov: {onnx: ../models/path_tracking_M2/lyapunov.onnx}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.296315
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
