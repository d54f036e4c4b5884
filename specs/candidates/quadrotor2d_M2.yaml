# The stop-18 M = 2 pair, the shipped M = 2 row until stop 22 (specs/quadrotor2d_M2.yaml replaced it).
# 2D quadrotor, trained pair (M = 2): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 2 --steps 6000 --init specs/candidates/quadrotor2d_M1_base.yaml --lyapunov-scale 0.7436893203883496`
# (seed 0, 6000 steps, 423 s; stop 18, with --models/--spec pointed at a scratch dir, then copied):
# warm-started from the base M = 1 pair (specs/candidates/quadrotor2d_M1_base.yaml, 69.15 at 0.745), its V scaled by 0.744, as the M = 3 pair.
# Verified at rho 0.88 with the exact-V bounds (docs/synthesis.md, 2D quadrotor; 2459 s, 14.3 M
# domains, one fresh run, 2 jobs on the 2 cores): 65.79 of 2714 (at 0.84: 58.91, 1781 s, 10.1 M).
# At 0.91: falsified (stop 19), a decrease failure at V = 0.909. The stop-12 pair: 55.50 at 0.82.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M2/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M2/lyapunov.pt}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.88
verifier: {method: crown, timeout: 7200}
roa: {samples: 1000000, trials: 10}
seed: 0
