# Paper §5 / Table 1: the sampled check of the shipped certificate
# (models/rl/cartpole_sac_certificate.pt, paper recipe) for the shipped SB3 SAC policy on the
# cartpole swing-up (DeepMind Control's physics, reimplemented in lyapverify/systems/cartpole.py;
# action repeat 8), M = 20, delta = 0.5, and of its one-step baseline (M = 1), on 10^4 fresh
# test states, with Figures 3-5 and the ONNX exports. Loads the certificate: no training.
# Table 1 tests 10^6 states (n_test: 1000000, as specs/train_rl_cartpole_sac.yaml does, which
# trains the certificate again); that evaluation takes minutes.
#   lyapverify run specs/rl_cartpole_sac.yaml --json out/rl_cartpole_sac.json
task: rl-certify
env: cartpole
policy: {algo: sac, file: ../models/rl/cartpole_sac.zip}
M: 20
alpha: 0.02
beta: 0.01
delta: 0.5
baseline_M: 1
certificate: ../models/rl/cartpole_sac_certificate.pt
n_test: 10000
seed: 0
