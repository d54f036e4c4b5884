# Test fixture (tests/test_attack.py): a 2D quadrotor pair on the default plant (dt 0.05, explicit
# Euler) with the theta_dot rate guard, M = 3. Its M = 3 condition holds at rho 0.955 and fails in a
# small pocket (theta ~ +-0.8, z_dot ~ -1.2, theta_dot ~ -+2.93) at V ~ 0.964, which a plain PGD
# search misses and the refined search finds.
task: verify
system: {name: quadrotor2d}
controller: {state_dict: controller.pt, hidden: [8], activation: leaky_relu, guard: {state: theta_dot, margin: 0.03}}
lyapunov: {type: quadratic, state_dict: lyapunov.pt}
condition: {M: 3, sigma: [0.3, 1.5, 1.2], alpha: 0.001, origin_box: 0.01, tolerance: 0.0}
rho: 0.955
verifier: {method: crown, timeout: 12000}
roa: {samples: 1000000, trials: 10}
seed: 0
