"""gridtick audit over replicas' logs: who started which slots, handovers, double starts."""

from __future__ import annotations

import asyncio
import contextlib
import json
from pathlib import Path
from typing import Any

import pytest

from auditlogs import (
    EPOCH,
    PERIOD,
    grid_log,
    one_error,
    report,
    run_audit,
    started,
    stopped,
    task_of,
    write,
)
from gridtick._cli import _auditreplicas, _auditreport, _logscan

GROUP = "gateway"


def rstarted(replica: str, pid: int) -> dict[str, Any]:
    """``scheduler_started`` of a replica of the set ``GROUP``."""
    return {**started(pid=pid), "replica": replica, "replica_set": GROUP}


def acquired(
    task: str, replica: str, pid: int, fence: int, first_slot: int, handover: int = 0
) -> dict[str, Any]:
    """A ``task_acquired`` event."""
    return {
        "event": "task_acquired",
        "scheduler": "main",
        "pid": pid,
        "task": task,
        "replica": replica,
        "fence": fence,
        "first_slot": first_slot,
        "handover_slots": handover,
    }


def released(
    task: str, replica: str, pid: int, fence: int, last_slot: int, reason: str = "stop"
) -> dict[str, Any]:
    """A ``task_released`` event."""
    return {
        "event": "task_released",
        "scheduler": "main",
        "pid": pid,
        "task": task,
        "replica": replica,
        "fence": fence,
        "last_slot": last_slot,
        "reason": reason,
    }


def runs(
    task: str, pid: int, slots: list[int], fence: int | list[int], first_index: int = 0
) -> list[dict[str, Any]]:
    """``cycle`` events of a "one" task that started exactly ``slots`` (ascending); a slot
    jump is owned elsewhere (standby), ``skipped`` stays 0."""
    out = []
    fences = fence if isinstance(fence, list) else [fence] * len(slots)
    for i, (slot, f) in enumerate(zip(slots, fences, strict=True)):
        nominal = EPOCH + slot * PERIOD
        out.append(
            {
                "event": "cycle",
                "scheduler": "main",
                "pid": pid,
                "task": task,
                "index": first_index + i,
                "slot": slot,
                "nominal_ns": nominal,
                "start_ns": nominal + 30_000,
                "end_ns": nominal + 50_000,
                "lateness_ns": 30_000,
                "jitter_ns": None,
                "exec_ns": 20_000,
                "skipped": 0,
                "faulted": False,
                "overrun": False,
                "fence": f,
            }
        )
    return out


def window(
    task: str,
    pid: int,
    *,
    first_index: int,
    cycles: int,
    first_slot: int,
    last_slot: int,
    slots: list[list[int]],
    fence: int | None,
    standby: int,
    skipped: int = 0,
) -> dict[str, Any]:
    """A ``cycle_window`` of a "one" task (slots, fence, standby as REPLICAS.md fixes them)."""
    return {
        "event": "cycle_window",
        "scheduler": "main",
        "pid": pid,
        "task": task,
        "period_ns": PERIOD,
        "cycles": cycles,
        "first_index": first_index,
        "last_index": first_index + cycles - 1,
        "first_slot": first_slot,
        "last_slot": last_slot,
        "skipped": skipped,
        "overruns": 0,
        "faults": 0,
        "lateness_min_ns": 30_000 if cycles else 0,
        "lateness_mean_ns": 30_000 if cycles else 0,
        "lateness_max_ns": 30_000 if cycles else 0,
        "lateness_p99_ns": 30_000 if cycles else 0,
        "drift_ns_per_cycle": 0.0,
        "window_start_ns": 0,
        "window_end_ns": 1,
        "paused": 0,
        "segment": 0,
        "slots": slots,
        "fence": fence,
        "standby": standby,
    }


def three_replicas() -> dict[str, list[dict[str, Any]]]:
    """r1 runs slots 1-40 and stops cleanly; r2 takes 41-80 and is killed; r3 takes 83-120
    (2 slots lost in the handover). An "each" task runs on all three."""
    each = {
        pid: [
            {**e, "index": i, "slot": i + 1}
            for i, e in enumerate(runs("heartbeat", pid, list(range(1, 121)), 0))
        ]
        for pid in (11, 12, 13)
    }
    for events in each.values():
        for e in events:
            del e["fence"]
    r1 = [
        rstarted("r1", 11),
        acquired("dev", "r1", 11, 1, 1),
        *runs("dev", 11, list(range(1, 41)), 1),
        released("dev", "r1", 11, 1, 40, "stop"),
        *each[11][:40],
        stopped(pid=11),
    ]
    r2 = [
        rstarted("r2", 12),
        acquired("dev", "r2", 12, 2, 41),
        *runs("dev", 12, list(range(41, 81)), 2),
        *each[12][:80],
    ]
    r3 = [
        rstarted("r3", 13),
        acquired("dev", "r3", 13, 3, 83, handover=2),
        *runs("dev", 13, list(range(83, 121)), 3),
        *each[13],
        stopped(pid=13),
    ]
    return {"r1": r1, "r2": r2, "r3": r3}


def files(tmp_path: Path, logs: dict[str, list[dict[str, Any]]]) -> list[Path]:
    return [write(tmp_path / f"{name}.jsonl", events) for name, events in logs.items()]


def test_three_replicas_who_ran_what_and_the_handovers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Per "one" task: each replica's started slots, the handovers with their length and
    reason; standby slots are no slot-accounting gap; exit 0."""
    code, doc = report(capsys, *files(tmp_path, three_replicas()))
    assert code == 0, doc["violations"]
    (dev,) = doc["replicas"]
    assert (dev["replica_set"], dev["task"], dev["ok"]) == (GROUP, "dev", True)
    owners = [(o["replica"], o["pid"], o["slots"], o["runs"], o["fences"]) for o in dev["owners"]]
    assert owners == [
        ("r1", 11, [[1, 40]], 40, [1]),
        ("r2", 12, [[41, 80]], 40, [2]),
        ("r3", 13, [[83, 120]], 38, [3]),
    ]
    assert [
        (h["from"], h["to"], h["last_slot"], h["first_slot"], h["slots"], h["reason"], h["fence"])
        for h in dev["handovers"]
    ] == [("r1", "r2", 40, 41, 0, "stop", 2), ("r2", "r3", 80, 83, 2, None, 3)]
    assert dev["handovers"][1]["handover_slots"] == 2
    assert dev["double_starts"] == []
    for pid in (11, 12, 13):
        assert task_of(doc, "dev", pid)["slot_accounting"]["status"] == "ok"
    # The "each" task is no replica task: it is in the task table only.
    assert {r["task"] for r in doc["replicas"]} == {"dev"}
    run_audit(*files(tmp_path, three_replicas()))
    out = capsys.readouterr().out
    assert "replicas: set 'gateway'" in out
    assert "handover: dev r2 (pid 12) -> r3 (pid 13) after slot 80, first start slot 83: " in out
    assert "2 slot(s) not started (no release logged, fence 3, counted handover_slots 2)" in out


def test_double_start_is_a_violation_naming_task_slots_and_replicas(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two replicas that both started slots 45..50: exit 1, one FAIL line naming them."""
    logs = {
        "r1": [rstarted("r1", 11), *runs("dev", 11, list(range(1, 51)), 1)],
        "r2": [rstarted("r2", 12), *runs("dev", 12, list(range(45, 91)), 2)],
    }
    code, doc = report(capsys, *files(tmp_path, logs))
    assert code == 1
    (v,) = doc["violations"]
    assert (v["check"], v["pid"], v["task"], v["value"], v["limit"]) == (
        "double_start",
        12,
        "dev",
        6,
        0,
    )
    assert v["message"] == (
        "double start: slots 45..50 of task 'dev' (replica set 'gateway') started by "
        "r1 (pid 11) and r2 (pid 12) (6 slot(s))"
    )
    (dev,) = doc["replicas"]
    assert dev["double_starts"] == [
        {"first_slot": 45, "last_slot": 50, "slots": 6, "replicas": ["r1", "r2"], "pids": [11, 12]}
    ]
    assert dev["ok"] is False
    code = run_audit(*files(tmp_path, logs))
    out = capsys.readouterr().out
    assert code == 1
    assert "FAIL dev (scheduler main, pid 12): double start: slots 45..50" in out


def test_one_interleaved_file_reads_as_the_three_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The replicas' lines interleaved in one file give the same replica report."""
    logs = three_replicas()
    _, apart = report(capsys, *files(tmp_path, logs))
    mixed: list[dict[str, Any]] = []
    streams = list(logs.values())
    for i in range(max(map(len, streams))):
        mixed.extend(s[i] for s in streams if i < len(s))
    code, together = report(capsys, write(tmp_path / "all.jsonl", mixed))
    assert code == 0
    assert together["replicas"] == apart["replicas"]
    assert together["tasks"] == apart["tasks"]


def test_a_skipped_slot_is_not_a_start(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An owner that skipped slot 10 (late) did not start it: another replica's start of
    slot 10 is no double start; the owner's ranges are split around it."""
    r1 = runs("dev", 11, [*range(1, 10), *range(11, 21)], 1)
    r1[9]["skipped"] = 1  # slot 11 after a skip, not a standby jump
    logs = {
        "r1": [rstarted("r1", 11), *r1],
        "r2": [rstarted("r2", 12), *runs("dev", 12, [10], 2)],
    }
    code, doc = report(capsys, *files(tmp_path, logs))
    assert code == 0, doc["violations"]
    (dev,) = doc["replicas"]
    assert [o["slots"] for o in dev["owners"]] == [[[1, 9], [11, 20]], [[10, 10]]]
    assert task_of(doc, "dev", 11)["skipped"] == 1
    # one slot later, r2's start collides with r1's
    logs["r2"] = [rstarted("r2", 12), *runs("dev", 12, [11], 2)]
    code, doc = report(capsys, *files(tmp_path, logs))
    assert code == 1
    assert doc["replicas"][0]["double_starts"][0]["first_slot"] == 11


def test_windows_alone_show_the_owners_and_a_double_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without cycle events the windows' slots ranges (the shared grid's) are used; a
    window of standby slots only spans none of the task's own slots and is no gap."""
    r1 = [
        rstarted("r1", 11),
        window("dev", 11, first_index=0, cycles=50, first_slot=0, last_slot=49,
               slots=[[1, 50]], fence=1, standby=0),
        window("dev", 11, first_index=50, cycles=0, first_slot=50, last_slot=49,
               slots=[], fence=None, standby=50),
    ]  # fmt: skip
    r2 = [
        rstarted("r2", 12),
        window("dev", 12, first_index=0, cycles=0, first_slot=0, last_slot=-1,
               slots=[], fence=None, standby=50),
        window("dev", 12, first_index=0, cycles=49, first_slot=0, last_slot=48,
               slots=[[52, 100]], fence=2, standby=1),
    ]  # fmt: skip
    code, doc = report(capsys, *files(tmp_path, {"r1": r1, "r2": r2}))
    assert code == 0, doc["violations"]
    (dev,) = doc["replicas"]
    assert [(o["slots"], o["fences"], o["standby_slots"]) for o in dev["owners"]] == [
        ([[1, 50]], [1], 50),
        ([[52, 100]], [2], 51),
    ]
    assert [(h["last_slot"], h["first_slot"], h["slots"]) for h in dev["handovers"]] == [
        (50, 52, 1)
    ]
    for pid in (11, 12):
        assert task_of(doc, "dev", pid)["slot_accounting"]["status"] == "ok"
    r2[2] = window("dev", 12, first_index=0, cycles=51, first_slot=0, last_slot=50,
                   slots=[[50, 100]], fence=2, standby=0)  # fmt: skip
    code, doc = report(capsys, *files(tmp_path, {"r1": r1, "r2": r2}))
    assert code == 1
    assert [v["message"].split(" of ")[0] for v in doc["violations"]] == ["double start: slot 50"]


def test_a_one_tasks_own_grid_moves_on_over_standby(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A replica owning slots 1-10 and 31-40: its cycle events' slots jump over the 20 slots
    owned elsewhere (standby, no gap); with its windows, the slots are the shared grid's."""
    cyc = runs("dev", 11, [*range(0, 10), *range(30, 40)], [1] * 10 + [3] * 10)
    for e in cyc:  # the task's own slot 0 is the shared grid's slot 1 (realtime: k * PERIOD)
        e["nominal_ns"] = (e["slot"] + 1) * PERIOD
    wins = [
        window("dev", 11, first_index=0, cycles=10, first_slot=0, last_slot=9,
               slots=[[1, 10]], fence=1, standby=0),
        window("dev", 11, first_index=10, cycles=0, first_slot=10, last_slot=9,
               slots=[], fence=None, standby=20),
        window("dev", 11, first_index=10, cycles=10, first_slot=30, last_slot=39,
               slots=[[31, 40]], fence=3, standby=0),
    ]  # fmt: skip
    code, doc = report(capsys, write(tmp_path / "r1.jsonl", [rstarted("r1", 11), *cyc, *wins]))
    assert code == 0, doc["violations"]
    t = task_of(doc, "dev", 11)
    assert t["slot_accounting"] == {**t["slot_accounting"], "status": "ok", "elapsed": 20}
    (dev,) = doc["replicas"]
    (owner,) = dev["owners"]
    assert owner["slots"] == [[1, 10], [31, 40]]
    assert (owner["fences"], owner["standby_slots"]) == ([1, 3], 20)


def test_fence_that_does_not_increase_is_a_violation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A new owner whose task_acquired fence is not above the previous owner's: exit 1."""
    logs = three_replicas()
    logs["r3"][1] = acquired("dev", "r3", 13, 2, 83, handover=2)
    code, doc = report(capsys, *files(tmp_path, logs))
    assert code == 1
    (v,) = doc["violations"]
    assert v["check"] == "fence"
    assert "fence 2 of r3 (pid 13) from slot 83 does not exceed fence 2 of r2" in v["message"]


def test_logs_without_replica_fields_have_no_replica_part(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log of schedulers without replicas: no "replicas" key, no replica table."""
    log = grid_log(tmp_path / "g.jsonl")
    code, doc = report(capsys, log)
    assert code == 0 and "replicas" not in doc
    run_audit(log)
    assert "replica" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        (
            lambda e: e[0].pop("replica_set"),
            'scheduler_started event has "replica" or "replica_set" but no "replica_set"',
        ),
        (lambda e: e[1].update(fence=1.5), 'task_acquired event: "fence" must be an integer'),
        (lambda e: e[1].pop("first_slot"), 'task_acquired event has no "first_slot" field'),
        (lambda e: e[2].update(fence="x"), 'cycle event: "fence" must be an integer'),
        (lambda e: e[-1].update(reason=3), 'task_released event: "reason" must be a string'),
    ],
)
def test_bad_replica_fields_name_the_line_and_the_rule(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], patch: Any, message: str
) -> None:
    """A malformed replica field: exit 2, one line naming the file, the line and the rule."""
    events = three_replicas()["r1"][:-1]
    events = events[:3] + events[42:43]  # started, acquired, one run, released
    patch(events)
    log = write(tmp_path / "bad.jsonl", events)
    assert run_audit(log) == 2
    line = one_error(capsys)
    assert str(log) in line and message in line, line


@pytest.mark.parametrize("slots", ["1-5", [[5, 1]], [[1, 2, 3]], [[1.0, 2]], [1, 2]], ids=str)
def test_bad_window_slots_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], slots: object
) -> None:
    """A cycle_window whose slots are not [first, last] integer pairs: exit 2."""
    w = window("dev", 11, first_index=0, cycles=5, first_slot=1, last_slot=5,
               slots=[[1, 5]], fence=1, standby=0)  # fmt: skip
    w["slots"] = slots
    log = write(tmp_path / "bad.jsonl", [rstarted("r1", 11), w])
    assert run_audit(log) == 2
    assert '"slots" must be a list of [first, last] integer pairs' in one_error(capsys)


def test_any_chunk_split_gives_the_same_replica_report(tmp_path: Path) -> None:
    """Chunks cut at any line (a big file scanned in parts) merge into the one-pass picture."""
    logs = three_replicas()
    r1 = runs("dev", 11, [*range(1, 10), *range(11, 21), *range(30, 41)], 1)
    r1[9]["skipped"] = 1
    logs["r1"] = [rstarted("r1", 11), *r1]
    mixed = [e for s in logs.values() for e in s]
    log = str(write(tmp_path / "all.jsonl", mixed))

    def picture(part: _logscan.Partial) -> Any:
        reports = _auditreport.reports(part, 1000.0)
        rtasks = _auditreplicas.replica_tasks(part)
        return _auditreplicas.to_json(rtasks), reports

    whole = picture(_logscan.scan([log]))
    ends = [0]
    with open(log, "rb") as f:
        for line in f:
            ends.append(ends[-1] + len(line))
    for cut in ends[1:-1:3]:
        plan = [(log, 0, cut, cut), (log, cut, None, ends[-1] - cut)]
        parts = [_logscan.scan_chunk(p, a, b) for p, a, b, _ in plan]
        assert picture(_logscan.merge(plan, parts)) == whole, cut
    assert whole[0][0]["owners"][0]["slots"] == [[1, 9], [11, 20], [30, 40]]


def test_task_filter_limits_the_replica_part(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--task for another task leaves the replica part out."""
    code, doc = report(capsys, *files(tmp_path, three_replicas()), "--task", "heartbeat")
    assert code == 0 and "replicas" not in doc


# --- logs of real schedulers on virtual time --------------------------------------------------


class FileLog:
    """A structlog-like logger writing JSON lines, as one replica's process would: bound
    fields go on every event (``pid`` made the replica's own, as in its own process)."""

    def __init__(
        self, path: Path, pid: int, fields: dict[str, Any] | None = None, alive: Any = None
    ) -> None:
        self.path, self.pid, self.fields = path, pid, fields or {}
        self.alive: list[bool] = [True] if alive is None else alive
        """``[False]``: the process is dead, nothing more is written."""

    def bind(self, **fields: Any) -> FileLog:
        bound = {**self.fields, **fields, "pid": self.pid}
        return FileLog(self.path, self.pid, bound, self.alive)

    def _log(self, event: str, **fields: Any) -> None:
        if not self.alive[0]:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"event": event, **self.fields, **fields}) + "\n")

    debug = info = warning = error = critical = exception = _log


P_ONE = 100_000_000


async def _replicas_run(tmp_path: Path, *, apart: bool = False) -> list[Path]:
    """Three replicas of one set on virtual time, 4 "one" tasks and an "each" task, logging
    cycles and windows each to its own file; the owner of dev0 is killed after 1 s.
    ``apart``: the third replica's coordinator is a store of its own (as two ``Local``
    directories would be), so it runs every "one" task beside the other two."""
    from gridtick.testing import MemoryCoordinator, MemoryStore, VirtualTime

    vt = VirtualTime(start_ns=10 * 1_000_000_000)
    store, other = MemoryStore(vt), MemoryStore(vt)
    scheds, paths, logs = [], [], []
    for i in range(3):
        path = tmp_path / f"r{i}.jsonl"
        paths.append(path)
        logs.append(FileLog(path, 100 + i))
        sched = vt.scheduler(
            replicas=MemoryCoordinator(other if apart and i == 2 else store, ttl=0),
            name="svc",
            logger=logs[-1],
            align=True,
            log_cycles=True,
            log_window=0.5,
        )
        for t in range(4):
            sched.add_cyclic(lambda: None, period_ns=P_ONE, name=f"dev{t}", placement="one")
        sched.add_cyclic(lambda: None, period_ns=P_ONE, name="heartbeat")
        scheds.append(sched)
    loop = asyncio.get_running_loop()
    tasks = [loop.create_task(s.run()) for s in scheds]
    await vt.settle()
    await vt.advance(1_000_000_000)
    owner = next(i for i, s in enumerate(scheds) if _owns(s, "dev0"))
    stats = scheds[owner].replica_stats()
    assert stats is not None
    logs[owner].alive[0] = False  # killed: its process writes nothing more
    store.kill(stats.replica)
    tasks[owner].cancel()
    await vt.advance(1_000_000_000)
    for i, s in enumerate(scheds):
        if i != owner:
            s.stop()
    while not all(t.done() for i, t in enumerate(tasks) if i != owner):
        await vt.advance(1_000_000)
    for t in tasks:
        with contextlib.suppress(asyncio.CancelledError):
            await t
    return paths


def _owns(sched: Any, task: str) -> bool:
    return bool(sched.stats()[task].owner)


@pytest.mark.asyncio
async def test_audit_of_real_schedulers_after_a_kill(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Three schedulers on virtual time, the owner of dev0 killed: the audit over the three
    logs shows every "one" task's owners, dev0's handover to another replica, no double
    start (exit 0), and the "each" task on all three."""
    paths = await _replicas_run(tmp_path)
    code, doc = report(capsys, *paths)
    assert code == 0, doc["violations"]
    by_task = {t["task"]: t for t in doc["replicas"]}
    assert sorted(by_task) == ["dev0", "dev1", "dev2", "dev3"]
    assert all(t["replica_set"] == "svc" and not t["double_starts"] for t in by_task.values())
    dev0 = by_task["dev0"]
    (move,) = dev0["handovers"]
    assert move["from"] != move["to"] and move["reason"] is None
    assert move["slots"] <= 2  # the next slot after the death, or one later
    # the new owner's fence is above the dead one's
    owners = {o["replica"]: o for o in dev0["owners"]}
    assert max(owners[move["to"]]["fences"]) > max(owners[move["from"]]["fences"])
    # slots of dev0 from its first start to its last: each started once, or in the handover
    started = sorted(s for o in dev0["owners"] for a, b in o["slots"] for s in range(a, b + 1))
    assert len(started) == len(set(started))
    assert started[-1] - started[0] + 1 == len(started) + move["slots"]
    each = [t for t in doc["tasks"] if t["task"] == "heartbeat"]
    assert len(each) == 3 and all(t["slot_accounting"]["status"] == "ok" for t in each)


@pytest.mark.asyncio
async def test_audit_of_real_schedulers_finds_a_double_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A replica coordinated through another store runs every "one" task beside the set:
    the audit names each task's double-started slots and both replicas (exit 1)."""
    paths = await _replicas_run(tmp_path, apart=True)
    code, doc = report(capsys, *paths)
    assert code == 1
    alone = json.loads(paths[2].read_text().splitlines()[0])["replica"]
    for t in doc["replicas"]:
        assert t["double_starts"], t["task"]
        assert all(alone in d["replicas"] and len(d["replicas"]) == 2 for d in t["double_starts"])
    doubles = [v for v in doc["violations"] if v["check"] == "double_start"]
    assert {v["task"] for v in doubles} == {"dev0", "dev1", "dev2", "dev3"}
    assert all("started by " in v["message"] and alone in v["message"] for v in doubles)


@pytest.mark.asyncio
async def test_a_release_and_re_acquire_inside_one_window_is_accounted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A replica's first cycle_window holding a release and a re-acquire of a "one" task
    (two slot ranges, the slots between owned elsewhere or handed over): its slot
    accounting holds, and a window whose span the runs do not fill still fails."""
    from gridtick.testing import MemoryCoordinator, MemoryStore, VirtualTime

    vt = VirtualTime(start_ns=10 * 1_000_000_000)
    store = MemoryStore(vt)
    names = [f"dev{t}" for t in range(8)]

    def replica(i: int) -> Any:
        sched = vt.scheduler(
            replicas=MemoryCoordinator(store, ttl="1s"),
            name="svc",
            logger=FileLog(tmp_path / f"r{i}.jsonl", 100 + i),
            align=True,
            log_window=60,  # one window: the whole run
        )
        for name in names:
            sched.add_cyclic(lambda: None, period_ns=P_ONE, name=name, placement="one")
        return sched

    loop = asyncio.get_running_loop()
    a = replica(0)
    run_a = loop.create_task(a.run())
    await vt.settle()
    await vt.advance(1_000_000_000)
    b = replica(1)
    run_b = loop.create_task(b.run())
    await vt.advance(1_000_000_000)  # b took some tasks from a (a released them)
    b.stop()
    while not run_b.done():
        await vt.advance(1_000_000)
    await run_b
    await vt.advance(1_000_000_000)  # a took them back
    a.stop()
    while not run_a.done():
        await vt.advance(1_000_000)
    await run_a
    path = tmp_path / "r0.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    back = [w for w in lines if w["event"] == "cycle_window" and len(w["slots"]) == 2]
    assert back  # the scenario: a's windows of the tasks it released and took back
    assert all(w["first_index"] == 0 for w in back)
    code, doc = report(capsys, path, tmp_path / "r1.jsonl")
    assert code == 0, doc["violations"]
    for w in back:
        entry = task_of(doc, w["task"], pid=100)
        assert entry["slot_accounting"]["status"] == "ok"
    # scanned in chunks cut before each such window: the same report
    log = str(path)
    whole = _auditreport.reports(_logscan.scan([log]), 1000.0)
    ends, marks = [0], []
    with open(log, "rb") as f:
        for line in f:
            if b'"cycle_window"' in line and json.loads(line) in back:
                marks.append(ends[-1])
            ends.append(ends[-1] + len(line))
    assert marks
    for cut in marks:
        plan = [(log, 0, cut, cut), (log, cut, None, ends[-1] - cut)]
        parts = [_logscan.scan_chunk(p, a, b) for p, a, b, _ in plan]
        assert _auditreport.reports(_logscan.merge(plan, parts), 1000.0) == whole, cut
    # a span one slot longer than its runs and the slots between its ranges: a real gap
    w = back[0]
    bad = {**w, "last_slot": w["last_slot"] + 1}
    write(tmp_path / "bad.jsonl", [lines[0], bad])
    code, doc = report(capsys, tmp_path / "bad.jsonl", "--task", w["task"])
    assert code == 1
    (violation,) = doc["violations"]
    assert violation["check"] == "slot_accounting"
    assert "cycle_window spans slots" in violation["message"]
