# Flagship: verify our own jointly trained pendulum controller (4 layers of width 8,
# LeakyReLU, |u| <= 6) and neural Lyapunov function (phi [16, 16, 8]) with the M = 3
# condition (eq:verifier_condition, sigma = (0.3, 1.5, 1.2)). The pair was trained by
# `lyapverify run specs/synthesize_pendulum_M3.yaml` (task synthesize, certified training);
# models/pendulum_M3/meta.json records how. rho is the level the verifier proved there.
task: verify
system: {name: pendulum}
controller: {onnx: ../models/pendulum_M3/controller.onnx}
lyapunov: {onnx: ../models/pendulum_M3/lyapunov.onnx}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
rho: 1.01248
verifier: {method: crown, timeout: 900}
roa: {samples: 1000000, trials: 10}
seed: 0
