"""gridtick audit over several hosts: keys with host, repeats, --phase, the block decoder."""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path
from typing import Any

import pytest
import structlog

import gridtick
from auditlogs import (
    cycles,
    interleave,
    one_error,
    report,
    run_audit,
    started,
    stopped,
    windows,
    write,
)
from gridtick._cli import _logscan
from gridtick.testing import VirtualTime
from test_worker import Capture

P = 1_000_000


def on(host: str | None, events: list[dict[str, Any]], **extra: Any) -> list[dict[str, Any]]:
    """The events as logged on ``host`` (``None``: a log before 0.2, no host field)."""
    return [{**e, **({} if host is None else {"host": host}), **extra} for e in events]


def host_log(
    path: Path, host: str | None, *, pid: int = 1, n: int = 200, timebase: str | None = None
) -> Path:
    """One process's log: started, a task's cycles and windows, stopped."""
    start = started(pid=pid)
    if timebase is not None:
        start["timebase"] = timebase
    c = cycles("control", n, pid=pid)
    events = [start, *c, *windows(c), stopped(pid=pid)]
    return write(path, on(host, events))


# --- the host field -------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_scheduler_events_carry_the_host(virtual_time: VirtualTime) -> None:
    """The scheduler binds host = socket.gethostname() beside scheduler and pid."""
    sched = virtual_time.scheduler(log_cycles=True)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with structlog.testing.capture_logs() as logs:
        await virtual_time.run(sched, 3 * P)
    names = {e["event"] for e in logs}
    assert {"scheduler_started", "cycle", "scheduler_stopped"} <= names
    assert {e.get("host") for e in logs if e["event"] in names} == {socket.gethostname()}


@pytest.mark.asyncio
async def test_worker_forwards_the_childs_host() -> None:
    """A Worker's child events keep the child's host and pid; its own events carry host."""
    log = Capture()
    async with gridtick.Worker("worker_targets:logging", logger=log, name="ctl") as worker:
        pid = worker.pid
        await asyncio.sleep(0.3)
    (start,) = log.named("scheduler_started")
    assert (start["host"], start["pid"]) == (socket.gethostname(), pid)
    assert log.named("worker_started")[0]["host"] == socket.gethostname()


# --- keys -----------------------------------------------------------------------------------


def test_two_hosts_with_one_pid_are_kept_apart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Same pid, scheduler and task on two hosts: two tasks, each accounted on its own."""
    a = host_log(tmp_path / "a.log", "alpha", n=200)
    b = host_log(tmp_path / "b.log", "beta", n=300)
    code, doc = report(capsys, a, b)
    assert code == 0
    got = [(t["host"], t["pid"], t["task"], t["cycles"]) for t in doc["tasks"]]
    assert got == [("alpha", 1, "control", 200), ("beta", 1, "control", 300)]
    assert all(t["slot_accounting"]["status"] == "ok" for t in doc["tasks"])
    # Interleaved in one file, line by line, as a log shipper merges them: the same.
    merged = write(
        tmp_path / "m.log",
        [
            *on("alpha", [started(pid=1)]),
            *on("beta", [started(pid=1)]),
            *interleave(
                on("alpha", cycles("control", 200, pid=1)),
                on("beta", cycles("control", 300, pid=1)),
            ),
        ],
    )
    code, doc = report(capsys, merged)
    assert code == 0
    assert [(t["host"], t["cycles"], t["slot_accounting"]["status"]) for t in doc["tasks"]] == [
        ("alpha", 200, "ok"),
        ("beta", 300, "ok"),
    ]


def test_log_without_host_audits_as_before(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log before 0.2: no host column or field; with a host, the same figures plus host."""
    old = host_log(tmp_path / "old.log", None, n=250)
    code, doc_old = report(capsys, old)
    assert code == 0 and "host" not in doc_old["tasks"][0]
    new = host_log(tmp_path / "new.log", "gw-3", n=250)
    code, doc_new = report(capsys, new)
    assert code == 0
    (t_new,) = doc_new["tasks"]
    assert t_new.pop("host") == "gw-3"
    assert doc_new["tasks"] == doc_old["tasks"]
    assert run_audit(old, "--wide") == 0
    header = [c.strip() for c in capsys.readouterr().out.splitlines()[2].split("┃")]
    assert "task" in header and "host" not in header
    assert run_audit(new, "--wide") == 0
    header = [c.strip() for c in capsys.readouterr().out.splitlines()[2].split("┃")]
    assert "task" in header and "host" in header


def test_same_log_of_one_host_twice_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A copy of a host's log given beside it: exit 2, both files and lines named."""
    a = host_log(tmp_path / "a.log", "alpha")
    b = host_log(tmp_path / "b.log", "alpha")
    assert run_audit(a, b) == 2
    assert one_error(capsys) == (
        f"gridtick audit: error: {b}:1: scheduler_started identical to {a}:1: the same log "
        "given twice (a copy?); give each log once"
    )


def test_old_logs_of_two_machines_are_never_mixed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without host, two machines' pid 1 cannot be told apart: each log's start opens a run
    of its own, with its own accounts, never merged into the other's."""

    def log(name: str, n: int, at: str) -> Path:  # structlog's TimeStamper tells them apart
        start = {**started(pid=1), "timestamp": at}
        return write(tmp_path / name, [start, *cycles("control", n, pid=1), stopped(pid=1)])

    a = log("a.log", 200, "2026-03-01T10:00:00.000001Z")
    b = log("b.log", 300, "2026-03-01T10:00:00.000002Z")
    code, doc = report(capsys, a, b)
    assert code == 0, doc["violations"]
    assert [(t["run"], t["cycles"], t["slot_accounting"]["status"]) for t in doc["tasks"]] == [
        (1, 200, "ok"),
        (2, 300, "ok"),
    ]


def test_second_start_inside_one_file_and_across_chunks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A scheduler started again in one file is a second run, in one pass and across a
    parallel seam alike."""
    one = on(
        "h",
        [started(pid=5), *cycles("t", 3000, pid=5), started(pid=5), *cycles("t", 100, pid=5)],
    )
    log = write(tmp_path / "one.log", one)
    code, doc = report(capsys, log, "--jobs", "1")
    assert code == 0, doc["violations"]
    assert [(t["run"], t["cycles"]) for t in doc["tasks"]] == [(1, 3000), (2, 100)]
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    assert report(capsys, log, "--jobs", "2")[1] == doc


def test_bad_host_and_timebase_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """host must be a string, timebase monotonic or realtime: exit 2 naming the line."""
    log = write(tmp_path / "h.log", [started(), {**cycles("t", 1)[0], "host": 7}])
    assert run_audit(log) == 2
    assert one_error(capsys).endswith(f'{log}:2: cycle event: "host" must be a string (got 7)')
    write(log, [{**started(), "timebase": "tai"}, *cycles("t", 3)])
    assert run_audit(log) == 2
    assert one_error(capsys).endswith(
        f'{log}:1: scheduler_started event: "timebase" must be "monotonic" or "realtime" '
        '(got "tai")'
    )


# --- --phase --------------------------------------------------------------------------------

LATE_A = [10_000, 20_000, 30_000, 40_000, 50_000, 60_000, 70_000, 80_000]
LATE_B = [15_000, 5_000, 30_000, 100_000, 45_000, 62_000, 71_000, 90_000]  # slot 3 skipped


def phase_logs(tmp_path: Path) -> list[Path]:
    """Hosts a and b on realtime, c with two monotonic processes, d monotonic alone."""
    ra = cycles("control", 8, lateness=lambda i: LATE_A[i])
    rb = cycles("control", 8, lateness=lambda i: LATE_B[i], skips={3: 1})
    rt = {"timebase": "realtime"}
    return [
        write(tmp_path / "a.log", on("a", [{**started(), **rt}, *ra])),
        write(tmp_path / "b.log", on("b", [{**started(), **rt}, *rb])),
        write(
            tmp_path / "c.log",
            on(
                "c",
                [
                    started(pid=7),
                    started(pid=8),
                    *interleave(
                        cycles("control", 5, pid=7, lateness=lambda i: 1000 * i),
                        cycles("control", 5, pid=8, lateness=lambda i: 3000 * i),
                    ),
                ],
            ),
        ),
        write(tmp_path / "d.log", on("d", [started(pid=9), *cycles("control", 5, pid=9)])),
        write(tmp_path / "old.log", [started(pid=11), *cycles("control", 5, pid=11)]),
    ]


def test_phase_report_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Differences of the same slot, hand-computed; only comparable clocks are paired."""
    code, doc = report(capsys, *phase_logs(tmp_path), "--phase")
    assert code == 0
    # a vs b, slots 0 1 2 4 5 6 7 (a ran 3, b skipped it; b's last is slot 8):
    # b - a = +5, -15, 0, +50, -15, -8, -9 µs; sorted -15 -15 -9 -8 0 5 50: median -8;
    # |b - a| sorted 0 5 8 9 15 15 50: p50 (4th of 7) 9, p99 (7th) 50, max 50.
    # c/7 vs c/8, slots 0..4: 0 2 4 6 8 µs: median 4, p99 and max 8.
    assert doc["phase"] == [
        {
            "task": "control",
            "period_ns": P,
            "timebase": "realtime",
            "a": {"host": "a", "pid": 100, "scheduler": "main"},
            "b": {"host": "b", "pid": 100, "scheduler": "main"},
            "slots": 7,
            "offset_ns": -8_000,
            "abs_ns": {"p50": 9_000, "p99": 50_000, "max": 50_000},
        },
        {
            "task": "control",
            "period_ns": P,
            "timebase": "monotonic",
            "a": {"host": "c", "pid": 7, "scheduler": "main"},
            "b": {"host": "c", "pid": 8, "scheduler": "main"},
            "slots": 5,
            "offset_ns": 4_000,
            "abs_ns": {"p50": 4_000, "p99": 8_000, "max": 8_000},
        },
    ]
    assert run_audit(*phase_logs(tmp_path), "--phase") == 0
    out = capsys.readouterr().out
    assert "gridtick audit --phase" in out and "a/100/main" in out and "-8.0" in out


def test_phase_without_a_pair_and_without_the_flag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No comparable pair: said in one line, "phase" empty; without --phase, no key."""
    logs = phase_logs(tmp_path)
    code, doc = report(capsys, logs[3], logs[4], "--phase")
    assert code == 0 and doc["phase"] == []
    assert run_audit(logs[3], logs[4], "--phase") == 0
    assert "--phase: no two processes to compare" in capsys.readouterr().out
    code, doc = report(capsys, *logs)
    assert "phase" not in doc


def test_phase_parallel_matches_sequential(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """--phase over byte ranges in worker processes: exactly the sequential report."""
    rt = {"timebase": "realtime"}
    events = interleave(
        on("a", [{**started(), **rt}, *cycles("control", 3000)]),
        on("b", [{**started(), **rt}, *cycles("control", 3000, lateness=lambda i: i % 977)]),
    )
    log = write(tmp_path / "ab.log", events)
    _, sequential = report(capsys, log, "--phase", "--jobs", "1")
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    _, parallel = report(capsys, log, "--phase", "--jobs", "2")
    assert parallel == sequential
    assert sequential["phase"][0]["slots"] == 3000


# --- the block decoder accepts exactly what the line reader does ----------------------------


def test_two_values_and_a_split_line_in_one_block(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A line split in two and a line of two values: not JSON, at the first bad line."""
    lines = [json.dumps(e) for e in [started(), *cycles("t", 6)]]
    half = len(lines[2]) // 2
    lines[2:3] = [lines[2][:half], lines[2][half:]]  # one value over two lines
    lines[5] = lines[5] + " " + lines[6]  # two values on one line
    log = write(tmp_path / "x.log", lines)
    assert run_audit(log) == 2
    assert f"{log}:3: not valid JSON" in one_error(capsys)


def test_bad_bytes_in_a_field_the_audit_skips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Invalid UTF-8 in a field no check reads is still refused, like line by line."""
    lines = [json.dumps(e).encode() for e in [started(), *cycles("t", 5)]]
    lines[3] = lines[3].replace(b'"level": "debug"', b'"level": "\xffdebug"')
    log = tmp_path / "u.log"
    log.write_bytes(b"\n".join(lines) + b"\n")
    assert run_audit(log) == 2
    assert f"{log}:4: not valid UTF-8" in one_error(capsys)


def test_other_libraries_lines_between_cycles(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Lines the block decoder cannot type (other events, non-objects) change nothing."""
    c = cycles("t", 2000)
    plain = write(tmp_path / "plain.log", [started(), *c, *windows(c), stopped()])
    noisy: list[dict[str, Any] | str] = [started()]
    for i, e in enumerate(c):
        noisy.append(e)
        if i % 97 == 0:
            noisy += [{"event": "http_request", "status": 200}, "[1, 2]", "null", "  "]
    noisy += [*windows(c), stopped()]
    _, doc_plain = report(capsys, plain)
    _, doc_noisy = report(capsys, write(tmp_path / "noisy.log", noisy))
    assert doc_noisy["tasks"] == doc_plain["tasks"]
    assert doc_noisy["events"] == doc_plain["events"]
