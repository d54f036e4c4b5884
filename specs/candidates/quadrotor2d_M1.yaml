# 2D quadrotor, trained pair (M = 1): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --steps 16000 --lr-decay-every 2000 --attack-face-starts 0 --rho 0.9` (seed 0, 16000 steps, 456 s);
# CANDIDATE, NOT CERTIFIED: at rho 0.9 the BaB had proven 90.8 % of X after about 40 min (17.1 M domains, 3 jobs on 2 cores) when it was stopped.
# Stop 13: at rho 0.87 the BaB had proven 90.7 % after 10 min (5.4 M domains), stuck on theta_dot's upper exit at x_{k+1}.
# Verify with `lyapverify run specs/candidates/quadrotor2d_M1.yaml --json OUT` (hours on 2 cores; --resume continues after a timeout; docs/synthesis.md).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M1/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M1/lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.9
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
