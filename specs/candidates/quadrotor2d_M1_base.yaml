# 2D quadrotor, trained pair (M = 1): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# The shipped M = 1 pair until stop 19 (then specs/quadrotor2d_M1.yaml), and the start of the shipped
# M = 1, 2 and 3 pairs (`tools/train_quadrotor2d.py --init specs/candidates/quadrotor2d_M1_base.yaml`).
# Written by `python tools/train_quadrotor2d.py --rho 0.7 --level sampled --face-weight 0 --pgd-levels top` (seed 0, 8000 steps, 383 s);
# verified with the exact-V bounds at rho 0.745 (docs/synthesis.md, 2D quadrotor; 3619 + 1188 s in
# one --resume, 24.0 M domains; at 0.72: 64.06, 744 s, 6.5 M domains).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M1_base/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M1_base/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.745
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
