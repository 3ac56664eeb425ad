"""Replicas in ``gridtick audit``: which replica started which slots of each ``"one"`` task.

Replicas of one service (SPEC §14) log apart, one file per process or interleaved
in one; each scheduler's ``scheduler_started`` names its ``replica`` (member id)
and ``replica_set``. A task placed ``"one"`` shows itself by its records: its
``cycle`` events carry ``fence``, its ``cycle_window`` summaries ``slots`` (the
inclusive slot ranges that replica started in the window), ``fence`` and
``standby`` (slots of the window owned elsewhere). Logs without these fields have
no replica part: the audit is what it was.

Per replica and task instance the started slots are kept as inclusive ranges
(the windows' ``slots`` as logged; ``Starts`` for ``cycle`` events, from the scan's
break and skip paths only, used where the task has no windows): a range ends where
the replica stopped starting (a skipped slot, a slot owned elsewhere, a pause).
Across the replicas of a set the ranges of one task name are then compared: a slot
in the ranges of two replicas is a **double start** (a violation, exit 1, naming
the task, the slots and the replicas); the slots between the last start of one owner and the first
of the next are the handover, with its length, the release's reason
(``task_released``; none when the owner died or lost its lease silently) and the
new owner's ``task_acquired`` (fence, counted ``handover_slots``). Fences of a
task's ``task_acquired`` events, in slot order, must strictly increase: a fence
that does not is a violation too.

State is bounded by ownership changes and skips (each of them a log line), never
by the number of cycles.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from ._logschema import COUNT, INT, STR, LogInputError, Where, _bad, _fits

__all__ = [
    "Acquired",
    "Handover",
    "Overlap",
    "Owner",
    "Released",
    "ReplicaEvents",
    "ReplicaTask",
    "Starts",
    "WinStarts",
    "analyse",
    "replica_of",
    "to_json",
    "window_fields",
]

Range = tuple[int, int]
"""Inclusive ``(first, last)`` slots."""


# --- started slots of one replica -----------------------------------------------------------


class Starts:
    """The slots one replica started of one task instance, from its ``cycle`` events.

    The slots are the task's own (``cycle.slot``: counted from its first run on this
    replica); ``anchor`` ties them to the grid the replicas share (``absolute``).
    Closed ranges are in ``done``; the open one runs from ``first`` to the
    accumulator's last slot (``CycleAcc.last_slot``), which is not repeated here.
    """

    __slots__ = ("anchor", "done", "first")

    def __init__(self, slot: int, nominal_ns: int) -> None:
        self.done: list[Range] = []
        self.first = slot
        self.anchor = (slot, nominal_ns)
        """``(slot, nominal_ns)`` of the first record."""

    def shift(self, period_ns: int | None) -> int:
        """What turns its slots into the shared grid's (``nominal_ns // period_ns``, the
        slot the coordinator names for a lattice point on a shared grid); 0 when the
        period is not known (no ``cycle_window`` of the task in the log)."""
        if not period_ns:
            return 0
        slot, nominal = self.anchor
        return nominal // period_ns - slot

    def skip(self, slot: int, skipped: int) -> None:
        """A record at ``slot`` after ``skipped`` slots that were not started."""
        if self.first < slot:  # else the range opened at this very record
            self.done.append((self.first, slot - 1 - skipped))
            self.first = slot

    def jump(self, last_slot: int, slot: int) -> None:
        """A record at ``slot`` that does not follow the one at ``last_slot``."""
        self.done.append((self.first, last_slot))
        self.first = slot

    def ranges(self, last_slot: int) -> list[Range]:
        """Every range, the open one closed at ``last_slot``."""
        return _merged([*self.done, (self.first, last_slot)])

    def extend(self, later: Starts, skipped_before: int | None) -> None:
        """Fold in ``later``, the next chunk's starts (its first range opens at its first
        record). ``skipped_before``: that record continues ours after so many skipped
        slots (``None``: a break, already recorded by ``jump``)."""
        if skipped_before:
            self.skip(later.first if not later.done else later.done[0][0], skipped_before)
        if later.done:
            head = later.done[0]
            self.done.append((self.first, head[1]))
            self.done += later.done[1:]
            self.first = later.first


def _merged(ranges: Iterable[Range]) -> list[Range]:
    """Sorted, with touching or overlapping ranges joined."""
    out: list[Range] = []
    for a, b in sorted(ranges):
        if b < a:
            continue
        if out and a <= out[-1][1] + 1:
            if b > out[-1][1]:
                out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


class WinStarts:
    """The slots one replica started of one task instance, from its windows' ``slots``."""

    __slots__ = ("fences", "ranges", "standby")

    def __init__(self) -> None:
        self.ranges: list[Range] = []
        self.fences: list[int] = []
        """The windows' fences, each once, in order."""
        self.standby = 0

    def add(self, slots: list[Range], fence: int | None, standby: int) -> None:
        """One window's fields."""
        self.ranges += slots
        if fence is not None and (not self.fences or self.fences[-1] != fence):
            self.fences.append(fence)
        self.standby += standby

    def extend(self, later: WinStarts) -> None:
        """Fold in ``later`` (the same instance's next windows)."""
        self.ranges += later.ranges
        for f in later.fences:
            if not self.fences or self.fences[-1] != f:
                self.fences.append(f)
        self.standby += later.standby


# --- events ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Acquired:
    """A ``task_acquired``: a replica became the task's owner."""

    host: str
    pid: int
    scheduler: str
    task: str
    replica: str
    fence: int
    first_slot: int
    handover_slots: int
    run: int = 0
    """The run of its scheduler (``TaskKey``'s)."""


@dataclass(frozen=True, slots=True)
class Released:
    """A ``task_released``: a replica gave the task up (``stop``, ``rebalance``,
    ``lease_lost``)."""

    host: str
    pid: int
    scheduler: str
    task: str
    replica: str
    fence: int
    last_slot: int | None
    """``None``: it started nothing under that grant."""
    reason: str
    run: int = 0
    """The run of its scheduler (``TaskKey``'s)."""


@dataclass(slots=True)
class ReplicaEvents:
    """The replica events of a scan (each a log line: few)."""

    acquired: list[Acquired] = field(default_factory=list)
    released: list[Released] = field(default_factory=list)
    lease_lost: dict[tuple[str, int, str, int], int] = field(default_factory=dict)
    """``replica_lease_lost`` events per ``(host, pid, scheduler, run)`` (count)."""

    def extend(
        self, later: ReplicaEvents, run: Callable[[tuple[str, int, str, int]], int]
    ) -> None:
        """Append ``later``'s (the next chunk or file); ``run`` maps its run numbers to ours."""
        self.acquired += [
            replace(e, run=run((e.host, e.pid, e.scheduler, e.run))) for e in later.acquired
        ]
        self.released += [
            replace(e, run=run((e.host, e.pid, e.scheduler, e.run))) for e in later.released
        ]
        for (host, pid, scheduler, r), n in later.lease_lost.items():
            k = (host, pid, scheduler, run((host, pid, scheduler, r)))
            self.lease_lost[k] = self.lease_lost.get(k, 0) + n


def _text(event: str, name: str, obj: dict[str, Any], at: Where) -> str | None:
    value = obj.get(name)
    if value is not None and type(value) is not str:
        raise _bad(event, name, STR, value, *at)
    return value


def replica_of(obj: dict[str, Any], at: Where) -> tuple[str, str] | None:
    """``scheduler_started``'s ``(replica, replica_set)``, validated; ``None`` without them
    (a scheduler without ``replicas=``, or a log before 0.3)."""
    replica = _text("scheduler_started", "replica", obj, at)
    group = _text("scheduler_started", "replica_set", obj, at)
    if replica is None and group is None:
        return None
    if replica is None or group is None:
        missing = "replica" if replica is None else "replica_set"
        raise LogInputError(
            *at, f'scheduler_started event has "replica" or "replica_set" but no "{missing}"'
        )
    return replica, group


def window_fields(obj: dict[str, Any], at: Where) -> tuple[list[Range], int | None, int] | None:
    """A ``cycle_window``'s ``(slots, fence, standby)``, validated; ``None`` for an
    ``"each"`` task's (no ``slots``)."""
    if "slots" not in obj:
        return None
    slots = obj["slots"]
    ok = type(slots) is list
    ranges: list[Range] = []
    if ok:
        for r in slots:
            pair = type(r) is list and len(r) == 2 and _fits(r[0], INT) and _fits(r[1], INT)
            if not pair or r[1] < r[0]:
                ok = False
                break
            ranges.append((r[0], r[1]))
    if not ok:
        shown = json.dumps(slots, default=repr)
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        raise LogInputError(
            *at,
            'cycle_window event: "slots" must be a list of [first, last] integer pairs '
            f"with first <= last (got {shown})",
        )
    fence = obj.get("fence")
    if fence is not None and not _fits(fence, INT):
        raise _bad("cycle_window", "fence", INT, fence, *at)
    standby = obj.get("standby", 0)
    if not _fits(standby, COUNT):
        raise _bad("cycle_window", "standby", COUNT, standby, *at)
    return ranges, fence, standby


# --- the analysis ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Owner:
    """One replica's starts of a ``"one"`` task."""

    replica: str
    host: str
    pid: int
    scheduler: str
    instance: int
    slots: tuple[Range, ...]
    """The slots it started, inclusive ranges, ascending."""
    runs: int
    """Slots started (count)."""
    fences: tuple[int, ...]
    """The fences it held (``task_acquired``, else its windows'), ascending."""
    standby: int | None
    """Slots owned elsewhere, from its windows (``None``: not logged)."""
    lease_lost: int
    """``replica_lease_lost`` events of its scheduler (count)."""
    run: int = 0
    """The run of its scheduler (``TaskKey``'s): a scheduler run again in one process is
    another member."""

    @property
    def label(self) -> str:
        """``r1 (pid 42)``, ``r1 (host h, pid 42)``, ``r1 (pid 42, run 2)``."""
        host = f"host {self.host}, " if self.host else ""
        again = f", run {self.run}" if self.run > 1 else ""
        return f"{self.replica} ({host}pid {self.pid}{again})"


@dataclass(frozen=True, slots=True)
class Handover:
    """Ownership moving between two replicas' starts."""

    last_slot: int
    """The previous owner's last start before the move."""
    first_slot: int
    """The next owner's first start after it."""
    source: Owner
    target: Owner
    reason: str | None
    """``task_released``'s reason by the previous owner near ``last_slot`` (``None``: no
    release logged: it died, froze or lost its lease)."""
    fence: int | None
    """The next owner's ``task_acquired`` fence (``None``: not logged)."""
    counted: int | None
    """``task_acquired``'s ``handover_slots`` (``None``: not logged)."""

    @property
    def slots(self) -> int:
        """Slots no replica started while ownership moved (count; 0 when they overlap)."""
        return max(0, self.first_slot - self.last_slot - 1)


@dataclass(frozen=True, slots=True)
class Overlap:
    """Slots of one task started by more than one replica: a double start."""

    first: int
    last: int
    owners: tuple[Owner, ...]

    @property
    def slots(self) -> int:
        return self.last - self.first + 1


@dataclass(frozen=True, slots=True)
class ReplicaTask:
    """The replica picture of one ``"one"`` task across a replica set."""

    replica_set: str
    task: str
    owners: tuple[Owner, ...]
    handovers: tuple[Handover, ...]
    double_starts: tuple[Overlap, ...]
    fence_problem: str | None
    """A ``task_acquired`` whose fence does not exceed the previous owner's."""


@dataclass(frozen=True, slots=True)
class ReplicaInput:
    """What ``analyse`` reads for one task instance of one replica."""

    key: tuple[str, int, str, int, str, int]
    ranges: list[Range]
    runs: int
    fences: list[int]
    standby: int | None


def _overlaps(owners: Sequence[Owner]) -> list[Overlap]:
    """Slots in the ranges of more than one owner (a sweep over all range ends)."""
    points: list[tuple[int, int, int]] = []  # (slot, +1 open / -1 close, owner)
    for i, o in enumerate(owners):
        for a, b in o.slots:
            points.append((a, 0, i))  # opens sort before closes at one slot: inclusive
            points.append((b + 1, -1, i))
    points.sort(key=lambda p: (p[0], p[1]))
    active: dict[int, int] = {}
    out: list[Overlap] = []
    start: int | None = None
    who: set[int] = set()
    for slot, kind, i in points:
        if kind == 0:
            active[i] = active.get(i, 0) + 1
        else:
            active[i] -= 1
            if not active[i]:
                del active[i]
        if len(active) > 1:
            if start is None:
                start, who = slot, set(active)
            else:
                who |= set(active)
        elif start is not None:
            out.append(Overlap(start, slot - 1, tuple(owners[j] for j in sorted(who))))
            start, who = None, set()
    return _joined_overlaps(out)


def _joined_overlaps(found: list[Overlap]) -> list[Overlap]:
    out: list[Overlap] = []
    for o in found:
        if o.last < o.first:
            continue
        if out and o.first <= out[-1].last + 1 and o.owners == out[-1].owners:
            out[-1] = Overlap(out[-1].first, o.last, o.owners)
        else:
            out.append(o)
    return out


def _handovers(
    owners: Sequence[Owner], events: ReplicaEvents, set_task: tuple[str, str]
) -> list[Handover]:
    """Moves between consecutive starts of different owners, in slot order."""
    runs = sorted((a, b, i) for i, o in enumerate(owners) for a, b in o.slots)
    out: list[Handover] = []
    prev: tuple[int, int, int] | None = None
    for a, b, i in runs:
        if prev is not None and i != prev[2]:
            out.append(_handover(owners[prev[2]], owners[i], prev[1], a, events, set_task))
        if prev is None or i != prev[2] or b > prev[1]:
            prev = (a, b, i)
    return out


def _proc(o: Owner) -> tuple[str, int, str]:
    return (o.host, o.pid, o.scheduler)


def _handover(
    source: Owner,
    target: Owner,
    last: int,
    first: int,
    events: ReplicaEvents,
    set_task: tuple[str, str],
) -> Handover:
    task = set_task[1]
    reason = None
    best = None
    for r in events.released:
        if (
            r.last_slot is not None
            and (r.host, r.pid, r.scheduler) == _proc(source)
            and r.task == task
        ):
            d = abs(r.last_slot - last)
            if r.last_slot >= last and (best is None or d < best):
                best, reason = d, r.reason
    fence = counted = None
    near = None
    for e in events.acquired:
        if (e.host, e.pid, e.scheduler) == _proc(target) and e.task == task:
            d = abs(e.first_slot - first)
            if e.first_slot <= first and (near is None or d < near):
                near, fence, counted = d, e.fence, e.handover_slots
    return Handover(last, first, source, target, reason, fence, counted)


def analyse(
    inputs: Sequence[ReplicaInput],
    replicas: dict[tuple[str, int, str, int], tuple[str, str]],
    events: ReplicaEvents,
) -> list[ReplicaTask]:
    """The replica picture of every ``"one"`` task, per ``(replica_set, task)``.

    A scheduler without ``replica``/``replica_set`` in its ``scheduler_started``
    (a log starting after it) is put in the set of its scheduler name, under the
    member id its ``task_acquired`` events give, else ``pid N``.
    """
    ids: dict[tuple[str, int, str, int], str] = {}
    for e in events.acquired:
        ids.setdefault((e.host, e.pid, e.scheduler, e.run), e.replica)
    for r in events.released:
        ids.setdefault((r.host, r.pid, r.scheduler, r.run), r.replica)
    fences: dict[tuple[tuple[str, int, str, int], str], list[int]] = {}
    for e in events.acquired:
        fences.setdefault(((e.host, e.pid, e.scheduler, e.run), e.task), []).append(e.fence)
    groups: dict[tuple[str, str], list[Owner]] = {}
    for inp in inputs:
        host, pid, scheduler, run, task, instance = inp.key
        proc = (host, pid, scheduler, run)
        replica, group = replicas.get(proc, (ids.get(proc, f"pid {pid}"), scheduler))
        held = sorted(set(fences.get((proc, task), inp.fences)))
        owner = Owner(
            replica,
            host,
            pid,
            scheduler,
            instance,
            tuple(_merged(inp.ranges)),
            inp.runs,
            tuple(held),
            inp.standby,
            events.lease_lost.get(proc, 0),
            run,
        )
        groups.setdefault((group, task), []).append(owner)
    out = []
    for (group, task), owners in sorted(groups.items()):
        owners.sort(key=lambda o: (o.slots[0][0] if o.slots else 1 << 63, o.replica, o.pid))
        members = {_proc(o) for o in owners}
        acquired = sorted(
            (
                e
                for e in events.acquired
                if e.task == task and (e.host, e.pid, e.scheduler) in members
            ),
            key=lambda e: (e.first_slot, e.fence),
        )
        problem = None
        for a, b in itertools.pairwise(acquired):
            if b.fence <= a.fence and (a.host, a.pid, a.scheduler) != (b.host, b.pid, b.scheduler):
                problem = (
                    f"fence {b.fence} of {b.replica} (pid {b.pid}) from slot {b.first_slot} "
                    f"does not exceed fence {a.fence} of {a.replica} (pid {a.pid}) from slot "
                    f"{a.first_slot}"
                )
                break
        out.append(
            ReplicaTask(
                group,
                task,
                tuple(owners),
                tuple(_handovers(owners, events, (group, task))),
                tuple(_overlaps(owners)),
                problem,
            )
        )
    return out


def ranges_text(ranges: Sequence[Range], limit: int = 6) -> str:
    """``0..41, 120..200`` (at most ``limit`` ranges, then ``... (+N)``)."""
    if not ranges:
        return "—"
    parts = [str(a) if a == b else f"{a}..{b}" for a, b in ranges[:limit]]
    more = len(ranges) - limit
    return ", ".join(parts) + (f", ... (+{more})" if more > 0 else "")


def overlap_message(task: ReplicaTask, o: Overlap) -> str:
    """A double start as the audit reports it."""
    slots = f"slot {o.first}" if o.first == o.last else f"slots {o.first}..{o.last}"
    who = " and ".join(x.label for x in o.owners)
    return (
        f"double start: {slots} of task {task.task!r} (replica set {task.replica_set!r}) "
        f"started by {who} ({o.slots} slot(s))"
    )


def to_json(tasks: Sequence[ReplicaTask]) -> list[dict[str, Any]]:
    """The ``replicas`` part of ``--json``."""

    again = any(o.run > 1 for t in tasks for o in t.owners)

    def owner(o: Owner) -> dict[str, Any]:
        return {
            "replica": o.replica,
            "host": o.host or None,
            "pid": o.pid,
            "scheduler": o.scheduler,
            **({"run": o.run} if again else {}),
            "instance": o.instance,
            "slots": [list(r) for r in o.slots],
            "runs": o.runs,
            "fences": list(o.fences),
            "standby_slots": o.standby,
            "lease_lost": o.lease_lost,
        }

    return [
        {
            "replica_set": t.replica_set,
            "task": t.task,
            "owners": [owner(o) for o in t.owners],
            "handovers": [
                {
                    "from": h.source.replica,
                    "from_pid": h.source.pid,
                    "to": h.target.replica,
                    "to_pid": h.target.pid,
                    "last_slot": h.last_slot,
                    "first_slot": h.first_slot,
                    "slots": h.slots,
                    "reason": h.reason,
                    "fence": h.fence,
                    "handover_slots": h.counted,
                }
                for h in t.handovers
            ],
            "double_starts": [
                {
                    "first_slot": o.first,
                    "last_slot": o.last,
                    "slots": o.slots,
                    "replicas": [x.replica for x in o.owners],
                    "pids": [x.pid for x in o.owners],
                }
                for o in t.double_starts
            ],
            "fence_problem": t.fence_problem,
            "ok": not t.double_starts and t.fence_problem is None,
        }
        for t in tasks
    ]
