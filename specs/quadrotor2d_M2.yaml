# 2D quadrotor on Yang et al.'s benchmark plant (dt 0.01, midpoint position step; the plant the
# paper's Table 3 used, docs/verify.md), M = 2: the weights of the M = 3 row (specs/quadrotor2d_M3.yaml,
# trained with the M = 3 loss by `python tools/train_quadrotor2d.py --M 3 --steps 6000 --lqr-spec
# specs/quadrotor2d_yang_lqr_M1.yaml`, 857 s; copied to models/quadrotor2d_M2/) with the theta_dot rate
# guard, proven here with the M = 2 condition and the paper's sigma (0.4, 1.6). No M = 2 training was
# needed: PGD finds no M = 2 violation of this pair below 1.05.
# Verified at rho 1.01 (stop 24: `lyapverify batch <this spec> --workers 1 --split always`, 1840 s on
# one core shared with other jobs, 7.36 M domains): 113.42 +- 0.45 of 2714 (paper: 109.1 +- 2.0). At rho
# 1.02 the verifier found a real decrease failure at V = 1.0195 (974 s; docs/synthesis.md; report docs/reports/candidates/quadrotor2d_M2_yang_rho1.02_falsified.json).
# Report: docs/reports/quadrotor2d_M2.json.
task: verify
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
controller: {onnx: ../models/quadrotor2d_M2/controller.onnx}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M2/lyapunov.pt}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.01
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
