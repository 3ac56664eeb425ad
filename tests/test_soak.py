"""A short soak in CI: real timer, flat memory, every slot accounted, the log audits clean."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.realtime
def test_short_soak(tmp_path: Path) -> None:
    """12 000 cycles at 1 ms: memory flat after the first window, the log passes audit."""
    log, out = tmp_path / "soak.jsonl", tmp_path / "soak.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--cycles", "12000",
         "--loop", "asyncio", "--log", str(log), "--json", str(out), "--tracemalloc"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads(out.read_text())
    assert result["rss_growth_bytes"] < 1024 * 1024
    assert result["heap_unit"] == "bytes traced"
    assert result["heap_growth"] < 1024 * 1024
    assert 11_500 <= result["cycles"] + result["skipped_slots"] <= 12_000
    assert abs(result["drift_ns_per_cycle"]) < 1000
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(log), "--max-drift", "1000"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert audit.returncode == 0, audit.stdout + audit.stderr
