"""Shared test fixtures.

``external_dir``: ``tests/data/external``, the six external cases (controller/Lyapunov pairs
trained by another group, MIT licence; provenance in its README.md), kept in the repository
so that every clone runs the tests that use them. ``EXTERNAL_CASES``: their folder names.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXTERNAL = REPO / "tests" / "data" / "external"
EXTERNAL_CASES = sorted(d.name for d in EXTERNAL.iterdir() if (d / "case.json").is_file())
if len(EXTERNAL_CASES) != 6:  # a broken checkout must fail, not silently run fewer tests
    raise RuntimeError(f"expected the six external cases in {EXTERNAL}, found {EXTERNAL_CASES}")


@pytest.fixture(scope="session")
def external_dir() -> Path:
    """``tests/data/external``: one folder per case, ``reference.py`` beside them."""
    return EXTERNAL


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import torch

    torch.set_num_threads(1)
    yield
