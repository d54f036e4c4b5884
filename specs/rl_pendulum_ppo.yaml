# Paper §5 / Table 1: the sampled check of the shipped generalized Lyapunov certificate
# (models/rl/pendulum_ppo_certificate.pt, robust recipe) for the shipped SB3 PPO policy on
# Gymnasium Pendulum-v1, M = 15, and of its one-step baseline (M = 1), on 10,000 fresh test
# states, with Figures 3-5 and the ONNX exports. Loads the certificate: seconds, no training.
# Status holds_on_samples means F <= 0 at every test state; that is not a proof
# (specs/rl_pendulum_ppo_formal.yaml is the formal one). specs/train_rl_pendulum_ppo.yaml
# trains the certificate again.
#   lyapverify run specs/rl_pendulum_ppo.yaml --json out/rl_pendulum_ppo.json
task: rl-certify
env: pendulum
policy: {algo: ppo, file: ../models/rl/pendulum_ppo.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: 1
certificate: ../models/rl/pendulum_ppo_certificate.pt
n_test: 10000
seed: 0
