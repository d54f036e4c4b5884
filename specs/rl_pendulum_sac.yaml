# Paper §5 / Table 1: generalized Lyapunov certificate for the shipped SB3 SAC policy on
# Gymnasium Pendulum-v1 (Appendix D hyperparameters, the paper recipe), plus the one-step
# baseline (M=1).
#   lyapverify run specs/rl_pendulum_sac.yaml --json out/rl_pendulum_sac.json
task: rl-certify
env: pendulum
policy: {algo: sac, file: ../models/rl/pendulum_sac.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
train: {recipe: paper, n_train: 20000, epochs: 1000, batch_size: 256, lr: 5.0e-4, plateau_factor: 0.5,
        plateau_patience: 500, grad_clip: 5.0, width: 64, depth: 3}
n_test: 10000
seed: 0
