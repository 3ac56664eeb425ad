"""``gridtick audit`` on a live task set: joins, pauses, reschedules and removals (SPEC §9)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from auditlogs import (
    added,
    cycles,
    final_window,
    interleave,
    one_error,
    paused,
    removed,
    report,
    rescheduled,
    resumed,
    run_audit,
    started,
    stopped,
    task_of,
    windows,
    write,
)
from gridtick._cli import _auditreport, _logscan
from gridtick._cli._logacc import NeedSequential

Events = list[dict[str, Any]]


def before(events: Events, index: int, *inserted: dict[str, Any]) -> Events:
    """``events`` with ``inserted`` just before the ``cycle`` of run ``index``."""
    at = next(i for i, e in enumerate(events) if e["event"] == "cycle" and e["index"] == index)
    return [*events[:at], *inserted, *events[at:]]


def entries(doc: dict[str, Any], name: str) -> list[dict[str, Any]]:
    """The JSON entries of every instance of one task name, in instance order."""
    return [t for t in doc["tasks"] if t["task"] == name]


def paused_run(task: str = "poll") -> tuple[Events, Events]:
    """100 runs, paused for 10 slots before run 50: cycle events with the live events
    in place, and 0.2 windows of 30 runs."""
    c = cycles(task, 100, pauses={50: 10})
    return before(c, 50, paused(task), resumed(task, 10)), windows(c, 30, segment=0)


def rescheduled_run(
    task: str = "poll", *, straggler: bool = True, late_2: int = 0
) -> tuple[Events, Events]:
    """Segment 0: 150 runs at 1 ms, 50 µs late; segment 1 (2 ms lattice, slots from 0
    again): 150 runs, 400 µs late (+``late_2`` ns per run). With ``straggler``, the
    run in flight at the reschedule is logged after ``task_rescheduled``."""
    s0 = cycles(task, 150, lateness=lambda i: 50_000 + i % 7)
    s1 = cycles(
        task, 150, first=150, first_slot=0, lateness=lambda i: 400_000 + i % 5 + late_2 * i
    )
    at = len(s0) - 1 if straggler else len(s0)
    events = [*s0[:at], rescheduled(task, 1), *s0[at:], *s1]
    return events, [*windows(s0, 50, segment=0), *windows(s1, 50, segment=1)]


# --- joining late -----------------------------------------------------------------------------


def test_task_joining_late_is_accounted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A task added to a running scheduler starts its own account at its first run."""
    a = cycles("control", 300)
    b = cycles("late", 100, lateness=lambda i: 60_000)
    events = [started(), *a[:200], added("late"), *interleave(a[200:], b)]
    events += [*windows(a, segment=0), *windows(b, 50, segment=0), stopped()]
    code, doc = report(capsys, write(tmp_path / "join.log", events))
    assert code == 0, doc["violations"]
    t = task_of(doc, "late")
    assert (t["cycles"], t["skipped"], t["paused_slots"], t["segments"]) == (100, 0, 0, 1)
    assert (t["instance"], t["removed"], t["slot_accounting"]["status"]) == (0, False, "ok")


# --- pause / resume ---------------------------------------------------------------------------


@pytest.mark.parametrize("source", ["cycles", "windows", "both"])
def test_paused_slots_are_not_a_gap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str
) -> None:
    """Slots missed while paused are accounted as paused, from cycles, windows or both."""
    c, w = paused_run()
    events = {"cycles": c, "windows": [paused("poll"), resumed("poll", 10), *w], "both": c + w}
    code, doc = report(capsys, write(tmp_path / "p.log", events[source]))
    assert code == 0, doc["violations"]
    t = task_of(doc, "poll")
    assert (t["source"], t["cycles"], t["skipped"], t["paused_slots"]) == (
        "windows" if source == "windows" else "cycles",
        100,
        0,
        10,
    )
    acc = t["slot_accounting"]
    assert (acc["status"], acc["run"], acc["skipped"], acc["paused"], acc["elapsed"]) == (
        "ok",
        100,
        0,
        10,
        110,
    )


def test_paused_window_without_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A window in which the task was paused throughout (0 runs, only paused) tiles."""
    c = cycles("poll", 60, pauses={30: 25})
    w = windows(c[:30], 30, segment=0)
    w.append(final_window(w[-1], paused=25))
    later = windows(c[30:], 30, segment=0)  # the pause is in the window before
    code, doc = report(capsys, write(tmp_path / "pw.log", [*w, *later]))
    assert code == 0, doc["violations"]
    acc = task_of(doc, "poll")["slot_accounting"]
    assert (acc["run"], acc["skipped"], acc["paused"], acc["elapsed"]) == (60, 0, 25, 85)


def test_paused_until_stop(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Slots paused after the last run (final window at stop) count as paused, not skipped."""
    c = cycles("poll", 80)
    w = windows(c, 40, segment=0)
    w.append(final_window(w[-1], paused=7))
    code, doc = report(capsys, write(tmp_path / "ps.log", [*c, paused("poll"), *w]))
    assert code == 0, doc["violations"]
    t = task_of(doc, "poll")
    assert (t["skipped"], t["paused_slots"]) == (0, 7)
    acc = t["slot_accounting"]
    assert (acc["run"], acc["skipped"], acc["paused"], acc["elapsed"]) == (80, 0, 7, 87)


def test_slot_jump_beyond_the_pause_still_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two slots lost besides the 10 paused ones are a gap: exit 1, with the expected slot."""
    c, _ = paused_run()
    for e in c:
        if e["event"] == "cycle" and e["index"] >= 70:
            e["slot"] += 2
    log = write(tmp_path / "g.log", c)
    code, doc = report(capsys, log)
    assert code == 1
    acc = task_of(doc, "poll")["slot_accounting"]
    assert acc["status"] == "violated" and acc["breaks"] == 1
    assert acc["problem"].endswith(
        "cycle slot 82 follows slot 79 with skipped 0 (expected slot 80)"
    )
    (v,) = doc["violations"]
    assert "run 100 + skipped 0 + paused 10 = 110, elapsed 112 slots" in v["message"]


def test_resume_announcing_fewer_slots_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A resume reporting fewer paused slots than the jump is a gap (message says so)."""
    c, _ = paused_run()
    c = [resumed("poll", 8) if e["event"] == "task_resumed" else e for e in c]
    code, doc = report(capsys, write(tmp_path / "r.log", c))
    assert code == 1
    assert task_of(doc, "poll")["slot_accounting"]["problem"].endswith(
        "cycle slot 60 follows slot 49 with skipped 0 and 8 paused (expected slot 58)"
    )


def test_window_paused_undercount_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A window whose paused count does not explain its slots breaks the tiling (exit 1)."""
    _, w = paused_run()
    w[1]["paused"] -= 3
    code, doc = report(capsys, write(tmp_path / "wu.log", w))
    assert code == 1
    acc = task_of(doc, "poll")["slot_accounting"]
    assert acc["problem"].endswith(
        "cycle_window slots do not follow on: the previous window ended at slot 29, "
        "this one accounts from slot 33"
    )


# --- reschedule -------------------------------------------------------------------------------


@pytest.mark.parametrize("source", ["cycles", "windows", "both"])
def test_reschedule_starts_a_segment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str
) -> None:
    """A re-time restarts slots and lateness: accounted per segment, drift per segment."""
    c, w = rescheduled_run()
    events = {"cycles": c, "windows": w, "both": c + w}[source]
    code, doc = report(capsys, write(tmp_path / "rs.log", events))
    assert code == 0, doc["violations"]
    t = task_of(doc, "poll")
    assert (t["cycles"], t["segments"], t["skipped"], t["paused_slots"]) == (300, 2, 0, 0)
    acc = t["slot_accounting"]
    assert (acc["status"], acc["run"], acc["elapsed"]) == ("ok", 300, 300)
    # Over both lattices lateness jumps by 350 µs at run 150: a slope of ~3 µs/cycle.
    # Per segment it is flat.
    assert abs(t["drift_ns_per_cycle"]) < 10 and t["verdict"] == "bounded"
    assert t["drift_segment"] in (0, 1)
    assert t["lateness_ns"]["max"] >= 400_000  # lateness is pooled over the segments


def test_drift_in_one_segment_is_reported_with_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A segment that drifts fails the gate; the report names its segment."""
    c, w = rescheduled_run(late_2=5_000)
    for events, source in ((c, "cycles"), (w, "windows")):
        code, doc = report(capsys, write(tmp_path / f"{source}.log", events))
        assert code == 1
        t = task_of(doc, "poll")
        assert (t["source"], t["verdict"], t["drift_segment"]) == (source, "drifting", 1)
        assert t["drift_ns_per_cycle"] == pytest.approx(5_000, rel=0.01)
        assert t["slot_accounting"]["status"] == "ok"


def test_reschedule_without_straggler(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The next run after task_rescheduled opens the new segment when nothing was in flight."""
    c, _ = rescheduled_run(straggler=False)
    code, doc = report(capsys, write(tmp_path / "r.log", c))
    assert code == 0, doc["violations"]
    assert task_of(doc, "poll")["slot_accounting"]["elapsed"] == 300


def test_slot_restart_without_reschedule_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Slots starting again at 0 with no task_rescheduled (or segment change) is a gap."""
    c, w = rescheduled_run()
    code, doc = report(capsys, write(tmp_path / "c.log", [e for e in c if "segment" not in e]))
    assert code == 1
    assert task_of(doc, "poll")["slot_accounting"]["problem"].endswith(
        "cycle slot 0 follows slot 149 with skipped 0 (expected slot 150)"
    )
    for e in w:
        e["segment"] = 0
    code, doc = report(capsys, write(tmp_path / "w.log", w))
    assert code == 1


def test_gap_inside_a_later_segment_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A lost run inside segment 1 is still a violation, in cycles and in windows."""
    c, w = rescheduled_run()
    c = [e for e in c if not (e["event"] == "cycle" and e["index"] == 220)]
    log = write(tmp_path / "c.log", c)
    code, doc = report(capsys, log)
    assert code == 1
    assert "cycle index 221 follows 219" in task_of(doc, "poll")["slot_accounting"]["problem"]
    del w[4]  # segment 1's second window
    code, doc = report(capsys, write(tmp_path / "w.log", w))
    assert code == 1
    assert (
        "starts at index 250, expected 200" in task_of(doc, "poll")["slot_accounting"]["problem"]
    )


def test_first_run_of_a_segment_never_skips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A segment's first cycle reporting skipped slots breaks the contract."""
    c, _ = rescheduled_run(straggler=False)
    first = next(e for e in c if e["event"] == "cycle" and e["index"] == 150)
    first["skipped"] = 2
    code, doc = report(capsys, write(tmp_path / "f.log", c))
    assert code == 1
    assert (
        "the first cycle of segment 1 reports skipped 2"
        in task_of(doc, "poll")["slot_accounting"]["problem"]
    )


def test_rescheduled_while_paused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Paused slots before a segment's first run lie outside its span (cycles and windows)."""
    s0 = cycles("poll", 50)
    s1 = cycles("poll", 50, first=50, first_slot=0)
    c = [*s0, paused("poll"), rescheduled("poll", 1), resumed("poll", 6), *s1]
    w = [*windows(s0, 25, segment=0), *windows(s1, 25, segment=1, lead_paused=6)]
    for events, source in ((c, "cycles"), (w, "windows")):
        code, doc = report(capsys, write(tmp_path / f"{source}.log", events))
        assert code == 0, doc["violations"]
        t = task_of(doc, "poll")
        assert (t["source"], t["segments"], t["paused_slots"]) == (source, 2, 6)
        acc = t["slot_accounting"]
        assert (acc["run"], acc["paused"], acc["elapsed"]) == (100, 0, 100)


# --- remove and add again ---------------------------------------------------------------------


def removed_and_added_again(*, totals: int = 100) -> Events:
    """``io`` runs 100 times, is removed, and added again: 40 runs from index 0."""
    old = cycles("io", 100, lateness=lambda i: 30_000)
    new = cycles("io", 40, lateness=lambda i: 90_000 + i * 7_000)  # drifts, alone
    return [
        started(),
        *old,
        *windows(old, 50, segment=0),
        removed("io", totals),
        added("io"),
        *new,
        *windows(new, 20, segment=0),
        stopped(),
    ]


def test_removed_name_added_again_is_a_new_instance(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A name added again after task_removed is audited fresh, never merged with the old."""
    code, doc = report(capsys, write(tmp_path / "ra.log", removed_and_added_again()))
    old, new = entries(doc, "io")
    assert (old["instance"], old["removed"], old["cycles"], old["verdict"]) == (
        0,
        True,
        100,
        "bounded",
    )
    assert (new["instance"], new["removed"], new["cycles"]) == (1, False, 40)
    assert old["slot_accounting"]["status"] == new["slot_accounting"]["status"] == "ok"
    assert new["lateness_ns"]["min"] == 90_000  # none of the old instance's values
    assert new["drift_ns_per_cycle"] == pytest.approx(7_000) and new["verdict"] == "drifting"
    assert code == 1
    (v,) = doc["violations"]
    assert (v["task"], v["instance"], v["check"]) == ("io", 1, "max_drift")
    assert run_audit(tmp_path / "ra.log") == 1
    assert "FAIL io (scheduler main, pid 100, instance 1): drift" in capsys.readouterr().out


def test_removed_totals_must_match(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """task_removed's final totals that the log does not account for are a violation."""
    code, doc = report(capsys, write(tmp_path / "t.log", removed_and_added_again(totals=120)))
    assert code == 1
    old = entries(doc, "io")[0]
    assert "task_removed reports cycles 120" in old["slot_accounting"]["problem"]


def test_old_instance_event_after_removal_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A window of the removed task logged after task_removed shows as a bad new instance."""
    events = removed_and_added_again()
    last_old = next(i for i, e in enumerate(events) if e["event"] == "task_removed") - 1
    events.insert(last_old + 1, events.pop(last_old))  # its last window after the removal
    code, doc = report(capsys, write(tmp_path / "late.log", events))
    assert code == 1
    problems = [t["slot_accounting"]["problem"] or "" for t in entries(doc, "io")]
    assert any("a task added again starts at index 0" in p for p in problems), problems


def test_removed_before_running(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A task added and removed before its first slot is reported from its final totals."""
    events = [started(), *cycles("control", 20), added("blip"), removed("blip", 0), stopped()]
    code, doc = report(capsys, write(tmp_path / "b.log", events))
    assert code == 0
    t = task_of(doc, "blip")
    assert (t["source"], t["cycles"], t["removed"], t["verdict"]) == ("lifecycle", 0, True, "n/a")
    assert t["slot_accounting"]["status"] == "n/a"


def test_table_shows_instances_and_paused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The text table has paused and segment columns, and marks instances and removals."""
    c, w = paused_run()
    events = [*c, *w, *removed_and_added_again()]
    run_audit(write(tmp_path / "t.log", events), "--wide")
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if "skipped" in line)
    assert "paused" in header and "segs" in header
    assert "io (removed)" in out and "io #1" in out
    poll = next(line for line in out.splitlines() if line.lstrip("│ ").startswith("poll"))
    assert " 10 " in poll


# --- old logs, bad fields ---------------------------------------------------------------------


def test_old_format_windows_still_pass(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """0.1 windows (no paused, no segment) audit as one segment with nothing paused."""
    w = windows(cycles("control", 250, skips={120: 3}))
    assert all("segment" not in e and "paused" not in e for e in w)
    code, doc = report(capsys, write(tmp_path / "old.log", w))
    assert code == 0
    t = task_of(doc, "control")
    assert (t["segments"], t["paused_slots"], t["drift_segment"], t["removed"]) == (1, 0, 0, False)
    assert t["slot_accounting"]["elapsed"] == 253


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("paused", -1, '"paused" must be an integer >= 0 (got -1)'),
        ("segment", "1", '"segment" must be an integer >= 0 (got "1")'),
        ("segment", None, '"segment" must be an integer >= 0 (got null)'),
    ],
)
def test_bad_new_window_field_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: object, rule: str
) -> None:
    """A 0.2 window field of the wrong type is unreadable input, named with its line."""
    w = windows(cycles("control", 100), 50, segment=0)
    w[1][field] = value
    log = write(tmp_path / "bad.log", w)
    assert run_audit(log) == 2
    assert f"{log}:2: cycle_window event: {rule}" in one_error(capsys)


def test_bad_live_event_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A live-set event without a field the audit reads is unreadable input."""
    event = resumed("poll", 3)
    del event["paused_slots"]
    log = write(tmp_path / "bad.log", [*cycles("poll", 5), event])
    assert run_audit(log) == 2
    assert f'{log}:6: task_resumed event has no "paused_slots" field' in one_error(capsys)


# --- chunked scans ----------------------------------------------------------------------------


def mixed_log(path: Path) -> Path:
    """Every live-set case in one log, interleaved: pauses, a reschedule with a straggler,
    a removal and a new instance."""
    pc, pw = paused_run("poll")
    rc, rw = rescheduled_run("retimed")
    io = removed_and_added_again()[1:-1]
    return write(path, [started(), *interleave(pc, rc, io), *pw, *rw, stopped()])


def test_split_anywhere_merges_like_one_pass(tmp_path: Path) -> None:
    """Two chunks split at any line merge into the one-pass result, or ask for one pass."""
    log = str(mixed_log(tmp_path / "m.log"))
    whole = _auditreport.reports(_logscan.scan([log]), 1000.0)
    assert any(r.accounting.status == "ok" and r.segments == 2 for r in whole)
    assert all(r.accounting.status == "ok" for r in whole)
    ends = [0]
    with open(log, "rb") as f:
        for line in f:
            ends.append(ends[-1] + len(line))
    inexact = 0
    for cut in ends[1:-1]:
        plan = [(log, 0, cut, cut), (log, cut, None, ends[-1] - cut)]
        parts = [_logscan.scan_chunk(p, a, b) for p, a, b, _ in plan]
        try:
            merged = _logscan.merge(plan, parts)
        except NeedSequential:
            inexact += 1
            continue
        assert _auditreport.reports(merged, 1000.0) == whole, cut
    assert 0 < inexact < 5  # only the seams right after a reschedule with a straggler


def test_inexact_seam_falls_back_to_one_pass(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A parallel scan split where the seam cannot be merged gives the one-pass report."""
    log = mixed_log(tmp_path / "m.log")
    code_1, sequential = report(capsys, log, "--jobs", "1")
    text = log.read_bytes()
    cut = text.index(b'"task_rescheduled"')
    cut = text.index(b"\n", cut) + 1  # the straggler's line starts the second chunk
    monkeypatch.setattr(
        _logscan,
        "_chunks",
        lambda p, jobs: [(p, 0, cut, cut), (p, cut, len(text), len(text) - cut)],
    )
    calls: list[int] = []

    def in_process(plan: list[Any], jobs: int, plot: bool) -> list[Any]:
        calls.append(len(plan))
        return [_logscan.scan_chunk(p, a, b, plot) for p, a, b, _ in plan]

    plan = _logscan._chunks(str(log), 2)
    with pytest.raises(NeedSequential):  # what the parallel scan runs into
        _logscan.merge(plan, in_process(plan, 2, False))
    calls.clear()
    monkeypatch.setattr(_logscan, "_scan_parallel", in_process)
    code, parallel = report(capsys, log, "--jobs", "2")
    assert calls == [2] and code == code_1 == 1  # io's second instance drifts
    assert parallel == sequential
