"""The README's examples run as written (the service one with a shorter sleep)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.mark.realtime
def test_service_example_runs(tmp_path: Path) -> None:
    """The 'cyclic task in your service' block runs and prints stats for both tasks."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    code = blocks[0].replace("await asyncio.sleep(5)", "await asyncio.sleep(0.3)")
    assert code != blocks[0]
    script = tmp_path / "example.py"
    script.write_text(code)
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()[-2:]
    assert [line.split()[0] for line in lines] == ["control", "planner"]
    assert int(lines[0].split()[1]) > 200


def test_the_default_benchs_length_is_the_same_everywhere() -> None:
    """The README, Getting started and the CLI reference give one figure for how long the
    default ``gridtick bench`` (24 runs) takes."""
    root = README.parent
    figures = {}
    for page in (README, root / "docs/getting-started.md", root / "docs/cli.md"):
        text = " ".join(page.read_text().split())
        found = re.findall(r"24 runs[^.]*?(\d+) s in all", text)
        assert found, f"{page.name} does not say how long the default bench takes"
        figures[page.name] = set(found)
    assert len(set().union(*figures.values())) == 1, figures


def test_the_virtual_time_example_passes_as_a_users_test(tmp_path: Path) -> None:
    """The README's ``virtual_time`` test, pasted into a project of its own, passes under
    pytest-asyncio's default (strict) mode."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    (code,) = [b for b in blocks if "virtual_time" in b and "def test_" in b]
    (tmp_path / "test_user.py").write_text(code)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 passed" in proc.stdout
