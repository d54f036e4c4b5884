# Joint synthesis (paper §6) of the inverted pendulum's controller (4 layers of width 8,
# LeakyReLU, |u| <= 6) and neural Lyapunov function (Yang et al.'s form, phi [16, 16, 8])
# with the M = 3 condition, sigma = (0.3, 1.5, 1.2), by certified training on CROWN bounds of
# the unrolled condition. `lyapverify run specs/synthesize_pendulum_M3.yaml` trains, verifies
# and writes models/pendulum_M3/ and specs/pendulum_M3.yaml (unless the models there certify
# a larger region).
task: synthesize
system: {name: pendulum}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.012, tolerance: 0.0}
alpha_train: 0.01
controller: {hidden: [8, 8, 8], activation: leaky_relu}
lyapunov: {type: neural, hidden: [16, 16, 8], eps: 0.01}
init: {method: lqr, Q: [1, 1], R: [1], search_iters: 200, level: 0.95, level_samples: 50000}
train:
  method: certified
  steps: 600
  retrain_steps: 200
  lr: 0.002
  lr_decay: 0.7
  lr_decay_every: 300
  size: {target: 0.95, weight: 1.0}
  time_limit: 1500
certified: {batch_boxes: 512, init_box_size: 1.5, hard_share: 0.75, split: {max_boxes: 120000}}
rho: {mode: fixed, value: 1.0, growth: 1.05, bisect: 3, max_probes: 8, target_step: 0.005}
loop: {rounds: 3}
certify: {backend: auto, time_limit: 300}
verifier: {method: crown, timeout: 900}
roa: {samples: 1000000, trials: 10}
output: {dir: ../models/pendulum_M3, verify_spec: pendulum_M3.yaml}
seed: 0
dtype: float64
