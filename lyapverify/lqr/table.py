"""The terminal table of an ``lqr`` report: one row per (entry, method)."""

from __future__ import annotations

from typing import Any


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.4f}"
    return v


def _fmt_sigma(sig: Any) -> str:
    if not sig:
        return "-"
    return "(" + ", ".join(f"{x:.3g}" for x in sig) + ")"


def format_report_table(rep: dict[str, Any]) -> str:
    """The terminal table of an lqr report: one row per (entry, method)."""
    from lyapverify.report import format_table

    one = rep.get("one_step") or {}
    star = rep.get("gamma_star")
    rows: list[list[Any]] = [
        ["-", "gamma* (exact closed loop)", "", _fmt(star), _star_note(rep)],
        ["1", "Theorem 3.2 (LMI)", "(1)", _fmt(one.get("gamma_bound")), _chk(one.get("check"))],
        [
            "1",
            "value function only",
            "(1)",
            _fmt(one.get("value_function_gamma_bound")),
            "per gamma",
        ],
    ]
    for e in rep.get("multi_step", []):
        M = e["M"]
        mode = " [search]" if e.get("sigma_mode") == "search" else ""
        if "error" in e:
            rows.append([M, "error" + mode, _fmt_sigma(e.get("sigma")), None, e["error"][:60]])
        pub_note = "SOUND? no" if e.get("published_sound") is False else "not refuted"
        if e.get("published_below_gamma_star"):
            pub_note = "UNSOUND: below gamma*"
        elif e.get("published_sound") is False:
            pub_note = "UNSOUND: check failed"
        sound_note = _chk(e.get("sound_check"))
        if e.get("sigma_source") == "theorem_3_1":
            sound_note = "sigma = (M, 0, ...): Theorem 3.2; " + sound_note
        rows += [
            [
                M,
                "published, PSD" + mode,
                _fmt_sigma(e.get("published_sigma")),
                _fmt(e.get("published_gamma_bound")),
                _unsolved(e, "published") or pub_note,
            ],
            [
                M,
                "published, elementwise",
                _fmt_sigma(e.get("published_sigma")),
                _fmt(e.get("published_elementwise_gamma_bound")),
                _unsolved(e, "published_elementwise") or "reproduction only",
            ],
            [
                M,
                "sound (corrected 4.4)" + mode,
                _fmt_sigma(e.get("sigma")),
                _fmt(e.get("sound_gamma_bound")),
                (_unsolved(e, "sound") or sound_note) + _fallback_note(e, "sound"),
            ],
            [
                M,
                "value function only" + mode,
                _fmt_sigma(e.get("value_function_sigma")),
                _fmt(e.get("value_function_gamma_bound")),
                "per gamma" + ("" if e.get("value_function_monotone", True) else ", NON-MONOTONE"),
            ],
        ]
    out = format_table(rows, ["M", "method", "sigma", "gamma >", "note"])
    return out + "\n('-' in 'gamma >': certifies nothing in (0, 1))"


def _unsolved(e: dict[str, Any], key: str) -> str:
    """The note of a row whose LMI no solver solved ('-' would read "certifies nothing")."""
    solvers = e.get("solvers") or {}
    return "NOT COMPUTED: no solver solved it" if key in solvers and solvers[key] is None else ""


def _fallback_note(e: dict[str, Any], key: str) -> str:
    solver = (e.get("solvers") or {}).get(key)
    return (
        f" [{solver} after a solver failure]"
        if solver and key in e.get("solver_failures", {})
        else ""
    )


def _star_note(rep: dict[str, Any]) -> str:
    if rep.get("gamma_star_monotone") is False:
        return "NON-MONOTONE: stable on " + ", ".join(
            f"[{a:.4g}, {b:.4g}]" for a, b in rep.get("gamma_star_intervals", [])
        )
    return "stable for every gamma above"


def _chk(check: dict | None) -> str:
    if not check or check.get("passed") is None:
        return ""
    if check.get("passed"):
        return f"closed-loop check ok ({check.get('points')} gammas)"
    return "closed-loop check FAILED" + (f": {check['reason']}" if check.get("reason") else "")
