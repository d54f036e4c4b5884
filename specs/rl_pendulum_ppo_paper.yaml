# Paper §5 / Table 1 with the paper-exact recipe (Appendix D): 20,000 fixed training
# rollouts, no margin, no mining. Compare specs/rl_pendulum_ppo.yaml (robust, the default).
#   lyapverify run specs/rl_pendulum_ppo_paper.yaml --json out/rl_pendulum_ppo_paper.json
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
