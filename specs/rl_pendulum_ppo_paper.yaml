# Paper §5 / Table 1: the sampled check of the shipped paper-recipe certificate
# (models/rl/pendulum_ppo_paper_certificate.pt: Appendix D exactly, 20,000 fixed training
# rollouts) for the shipped SB3 PPO policy on Gymnasium Pendulum-v1, M = 15, and of its
# one-step baseline (M = 1), on 10,000 fresh test states. Loads the certificate: seconds, no
# training. specs/train_rl_pendulum_ppo_paper.yaml trains it again; compare
# specs/rl_pendulum_ppo.yaml (the robust recipe).
#   lyapverify run specs/rl_pendulum_ppo_paper.yaml --json out/rl_pendulum_ppo_paper.json
task: rl-certify
env: pendulum
policy: {algo: ppo, file: ../models/rl/pendulum_ppo.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
certificate: ../models/rl/pendulum_ppo_paper_certificate.pt
n_test: 10000
seed: 0
