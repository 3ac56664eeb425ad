"""Per-task telemetry: lateness anchoring, cycle records and running statistics.

The witness must not lie (SPEC §5). Lateness is measured on the telemetry
clock, never on the scheduling clock, and the task's own grid is anchored
once: on the first record ``grid_epoch := start - late_by`` (LEGACY has no
late_by, so its first start is the epoch); afterwards the slot advances by
``1 + skipped`` per record and is never rebuilt from the measured period. So a
dispatcher that drifts shows linear slip, a coalesced late/early pair shows one
spike that heals, and a skip re-anchors only through the skip count.

Nothing here reads a clock or logs: the scheduler passes instants in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from ._stats import Histogram, LinearFit, TaskStats

__all__ = ["Cycle", "CycleRecord", "TaskTelemetry"]


class Cycle(NamedTuple):
    """What a task function taking one argument receives at the start of each run.

    Instants are on the telemetry clock, in integer nanoseconds.
    """

    index: int  # type: ignore[assignment]  # the field name is fixed; shadows tuple.index
    """Run count of this task, from 0, gap-free (faulted runs included)."""
    slot: int
    """Grid slot being served, from 0 (the first run) on the task's anchored grid."""
    nominal_ns: int
    """Where the slot starts on the anchored grid."""
    start_ns: int
    """When this run started."""
    lateness_ns: int
    """``start_ns - nominal_ns``: signed, positive = late."""
    skipped: int
    """Whole slots abandoned before this run (skip-realign)."""
    period_ns: int
    """The task's declared period (0 for event tasks)."""


class CycleRecord(NamedTuple):
    """One finished run of a task (SPEC §4). Integer nanoseconds, telemetry clock."""

    task: str
    """Task name."""
    index: int  # type: ignore[assignment]  # the field name is fixed; shadows tuple.index
    """Run count, from 0, gap-free (faulted runs included)."""
    slot: int
    """Grid slot served (``index`` plus every skipped slot so far)."""
    nominal_ns: int
    """Start of the slot on the anchored grid (event tasks: when the trigger fired)."""
    start_ns: int
    """When the body started."""
    end_ns: int
    """When the body finished (or failed)."""
    lateness_ns: int
    """``start_ns - nominal_ns``, signed, positive = late."""
    actual_period_ns: int | None
    """``start_ns`` minus the previous run's ``start_ns``; ``None`` on the first record."""
    jitter_ns: int | None
    """``|actual_period_ns - (1 + skipped) * period|``; ``None`` on the first record."""
    exec_ns: int
    """``end_ns - start_ns``."""
    skipped: int
    """Whole slots abandoned just before this run."""
    faulted: bool
    """The body raised (or was cancelled)."""
    overrun: bool
    """``exec_ns > period`` (cyclic tasks only)."""


_BATCH = 256
"""Values buffered per task before a fold into the histograms is requested."""
_MAX_BUFFER = 16 * _BATCH
"""Buffered values at which a fold happens at once, requested or not."""

_new_record = tuple.__new__  # CycleRecord without NamedTuple's Python-level __new__


class TaskTelemetry:
    """Running telemetry of one task; ``record`` is on the hot path.

    ``record`` only computes the cycle's numbers and appends them to small
    buffers; ``fold`` moves a buffer into the histograms and the drift fit in
    one batch (sorted once, one bisect per bucket), off the hot path. Every
    query folds first, so what it returns is exact up to the last record.
    """

    __slots__ = (
        "_buf_exec",
        "_buf_index0",
        "_buf_jitter",
        "_buf_lateness",
        "_epoch",
        "_prev_start",
        "_slot",
        "anchored",
        "cycles",
        "exec_time",
        "faults",
        "fit",
        "jitter",
        "last_lateness",
        "lateness",
        "name",
        "on_anomaly",
        "on_full",
        "overruns",
        "period_ns",
        "skipped",
        "w_cycles",
        "w_faults",
        "w_first_index",
        "w_first_slot",
        "w_lateness",
        "w_overruns",
        "w_skipped",
    )

    def __init__(
        self,
        name: str,
        period_ns: int,
        on_full: Callable[[TaskTelemetry], object] | None = None,
        on_anomaly: Callable[[TaskTelemetry, int, int, int, int], object] | None = None,
    ) -> None:
        self.name = name
        self.period_ns = period_ns
        self.on_full = on_full or TaskTelemetry.fold
        """Called when the buffers are full (default: fold at once)."""
        self.on_anomaly = on_anomaly
        """Called as ``(telemetry, index, slot, skipped, overrun exec_ns or 0)``."""
        self._epoch: int | None = None
        self.anchored = False  # the grid epoch is set on the first record
        self._slot = -1
        self._prev_start: int | None = None
        self.cycles = self.skipped = self.overruns = self.faults = 0
        self.last_lateness: int | None = None
        self.lateness = Histogram()
        self.jitter = Histogram()
        self.exec_time = Histogram()
        self.fit = LinearFit()
        self.w_lateness = Histogram()
        self.w_cycles = self.w_skipped = self.w_overruns = self.w_faults = 0
        self.w_first_index = self.w_first_slot = 0
        self._buf_lateness: list[int] = []
        self._buf_exec: list[int] = []
        self._buf_jitter: list[int] = []
        self._buf_index0 = 0

    def peek(self, start_ns: int, skipped: int, late_by_ns: int | None, nominal_ns: int) -> Cycle:
        """The ``Cycle`` the next ``record`` with these arguments will describe."""
        period = self.period_ns
        if not period:  # event task: lateness is trigger-to-start latency
            return Cycle(
                self.cycles, self.cycles, nominal_ns, start_ns, start_ns - nominal_ns, 0, 0
            )
        if self._epoch is None:
            epoch, slot = start_ns - (late_by_ns or 0), 0
        else:
            epoch, slot = self._epoch, self._slot + 1 + skipped
        nominal = epoch + slot * period
        return Cycle(self.cycles, slot, nominal, start_ns, start_ns - nominal, skipped, period)

    def record(
        self,
        start_ns: int,
        end_ns: int,
        skipped: int,
        late_by_ns: int | None,
        nominal_ns: int,
        faulted: bool,
        want_record: bool,
    ) -> CycleRecord | None:
        """Account one finished run; its ``CycleRecord`` if ``want_record``.

        ``late_by_ns`` is the dispatcher's offset from the grid point (GRID) or
        ``None`` (LEGACY, events); it is used only on the first record.
        ``nominal_ns`` is only used by event tasks (the trigger instant).
        """
        period = self.period_ns
        index = self.cycles
        if period:
            epoch = self._epoch
            if epoch is None:
                epoch = self._epoch = start_ns - (late_by_ns or 0)
                self.anchored = True
                slot = skipped = 0  # slots before the first dispatch never count
            else:
                slot = self._slot + 1 + skipped
            self._slot = slot
            nominal = epoch + slot * period
        else:
            slot, nominal, skipped = index, nominal_ns, 0
        lateness = start_ns - nominal
        exec_ns = end_ns - start_ns
        prev = self._prev_start
        self._prev_start = start_ns
        jitter = None
        if prev is not None and period:
            jitter = start_ns - prev - (1 + skipped) * period
            if jitter < 0:
                jitter = -jitter
            self._buf_jitter.append(jitter)
        self.cycles = index + 1
        self.last_lateness = lateness
        buf = self._buf_lateness
        buf.append(lateness)
        self._buf_exec.append(exec_ns)
        if not self.w_cycles:
            self.w_first_index, self.w_first_slot = index, slot
        self.w_cycles += 1
        overrun = 0 < period < exec_ns
        if skipped or overrun or faulted:
            self._count_anomalies(index, slot, skipped, exec_ns if overrun else 0, faulted)
        if len(buf) >= _BATCH:
            if len(buf) == _BATCH:
                self.on_full(self)  # usually folds soon, off the hot path
            elif len(buf) >= _MAX_BUFFER:
                self.fold()  # the loop never idled: keep memory bounded
        if not want_record:
            return None
        return _new_record(
            CycleRecord,
            (
                self.name,
                index,
                slot,
                nominal,
                start_ns,
                end_ns,
                lateness,
                None if prev is None else start_ns - prev,
                jitter,
                exec_ns,
                skipped,
                faulted,
                overrun,
            ),
        )

    def _count_anomalies(
        self, index: int, slot: int, skipped: int, overrun_ns: int, faulted: bool
    ) -> None:
        if skipped:
            self.skipped += skipped
            self.w_skipped += skipped
        if overrun_ns:
            self.overruns += 1
            self.w_overruns += 1
        if faulted:
            self.faults += 1
            self.w_faults += 1
        if (skipped or overrun_ns) and self.on_anomaly is not None:
            self.on_anomaly(self, index, slot, skipped, overrun_ns)

    def add_skipped(self, skipped: int) -> None:
        """Account slots abandoned after the last record (the final account at stop)."""
        self.skipped += skipped
        self.w_skipped += skipped

    @property
    def pending(self) -> int:
        """Records not yet folded into the histograms."""
        return len(self._buf_lateness)

    def fold(self) -> None:
        """Move the buffered values into the histograms and the drift fit."""
        lateness = self._buf_lateness
        if lateness:
            self.lateness.record_many(lateness)
            self.w_lateness.record_many(lateness)
            self.fit.add_run(self._buf_index0, lateness)
            self._buf_index0 += len(lateness)
            self._buf_lateness = []
        if self._buf_exec:
            self.exec_time.record_many(self._buf_exec)
            self._buf_exec = []
        if self._buf_jitter:
            self.jitter.record_many(self._buf_jitter)
            self._buf_jitter = []

    @property
    def slot(self) -> int:
        """The last slot recorded (-1 before the first record)."""
        return self._slot if self.period_ns else self.cycles - 1

    def take_window(self, start_ns: int, end_ns: int) -> dict[str, int | float] | None:
        """The ``cycle_window`` fields since the last call, and reset; ``None`` if empty."""
        if not self.w_cycles:
            return None
        self.fold()
        w = self.w_lateness
        window: dict[str, int | float] = {
            "period_ns": self.period_ns,
            "cycles": self.w_cycles,
            "first_index": self.w_first_index,
            "last_index": self.cycles - 1,
            "first_slot": self.w_first_slot,
            "last_slot": self.slot,
            "skipped": self.w_skipped,
            "overruns": self.w_overruns,
            "faults": self.w_faults,
            "lateness_min_ns": w.min,
            "lateness_mean_ns": w.total // self.w_cycles,
            "lateness_max_ns": w.max,
            "lateness_p99_ns": w.percentile(99),
            "drift_ns_per_cycle": self.fit.slope(),
            "window_start_ns": start_ns,
            "window_end_ns": end_ns,
        }
        w.reset()
        self.w_cycles = self.w_skipped = self.w_overruns = self.w_faults = 0
        return window

    def stats(self) -> TaskStats:
        """A frozen snapshot of everything recorded so far."""
        self.fold()
        return TaskStats(
            name=self.name,
            period_ns=self.period_ns,
            cycles=self.cycles,
            skipped_slots=self.skipped,
            overruns=self.overruns,
            faults=self.faults,
            lateness=self.lateness.summary(),
            jitter=self.jitter.summary(),
            exec_time=self.exec_time.summary(),
            drift_ns_per_cycle=self.fit.slope(),
            last_lateness_ns=self.last_lateness,
        )
