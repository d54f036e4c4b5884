# 2D quadrotor, trained pair (M = 3): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --rho 0.55` (seed 0, 8000 steps, 717 s);
# verified at rho 0.65 with the exact-V bounds (docs/synthesis.md, 2D quadrotor; 5063 s, 10.8 M
# domains, one fresh run; at 0.62: 37.94, 3069 s, 8.38 M; at 0.6: 35.02, 2796 s; at 0.55: 28.32).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../models/quadrotor2d_M3/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.65
verifier: {method: crown, timeout: 7200}
roa: {samples: 1000000, trials: 10}
seed: 0
