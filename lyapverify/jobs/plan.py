"""The plan of ``lyapverify batch``: its options, the validated specs, their report files
in ``--out`` and what is already done there (a complete report with the same fingerprint).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lyapverify.errors import UserError


@dataclass
class BatchOptions:
    workers: int | None = None  # default: CPU count (local) / cluster CPUs (Ray)
    ray: str | None = None  # Ray address, "local", or None for local processes
    out: Path = Path("lyapverify_out/batch")
    device: str = "cpu"
    timeout: float | None = None  # per spec; overrides each spec's timeout
    seed: int | None = None
    split: str = "auto"  # sub-domain distribution of verify specs: auto | always | never
    slice_s: float = 20.0  # seconds of branch-and-bound per sub-domain task
    progress: bool = True
    max_retries: int = 3
    # test hooks: called after a task is handed to a worker / on every scheduler tick
    on_dispatch: Callable[..., None] | None = None


@dataclass
class SpecEntry:
    path: Path  # as given
    resolved: Path
    task: str
    name: str  # report stem in --out
    fingerprint: str
    tree_fingerprint: str = ""  # the same without the time limit: what a checkpoint must match
    spec: Any = None  # the validated spec model
    rho: float | None = None  # verify: the spec's fixed level (None: auto)
    done: dict[str, Any] | None = None  # complete report found in --out (resume)


def _file_digest(path: Path, h: Any) -> None:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def fingerprint(
    path: Path, dump: dict[str, Any], opts: BatchOptions, *, with_timeout: bool = True
) -> str:
    """sha256 of the spec file, every file it names, and the options that change results
    (``with_timeout=False``: all but the time limit, which changes no proven box)."""
    h = hashlib.sha256()
    _file_digest(path, h)
    files: list[str] = []

    def walk(v: Any) -> None:
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str) and len(v) < 4096 and ("/" in v or os.sep in v):
            p = Path(v)
            if p.is_absolute() and p.is_file():
                files.append(v)

    walk(dump)
    for f in sorted(set(files)):
        h.update(f.encode())
        _file_digest(Path(f), h)
    timeout = opts.timeout if with_timeout else None
    h.update(json.dumps([opts.device, timeout, opts.seed], default=str).encode())
    return h.hexdigest()


def validate_specs(paths: Sequence[Path], opts: BatchOptions) -> list[SpecEntry]:
    """Load and check every spec (a verify spec's problem is built: model files are read
    and checked against the system). The first bad one raises a one-line UserError that
    names it. Nothing is run."""
    from lyapverify.spec import load_spec

    if not paths:
        raise UserError("batch: no spec given")
    entries: list[SpecEntry] = []
    seen: set[Path] = set()
    for path in paths:
        loaded = load_spec(path)  # SpecError names the file
        resolved = Path(path).resolve()
        if resolved in seen:
            continue  # the same file twice: run it once
        seen.add(resolved)
        rho = None
        if loaded.task == "verify":
            rho = _check_verify_spec(loaded.model, str(path))
        entries.append(
            SpecEntry(
                path=Path(path),
                resolved=resolved,
                task=loaded.task,
                name="",
                fingerprint=fingerprint(resolved, loaded.dump(), opts),
                tree_fingerprint=fingerprint(resolved, loaded.dump(), opts, with_timeout=False),
                spec=loaded.model,
                rho=rho,
            )
        )
    _name_reports(entries)
    return entries


def _check_verify_spec(spec: Any, where: str) -> float | None:
    from lyapverify.problem import problem_from_spec

    try:
        problem_from_spec(spec)
    except UserError as err:
        msg = str(err)
        raise UserError(msg if where in msg else f"{where}: {msg}") from None
    return spec.rho_value


def _name_reports(entries: list[SpecEntry]) -> None:
    """``<stem>``, or ``<stem>-<hash of the path>`` where two specs share a stem."""
    stems: dict[str, int] = {}
    for e in entries:
        stems[e.resolved.stem] = stems.get(e.resolved.stem, 0) + 1
    for e in entries:
        stem = e.resolved.stem
        if stems[stem] > 1:
            stem += "-" + hashlib.sha256(str(e.resolved).encode()).hexdigest()[:8]
        e.name = stem


def report_file(out: Path, entry: SpecEntry) -> Path:
    return Path(out) / f"{entry.name}.json"


def complete_report(path: Path, fp: str) -> dict[str, Any] | None:
    """The report at ``path`` if it is complete and belongs to this fingerprint."""
    try:
        rep = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rep, dict) or rep.get("status") in (None, "error"):
        return None
    if not isinstance(rep.get("timing"), dict) or "total_s" not in rep["timing"]:
        return None
    if (rep.get("batch") or {}).get("fingerprint") != fp:
        return None
    return rep
