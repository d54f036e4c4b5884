# Proves the jointly trained inverted-pendulum pair (controller 4 x 8 LeakyReLU, |u| <= 6; neural V,
# phi [16, 16, 8]) with the M = 3 condition eq:verifier_condition, sigma = (0.3, 1.5, 1.2),
# alpha 0.001. `lyapverify run specs/pendulum_M3.yaml`: verified at rho 1.01248, 554.31 +- 0.10 of
# 576 (paper Table 3: 89.2 +- 1.2), verify 4.2 s on 2 shared CPU cores (docs/table3.json, written by
# `python tools/reproduce_table3.py --reports docs/reports/*.json --json docs/table3.json`). Pair
# and spec written by `lyapverify run specs/synthesize_pendulum_M3.yaml` (seed 0, certified
# training, 1000 steps, 703 s; models/pendulum_M3/meta.json records the run).
task: verify
system: {name: pendulum}
controller: {onnx: ../models/pendulum_M3/controller.onnx}
lyapunov: {onnx: ../models/pendulum_M3/lyapunov.onnx}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 1.01248
verifier: {method: crown, timeout: 900}
roa: {samples: 1000000, trials: 10}
seed: 0
