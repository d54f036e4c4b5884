# Stop 24: moved here from specs/quadrotor2d_M2.yaml (report docs/reports/candidates/quadrotor2d_dt005_M2.json).
# Its plant is the DEFAULT quadrotor2d (explicit Euler, dt 0.05), not Yang et al.'s benchmark plant
# (dt 0.01, midpoint positions) that the paper's Table 3 used; the Table 3 rows are now on that plant.
# Paths below that name specs/quadrotor2d_M<M>.yaml mean this file's old place.
# 2D quadrotor, trained pair (M = 2): controller one hidden layer of 8 (LeakyReLU) with the
# theta_dot rate guard (nets.RateGuard, no parameters: theta_dot_{k+1} held 0.03 inside X), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 2 --steps 2500 --guard-margin 0.03 --attack-steps 100 --pocket-boxes --init specs/quadrotor2d_M3.yaml --threads 2`
# (seed 0, 2500 steps, 1074 s with a test run on the cores; stop 22, with --models/--spec pointed at a scratch dir, then copied):
# warm-started from the shipped M = 3 pair, trained with the guard on, the selection attack also
# searching the pocket boxes where every earlier pair failed first (POCKETS in the tool).
# Verified at rho 1.0 with the exact-V bounds (docs/synthesis.md, 2D quadrotor; stop 22:
# `lyapverify batch <this spec> --workers 2 --split always`, 2398 s on the 2 cores, 16.9 M domains): 80.04 ± 0.40 of 2714.
# First violation found: falsified_level (16384 x 100) 1.040; none in the pocket boxes at 1.0.
# The stop-18 pair it replaced (65.79 at 0.88) is specs/candidates/quadrotor2d_M2.yaml.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_dt005_M2/controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_dt005_M2/lyapunov.pt}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.0
verifier: {method: crown, timeout: 5400}
roa: {samples: 1000000, trials: 10}
seed: 0
