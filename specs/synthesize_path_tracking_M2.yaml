# Joint synthesis (paper §6) of the path-tracking controller (4 layers of width 8, LeakyReLU,
# |u| <= 0.84; Appendix F dynamics, curvature_form paper) and a quadratic Lyapunov function
# with the M = 2 condition, sigma = (0.4, 1.6), by certified training on CROWN bounds of
# the unrolled condition. `lyapverify run specs/synthesize_path_tracking_M2.yaml` trains,
# verifies and writes models/path_tracking_M2/ and specs/path_tracking_M2.yaml.
task: synthesize
system: {name: path_tracking}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
alpha_train: 0.01
controller: {hidden: [8, 8, 8], activation: leaky_relu}
lyapunov: {type: quadratic, eps: 0.01}
init: {method: lqr, Q: [1, 1], R: [1], search_iters: 200, level: 0.95, level_samples: 50000}
train:
  method: certified
  steps: 600
  retrain_steps: 200
  lr: 0.002
  lr_decay: 0.7
  lr_decay_every: 300
  size: {target: 0.8, weight: 1.0}
  time_limit: 1500
certified: {batch_boxes: 512, init_box_size: 0.5, hard_share: 0.75, split: {max_boxes: 120000}}
rho: {mode: fixed, value: 1.0, growth: 1.05, bisect: 3, max_probes: 8, target_step: 0.005}
loop: {rounds: 6, patience: 2}
certify: {backend: auto, time_limit: 300}
verifier: {method: crown, timeout: 900}
roa: {samples: 1000000, trials: 10}
output: {dir: ../models/path_tracking_M2, verify_spec: path_tracking_M2.yaml}
seed: 0
dtype: float64
