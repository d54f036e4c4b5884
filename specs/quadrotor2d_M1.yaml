# 2D quadrotor on Yang et al.'s benchmark plant (dt 0.01, midpoint position step; the plant the
# paper's Table 3 used, docs/verify.md), trained pair (M = 1): controller one hidden layer of 8
# (LeakyReLU) with the theta_dot rate guard at margin 0.01, V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --steps 2000 --rho 1.0 --guard-margin 0.01 --lr 0.0005
# --delta 0.1 --attack-steps 100 --init specs/candidates/quadrotor2d_M1_yang_stop24.yaml
# --lyapunov-scale 0.926 --lqr-spec specs/quadrotor2d_yang_lqr_M1.yaml --select-from 100 --witness
# docs/reports/candidates/quadrotor2d_M1_yang_rho1.07_falsified.json
# docs/reports/candidates/quadrotor2d_M1_yang_guard0.01_rho1.08_falsified.json
# docs/reports/candidates/quadrotor2d_M1_yang_guard0.01_rho1.07_falsified.json`
# (seed 0, 2000 steps, 488 s, best at step 1500; stop 25, into a scratch dir with --models/--spec, then
# copied; the --init pair was at specs/quadrotor2d_M1.yaml when it ran, as models/quadrotor2d_M1/
# train.json records). It fine-tunes the stop-24 row's pair with V scaled so that its level 1.08 is
# level 1, PGD starts around the verifier's three counterexamples to it (the --witness reports) and
# the guard at margin 0.01. Verified at rho 1.0 (stop 25: `lyapverify batch <this spec> --workers 2
# --split always`, 1540 s on the 2 cores, 28.1 M domains): 105.98 +- 0.51 of 2714 (paper: 103.5 +-
# 1.8). PGD finds a failure at V = 1.0106 (an x = 0.75 face exit).
# Report: docs/reports/quadrotor2d_M1.json.
task: verify
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
controller: {onnx: ../models/quadrotor2d_M1/controller.onnx}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M1/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.0
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
