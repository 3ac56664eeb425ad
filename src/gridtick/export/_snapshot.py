"""Snapshots of a scheduler's statistics for the exporters: bucket counts, taken in slices.

Theory of operation
-------------------
An exporter runs on another thread (an HTTP server's, an OpenTelemetry
reader's), but the statistics belong to the scheduler's loop thread: a query
folds telemetry buffers that the dispatcher fills, so reading them from
another thread would race with it. So a snapshot is taken **on the loop**,
handed over with ``call_soon_threadsafe``, a few tasks per callback: each
slice stops after ``SLICE_BUDGET_NS`` of work and the next one is queued
behind whatever the loop has ready (a master-timer wake is served in between).

A snapshot does not fold: the loop's part of it is a few copies per task (each
histogram's sparse bucket counts, its exact sum, the raw values the dispatcher
buffered for it since its last batch, the drift fit's five integers). The
buffered values are bucketed later, off the loop, in the exporter's thread
(``cumulative``, ``HistSnapshot.counts``), and the histograms the loop owns are
left as they were: they fill in their own batches, as with no exporter, and
``sched.stats()`` returns exactly what it would have. What a snapshot reports
(counts, sums, drift) is what ``stats()`` reports at the same instant. A slice
starts only with a fold budget of idle time before the grid's next slot (else
it waits for the next master-timer wake's runs, once), so it does not sit in
front of a tick.

When the scheduler's loop is not running (not started, stopped), the scheduler
has stopped (closed or failed: its final account is made, and its loop may be
busy with, or blocked by, whatever its owner does next), or the caller is on
the loop thread, the snapshot is taken at once in the caller's thread. A scrape
waiting for its snapshot when the scheduler stops takes the rest at once too
(within ``_POLL_S``), rather than waiting ``DEFAULT_TIMEOUT_S`` for a loop that
may not come back to it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import operator
import threading
import time
from bisect import bisect_left, bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import accumulate, repeat
from typing import TYPE_CHECKING, Any

from .._core._dispatch import in_loop_thread
from .._modes import SchedulerState
from .._record._histogram import Histogram, bucket_value, key_and_upper
from .._record._stats import LinearFit

if TYPE_CHECKING:
    from .._core._task import Task
    from .._scheduler import Scheduler

__all__ = [
    "SLICE_BUDGET_NS",
    "BoundKeys",
    "GridGate",
    "HistSnapshot",
    "Snapshot",
    "TaskSnapshot",
    "cumulative",
    "cumulative_base",
    "cumulative_raw",
    "take_snapshot",
    "thresholds",
]

SLICE_BUDGET_NS = 200_000
"""Work one slice of a snapshot may do on the loop before the next is queued (ns)."""

_MARGIN_NS = 20_000
"""A slice ends this long before the grid's next wake at the latest (ns)."""

GATE_NEED_NS = 150_000
"""``GridGate``: the room an exporter thread wants before the grid's next wake (ns)."""
GATE_AFTER_NS = 60_000
"""``GridGate``: how long after the wake it sleeps on (ns), while the loop starts its phase."""
GATE_POLL_NS = 20_000
"""``GridGate``: then, how often it looks whether the loop has started the wake's runs (ns)."""
GATE_LONGEST_NS = 2_000_000
"""``GridGate``: the longest it waits for that after the wake (a loop that is late, or a
virtual clock that does not move: ns)."""

DEFAULT_TIMEOUT_S = 5.0
"""How long an exporter waits for the loop to take its snapshot (a blocked loop)."""

_POLL_S = 0.02
"""How often a waiting exporter looks whether the loop or the scheduler has ended (s)."""

_FINAL = (SchedulerState.CLOSED, SchedulerState.FAILED)
"""States whose account is final: nothing on the loop changes it any more."""


@dataclass(frozen=True, slots=True)
class HistSnapshot:
    """One histogram at the snapshot: its own buckets, plus the values not bucketed yet.

    ``base*``: a copy of the loop's histogram (sparse bucket key -> count, exact sum,
    min and max; all 0 when empty). ``pending``: the raw values (ns) recorded since
    the histogram's last batch, which the loop has not bucketed yet. Together they
    are what ``sched.stats()`` would report at the snapshot.
    """

    base: dict[int, int]
    base_total_ns: int
    base_min_ns: int = 0
    base_max_ns: int = 0
    pending: list[int] = field(default_factory=list)

    @property
    def count(self) -> int:
        """Number of values."""
        return sum(self.base.values()) + len(self.pending)

    @property
    def total_ns(self) -> int:
        """Exact sum of the values (ns)."""
        return self.base_total_ns + sum(self.pending)

    @property
    def min_ns(self) -> int:
        """Exact smallest value (ns; 0 when empty)."""
        if not self.pending:
            return self.base_min_ns
        low = min(self.pending)
        return min(low, self.base_min_ns) if self.base else low

    @property
    def max_ns(self) -> int:
        """Exact largest value (ns; 0 when empty)."""
        if not self.pending:
            return self.base_max_ns
        high = max(self.pending)
        return max(high, self.base_max_ns) if self.base else high

    @property
    def counts(self) -> dict[int, int]:
        """The sparse bucket counts of every value (a new dict when values were pending)."""
        if not self.pending:
            return self.base
        merged = Histogram()
        merged._counts = dict(self.base)
        merged.record_many(self.pending)
        return merged._counts


@dataclass(frozen=True, slots=True)
class TaskSnapshot:
    """One task's counters and histograms at the snapshot."""

    task: object
    """The task itself (identity only: a re-added name is another task)."""
    name: str
    group: str
    period_ns: int
    segment: int
    cycles: int
    skipped_slots: int
    paused_slots: int
    overruns: int
    faults: int
    fit: tuple[int, int, int, int, int, int]
    """The drift fit's accumulators (n, sx, sy, sxy, sxx) and the x of the first pending
    lateness value; see ``drift_ns_per_cycle``."""
    lateness: HistSnapshot
    jitter: HistSnapshot
    exec_time: HistSnapshot

    @property
    def drift_ns_per_cycle(self) -> float:
        """The drift slope ``stats()`` reports: the fit with the pending lateness values."""
        n, sx, sy, sxy, sxx, x0 = self.fit
        fit = LinearFit.from_state((n, sx, sy, sxy, sxx))
        fit.add_run(x0, self.lateness.pending)
        return fit.slope()


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Every task of one scheduler, and what taking the snapshot cost the loop."""

    scheduler: str
    tasks: list[TaskSnapshot]
    loop_stalls: int
    slices: int
    """Loop callbacks the snapshot took (0: taken in the caller's thread)."""
    longest_slice_ns: int
    """The longest time one slice held the loop (ns, wall clock: an OS preemption counts)."""
    longest_slice_cpu_ns: int
    """The most CPU time one slice used (ns, the loop thread's own time)."""
    total_ns: int
    """Wall time from asking to having the snapshot (ns)."""
    extra: list[Any] = field(default_factory=list)
    """What ``capture`` took of each task, in registration order (empty without it)."""
    host_stalls: int | None = None
    """Of ``loop_stalls``, those the host owed (``None`` where wakes are not split)."""


def _hist(h: Histogram, pending: list[int]) -> HistSnapshot:
    return HistSnapshot(dict(h._counts), h._total, h._min, h._max, pending[:])


def _task_snapshot(sched: Scheduler, task: Task) -> TaskSnapshot:
    # The counts of ``Scheduler._task_stats``, without its summaries and without a fold:
    # the buffered runs are accounted (C-level maps), their values copied, not bucketed.
    tel = task.telemetry
    tel.replay_buffered()
    return TaskSnapshot(
        task=task,
        name=task.name,
        group=task.group.name,
        period_ns=tel.period_ns,
        segment=tel.segment,
        cycles=tel.cycles,
        skipped_slots=tel.skipped + task.pending_skips,
        paused_slots=tel.paused + sched._paused_now(task),
        overruns=tel.overruns,
        faults=tel.faults,
        fit=(*tel.fit.state(), tel._fit_index0),
        lateness=_hist(tel.lateness, tel._lat),
        jitter=_hist(tel.jitter, tel._jit),
        exec_time=_hist(tel.exec_time, tel._exe),
    )


def _at_once(sched: Scheduler, then: Callable[[Scheduler, Task], Any] | None) -> Snapshot:
    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    everyone = list(sched._tasks.by_name.values())
    tasks = [_task_snapshot(sched, t) for t in everyone] if then is None else []
    extra = [] if then is None else [then(sched, t) for t in everyone]
    took, cpu = time.perf_counter_ns() - t0, time.thread_time_ns() - c0
    return Snapshot(
        sched.name,
        tasks,
        sched._wakes.stalls,
        0,
        took,
        cpu,
        took,
        extra,
        sched._wakes.measured_host_stalls(),
    )


def take_snapshot(
    sched: Scheduler,
    *,
    budget_ns: int | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    capture: Callable[[Scheduler, Task], Any] | None = None,
) -> Snapshot:
    """A snapshot of ``sched``: on its loop in slices if it runs in another thread.

    ``budget_ns``: the work per slice (default ``SLICE_BUDGET_NS``). ``capture``:
    what to take of each task instead of a ``TaskSnapshot`` (an exporter's own lean
    record); its results are ``Snapshot.extra`` and ``Snapshot.tasks`` is empty.
    """
    budget = SLICE_BUDGET_NS if budget_ns is None else budget_ns
    loop: asyncio.AbstractEventLoop | None = sched._loop
    if (
        loop is None
        or loop.is_closed()
        or not loop.is_running()
        or in_loop_thread(loop)
        or sched.state in _FINAL
    ):
        return _at_once(sched, capture)
    taker = _SlicedSnapshot(sched, loop, budget, capture)
    answer = taker.answer
    try:
        loop.call_soon_threadsafe(taker.step)
    except RuntimeError:  # closed meanwhile: nothing changes any more
        return _at_once(sched, capture)
    deadline = time.monotonic() + timeout
    while True:
        try:
            return answer.result(_POLL_S)
        except concurrent.futures.TimeoutError:
            # The loop ended, or the scheduler did (its final account is made; the loop
            # may be blocked by what its owner does next): the rest here, at once.
            if loop.is_closed() or not loop.is_running() or sched.state in _FINAL:
                with taker.lock:  # not while a slice runs on the loop
                    given_up = answer.cancel()
                if given_up:
                    return _at_once(sched, capture)
                continue
            if time.monotonic() >= deadline:
                answer.cancel()
                raise TimeoutError(
                    f"scheduler {sched.name!r}'s loop did not take a metrics snapshot "
                    f"within {timeout:g} s (is it blocked?)"
                ) from None


class _SlicedSnapshot:
    """One snapshot taken on the loop, a slice per ``step`` call.

    An object rather than a closure: a closure that queues itself holds itself in a
    reference cycle, which kept every snapshot alive until the cyclic garbage
    collector ran (and made it run: one collection every other scrape).
    """

    def __init__(
        self,
        sched: Scheduler,
        loop: asyncio.AbstractEventLoop,
        budget: int,
        capture: Callable[[Scheduler, Task], Any] | None,
    ) -> None:
        self.sched = sched
        self.loop = loop
        self.budget = budget
        self.capture = capture
        self.answer: concurrent.futures.Future[Snapshot] = concurrent.futures.Future()
        self.lock = threading.Lock()
        """Held by a slice on the loop, and by the caller while it gives up."""
        self.pending: list[Task] | None = None
        self.done: list[TaskSnapshot] = []
        self.extra: list[Any] = []
        self.longest = self.longest_cpu = self.slices = 0
        self.started = time.perf_counter_ns()
        self.yield_to_grid = sched._background.yield_to_grid
        self.idle_ns = sched._idle_ns

    def step(self, resumed: bool = False) -> None:
        with self.lock:
            self._step(resumed)

    def _step(self, resumed: bool) -> None:
        answer = self.answer
        if answer.done():
            return  # the caller gave up
        # Too close to a grid slot: after the next master-timer wake's runs (once; then
        # whatever the time, so a loop that is always late still gets its snapshot).
        # Only while the scheduler runs: a stopping one has no more wakes to wait for.
        held = self.yield_to_grid
        if (
            not resumed
            and held is not None
            and self.sched.state is SchedulerState.RUNNING
            and held(self.step, (True,))
        ):
            return
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        sched, capture = self.sched, self.capture
        try:
            pending = self.pending
            if pending is None:
                pending = self.pending = list(sched._tasks.by_name.values())
                pending.reverse()  # popped from the end: registration order
            room = self.budget
            if self.idle_ns is not None:
                room = min(room, self.idle_ns() - _MARGIN_NS)
            deadline = t0 + room
            while pending:  # one task at least per slice
                if capture is None:
                    self.done.append(_task_snapshot(sched, pending.pop()))
                else:
                    self.extra.append(capture(sched, pending.pop()))
                if time.perf_counter_ns() >= deadline:
                    break
        except BaseException as exc:
            _settle(answer.set_exception, exc)
            return
        self.slices += 1
        self.longest = max(self.longest, time.perf_counter_ns() - t0)
        self.longest_cpu = max(self.longest_cpu, time.thread_time_ns() - c0)
        if pending:
            self.loop.call_soon(self.step)  # behind what is ready now: a tick is served first
        else:
            took = time.perf_counter_ns() - self.started
            result = Snapshot(
                sched.name,
                self.done,
                sched._wakes.stalls,
                self.slices,
                self.longest,
                self.longest_cpu,
                took,
                self.extra,
                sched._wakes.measured_host_stalls(),
            )
            _settle(answer.set_result, result)


class GridGate:
    """Keeps an exporter thread's Python work away from the grid's wakes.

    Call it between pieces of work: when the master timer's next wake is
    nearer than the room a piece needs, it sleeps until just after the wake
    (``after_ns``, then until the loop has started that wake's runs), so the
    loop thread finds the interpreter lock free when its tick is due instead of
    waiting for a switch interval. The room a piece needs is ``need_ns`` or
    twice the longest recent piece (timed between calls, decaying by an eighth a
    call), whichever is more: on a loaded host a piece takes several times its
    quiet cost. It waits at most once per wake: a loop that is late (or a
    virtual clock that does not move) is not waited for again. Reading the grid
    from this thread is a hint only (no lock); anything unexpected means "no wait".
    """

    __slots__ = ("_after_ns", "_last", "_need_ns", "_piece", "_sched", "_waited", "waits")

    def __init__(
        self, sched: Scheduler, *, need_ns: int = GATE_NEED_NS, after_ns: int = GATE_AFTER_NS
    ) -> None:
        self._sched = sched
        self._need_ns = need_ns
        self._after_ns = after_ns
        self._waited: int | None = None
        self._last = 0  # perf_counter_ns at the end of the last call (0: none yet)
        self._piece = 0  # the longest recent piece of work between calls (ns, decaying)
        self.waits = 0
        """How many times it slept."""

    def __call__(self) -> None:
        t = time.perf_counter_ns()
        if self._last:
            piece = self._piece
            self._piece = max(t - self._last, piece - (piece >> 3))
        try:
            self._gate()
        finally:
            self._last = time.perf_counter_ns()

    def _gate(self) -> None:
        sched = self._sched
        try:
            heads = [g.grid.next_deadline_ns() for g in sched._grid_groups if g.grid is not None]
            nearest = min([d for d in heads if d is not None], default=None)
            if nearest is None:
                return
            lead = sched._lead
            wake = nearest - (lead.armed_ns if lead is not None else 0)
            idle = wake - sched._now()
        except Exception:  # the task set changed under us: no hint this time
            return
        if idle >= max(self._need_ns, 2 * self._piece) or wake == self._waited:
            return
        self._waited = wake
        self.waits += 1
        ticks = getattr(sched, "_ticks", None)
        time.sleep((max(idle, 0) + self._after_ns) / 1e9)
        # On until the loop has started that wake's runs (it counts the wake's ticks
        # right after): a phase that takes longer than ``after_ns`` is not made to
        # share the interpreter lock. At most ``GATE_LONGEST_NS`` past the wake.
        if ticks is None:
            return
        give_up = time.perf_counter_ns() + GATE_LONGEST_NS
        while getattr(sched, "_ticks", None) == ticks and time.perf_counter_ns() < give_up:
            time.sleep(GATE_POLL_NS / 1e9)


def _settle(setter: Callable[[Any], None], value: Any) -> None:
    with contextlib.suppress(concurrent.futures.InvalidStateError):  # the caller gave up
        setter(value)


class BoundKeys(list[int]):
    """Threshold keys (see ``thresholds``), with ``uppers``: for each, the smallest
    raw value (ns) above its bucket, to count raw values under the same bounds."""

    __slots__ = ("uppers",)

    def __init__(self, keys: list[int]) -> None:
        super().__init__(keys)
        self.uppers = [key_and_upper(bucket_value(k))[1] for k in keys]


_THRESHOLDS: dict[tuple[int, ...], BoundKeys] = {}
_THRESHOLDS_LOCK = threading.Lock()


def thresholds(bounds_ns: Sequence[int]) -> BoundKeys:
    """For each bound ``B`` (ns, positive), the last bucket key whose value is ``<= B``.

    A bucket is counted under the first bound at or above its representative
    value (its midpoint), so a bound that falls inside a bucket of the
    log-linear histogram is resolved to within half that bucket (0.39 %).
    A raw value is counted under a bound when its bucket is. Cached per set of
    bounds (a task's period makes a set of its own).
    """
    key = tuple(bounds_ns)
    found = _THRESHOLDS.get(key)
    if found is not None:
        return found
    keys = []
    for bound in key:
        k, _ = key_and_upper(bound)
        keys.append(k if bucket_value(k) <= bound else k - 1)
    out = BoundKeys(keys)
    with _THRESHOLDS_LOCK:
        if len(_THRESHOLDS) > 4096:  # many periods came and went: start again
            _THRESHOLDS.clear()
        _THRESHOLDS[key] = out
    return out


def cumulative_base(counts: dict[int, int], keys_at: Sequence[int]) -> tuple[list[int], int]:
    """Cumulative counts of sparse buckets at each threshold key, and their total.

    Every step is a C-level map (no Python loop per bucket or per bound).
    """
    if not counts:
        return [0] * len(keys_at), 0
    keys = sorted(counts)
    running = [0, *accumulate(map(counts.__getitem__, keys))]
    at = map(bisect_right, repeat(keys), keys_at)
    return list(map(running.__getitem__, at)), running[-1]


def cumulative_raw(values: Sequence[int], keys_at: BoundKeys) -> list[int]:
    """Cumulative counts of raw values (ns) at each threshold key: sorted once, C-level."""
    if not values:
        return [0] * len(keys_at)
    ordered = sorted(values)
    return list(map(bisect_left, repeat(ordered), keys_at.uppers))


def cumulative(hist: HistSnapshot, keys_at: Sequence[int]) -> tuple[list[int], int]:
    """Cumulative counts at each threshold key (see ``thresholds``), and the total count.

    The histogram's buckets and its pending raw values alike.
    """
    out, n = cumulative_base(hist.base, keys_at)
    if hist.pending:
        at = keys_at if isinstance(keys_at, BoundKeys) else BoundKeys(list(keys_at))
        out = list(map(operator.add, out, cumulative_raw(hist.pending, at)))
        n += len(hist.pending)
    return out, n
