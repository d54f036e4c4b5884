# 2D quadrotor, trained pair (M = 2): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 2 --rho 0.85` (seed 0, 8000 steps, 512 s);
# CANDIDATE, NOT CERTIFIED: at rho 0.85 the BaB was unknown at its 5400 s timeout, 96.3 % of X proven (21.5 M domains, 2-3 jobs on 2 cores).
# Verify with `lyapverify run specs/candidates/quadrotor2d_M2.yaml --json OUT` (hours on 2 cores; --resume continues after a timeout; docs/synthesis.md).
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M2/controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M2/lyapunov.pt}
condition: {M: 2, sigma: [0.4, 1.6], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.85
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
