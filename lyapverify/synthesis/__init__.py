"""Joint synthesis of controllers and generalized Lyapunov certificates (paper §6).

Modules: :mod:`~lyapverify.synthesis.losses` (eq:stability_loss, region loss, L1, the
certified box loss), :mod:`~lyapverify.synthesis.data` (the growing dataset D),
:mod:`~lyapverify.synthesis.boxes` (the training-time partition),
:mod:`~lyapverify.synthesis.models` (Appendix F networks, LQR initialisation),
:mod:`~lyapverify.synthesis.train` (:class:`Synthesizer`),
:mod:`~lyapverify.synthesis.certify` (partition check),
:mod:`~lyapverify.synthesis.runner` (task ``synthesize``: the train -> verify -> retrain ->
grow-rho loop), :mod:`~lyapverify.synthesis.volume_pgd` (``train.method: volume_pgd``: PGD
training with an explicit volume target) and :mod:`~lyapverify.synthesis.staged` (its stages,
witnesses, proof and output, one spec in one process).
"""

from __future__ import annotations


def run(spec, ctx):
    """Task ``synthesize`` (see :func:`lyapverify.synthesis.runner.run`)."""
    from lyapverify.synthesis.runner import run as _run

    return _run(spec, ctx)


__all__ = ["run"]
