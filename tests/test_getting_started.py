"""docs/getting-started.md's example of periods with units runs and prints what it says."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent.parent / "docs" / "getting-started.md"


def units_example() -> str:
    """The python block of the page's "Periods with units" section."""
    section = PAGE.read_text(encoding="utf-8").split("## Periods with units", 1)[1]
    section = section.split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    return code


def test_units_example_prints_its_comments(tmp_path: Path) -> None:
    """The example runs; it prints the periods and the error its comments show."""
    code = units_example()
    script = tmp_path / "units.py"
    script.write_text(code, encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    periods = re.search(r"^# (\{.*\})$", code, re.M)  # the comment under the first print
    error = re.search(r"print\(exc\)  # (.*)$", code, re.M)
    base = re.search(r"print\(sched.base_period_ns\)  # (\d+):", code, re.M)
    assert periods and error and base
    assert proc.stdout.splitlines() == [periods[1], base[1], error[1]]
