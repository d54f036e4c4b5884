# Proves the jointly trained inverted-pendulum pair (controller 4 x 8 LeakyReLU, |u| <= 6; neural V,
# phi [16, 16, 8]) with the M = 2 condition eq:verifier_condition, sigma = (0.4, 1.6), alpha 0.001.
# `lyapverify run specs/pendulum_M2.yaml`: verified at rho 0.987598, 541.12 +- 0.16 of 576 (paper
# Table 3: 76.7 +- 1.3), verify 3.3 s on 2 shared CPU cores (docs/table3.json, written by
# `python tools/reproduce_table3.py --reports docs/reports/*.json --json docs/table3.json`). Pair
# and spec written by `lyapverify run specs/synthesize_pendulum_M2.yaml` (seed 0, certified
# training, 1900 steps, 578 s; models/pendulum_M2/meta.json records the run).
task: verify
system: {"name": "pendulum"}
controller: {onnx: ../models/pendulum_M2/controller.onnx}
lyapunov: {onnx: ../models/pendulum_M2/lyapunov.onnx}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 0.987598
verifier: {"method": "crown", "timeout": 900.0}
roa: {"samples": 1000000, "trials": 10}
seed: 0
