"""Shared test fixtures.

``shared_dir``: the project's ``../shared`` folder (paper, external cases); tests that
need it skip when it is absent, as in CI on a clean clone. LYAPVERIFY_SHARED overrides.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _shared() -> Path | None:
    env = os.environ.get("LYAPVERIFY_SHARED")
    p = Path(env) if env else REPO.parent / "shared"
    return p if (p / "external").is_dir() else None


SHARED = _shared()
EXTERNAL_CASES = (
    sorted(d.name for d in (SHARED / "external").iterdir() if (d / "case.json").is_file())
    if SHARED
    else []
)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if SHARED is None:
        pytest.skip("../shared is absent")
    return SHARED


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import torch

    torch.set_num_threads(1)
    yield
