"""gridtick audit of a scheduler run twice in one process, and of one log given twice."""

from __future__ import annotations

import asyncio
import gzip
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import structlog

from auditlogs import (
    added,
    cycles,
    grid_log,
    one_error,
    removed,
    report,
    run_audit,
    started,
    stopped,
    windows,
    write,
)
from gridtick._cli import _logscan
from gridtick.testing import VirtualTime
from test_cli_audit_replicas import acquired, released, rstarted
from test_cli_audit_replicas import runs as one_runs

P = 1_000_000


def _tasks(doc: dict[str, Any]) -> list[tuple[Any, ...]]:
    """``(run, task, instance, cycles, skipped, slot status)`` of each reported task."""
    return [
        (
            t.get("run"),
            t["task"],
            t["instance"],
            t["cycles"],
            t["skipped"],
            t["slot_accounting"]["status"],
        )
        for t in doc["tasks"]
    ]


def _header(out: str) -> list[str]:
    """The column names of the audit table's header row."""
    row = next(line for line in out.splitlines() if "task" in line and "┃" in line)
    return [c.strip() for c in row.split("┃")]


def _twice(log: Path, *, log_cycles: bool = True) -> list[int]:
    """Run a real scheduler twice in this process (virtual time) into one log; the
    ``cycle`` events of ``control`` in each run (count)."""

    async def once(f: Any, periods: int, io: bool) -> None:
        logger = structlog.wrap_logger(
            structlog.WriteLogger(f),
            processors=[
                structlog.processors.add_log_level,
                structlog.processors.TimeStamper(fmt="iso"),
                structlog.processors.JSONRenderer(),
            ],
        )
        # late by 2.5 ms every 97th period: GRID skips slots and heals
        vt = VirtualTime(wake_latency_ns=lambda e: 2_500_000 if e // P % 97 == 0 else 50_000)
        sched = vt.scheduler(logger=logger, log_window=0.05, log_cycles=log_cycles, name="main")
        sched.add_cyclic(lambda: None, period_ns=P, name="control")
        if io:
            sched.add_cyclic(lambda: None, period_ns=2 * P, name="io")
        await vt.run(sched, periods * P, step_ns=P)

    with open(log, "w", encoding="utf-8") as f:
        asyncio.run(once(f, 400, True))
        asyncio.run(once(f, 250, False))  # the same pid and scheduler name, started again
    counts = [0]
    for line in log.read_text().splitlines():
        e = json.loads(line)
        if e["event"] == "scheduler_started":
            counts.append(0)
        elif e["event"] == "cycle" and e["task"] == "control":
            counts[-1] += 1
    return counts[1:]


def test_real_scheduler_run_twice_is_two_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two runs of one scheduler in one process: each run's tasks have their own accounts,
    told apart by a run column and a run field; exit 0."""
    log = tmp_path / "twice.log"
    first, second = _twice(log)
    assert first > 0 and second > 0
    code, doc = report(capsys, log)
    assert code == 0, doc["violations"]
    rows = _tasks(doc)
    assert [(r[0], r[1], r[2], r[5]) for r in rows] == [
        (1, "control", 0, "ok"),
        (1, "io", 0, "ok"),
        (2, "control", 0, "ok"),
    ]
    assert [r[3] for r in rows if r[1] == "control"] == [first, second]
    assert all(r[4] > 0 for r in rows if r[1] == "control")  # the skips were seen, per run
    assert [(s["run"], s["reason"]) for s in doc["schedulers"]] == [
        (1, "duration"),
        (2, "duration"),
    ]
    assert run_audit(log, "--wide") == 0
    header = _header(capsys.readouterr().out)
    assert header.index("run") == header.index("pid") + 1


def test_rerun_windows_path_agrees_with_cycles(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without the cycle events, the windows (their histograms) give the same runs, counts,
    accounting and, within a bucket, the same percentiles."""
    log = tmp_path / "twice.log"
    _twice(log)
    _, by_cycles = report(capsys, log)
    only = tmp_path / "windows.log"
    only.write_text(
        "".join(
            line + "\n"
            for line in log.read_text().splitlines()
            if json.loads(line)["event"] != "cycle"
        )
    )
    code, by_windows = report(capsys, only)
    assert code == 0, by_windows["violations"]
    assert {t["source"] for t in by_windows["tasks"]} == {"windows"}
    assert _tasks(by_windows) == _tasks(by_cycles)
    for c, w in zip(by_cycles["tasks"], by_windows["tasks"], strict=True):
        for p in ("p50", "p99", "max"):
            assert w["lateness_ns"][p] == pytest.approx(c["lateness_ns"][p], rel=0.008)


def test_rerun_fast_reference_and_parallel_scans_agree(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The block decoder, the line-by-line reader and a scan split into chunks (seams
    inside either run) give the same report of a log with two runs."""
    log = tmp_path / "twice.log"
    _twice(log)
    _, expected = report(capsys, log, "--jobs", "1")
    with monkeypatch.context() as m:
        m.setattr(_logscan, "scan_block", lambda *args: None)
        assert report(capsys, log, "--jobs", "1")[1] == expected
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    for jobs in ("2", "3", "7"):
        assert report(capsys, log, "--jobs", jobs)[1] == expected, jobs


def _hand_written() -> list[dict[str, Any]]:
    """Run 1: ``t`` 3000 cycles, removed and added again (instance 1, 500 cycles); run 2
    of the same pid and scheduler: ``t`` from index 0 and slot 0 again, 2000 cycles."""
    first = cycles("t", 3000)
    again = cycles("t", 500, first_slot=4000)
    second = cycles("t", 2000)
    return [
        started(),
        *first,
        *windows(first, 500),
        removed("t", 3000),
        added("t"),
        *again,
        stopped(),
        started(),
        *second,
        *windows(second, 500),
        stopped(),
    ]


def test_hand_written_second_run_starts_afresh(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second scheduler_started of one (host, pid, scheduler) opens a run whose tasks start
    at instance 0 with fresh accounts, in one pass and across any chunk seam."""
    log = write(tmp_path / "runs.log", _hand_written())
    code, doc = report(capsys, log, "--jobs", "1")
    assert code == 0, doc["violations"]
    assert _tasks(doc) == [
        (1, "t", 0, 3000, 0, "ok"),
        (1, "t", 1, 500, 0, "ok"),
        (2, "t", 0, 2000, 0, "ok"),
    ]
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    for jobs in ("2", "3", "5"):
        assert report(capsys, log, "--jobs", jobs)[1] == doc, jobs


def test_a_violation_names_its_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gap in the second run fails that run's task only, and the FAIL line says run 2."""
    events = _hand_written()
    second = events.index(started(), 1)
    del events[second + 100]  # a cycle of run 2 missing: its accounting is violated
    log = write(tmp_path / "gap.log", [e for e in events if e["event"] != "cycle_window"])
    code, doc = report(capsys, log)
    assert code == 1
    assert [(v["run"], v["task"], v["instance"], v["check"]) for v in doc["violations"]] == [
        (2, "t", 0, "slot_accounting")
    ]
    assert run_audit(log) == 1
    out = capsys.readouterr().out
    assert "FAIL t (scheduler main, pid 100, run 2): slot accounting violated" in out


def test_one_run_has_no_run_column_or_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A scheduler started once: no run field in the JSON, no run column in the table."""
    log = grid_log(tmp_path / "g.log")
    code, doc = report(capsys, log)
    assert code == 0
    assert "run" not in doc["tasks"][0] and "run" not in doc["schedulers"][0]
    assert run_audit(log, "--wide") == 0
    assert "run" not in _header(capsys.readouterr().out)


def test_rerun_replica_is_another_member(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A replica run again in one process is another owner of its "one" task; slots its
    second run starts again are a double start naming both runs."""
    run1 = [
        rstarted("r1", 11),
        acquired("dev", "r1", 11, 1, 1),
        *one_runs("dev", 11, list(range(1, 41)), 1),
        released("dev", "r1", 11, 1, 40),
        stopped(pid=11),
    ]
    run2 = [
        rstarted("r1", 11),
        acquired("dev", "r1", 11, 2, 41),
        *one_runs("dev", 11, list(range(41, 61)), 2),
        stopped(pid=11),
    ]
    log = write(tmp_path / "r.log", [*run1, *run2])
    code, doc = report(capsys, log)
    assert code == 0, doc["violations"]
    (dev,) = doc["replicas"]
    assert [(o["replica"], o["run"], o["slots"], o["fences"]) for o in dev["owners"]] == [
        ("r1", 1, [[1, 40]], [1]),
        ("r1", 2, [[41, 60]], [2]),
    ]
    assert dev["double_starts"] == []
    run2 = [  # starts 31..40 again
        rstarted("r1", 11),
        acquired("dev", "r1", 11, 2, 31),
        *one_runs("dev", 11, list(range(31, 61)), 2),
        stopped(pid=11),
    ]
    write(log, [*run1, *run2])
    code, doc = report(capsys, log)
    assert code == 1
    assert [(v["run"], v["check"], v["value"]) for v in doc["violations"]] == [
        (2, "double_start", 10)
    ]
    assert run_audit(log) == 1
    assert "started by r1 (pid 11) and r1 (pid 11, run 2)" in capsys.readouterr().out


@pytest.mark.parametrize("reference", [False, True])
@pytest.mark.parametrize("how", ["copy", "gzip"])
def test_a_log_given_twice_is_refused(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    how: str,
    reference: bool,
) -> None:
    """The same log under two names (a copy, or gzipped): exit 2, one line naming both
    files and lines, never read as a second run; the block decoder and the line reader
    alike."""
    if reference:
        monkeypatch.setattr(_logscan, "scan_block", lambda *args: None)
    a = write(tmp_path / "a.log", _hand_written())
    if how == "copy":
        b = tmp_path / "b.log"
        shutil.copy(a, b)
    else:
        b = tmp_path / "b.log.gz"
        b.write_bytes(gzip.compress(a.read_bytes()))
    assert run_audit(a, b) == 2
    assert one_error(capsys) == (
        f"gridtick audit: error: {b}:1: scheduler_started identical to {a}:1: the same log "
        "given twice (a copy?); give each log once"
    )


def test_one_file_given_twice_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One file named twice (another path, a hard link): exit 2 before reading."""
    a = write(tmp_path / "a.log", _hand_written())
    assert run_audit(a, tmp_path / "." / "a.log") == 2
    assert "is the same file as" in one_error(capsys)
    (tmp_path / "link.log").hardlink_to(a)
    assert run_audit(a, tmp_path / "link.log") == 2
    assert "is the same file as" in one_error(capsys)


def test_another_runs_log_is_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A second file with the same pid and scheduler but another start (its own log of a
    later run) audits as that scheduler's next run."""
    a = write(tmp_path / "a.log", [started(), *cycles("t", 300), stopped()])
    b = write(tmp_path / "b.log", [{**started(), "tasks": 2}, *cycles("t", 200), stopped()])
    code, doc = report(capsys, a, b)
    assert code == 0, doc["violations"]
    assert _tasks(doc) == [(1, "t", 0, 300, 0, "ok"), (2, "t", 0, 200, 0, "ok")]
    assert [s["run"] for s in doc["schedulers"]] == [1, 2]
