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

import itertools
import operator
from bisect import bisect_right
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .._records import Cycle, CycleRecord
from ._drift import MedianBlocks
from ._histogram import Histogram
from ._reports import TelemetryReports
from ._stats import LinearFit

if TYPE_CHECKING:
    from .._wake._congestion import WakeJournal

__all__ = ["TAP_EXEC", "TAP_JITTER", "TAP_LATENESS", "TAP_SEGMENT", "TaskTelemetry"]


_BATCH = 256
"""Runs buffered per task before a fold is requested (done after a later phase).

A fold has a fixed cost per call (a few µs: the replay, the split's journal lookup, the
drift blocks), so larger batches are cheaper per run: 256 against 64 took 9 % off the
in-process tick of 100 tasks (``benchmarks/dispatch_ir.py fanout``). A 1 ms task's runs
then wait at most 256 ticks, well inside the wake journal's 1 024."""
_PIECE = 256
"""Values one background piece (``fold_piece``) handles at most: runs replayed or split,
or values put into one series (a piece of 1 024 took 0.4-1.3 ms under load here)."""
_MAX_BUFFER = 8 * _BATCH
"""Buffered runs at which a fold happens at once, requested or not (memory bound)."""

_TAP_MAX = 64
"""Changes a ``tap`` holds at most (a fill is at most a piece of values, or a whole
series' pending values): past that it is dropped, and its reader takes a full copy."""
TAP_LATENESS, TAP_EXEC, TAP_JITTER, TAP_SEGMENT = range(4)
"""What a ``tap`` entry is: ``(TAP_LATENESS, fit x0, drift-blocks x0, values)``,
``(TAP_EXEC, values)``, ``(TAP_JITTER, values)``, ``(TAP_SEGMENT,)`` (``new_segment``:
lateness, jitter, the fit and the blocks start afresh)."""

_new_record = tuple.__new__  # CycleRecord without NamedTuple's Python-level __new__


class TaskTelemetry(TelemetryReports):
    """Running telemetry of one task.

    Two ways in, one account. ``push`` is the hot path for an ordinary run (no
    skip, no fault, no overrun, no record wanted): it only appends the run's raw
    instants to a buffer. ``record`` accounts a run at once and returns its
    ``CycleRecord``. ``fold`` replays the buffer through the same accounting in
    one tight loop, off the hot path, and moves the values into the histograms
    and the drift fit in batches (sorted once, one bisect per bucket). Code
    that runs once per millisecond runs cold; the same code in a batch runs
    warm, at a fraction of the cost. Every query folds first, so what it returns
    is exact up to the last run.

    The lateness split (``journal`` set: the scheduler measures its wakes, see
    ``_congestion``): an accounted run's slot instant on the scheduling clock
    (the grid's own, kept from the anchor run) and its lateness wait in
    ``_sp_nom``/``_sp_lat`` until the journal holds that tick (the tick of the
    phase in progress is journaled after its runs); folding then looks the
    tick's host and loop parts up for the whole batch, and the rest of the
    run's lateness is its dispatch part. Only sums and maxima are kept.
    """

    __slots__ = (
        "_ends",
        "_epoch",
        "_exe",
        "_fit_index0",
        "_grid_ns",
        "_jit",
        "_lat",
        "_prev_start",
        "_slot",
        "_sp_lat",
        "_sp_nom",
        "_starts",
        "anchored",
        "blocks",
        "cycles",
        "exec_time",
        "faults",
        "fence",
        "fit",
        "jitter",
        "journal",
        "last_lateness",
        "lateness",
        "name",
        "on_anomaly",
        "on_full",
        "overrun_ns",
        "overruns",
        "paused",
        "period_ns",
        "segment",
        "skipped",
        "split",
        "tap",
        "window_hook",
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
        """Called when the buffer is full (default: fold at once)."""
        self.on_anomaly = on_anomaly
        self.overrun_ns = period_ns
        """A run longer than this is an overrun: the period, or the task's budget."""
        """Called as ``(telemetry, index, slot, skipped, overrun exec_ns or 0)``."""
        self._epoch: int | None = None
        self.anchored = False  # the grid epoch is set by the first run
        self._slot = -1
        self._prev_start: int | None = None
        self.cycles = self.skipped = self.overruns = self.faults = 0
        self.paused = 0  # slots missed while paused (never in skipped)
        self.segment = 0  # +1 per re-timing: the grid is anchored afresh
        self.last_lateness: int | None = None
        self.lateness = Histogram()
        self.jitter = Histogram()
        self.exec_time = Histogram()
        self.fit = LinearFit()
        self.blocks = MedianBlocks()  # the drift's interval (x: the run index)
        # the window: exact min/max/sum here, kept as its values go into the lateness
        # histogram; its p99 from that histogram's counts minus their copy at the
        # window's start
        self.w_base: dict[int, int] = {}
        self.w_min: int | None = None  # None: no value folded in this window yet
        self.w_max = self.w_sum = 0
        self.w_cycles = self.w_skipped = self.w_overruns = self.w_faults = self.w_paused = 0
        self.w_first_index = self.w_first_slot = 0
        self._starts: list[int] = []  # ordinary runs, not yet accounted
        self._ends: list[int] = []
        # accounted values not yet in the histograms / the fit
        self._lat: list[int] = []
        self._exe: list[int] = []
        self._jit: list[int] = []
        self._fit_index0 = 0
        # the lateness split (see the class docstring); None: not measured
        self.journal: WakeJournal | None = None
        self._grid_ns: int | None = None  # slot 0 of the segment, scheduling clock
        self._sp_nom: list[int] = []
        self._sp_lat: list[int] = []
        self.split = [0, 0, 0, 0, 0, 0]  # runs, lateness, host, loop (sums), host, loop max
        self.w_split = [0, 0, 0, 0]  # the window's runs and sums
        self.fence: int | None = None
        """A "one" task's fence while this replica holds it (``Cycle.fence``)."""
        self.window_hook: Callable[..., dict[str, Any] | None] | None = None
        """A "one" task's: adds its replica fields to each ``cycle_window``."""
        self.tap: list[tuple[Any, ...]] | None = None
        """Every change to the histograms, the fit and the drift blocks since it was set,
        in order (a Worker's statistics stream, ``_worker._stream``); ``None``: not kept."""

    def push(self, start_ns: int, end_ns: int) -> None:
        """Buffer an ordinary run of an anchored cyclic task.

        Ordinary: no skip, no fault, ``exec <= period``, no record wanted.
        """
        starts = self._starts
        starts.append(start_ns)
        self._ends.append(end_ns)
        if len(starts) >= _BATCH:
            if len(starts) == _BATCH:
                self.on_full(self)  # usually folds after a later phase
            elif len(starts) >= _MAX_BUFFER:
                self.fold()  # the loop never came back: keep memory bounded

    def record(
        self,
        start_ns: int,
        end_ns: int,
        skipped: int,
        late_by_ns: int | None,
        nominal_ns: int,
        faulted: bool,
        want_record: bool,
        *,
        overran: bool = False,
    ) -> CycleRecord | None:
        """Account one finished run now; its ``CycleRecord`` if ``want_record``.

        ``overran``: the run was cancelled for outliving its limit (an overrun even
        if it was cancelled at exactly the limit).

        ``late_by_ns`` is the dispatcher's offset from the grid point (GRID) or
        ``None`` (LEGACY, events); it is used only by the first run.
        ``nominal_ns`` is only used by event tasks (the trigger instant).
        """
        if self._starts:
            self._replay()  # the buffered runs come first: order matters to the account
        period = self.period_ns
        index = self.cycles
        if period:
            epoch = self._epoch
            if epoch is None:
                epoch = self._epoch = start_ns - (late_by_ns or 0)
                self.anchored = True
                slot = skipped = 0  # slots before the first dispatch never count
                self._grid_ns = None if late_by_ns is None else nominal_ns
            else:
                slot = self._slot + 1 + skipped
            self._slot = slot
            nominal = epoch + slot * period
        else:
            slot, nominal, skipped = index, nominal_ns, 0
        lateness = start_ns - nominal
        if self.journal is not None and self._grid_ns is not None:
            self._sp_nom.append(self._grid_ns + slot * period)
            self._sp_lat.append(lateness)
        exec_ns = end_ns - start_ns
        prev = self._prev_start
        self._prev_start = start_ns
        jitter = None
        if prev is not None and period:
            jitter = abs(start_ns - prev - (1 + skipped) * period)
            self._jit.append(jitter)
        self.cycles = index + 1
        self.last_lateness = lateness
        self._lat.append(lateness)
        self._exe.append(exec_ns)
        if not self.w_cycles:
            self.w_first_index, self.w_first_slot = index, slot
        self.w_cycles += 1
        overrun = overran or 0 < self.overrun_ns < exec_ns
        if skipped or overrun or faulted:
            self._count_anomalies(index, slot, skipped, exec_ns if overrun else 0, faulted)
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

    def replay_buffered(self) -> None:
        """Account the buffered runs, without folding them (a reader that copies the
        pending values); the background fold their buffer would have asked for once
        full is asked for once a batch of values waits (else a reader that comes more
        often than a batch fills would keep it from ever being asked for)."""
        if self._starts:
            self._replay()
            if len(self._lat) >= _BATCH:
                self.on_full(self)

    def _replay(self, limit: int | None = None) -> None:
        # The accounting of record() for a run of ordinary runs, in C-level maps: slots
        # are consecutive, so nominal, lateness, exec and jitter are elementwise. With
        # `limit`, of the oldest `limit` runs (the rest stay buffered, in order).
        starts, ends = self._starts, self._ends
        if limit is None or len(starts) <= limit:
            self._starts, self._ends = [], []
        else:
            starts, self._starts = starts[:limit], starts[limit:]
            ends, self._ends = ends[:limit], ends[limit:]
        n = len(starts)
        period = self.period_ns
        assert self._epoch is not None and self._prev_start is not None  # anchored
        slot0 = self._slot + 1
        nominal0 = self._epoch + slot0 * period
        lateness = list(map(operator.sub, starts, range(nominal0, nominal0 + n * period, period)))
        self._lat += lateness
        self._exe += map(operator.sub, ends, starts)
        # jitter |start - prev_start - period| is the change in lateness (slots are
        # consecutive); the previous run's lateness is taken against this grid too
        previous = self._prev_start - (nominal0 - period)
        self._jit += map(abs, map(operator.sub, lateness, itertools.chain((previous,), lateness)))
        if self.journal is not None and self._grid_ns is not None:
            grid0 = self._grid_ns + slot0 * period
            self._sp_nom += range(grid0, grid0 + n * period, period)
            self._sp_lat += lateness
        if not self.w_cycles:
            self.w_first_index, self.w_first_slot = self.cycles, slot0
        self.w_cycles += n
        self.cycles += n
        self._slot = slot0 + n - 1
        self._prev_start = starts[-1]
        self.last_lateness = lateness[-1]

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
        """Account slots abandoned before the last run but not reported by a later one.

        The final account at stop: the slot count moves with them, so served +
        skipped still equals the slots elapsed, in ``stats()`` and in the last
        ``cycle_window`` alike.
        """
        self.fold()
        self.skipped += skipped
        self.w_skipped += skipped
        self._slot += skipped

    def add_paused(self, paused: int) -> None:
        """Account slots missed while paused; the task's grid moves on by as many slots.

        Given before the first run after a resume (or as a final account), so the
        slot index, lateness and jitter of later runs stay on the task's own grid.
        Slots paused before the segment's first run do not count, as skips do not.
        """
        if not paused or not self.anchored:
            return
        self.fold()
        self.paused += paused
        self.w_paused += paused
        self._slot += paused
        assert self._prev_start is not None
        # jitter is the change in lateness: the previous run, moved to this grid slot
        self._prev_start += paused * self.period_ns

    def skip_over(self, slots: int) -> None:
        """The task's grid moves on by ``slots`` it did not run and that are not its own
        skips (owned by another replica): nothing is counted here, so the slot index,
        lateness and jitter of its next run stay on its own grid."""
        if not slots or not self.anchored:
            return
        self.fold()
        self._slot += slots
        assert self._prev_start is not None
        self._prev_start += slots * self.period_ns

    def new_segment(self, period_ns: int, overrun_ns: int) -> None:
        """A new lattice (re-timing): lateness, jitter and drift start afresh; counts go on.

        Take the old segment's window first: the next one starts at the new anchor.
        """
        self.fold()
        self.period_ns, self.overrun_ns = period_ns, overrun_ns
        self.segment += 1
        self._epoch = self._prev_start = self._grid_ns = None
        self.anchored = False
        self._slot = -1
        self.last_lateness = None
        self.lateness, self.jitter = Histogram(), Histogram()
        self.fit.reset()
        self.blocks = MedianBlocks()
        self._fit_index0 = 0
        if self.tap is not None:
            self._tapped((TAP_SEGMENT,))
        self.w_base = {}
        # a window never spans two segments (the old one's was taken before this)
        self.w_min, self.w_sum = None, 0
        self.w_cycles = self.w_skipped = self.w_overruns = self.w_faults = self.w_paused = 0

    def early_starts(self) -> int:
        """Runs of this segment that started before their nominal time (all folded first)."""
        self.fold()
        return sum(n for key, n in self.lateness.counts().items() if key < 0)

    @property
    def runs(self) -> int:
        """Runs so far, the buffered ones included (``cycles`` counts accounted runs)."""
        return self.cycles + len(self._starts)

    @property
    def pending(self) -> int:
        """Runs not yet folded into the histograms."""
        return len(self._starts) + len(self._lat)

    def fold(self) -> None:
        """Account the buffered runs and move every value into the histograms and the fit
        (every query does; the scheduler's background fold goes by ``fold_piece``)."""
        if self._starts:
            self._replay()
        if self._sp_nom:
            self._split()
        self._fill_lateness()
        self._fill_exec()
        self._fill_jitter()

    def fold_piece(self) -> bool:
        """One bounded piece of the background fold; True while a piece's worth is left.

        A piece is due where ``_PIECE`` values wait, and handles that many: the oldest
        buffered runs replayed, else the oldest journaled runs split, else the oldest
        values of a series put into its histogram. When none is due, the last piece
        replays and splits what is left (fewer than a piece of each) and returns False;
        series below a piece wait for more (every query folds them all). Pieces give
        the account of one ``fold`` (the histograms, the fit and the drift blocks, the
        sums and maxima do not depend on how the values are batched), and a run that
        comes in every tick cannot keep a piece's worth from its turn.
        """
        if len(self._starts) >= _PIECE:
            self._replay(_PIECE)
        elif self._journaled() >= _PIECE:
            self._split(_PIECE)
        elif len(self._lat) >= _PIECE:
            self._fill_lateness(_PIECE)
        elif len(self._exe) >= _PIECE:
            self._fill_exec(_PIECE)
        elif len(self._jit) >= _PIECE:
            self._fill_jitter(_PIECE)
        else:
            if self._starts:
                self._replay()
            if self._journaled():
                self._split()
            return False
        return True

    def window_piece(self) -> bool:
        """One bounded piece of what a window summary would fold itself (the buffered runs
        replayed and split, their lateness into its histogram), done now; False when none
        is left, so that the summary is only its figures (``Background.flush_windows_soon``)."""
        if self.fold_piece():
            return True
        if self._lat:  # less than a piece, after the rest was replayed and split
            self._fill_lateness()
            return True
        return False

    def _journaled(self) -> int:
        """Runs waiting for the split whose ticks are journaled (the oldest ones)."""
        noms, journal = self._sp_nom, self.journal
        if not noms or journal is None:
            return 0
        last = journal.last_ns
        return len(noms) if noms[-1] <= last else bisect_right(noms, last)

    def _fill_lateness(self, limit: int | None = None) -> None:
        lateness = self._lat
        if not lateness:
            return
        if limit is None or len(lateness) <= limit:
            self._lat = []
        else:  # a new list for the rest (what the exporter's deltas look for)
            lateness, self._lat = lateness[:limit], lateness[limit:]
        low, high, total = self.lateness.record_many(lateness) or (0, 0, 0)
        if self.w_min is None:
            self.w_min, self.w_max = low, high
        else:
            self.w_min, self.w_max = min(self.w_min, low), max(self.w_max, high)
        self.w_sum += total
        x0 = self.cycles - len(self._lat) - len(lateness)
        self.fit.add_run(self._fit_index0, lateness, total)
        self.blocks.add_run(x0, lateness)
        if self.tap is not None:
            self._tapped((TAP_LATENESS, self._fit_index0, x0, lateness))
        self._fit_index0 += len(lateness)

    def _split(self, limit: int | None = None) -> None:
        """Split the lateness of the runs whose ticks are journaled (see the class docstring);
        of the oldest ``limit`` of them at most."""
        journal = self.journal
        assert journal is not None
        noms, lats = self._sp_nom, self._sp_lat
        last = journal.last_ns
        k = len(noms) if noms[-1] <= last else bisect_right(noms, last)
        if limit is not None and k > limit:
            k = limit
        if not k:
            return  # the phase in progress: its tick is journaled after its runs
        if k == len(noms):
            self._sp_nom, self._sp_lat = [], []
        else:
            self._sp_nom, self._sp_lat = noms[k:], lats[k:]
            noms, lats = noms[:k], lats[:k]
        kept, host, loop, late = journal.parts(noms)  # new lists: changed in place below
        if len(kept) < len(noms):  # ticks not journaled (before the measurement began): left out
            if not kept:
                return
            journaled = set(kept)
            lats = [lat for nom, lat in zip(noms, lats, strict=True) if nom in journaled]
        if any(map(operator.lt, lats, late)):
            # A run that started before its tick's wake was served (from a barrier that
            # closed in between, or a wake merged past its slot): its lateness is shorter
            # than the tick's, so it takes the host's part first, then the loop's, never
            # more than its own lateness.
            _clamped(host, loop, lats, late)
        n, total, host_sum, loop_sum = len(host), sum(lats), sum(host), sum(loop)
        split = self.split
        split[0] += n
        split[1] += total
        split[2] += host_sum
        split[3] += loop_sum
        split[4] = max(split[4], max(host))
        split[5] = max(split[5], max(loop))
        w = self.w_split
        w[0] += n
        w[1] += total
        w[2] += host_sum
        w[3] += loop_sum

    def split_oldest(self) -> int | None:
        """The earliest tick instant a run of this task still waits for (``None``: none)."""
        if self._sp_nom:
            return self._sp_nom[0]
        if self._starts and self._grid_ns is not None and self.journal is not None:
            return self._grid_ns + (self._slot + 1) * self.period_ns
        return None

    def _fill_exec(self, limit: int | None = None) -> None:
        taken, self._exe = _fill(self.exec_time, self._exe, limit)
        if self.tap is not None and taken:
            self._tapped((TAP_EXEC, taken))

    def _fill_jitter(self, limit: int | None = None) -> None:
        taken, self._jit = _fill(self.jitter, self._jit, limit)
        if self.tap is not None and taken:
            self._tapped((TAP_JITTER, taken))

    def _tapped(self, change: tuple[Any, ...]) -> None:
        tap = self.tap
        assert tap is not None
        tap.append(change)
        if len(tap) > _TAP_MAX:  # nobody took them for long: given up (the reader starts afresh)
            self.tap = None

    @property
    def slot(self) -> int:
        """The last slot accounted (-1 before the first run)."""
        return self._slot if self.period_ns else self.cycles - 1

    def peek(self, start_ns: int, skipped: int, late_by_ns: int | None, nominal_ns: int) -> Cycle:
        """The ``Cycle`` of a run starting now with these arguments."""
        period = self.period_ns
        if not period:  # event task: lateness is trigger-to-start latency
            return Cycle(
                self.cycles, self.cycles, nominal_ns, start_ns, start_ns - nominal_ns, 0, 0, None
            )
        buffered = len(self._starts)  # ordinary runs, one slot each, not yet accounted
        if self._epoch is None:
            epoch, slot = start_ns - (late_by_ns or 0), 0
        else:
            epoch, slot = self._epoch, self._slot + buffered + 1 + skipped
        nominal = epoch + slot * period
        index = self.cycles + buffered
        return Cycle(
            index, slot, nominal, start_ns, start_ns - nominal, skipped, period, self.fence
        )


def _fill(
    histogram: Histogram, values: list[int], limit: int | None = None
) -> tuple[list[int], list[int]]:
    """Put ``values`` (the oldest ``limit`` of them) into ``histogram``: those put, and a new
    list of the rest (a series' pending list only grows until a fill replaces it: the
    exporter relies on it; and the list put in is never changed after: a ``tap`` keeps it)."""
    if not values:
        return values, values
    if limit is None or len(values) <= limit:
        histogram.record_many(values)
        return values, []
    taken = values[:limit]
    histogram.record_many(taken)
    return taken, values[limit:]


def _clamped(host: list[int], loop: list[int], lats: list[int], late: list[int]) -> None:
    """Each run's host and loop parts within its own lateness (>= 0), host first, in place.

    Only the runs that started earlier than their tick's lateness change (usually few).
    """
    for i in itertools.compress(range(len(lats)), map(operator.lt, lats, late)):
        lat = lats[i]
        if lat <= 0:
            host[i] = loop[i] = 0
        elif host[i] >= lat:
            host[i], loop[i] = lat, 0
        else:
            loop[i] = lat - host[i]
