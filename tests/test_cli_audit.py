"""``gridtick audit``: reading gridtick's JSON-lines logs and gating on their timing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from auditlogs import (
    PERIOD,
    cycles,
    grid_log,
    interleave,
    one_error,
    report,
    run_audit,
    started,
    stopped,
    task_of,
    windows,
    write,
)
from gridtick._cli import _logscan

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
        "paused": 0,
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
    # exact: a straight line has a zero-width interval
    assert "drift +150000.0 ± 0.0 ns/cycle exceeds --max-drift 1000 ns/cycle, the whole" in fail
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
        "schedulers",
        "ok",
        "exit_code",
    }
    assert doc["schedulers"] == [
        {
            "pid": 100,
            "scheduler": "main",
            "reason": "stop",
            "loop_stalls": None,
            "host_stalls": None,
        }
    ]
    assert doc["schema"] == "gridtick.audit/1" and doc["ok"] is True and doc["exit_code"] == 0
    assert doc["thresholds"] == {
        "max_drift_ns_per_cycle": 1000.0,
        "max_p99_ns": 1_000_000,
        "max_skipped": None,
        "max_faults": None,
        "max_overruns": None,
        "max_loop_stalls": None,
    }
    t = doc["tasks"][0]
    assert set(t) == {
        "pid",
        "scheduler",
        "task",
        "instance",
        "mode",
        "period_ns",
        "source",
        "cycles",
        "skipped",
        "paused_slots",
        "segments",
        "removed",
        "overruns",
        "faults",
        "lateness_ns",
        "drift_ns_per_cycle",
        "drift_ci_ns_per_cycle",
        "drift_segment",
        "verdict",
        "slot_accounting",
        "anomaly_events",
        "lateness_split",
        "ok",
    }
    assert t["lateness_split"] is None  # windows without the split fields
    assert set(t["lateness_ns"]) == {"min", "mean", "p50", "p99", "p999", "max", "p99_upper_bound"}
    assert all(isinstance(v, int) for k, v in t["lateness_ns"].items() if k != "p99_upper_bound")
    assert set(t["slot_accounting"]) == {
        "status",
        "run",
        "skipped",
        "paused",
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
    assert set(v) == {
        "pid",
        "scheduler",
        "task",
        "instance",
        "check",
        "value",
        "limit",
        "message",
    }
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


@pytest.mark.parametrize("name", ["p.xyz", "p.jpg", "p"])
def test_plot_of_an_unknown_format_is_refused_before_reading(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """``--plot p.xyz``: exit 2 naming the formats, before the logs are read (it was a
    matplotlib traceback and exit 1, read as a violation, after the audit)."""
    assert run_audit(tmp_path / "not-read.log", "--plot", tmp_path / name) == 2
    assert one_error(capsys) == (
        f"gridtick audit: error: `--plot` must end in one of .png, .svg, .pdf "
        f"(got '{tmp_path / name}')"
    )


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
