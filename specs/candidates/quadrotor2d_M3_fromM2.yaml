# 2D quadrotor, trained pair (M = 3): controller one hidden layer of 8 (LeakyReLU), V = x^T P x.
# Written by `python tools/train_quadrotor2d.py --M 3 --steps 2500 --guard-margin 0.03 --attack-steps 100 --pocket-boxes --init specs/quadrotor2d_M2.yaml` (seed 0, 2500 steps, 1284 s);
# CANDIDATE, FALSIFIED at rho 0.975 (stop 23): the verifier found, at a box centre after 1083 s
# (`lyapverify batch <this spec> --workers 2 --split always`, 3.04 M domains), a float64-confirmed
# decrease failure at V = 0.965, x = (0.149, 0.047, 0.712, 0.4375, -1.375, -1.125): there the
# rate guard holds theta_dot at -2.97 for all three steps. falsified_level (16384 x 100) had said 0.990
# and the pocket-box search found nothing at 0.975. Below 0.965 the sampled volume (< 80) does not
# pass the M = 3 row of stop 21 (80.81 at 0.94; 83.71 at 0.955 since stop 23). Report: docs/reports/candidates/quadrotor2d_M3_fromM2_rho0.975_falsified.json.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: ../../models/candidates/quadrotor2d_M3_fromM2/controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: ../../models/candidates/quadrotor2d_M3_fromM2/lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.975
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
