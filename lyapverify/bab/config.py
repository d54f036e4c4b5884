"""Branch-and-bound settings: :class:`BaBConfig`.

Every setting that the spec's ``verifier:`` section has takes its default from
:class:`lyapverify.spec.verify.VerifierSpec`, where the defaults are written; the others
(``seed`` and the region-mapping settings, which the RL proof sets) are the search's own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lyapverify.spec.verify import VerifierSpec


def _spec(name: str) -> Any:
    """The default of ``verifier.<name>`` (:class:`VerifierSpec`'s field)."""
    return VerifierSpec.model_fields[name].default


@dataclass
class BaBConfig:
    """Branch-and-bound settings (the spec's ``verifier:`` section, :class:`VerifierSpec`)."""

    method: str = _spec("method")  # bound of the boxes IBP leaves open: ibp | crown | alpha-crown
    batch_size: int = _spec("batch_size")  # boxes per bound call
    dtype: str = _spec("dtype")  # working precision: float32 (float64 re-checks) | float64
    presplit: int = _spec("presplit")  # the root region is cut into about this many boxes
    min_frontier: int = _spec("min_frontier")  # split into 2^d children to fill a batch
    max_split_dims: int = _spec("max_split_dims")  # at most 2^this children per box, iteration
    split: str = _spec("split")  # sensitivity (lA-based) | width
    parent_bounds: bool = _spec("parent_bounds")  # children's intermediate bounds ∩ the parent's
    attack_interval: int = _spec("attack_interval")  # PGD on the worst open boxes every N (0 off)
    attack_boxes: int = _spec("attack_boxes")
    attack_steps: int = _spec("attack_steps")
    attack_restarts: int = _spec("attack_restarts")
    fp32_margin: float = _spec("fp32_margin")  # relative margin a float32 leaf needs (else fp64)
    fp64_margin: float = _spec("fp64_margin")  # relative margin a float64 leaf needs
    fp64_batch: int = _spec("fp64_batch")  # run the float64 queue once this many boxes wait
    max_frontier: int = _spec("max_frontier")  # open boxes kept at most (beyond: stop, unknown)
    # seconds between checkpoints (0: every iteration); at least 20x the last write, so
    # that writing a large tree costs at most ~5% of the search
    checkpoint_interval: float = _spec("checkpoint_interval")
    seed: int = 0
    on_counterexample: str = "stop"  # stop | continue (map proven / falsified / undecided)
    min_width: float = 0.0  # set aside open boxes no wider than this fraction of X (0: never)
    max_counterexamples: int = 100  # continue mode: confirmed counterexamples kept
    # exact-V bounds when V is quadratic (bounds/quadratic.py): auto (with the conditional
    # rows over box ∩ {V <= rho}) | bounds (without them) | off
    quadratic: str = _spec("quadratic")
    # where those bounds take the closed-loop states' linear bounds from: graph (the condition
    # graph's own CROWN pass; float32 passes under the float32 rule, with a float64 states pass
    # for the boxes that rule leaves near) | float64 (the graph's float64 passes only) | states
    # (a float64 states-graph pass, every box) | auto (float64 for a linear controller, else
    # graph: see lyapverify.bab.passes.quadratic_lines)
    quadratic_lines: str = _spec("quadratic_lines")
    # selective alpha-CROWN (method crown only): the boxes CROWN leaves open whose decrease
    # side is within alpha_gap (relative, see float_rule.decrease_gap) of proven are re-bounded
    # by alpha-CROWN with alpha_iterations Adam steps (0: off)
    alpha_gap: float = _spec("alpha_gap")
    alpha_iterations: int = _spec("alpha_iterations")

    @classmethod
    def from_spec(cls, v: Any, seed: int = 0) -> BaBConfig:
        """From a :class:`lyapverify.spec.verify.VerifierSpec`."""
        kw = {k: getattr(v, k) for k in cls.__dataclass_fields__ if hasattr(v, k)}
        kw["seed"] = int(seed)
        return cls(**kw)
