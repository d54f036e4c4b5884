# Joint synthesis (paper §6) on path tracking (Appendix F dynamics): controller 4 x 8 LeakyReLU
# (|u| <= 0.84) and quadratic V, for the M = 2 condition, sigma = (0.4, 1.6), by certified training
# on CROWN bounds of the unrolled condition (train.method certified; docs/synthesis.md).
# `lyapverify run specs/synthesize_path_tracking_M2.yaml` trains, proves the pair with the verifier
# and writes it with its verify spec into output.dir, lyapverify_out/path_tracking_M2/ (a fresh
# folder; `--force` replaces its files, `--resume` continues a run). At seed 0 this spec trained the
# shipped pair models/path_tracking_M2/ (rho 0.296315, 24.49 +- 0.02 of 36;
# specs/path_tracking_M2.yaml, models/path_tracking_M2/meta.json).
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
output: {dir: ../lyapverify_out/path_tracking_M2, verify_spec: ../lyapverify_out/path_tracking_M2/verify.yaml}
seed: 0
dtype: float64
