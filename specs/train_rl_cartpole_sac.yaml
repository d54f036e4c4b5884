# Train the certificate of paper §5 / Table 1 for the shipped SB3 SAC policy on the cartpole
# swing-up (DeepMind Control's physics, reimplemented in lyapverify/systems/cartpole.py; action
# repeat 8), M = 20, delta = 0.5, plus the one-step baseline (M = 1), then the sampled check on
# 10^6 fresh states. About 25 minutes on 2 CPU cores (1099 s + 308 s measured, and 104 s for
# the 10^6 test states).
# Writes certificate.pt into the run's own artifact folder, never into models/rl/;
# specs/rl_cartpole_sac.yaml evaluates the shipped one (models/rl/cartpole_sac_certificate.pt).
#   lyapverify run specs/train_rl_cartpole_sac.yaml --json out/train_rl_cartpole_sac.json
task: rl-certify
env: cartpole
policy: {algo: sac, file: ../models/rl/cartpole_sac.zip}
M: 20
alpha: 0.02
beta: 0.01
delta: 0.5
baseline_M: 1
train: {recipe: paper, n_train: 20000, epochs: 1000, batch_size: 256, lr: 5.0e-4, plateau_factor: 0.5,
        plateau_patience: 500, grad_clip: 5.0, width: 64, depth: 3}
n_test: 1000000
seed: 0
