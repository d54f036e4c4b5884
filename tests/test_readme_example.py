"""The README's training-loop example runs as written, prints a line per epoch and ends with
a verify status. The block is found by its first line, so that the test fails when the
README's example is removed or renamed instead of silently testing nothing."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MARKER = "# README example: the training loop"


def readme_block(marker: str) -> str:
    """The text of the ```python block of README.md whose first line starts with ``marker``."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
    found = [b for b in blocks if b.startswith(marker)]
    assert len(found) == 1, f"README.md has {len(found)} python blocks starting with {marker!r}"
    return found[0]


def test_readme_training_loop_runs_and_prints_progress(tmp_path):
    code = readme_block(MARKER)
    assert "find_counterexamples(" in code and "for epoch in range(" in code
    epochs = int(re.search(r"for epoch in range\((\d+)\)", code).group(1))
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,  # generous: the example takes well under a minute on 2 shared cores
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    progress = [ln for ln in lines if re.match(r"epoch +\d+: \d+ counterexamples, loss ", ln)]
    assert len(progress) == epochs, out.stdout
    statuses = [ln.split()[0] for ln in lines if not ln.startswith(("epoch", "counterexample"))]
    assert statuses and statuses[-1] in ("verified", "falsified", "unknown"), out.stdout
