"""The README's Quickstart code block runs as written and prints a sensible estimate."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def quickstart_code() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Quickstart section must hold exactly one python block"
    return blocks[0]


def test_quickstart_runs_and_tracks_the_truth():
    out = subprocess.run([sys.executable, "-c", quickstart_code()], capture_output=True, text=True, timeout=300,
                         cwd=README.parent)
    assert out.returncode == 0, out.stderr
    match = re.search(r"x_9 = (-?[\d.]+) \+- ([\d.]+) \(truth (-?[\d.]+)\)", out.stdout)
    assert match, out.stdout
    estimate, sigma, truth = map(float, match.groups())
    assert 0 < sigma < 0.2
    assert abs(estimate - truth) < 4 * sigma + 0.05
