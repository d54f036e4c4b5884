"""Load and validate a YAML job spec before any work starts.

``load_spec(path)`` returns a :class:`LoadedSpec` or raises :class:`SpecError` with
one line naming the file and field at fault, e.g.
``specs/x.yaml: system.B: expected 2 rows, got 3``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from lyapverify.errors import SpecError
from lyapverify.spec.common import split_field_error
from lyapverify.tasks import TASKS, task_names


@dataclass(frozen=True)
class LoadedSpec:
    path: Path
    raw: dict[str, Any]  # the YAML as written
    task: str
    model: BaseModel  # the validated spec of that task

    def dump(self) -> dict[str, Any]:
        """The validated spec as JSON-safe data (paths as strings)."""
        return self.model.model_dump(mode="json")


def _format_loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def format_validation_error(err: ValidationError, where: str) -> SpecError:
    """First error of a pydantic ValidationError as a one-line SpecError."""
    e = err.errors(include_url=False)[0]
    loc = [p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-"))]
    msg = str(e.get("msg", ""))
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    field, msg = split_field_error(msg)
    if field:
        loc.append(field)
    if e.get("type") == "extra_forbidden":
        msg = "unknown key"
    elif e.get("type") == "missing":
        msg = "required key is missing"
    field_path = _format_loc(tuple(loc))
    return SpecError(msg, where=f"{where}: {field_path}" if field_path else where)


def spec_model_class(task: str) -> type[BaseModel]:
    module, name = TASKS[task].spec.split(":")
    return getattr(importlib.import_module(module), name)


def validate_spec(data: Any, *, where: str, base_dir: Path, task: str | None = None) -> LoadedSpec:
    """Validate already-parsed spec data (``where`` names it in errors)."""
    if not isinstance(data, dict):
        raise SpecError("expected a mapping of keys at the top level", where=where)
    task = task or data.get("task")
    if task is None:
        raise SpecError("required key is missing", where=f"{where}: task")
    if task not in TASKS:
        raise SpecError(
            f"unknown task {task!r}; expected one of {', '.join(task_names())}",
            where=f"{where}: task",
        )
    cls = spec_model_class(task)
    try:
        model = cls.model_validate(data, context={"base_dir": base_dir, "spec_file": where})
    except ValidationError as err:
        raise format_validation_error(err, where) from None
    except ValueError as err:  # raised from model_post_init
        field, msg = split_field_error(str(err))
        raise SpecError(msg, where=f"{where}: {field}" if field else where) from None
    return LoadedSpec(path=Path(where), raw=data, task=task, model=model)


def load_spec(path: str | Path) -> LoadedSpec:
    """Read, parse and validate the spec file at ``path``."""
    p = Path(path)
    where = str(path)
    if not p.is_file():
        raise SpecError("spec file not found", where=where)
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise SpecError(f"malformed YAML{at}: {problem}", where=where) from None
    except UnicodeDecodeError:
        raise SpecError("not a text file", where=where) from None
    loaded = validate_spec(data, where=where, base_dir=p.resolve().parent)
    return LoadedSpec(path=p.resolve(), raw=loaded.raw, task=loaded.task, model=loaded.model)
