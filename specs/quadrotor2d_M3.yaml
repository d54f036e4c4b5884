# 2D quadrotor, trained pair (M = 3): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --steps 6000 --init specs/candidates/quadrotor2d_M1_base.yaml --lyapunov-scale 0.7436893203883496` (seed 0, 6000 steps, 452 s):
# warm-started from the base M = 1 pair (specs/candidates/quadrotor2d_M1_base.yaml, 69.15 at 0.745), its V scaled by 0.744.
# Verified at rho 0.89 with the exact-V bounds (docs/synthesis.md, 2D quadrotor; stop 19:
# `lyapverify batch <this spec> --workers 2 --split always`, 4640 s on the 2 cores, 23.4 M domains):
# 71.36 of 2714 (at 0.85: 64.19, 4495 s, 16.1 M; at 0.8: 55.73, 4462 s, 11.1 M; single-process runs).
# At 0.92 (stop 20, the same command, 6986 s, 30.2 M domains): falsified, x_{k+1} leaves X
# through theta_dot = 3 at V = 0.91995 (a box centre; PGD had found no violation below 1.0036).
# The stop-16 pair: 42.45 at 0.65.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../models/quadrotor2d_M3/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.89
verifier: {method: crown, timeout: 12000}
roa: {samples: 1000000, trials: 10}
seed: 0
