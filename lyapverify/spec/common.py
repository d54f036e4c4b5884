"""Building blocks shared by every task's spec model.

Spec models are pydantic models with ``extra="forbid"``: an unknown key is an error.
A validator that checks one field from a model-level validator raises
``field_error("B", "expected 2 rows, got 3")`` so that the message names
``system.B``, not just ``system``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationInfo,
    model_validator,
)

_FIELD_MARK = "\x00"


def field_error(field: str, message: str) -> ValueError:
    """A ValueError whose location is extended by ``field`` when reported.

    Use inside a model validator: ``raise field_error("B", "expected 2 rows, got 3")``.
    """
    return ValueError(f"{_FIELD_MARK}{field}{_FIELD_MARK}{message}")


def split_field_error(message: str) -> tuple[str | None, str]:
    """Inverse of :func:`field_error` on the message text: ``(field or None, message)``."""
    if _FIELD_MARK in message:
        _, field, rest = message.split(_FIELD_MARK, 2)
        return field, rest
    return None, message


class StrictModel(BaseModel):
    """Base of every spec section: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


def _rectangular(rows: list[list[float]]) -> list[list[float]]:
    if len(rows) == 0:
        raise ValueError("matrix must have at least one row")
    width = len(rows[0])
    if width == 0:
        raise ValueError("matrix rows must not be empty")
    for i, r in enumerate(rows):
        if len(r) != width:
            raise ValueError(f"row {i} has {len(r)} entries, row 0 has {width}")
    return rows


def _as_matrix(value: Any) -> Any:
    # Accept a scalar for a 1x1 matrix and a flat list for a single row? No: be strict,
    # but allow a scalar as shorthand for [[scalar]] (common for scalar systems).
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [[value]]
    return value


Matrix = Annotated[
    list[list[FiniteFloat]], BeforeValidator(_as_matrix), AfterValidator(_rectangular)
]
Vector = Annotated[list[FiniteFloat], Field(min_length=1)]


def as_array(m: list[list[float]] | list[float]) -> np.ndarray:
    return np.asarray(m, dtype=np.float64)


def _resolve_path(value: Any, info: ValidationInfo) -> Path:
    if not isinstance(value, (str, Path)):
        raise ValueError(f"expected a file path, got {type(value).__name__}")
    p = Path(value).expanduser()
    base = (info.context or {}).get("base_dir")
    if not p.is_absolute() and base is not None:
        p = Path(base) / p
    if not p.exists():
        raise ValueError(f"file not found: {p}")
    return p.resolve()


def _resolve_out_path(value: Any, info: ValidationInfo) -> Path:
    if not isinstance(value, (str, Path)):
        raise ValueError(f"expected a path, got {type(value).__name__}")
    p = Path(value).expanduser()
    base = (info.context or {}).get("base_dir")
    if not p.is_absolute() and base is not None:
        p = Path(base) / p
    return p.resolve()


# An existing file, resolved relative to the spec file's folder.
SpecPath = Annotated[Path, BeforeValidator(_resolve_path)]
# A path to be written (need not exist), resolved relative to the spec file's folder.
OutPath = Annotated[Path, BeforeValidator(_resolve_out_path)]


class Domain(StrictModel):
    """An axis-aligned box ``lower <= x <= upper``."""

    lower: Vector
    upper: Vector

    @model_validator(mode="after")
    def _check(self) -> Domain:
        if len(self.lower) != len(self.upper):
            raise field_error(
                "upper", f"expected {len(self.lower)} entries like lower, got {len(self.upper)}"
            )
        for i, (lo, up) in enumerate(zip(self.lower, self.upper, strict=False)):
            if not lo < up:
                raise field_error("lower", f"entry {i}: lower {lo} must be below upper {up}")
        return self

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def volume(self) -> float:
        return float(np.prod(np.asarray(self.upper) - np.asarray(self.lower)))
