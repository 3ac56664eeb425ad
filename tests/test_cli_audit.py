"""``gridtick audit``: reading gridtick's JSON-lines logs and gating on their timing."""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from gridtick._cli import _logscan, audit

PERIOD = 1_000_000
EPOCH = 10_000_000_000


# --- log builders -----------------------------------------------------------------------------


def cycles(
    task: str,
    n: int,
    *,
    pid: int = 100,
    scheduler: str = "main",
    lateness: Callable[[int], int] = lambda i: 50_000 + (i * 7919) % 20_000,
    skips: dict[int, int] | None = None,
    faults: Iterable[int] = (),
    overruns: Iterable[int] = (),
    first: int = 0,
    first_slot: int | None = None,
) -> list[dict[str, Any]]:
    """``cycle`` events of one task, as the scheduler logs them (event first)."""
    skips = skips or {}
    fault_set, overrun_set = set(faults), set(overruns)
    out: list[dict[str, Any]] = []
    slot = first if first_slot is None else first_slot
    for index in range(first, first + n):
        skipped = skips.get(index, 0)
        if index != first:
            slot += 1 + skipped
        nominal = EPOCH + slot * PERIOD
        late = lateness(index)
        exec_ns = PERIOD + 5 if index in overrun_set else 20_000
        out.append(
            {
                "event": "cycle",
                "scheduler": scheduler,
                "pid": pid,
                "task": task,
                "index": index,
                "slot": slot,
                "nominal_ns": nominal,
                "start_ns": nominal + late,
                "end_ns": nominal + late + exec_ns,
                "lateness_ns": late,
                "actual_period_ns": None if index == first else PERIOD,
                "jitter_ns": None if index == first else 1_000,
                "exec_ns": exec_ns,
                "skipped": skipped,
                "faulted": index in fault_set,
                "overrun": index in overrun_set,
                "level": "debug",
            }
        )
    return out


def windows(cycle_events: Sequence[dict[str, Any]], every: int = 100) -> list[dict[str, Any]]:
    """The ``cycle_window`` summaries the scheduler would log for these cycles."""
    out: list[dict[str, Any]] = []
    sx = sy = sxy = sxx = n = 0
    for start in range(0, len(cycle_events), every):
        chunk = cycle_events[start : start + every]
        lat = sorted(c["lateness_ns"] for c in chunk)
        for c in chunk:
            n += 1
            sx += c["index"]
            sy += c["lateness_ns"]
            sxy += c["index"] * c["lateness_ns"]
            sxx += c["index"] ** 2
        den = n * sxx - sx * sx
        first, last = chunk[0], chunk[-1]
        out.append(
            {
                "event": "cycle_window",
                "scheduler": first["scheduler"],
                "pid": first["pid"],
                "task": first["task"],
                "period_ns": PERIOD,
                "cycles": len(chunk),
                "first_index": first["index"],
                "last_index": last["index"],
                "first_slot": first["slot"],
                "last_slot": last["slot"],
                "skipped": sum(c["skipped"] for c in chunk),
                "overruns": sum(c["overrun"] for c in chunk),
                "faults": sum(c["faulted"] for c in chunk),
                "lateness_min_ns": lat[0],
                "lateness_mean_ns": sum(lat) // len(lat),
                "lateness_max_ns": lat[-1],
                "lateness_p99_ns": lat[max(0, -(-99 * len(lat) // 100) - 1)],
                "drift_ns_per_cycle": (n * sxy - sx * sy) / den if den else 0.0,
                "window_start_ns": 0,
                "window_end_ns": 1,
                "level": "info",
            }
        )
    return out


def started(mode: str = "grid", *, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``scheduler_started`` event."""
    return {
        "event": "scheduler_started",
        "scheduler": scheduler,
        "pid": pid,
        "mode": mode,
        "epoch_ns": EPOCH,
        "base_period_ns": PERIOD,
        "tasks": 1,
        "loop": "asyncio",
    }


def stopped(*, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``scheduler_stopped`` event."""
    return {
        "event": "scheduler_stopped",
        "scheduler": scheduler,
        "pid": pid,
        "reason": "stop",
        "cycles": 0,
    }


def interleave(*streams: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Round-robin merge, like several tasks logging into one file."""
    out: list[dict[str, Any]] = []
    for i in range(max(map(len, streams))):
        out.extend(s[i] for s in streams if i < len(s))
    return out


def write(path: Path, events: Iterable[dict[str, Any] | str]) -> Path:
    """One JSON line per event (strings are written verbatim)."""
    with open(path, "w", encoding="utf-8") as f:
        for e in events:
            f.write((e if isinstance(e, str) else json.dumps(e)) + "\n")
    return path


def grid_log(path: Path, n: int = 300, **kw: Any) -> Path:
    """A clean GRID run of two tasks: lifecycle, cycle events and windows."""
    a, b = cycles("control", n, **kw), cycles("io", n, lateness=lambda i: 70_000 + i % 9)
    return write(path, [started(), *interleave(a, b), *windows(a), *windows(b), stopped()])


def run_audit(*argv: object) -> int:
    """Build the subcommand's parser, parse ``argv`` and run it, like the CLI would."""
    parser = argparse.ArgumentParser(prog="gridtick audit")
    audit.add_arguments(parser)
    return audit.run(parser.parse_args([str(a) for a in argv]))


def report(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, dict[str, Any]]:
    """Run with ``--json -`` and return (exit code, parsed document)."""
    code = run_audit(*argv, "--json", "-")
    return code, json.loads(capsys.readouterr().out)


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The single stderr line of an exit-2 run (and no traceback)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def task_of(doc: dict[str, Any], name: str, pid: int = 100) -> dict[str, Any]:
    """The JSON entry of one task."""
    tasks: list[dict[str, Any]] = doc["tasks"]
    (entry,) = [t for t in tasks if t["task"] == name and t["pid"] == pid]
    return entry


# --- verdicts ---------------------------------------------------------------------------------


def test_clean_grid_log_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A clean GRID log exits 0, with both tasks bounded and their slots accounted for."""
    code = run_audit(grid_log(tmp_path / "grid.log"))
    out = capsys.readouterr().out
    assert code == 0
    assert "control" in out and "io" in out
    assert "2 task(s) within thresholds" in out
    assert "VIOLATED" not in out and "drifting" not in out


def test_clean_grid_log_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Counts, exact min/max and drift come from the cycle events."""
    code, doc = report(capsys, grid_log(tmp_path / "g.log", skips={50: 2}, faults=[7]))
    assert code == 0
    t = task_of(doc, "control")
    assert t["source"] == "cycles" and t["mode"] == "grid" and t["period_ns"] == PERIOD
    assert (t["cycles"], t["skipped"], t["faults"], t["overruns"]) == (300, 2, 1, 0)
    lat = t["lateness_ns"]
    assert lat["min"] == 50_000 and lat["max"] == max(
        50_000 + (i * 7919) % 20_000 for i in range(300)
    )
    assert lat["p99_upper_bound"] is False
    assert abs(t["drift_ns_per_cycle"]) < 100 and t["verdict"] == "bounded"
    assert t["slot_accounting"] == {
        "status": "ok",
        "run": 300,
        "skipped": 2,
        "elapsed": 302,
        "breaks": 0,
        "problem": None,
    }


def test_legacy_drift_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Lateness growing 150 µs per cycle (LEGACY) exits 1 naming the task and the drift."""
    events = cycles("legacy_loop", 200, lateness=lambda i: 40_000 + 150_000 * i)
    code = run_audit(write(tmp_path / "legacy.log", [started("legacy"), *events]))
    out = capsys.readouterr().out
    assert code == 1
    (fail,) = [line for line in out.splitlines() if line.startswith("FAIL")]
    assert "legacy_loop" in fail
    assert "drift +150000.0 ns/cycle exceeds --max-drift 1000 ns/cycle" in fail
    assert "drifting" in out


def test_max_drift_threshold(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--max-drift`` moves the drifting verdict both ways."""
    events = cycles("t", 200, lateness=lambda i: 500 * i)
    log = write(tmp_path / "d.log", events)
    assert run_audit(log) == 0  # 500 ns/cycle is under the default 1000
    capsys.readouterr()
    code, doc = report(capsys, log, "--max-drift", "100")
    assert code == 1
    assert doc["violations"][0]["check"] == "max_drift"
    assert doc["violations"][0]["value"] == pytest.approx(500.0)
    assert doc["violations"][0]["limit"] == 100.0
    assert task_of(doc, "t")["verdict"] == "drifting"


def test_window_only_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Windows alone give counts, min/mean/max, p99 as an upper bound and the last drift."""
    a = cycles("control", 250, skips={120: 3}, overruns=[5, 6])
    code, doc = report(capsys, write(tmp_path / "w.log", [started(), *windows(a), stopped()]))
    assert code == 0
    t = task_of(doc, "control")
    assert t["source"] == "windows"
    assert (t["cycles"], t["skipped"], t["overruns"], t["faults"]) == (250, 3, 2, 0)
    lat = t["lateness_ns"]
    assert lat["p50"] is None and lat["p999"] is None and lat["p99_upper_bound"] is True
    assert lat["min"] == min(c["lateness_ns"] for c in a)
    assert lat["max"] == max(c["lateness_ns"] for c in a)
    assert t["drift_ns_per_cycle"] == windows(a)[-1]["drift_ns_per_cycle"]
    assert t["slot_accounting"]["status"] == "ok"
    assert t["slot_accounting"]["elapsed"] == 253


def test_merge_two_files_two_pids(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two processes' logs merge; the same task name in two pids is two tasks."""
    one = write(tmp_path / "one.log", [started(pid=1), *cycles("control", 100, pid=1)])
    two = write(tmp_path / "two.log", [started(pid=2), *cycles("control", 80, pid=2)])
    code, doc = report(capsys, one, two)
    assert code == 0
    assert [(t["pid"], t["cycles"]) for t in doc["tasks"]] == [(1, 100), (2, 80)]
    assert doc["files"] == [str(one), str(two)]


def test_one_task_across_rotated_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A task continued in the next file is one task with continuous accounting."""
    events = cycles("control", 200)
    a = write(tmp_path / "a.log", events[:120])
    b = write(tmp_path / "b.log", events[120:])
    code, doc = report(capsys, a, b)
    assert code == 0
    assert task_of(doc, "control")["cycles"] == 200
    assert run_audit(b, a) == 1  # in the wrong order the seam is a gap


# --- slot accounting --------------------------------------------------------------------------


def test_cycle_gap_violates_accounting(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A lost cycle event is an index gap: exit 1, the numbers and the line of the break."""
    events = cycles("control", 100)
    del events[40]
    log = write(tmp_path / "gap.log", events)
    code, doc = report(capsys, log)
    assert code == 1
    acc = task_of(doc, "control")["slot_accounting"]
    assert (acc["status"], acc["run"], acc["skipped"], acc["elapsed"]) == ("violated", 99, 0, 100)
    assert acc["breaks"] == 1 and acc["problem"] == f"{log}:41: cycle index 41 follows 39"
    (v,) = doc["violations"]
    assert v["check"] == "slot_accounting"
    assert "run 99 + skipped 0 = 99, elapsed 100 slots; 1 break(s), the first at " in v["message"]


def test_unreported_skip_violates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A slot jump that ``skipped`` does not explain is a violation (exit 1)."""
    events = cycles("control", 50)
    for e in events[30:]:
        e["slot"] += 2  # two slots vanished without a skip count
    code, doc = report(capsys, write(tmp_path / "s.log", events))
    assert code == 1
    acc = task_of(doc, "control")["slot_accounting"]
    assert acc["status"] == "violated" and acc["elapsed"] == 52
    assert "cycle slot 32 follows slot 29 with skipped 0 (expected slot 30)" in acc["problem"]


def test_first_record_never_skips(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Index 0 reporting skipped slots breaks the contract: violated."""
    events = cycles("control", 10)
    events[0]["skipped"] = 1
    code, doc = report(capsys, write(tmp_path / "f.log", events))
    assert code == 1
    assert (
        "the first cycle reports skipped 1"
        in task_of(doc, "control")["slot_accounting"]["problem"]
    )


def test_log_starting_mid_run_is_accounted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log that begins at index 500 (rotation) may start with a skip; the span still adds up."""
    events = cycles("control", 100, first=500, first_slot=520)
    events[0]["skipped"] = 4  # skipped before the first slot we see: outside the span
    code, doc = report(capsys, write(tmp_path / "mid.log", [*events, *windows(events)]))
    assert code == 0
    acc = task_of(doc, "control")["slot_accounting"]
    assert (acc["status"], acc["run"], acc["skipped"], acc["elapsed"]) == ("ok", 100, 0, 100)


def test_window_gap_violates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing cycle_window shows as windows that do not follow on (exit 1)."""
    w = windows(cycles("control", 500), every=100)
    del w[2]
    log = write(tmp_path / "wg.log", w)
    code, doc = report(capsys, log)
    assert code == 1
    acc = task_of(doc, "control")["slot_accounting"]
    assert (acc["run"], acc["skipped"], acc["elapsed"]) == (400, 0, 500)
    assert acc["problem"].startswith(f"{log}:3: cycle_window starts at index 300, expected 200")


def test_window_skip_undercount_violates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Windows whose slots outrun cycles + skipped break the accounting identity."""
    w = windows(cycles("control", 300, skips={150: 5}), every=100)
    w[1]["skipped"] = 0
    code, doc = report(capsys, write(tmp_path / "wu.log", w))
    assert code == 1
    acc = task_of(doc, "control")["slot_accounting"]
    assert (acc["run"], acc["skipped"], acc["elapsed"]) == (300, 0, 305)


def test_cycles_and_windows_must_agree(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Windows that count different faults than the cycle events they cover: violated."""
    a = cycles("control", 200, faults=[3])
    w = windows(a)
    w[0]["faults"] = 0
    code, doc = report(capsys, write(tmp_path / "x.log", [*a, *w]))
    assert code == 1
    assert "disagree" in task_of(doc, "control")["slot_accounting"]["problem"]
    assert "faults 1 vs 0" in task_of(doc, "control")["slot_accounting"]["problem"]


def test_final_account_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Slots skipped after the last run come in a last window of 0 cycles (and 0 lateness)."""
    a = cycles("control", 200, lateness=lambda i: 40_000 + i)
    w = windows(a)
    last = w[-1]
    w.append(
        {**last, "cycles": 0, "first_index": 200, "last_index": 199,
         "first_slot": last["last_slot"] + 1, "last_slot": last["last_slot"] + 3, "skipped": 3,
         "overruns": 0, "faults": 0, "lateness_min_ns": 0, "lateness_mean_ns": 0,
         "lateness_max_ns": 0, "lateness_p99_ns": 0}
    )  # fmt: skip
    for log, source in ((write(tmp_path / "w.log", w), "windows"),
                        (write(tmp_path / "cw.log", [*a, *w]), "cycles")):  # fmt: skip
        code, doc = report(capsys, log)
        assert code == 0, doc
        t = task_of(doc, "control")
        assert t["source"] == source and t["skipped"] == 3 and t["lateness_ns"]["min"] == 40_000
        acc = t["slot_accounting"]
        assert (acc["status"], acc["run"], acc["skipped"], acc["elapsed"]) == ("ok", 200, 3, 203)


def test_final_account_in_last_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Trailing skipped slots folded into the last window extend the cycle events' span."""
    a = cycles("control", 150)
    w = windows(a)
    w[-1]["skipped"] += 2
    w[-1]["last_slot"] += 2
    code, doc = report(capsys, write(tmp_path / "t.log", [*a, *w]))
    assert code == 0
    acc = task_of(doc, "control")["slot_accounting"]
    assert (acc["status"], acc["run"], acc["skipped"], acc["elapsed"]) == ("ok", 150, 2, 152)
    w[-1]["skipped"] -= 1  # now the windows account for one slot fewer than they span
    code, doc = report(capsys, write(tmp_path / "t2.log", [*a, *w]))
    assert code == 1


# --- thresholds -------------------------------------------------------------------------------


def test_max_p99_from_cycles(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--max-p99`` takes units and compares the cycles' p99 (exit 1 above it)."""
    log = grid_log(tmp_path / "p.log")
    assert run_audit(log, "--max-p99", "1ms") == 0
    capsys.readouterr()
    code, doc = report(capsys, log, "--max-p99", "60us")
    assert code == 1
    (v,) = [v for v in doc["violations"] if v["task"] == "control"]
    assert v["check"] == "max_p99" and v["limit"] == 60_000 and v["value"] > 60_000
    assert "exceeds --max-p99 60us" in v["message"]


def test_max_p99_windows_upper_bound(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """From windows only the p99 check uses the max of the windows' p99, and says so."""
    a = cycles("control", 200, lateness=lambda i: 300_000 if i == 150 else 10_000)
    code, doc = report(
        capsys, write(tmp_path / "w.log", windows(a, every=50)), "--max-p99", "250us"
    )
    assert code == 1
    (v,) = doc["violations"]
    assert v["value"] == 300_000
    assert "upper bound" in v["message"]


@pytest.mark.parametrize(
    ("flag", "check", "value"),
    [
        ("--max-skipped", "max_skipped", 3),
        ("--max-faults", "max_faults", 2),
        ("--max-overruns", "max_overruns", 1),
    ],
)
def test_count_thresholds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, check: str, value: int
) -> None:
    """Each count threshold passes at the value and fails one below it."""
    events = cycles("control", 100, skips={10: 2, 20: 1}, faults=[4, 5], overruns=[9])
    log = write(tmp_path / "c.log", events)
    assert run_audit(log, flag, value) == 0
    capsys.readouterr()
    code, doc = report(capsys, log, flag, value - 1)
    assert code == 1
    (v,) = doc["violations"]
    assert (v["check"], v["value"], v["limit"], v["task"]) == (check, value, value - 1, "control")
    assert v["message"].endswith(f"exceeds {flag} {value - 1}")


def test_anomaly_only_task_uses_lower_bounds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A task seen only in anomaly events is gated on those (throttled) counts."""
    who = {"scheduler": "main", "pid": 100, "task": "crashy"}
    events = [
        {"event": "task_failed", **who, "index": 3, "exception": "Traceback...\nKeyError: 'x'"},
        {"event": "task_overrun", **who, "index": 4, "exec_ns": 2, "period_ns": 1},
    ]
    code, doc = report(capsys, write(tmp_path / "a.log", events), "--max-faults", "0")
    assert code == 1
    t = task_of(doc, "crashy")
    assert (t["source"], t["cycles"], t["faults"], t["overruns"]) == ("anomalies", None, 1, 1)
    assert t["anomaly_events"]["last_error"] == "KeyError: 'x'"
    assert t["slot_accounting"]["status"] == "n/a" and t["verdict"] == "n/a"


def test_task_filter(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--task`` (repeatable) audits only the named tasks; a name matching none exits 2."""
    drifting = cycles("bad", 100, lateness=lambda i: 10_000 * i)
    log = write(tmp_path / "t.log", interleave(cycles("good", 100), drifting))
    assert run_audit(log) == 1
    capsys.readouterr()
    code, doc = report(capsys, log, "--task", "good")
    assert code == 0 and [t["task"] for t in doc["tasks"]] == ["good"]
    assert run_audit(log, "--task", "good", "--task", "bad") == 1
    capsys.readouterr()
    assert run_audit(log, "--task", "nope") == 2
    assert "`--task` 'nope' matches no task in the logs (tasks: bad, good)" in one_error(capsys)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--max-p99", "fast"], "`--max-p99` must be a number"),
        (["--max-drift", "-1"], "`--max-drift` must be a finite number of ns/cycle >= 0"),
        (["--max-drift", "nan"], "`--max-drift` must be a finite number"),
        (["--max-skipped", "-1"], "`--max-skipped` must be >= 0"),
        (["--max-faults", "x"], "`--max-faults` must be an integer"),
        (["--jobs", "0"], "`--jobs` must be >= 1"),
        (["--json", "/nonexistent/dir/x.json"], "`--json` must be in an existing directory"),
    ],
)
def test_bad_flags_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    """A bad flag value exits 2 with one line naming the flag, before reading any log."""
    assert run_audit(tmp_path / "missing.log", *argv) == 2
    assert message in one_error(capsys)


def test_same_file_twice_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Passing one file twice is refused (every task would look discontinuous)."""
    log = grid_log(tmp_path / "g.log")
    assert run_audit(log, tmp_path / "." / "g.log") == 2
    assert "is the same file as" in one_error(capsys)


# --- unreadable input -------------------------------------------------------------------------


def test_corrupt_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad JSON at line 17 exits 2 with one line naming the file and ':17'."""
    lines: list[dict[str, Any] | str] = list(cycles("control", 30))
    lines[16] = json.dumps(lines[16])[:-20]  # a line cut short, as by a crash mid-write
    log = write(tmp_path / "corrupt.log", lines)
    assert run_audit(log) == 2
    msg = one_error(capsys)
    assert f"{log}:17: not valid JSON" in msg


def test_text_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A non-blank line that is not JSON at all is unreadable input too."""
    log = write(tmp_path / "t.log", [*cycles("control", 5), "hello world"])
    assert run_audit(log) == 2
    assert f"{log}:6: not valid JSON: Expecting value (column 1)" in one_error(capsys)


def test_missing_file_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing file exits 2 naming it."""
    good = grid_log(tmp_path / "g.log")
    assert run_audit(good, tmp_path / "nope.log") == 2
    assert f"{tmp_path / 'nope.log'}: cannot open: No such file or directory" in one_error(capsys)


def test_directory_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A directory is not a log."""
    assert run_audit(tmp_path) == 2
    assert "cannot open" in one_error(capsys)


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("lateness_ns", "12", 'cycle event: "lateness_ns" must be an integer (got "12")'),
        ("index", 3.0, 'cycle event: "index" must be an integer (got 3.0)'),
        ("faulted", 0, 'cycle event: "faulted" must be true or false (got 0)'),
        ("skipped", True, 'cycle event: "skipped" must be an integer >= 0 (got true)'),
        ("skipped", -1, 'cycle event: "skipped" must be an integer >= 0 (got -1)'),
        ("pid", None, 'cycle event: "pid" must be an integer (got null)'),
        ("lateness_ns", 1 << 70, 'cycle event: "lateness_ns" must be within the int64 range'),
        ("index", -(1 << 64), 'cycle event: "index" must be within the int64 range'),
    ],
)
def test_ill_typed_field_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: Any, rule: str
) -> None:
    """A gridtick event with a field of the wrong type exits 2 naming file, line and field."""
    events = cycles("control", 10)
    events[6][field] = value
    log = write(tmp_path / "typed.log", events)
    assert run_audit(log) == 2
    assert one_error(capsys).startswith(f"gridtick audit: error: {log}:7: {rule}")


def test_missing_field_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gridtick event without one of its fields exits 2."""
    w = windows(cycles("control", 100))
    del w[0]["last_slot"]
    log = write(tmp_path / "m.log", [started(), *w])
    assert run_audit(log) == 2
    assert f'{log}:2: cycle_window event has no "last_slot" field' in one_error(capsys)


def test_infinite_drift_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """NaN is not JSON, and a drift that parses as infinity is refused."""
    w = windows(cycles("control", 100))
    w[0]["drift_ns_per_cycle"] = 12.5
    line = json.dumps(w[0]).replace('"drift_ns_per_cycle": 12.5', '"drift_ns_per_cycle": 1e999')
    assert run_audit(write(tmp_path / "i.log", [line])) == 2
    assert "drift_ns_per_cycle" in one_error(capsys)
    assert run_audit(write(tmp_path / "n.log", [json.dumps({**w[0], "x": float("nan")})])) == 2
    assert "NaN is not valid JSON" in one_error(capsys)


def test_empty_log_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An empty log, one of other apps' events or of lifecycle events only: exit 2."""
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert run_audit(empty) == 2
    assert f"no gridtick events found in {empty}" in one_error(capsys)
    other = write(tmp_path / "other.log", [{"event": "http_request", "path": "/"}, "", "[1, 2]"])
    assert run_audit(other) == 2
    assert "no gridtick events found" in one_error(capsys)
    lifecycle = write(tmp_path / "lifecycle.log", [started(), stopped()])
    assert run_audit(lifecycle) == 2
    assert f"no task events found in {lifecycle}" in one_error(capsys)


def test_invalid_utf8_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bytes that are not UTF-8 are unreadable input, with the line number."""
    log = grid_log(tmp_path / "u.log")
    with open(log, "ab") as f:
        f.write(b'{"event": "cycle", "task": "\xff"}\n')
    assert run_audit(log) == 2
    assert "not valid UTF-8" in one_error(capsys)


def test_other_lines_are_ignored(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Blank lines, JSON non-objects, other events and indented lines do not disturb the audit."""
    events: list[dict[str, Any] | str] = [
        "",
        "   ",
        "[1, 2, 3]",
        '"just a string"',
        json.dumps({"event": "http_request", "status": 200}),
        json.dumps({"message": "no event key"}),
        json.dumps({"event": 42}),
        json.dumps({"event": ["cycle"]}),
    ]
    events += [f"  {json.dumps(e)}  " for e in cycles("control", 20)]
    code, doc = report(capsys, write(tmp_path / "mixed.log", events))
    assert code == 0
    assert task_of(doc, "control")["cycles"] == 20
    assert doc["events"] == 20 and doc["lines"] == len(events)


def test_gzip_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gzipped log audits like the plain one."""
    plain = grid_log(tmp_path / "g.log")
    packed = tmp_path / "g.log.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    _, doc_plain = report(capsys, plain)
    code, doc_gz = report(capsys, packed)
    assert code == 0
    assert doc_gz["tasks"] == doc_plain["tasks"]


def test_truncated_gzip_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gzip stream cut short is unreadable input."""
    packed = tmp_path / "g.log.gz"
    packed.write_bytes(gzip.compress(grid_log(tmp_path / "g.log").read_bytes())[:-40])
    assert run_audit(packed) == 2
    assert f"{packed}:" in one_error(capsys)


# --- outputs ----------------------------------------------------------------------------------


def test_json_schema(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--json FILE`` writes the documented schema; the table still goes to stdout."""
    out = tmp_path / "report.json"
    assert run_audit(grid_log(tmp_path / "g.log"), "--json", out, "--max-p99", "1ms") == 0
    assert "control" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert set(doc) == {
        "schema",
        "files",
        "lines",
        "events",
        "thresholds",
        "tasks",
        "violations",
        "ok",
        "exit_code",
    }
    assert doc["schema"] == "gridtick.audit/1" and doc["ok"] is True and doc["exit_code"] == 0
    assert doc["thresholds"] == {
        "max_drift_ns_per_cycle": 1000.0,
        "max_p99_ns": 1_000_000,
        "max_skipped": None,
        "max_faults": None,
        "max_overruns": None,
    }
    t = doc["tasks"][0]
    assert set(t) == {
        "pid",
        "scheduler",
        "task",
        "mode",
        "period_ns",
        "source",
        "cycles",
        "skipped",
        "overruns",
        "faults",
        "lateness_ns",
        "drift_ns_per_cycle",
        "verdict",
        "slot_accounting",
        "anomaly_events",
        "ok",
    }
    assert set(t["lateness_ns"]) == {"min", "mean", "p50", "p99", "p999", "max", "p99_upper_bound"}
    assert all(isinstance(v, int) for k, v in t["lateness_ns"].items() if k != "p99_upper_bound")
    assert set(t["slot_accounting"]) == {
        "status",
        "run",
        "skipped",
        "elapsed",
        "breaks",
        "problem",
    }
    assert set(t["anomaly_events"]) == {
        "slot_skipped",
        "task_overrun",
        "task_failed",
        "last_error",
    }
    assert doc["violations"] == []


def test_json_stdout_keeps_table_off_stdout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With ``--json -`` stdout is only the JSON document; the table goes to stderr."""
    code = run_audit(grid_log(tmp_path / "g.log"), "--json", "-")
    captured = capsys.readouterr()
    assert code == 0
    assert json.loads(captured.out)["ok"] is True
    assert "within thresholds" in captured.err


def test_violation_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A violation in JSON names pid, scheduler, task, check, value and limit."""
    events = cycles("t", 100, lateness=lambda i: 5000 * i)
    code, doc = report(capsys, write(tmp_path / "v.log", events))
    assert code == 1 and doc["ok"] is False and doc["exit_code"] == 1
    (v,) = doc["violations"]
    assert set(v) == {"pid", "scheduler", "task", "check", "value", "limit", "message"}
    assert (v["pid"], v["scheduler"], v["task"], v["check"]) == (100, "main", "t", "max_drift")
    assert task_of(doc, "t")["ok"] is False


def test_markup_in_names_is_shown_verbatim(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Task names from the log are text, never rich markup."""
    assert (
        run_audit(write(tmp_path / "m.log", cycles("[bold]x[/bold]", 5, lateness=lambda i: 9)))
        == 0
    )
    assert "[bold]x[/bold]" in capsys.readouterr().out


def test_plot_needs_matplotlib(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without matplotlib ``--plot`` exits 2 with an install hint, before reading logs."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` fail
    assert run_audit(tmp_path / "not-read.log", "--plot", tmp_path / "p.png") == 2
    assert "pip install 'gridtick[plot]'" in one_error(capsys)


def test_plot_draws(tmp_path: Path) -> None:
    """With matplotlib, ``--plot`` writes a PNG for cycle- and window-sourced tasks."""
    pytest.importorskip("matplotlib")
    a = cycles("from_windows", 300)
    log = write(tmp_path / "p.log", [*cycles("control", 5000), *windows(a)])
    assert run_audit(log, "--plot", tmp_path / "p.png") == 0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_series_is_bounded() -> None:
    """The plotted series keeps a bounded number of min/max buckets, covering every point."""
    d = _logscan.Decimator()
    for i in range(100_000):
        d.add(i, i % 1000)
    xs, los, his = d.series()
    assert len(xs) <= 2000 and xs[0] == 0
    assert min(los) == 0 and max(his) == 999


# --- the real producer ------------------------------------------------------------------------


@pytest.mark.parametrize(("mode", "expected"), [("GRID", 0), ("LEGACY", 1)])
def test_real_scheduler_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], mode: str, expected: int
) -> None:
    """A log written by the real Scheduler (virtual time, structlog JSON) audits end to end."""
    import asyncio

    import structlog

    import gridtick
    from gridtick.testing import VirtualTime

    period = 1_000_000
    log = tmp_path / f"{mode}.log"

    async def scenario() -> None:
        with open(log, "w", encoding="utf-8") as f:
            logger = structlog.wrap_logger(
                structlog.WriteLogger(f),
                processors=[
                    structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso"),
                    structlog.processors.format_exc_info,
                    structlog.processors.JSONRenderer(),
                ],
            )
            # 50 µs late on every wake, 2.5 ms late on every 97th: GRID skips and heals.
            vt = VirtualTime(
                wake_latency_ns=lambda e: 2_500_000 if e // period % 97 == 0 else 50_000
            )
            sched = vt.scheduler(
                mode=getattr(gridtick.DispatchMode, mode),
                logger=logger,
                log_window=0.05,
                log_cycles=True,
                name="main",
            )
            runs = [0]

            def control() -> None:
                runs[0] += 1
                if runs[0] % 50 == 0:
                    raise ValueError("boom")

            sched.add_cyclic(control, period_ns=period, name="control")
            sched.add_cyclic(lambda: None, period_ns=2 * period, name="io")
            await vt.run(sched, 500 * period, step_ns=period)

    asyncio.run(scenario())
    code, doc = report(capsys, log)
    assert code == expected
    control = task_of(doc, "control", pid=doc["tasks"][0]["pid"])
    assert control["mode"] == mode.lower() and control["source"] == "cycles"
    assert control["faults"] == 9 and control["anomaly_events"]["last_error"] == "ValueError: boom"
    assert all(t["slot_accounting"]["status"] == "ok" for t in doc["tasks"])
    if mode == "GRID":
        assert control["skipped"] > 0 and control["verdict"] == "bounded"
    else:
        assert {v["check"] for v in doc["violations"]} == {"max_drift"}


# --- parallel scan ----------------------------------------------------------------------------


def test_parallel_scan_matches_sequential(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Splitting a file across worker processes gives exactly the sequential report."""
    log = grid_log(tmp_path / "g.log", n=2000, skips={700: 3}, faults=[1500])
    _, sequential = report(capsys, log, "--jobs", "1")
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    code, parallel = report(capsys, log, "--jobs", "3")
    assert code == 0
    assert parallel == sequential


def test_parallel_scan_reports_absolute_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A break or a bad line in a later chunk is reported with its line in the whole file."""
    events: list[dict[str, Any] | str] = list(cycles("control", 3000))
    del events[2500]
    log = write(tmp_path / "late.log", events)
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    code, doc = report(capsys, log, "--jobs", "2")
    assert code == 1
    assert task_of(doc, "control")["slot_accounting"]["problem"].startswith(f"{log}:2501:")
    events[2700] = "{oops"
    write(log, events)
    assert run_audit(log, "--jobs", "2") == 2
    assert f"{log}:2701: not valid JSON" in one_error(capsys)


# --- never a traceback ------------------------------------------------------------------------

_EVENT_NAMES = sorted(_logscan._SPECS)
_json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-3, max_value=3)
    | st.floats()
    | st.text(max_size=8)
)
_json_values = st.recursive(
    _json_scalars,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=6,
)


@st.composite
def _event_line(draw: st.DrawFn) -> str:
    """A JSON line shaped like a gridtick event: all fields right, or one wrong or missing."""
    name = draw(st.sampled_from(_EVENT_NAMES))
    spec = _logscan._SPECS[name]
    spoiled = draw(st.integers(0, 4 * len(spec)))  # mostly past the end: nothing spoiled
    obj: dict[str, Any] = {"event": name}
    for i, (key, kind) in enumerate(spec):
        if i == spoiled:
            if draw(st.booleans()):
                obj[key] = draw(_json_values)
            continue  # missing
        if kind == _logscan._STR:
            obj[key] = draw(st.sampled_from(["main", "t", "[red]", "\ud800"]))
        elif kind == _logscan._BOOL:
            obj[key] = draw(st.booleans())
        elif kind == _logscan._FLOAT:
            obj[key] = draw(st.floats(allow_nan=False, allow_infinity=False))
        elif kind == _logscan._INT_OR_NULL:
            obj[key] = draw(st.none() | st.integers(0, 5))
        elif kind == _logscan._COUNT:
            obj[key] = draw(st.integers(0, 5))
        else:
            obj[key] = draw(st.integers(-2, 5) | st.integers())
    text = json.dumps(obj)
    if draw(st.integers(0, 49)) == 0:
        text = text[: draw(st.integers(0, len(text)))]
    return text


_json_lines = st.one_of(*[_event_line()] * 8, _json_values.map(json.dumps), st.just(""))
_lines = st.lists(_json_lines, max_size=25) | st.lists(_json_lines | st.text(max_size=30))


def _audit_bytes(data: bytes, *argv: str) -> int:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.log"
        path.write_bytes(data)
        return run_audit(path, *argv)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data: bytes) -> None:
    """Arbitrary bytes end in exit 0, 1 or 2, never an exception."""
    assert _audit_bytes(data) in (0, 1, 2)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_lines, st.sampled_from([(), ("--max-p99", "1us", "--max-faults", "0")]))
def test_random_json_lines_never_raise(lines: list[str], argv: tuple[str, ...]) -> None:
    """Event-shaped, truncated and random JSON lines end in exit 0, 1 or 2, never raise."""
    code = _audit_bytes("\n".join(lines).encode("utf-8", "surrogatepass"), *argv)
    event(f"exit {code}")
    assert code in (0, 1, 2)
