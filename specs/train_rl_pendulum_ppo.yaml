# Train the certificate of paper §5 / Table 1 for the shipped SB3 PPO policy on Gymnasium
# Pendulum-v1 (M = 15), plus the one-step baseline (M = 1), then run the sampled check on
# 10,000 fresh states. Appendix D's loss and optimiser with the robust data schedule (fresh
# states every epoch, margin 0.01, mined hard states and perturbations of them); about 25
# minutes on 2 CPU cores (1265 s + 321 s measured). specs/train_rl_pendulum_ppo_paper.yaml
# is the paper-exact recipe (fixed 20,000 rollouts).
# Writes certificate.pt into the run's own artifact folder, never into models/rl/;
# specs/rl_pendulum_ppo.yaml evaluates the shipped one
# (models/rl/pendulum_ppo_certificate.pt) in seconds.
#   lyapverify run specs/train_rl_pendulum_ppo.yaml --json out/train_rl_pendulum_ppo.json
task: rl-certify
env: pendulum
policy: {algo: ppo, file: ../models/rl/pendulum_ppo.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
train: {recipe: robust, n_train: 20000, epochs: 1000, batch_size: 256, lr: 5.0e-4,
        plateau_factor: 0.5, plateau_patience: 500, grad_clip: 5.0, width: 64, depth: 3,
        margin: 0.01, resample_every: 1, mine_every: 10, mine_pool: 100000, mine_keep: 2000,
        mine_local: 4, mine_local_scale: 0.01}
n_test: 10000
seed: 0
