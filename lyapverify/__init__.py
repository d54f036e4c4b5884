"""lyapverify: certify stability of learned controllers with generalized Lyapunov functions.

Public library entry points (see README; ``dir(lyapverify)`` lists them):

- ``compute_bounds(model, lower, upper, method="crown")``: IBP / CROWN / alpha-CROWN bounds.
- ``find_counterexamples(...)``: PGD search for states violating the M-step condition.
- ``verify(...)``: run a verification job (spec path, spec or ``VerificationProblem``) and
  get its :class:`VerifyResult`.
- ``VerificationProblem``, ``get_system``, ``nets``: build a problem from torch modules.
- ``load_spec(path)``: validate a YAML job spec; ``run_spec(path, **options)``: run it as
  ``lyapverify run`` does and get its JSON report.
- The errors a user meets: ``LyapverifyError`` and its subclasses ``UserError``,
  ``SpecError``, ``ModelError``, ``UnsupportedOperatorError``.

Names are imported on first use, so that ``import lyapverify`` stays cheap.
"""

from __future__ import annotations

import importlib
import os

from lyapverify.version import __version__ as __version__

# public name -> (module, attribute; None: the module itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "compute_bounds": ("lyapverify.bounds", "compute_bounds"),
    "find_counterexamples": ("lyapverify.attack", "find_counterexamples"),
    "verify": ("lyapverify.verifier", "verify"),
    "VerifyResult": ("lyapverify.verifier", "VerifyResult"),
    "VerificationProblem": ("lyapverify.problem", "VerificationProblem"),
    "get_system": ("lyapverify.systems", "get_system"),
    "nets": ("lyapverify.nets", None),
    "load_spec": ("lyapverify.spec", "load_spec"),
    "LyapverifyError": ("lyapverify.errors", "LyapverifyError"),
    "UserError": ("lyapverify.errors", "UserError"),
    "SpecError": ("lyapverify.errors", "SpecError"),
    "ModelError": ("lyapverify.errors", "ModelError"),
    "UnsupportedOperatorError": ("lyapverify.errors", "UnsupportedOperatorError"),
}

__all__ = sorted(["__version__", "run_spec", *_LAZY])


def run_spec(spec: str | os.PathLike, **options: object) -> dict:
    """Run the job the spec file ``spec`` describes, as ``lyapverify run`` does, and return
    its JSON report (a dict with ``task``, ``status``, ``timing``, ...).

    ``options``: the command line's settings (``lyapverify.tasks.RunContext``): ``device``,
    ``seed``, ``timeout``, ``json_out`` (where the checkpoint goes; the report is returned,
    not written), ``out_dir``, ``resume``, ``progress`` (default False).
    """
    from pathlib import Path

    from lyapverify.run import run_spec as run
    from lyapverify.tasks import RunContext

    options.setdefault("progress", False)
    ctx = RunContext(spec_path=Path(spec), **options)
    report, _ = run(Path(spec), ctx)
    return report


def __getattr__(name: str) -> object:
    if name not in _LAZY:
        raise AttributeError(f"module 'lyapverify' has no attribute {name!r}")
    module, attr = _LAZY[name]
    mod = importlib.import_module(module)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return list(__all__)
