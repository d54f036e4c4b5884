# Paper §5 / Table 1: certificate for the shipped SB3 SAC policy on the cartpole swing-up
# (DeepMind Control's physics, reimplemented in lyapverify/systems/cartpole.py; action
# repeat 8), M = 20, delta = 0.5, 10^6 test states.
#   lyapverify run specs/rl_cartpole_sac.yaml --json out/rl_cartpole_sac.json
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
