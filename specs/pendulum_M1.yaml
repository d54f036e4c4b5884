# Proves the jointly trained inverted-pendulum pair (controller 4 x 8 LeakyReLU, |u| <= 6; neural V,
# phi [16, 16, 8]) with the M = 1 condition eq:verifier_condition, sigma = (1), alpha 0.001.
# `lyapverify run specs/pendulum_M1.yaml`: verified at rho 1.02204, 551.94 +- 0.12 of 576 (paper
# Table 3: 42.9 +- 1.2), verify 1.7 s on 2 shared CPU cores (docs/table3.json, written by
# `python tools/reproduce_table3.py --reports docs/reports/*.json --json docs/table3.json`). Pair
# and spec written by `lyapverify run specs/synthesize_pendulum_M1.yaml` (seed 0, certified
# training, 1600 steps, 264 s; models/pendulum_M1/meta.json records the run).
task: verify
system: {"name": "pendulum"}
controller: {onnx: ../models/pendulum_M1/controller.onnx}
lyapunov: {onnx: ../models/pendulum_M1/lyapunov.onnx}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 1.02204
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
