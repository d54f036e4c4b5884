# 2D quadrotor, trained pair (M = 1): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# CANDIDATE: the shipped M = 1 row from stop 19 to stop 22 (replaced in stop 23 by a pair warm-started from M = 2).
# Written by `python tools/train_quadrotor2d.py --steps 6000 --init specs/candidates/quadrotor2d_M1_base.yaml --lyapunov-scale 0.7436893203883496`
# (seed 0, 6000 steps, 585 s; stop 19, into a scratch dir with --models/--spec, then copied; its train.json
# names the start `specs/quadrotor2d_M1.yaml`, which held that base pair until stop 19): the M = 3 pair's
# warm start with the same budget at M = 1. Verified at rho 0.925 with the exact-V bounds
# (docs/synthesis.md, 2D quadrotor; stop 19: `lyapverify batch <this spec> --workers 2 --split always`,
# 643 s on the 2 cores, 7.96 M domains): 70.94 of 2714 (at 0.89: 64.85, 549 s). At 0.935 and 0.95:
# falsified, decrease failures at V = 0.934 and 0.946. The base pair: 69.15 at 0.745.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M1_stop19/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M1_stop19/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.925
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
