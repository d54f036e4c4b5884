# 2D quadrotor on the paper's plant (Appendix F: dt 0.05, explicit Euler), M = 3: joint synthesis of the
# controller (one hidden layer of 8, LeakyReLU) and a quadratic V by PGD training with an
# explicit volume target (train.method volume_pgd; docs/synthesis.md, "2D quadrotor").
# `lyapverify run specs/synthesize_quadrotor2d_M3.yaml` computes the LQR start, runs the
# stages below in order (the last one with this spec's M), proves the kept pair at the first
# level of volume_pgd.rho that the verifier proves, and writes it with its verify spec into
# output.dir, a fresh folder.
task: synthesize
system: {name: quadrotor2d}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
alpha_train: 0.01
controller: {hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic}
init: {method: lqr, search_iters: 300, level_samples: 100000}
train: {method: volume_pgd}
volume_pgd:
  start: {M: 1, level: verified, timeout: 1500, clip: [theta_dot]}
  stages:
    - {M: 1, steps: 8000, level: sampled, face_weight: 0.0, pgd_levels: top}
    - {M: 3, steps: 6000, lyapunov_scale: 0.7437}
  rho: [0.955, 0.94]
verifier: {method: crown, timeout: 7200}
roa: {samples: 1000000, trials: 10, plot: false}
output: {dir: ../lyapverify_out/quadrotor2d_M3, verify_spec: ../lyapverify_out/quadrotor2d_M3/verify.yaml}
seed: 0
