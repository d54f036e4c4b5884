"""Certificates for fixed RL policies (paper §5).

* :mod:`lyapverify.rl.policies` — a policy π with its value function J, from an SB3 zip
  (PPO: the critic; SAC: min(Q1, Q2) at the deterministic action), ONNX files or callables;
* :mod:`lyapverify.rl.envs` — Gymnasium environments for the built-in systems;
* :mod:`lyapverify.rl.train` — SB3 training of the shipped policies and their success rate;
* :mod:`lyapverify.rl.certificate` — V (eq:practical_V), σ, F (eq:lyapunov_residual) and
  their training (eq:training_loss);
* :mod:`lyapverify.rl.certify` — the ``rl-certify`` task: Tables 1–2, Figures 3–5, ONNX exports.
"""
