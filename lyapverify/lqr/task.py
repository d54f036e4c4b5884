"""The ``lqr`` task's runner: gamma*, Theorem 3.2, and per ``multi_step`` entry the printed,
sound, corrected per-step and value-function bounds, each LMI family with solver fallback,
every reported bound checked on the closed loop (:mod:`lyapverify.lqr.checks`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lyapverify.lqr.checks import check_certificate, clamp_to_star
from lyapverify.lqr.errors import LQRSolverError, LQRTimeout, check_deadline
from lyapverify.lqr.lmis import LMIBank, LMIResult, pick_solver
from lyapverify.lqr.riccati import LQRSystemData, closed_loop
from lyapverify.lqr.sigma_search import search_sigma
from lyapverify.lqr.table import format_report_table
from lyapverify.lqr.thresholds import ClosedLoopGrid, Threshold, gamma_grid, gamma_star
from lyapverify.lqr.value_function import ValueFunctionMethod

METHODS = {
    "gamma_star": "exact threshold: inf of the gamma-interval ending at 1 with rho(F_gamma) < 1",
    "one_step.gamma_bound": "Theorem 3.2 (eq:lmi_1step), PSD constraints, checked on the closed loop",
    "published_gamma_bound": "Theorem 4.4 exactly as printed, PSD constraints (NOT sound in general)",
    "published_elementwise_gamma_bound": "Theorem 4.4 as printed with entrywise constraints "
    "(the authors' code; reproduces the published curve)",
    "published_sound": "published bound >= gamma_star and its certificate passes the closed-loop check",
    "sound_gamma_bound": "corrected Theorem 4.4 (telescoped gamma-free LMI, lyapverify.lqr "
    "section 6), checked on the closed loop; null = certifies nothing",
    "corrected_per_step_gamma_bound": "Theorem 4.4 with its defects fixed in its per-step "
    "structure; provably never better than M=1 (section 5)",
    "value_function_gamma_bound": "J_gamma alone as generalized Lyapunov function, checked per "
    "gamma on the exact closed loop (scan + bisection)",
}


@dataclass
class _SolverLog:
    """Per report entry: the solver whose answer each LMI family uses (None: no solver
    solved it), the ``"SOLVER: reason"`` lines of those that failed, the errors, and the
    sigma search's candidates that needed a fallback or were solved by none."""

    solvers: dict[str, str | None] = field(default_factory=dict)
    failures: dict[str, list[str]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    search: dict[str, dict[str, int]] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)  # why a family has no answer

    def attempt(
        self, key: str, fn: Callable[..., LMIResult], *args: Any, fatal: bool = True
    ) -> LMIResult | None:
        """``fn(*args)``, or None when no solver solved it (an error when ``fatal``)."""
        try:
            res = fn(*args)
        except LQRSolverError as err:
            self.solvers[key] = None
            self.failures[key] = err.failures or [str(err)]
            self.messages[key] = str(err)
            if fatal:
                self.errors.append(f"{key}: {err}")
            return None
        self.solvers[key] = res.solver
        if res.failures:
            self.failures[key] = res.failures
        return res

    def use(self, key: str, res: LMIResult) -> None:
        """Family ``key`` reports ``res`` (solved elsewhere): its solver and failures."""
        self.solvers[key] = res.solver
        self.failures.pop(key, None)
        self.messages.pop(key, None)
        if res.failures:
            self.failures[key] = list(res.failures)

    def reason(self, key: str) -> str:
        return self.messages.get(key, "no solver solved it")

    def count_search(self, key: str, what: str) -> None:
        counts = self.search.setdefault(key, {"fallback": 0, "unsolved": 0})
        counts[what] += 1

    def write(self, out: dict[str, Any]) -> None:
        out["solvers"] = dict(self.solvers)
        if self.failures:
            out["solver_failures"] = {k: list(v) for k, v in self.failures.items()}
        if self.search:
            out["search_solver_failures"] = self.search
        if self.errors:
            out["error"] = "; ".join(self.errors)


class _Runner:
    def __init__(self, spec: Any, ctx: Any):
        self.spec = spec
        self.ctx = ctx
        timeout = ctx.timeout if ctx.timeout is not None else spec.timeout
        self.deadline = time.monotonic() + timeout if timeout else None
        self.seed = ctx.seed if ctx.seed is not None else spec.search.seed
        self.progress = bool(getattr(ctx, "progress", False))
        self.sys = LQRSystemData.from_arrays(*spec.system.arrays())
        self.solver = pick_solver(spec.solver)
        self.bank = LMIBank(self.sys, self.solver)
        self.cache = ClosedLoopGrid(self.sys, gamma_grid(spec.gamma_grid), self.deadline)
        max_M = max([1] + [e.M for e in spec.multi_step])
        self.vf = ValueFunctionMethod(self.cache, max_M, spec.check_tol)
        self.star: float | None = None
        self.one_step_res: LMIResult | None = None

    def checked(self, res: LMIResult, sigma: Sequence[float]) -> tuple[float | None, dict]:
        """Closed-loop check of an LMI certificate (section 8) -> (bound or None, check)."""
        if res.gamma_bound is None or res.S0 is None:
            return None, {"passed": None, "reason": "certifies nothing in (0, 1)"}
        chk = check_certificate(self.cache, sigma, res.S0, res.gamma_bound, self.spec.check_tol)
        out = chk.as_dict()
        bound = res.gamma_bound if chk.passed else None
        bound, reason = clamp_to_star(bound, self.star, self.spec.gamma_tol)
        if reason:
            out["passed"], out["reason"] = False, reason
        return bound, out

    def value_function(self, sigma: Sequence[float], tol: float) -> Threshold:
        return self.vf.threshold(sigma, tol)

    def _vf_objective(self, sigma: list[float]) -> float:
        return self.vf.approx_threshold(sigma)

    def _lmi_objective(self, fn: Callable[..., LMIResult], key: str, log: _SolverLog) -> Callable:
        """The sigma search's objective: the LMI bound, 2.0 when it certifies nothing or no
        solver solved it (counted in ``log``, never an error: other sigmas remain)."""

        def obj(sigma: list[float]) -> float:
            try:
                res = fn(sigma)
            except LQRSolverError:
                log.count_search(key, "unsolved")
                return 2.0
            if res.failures:
                log.count_search(key, "fallback")
            return res.gamma_bound if res.gamma_bound is not None else 2.0

        return obj

    def _search(self, objective: Callable, M: int, desc: str, offset: int) -> list[float]:
        cfg = self.spec.search
        rng = np.random.default_rng([self.seed, M, offset])
        s, _, _ = search_sigma(
            objective,
            M,
            grid=cfg.grid,
            samples=cfg.samples,
            refine=cfg.refine,
            rng=rng,
            progress=self.progress,
            desc=desc,
            deadline=self.deadline,
        )
        return s

    def _value_function_entry(self, e: Any, search: bool) -> dict[str, Any]:
        """Section 7 for one entry: no LMI, so no solver failure."""
        M = e.M
        if search:
            sigma = self._search(self._vf_objective, M, f"M={M} value function", 2)
        else:
            sigma = list(e.sigma)
        thr = self.value_function(sigma, self.spec.gamma_tol)
        bound, reason = clamp_to_star(thr.value, self.star, self.spec.gamma_tol)
        out: dict[str, Any] = {
            "value_function_sigma": sigma,
            "value_function_gamma_bound": bound,
            **thr.as_dict("value_function_"),
        }
        if reason:
            out["value_function_refused"] = reason
        return out

    def _published_entry(
        self, out: dict[str, Any], sigma: list[float], log: _SolverLog
    ) -> list[LMIResult | None]:
        """Printed Theorem 4.4 (PSD and entrywise), its soundness against gamma* and the
        closed-loop check. Null fields (and an error) when no solver solved it."""
        pub = log.attempt("published", self.bank.published, sigma)
        ew = log.attempt(
            "published_elementwise", self.bank.published, sigma, "published-elementwise"
        )
        out["published_sigma"] = sigma
        out["published_gamma_bound"] = pub.gamma_bound if pub else None
        out["published_elementwise_gamma_bound"] = ew.gamma_bound if ew else None
        if pub is None:
            out["published_below_gamma_star"] = None
            out["published_check"] = {"passed": None, "reason": "not computed: no solver solved it"}
            out["published_sound"] = None
        elif pub.gamma_bound is not None:
            chk = check_certificate(self.cache, sigma, pub.S0, pub.gamma_bound, self.spec.check_tol)
            below = self.star is not None and pub.gamma_bound < self.star - 10 * self.spec.gamma_tol
            out["published_below_gamma_star"] = below
            out["published_check"] = chk.as_dict()
            out["published_sound"] = (not below) and chk.passed
        else:
            out["published_below_gamma_star"] = False
            out["published_check"] = {"passed": None, "reason": "certifies nothing in (0, 1)"}
            out["published_sound"] = True  # claims nothing, so nothing false
        return [pub, ew]

    def _sound_entry(
        self, out: dict[str, Any], sigma: list[float], search: bool, log: _SolverLog
    ) -> LMIResult | None:
        """Section 6 for one entry. With ``sigma: search`` the better checked bound of the
        searched sigma and ``(M, 0, ..., 0)`` is reported; the latter is Theorem 3.2
        (``LMIBank.sound``), so its certificate is the one-step one, re-checked with these
        weights: a searched bound is never worse than Theorem 3.2."""
        M = len(sigma)
        res = log.attempt("sound", self.bank.sound, sigma, fatal=not search)
        bound, chk = self._checked_or_missing(res, sigma)
        source = "search" if search else "given"
        one = self.one_step_res
        if search and one is not None:
            e1 = [float(M)] + [0.0] * (M - 1)
            b1, chk1 = self.checked(one, e1)
            if b1 is not None and (bound is None or b1 < bound):
                if res is None:  # the searched sigma was a candidate no solver solved
                    log.count_search("sound", "unsolved")
                sigma, res, bound, chk, source = e1, one, b1, chk1, "theorem_3_1"
                log.use("sound", one)
        if res is None and search:  # the searched sigma unsolved, Theorem 3.2 no better
            log.errors.append(f"sound: {log.reason('sound')}")
        out["sigma"] = sigma
        out["sigma_source"] = source
        out["sound_gamma_bound"], out["sound_check"] = bound, chk
        out["sound_lmi_gamma_bound"] = res.gamma_bound if res else None
        out["sound_alpha"] = res.alpha if res else None
        return res

    def _checked_or_missing(
        self, res: LMIResult | None, sigma: Sequence[float]
    ) -> tuple[float | None, dict]:
        if res is None:
            return None, {"passed": None, "reason": "not computed: no solver solved it"}
        return self.checked(res, sigma)

    def entry(self, e: Any) -> dict[str, Any]:
        """One ``multi_step`` entry. Each LMI family is solved (with solver fallback) on
        its own: a family no solver solves is null, named in ``error``; the rest stand."""
        M = e.M
        search = e.sigma == "search"
        out: dict[str, Any] = {"M": M, "sigma_mode": "search" if search else "given"}
        vf_out = self._value_function_entry(e, search)
        log = _SolverLog()
        if search:
            pub_obj = self._lmi_objective(self.bank.published, "published", log)
            pub_sigma = self._search(pub_obj, M, f"M={M} published", 0)
            snd_obj = self._lmi_objective(self.bank.sound, "sound", log)
            sound_sigma = self._search(snd_obj, M, f"M={M} sound", 1)
        else:
            pub_sigma = sound_sigma = list(e.sigma)
        results = self._published_entry(out, pub_sigma, log)
        results.append(self._sound_entry(out, sound_sigma, search, log))
        per = log.attempt("corrected_per_step", self.bank.corrected_per_step, out["sigma"])
        out["corrected_per_step_gamma_bound"] = self.checked(per, out["sigma"])[0] if per else None
        out["solver_status"] = sorted({r.status for r in [*results, per] if r is not None})
        log.write(out)
        out.update(vf_out)
        return out

    def one_step(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        log = _SolverLog()
        res = log.attempt("one_step", self.bank.sound, [1.0])  # = eq:lmi_1step (section 6, M = 1)
        self.one_step_res = res
        if res is not None:
            out["gamma_bound"], out["check"] = self.checked(res, [1.0])
            out["lmi_gamma_bound"] = res.gamma_bound
            out["alpha"] = res.alpha
            out["solver_status"] = res.status
        else:
            out["gamma_bound"] = None
        log.write(out)
        thr = self.value_function([1.0], self.spec.gamma_tol)
        out["value_function_gamma_bound"], reason = clamp_to_star(
            thr.value, self.star, self.spec.gamma_tol
        )
        out.update(thr.as_dict("value_function_"))
        if reason:
            out["value_function_refused"] = reason
        return out

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        rep: dict[str, Any] = {
            "status": "certified",
            "solver": self.solver,
            "solver_order": list(self.bank.order),
            "dtype": "float64",
            "seed": self.seed,
            "gamma_grid": self.spec.gamma_grid,
        }
        thr = gamma_star(self.sys, self.cache, self.spec.gamma_tol)
        self.star = thr.value
        rep["gamma_star"] = thr.value
        rep.update(thr.as_dict("gamma_star_"))
        if thr.value is not None:
            d = max(1e-6, 10 * self.spec.gamma_tol)
            above = min(1.0, thr.value + d)
            rep["gamma_star_check"] = {
                "gamma_above": above,
                "rho_above": closed_loop(self.sys, above).rho,
                "gamma_below": max(0.0, thr.value - d) if thr.value > 0 else None,
                "rho_below": closed_loop(self.sys, thr.value - d).rho
                if thr.value - d > 0
                else None,
            }
        errors: list[str] = []
        try:
            rep["one_step"] = self.one_step()
            if "error" in rep["one_step"]:
                errors.append(rep["one_step"]["error"])
            rep["multi_step"] = []
            for e in self.spec.multi_step:
                check_deadline(self.deadline)
                ent = self.entry(e)
                if "error" in ent:
                    errors.append(ent["error"])
                rep["multi_step"].append(ent)
        except LQRTimeout:
            errors.append("timeout: the run's deadline passed; finished entries are reported")
            rep.setdefault("one_step", {"gamma_bound": None})
            rep.setdefault("multi_step", [])
        if thr.value is None:
            errors.append("the closed loop is not stable at gamma = 1 on the grid")
        if errors:
            rep["status"] = "unknown"
            rep["message"] = "; ".join(errors)
        rep["methods"] = METHODS
        rep["lmi_solves"] = self.bank.solves
        rep["timing"] = {"lqr_s": time.perf_counter() - t0}
        return rep


def run(spec: Any, ctx: Any):
    """Runner of the ``lqr`` task: ``run(LQRSpec, RunContext) -> TaskResult``."""
    from lyapverify.tasks import TaskResult

    try:
        rep = _Runner(spec, ctx).run()
    except LQRSolverError as err:  # e.g. the undiscounted ARE
        rep = {"status": "unknown", "message": str(err), "gamma_star": None}
        rep["one_step"] = {"gamma_bound": None}
        rep["multi_step"] = []
    except LQRTimeout:
        rep = {
            "status": "unknown",
            "message": "timeout before gamma* was found",
            "gamma_star": None,
        }
        rep["one_step"] = {"gamma_bound": None}
        rep["multi_step"] = []
    return TaskResult(report=rep, table=format_report_table(rep))
