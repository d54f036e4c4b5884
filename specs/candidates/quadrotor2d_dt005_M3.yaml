# Stop 24: moved here from specs/quadrotor2d_M3.yaml (report docs/reports/candidates/quadrotor2d_dt005_M3.json).
# Its plant is the DEFAULT quadrotor2d (explicit Euler, dt 0.05), not Yang et al.'s benchmark plant
# (dt 0.01, midpoint positions) that the paper's Table 3 used; the Table 3 rows are now on that plant.
# Paths below that name specs/quadrotor2d_M<M>.yaml mean this file's old place.
# 2D quadrotor, trained pair (M = 3): controller one hidden layer of 8 (LeakyReLU) with a
# theta_dot rate guard (nets.RateGuard, no parameters: theta_dot_{k+1} held 0.03 inside X), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --steps 6000 --init specs/candidates/quadrotor2d_M1_base.yaml --lyapunov-scale 0.7436893203883496` (seed 0, 6000 steps, 452 s):
# warm-started from the base M = 1 pair (specs/candidates/quadrotor2d_M1_base.yaml, 69.15 at 0.745), its V scaled by 0.744.
# The guard was added after training (stop 21; the weights are unchanged).
# Verified at rho 0.955 with the exact-V bounds (docs/synthesis.md, 2D quadrotor; stop 23:
# `lyapverify batch <this spec> --workers 2 --split always`, 1966 s on the 2 cores, 12.5 M domains): 83.71 ± 0.32 of 2714.
# At rho 0.94 (stop 21, 2040 s, 9.73 M domains): 80.81 ± 0.28; report docs/reports/candidates/quadrotor2d_M3_rho0.94.json.
# Without the guard (stop 19/20): verified at 0.89 (71.36, 4640 s), falsified at 0.92 (x_{k+1} leaves X
# through theta_dot = 3 at V = 0.91995; the guard removes that exit). With the guard a PGD search
# restricted to theta ~ +-0.8, z_dot ~ -1.2, theta_dot ~ -+2.9 finds a decrease failure at V = 0.9665.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_dt005_M3/controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_dt005_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.955
verifier: {method: crown, timeout: 12000}
roa: {samples: 1000000, trials: 10}
seed: 0
