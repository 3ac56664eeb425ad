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

A snapshot is cheaper than ``sched.stats()``: per histogram it copies the
sparse bucket counts and the exact sum (no percentiles, no summaries, no
drift interval); turning the buckets into an exporter's bounds happens later,
off the loop, in the exporter's thread (``cumulative``).

When the scheduler's loop is not running (not started, stopped) or the caller
is on the loop thread, the snapshot is taken at once in the caller's thread.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import threading
import time
from bisect import bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import accumulate, repeat
from typing import TYPE_CHECKING, Any

from .._live import in_loop_thread
from .._stats import _bucket_value, _key_and_upper

if TYPE_CHECKING:
    from .._scheduler import Scheduler
    from .._stats import Histogram
    from .._task import Task
    from .._telemetry import TaskTelemetry

__all__ = [
    "SLICE_BUDGET_NS",
    "HistSnapshot",
    "Snapshot",
    "TaskSnapshot",
    "cumulative",
    "take_snapshot",
    "thresholds",
]

SLICE_BUDGET_NS = 200_000
"""Work one slice of a snapshot may do on the loop before the next is queued (ns)."""

DEFAULT_TIMEOUT_S = 5.0
"""How long an exporter waits for the loop to take its snapshot (a blocked loop)."""


@dataclass(frozen=True, slots=True)
class HistSnapshot:
    """One histogram: its sparse bucket counts (bucket key -> count) and exact sum (ns)."""

    counts: dict[int, int]
    total_ns: int
    min_ns: int = 0
    max_ns: int = 0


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
    drift_ns_per_cycle: float
    lateness: HistSnapshot
    jitter: HistSnapshot
    exec_time: HistSnapshot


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
    """What ``then`` made of each task, in the same order (empty without ``then``)."""


def _hist(h: Histogram) -> HistSnapshot:
    return HistSnapshot(dict(h._counts), h._total, h._min, h._max)


def _task_snapshot(sched: Scheduler, task: Task) -> TaskSnapshot:
    # The counts of ``Scheduler._task_stats``, without its summaries.
    tel = task.telemetry
    tel.fold()
    paused = task.pending_paused if tel.anchored else 0
    grid = task.group.grid
    if task.paused and tel.anchored and grid is not None and task.grid_index in grid:
        paused += grid.paused_slots(task.grid_index, sched._now())
    return TaskSnapshot(
        task=task,
        name=task.name,
        group=task.group.name,
        period_ns=tel.period_ns,
        segment=tel.segment,
        cycles=tel.cycles,
        skipped_slots=tel.skipped + task.pending_skips,
        paused_slots=tel.paused + paused,
        overruns=tel.overruns,
        faults=tel.faults,
        drift_ns_per_cycle=tel.fit.slope(),
        lateness=_hist(tel.lateness),
        jitter=_hist(tel.jitter),
        exec_time=_hist(tel.exec_time),
    )


def _fold_step(tel: TaskTelemetry) -> bool:
    """Fold one series of ``tel`` (its buffered runs first); False when nothing is left."""
    if tel._starts:
        tel._replay()
    elif tel._lat:
        tel._fill_lateness()
    elif tel._exe:
        tel._fill_exec()
    elif tel._jit:
        tel._fill_jitter()
    else:
        return False
    return True


def _at_once(sched: Scheduler, then: Callable[[TaskSnapshot], Any] | None) -> Snapshot:
    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    tasks = [_task_snapshot(sched, t) for t in list(sched._by_name.values())]
    extra = [] if then is None else [then(t) for t in tasks]
    took, cpu = time.perf_counter_ns() - t0, time.thread_time_ns() - c0
    return Snapshot(sched.name, tasks, sched._stalls, 0, took, cpu, took, extra)


def take_snapshot(
    sched: Scheduler,
    *,
    budget_ns: int | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    then: Callable[[TaskSnapshot], Any] | None = None,
) -> Snapshot:
    """A snapshot of ``sched``: on its loop in slices if it runs in another thread.

    ``budget_ns``: the work per slice (default ``SLICE_BUDGET_NS``). ``then``: more
    work per task, done in the same slices (an exporter renders its text there, so
    no other thread runs Python meanwhile); its results are ``Snapshot.extra``.
    """
    budget = SLICE_BUDGET_NS if budget_ns is None else budget_ns
    loop: asyncio.AbstractEventLoop | None = sched._loop
    if loop is None or loop.is_closed() or not loop.is_running() or in_loop_thread(loop):
        return _at_once(sched, then)
    started = time.perf_counter_ns()
    answer: concurrent.futures.Future[Snapshot] = concurrent.futures.Future()
    pending: list[Task] | None = None
    done: list[TaskSnapshot] = []
    extra: list[Any] = []
    longest = longest_cpu = slices = 0

    def step() -> None:
        nonlocal pending, longest, longest_cpu, slices
        if answer.done():
            return  # the caller gave up
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        try:
            if pending is None:
                pending = list(sched._by_name.values())
                pending.reverse()  # popped from the end: registration order
            deadline = t0 + budget
            while pending:
                # Values waiting for a task's histograms (up to 1 023 per series, more
                # if the loop was busy) go in one series per step, so a slice holds the
                # loop for one series' batch at most, not for a whole task's.
                if _fold_step(pending[-1].telemetry):
                    if time.perf_counter_ns() >= deadline:
                        break
                    continue
                snap = _task_snapshot(sched, pending.pop())
                done.append(snap)
                if then is not None:
                    extra.append(then(snap))
                if time.perf_counter_ns() >= deadline:
                    break
        except BaseException as exc:
            _settle(answer.set_exception, exc)
            return
        slices += 1
        longest = max(longest, time.perf_counter_ns() - t0)
        longest_cpu = max(longest_cpu, time.thread_time_ns() - c0)
        if pending:
            loop.call_soon(step)  # behind what is ready now: a tick is served first
        else:
            took = time.perf_counter_ns() - started
            result = Snapshot(
                sched.name, done, sched._stalls, slices, longest, longest_cpu, took, extra
            )
            _settle(answer.set_result, result)

    try:
        loop.call_soon_threadsafe(step)
    except RuntimeError:  # closed meanwhile: nothing changes any more
        return _at_once(sched, then)
    deadline = time.monotonic() + timeout
    while True:
        try:
            return answer.result(0.05)
        except concurrent.futures.TimeoutError:
            if loop.is_closed() or not loop.is_running():
                if answer.cancel():
                    return _at_once(sched, then)  # the loop ended before it got to it
                continue
            if time.monotonic() >= deadline:
                answer.cancel()
                raise TimeoutError(
                    f"scheduler {sched.name!r}'s loop did not take a metrics snapshot "
                    f"within {timeout:g} s (is it blocked?)"
                ) from None


def _settle(setter: Callable[[Any], None], value: Any) -> None:
    with contextlib.suppress(concurrent.futures.InvalidStateError):  # the caller gave up
        setter(value)


_THRESHOLDS: dict[tuple[int, ...], list[int]] = {}
_THRESHOLDS_LOCK = threading.Lock()


def thresholds(bounds_ns: Sequence[int]) -> list[int]:
    """For each bound ``B`` (ns, positive), the last bucket key whose value is ``<= B``.

    A bucket is counted under the first bound at or above its representative
    value (its midpoint), so a bound that falls inside a bucket of the
    log-linear histogram is resolved to within half that bucket (0.39 %).
    Cached per set of bounds (a task's period makes a set of its own).
    """
    key = tuple(bounds_ns)
    found = _THRESHOLDS.get(key)
    if found is not None:
        return found
    out = []
    for bound in key:
        k, _ = _key_and_upper(bound)
        out.append(k if _bucket_value(k) <= bound else k - 1)
    with _THRESHOLDS_LOCK:
        if len(_THRESHOLDS) > 4096:  # many periods came and went: start again
            _THRESHOLDS.clear()
        _THRESHOLDS[key] = out
    return out


def cumulative(hist: HistSnapshot, keys_at: Sequence[int]) -> tuple[list[int], int]:
    """Cumulative counts at each threshold key (see ``thresholds``), and the total count.

    Every step is a C-level map (no Python loop per bucket or per bound): a
    scrape of 100 tasks does this 300 times.
    """
    counts = hist.counts
    if not counts:
        return [0] * len(keys_at), 0
    keys = sorted(counts)
    running = [0, *accumulate(map(counts.__getitem__, keys))]
    at = map(bisect_right, repeat(keys), keys_at)
    return list(map(running.__getitem__, at)), running[-1]
