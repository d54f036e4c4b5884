# Beyond the paper: prove F <= 0 (eq:lyapunov_residual, M = 15, sigma(x) from the step-weight
# network with its softmax inside the graph) for the paper-recipe PPO pendulum certificate
# (models/rl/pendulum_ppo_paper_certificate.pt, from specs/train_rl_pendulum_ppo_paper.yaml), by
# branch and bound on the exported 15-step graph, over [-pi, pi] x [-8, 8] minus the open box
# max(|theta|, |theta_dot|) < 0.05. Loads the certificate (no training); 27.5 minutes of BaB.
#   lyapverify run specs/rl_pendulum_ppo_paper_formal.yaml --json out/rl_pendulum_ppo_paper_formal.json
task: rl-certify
env: pendulum
policy: {algo: ppo, file: ../models/rl/pendulum_ppo.zip}
M: 15
alpha: 0.02
beta: 0.01
delta: 0.05
baseline_M: null
certificate: ../models/rl/pendulum_ppo_paper_certificate.pt
n_test: 10000
figures: false
exports: false
formal: {budget_s: 1650, method: crown-forward, batch_size: 2048, presplit: 1024,
         min_width: 1.0e-4, dtype: float32, attack_interval: 8, check_samples: 20000}
seed: 0
