# Proves the jointly trained path-tracking pair (controller 4 x 8 LeakyReLU, |u| <= 0.84; quadratic
# V) with the M = 1 condition eq:verifier_condition, sigma = (1), alpha 0.001.
# `lyapverify run specs/path_tracking_M1.yaml`: verified at rho 0.399798, 25.10 +- 0.02 of 36 (paper
# Table 3: 21.8 +- 0.6), verify 1.5 s on 2 shared CPU cores (docs/table3.json, written by
# `python tools/reproduce_table3.py --reports docs/reports/*.json --json docs/table3.json`). Pair
# and spec written by `lyapverify run specs/synthesize_path_tracking_M1.yaml` (seed 0, certified
# training, 1300 steps, 79 s; models/path_tracking_M1/meta.json records the run).
task: verify
system: {"name": "path_tracking"}
controller: {onnx: ../models/path_tracking_M1/controller.onnx}
lyapunov: {onnx: ../models/path_tracking_M1/lyapunov.onnx}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.399798
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
