"""benchmarks/service_load.py refuses bad options and files in one line, before any run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "service_load.py"


def _refused(*args: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(BENCH), *args], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "-1"], "--duration must be a positive number of seconds (got -1)"),
        (["--duration", "nan"], "--duration must be a positive number of seconds (got nan)"),
        (["--rounds", "0"], "--rounds must be >= 1 (got 0)"),
        (["--burn-us", "-5"], "--burn-us must be >= 0 (got -5)"),
        (["--priority", "100"], "--priority must be in [0, 99] (got 100)"),
        (["--clients", "4,x"], "--clients must be comma-separated counts >= 0 (got '4,x')"),
        (["--json", "/nonexistent-dir/l.json"], "--json must be in an existing directory"),
    ],
)
def test_a_bad_option_is_one_line_before_any_run(args: list[str], message: str) -> None:
    """A bad value: exit 2 at once, naming the option, the value and the rule."""
    assert _refused(*args).startswith(f"service_load.py: error: {message}")


def test_table_of_a_missing_or_foreign_file(tmp_path: Path) -> None:
    """``--table`` of a missing file, a non-JSON file or another JSON: one line, exit 2."""
    missing = tmp_path / "none.json"
    assert _refused("--table", str(missing)) == (
        f"service_load.py: error: --table {missing}: No such file or directory"
    )
    text = tmp_path / "log.jsonl"
    text.write_text('{"a": 1}\n{"b": 2}\n')
    assert _refused("--table", str(text)).startswith(
        f"service_load.py: error: --table {text}: not JSON (Extra data"
    )
    other = tmp_path / "bench.json"
    other.write_text('{"runs": []}')
    assert _refused("--table", str(other)) == (
        f"service_load.py: error: --table {other}: not a --json file of this benchmark "
        "(no 'summary' and 'runs')"
    )
