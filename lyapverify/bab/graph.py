"""The object of the proof: the exported condition graph, checked against onnxruntime.

:class:`ConditionGraph` exports ``y = g(x)`` of :class:`lyapverify.unroll.UnrolledCondition`
with :func:`lyapverify.export.to_onnx`, checks the file against onnxruntime
(:func:`lyapverify.export.check_onnx`) and builds the bound engine's
:class:`~lyapverify.bounds.BoundedGraph` from that ONNX file; the engine's own evaluation of
the file is compared with onnxruntime too (:class:`GraphMismatchError` on a disagreement).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch

from lyapverify.errors import LyapverifyError


class GraphMismatchError(LyapverifyError):
    """The bound engine's evaluation of the exported graph disagrees with onnxruntime (a bug)."""


class ConditionGraph:
    """The exported condition graph, checked, ready to bound in float32 and float64.

    ``problem``: a :class:`lyapverify.problem.VerificationProblem`; ``rho_graph``: the level
    baked into the last output (``y_{K-1} = V - rho_graph``); ``path``: where the ONNX file is
    written (optional). Attributes: ``model`` (onnx.ModelProto), ``sha256``, ``check`` (the
    onnxruntime comparison), ``K``, ``n``.
    """

    def __init__(
        self,
        problem: Any,
        rho_graph: float = 0.0,
        *,
        device: Any = "cpu",
        path: str | Path | None = None,
        check_samples: int = 2048,
        seed: int = 0,
        domain: tuple[Any, Any] | None = None,
    ):
        from lyapverify.bounds import BoundedGraph
        from lyapverify.export import check_onnx, run_onnxruntime, to_onnx

        self.problem = problem
        self.rho_graph = float(rho_graph)
        # X exactly as the spec wrote it (float64), for the region's outward rounding
        if domain is None:
            domain = (problem.lower, problem.upper)
        self.lower64 = torch.as_tensor(domain[0], dtype=torch.float64).reshape(-1).cpu()
        self.upper64 = torch.as_tensor(domain[1], dtype=torch.float64).reshape(-1).cpu()
        self.device = torch.device(device)
        p32 = problem.to(device="cpu", dtype=torch.float32)
        cond = p32.condition_module(self.rho_graph).eval()
        self.K = int(cond.n_outputs)
        self.n = int(cond.n)
        self.M = int(cond.M)
        g = torch.Generator().manual_seed(int(seed))
        lo, up = p32.lower, p32.upper
        x = lo + (up - lo) * torch.rand(check_samples, self.n, generator=g)
        corners = torch.stack([lo, up, 0.5 * (lo + up)])
        x = torch.cat([x, corners, p32.x_eq.reshape(1, -1)])
        self.model = to_onnx(cond, x[:8], path, input_names=["x"], output_names=["y"])
        self.path = Path(path) if path is not None else None
        self.sha256 = hashlib.sha256(self.model.SerializeToString()).hexdigest()
        self.check = check_onnx(self.model, cond, x)
        self._graphs: dict[torch.dtype, Any] = {}
        self._BoundedGraph = BoundedGraph
        # the bound engine evaluates the same file as onnxruntime (what we bound is what runs)
        ref = torch.as_tensor(run_onnxruntime(self.model, x), dtype=torch.float64)
        got = self.graph(torch.float32).forward(x.to(self.device)).double().cpu()
        scale = ref.abs().amax(dim=0).clamp(min=1.0)
        err = float(((got - ref).abs() / scale).max())
        self.check["engine_max_scaled_err"] = err
        if not err <= 1e-4:
            raise GraphMismatchError(
                f"bound engine and onnxruntime disagree on the exported condition graph "
                f"(max column-scaled error {err:.3g})"
            )

    def quadratic(self, method: str = "crown"):
        """:class:`lyapverify.bounds.quadratic.QuadraticDecrease` when V is a
        :class:`lyapverify.nets.QuadraticLyapunov` (else None), built once.

        Its states graph ``x -> x_{k+1..k+M}`` is exported and checked against onnxruntime
        like the condition graph; ``Q = eps I + R^T R`` is formed in float64 from V's weights.
        """
        if hasattr(self, "_quadratic"):
            return self._quadratic
        from lyapverify.nets import QuadraticLyapunov
        from lyapverify.problem import VerificationProblem

        self._quadratic = None
        # only eq:verifier_condition itself (not e.g. the RL condition with sigma(x))
        standard = isinstance(self.problem, VerificationProblem)
        V = self.problem.lyapunov if standard else None
        if isinstance(V, QuadraticLyapunov):
            from lyapverify.bounds.quadratic import QuadraticDecrease
            from lyapverify.export import check_onnx, to_onnx
            from lyapverify.unroll import UnrolledStates

            p32 = self.problem.to(device="cpu", dtype=torch.float32)
            states = UnrolledStates(p32.system, p32.controller, p32.M).eval()
            g = torch.Generator().manual_seed(1)
            lo, up = p32.lower, p32.upper
            x = lo + (up - lo) * torch.rand(512, self.n, generator=g)
            model = to_onnx(states, x[:8], None, input_names=["x"], output_names=["y"])
            self.check["states_graph"] = check_onnx(model, states, x)
            bg = self._BoundedGraph(model, dtype=torch.float64, device=self.device)
            R = V.R.detach().double()
            Q = float(V.eps) * torch.eye(R.shape[1], dtype=torch.float64) + R.T @ R
            self._quadratic = QuadraticDecrease(
                bg,
                Q.to(self.device),
                V.x_eq.detach().double().reshape(-1).to(self.device),
                self.problem.sigma,
                self.problem.alpha,
                method="crown" if method == "ibp" else method,
                lower=lo.double().to(self.device),  # the condition graph's float32 X
                upper=up.double().to(self.device),
            )
        return self._quadratic

    def graph(self, dtype: torch.dtype):
        """The :class:`BoundedGraph` in ``dtype`` (built once from the ONNX model)."""
        if dtype not in self._graphs:
            self._graphs[dtype] = self._BoundedGraph(self.model, dtype=dtype, device=self.device)
        return self._graphs[dtype]

    @property
    def level_index(self) -> int:
        return self.K - 1

    def region64(self) -> tuple[torch.Tensor, torch.Tensor]:
        """X minus the open origin box as float64 boxes ``([R, n], [R, n])``, on the CPU."""
        from lyapverify.problem import domain_minus_hole

        p = self.problem
        return domain_minus_hole(
            self.lower64, self.upper64, float(p.origin_box), p.x_eq.double().cpu()
        )
