# Test fixture (tests/test_oracle_quadratic.py): a 2D quadrotor pair on the default plant (dt 0.05,
# explicit Euler), M = 1, without a rate guard, whose set of states that no admissible control can
# save is thin: a 100 000-sample search finds bad states only above the level that a targeted
# attack reaches. Not a verified pair.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: controller.pt, hidden: [8], activation: leaky_relu}
lyapunov: {type: quadratic, state_dict: lyapunov.pt}
condition: {M: 1, sigma: [1.0], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.9
verifier: {method: crown, timeout: 3600}
roa: {samples: 1000000, trials: 10}
seed: 0
