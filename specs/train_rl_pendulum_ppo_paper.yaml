# Train the certificate of paper §5 / Table 1 for the shipped SB3 PPO policy on Gymnasium
# Pendulum-v1 with the paper-exact recipe (Appendix D): 20,000 fixed training rollouts, no
# margin, no mining; plus the one-step baseline (M = 1), then the sampled check on 10,000
# fresh states. About 30 minutes on 2 CPU cores (1248 s + 532 s measured).
# specs/train_rl_pendulum_ppo.yaml is the robust recipe.
# Writes certificate.pt into the run's own artifact folder, never into models/rl/;
# specs/rl_pendulum_ppo_paper.yaml evaluates the shipped one
# (models/rl/pendulum_ppo_paper_certificate.pt) in seconds.
#   lyapverify run specs/train_rl_pendulum_ppo_paper.yaml --json out/train_rl_pendulum_ppo_paper.json
task: rl-certify
env: pendulum
policy: {algo: ppo, file: ../models/rl/pendulum_ppo.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
train: {recipe: paper, n_train: 20000, epochs: 1000, batch_size: 256, lr: 5.0e-4,
        plateau_factor: 0.5, plateau_patience: 500, grad_clip: 5.0, width: 64, depth: 3}
n_test: 10000
seed: 0
