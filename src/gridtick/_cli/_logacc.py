"""What one task instance's events add up to, in bounded state, mergeable chunk by chunk.

A task instance runs on one lattice per *segment*: segment 0 from its first run,
one more per ``task_rescheduled``. The run index goes on across segments (gap-free
for the whole instance); the slot number restarts with each segment, like at the
first run, and inside a segment every slot is run, skipped or paused:

- ``cycle`` events: ``index == prev.index + 1`` and ``slot == prev.slot + 1 +
  skipped``, plus the ``paused_slots`` of a ``task_resumed`` logged in between.
  They carry no segment: a ``task_rescheduled`` in the stream says that the next
  record which does not continue the old lattice opens the new segment (a run in
  flight when it was logged still finishes on the old one).
- ``cycle_window`` summaries carry ``segment``: inside a segment each window
  starts at the index after the previous one and ``last_slot - prev.last_slot ==
  cycles + skipped + paused``; at a new segment only the index must follow on.

The first record of an instance (index 0) or of a segment never skips; slots
paused before it lie outside the span audited. Breaks are recorded with where
they were seen; the report decides the verdict.

Nothing grows with the number of cycles: per segment a few integers and the block
medians of its drift interval (``_drift.MedianBlocks``, bounded; a list of segments
grows with reschedules, each of them a log line), per instance a ``Histogram`` and
(for ``--plot``) a decimated series. The block medians are those the scheduler
keeps (same run index, same lateness), so the interval is the one its own
``cycle_window`` reports; a break in the run index inside a segment leaves that
segment without one.
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import mul
from typing import Any, Final

from .._record._drift import MedianBlocks, drift_ci
from .._record._histogram import Histogram
from ._logphase import PhaseAcc
from ._logreplicas import Starts
from ._logschema import COUNT, INT, LogInputError, Where, _bad, _fits

__all__ = [
    "PAUSED",
    "SEGMENT",
    "AnomalyAcc",
    "CycleAcc",
    "CycleSeg",
    "Decimator",
    "LiveAcc",
    "NeedSequential",
    "window_split",
]

_PLOT_POINTS: Final = 2000
"""Buckets kept per plotted series (each bucket: min and max of its points)."""

PAUSED, SEGMENT = range(2)
"""Kinds of a ``LiveAcc.lead`` entry: ``(PAUSED, slots)``, ``(SEGMENT, number)``."""

_SPLIT_FIELDS: Final = (
    ("split_cycles", COUNT),
    ("lateness_host_mean_ns", INT),
    ("lateness_loop_mean_ns", INT),
    ("lateness_dispatch_mean_ns", INT),
)


def window_split(obj: dict[str, Any], at: Where) -> list[int] | None:
    """A ``cycle_window``'s lateness split (0.2, where measured) as ``[runs, host, loop,
    dispatch]`` sums (ns); ``None`` if the window has none. All four fields or none."""
    if "split_cycles" not in obj:
        return None
    values = []
    for name, kind in _SPLIT_FIELDS:
        if name not in obj:
            raise LogInputError(*at, f'cycle_window event has "split_cycles" but no "{name}"')
        value = obj[name]
        if not _fits(value, kind):
            raise _bad("cycle_window", name, kind, value, *at)
        values.append(value)
    runs = values[0]
    return [runs, values[1] * runs, values[2] * runs, values[3] * runs]


class NeedSequential(Exception):
    """Two chunks cannot be merged exactly (a change pending across their seam while
    a straggling run continued the old lattice): scan in one pass instead."""


class Decimator:
    """A bounded series for plotting: buckets of consecutive points, each kept as min/max."""

    __slots__ = ("_count", "_hi", "_lo", "_x", "his", "los", "stride", "xs")

    def __init__(self) -> None:
        self.xs: list[int] = []
        self.los: list[int] = []
        self.his: list[int] = []
        self.stride = 1
        self._count = 0
        self._x = self._lo = self._hi = 0

    def add(self, x: int, y: int) -> None:
        """Append one point (``x`` ascending)."""
        if self._count:
            if y < self._lo:
                self._lo = y
            elif y > self._hi:
                self._hi = y
        else:
            self._x, self._lo, self._hi = x, y, y
        self._count += 1
        if self._count >= self.stride:
            self._close()

    def _close(self) -> None:
        if self._count:
            self.xs.append(self._x)
            self.los.append(self._lo)
            self.his.append(self._hi)
            self._count = 0
        while len(self.xs) > _PLOT_POINTS:
            self._halve()

    def _halve(self) -> None:
        xs, los, his = self.xs, self.los, self.his
        self.xs = xs[::2]
        self.los = [min(los[i : i + 2]) for i in range(0, len(los), 2)]
        self.his = [max(his[i : i + 2]) for i in range(0, len(his), 2)]
        self.stride *= 2

    def extend(self, later: Decimator) -> None:
        """Append ``later``'s points (a later part of the same series)."""
        self._close()
        later._close()
        self.xs += later.xs
        self.los += later.los
        self.his += later.his
        self.stride = max(self.stride, later.stride)
        self._close()

    def series(self) -> tuple[list[int], list[int], list[int]]:
        """``(x, min, max)`` per bucket, the last partial bucket included."""
        self._close()
        return self.xs, self.los, self.his


# --- cycle events ---------------------------------------------------------------------------


class CycleSeg:
    """One segment of a task instance's ``cycle`` events."""

    __slots__ = (
        "blocks",
        "first_at",
        "first_skipped",
        "first_slot",
        "last_slot",
        "n",
        "number",
        "opens",
        "sx",
        "sxx",
        "sxy",
        "sy",
    )

    def __init__(
        self,
        number: int | None,
        opens: bool,
        first_at: Where,
        first_slot: int,
        first_skipped: int,
        last_slot: int,
        sums: tuple[int, int, int, int, int],
        blocks: MedianBlocks | None,
    ) -> None:
        self.number = number
        """Segment number (``None``: not known from this log)."""
        self.opens = opens
        """Its first record is the instance's or the segment's very first (not a log
        starting mid-run), so it must not skip."""
        self.first_at, self.first_slot, self.first_skipped = first_at, first_slot, first_skipped
        self.last_slot = last_slot
        self.n, self.sx, self.sy, self.sxy, self.sxx = sums
        self.blocks = blocks
        """Block medians of its lateness (``None``: the run index broke inside it)."""

    def slope(self) -> float | None:
        """Least-squares drift of lateness over index, ns/cycle; ``None`` below 2 cycles."""
        den = self.n * self.sxx - self.sx * self.sx
        if den == 0:
            return None
        return (self.n * self.sxy - self.sx * self.sy) / den

    def drift_ci(self) -> float | None:
        """Half-width of the drift's 95 % interval, ns/cycle (``_drift``); ``None`` if
        too few cycles or the run index broke inside the segment."""
        slope = self.slope()
        return None if slope is None else drift_ci(slope, self.blocks)


class CycleAcc:
    """What one task instance's ``cycle`` events add up to (one chunk, or merged chunks).

    The open segment lives in the flat fields (``n`` and the sums are the open
    segment's, for the scan's hot path); closed segments are in ``done``.
    """

    __slots__ = (
        "blocks",
        "buf",
        "done",
        "faults",
        "first_at",
        "first_index",
        "first_skipped",
        "first_slot",
        "gaps",
        "hist",
        "last_index",
        "last_slot",
        "n",
        "overruns",
        "paused",
        "paused_out",
        "pend_paused",
        "pend_segment",
        "phase",
        "plot",
        "problem",
        "problem_at",
        "seg_at",
        "seg_number",
        "seg_opens",
        "seg_skipped",
        "seg_slot",
        "skipped",
        "standby",
        "starts",
        "sx",
        "sxx",
        "sxy",
        "sy",
    )

    def __init__(
        self,
        index: int,
        slot: int,
        skipped: int,
        at: Where,
        plot: bool,
        number: int | None = None,
        opens: bool = False,
        anchor_ns: int | None = None,
    ) -> None:
        self.first_index, self.first_slot, self.first_skipped, self.first_at = (
            index,
            slot,
            skipped,
            at,
        )
        # The scanner checks continuity against last_*: seed them so the first record passes.
        self.last_index, self.last_slot = index - 1, slot - 1 - skipped
        self.seg_number, self.seg_opens = number, opens or index == 0
        self.seg_at, self.seg_slot, self.seg_skipped = at, slot, skipped
        self.done: list[CycleSeg] = []
        self.n = self.skipped = self.overruns = self.faults = 0
        self.paused = 0
        """Paused slots inside the span (between two records of one segment)."""
        self.paused_out = 0
        """Paused slots before a segment's first record (outside the span)."""
        self.pend_paused = 0
        """Paused slots announced by ``task_resumed``, not yet stepped over by a record."""
        self.pend_segment: int | None = None
        """The segment a ``task_rescheduled`` announced, not yet opened by a record."""
        # Least squares of lateness over index as exact ints (``_stats.LinearFit``'s
        # method, inlined on the hot path and mergeable across chunks).
        self.sx = self.sy = self.sxy = self.sxx = 0
        self.blocks: MedianBlocks | None = MedianBlocks()
        """The open segment's block medians (fed from ``buf``); ``None`` after a break."""
        self.hist = Histogram()
        # Lateness waits here and is recorded in batches: the histogram's dict stays
        # in cache for a whole batch instead of competing with every parsed line.
        self.buf: list[int] = []
        self.gaps = 0
        self.problem: str | None = None
        self.problem_at: Where | None = None
        self.plot = Decimator() if plot else None
        self.phase: PhaseAcc | None = None
        """``(nominal_ns, start_ns)`` of every run, for ``--phase`` (``None``: not asked)."""
        self.starts = None if anchor_ns is None else Starts(slot, anchor_ns)
        """A ``"one"`` task's (records with ``fence``; ``anchor_ns``: the first one's
        ``nominal_ns``): the slots this replica started."""
        self.standby = 0
        """A ``"one"`` task's slots owned elsewhere: forward slot jumps between two
        consecutive runs (count; a gap for any other task)."""

    def flush(self) -> None:
        """Record the buffered lateness values into ``hist`` and the open segment's blocks.

        The buffer holds the runs up to ``last_index``, consecutive: it is flushed
        before any record that does not continue the last one.
        """
        buf = self.buf
        if not buf:
            return
        # The runs are consecutive: the index sums have closed forms, and the rest are
        # C loops (the scan's hot path only appends).
        k = len(buf)
        first = self.last_index - k + 1
        last = self.last_index
        self.n += k
        self.sx += (last * (last + 1) - (first - 1) * first) // 2
        self.sxx += (
            last * (last + 1) * (2 * last + 1) - (first - 1) * first * (2 * first - 1)
        ) // 6
        self.sxy += sum(map(mul, buf, range(first, last + 1)))
        self.sy += self.hist.record_many(buf)[2]  # type: ignore[index]  # buf is not empty
        if self.blocks is not None:
            self.blocks.add_run(first, buf)
        buf.clear()

    def gap(self, at: Where, index: int, slot: int, skipped: int, paused: int = 0) -> None:
        """Record a break in continuity seen at ``at`` (keeps the first one's text)."""
        self.gaps += 1
        if self.problem is not None:
            return
        if index != self.last_index + 1:
            self.problem = f"cycle index {index} follows {self.last_index}"
        else:
            also = f" and {paused} paused" if paused else ""
            self.problem = (
                f"cycle slot {slot} follows slot {self.last_slot} with skipped {skipped}{also} "
                f"(expected slot {self.last_slot + 1 + skipped + paused})"
            )
        self.problem_at = at

    def step_break(self, at: Where, index: int, slot: int, skipped: int) -> None:
        """A record that does not continue the last one: it opens the segment a
        ``task_rescheduled`` announced, steps over paused slots or (a ``"one"`` task)
        slots owned elsewhere, or is a gap."""
        self.flush()  # the buffer's runs belong before the break
        if self.starts is not None:
            self.starts.jump(self.last_slot, slot)
        if self.pend_segment is not None:
            if index != self.last_index + 1:
                self.gap(at, index, slot, skipped)
            self._close_segment()
            self.seg_number, self.seg_opens = self.pend_segment, True
            self.seg_at, self.seg_slot, self.seg_skipped = at, slot, skipped
            self.n = self.sx = self.sy = self.sxy = self.sxx = 0
            self.blocks = MedianBlocks()
            self.pend_segment = None
            return
        paused = self.pend_paused
        if index != self.last_index + 1:
            self.blocks = None  # runs missing from the series: no interval for it
        expected = self.last_slot + 1 + skipped + paused
        if self.starts is not None and index == self.last_index + 1 and slot > expected:
            self.standby += slot - expected
        elif index != self.last_index + 1 or slot != expected:
            self.gap(at, index, slot, skipped, paused)
        self.paused += paused
        self.last_slot += paused
        self.pend_paused = 0

    def _close_segment(self) -> None:
        self.paused += self.pend_paused
        self.last_slot += self.pend_paused
        self.pend_paused = 0
        self.done.append(self._open_segment())

    def _open_segment(self) -> CycleSeg:
        return CycleSeg(
            self.seg_number,
            self.seg_opens,
            self.seg_at,
            self.seg_slot,
            self.seg_skipped,
            self.last_slot + self.pend_paused,
            (self.n, self.sx, self.sy, self.sxy, self.sxx),
            self.blocks,
        )

    def resumed(self, paused: int) -> None:
        """A ``task_resumed``: the next record steps over ``paused`` slots more."""
        if self.pend_segment is not None:
            self.paused_out += paused  # before the new segment's first record
        else:
            self.pend_paused += paused

    def rescheduled(self, segment: int) -> None:
        """A ``task_rescheduled``: the next record not continuing the lattice opens ``segment``."""
        self.pend_segment = segment

    def segments(self) -> list[CycleSeg]:
        """Every segment with runs, the open one last (announced paused slots included)."""
        return [*self.done, self._open_segment()]

    @property
    def total(self) -> int:
        """Records seen (count)."""
        return self.n + sum(s.n for s in self.done)

    def adopt_lead(self, segment: int | None) -> None:
        """A ``task_rescheduled`` to ``segment`` came before our first record: it opens it."""
        if segment is not None:
            first = self.done[0] if self.done else None
            if first is None:
                self.seg_number, self.seg_opens = segment, True
            else:
                first.number, first.opens = segment, True

    def extend(self, later: CycleAcc) -> None:
        """Fold in ``later``, the same instance's next events, checking the seam.

        ``later``'s lead (live-set events before its first record) must have been
        replayed onto ``self`` already. ``NeedSequential`` when a change pending
        here would outlive ``later``'s first record (its state was not known there).
        """
        self.flush()
        later.flush()
        index, slot, skipped = later.first_index, later.first_slot, later.first_skipped
        continues = index == self.last_index + 1 and slot == self.last_slot + 1 + skipped
        if continues:
            if self.pend_segment is not None or self.pend_paused:
                raise NeedSequential
        else:
            self.step_break(later.first_at, index, slot, skipped)
        if self.starts is not None and later.starts is not None:
            self.starts.extend(later.starts, skipped if continues else None)
        elif later.starts is not None:
            self.starts = later.starts
        self.standby += later.standby
        if self.problem is None and later.problem is not None:
            self.problem, self.problem_at = later.problem, later.problem_at
        self.gaps += later.gaps
        # Our open segment and later's first one are one segment now.
        first = later.done[0] if later.done else later._open_segment()
        self.n += first.n
        self.sx += first.sx
        self.sy += first.sy
        self.sxy += first.sxy
        self.sxx += first.sxx
        self.blocks = _joined(self.blocks, first.blocks)
        if later.done:
            self.last_slot = first.last_slot
            self._close_segment()
            self.done += later.done[1:]
            self.seg_number, self.seg_opens = later.seg_number, later.seg_opens
            self.seg_at, self.seg_slot, self.seg_skipped = (
                later.seg_at,
                later.seg_slot,
                later.seg_skipped,
            )
            self.n, self.sx, self.sy, self.sxy, self.sxx = (
                later.n,
                later.sx,
                later.sy,
                later.sxy,
                later.sxx,
            )
            self.blocks = later.blocks
        self.last_index, self.last_slot = later.last_index, later.last_slot
        self.pend_paused, self.pend_segment = later.pend_paused, later.pend_segment
        self.skipped += later.skipped
        self.overruns += later.overruns
        self.faults += later.faults
        self.paused += later.paused
        self.paused_out += later.paused_out
        self.hist.merge(later.hist)
        if self.plot is not None and later.plot is not None:
            self.plot.extend(later.plot)
        if self.phase is not None and later.phase is not None:
            self.phase.extend(later.phase)

    def relocate(self, path: str, offset: int) -> None:
        """Shift every stored line number by ``offset`` (chunk-local to file-absolute)."""
        self.first_at = (path, self.first_at[1] + offset)
        self.seg_at = (path, self.seg_at[1] + offset)
        for s in self.done:
            s.first_at = (path, s.first_at[1] + offset)
        if self.problem_at is not None:
            self.problem_at = (path, self.problem_at[1] + offset)


def _joined(ours: MedianBlocks | None, theirs: MedianBlocks | None) -> MedianBlocks | None:
    """One segment's blocks from two adjacent chunks' (``None`` if either, or the seam, broke)."""
    if ours is None or theirs is None:
        return None
    if ours.last is None:
        return theirs
    if theirs.first is None:
        return ours
    if theirs.first != ours.last + 1:
        return None
    ours.extend(theirs)
    return ours


# --- live-set events and anomalies ----------------------------------------------------------


@dataclass(slots=True)
class AnomalyAcc:
    """Counts of the (throttled, informative) anomaly events of one task instance."""

    slot_skipped: int = 0
    """``slot_skipped`` events (count)."""
    slots_reported_skipped: int = 0
    """Sum of their ``skipped`` fields (slots)."""
    task_overrun: int = 0
    """``task_overrun`` events (count)."""
    task_failed: int = 0
    """``task_failed`` events (count)."""
    last_error: str | None = None
    """Last line of the latest failure's exception text, if it had one."""

    def extend(self, later: AnomalyAcc) -> None:
        """Add ``later``'s counts."""
        self.slot_skipped += later.slot_skipped
        self.slots_reported_skipped += later.slots_reported_skipped
        self.task_overrun += later.task_overrun
        self.task_failed += later.task_failed
        if later.last_error is not None:
            self.last_error = later.last_error


class LiveAcc:
    """The live-set events (``task_paused``/``_resumed``/``_rescheduled``/``_removed``)
    of one task instance."""

    __slots__ = (
        "lead",
        "paused_now",
        "pauses",
        "removed",
        "removed_at",
        "rescheduled",
        "resumed_paused",
    )

    def __init__(self) -> None:
        self.lead: list[tuple[int, int]] = []
        """``(PAUSED, slots)`` / ``(SEGMENT, number)`` seen before this chunk's first
        ``cycle`` event of the instance: the previous chunk's records need them."""
        self.pauses = 0
        """``task_paused`` events (count)."""
        self.paused_now: bool | None = None
        """Paused after the last of them (``None``: no pause event seen)."""
        self.resumed_paused = 0
        """Sum of the ``task_resumed`` events' ``paused_slots`` (slots)."""
        self.rescheduled = 0
        """``task_rescheduled`` events (count)."""
        self.removed: tuple[int, int, int] | None = None
        """``task_removed``'s final ``(cycles, skipped_slots, paused_slots)``."""
        self.removed_at: Where | None = None

    def lead_op(self, kind: int, value: int) -> None:
        """Keep a change for the records of an earlier chunk (consecutive pauses add up)."""
        if kind == PAUSED and self.lead and self.lead[-1][0] == PAUSED:
            self.lead[-1] = (PAUSED, self.lead[-1][1] + value)
        else:
            self.lead.append((kind, value))

    def lead_segment(self) -> int | None:
        """The segment the last ``task_rescheduled`` of the lead announced, if any."""
        for kind, value in reversed(self.lead):
            if kind == SEGMENT:
                return value
        return None

    def replay(self, acc: CycleAcc) -> None:
        """Apply ``lead`` to ``acc``, the earlier chunk's records of the instance."""
        for kind, value in self.lead:
            if kind == PAUSED:
                acc.resumed(value)
            else:
                acc.rescheduled(value)

    def extend(self, later: LiveAcc, *, keep_lead: bool) -> None:
        """Fold in ``later``; ``keep_lead``: we had no cycle records for its lead either."""
        if keep_lead:
            for kind, value in later.lead:
                self.lead_op(kind, value)
        self.pauses += later.pauses
        if later.paused_now is not None:
            self.paused_now = later.paused_now
        self.resumed_paused += later.resumed_paused
        self.rescheduled += later.rescheduled
        if later.removed is not None:
            self.removed, self.removed_at = later.removed, later.removed_at

    def relocate(self, path: str, offset: int) -> None:
        """Shift the stored line number by ``offset``."""
        if self.removed_at is not None:
            self.removed_at = (path, self.removed_at[1] + offset)
