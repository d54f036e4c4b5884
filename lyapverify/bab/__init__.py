"""Input-split branch-and-bound for the disjunctive M-step condition (eq:verifier_condition).

What is proven
--------------
The exported graph ``y = g(x)`` of :class:`lyapverify.unroll.UnrolledCondition` (rows
``y_0 = -F``, the ``2 M n`` box margins, ``y_{K-1} = V - rho_g``) is the object of the proof:
:class:`ConditionGraph` exports it with :func:`lyapverify.export.to_onnx`, checks the file
against onnxruntime (:func:`lyapverify.export.check_onnx`) and builds the bound engine's
:class:`~lyapverify.bounds.BoundedGraph` from that ONNX file. On every box of X minus the
open origin box (``problem.region_boxes()``, rounded outward to the working precision) one
side of the disjunction must hold on the whole box::

    level side:     lb(y_{K-1}) + rho_g - rho >= 0                    (V >= rho on the box)
    decrease side:  lb(y_s) >= -tol for every s < K-1                 (-F >= -tol, x_{k+i} in X)

``rho`` enters only as the offset ``rho_g - rho`` of the last row, so one graph serves a whole
rho bisection (:meth:`BaBState.reactivate` re-queues the leaves a new level no longer proves).

Modules
-------
One job each; a module imports only modules above it in this list:

- :mod:`~lyapverify.bab.config`: :class:`BaBConfig`, the settings
- :mod:`~lyapverify.bab.graph`: :class:`ConditionGraph`, the exported, checked condition graph
- :mod:`~lyapverify.bab.boxes`: :class:`Boxes` and :class:`Queue`, boxes with their row bounds
- :mod:`~lyapverify.bab.float_rule`: when a float32 or float64 bound proves a box
- :mod:`~lyapverify.bab.branching`: split scores, bisection, the presplit of the region
- :mod:`~lyapverify.bab.state`: :class:`BaBState`, the search's boxes, checkpointable
- :mod:`~lyapverify.bab.passes`: the bounding passes (IBP, CROWN, exact-V, alpha-CROWN)
- :mod:`~lyapverify.bab.falsify`: attacks inside the search, :func:`region_sample_check`
- :mod:`~lyapverify.bab.search`: :class:`BranchAndBound`, the loop, :class:`BaBResult`
"""

from __future__ import annotations

from lyapverify.bab.boxes import Boxes, Queue
from lyapverify.bab.branching import presplit_region, split_boxes, split_depth, split_scores
from lyapverify.bab.config import BaBConfig
from lyapverify.bab.falsify import region_sample_check
from lyapverify.bab.float_rule import decide, decrease_gap, margins, outward, row_scale, tau_for
from lyapverify.bab.graph import ConditionGraph, GraphMismatchError
from lyapverify.bab.passes import quadratic_lines
from lyapverify.bab.search import BaBResult, BranchAndBound
from lyapverify.bab.state import STATE_VERSION, BaBState

__all__ = [
    "STATE_VERSION",
    "BaBConfig",
    "BaBResult",
    "BaBState",
    "Boxes",
    "BranchAndBound",
    "ConditionGraph",
    "GraphMismatchError",
    "Queue",
    "decide",
    "decrease_gap",
    "margins",
    "outward",
    "presplit_region",
    "quadratic_lines",
    "region_sample_check",
    "row_scale",
    "split_boxes",
    "split_depth",
    "split_scores",
    "tau_for",
]
