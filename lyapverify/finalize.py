"""The end of a proof, one path for the local verifier (:mod:`lyapverify.verifier`) and the
distributed one (:mod:`lyapverify.jobs`): once branch-and-bound has a verdict,

1. a counterexample found elsewhere (a worker) is re-checked by float64 simulation;
2. a ``verified`` verdict is re-checked on ``verifier.sample_check`` float64 samples of
   X minus the origin box, and a violation there turns it into ``falsified`` (the proof was of
   the float32 graph; the plant in float64 has the last word);
3. for ``verified`` only: the Monte Carlo volume of {V <= rho} (:func:`lyapverify.roa.roa_volume`)
   and, for 2-D systems, the PNG of the certified set;
4. the :class:`VerifyResult` (the JSON report's keys) with the statement of what was proven.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch


@dataclass
class VerifyResult:
    """The verify report (the JSON keys of DESIGN.md plus details); ``report()`` -> dict."""

    status: str
    rho: float | None
    condition: dict[str, Any]
    roa: dict[str, Any] | None
    bab: dict[str, Any]
    timing: dict[str, float]
    counterexample: dict[str, Any] | None
    proven: str = ""
    precision: dict[str, Any] = field(default_factory=dict)
    rho_search: dict[str, Any] | None = None
    falsifier: dict[str, Any] = field(default_factory=dict)
    sampled_check: dict[str, Any] | None = None
    export: dict[str, Any] = field(default_factory=dict)
    problem: dict[str, Any] = field(default_factory=dict)
    artifacts: dict[str, str] = field(default_factory=dict)
    resumed: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        from lyapverify.report import jsonable

        return jsonable(dataclasses.asdict(self))


def precision_block(cfg: Any) -> dict[str, Any]:
    """The report's ``precision`` block: how the bounds and the counterexamples were computed."""
    return {
        "bounds": cfg.dtype,
        "float64_recheck": cfg.dtype == "float32",
        "fp32_margin": cfg.fp32_margin,
        "fp64_margin": cfg.fp64_margin,
        "counterexamples": "float64 plain simulation",
        "graph_weights": "float32 (the exported ONNX)",
    }


def proven_statement(problem: Any, status: str, rho: float | None, cfg: Any) -> str:
    lo = [round(float(v), 12) for v in problem.lower.tolist()]
    up = [round(float(v), 12) for v in problem.upper.tolist()]
    h = float(problem.origin_box)
    region = f"x in [{lo}, {up}]" + (f" with max_i |x_i - x*_i| >= {h:g}" if h > 0 else "")
    cond = (
        f"V(x) >= {rho:.9g}, or (-F(x) >= {-problem.tolerance if problem.tolerance else 0:g} "
        f"and x_{{k+1..k+{problem.M}}} in X{f' +- {problem.tolerance:g}' if problem.tolerance else ''})"
        if rho is not None
        else "eq:verifier_condition"
    )
    prec = (
        "bounds in float32, leaves with a small margin re-bounded in float64"
        if cfg.dtype == "float32"
        else "bounds in float64"
    )
    if status == "verified":
        return (
            f"for every {region}: {cond} (eq:verifier_condition, M={problem.M}, "
            f"sigma={list(problem.sigma)}, alpha={problem.alpha:g}); proven for the exported graph "
            f"condition.onnx (float32 weights, real arithmetic); {prec}"
            + (
                f"; the open box max_i |x_i - x*_i| < {h:g} is excluded, not proven"
                if h > 0
                else ""
            )
        )
    if status == "falsified":
        return f"eq:verifier_condition fails at a float64-confirmed point of {region}"
    return f"undecided: part of {region} is neither proven nor falsified"


def _volume_units(res: VerifyResult) -> str:
    """``[theta]·[theta_dot]``: the unit of a volume of X, the product of the states' units."""
    names = (res.problem.get("system") or {}).get("state_names") or []
    return "·".join(f"[{n}]" for n in names) if names else "the product of the state units"


def _bracket_row(rs: dict[str, Any]) -> str:
    """The rho bracket of ``rho: auto`` with what each end is: proven or not (the lower end),
    falsified or undecided (the upper end)."""
    from lyapverify.report import exact

    lo, hi = rs["bracket"]
    if rs.get("proven") is not None:
        low = "lower end proven"
    else:
        low = "lower end not proven (the least V on X minus the origin box)"
    if hi is None or not math.isfinite(hi):
        high = "no upper end (the top level of V on X was proven)"
    elif rs.get("falsified") is not None and hi == rs["falsified"]:
        high = "upper end falsified (a float64-confirmed counterexample has V equal to it)"
    else:
        high = "upper end undecided (neither proven nor falsified)"
    return f"[{exact(lo)}, {exact(hi)}]: {low}, {high}"


def _volume_rows(res: VerifyResult) -> list[list[Any]]:
    """The proven volume of BaB and the Monte Carlo volume of {V <= rho} ∩ X."""
    rows: list[list[Any]] = []
    b = res.bab
    if b.get("region_volume"):
        frac = b["proven_volume"] / b["region_volume"]
        rows.append(
            [
                "proven volume of X minus the origin box",
                f"{b['proven_volume']:.6g} of {b['region_volume']:.6g} ({100 * frac:.2f}%)",
            ]
        )
    if b.get("undecided_volume"):
        rows.append(["undecided volume", f"{b['undecided_volume']:.6g}"])
    if res.roa:
        r = res.roa
        rows.append(
            [
                "ROA volume of {V <= rho} ∩ X",
                f"{r['volume']:.6g} +- {r['std']:.3g} of |X| = {r['domain_volume']:.6g} "
                f"({100 * r['fraction']:.2f}% of X; Monte Carlo mean +- std of "
                f"{r['trials']} trials x {r['samples']} samples)",
            ]
        )
    if rows:
        rows.append(["volume units", _volume_units(res)])
    return rows


def format_result(res: VerifyResult) -> str:
    """The terminal table of a verify job: rho at full precision (``repr``), the volumes
    with what they measure and their units, and the rho bracket of ``rho: auto``."""
    from lyapverify.report import exact, format_table

    c = res.condition
    rows: list[list[Any]] = [
        ["status", res.status],
        ["rho", exact(res.rho)],
        ["condition", f"M={c['M']}, sigma={c['sigma']}, alpha={c['alpha']:g}"],
        ["origin box (excluded)", f"max|x - x*| < {c['origin_box']:g}"],
        ["tolerance", f"{c['tolerance']:g}"],
    ]
    b = res.bab
    rows.extend(_volume_rows(res))
    rows.append(["BaB", f"{b['domains']} domains, {b['iterations']} iterations, {b['method']}"])
    if res.rho_search:
        rows.append(["rho bracket", _bracket_row(res.rho_search)])
    if res.counterexample:
        ce = res.counterexample
        rows.append(["counterexample", f"x = {[round(v, 6) for v in ce['x']]}"])
        rows.append(["reason", ce.get("reason", "")])
    rows.append(["precision", res.precision.get("bounds", "")])
    rows.append(
        [
            "time",
            f"{res.timing.get('verify_s', 0.0):.2f} s verify"
            + (f", {res.timing['roa_s']:.2f} s ROA" if "roa_s" in res.timing else ""),
        ]
    )
    for k, v in res.artifacts.items():
        rows.append([k, v])
    return format_table(rows, ["verify", ""])


def finish_proof(
    problem: Any,
    pdev: Any,
    status: str,
    rho: float,
    cex: dict[str, Any] | None,
    *,
    sample_check: int,
    roa_spec: Any,
    seed: int,
    device: Any,
    art: Path | None,
    onnx_path: Any,
    timing: dict[str, float],
    notes: list[str],
    progress: bool = False,
    recheck_counterexample: bool = False,
) -> dict[str, Any]:
    """Steps 1-3 of the module docstring for the search's verdict ``(status, rho, cex)``.

    ``problem`` is on the CPU, ``pdev`` the same problem on ``device``; ``timing`` and
    ``notes`` are added to. Returns ``status``, ``counterexample``, ``sampled_check``,
    ``roa`` and ``artifacts`` (``condition_onnx``, ``certified_set_png``).
    """
    if recheck_counterexample and cex is not None:
        from lyapverify.attack import recheck_by_simulation

        rc = recheck_by_simulation(
            problem, torch.as_tensor([cex["x"]], dtype=torch.float64), rho=rho
        )
        if not bool(rc.confirmed[0]):
            status, cex = "unknown", None
            notes.append("a worker's counterexample did not re-check in float64; not reported")
    sampled = None
    if status == "verified" and int(sample_check) > 0:
        from lyapverify.bab import region_sample_check

        t0 = time.perf_counter()
        sampled = region_sample_check(problem, rho, int(sample_check), seed)
        timing["sample_check_s"] = time.perf_counter() - t0
        if sampled["violations"] > 0:  # the float64 simulation disagrees: never say verified
            status, cex = "falsified", sampled["first"]
            cex["found_by"] = "sampled re-check after the proof"
            notes.append(
                "BaB proved the float32 graph but float64 simulation found a violation; "
                "reported falsified"
            )
    artifacts: dict[str, str] = {}
    if onnx_path:
        artifacts["condition_onnx"] = str(onnx_path)
    roa = None
    if status == "verified":
        roa = _roa(problem, pdev, rho, roa_spec, seed, device, progress, timing)
        if roa_spec.plot and problem.n == 2 and art is not None:
            t0 = time.perf_counter()
            artifacts["certified_set_png"] = str(_plot(problem, rho, roa_spec, art, seed))
            timing["plot_s"] = time.perf_counter() - t0
    return {
        "status": status,
        "counterexample": cex,
        "sampled_check": sampled,
        "roa": roa,
        "artifacts": artifacts,
    }


def _roa(problem, pdev, rho, roa_spec, seed, device, progress, timing) -> dict[str, Any]:
    """The Monte Carlo volume of {x in X : V(x) <= rho}."""
    from lyapverify.roa import roa_volume

    t0 = time.perf_counter()
    roa = roa_volume(
        pdev.lyapunov,
        problem.lower,
        problem.upper,
        float(rho),
        samples=int(roa_spec.samples),
        trials=int(roa_spec.trials),
        seed=seed,
        device=device,
        progress=progress,
    )
    roa["set"] = f"{{x in X : V(x) <= {rho:.6g}}}"
    timing["roa_s"] = time.perf_counter() - t0
    return roa


def _plot(problem, rho, roa_spec, art: Path, seed: int) -> Path:
    from lyapverify.roa import plot_certified_set

    return plot_certified_set(
        problem.lyapunov,
        problem.lower,
        problem.upper,
        float(rho),
        art / "certified_set.png",
        closed_loop=problem.closed_loop(),
        trajectories=int(roa_spec.trajectories),
        origin_box=float(problem.origin_box),
        state_names=problem.state_names(),
        seed=seed,
    )


def condition_block(problem: Any) -> dict[str, Any]:
    """The report's ``condition``: M, sigma, alpha, the excluded origin box, the tolerance."""
    return {
        "M": problem.M,
        "sigma": list(problem.sigma),
        "alpha": problem.alpha,
        "origin_box": problem.origin_box,
        "tolerance": problem.tolerance,
    }


def result(
    problem: Any,
    graph: Any,
    cfg: Any,
    end: dict[str, Any],
    *,
    rho: float | None,
    bab: dict[str, Any],
    timing: dict[str, float],
    falsifier: dict[str, Any],
    notes: list[str],
    onnx_path: Any = None,
    rho_search: dict[str, Any] | None = None,
    resumed: dict[str, Any] | None = None,
) -> VerifyResult:
    """Step 4: the :class:`VerifyResult` of a search whose end is ``end``
    (:func:`finish_proof`'s answer)."""
    return VerifyResult(
        status=end["status"],
        rho=rho,
        condition=condition_block(problem),
        roa=end["roa"],
        bab=bab,
        timing=timing,
        counterexample=end["counterexample"],
        proven=proven_statement(problem, end["status"], rho, cfg),
        precision=precision_block(cfg),
        rho_search=rho_search,
        falsifier=falsifier,
        sampled_check=end["sampled_check"],
        export={
            "onnx": str(onnx_path) if onnx_path else None,
            "sha256": graph.sha256,
            "outputs": graph.K,
            "check": graph.check,
        },
        problem=problem.describe(),
        artifacts=end["artifacts"],
        resumed=resumed,
        notes=notes,
    )
