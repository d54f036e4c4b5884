# Stop 24: moved here from specs/quadrotor2d_M1.yaml (report docs/reports/candidates/quadrotor2d_dt005_M1.json).
# Its plant is the DEFAULT quadrotor2d (explicit Euler, dt 0.05), not Yang et al.'s benchmark plant
# (dt 0.01, midpoint positions) that the paper's Table 3 used; the Table 3 rows are now on that plant.
# Paths below that name specs/quadrotor2d_M<M>.yaml mean this file's old place.
# 2D quadrotor, trained pair (M = 1): controller one hidden layer of 8 (LeakyReLU) with the theta_dot
# rate guard, V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 1 --steps 2500 --guard-margin 0.03 --attack-steps 100
# --pocket-boxes --init specs/quadrotor2d_M2.yaml` (seed 0, 2500 steps, 803 s; stop 23, into a scratch dir
# with --models/--spec, then copied): warm-started from the shipped M = 2 pair (itself from the M = 3
# pair), so it is not the equal-budget M = 1 comparison (that is specs/candidates/quadrotor2d_M1_stop19.yaml,
# 70.94 at 0.925). Verified at rho 0.95 (stop 23: `lyapverify batch <this spec> --workers 2 --split always`,
# 466 s on the 2 cores, 9.98 M domains): 75.46 of 2714. falsified_level (16384 x 100) 0.9917; the
# pocket-box search found decrease failures at V = 0.9597, so 0.95 is near this pair's top.
# Report: docs/reports/candidates/quadrotor2d_dt005_M1.json.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_dt005_M1/controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_dt005_M1/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.95
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
