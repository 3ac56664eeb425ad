"""The figure tables of the README and the docs agree with the committed benchmark JSON."""

from __future__ import annotations

import copy
import importlib.util
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _tables() -> ModuleType:
    path = ROOT / "benchmarks" / "tables.py"
    spec = importlib.util.spec_from_file_location("gridtick_doc_tables", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("gridtick_doc_tables", module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


tables = _tables()

EXPECTED_BLOCKS = {
    "README.md": ["why", "load-summary"],
    "docs/index.md": ["why"],
    "docs/concepts.md": ["legacy-cost"],
    "docs/benchmarks.md": ["bench"],
    "docs/howto/under-load.md": ["service-load", "service-load-rerun"],
}


@pytest.mark.parametrize("rel", sorted(EXPECTED_BLOCKS))
def test_every_table_matches_its_json(rel: str) -> None:
    """Regenerating a file's tables from docs/img/*.json in memory changes nothing."""
    text = (ROOT / rel).read_text(encoding="utf-8")
    assert tables.blocks(text) == EXPECTED_BLOCKS[rel]
    assert tables.update(text) == text, f"stale tables in {rel}: run python benchmarks/tables.py"


def test_check_reports_a_table_edited_by_hand(tmp_path: Path) -> None:
    """A figure changed in the Markdown but not in the JSON is reported by name."""
    for rel in tables.DOCS:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    readme = tmp_path / "README.md"
    text = readme.read_text(encoding="utf-8")
    edited = text.replace("| **gridtick GRID** (timerfd, barrier, telemetry) | **", "| x | **", 1)
    assert edited != text
    readme.write_text(edited, encoding="utf-8")
    assert tables.stale(tmp_path) == ["README.md: why"]


def test_a_new_run_changes_the_tables(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tables follow the JSON: another p50 in bench.json gives another README row."""
    data = tables.load("bench.json")
    changed = copy.deepcopy(data)
    for run in changed["runs"]:
        if (run["mode"], run["loop"]) == ("grid", "asyncio"):
            run["lateness_ns"]["p50"] = 123_456
    real_load = tables.load
    monkeypatch.setattr(
        tables, "load", lambda name: changed if name == "bench.json" else real_load(name)
    )
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    fresh = tables.update(text)
    assert "| **123 µs** |" in fresh
    assert fresh != text


def test_bench_rows_follow_gridtick_bench_summary() -> None:
    """Medians over rounds and each round's own ratio to raw, as gridtick bench prints."""
    runs = [
        {"mode": m, "loop": "asyncio", "round": k, **_figures(p50)}
        for k, (grid, raw) in enumerate([(30, 20), (50, 25), (40, 40)], 1)
        for m, p50 in (("grid", grid), ("raw", raw))
    ]
    grid = tables.bench_rows({"runs": runs})[0]
    assert (grid.mode, grid.rounds, grid.p50) == ("grid", 3, 40_000)
    assert grid.p50_ratio == 1.5  # ratios 1.5, 2.0, 1.0: median 1.5 (not 40/25)


def _figures(p50_us: int) -> dict[str, object]:
    ns = p50_us * 1000
    return {
        "cycles": 1000,
        "lateness_ns": {"p50": ns, "p99": 2 * ns, "p999": 3 * ns, "max": 4 * ns},
        "drift_ns_per_cycle": 0.0,
        "final_lateness_ns": ns,
        "skipped_slots": 0,
        "cpu_ns_per_cycle": 10_000,
    }


def test_committed_json_is_what_the_tools_write() -> None:
    """Each source file has the keys that gridtick bench / service_load.py --json write."""
    bench = json.loads((ROOT / "docs/img/bench.json").read_text(encoding="utf-8"))
    assert {"mode", "loop", "lateness_ns", "drift_ns_per_cycle"} <= set(bench["runs"][0])
    for name in ("service_load.json", "service_load_rerun.json"):
        load = json.loads((ROOT / "docs/img" / name).read_text(encoding="utf-8"))
        assert {"options", "runs", "summary"} <= set(load)
    assert set(tables.SOURCES) == {"bench.json", "service_load.json", "service_load_rerun.json"}
    for source in tables.SOURCES.values():
        assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", source["date"])


def test_bench_command_is_read_from_the_runs() -> None:
    """The command shown names what differs from the defaults: length, rounds, modes."""
    runs = [
        {
            "mode": m,
            "loop": "asyncio",
            "round": k,
            "period_ns": 500_000,
            "tasks": 1,
            "duration_ns": 5_000_000_000,
        }
        for k in (1, 2)
        for m in ("grid", "raw")
    ]
    assert tables.bench_command({"runs": runs}) == (
        "gridtick bench --period 500us --duration 5s --rounds 2 --mode grid,raw "
        "--loop asyncio --json docs/img/bench.json"
    )


def test_service_load_command_is_read_from_its_options() -> None:
    """The command shown for a service_load.py run gives the options that were not defaults."""
    options = {"duration": 3.0, "rounds": 5, "clients": "16", "setups": "process"}
    options |= {"priority": 50, "fifo_only": True, "burn_us": 300, "loop": "asyncio"}
    assert tables.service_load_command("x.json", options) == (
        "python benchmarks/service_load.py --duration 3 --rounds 5 --clients 16 "
        "--setups process --priority 50 --fifo-only --json docs/img/x.json"
    )


def test_reference_probe_writes_the_bench_shape() -> None:
    """benchmarks/probes.py measures a way in a fresh process, in gridtick bench's JSON shape."""
    probe = ROOT / "benchmarks" / "probes.py"
    out = subprocess.run(
        [sys.executable, str(probe), "--one", "absolute", "asyncio", "1000000", "30000000"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    run = json.loads(out.strip().splitlines()[-1])
    assert (run["mode"], run["loop"], run["cycles"]) == ("absolute", "asyncio", 30)
    bench = json.loads((ROOT / "docs/img/bench.json").read_text(encoding="utf-8"))
    common = set(bench["runs"][0]) - {"stats", "cpu", "fifo", "slack_ns", "gc"}
    assert common <= set(run)
    (row,) = tables.bench_rows({"runs": [run]})
    assert row.cycles == 30 and row.p50 == run["lateness_ns"]["p50"]
