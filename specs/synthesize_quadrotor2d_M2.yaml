# Joint synthesis (paper §6) of the 2D quadrotor's controller (2 layers, hidden width 8,
# LeakyReLU, thrusts in [0, 2.5 u_eq]) and a quadratic Lyapunov function with the M = 2
# condition, by certified training on CROWN bounds of the unrolled condition.
# `lyapverify run specs/synthesize_quadrotor2d_M2.yaml` trains, verifies and writes
# models/quadrotor2d_M2/ and specs/quadrotor2d_M2.yaml.
# Status (docs/synthesis.md): with these time limits no quadrotor pair was certified on the
# 2-core CPU; the per-round verifier checks time out in 6-D. train.local keeps the
# linearisation at x* contracting (the first runs failed at the origin box).
task: synthesize
system: {name: quadrotor2d}
condition: {M: 2, sigma: [1.0, 1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
alpha_train: 0.01
controller: {hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, eps: 0.01}
init: {method: lqr, search_iters: 300, level: 0.95, level_samples: 100000}
train:
  method: certified
  steps: 600
  retrain_steps: 200
  lr: 0.002
  lr_decay: 0.7
  lr_decay_every: 300
  batch: 2048
  size: {target: 0.04, weight: 1.0, samples: 16384}
  local: {weight: 1000.0, mode: linear, points: 16, radius: [1.0, 4.0]}
  time_limit: 1200
certified:
  batch_boxes: 2048
  init_box_size: [0.375, 0.375, 0.785, 2.0, 2.0, 1.5]
  hard_share: 0.75
  split: {max_boxes: 300000}
rho: {mode: fixed, value: 1.0, growth: 1.05, bisect: 3, max_probes: 8, target_step: 0.002}
loop: {rounds: 4}
certify: {backend: auto, time_limit: 240}
verifier: {method: crown, timeout: 900}
roa: {samples: 1000000, trials: 10, plot: false}
output: {dir: ../models/quadrotor2d_M2, verify_spec: quadrotor2d_M2.yaml}
seed: 0
dtype: float32
