# Paper §5 / Table 1: generalized Lyapunov certificate for the shipped SB3 SAC policy on
# Gymnasium Pendulum-v1, plus the one-step baseline (M=1). Appendix D's loss and optimiser
# with the robust data schedule (fresh states every epoch, margin 0.01, mined hard states
# and perturbations of them);
# specs/rl_pendulum_sac_paper.yaml is the paper-exact recipe (fixed 20,000 rollouts).
#   lyapverify run specs/rl_pendulum_sac.yaml --json out/rl_pendulum_sac.json
task: rl-certify
env: pendulum
policy: {algo: sac, file: ../models/rl/pendulum_sac.zip}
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
