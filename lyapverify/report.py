"""The JSON report every job writes, and its terminal table.

Keys every report has (DESIGN.md): ``task``, ``status``, ``timing.total_s``,
``lyapverify_version``, ``spec``. Task runners add their own keys.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from lyapverify.files import atomic_write_json
from lyapverify.version import __version__

# status -> process exit code (DESIGN.md): 0 the check the spec asks for passed, 1 falsified,
# 3 unknown. A proof says verified or certified; rl-certify's sampled check without a proof
# says holds_on_samples (docs/rl.md), also 0, but never a proof's word.
EXIT_CODES = {
    "verified": 0,
    "certified": 0,
    "holds_on_samples": 0,
    "falsified": 1,
    "unknown": 3,
}


def exit_code(status: str) -> int:
    return EXIT_CODES.get(status, 3)


def jsonable(obj: Any) -> Any:
    """Convert numpy / torch / Path values to plain JSON data; NaN and inf become None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "detach") and hasattr(obj, "cpu"):  # torch tensor
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def build_report(
    task: str, body: dict[str, Any], spec: dict[str, Any], total_s: float
) -> dict[str, Any]:
    """Merge a runner's keys with the keys every report has."""
    report = {"task": task, "status": body.get("status", "unknown")}
    report.update({k: v for k, v in body.items() if k not in ("task",)})
    timing = dict(report.get("timing") or {})
    timing["total_s"] = float(total_s)
    report["timing"] = timing
    report["lyapverify_version"] = __version__
    report["spec"] = spec
    return jsonable(report)


def write_json(report: dict[str, Any], path: Path) -> None:
    """Write atomically (:func:`lyapverify.files.atomic_write_json`): a crash never leaves
    half a report."""
    atomic_write_json(path, report)


def exact(v: float | None) -> str:
    """A float as ``repr`` writes it (the shortest text that reads back as the same float),
    for values a user copies, such as a proven level rho; ``-`` for None."""
    return "-" if v is None else repr(float(v))


def format_table(rows: list[list[Any]], header: list[str] | None = None) -> str:
    """A plain aligned text table (no dependency). Floats get 4 significant digits: pass
    a value that must be exact as text (:func:`exact`)."""

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
        return str(v)

    data = [[cell(v) for v in r] for r in rows]
    if header:
        data = [list(header)] + data
    if not data:
        return ""
    widths = [max(len(r[i]) for r in data if i < len(r)) for i in range(max(map(len, data)))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)).rstrip() for r in data]
    if header:
        lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
