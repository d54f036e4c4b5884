# 2D quadrotor on Yang et al.'s benchmark plant (dt 0.01, midpoint position step; the plant the
# paper's Table 3 used, docs/verify.md), trained pair (M = 3): controller one hidden layer of 8
# (LeakyReLU) with the theta_dot rate guard added after training (nets.RateGuard, no parameters:
# theta_dot_{k+1} held 0.03 inside X), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --steps 6000 --lqr-spec
# specs/quadrotor2d_yang_lqr_M1.yaml` (seed 0, 6000 steps, 857 s, best at step 2900; stop 24, into a
# scratch dir with --models/--spec, then copied): from the LQR reference pair, the tool's defaults.
# Verified at rho 1.02 (stop 24: `lyapverify batch <this spec> --workers 1 --split always`, 2761 s
# on one core shared with other jobs, 6.48 M domains): 115.84 +- 0.48 of 2714 (paper: 113.7 +- 2.0).
# Report: docs/reports/quadrotor2d_M3.json.
task: verify
system: {name: quadrotor2d, params: {dt: 0.01, position_integration: midpoint}}
controller: {onnx: ../models/quadrotor2d_M3/controller.onnx}
lyapunov: {type: quadratic, state_dict: ../models/quadrotor2d_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 1.02
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
