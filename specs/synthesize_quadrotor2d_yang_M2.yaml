# 2D quadrotor on Yang et al.'s plant (dt 0.01, midpoint position step), M = 2: joint synthesis of the
# controller (one hidden layer of 8, LeakyReLU) and a quadratic V by PGD training with an
# explicit volume target (train.method volume_pgd; docs/synthesis.md, "2D quadrotor").
# `lyapverify run specs/synthesize_quadrotor2d_yang_M2.yaml` computes the LQR start, runs the
# stages below in order (the last one with this spec's M), proves the kept pair at the first
# level of volume_pgd.rho that the verifier proves, and writes it with its verify spec into
# output.dir, a fresh folder.
task: synthesize
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
alpha_train: 0.01
controller: {hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic}
init: {method: lqr, search_iters: 300, level_samples: 100000}
train: {method: volume_pgd}
volume_pgd:
  start: {M: 1, level: verified, timeout: 1500, clip: [theta_dot]}
  stages:
    - {M: 3, steps: 6000}
    - {M: 2, steps: 2500, guard: {state: theta_dot, margin: 0.03}, attack: {steps: 100},
       select_from: 500}
  rho: [1.01, 1.0]
verifier: {method: crown, timeout: 7200}
roa: {samples: 1000000, trials: 10, plot: false}
output: {dir: ../lyapverify_out/quadrotor2d_yang_M2, verify_spec: ../lyapverify_out/quadrotor2d_yang_M2/verify.yaml}
seed: 0
