"""What ``gridtick audit`` concludes about each task instance, from a scanned log.

Per instance the figures come from its ``cycle`` events when the log has them
(exact), else from its ``cycle_window`` summaries (their lateness histograms added up:
the same percentiles; in logs written before the windows carried one, p99 is the max
of the windows' p99, an upper bound), else from
the throttled anomaly events (lower bounds), else from its live-set events alone.

Slots are accounted per lattice segment (``_logacc``): inside each, run + skipped
+ paused = elapsed (for a replica's ``"one"`` task, elapsed leaves out the slots
owned elsewhere, its ``standby``); a task that joins late, pauses, is re-timed or leaves early is
no violation, a gap inside a segment is. Lateness is pooled over the segments
(each value is measured against the lattice of its own segment). Drift is not:
a slope across a re-time would compare lateness on two lattices, so each segment
gets its own, with the half-width of its 95 % interval (``_drift``: from the
cycle events, the scheduler's own estimator; from windows, the last window's).

A segment drifts only when its whole interval lies beyond the limit, ``|slope| -
ci > max_drift``; without an interval (fewer than ``_drift.MIN_CYCLES`` cycles, a
break in the run index, or a ``null`` in the window) it is ``n/a``, never
drifting. Windows of logs older than the field carry no interval: their slope is
judged alone once the segment has ``OLD_LOG_MIN_CYCLES`` cycles, ``n/a`` before.
The report gives the deciding segment: the one furthest beyond the limit, else
the one nearest to it, else (all ``n/a``) the largest |slope|.

Where the scheduler measured its wakes (asyncio), the windows carry the mean
host, loop and dispatch parts of the runs' lateness (``TaskStats.lateness_split``);
the report pools them over the windows, weighted by their runs, and names the
largest part: a task whose lateness is mostly the loop's is *loop-bound* (the
service's callbacks, not the host, make it late: SPEC §13's own thread or
process is what helps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from .._record._histogram import Histogram
from ._logacc import AnomalyAcc, CycleAcc, CycleSeg, LiveAcc
from ._logscan import Partial
from ._logwin import WindowAcc

__all__ = [
    "OLD_LOG_MIN_CYCLES",
    "Accounting",
    "AnomalyEvents",
    "Lateness",
    "LatenessParts",
    "TaskReport",
    "Violation",
    "reports",
]

OLD_LOG_MIN_CYCLES = 100
"""Cycles a segment needs for its slope to be judged without an interval (older logs)."""


@dataclass(frozen=True, slots=True)
class Lateness:
    """Lateness of one task's cycles, ns, signed (positive = late)."""

    min_ns: int
    """Smallest, exact."""
    mean_ns: int
    """Mean, rounded to an int."""
    p50_ns: int | None
    """Median, within 0.78 % (``None``: windows without their histogram, older logs)."""
    p99_ns: int
    """99th percentile, within 0.78 %; from windows without their histogram (logs
    written before it), the max of their p99 (an upper bound)."""
    p999_ns: int | None
    """99.9th percentile, within 0.78 % (``None`` where ``p50_ns`` is)."""
    max_ns: int
    """Largest, exact."""
    p99_upper_bound: bool
    """``p99_ns`` is an upper bound, not an estimate."""


@dataclass(frozen=True, slots=True)
class LatenessParts:
    """Where a task's lateness came from, pooled over its windows (means, ns)."""

    cycles: int
    """Runs split (count)."""
    host_mean_ns: int
    """The wake's host part: timer expiry to the loop's readiness."""
    loop_mean_ns: int
    """The wake's loop part: callbacks that ran ahead of the tick."""
    dispatch_mean_ns: int
    """The rest: the run's place in the dispatch pass, barrier waits."""

    @property
    def bound(self) -> str:
        """``"host"``, ``"loop"`` or ``"dispatch"``: the largest part."""
        parts = {
            "host": self.host_mean_ns,
            "loop": self.loop_mean_ns,
            "dispatch": self.dispatch_mean_ns,
        }
        return max(parts, key=parts.__getitem__)


def _parts(split: list[int] | None) -> LatenessParts | None:
    if split is None or not split[0]:
        return None
    runs, host, loop, dispatch = split
    return LatenessParts(
        runs,
        (2 * host + runs) // (2 * runs),
        (2 * loop + runs) // (2 * runs),
        (2 * dispatch + runs) // (2 * runs),
    )


@dataclass(frozen=True, slots=True)
class Accounting:
    """Whether every grid slot of a task is accounted for: run + skipped + paused = elapsed."""

    status: str
    """``"ok"``, ``"violated"`` or ``"n/a"`` (no cycle or window data)."""
    run: int | None
    """Cycles run in the observed span (count)."""
    skipped: int | None
    """Slots skipped inside the observed span (count)."""
    paused: int | None
    """Slots paused inside the observed span (count)."""
    elapsed: int | None
    """Slots of the observed span: ``last_slot - first_slot + 1`` summed over the
    segments (slots)."""
    breaks: int
    """Continuity breaks found (count): gaps, slot jumps, windows that do not follow on."""
    problem: str | None
    """The first break seen, ``file:line: what``."""


@dataclass(frozen=True, slots=True)
class AnomalyEvents:
    """The (throttled, informative) anomaly events logged for one task."""

    slot_skipped: int
    """``slot_skipped`` events (count)."""
    task_overrun: int
    """``task_overrun`` events (count)."""
    task_failed: int
    """``task_failed`` events (count)."""
    last_error: str | None
    """Last line of the latest failure's exception text."""


@dataclass(frozen=True, slots=True)
class TaskReport:
    """Everything the audit concluded about one task instance."""

    host: str
    """The machine (``""``: a log without ``host``, written before 0.2)."""
    pid: int
    scheduler: str
    task: str
    instance: int
    """0 for the first task of this name; +1 after each ``task_removed`` of the name."""
    mode: str | None
    """``grid``/``legacy`` from ``scheduler_started``, if logged."""
    period_ns: int | None
    """From the last ``cycle_window`` (ns), if logged."""
    source: str
    """``cycles``, ``windows``, ``anomalies`` or ``lifecycle``: where the figures come from."""
    cycles: int | None
    skipped: int
    paused_slots: int
    """Slots not run because the task was paused (count)."""
    segments: int
    """Lattice segments seen: 1, plus one per reschedule (count)."""
    removed: bool
    """A ``task_removed`` ended this instance."""
    overruns: int
    faults: int
    lateness: Lateness | None
    drift_ns_per_cycle: float | None
    """Least-squares slope of lateness over cycle index, ns/cycle: the deciding segment's."""
    drift_ci_ns_per_cycle: float | None
    """Half-width of its 95 % interval, ns/cycle (``None``: not known or too few cycles)."""
    drift_segment: int | None
    """The segment ``drift_ns_per_cycle`` is from (``None``: no drift, or not known)."""
    verdict: str
    """``bounded``, ``drifting`` or ``n/a``."""
    accounting: Accounting
    anomalies: AnomalyEvents
    lateness_split: LatenessParts | None = None
    """From the windows, where the scheduler measured its wakes (``None``: not logged)."""
    run: int = 0
    """The run of its scheduler (``TaskKey``'s: 1 for the first ``scheduler_started``, 2
    for the scheduler run again in the same process, ...)."""

    @property
    def key(self) -> tuple[str, int, str, int, str, int]:
        """Its ``TaskKey``."""
        return (self.host, self.pid, self.scheduler, self.run, self.task, self.instance)

    @property
    def label(self) -> str:
        """``task (scheduler main, pid 42)``; ``, instance 1`` for a task added again;
        ``host h,`` first when the log names the machine."""
        again = f", run {self.run}" if self.run > 1 else ""
        again += f", instance {self.instance}" if self.instance else ""
        host = f"host {self.host}, " if self.host else ""
        return f"{self.task} ({host}scheduler {self.scheduler}, pid {self.pid}{again})"


@dataclass(frozen=True, slots=True)
class Violation:
    """One failed check of one task."""

    report: TaskReport
    check: str
    """``max_drift``, ``max_p99``, ``max_skipped``, ``max_faults``, ``max_overruns``
    or ``slot_accounting``."""
    value: int | float
    limit: int | float
    message: str


class _Drift(NamedTuple):
    """One segment's drift: slope, interval half-width, segment number and how judged."""

    slope: float | None
    ci: float | None
    segment: int | None
    judged_ci: float | None
    """The half-width the verdict uses: ``ci``, 0.0 for an older log's long segment
    without one, ``None`` for no verdict (``n/a``)."""


_NO_DRIFT = _Drift(None, None, None, None)


class _Figures(NamedTuple):
    lateness: Lateness | None
    skipped: int
    paused: int
    accounting: Accounting
    drift: _Drift
    segments: int


def _where(at: tuple[str, int] | None, text: str) -> str:
    return text if at is None else f"{at[0]}:{at[1]}: {text}"


class _Problems:
    """Accounting breaks found so far: how many, and the first one's text."""

    def __init__(self) -> None:
        self.count = 0
        self.first: str | None = None

    def add(self, count: int, text: str) -> None:
        if count:
            self.count += count
            self.first = self.first or text

    def accounting(self, run: int, skipped: int, paused: int, elapsed: int) -> Accounting:
        ok = not self.count and run + skipped + paused == elapsed
        return Accounting(
            "ok" if ok else "violated", run, skipped, paused, elapsed, self.count, self.first
        )


def _deciding(drifts: list[_Drift]) -> _Drift:
    """The segment that decides the verdict: the largest ``|slope| - ci`` among those with
    an interval, else the largest |slope| (the latest of equals)."""
    judged = [d for d in drifts if d.slope is not None and d.judged_ci is not None]
    if judged:
        return max(reversed(judged), key=lambda d: abs(d.slope or 0.0) - (d.judged_ci or 0.0))
    best = _NO_DRIFT
    for d in drifts:
        if d.slope is not None and (best.slope is None or abs(d.slope) >= abs(best.slope)):
            best = d
    return best


def _verdict(drift: _Drift, max_drift: float) -> str:
    """``drifting`` when the whole interval lies beyond ``max_drift``; ``n/a`` without one."""
    if drift.slope is None or drift.judged_ci is None:
        return "n/a"
    return "drifting" if abs(drift.slope) - drift.judged_ci > max_drift else "bounded"


def _instance_problems(
    problems: _Problems, instance: int, what: str, first_index: int, at: tuple[str, int]
) -> None:
    if instance and first_index != 0:
        text = (
            f"after this name's task_removed, its first {what} has index {first_index}: "
            "a task added again starts at index 0"
        )
        problems.add(1, _where(at, text))


def _removed_problems(
    problems: _Problems, v: LiveAcc | None, what: str, ours: tuple[int, ...]
) -> None:
    """The final totals of ``task_removed`` against ours (which cover the whole instance)."""
    if v is None or v.removed is None:
        return
    names = ("cycles", "skipped_slots", "paused_slots")
    pairs = list(zip(names, v.removed, ours, strict=False))
    if any(a != b for _, a, b in pairs):
        theirs = ", ".join(f"{n} {a}" for n, a, _ in pairs)
        mine = ", ".join(f"{b}" for _, _, b in pairs)
        text = f"task_removed reports {theirs}; the {what} account for {mine}"
        problems.add(1, _where(v.removed_at, text))


def _window_problems(w: WindowAcc, problems: _Problems, instance: int, v: LiveAcc | None) -> None:
    # Named first: an event of the removed task logged after its task_removed breaks
    # the new instance's continuity too, and this says why.
    _instance_problems(problems, instance, "cycle_window", w.first_index, w.segs[0].first_at)
    problems.add(w.problems, _where(w.problem_at, w.problem or ""))
    for seg in w.segs:
        # Slots before the segment's first window, implied by its identity: never
        # negative, and only paused ones when that window holds the segment's first run.
        d = seg.first_slot - 1 - seg.first_prev_slot
        if d < 0 or (seg.opens and d > seg.first_paused):
            what = "first cycle_window" + ("" if seg is w.segs[0] else f" of segment {seg.number}")
            text = (
                f"the {what} accounts for slots from {seg.first_prev_slot + 1}, "
                f"but its first slot is {seg.first_slot}"
            )
            problems.add(1, _where(seg.first_at, text))
    if w.first_index == 0:
        _removed_problems(problems, v, "cycle_window summaries", (w.cycles, w.skipped, w.paused))


def _numbers(segs: list[CycleSeg], w: WindowAcc | None) -> list[int | None]:
    """Segment numbers of cycle segments: only the first may be unknown from the events."""
    numbers = [s.number for s in segs]
    if numbers[0] is None:
        if len(numbers) > 1 and numbers[1] is not None:
            numbers[0] = max(0, numbers[1] - 1)
        elif w is not None and len(numbers) == 1:
            numbers[0] = w.segs[-1].number
    return numbers


def _from_cycles(c: CycleAcc, w: WindowAcc | None, v: LiveAcc | None, instance: int) -> _Figures:
    """Figures from cycle events (windows cross-checked)."""
    segs = c.segments()
    run = c.total
    h = c.hist
    sy = sum(s.sy for s in segs)
    lateness = Lateness(
        min_ns=h.min,
        mean_ns=(2 * sy + run) // (2 * run),
        p50_ns=h.percentile(50),
        p99_ns=h.percentile(99),
        p999_ns=h.percentile(99.9),
        max_ns=h.max,
        p99_upper_bound=False,
    )
    numbers = _numbers(segs, w)
    pending = c.pend_segment is not None
    # Slots after the last run have no cycle event: at stop (or removal) the scheduler
    # puts them in the final account, which only cycle_window shows (last_slot moves on).
    trailing = 0
    if (
        w is not None
        and c.starts is None  # a "one" task's: slots owned elsewhere, too
        and not pending
        and w.last_index == c.last_index
        and numbers[-1] in (None, w.segs[-1].number)
    ):
        trailing = max(0, w.last_slot - segs[-1].last_slot)
    trailing_paused = trailing if v is not None and v.paused_now else 0
    skipped = c.skipped + trailing - trailing_paused
    problems = _Problems()
    _instance_problems(problems, instance, "cycle", c.first_index, c.first_at)
    problems.add(c.gaps, _where(c.problem_at, c.problem or ""))
    for i, (seg, number) in enumerate(zip(segs, numbers, strict=True)):
        if seg.opens and seg.first_skipped:
            k = seg.first_skipped
            if i == 0 and c.first_index == 0:
                text = f"the first cycle reports skipped {k} (a first cycle never skips)"
            else:
                text = (
                    f"the first cycle of segment {number} reports skipped {k} "
                    "(the first cycle of a segment never skips)"
                )
            problems.add(1, _where(seg.first_at, text))
    if c.first_index == 0:
        _removed_problems(problems, v, "cycle events", (run,))
    if w is not None:
        _window_problems(w, problems, instance, v)
        if w.first_index == c.first_index == 0 and w.last_index == c.last_index:
            # Both cover the whole run: their totals must agree exactly (the slots too,
            # on one lattice without pauses, where the two count them alike).
            plain = (
                len(segs) == 1
                and len(w.segs) == 1
                and not pending
                and not (w.paused or c.paused or c.pend_paused or c.paused_out)
                and (v is None or not v.pauses)
                and c.starts is None
            )
            checks = (
                ("cycles", run, w.cycles, True),
                ("skipped", skipped, w.skipped, plain),
                ("overruns", c.overruns, w.overruns, True),
                ("faults", c.faults, w.faults, True),
                ("last_slot", c.last_slot + trailing, w.last_slot, plain),
            )
            diff = [f"{n} {a} vs {b}" for n, a, b, on in checks if on and a != b]
            if diff:
                problems.add(
                    1, "cycle events and cycle_window summaries disagree: " + ", ".join(diff)
                )
    # The first record's skip (when the log starts mid-run) lies before first_slot, and
    # so does a segment's; paused slots announced before a segment's first record too.
    span_skipped = skipped - sum(s.first_skipped for s in segs)
    span_paused = c.paused + c.pend_paused + trailing_paused
    # A "one" task's slots owned elsewhere (standby) are not this replica's to account.
    elapsed = sum(s.last_slot - s.first_slot + 1 for s in segs) + trailing - c.standby
    drifts = []
    for seg, number in zip(segs, numbers, strict=True):
        ci = seg.drift_ci()
        drifts.append(_Drift(seg.slope(), ci, number, ci))
    return _Figures(
        lateness=lateness,
        skipped=skipped,
        paused=w.paused if w is not None else 0 if v is None else v.resumed_paused,
        accounting=problems.accounting(run, span_skipped, span_paused, elapsed),
        drift=_deciding(drifts),
        segments=max(
            len(segs) + pending,
            0 if w is None else len(w.segs),
            1 if v is None else 1 + v.rescheduled,
        ),
    )


def _from_windows(w: WindowAcc, v: LiveAcc | None, instance: int) -> _Figures:
    lateness = None
    if w.lmin is not None and w.lmax is not None and w.p99max is not None and w.cycles:
        mean = (2 * w.mean_sum + w.cycles) // (2 * w.cycles)
        if w.hist:  # every window's histogram: the run's, exactly
            h = Histogram.from_state((w.hist.as_dict(), mean * w.cycles, w.lmin, w.lmax))
            lateness = Lateness(
                min_ns=w.lmin,
                mean_ns=mean,
                p50_ns=h.percentile(50),
                p99_ns=h.percentile(99),
                p999_ns=h.percentile(99.9),
                max_ns=w.lmax,
                p99_upper_bound=False,
            )
        else:  # a log written before the windows carried one
            lateness = Lateness(
                min_ns=w.lmin,
                mean_ns=mean,
                p50_ns=None,
                p99_ns=w.p99max,
                p999_ns=None,
                max_ns=w.lmax,
                p99_upper_bound=True,
            )
    problems = _Problems()
    _window_problems(w, problems, instance, v)
    skipped = paused = elapsed = 0
    for seg in w.segs:
        # A log starting mid-run, or a segment whose task was paused before its first
        # run: slots before first_slot, skipped or (first) paused, lie outside the span.
        before = max(0, seg.first_slot - 1 - seg.first_prev_slot)
        before_paused = min(before, seg.first_paused)
        skipped += seg.skipped - (before - before_paused)
        paused += seg.paused - before_paused
        elapsed += seg.last_slot - seg.first_slot + 1 - seg.standby
    drifts = []
    for seg in w.segs:
        judged = seg.drift_ci
        if not seg.ci_logged and seg.cycles >= OLD_LOG_MIN_CYCLES:
            judged = 0.0  # an older log: its slope alone, over enough cycles
        drifts.append(_Drift(seg.drift, seg.drift_ci, seg.number, judged))
    return _Figures(
        lateness=lateness,
        skipped=w.skipped,
        paused=w.paused,
        accounting=problems.accounting(w.cycles, skipped, paused, elapsed),
        drift=_deciding(drifts),
        segments=max(len(w.segs), 1 if v is None else 1 + v.rescheduled),
    )


def _from_events(
    a: AnomalyAcc | None, v: LiveAcc | None
) -> tuple[str, _Figures, tuple[int | None, int, int]]:
    """Neither cycles nor windows: the throttled anomaly events (lower bounds), else the
    live-set events (``task_removed``'s final totals, if removed)."""
    na = Accounting("n/a", None, None, None, None, 0, None)
    segments = 1 if v is None else 1 + v.rescheduled
    paused = 0 if v is None else v.resumed_paused
    if a is not None or v is None:
        a = a or AnomalyAcc()
        f = _Figures(None, a.slots_reported_skipped, paused, na, _NO_DRIFT, segments)
        return "anomalies", f, (None, a.task_overrun, a.task_failed)
    if v.removed is None:
        return "lifecycle", _Figures(None, 0, paused, na, _NO_DRIFT, segments), (None, 0, 0)
    ran, skipped, paused = v.removed
    return "lifecycle", _Figures(None, skipped, paused, na, _NO_DRIFT, segments), (ran, 0, 0)


def reports(scanned: Partial, max_drift: float) -> list[TaskReport]:
    """One report per task instance seen, in ``TaskKey`` order."""
    keys = sorted(
        set(scanned.cycles) | set(scanned.windows) | set(scanned.anomalies) | set(scanned.live)
    )
    out = []
    for key in keys:
        host, pid, scheduler, run, task, instance = key
        c = scanned.cycles.get(key)
        w = scanned.windows.get(key)
        a = scanned.anomalies.get(key) or AnomalyAcc()
        v = scanned.live.get(key)
        counts: tuple[int | None, int, int]
        if c is not None:
            source = "cycles"
            f = _from_cycles(c, w, v, instance)
            counts = (c.total, c.overruns, c.faults)
        elif w is not None:
            source = "windows"
            f = _from_windows(w, v, instance)
            counts = (w.cycles, w.overruns, w.faults)
        else:
            source, f, counts = _from_events(a if key in scanned.anomalies else None, v)
        cycles, overruns, faults = counts
        out.append(
            TaskReport(
                host=host,
                pid=pid,
                scheduler=scheduler,
                task=task,
                instance=instance,
                mode=scanned.modes.get((host, pid, scheduler, run)),
                period_ns=None if w is None else w.period_ns,
                source=source,
                cycles=cycles,
                skipped=f.skipped,
                paused_slots=f.paused,
                segments=f.segments,
                removed=v is not None and v.removed is not None,
                overruns=overruns,
                faults=faults,
                lateness=f.lateness,
                drift_ns_per_cycle=f.drift.slope,
                drift_ci_ns_per_cycle=f.drift.ci,
                drift_segment=None if f.drift.slope is None else f.drift.segment,
                verdict=_verdict(f.drift, max_drift),
                accounting=f.accounting,
                anomalies=AnomalyEvents(
                    a.slot_skipped, a.task_overrun, a.task_failed, a.last_error
                ),
                lateness_split=None if w is None else _parts(w.split),
                run=run,
            )
        )
    return out
