# The stop-24 M = 1 row (moved here in stop 25, when the row's pair was retrained from it; see
# specs/quadrotor2d_M1.yaml and docs/synthesis.md).
# 2D quadrotor on Yang et al.'s benchmark plant (dt 0.01, midpoint position step; the plant the
# paper's Table 3 used, docs/verify.md), trained pair (M = 1): controller one hidden layer of 8
# (LeakyReLU) with the theta_dot rate guard, V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 1 --steps 6000 --guard-margin 0.03 --attack-steps 100
# --select-from 500 --init specs/quadrotor2d_M3.yaml --lqr-spec specs/quadrotor2d_yang_lqr_M1.yaml`
# (seed 0, 6000 steps, 475 s, best at step 5700; stop 24, into a scratch dir with --models/--spec, then
# copied): warm-started from the M = 3 pair, so it is not the equal-budget M = 1 comparison
# (docs/synthesis.md). Verified at rho 1.05 (stop 24: `lyapverify batch <this spec> --workers 2 --split
# always`, 1274 s on the 2 cores, 21.2 M domains): 99.13 +- 0.44 of 2714 (paper: 103.5 +- 1.8). At rho
# 1.07 the verifier found a real decrease failure at V = 1.0697 (report
# docs/reports/candidates/quadrotor2d_M1_yang_rho1.07_falsified.json); PGD near it finds failures down
# to V = 1.058.
# Report: docs/reports/candidates/quadrotor2d_M1_yang_stop24.json.
task: verify
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
controller: {state_dict: ../../models/candidates/quadrotor2d_M1_yang_stop24/controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M1_yang_stop24/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.05
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
