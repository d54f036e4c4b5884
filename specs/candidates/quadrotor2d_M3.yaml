# 2D quadrotor, trained pair (M = 3): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --rho 0.7` (seed 0, 8000 steps, 676 s);
# CANDIDATE, NOT CERTIFIED: the BaB had proven 92.6 % of X after about 5800 s over rho 0.85 -> 0.8 -> 0.7 (one tree, --resume; 19.2 M domains, 2-3 jobs on 2 cores) when it was stopped.
# Stop 13: a fresh run at rho 0.7 had proven 93.5 % after about 35 min (4.5 M domains), stuck on theta_dot's lower exit at x_{k+1..k+3}.
# Verify with `lyapverify run specs/candidates/quadrotor2d_M3.yaml --json OUT` (hours on 2 cores; --resume continues after a timeout; docs/synthesis.md).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M3/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M3/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.7
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
