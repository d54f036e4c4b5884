"""lyapverify: certify stability of learned controllers with generalized Lyapunov functions.

Public library entry points (see README):

- ``compute_bounds(model, lower, upper, method="crown")``: IBP / CROWN / alpha-CROWN bounds.
- ``find_counterexamples(...)``: PGD search for states violating the M-step condition.
- ``verify(...)``: run a verification job from a spec and get its report.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "compute_bounds", "find_counterexamples", "verify"]


def __getattr__(name: str):
    # Lazy imports keep `lyapverify --version` and spec validation fast.
    if name == "compute_bounds":
        from lyapverify.bounds import compute_bounds

        return compute_bounds
    if name == "find_counterexamples":
        from lyapverify.attack import find_counterexamples

        return find_counterexamples
    if name == "verify":
        from lyapverify.verifier import verify

        return verify
    raise AttributeError(f"module 'lyapverify' has no attribute {name!r}")
