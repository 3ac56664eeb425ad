"""What a scan of a log chunk finds (``Partial``), and the events other than ``cycle``.

``_logscan`` reads the lines and runs the ``cycle`` hot path; every other gridtick
event goes to its handler here (``HANDLERS``), which validates it and adds it to
the chunk's ``Partial``. Partials of consecutive chunks merge with ``extend``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

from ._logacc import PAUSED, SEGMENT, AnomalyAcc, CycleAcc, LiveAcc, window_split
from ._logphase import PhaseAcc
from ._logreplicas import Acquired, Released, ReplicaEvents, WinStarts, replica_of, window_fields
from ._logschema import (
    OPTIONAL,
    SPECS,
    LogInputError,
    TaskKey,
    Where,
    checked,
    count_of,
    host_of,
    optional,
    timebase_of,
)
from ._logwin import WindowAcc, window_between, window_hist

__all__ = ["HANDLERS", "Name", "Partial", "Proc", "Run", "Stop", "new_cycles"]

Name = tuple[str, int, str, str]
"""``(host, pid, scheduler, task)``: a task name, whichever instance."""

Proc = tuple[str, int, str]
"""``(host, pid, scheduler)``: one scheduler of one process."""

Run = tuple[str, int, str, int]
"""``(host, pid, scheduler, run)``: one run of one scheduler of one process (``run``:
``TaskKey``'s)."""

_START_KEYS: Final = frozenset(
    [
        "event",
        *(name for name, _ in SPECS["scheduler_started"]),
        *(name for name, _ in OPTIONAL.get("scheduler_started", ())),
        *("host", "timebase", "replica", "replica_set", "timestamp"),
    ]
)
"""The fields that tell two ``scheduler_started`` apart (``epoch_ns``; structlog's
``timestamp`` where logged): the same in the block decoder's events (``_logfast``)."""

Stop = tuple[str, int | None, int | None]
"""``(reason, loop_stalls, host_stalls)`` of a ``scheduler_stopped`` (``None``: not in the
log; ``host_stalls`` only where the scheduler split its wakes, from 0.2)."""


@dataclass(slots=True)
class Partial:
    """Everything one scan of one chunk found (picklable: it crosses process boundaries)."""

    path: str
    lines: int = 0
    """Lines read (count)."""
    events: int = 0
    """gridtick events seen (count)."""
    error: tuple[int | None, str] | None = None
    """``(chunk-local line or None, reason)`` of the first unreadable input."""
    cycles: dict[TaskKey, CycleAcc] = field(default_factory=dict)
    windows: dict[TaskKey, WindowAcc] = field(default_factory=dict)
    anomalies: dict[TaskKey, AnomalyAcc] = field(default_factory=dict)
    live: dict[TaskKey, LiveAcc] = field(default_factory=dict)
    modes: dict[Run, str] = field(default_factory=dict)
    """``(host, pid, scheduler, run)`` -> ``mode`` of its ``scheduler_started``."""
    timebases: dict[Run, str] = field(default_factory=dict)
    """``(host, pid, scheduler, run)`` -> ``timebase`` of its ``scheduler_started``."""
    started: dict[Run, Where] = field(default_factory=dict)
    """Where each run's ``scheduler_started`` is."""
    stops: dict[Run, Stop] = field(default_factory=dict)
    """Each run's ``scheduler_stopped``: its reason and stalls (``Stop``)."""
    runs: dict[Proc, int] = field(default_factory=dict)
    """``scheduler_started`` events per scheduler (count): the run its next events belong
    to. In a chunk other than a file's first, run 0 is the run the chunk began in."""
    start_lines: dict[str, Where] = field(default_factory=dict)
    """Each distinct ``scheduler_started`` (its fields, canonical JSON) -> where first seen."""
    repeats: list[tuple[Where, Where]] = field(default_factory=list)
    """A ``scheduler_started`` seen again, field for field, in another file: the first and
    the second (the same log given twice: refused by the audit)."""
    removed: dict[tuple[str, int, str, int, str], int] = field(default_factory=dict)
    """``task_removed`` events per name and run (count): the instance its next events
    belong to."""
    current: dict[Name, CycleAcc] = field(default_factory=dict)
    """While scanning: the accumulator each name's ``cycle`` events go to."""
    phase: bool = False
    """Keep every run's instants (``--phase``)."""
    cut: list[tuple[str, int, str]] = field(default_factory=list)
    """``(path, line, reason)`` of each file's last line left out, cut short (a writer
    killed mid-line)."""
    replicas: dict[Run, tuple[str, str]] = field(default_factory=dict)
    """``(host, pid, scheduler, run)`` -> ``(replica, replica_set)`` of its ``scheduler_started``
    (schedulers with ``replicas=``)."""
    replica_events: ReplicaEvents = field(default_factory=ReplicaEvents)
    win_starts: dict[TaskKey, WinStarts] = field(default_factory=dict)
    """A ``"one"`` task's windows' ``slots``, per instance (``_logreplicas``)."""

    def key(self, host: str, pid: int, scheduler: str, task: str) -> TaskKey:
        """The instance a name's event belongs to at this point of the stream."""
        run = self.runs.get((host, pid, scheduler), 0)
        return (
            host,
            pid,
            scheduler,
            run,
            task,
            self.removed.get((host, pid, scheduler, run, task), 0),
        )

    def run(self, host: str, pid: int, scheduler: str) -> Run:
        """The run a scheduler's event belongs to at this point of the stream."""
        return (host, pid, scheduler, self.runs.get((host, pid, scheduler), 0))

    def relocate(self, offset: int) -> None:
        """Make every stored line number file-absolute (this chunk starts after ``offset``)."""
        if not offset:
            return
        for c in self.cycles.values():
            c.relocate(self.path, offset)
        for w in self.windows.values():
            w.relocate(self.path, offset)
        for v in self.live.values():
            v.relocate(self.path, offset)
        for proc, (path, line) in self.started.items():
            self.started[proc] = (path, line + offset)
        for text, (path, line) in self.start_lines.items():
            self.start_lines[text] = (path, line + offset)
        self.repeats = [  # both in this chunk: never, a repeat is in another file
            ((p1, l1 + offset), (p2, l2 + offset)) for (p1, l1), (p2, l2) in self.repeats
        ]
        self.cut = [(path, line + offset, reason) for path, line, reason in self.cut]

    def extend(self, later: Partial) -> None:
        """Fold in ``later`` (the next chunk or file, in order); ``NeedSequential`` if
        that cannot be done exactly."""
        self.lines += later.lines
        self.events += later.events

        def run(r: Run) -> Run:  # later's run numbers continue ours (0: the one going on)
            host, pid, scheduler, n = r
            return (host, pid, scheduler, self.runs.get((host, pid, scheduler), 0) + n)

        def mine(key: TaskKey) -> TaskKey:  # and so do its instance numbers, in a run
            host, pid, scheduler, n, task, instance = key
            r = run((host, pid, scheduler, n))[3]
            before = self.removed.get((host, pid, scheduler, r, task), 0) if n == 0 else 0
            return (host, pid, scheduler, r, task, before + instance)

        # The live-set events first: those before later's first record of an instance
        # apply to our records of it.
        for key, v in later.live.items():
            k = mine(key)
            c = self.cycles.get(k)
            if c is not None:
                v.replay(c)
            ours = self.live.get(k)
            if ours is None:
                if c is not None:
                    v.lead = []
                self.live[k] = v
            else:
                ours.extend(v, keep_lead=c is None)
        for key, c in later.cycles.items():
            k = mine(key)
            mc = self.cycles.get(k)
            if mc is None:
                lead = self.live.get(k)
                if lead is not None:
                    c.adopt_lead(lead.lead_segment())
                self.cycles[k] = c
            else:
                mc.extend(c)
        for key, w in later.windows.items():
            k = mine(key)
            mw = self.windows.get(k)
            if mw is None:
                self.windows[k] = w
            else:
                mw.extend(w)
        for key, a in later.anomalies.items():
            self.anomalies.setdefault(mine(key), AnomalyAcc()).extend(a)
        for key, ws in later.win_starts.items():
            k = mine(key)
            ours_ws = self.win_starts.get(k)
            if ours_ws is None:
                self.win_starts[k] = ws
            else:
                ours_ws.extend(ws)
        self.replicas.update({run(r): v for r, v in later.replicas.items()})
        self.replica_events.extend(later.replica_events, lambda r: run(r)[3])
        self.modes.update({run(r): v for r, v in later.modes.items()})
        self.timebases.update({run(r): v for r, v in later.timebases.items()})
        self.stops.update({run(r): v for r, v in later.stops.items()})
        self.started.update({run(r): v for r, v in later.started.items()})
        self.cut += later.cut
        for text, at in later.start_lines.items():
            first = self.start_lines.setdefault(text, at)
            if first[0] != at[0]:
                self.repeats.append((first, at))
        self.repeats += later.repeats
        for (host, pid, scheduler, n, task), count in later.removed.items():
            r = run((host, pid, scheduler, n))[3]
            name = (host, pid, scheduler, r, task)
            self.removed[name] = self.removed.get(name, 0) + count
        for proc, count in later.runs.items():  # last: run() above reads ours
            self.runs[proc] = self.runs.get(proc, 0) + count


# --- the rare events ------------------------------------------------------------------------


def _on_window(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    values = checked("cycle_window", obj, *at)
    paused, segment = optional("cycle_window", obj, *at)
    scheduler, pid, task = values[:3]
    host = host_of("cycle_window", obj, *at)
    drift = obj["drift_ns_per_cycle"]
    if type(drift) is float and not math.isfinite(drift):  # 1e999 parses as inf
        raise LogInputError(*at, f'cycle_window event: "drift_ns_per_cycle" is {drift}')
    key = part.key(host, pid, scheduler, task)
    w = part.windows.get(key)
    if w is None:
        w = part.windows[key] = WindowAcc(plot)
    one = window_fields(obj, at)
    if one is not None:
        ws = part.win_starts.get(key)
        if ws is None:
            ws = part.win_starts[key] = WinStarts()
        ws.add(*one)
    hist = window_hist(obj, at)
    split = window_split(obj, at)
    between = 0 if one is None else window_between(one[0])
    w.add(at, values, paused, segment, _drift_ci(obj, at), split, hist, one is not None, between)


def _drift_ci(obj: dict[str, Any], at: Where) -> tuple[bool, float | None]:
    """A window's ``drift_ci_ns_per_cycle`` (0.2): ``(present, value)``; null is allowed."""
    if "drift_ci_ns_per_cycle" not in obj:
        return False, None
    ci = obj["drift_ci_ns_per_cycle"]
    if ci is None:
        return True, None
    if type(ci) is int:  # JSON has one number type
        ci = float(ci)
    if type(ci) is not float or not (math.isfinite(ci) and ci >= 0):
        raise LogInputError(
            *at,
            'cycle_window event: "drift_ci_ns_per_cycle" must be a finite number >= 0 '
            f"or null (got {json.dumps(ci, default=repr)[:40]})",
        )
    return True, ci


def _on_started(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, mode, *_ = checked("scheduler_started", obj, *at)
    host = host_of("scheduler_started", obj, *at)
    timebase = timebase_of(obj, *at)
    replica = replica_of(obj, at)
    text = json.dumps(
        {k: v for k, v in obj.items() if k in _START_KEYS}, sort_keys=True, default=repr
    )
    first = part.start_lines.setdefault(text, at)
    if first[0] != at[0]:  # the same line in another file: that file repeats a log
        part.repeats.append((first, at))
    # A new run: its tasks are new instances, whatever the old run left going.
    proc = (host, pid, scheduler)
    part.runs[proc] = part.runs.get(proc, 0) + 1
    for name in [n for n in part.current if n[:3] == proc]:
        del part.current[name]
    run = part.run(host, pid, scheduler)
    part.started[run] = at
    part.modes[run] = mode
    part.timebases[run] = timebase
    if replica is not None:
        part.replicas[run] = replica


def _on_checked(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    # task_added: a new instance shows itself by its own events (a re-added name may be
    # logged before the old one's task_removed, so the add itself does not split
    # instances).
    checked(obj["event"], obj, *at)
    host_of(obj["event"], obj, *at)


def _on_stopped(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, reason, _cycles = checked("scheduler_stopped", obj, *at)
    run = part.run(host_of("scheduler_stopped", obj, *at), pid, scheduler)
    stalls = count_of("scheduler_stopped", "loop_stalls", obj, *at)
    part.stops[run] = (reason, stalls, count_of("scheduler_stopped", "host_stalls", obj, *at))


def _on_slot_skipped(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index, skipped, _slot = checked("slot_skipped", obj, *at)
    host = host_of("slot_skipped", obj, *at)
    a = part.anomalies.setdefault(part.key(host, pid, scheduler, task), AnomalyAcc())
    a.slot_skipped += 1
    a.slots_reported_skipped += skipped


def _on_overrun(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, *_ = checked("task_overrun", obj, *at)
    key = part.key(host_of("task_overrun", obj, *at), pid, scheduler, task)
    part.anomalies.setdefault(key, AnomalyAcc()).task_overrun += 1


def _on_failed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index = checked("task_failed", obj, *at)
    host = host_of("task_failed", obj, *at)
    a = part.anomalies.setdefault(part.key(host, pid, scheduler, task), AnomalyAcc())
    a.task_failed += 1
    text = obj.get("exception")
    if not isinstance(text, str) or not text.strip():
        text = obj.get("error")  # the scheduler also logs repr(exc) under "error"
    if isinstance(text, str) and text.strip():
        a.last_error = text.strip().splitlines()[-1][:200]


def _live(part: Partial, host: str, pid: int, scheduler: str, task: str) -> LiveAcc:
    key = part.key(host, pid, scheduler, task)
    v = part.live.get(key)
    if v is None:
        v = part.live[key] = LiveAcc()
    return v


def _on_paused(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns = checked("task_paused", obj, *at)
    v = _live(part, host_of("task_paused", obj, *at), pid, scheduler, task)
    v.pauses += 1
    v.paused_now = True


def _on_resumed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns, paused = checked("task_resumed", obj, *at)
    host = host_of("task_resumed", obj, *at)
    v = _live(part, host, pid, scheduler, task)
    v.paused_now = False
    v.resumed_paused += paused
    c = part.current.get((host, pid, scheduler, task))
    if c is not None:
        c.resumed(paused)
    elif paused:
        v.lead_op(PAUSED, paused)


def _on_rescheduled(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _period, _offset, _first, segment = checked("task_rescheduled", obj, *at)
    host = host_of("task_rescheduled", obj, *at)
    v = _live(part, host, pid, scheduler, task)
    v.rescheduled += 1
    c = part.current.get((host, pid, scheduler, task))
    if c is not None:
        c.rescheduled(segment)
    else:
        v.lead_op(SEGMENT, segment)


def _on_removed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns, cycles, skipped, paused = checked("task_removed", obj, *at)
    host = host_of("task_removed", obj, *at)
    v = _live(part, host, pid, scheduler, task)
    v.removed, v.removed_at = (cycles, skipped, paused), at
    run = part.runs.get((host, pid, scheduler), 0)
    counted = (host, pid, scheduler, run, task)
    part.removed[counted] = part.removed.get(counted, 0) + 1  # later events: the next instance
    part.current.pop((host, pid, scheduler, task), None)


def _on_acquired(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, replica, fence, first_slot, handover = checked("task_acquired", obj, *at)
    host = host_of("task_acquired", obj, *at)
    run = part.runs.get((host, pid, scheduler), 0)
    e = Acquired(host, pid, scheduler, task, replica, fence, first_slot, handover, run)
    part.replica_events.acquired.append(e)


def _on_released(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, replica, fence, last_slot, reason = checked("task_released", obj, *at)
    host = host_of("task_released", obj, *at)
    run = part.runs.get((host, pid, scheduler), 0)
    e = Released(host, pid, scheduler, task, replica, fence, last_slot, reason, run)
    part.replica_events.released.append(e)


def _on_lease_lost(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, _replica = checked("replica_lease_lost", obj, *at)
    run = part.run(host_of("replica_lease_lost", obj, *at), pid, scheduler)
    lost = part.replica_events.lease_lost
    lost[run] = lost.get(run, 0) + 1


def new_cycles(
    part: Partial,
    name: Name,
    index: int,
    slot: int,
    skipped: int,
    at: Where,
    plot: bool,
    anchor_ns: int | None = None,
) -> CycleAcc:
    """The accumulator of a name's first ``cycle`` event in this chunk (for its instance);
    ``anchor_ns``: the event's ``nominal_ns`` when it carries ``fence`` (a ``"one"`` task's,
    whose starts are kept)."""
    key = part.key(*name)
    v = part.live.get(key)
    segment = None if v is None else v.lead_segment()
    if segment is None:
        c = CycleAcc(
            index, slot, skipped, at, plot, 0 if index == 0 else None, anchor_ns=anchor_ns
        )
    else:
        c = CycleAcc(index, slot, skipped, at, plot, segment, opens=True, anchor_ns=anchor_ns)
    if part.phase:
        c.phase = PhaseAcc()
    part.cycles[key] = part.current[name] = c
    return c


Handler = Callable[[Partial, dict[str, Any], Where, bool], None]
HANDLERS: Final[dict[str, Handler]] = {
    "cycle_window": _on_window,
    "scheduler_started": _on_started,
    "scheduler_stopped": _on_stopped,
    "slot_skipped": _on_slot_skipped,
    "task_overrun": _on_overrun,
    "task_failed": _on_failed,
    "task_added": _on_checked,
    "task_removed": _on_removed,
    "task_paused": _on_paused,
    "task_resumed": _on_resumed,
    "task_rescheduled": _on_rescheduled,
    "task_acquired": _on_acquired,
    "task_released": _on_released,
    "replica_lease_lost": _on_lease_lost,
}
