"""``gridtick audit``'s drift verdict: drifting only when the whole 95 % interval is beyond."""

from __future__ import annotations

import asyncio
import json
import math
import random
from pathlib import Path
from typing import Any

import pytest
import structlog

from auditlogs import (
    cycles,
    grid_log,
    one_error,
    report,
    run_audit,
    started,
    stopped,
    task_of,
    windows,
    write,
)
from gridtick._cli import _auditreport, _logscan
from gridtick.testing import VirtualTime

STALL = 10_000_000


def noisy(i: int) -> int:
    """Log-normal lateness around 60 µs, a pure function of the index."""
    return int(random.Random(i).lognormvariate(math.log(60_000), 0.6))


def stalled(at: int) -> Any:
    return lambda i: noisy(i) + (STALL if i == at else 0)


def test_stall_in_a_short_segment_is_not_drifting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """50 noisy cycles with a 10 ms stall: least squares says 13 µs/cycle, the interval holds 0."""
    log = write(tmp_path / "s.log", [started(), *cycles("planner", 50, lateness=stalled(45))])
    code, doc = report(capsys, log)
    t = task_of(doc, "planner")
    assert code == 0 and doc["violations"] == []
    assert t["drift_ns_per_cycle"] > 10_000  # tilted by the stall
    assert t["drift_ci_ns_per_cycle"] > t["drift_ns_per_cycle"]
    assert t["verdict"] == "bounded"


def test_too_few_cycles_is_na(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """19 cycles slipping 50 µs each: no interval, ``n/a``, exit 0; the 20th makes it drifting."""
    steep = cycles("t", 20, lateness=lambda i: 40_000 + 50_000 * i)
    code, doc = report(capsys, write(tmp_path / "a.log", [started(), *steep[:19]]))
    t = task_of(doc, "t")
    assert code == 0
    assert (t["drift_ns_per_cycle"], t["drift_ci_ns_per_cycle"]) == (pytest.approx(50_000), None)
    assert t["verdict"] == "n/a" and t["drift_segment"] == 0
    code, doc = report(capsys, write(tmp_path / "b.log", [started(), *steep]))
    t = task_of(doc, "t")
    assert code == 1 and t["verdict"] == "drifting"
    assert t["drift_ci_ns_per_cycle"] == pytest.approx(0.0, abs=1e-6)
    (v,) = doc["violations"]
    assert v["check"] == "max_drift" and v["message"] == (
        "drift +50000.0 ± 0.0 ns/cycle exceeds --max-drift 1000 ns/cycle, the whole 95 % interval"
    )


def test_interval_decides_against_the_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A 3 µs/cycle slip in noise: drifting at --max-drift 1000, not at slope - ci."""
    events = cycles("t", 400, lateness=lambda i: noisy(i) + 3_000 * i)
    log = write(tmp_path / "d.log", [started(), *events])
    code, doc = report(capsys, log)
    t = task_of(doc, "t")
    slope, ci = t["drift_ns_per_cycle"], t["drift_ci_ns_per_cycle"]
    assert code == 1 and t["verdict"] == "drifting" and 0 < ci < 1_000
    assert abs(slope - 3_000) <= ci
    between = (slope - ci + slope) / 2  # inside the interval, beyond the slope - ci edge
    code, doc = report(capsys, log, "--max-drift", f"{between:.3f}")
    assert code == 0 and task_of(doc, "t")["verdict"] == "bounded"


def test_windows_carry_the_interval(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """From windows alone the verdict uses the last window's interval, as logged."""
    a = cycles("poll", 60, lateness=stalled(55))
    ws = windows(a, every=25, segment=0, with_ci=True)
    code, doc = report(capsys, write(tmp_path / "w.log", [started(), *ws, stopped()]))
    t = task_of(doc, "poll")
    assert code == 0 and t["source"] == "windows"
    assert t["drift_ns_per_cycle"] == ws[-1]["drift_ns_per_cycle"] > 1_000
    assert t["drift_ci_ns_per_cycle"] == ws[-1]["drift_ci_ns_per_cycle"]
    assert t["verdict"] == "bounded"


def test_window_without_interval_is_na(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A window's null interval (too few cycles) is n/a; so is an old log's short segment."""
    steep = cycles("t", 15, lateness=lambda i: 40_000 + 50_000 * i)
    ws = windows(steep, segment=0, with_ci=True)
    assert ws[-1]["drift_ci_ns_per_cycle"] is None
    for events in (ws, windows(steep, segment=0), windows(steep)):
        code, doc = report(capsys, write(tmp_path / "n.log", [started(), *events]))
        t = task_of(doc, "t")
        assert code == 0 and t["verdict"] == "n/a" and t["drift_ci_ns_per_cycle"] is None


def test_old_log_judges_a_long_segment_by_its_slope(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Windows without the field: a slope over >= 100 cycles is judged alone, below is n/a."""
    slow = cycles("t", 100, lateness=lambda i: 40_000 + 5_000 * i)
    assert _auditreport.OLD_LOG_MIN_CYCLES == 100
    code, doc = report(capsys, write(tmp_path / "o.log", [started(), *windows(slow)]))
    t = task_of(doc, "t")
    assert code == 1 and t["verdict"] == "drifting" and t["drift_ci_ns_per_cycle"] is None
    assert doc["violations"][0]["message"] == (
        "drift +5000.0 ns/cycle exceeds --max-drift 1000 ns/cycle"
    )
    code, doc = report(capsys, write(tmp_path / "p.log", [started(), *windows(slow[:99])]))
    assert code == 0 and task_of(doc, "t")["verdict"] == "n/a"


@pytest.mark.parametrize("bad", ["-1.5", '"wide"', "true", "1e999"])
def test_bad_interval_field_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bad: str
) -> None:
    """A window's interval must be a finite number >= 0 or null: else exit 2, file and line."""
    (w,) = windows(cycles("t", 30), segment=0, with_ci=True)
    line = json.dumps(w).replace(
        f'"drift_ci_ns_per_cycle": {json.dumps(w["drift_ci_ns_per_cycle"])}',
        f'"drift_ci_ns_per_cycle": {bad}',
    )
    assert bad in line
    log = write(tmp_path / "b.log", [started(), line])
    assert run_audit(log) == 2
    error = one_error(capsys)
    assert error.startswith(f"gridtick audit: error: {log}:2: cycle_window event: ")
    assert '"drift_ci_ns_per_cycle" must be a finite number >= 0 or null' in error


def test_broken_index_leaves_no_interval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run missing from a segment's cycle events: no interval for it, never drifting."""
    events = cycles("t", 100, lateness=lambda i: 40_000 + 50_000 * i)
    del events[60]
    code, doc = report(capsys, write(tmp_path / "g.log", [started(), *events]))
    t = task_of(doc, "t")
    assert code == 1 and {v["check"] for v in doc["violations"]} == {"slot_accounting"}
    assert t["verdict"] == "n/a" and t["drift_ci_ns_per_cycle"] is None


def test_any_split_gives_the_same_interval(tmp_path: Path) -> None:
    """Chunks cut at any line merge into exactly the one-pass interval."""
    log = str(grid_log(tmp_path / "g.log", n=150, lateness=stalled(70)))
    whole = _auditreport.reports(_logscan.scan([log]), 1000.0)
    assert all(r.drift_ci_ns_per_cycle is not None for r in whole)
    ends = [0]
    with open(log, "rb") as f:
        for line in f:
            ends.append(ends[-1] + len(line))
    for cut in ends[1:-1:7]:
        plan = [(log, 0, cut, cut), (log, cut, None, ends[-1] - cut)]
        parts = [_logscan.scan_chunk(p, a, b) for p, a, b, _ in plan]
        assert _auditreport.reports(_logscan.merge(plan, parts), 1000.0) == whole, cut


def test_audit_interval_is_the_schedulers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """From a real Scheduler's log: the audit's own interval (cycle events) is exactly the one
    its last cycle_window logged, and the windows alone give the same verdict."""
    period = 1_000_000
    log = tmp_path / "real.log"

    async def scenario() -> None:
        with open(log, "w", encoding="utf-8") as f:
            logger = structlog.wrap_logger(
                structlog.WriteLogger(f), processors=[structlog.processors.JSONRenderer()]
            )
            vt = VirtualTime(
                wake_latency_ns=lambda e: noisy(e // period) + (STALL // 4) * (e // period == 90)
            )
            sched = vt.scheduler(logger=logger, log_window=0.05, log_cycles=True, name="main")
            sched.add_cyclic(lambda: None, period_ns=period, name="control")
            await vt.run(sched, 500 * period, step_ns=period)

    asyncio.run(scenario())
    events = [json.loads(line) for line in log.read_text().splitlines()]
    last = [e for e in events if e["event"] == "cycle_window"][-1]
    code, doc = report(capsys, log)
    t = task_of(doc, "control", pid=last["pid"])
    assert t["source"] == "cycles" and t["cycles"] == last["last_index"] + 1
    assert t["drift_ci_ns_per_cycle"] == last["drift_ci_ns_per_cycle"] is not None
    assert t["drift_ns_per_cycle"] == pytest.approx(last["drift_ns_per_cycle"], rel=1e-9)
    only_windows = write(tmp_path / "w.log", [e for e in events if e["event"] != "cycle"])
    code_w, doc_w = report(capsys, only_windows)
    w = task_of(doc_w, "control", pid=last["pid"])
    assert w["source"] == "windows" and (code_w, w["verdict"]) == (code, t["verdict"])
    assert w["drift_ci_ns_per_cycle"] == t["drift_ci_ns_per_cycle"]
