# 2D quadrotor, trained pair (M = 2): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 2 --rho 0.85` (seed 0, 8000 steps, 512 s);
# verified at rho 0.82 with the exact-V bounds and their conditional rows (docs/synthesis.md,
# 2D quadrotor; 5242 s, 13.2 M domains, one fresh run; at 0.8: 52.35, 4097 s, 11.2 M); at 0.85
# the proof was unknown after 5400 s (96.3 % of X proven).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../models/quadrotor2d_M2/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M2/lyapunov.pt}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.82
verifier: {method: crown, timeout: 7200}
roa: {samples: 1000000, trials: 10}
seed: 0
