# Paper §5 / Table 1: the sampled check of the shipped certificate
# (models/rl/pendulum_sac_certificate.pt, paper recipe) for the shipped SB3 SAC policy on
# Gymnasium Pendulum-v1, M = 15, and of its one-step baseline (M = 1), on 10,000 fresh test
# states. Loads the certificate: seconds, no training. specs/train_rl_pendulum_sac.yaml
# trains it again.
#   lyapverify run specs/rl_pendulum_sac.yaml --json out/rl_pendulum_sac.json
task: rl-certify
env: pendulum
policy: {algo: sac, file: ../models/rl/pendulum_sac.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
certificate: ../models/rl/pendulum_sac_certificate.pt
n_test: 10000
seed: 0
