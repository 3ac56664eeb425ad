"""What one task instance's ``cycle_window`` summaries add up to, segment by segment.

The rules (``_logacc`` states the whole model): inside a segment each window
starts at the index after the previous one and ``last_slot - prev.last_slot ==
cycles + skipped + paused``; at a new segment (``segment`` increases) only the
index must follow on, and the slot check restarts as at an instance's first
window. A ``"one"`` task's grid moves on by the slots owned elsewhere (SPEC §14):
between two windows any forward jump is its ``standby``; inside an instance's or a
segment's first window, up to the slots between its started ``slots`` ranges (a release
and re-acquire there). Windows without ``paused``/``segment`` (0.1 logs) read as 0. A segment's
drift is its last window's (cumulative over the segment), with that window's
``drift_ci_ns_per_cycle`` when it has the field (``None`` for too few cycles).
Lateness is pooled over the segments: the windows' ``lateness_hist`` (0.2) are added
up bucket by bucket, which gives the run's percentiles exactly as the scheduler's own
histogram would (``_histogram``); one window with runs but no histogram (an older log)
leaves only the bound, the largest window p99.
"""

from __future__ import annotations

import json
from itertools import pairwise
from typing import Any

from .._record._histogram import BucketRangeError, BucketSum, bucket_of
from ._logacc import Decimator
from ._logschema import LIMIT, LogInputError, Where

__all__ = ["WinSeg", "WindowAcc", "window_between", "window_hist"]

_INT = {int}
_HIST_RULE = (
    'cycle_window event: "lateness_hist" must be a list of integers: the first bucket, '
    "then counts > 0 and skips < 0"
)


def window_hist(obj: dict[str, Any], at: Where) -> list[int] | None:
    """A ``cycle_window``'s ``lateness_hist`` (0.2), its items checked to be ints within
    int64 (``None`` if absent); ``WindowAcc.add`` checks it against its window."""
    if "lateness_hist" not in obj:
        return None
    encoded = obj["lateness_hist"]
    if type(encoded) is not list or (  # in C: a window's list is read per task and window
        encoded
        and (set(map(type, encoded)) != _INT or min(encoded) < -LIMIT or max(encoded) >= LIMIT)
    ):
        raise LogInputError(*at, f"{_HIST_RULE} (got {json.dumps(encoded, default=repr)[:40]})")
    return encoded


def window_between(ranges: list[tuple[int, int]]) -> int:
    """The slots between a ``"one"`` task window's started ``slots`` ranges (skipped,
    paused, or owned elsewhere while it was released); 0 for one range or none."""
    return sum(max(b[0] - a[1] - 1, 0) for a, b in pairwise(ranges))


def _add_hist(into: BucketSum, encoded: list[int], at: Where, values: tuple[Any, ...]) -> None:
    """Add a window's histogram to ``into``: its counts must add up to the window's
    cycles, and its first and last buckets must be those of ``lateness_min_ns`` and
    ``lateness_max_ns``. A histogram that does not describe its own window is corruption
    (``LogInputError``, which ends the audit: ``into`` is not used again)."""
    cycles, lmin, lmax = values[4], values[12], values[14]
    if not encoded:
        if cycles:
            raise LogInputError(
                *at,
                f'cycle_window event: "lateness_hist" is empty but the window has {cycles} cycles',
            )
        return
    try:
        n, first, last = into.add(encoded)
    except BucketRangeError as exc:
        raise LogInputError(
            *at, f'cycle_window event: "lateness_hist" {exc} (the buckets of int64 values)'
        ) from None
    except ValueError as exc:
        raise LogInputError(*at, f"{_HIST_RULE} ({exc})") from None
    if n != cycles:
        raise LogInputError(
            *at,
            f'cycle_window event: "lateness_hist" counts {n} values but the window has '
            f"{cycles} cycles",
        )
    if first != bucket_of(lmin) or last != bucket_of(lmax):
        raise LogInputError(
            *at,
            f'cycle_window event: "lateness_hist" spans buckets {first}..{last}, but '
            f"lateness_min_ns {lmin} and lateness_max_ns {lmax} lie in buckets "
            f"{bucket_of(lmin)}..{bucket_of(lmax)}",
        )


class WinSeg:
    """One segment of a task instance's ``cycle_window`` summaries."""

    __slots__ = (
        "ci_logged",
        "cycles",
        "drift",
        "drift_ci",
        "first_at",
        "first_index",
        "first_paused",
        "first_prev_slot",
        "first_slot",
        "last_index",
        "last_slot",
        "number",
        "opens",
        "paused",
        "skipped",
        "standby",
    )

    def __init__(
        self,
        number: int,
        opens: bool,
        at: Where,
        first_index: int,
        first_slot: int,
        prev_slot: int,
        paused: int,
    ) -> None:
        self.number, self.opens, self.first_at = number, opens, at
        """``opens``: the first window holds the segment's first record (not a log
        starting mid-run)."""
        self.first_index, self.first_slot = first_index, first_slot
        # The slot before the first window's first record, implied by the window's
        # identity: first_slot - 1 when that record skipped nothing and no slot was
        # paused before it (the first record of an instance or segment never skips).
        self.first_prev_slot = prev_slot
        self.first_paused = paused
        self.last_index, self.last_slot = first_index - 1, prev_slot
        self.cycles = self.skipped = self.paused = self.standby = 0
        """``standby``: a ``"one"`` task's slots its grid moved on by without a run, skip
        or pause here: owned elsewhere (0 for any other task)."""
        self.drift = 0.0
        """The last window's ``drift_ns_per_cycle``: cumulative over the segment."""
        self.drift_ci: float | None = None
        """The last window's ``drift_ci_ns_per_cycle`` (``None``: too few cycles, or not
        logged)."""
        self.ci_logged = False
        """Whether the last window has the ``drift_ci_ns_per_cycle`` field (0.2 logs)."""


class WindowAcc:
    """What one task instance's ``cycle_window`` summaries add up to."""

    __slots__ = (
        "cycles",
        "faults",
        "hist",
        "lmax",
        "lmin",
        "mean_sum",
        "n",
        "one",
        "overruns",
        "p99max",
        "paused",
        "period_ns",
        "plot_max",
        "plot_p99",
        "problem",
        "problem_at",
        "problems",
        "segs",
        "skipped",
        "split",
    )

    def __init__(self, plot: bool) -> None:
        self.segs: list[WinSeg] = []
        self.split: list[int] | None = None
        """The windows' lateness split: ``[runs, host, loop, dispatch]`` sums (ns)."""
        self.n = self.cycles = self.skipped = self.paused = self.overruns = self.faults = 0
        self.lmin: int | None = None
        self.lmax: int | None = None
        self.p99max: int | None = None
        self.hist: BucketSum | None = BucketSum()
        """The windows' lateness histograms added up (bucket counts); ``None`` once a
        window with cycles has none (a log written before the field): p99 is then only
        bounded, by ``p99max``."""
        self.mean_sum = 0
        self.period_ns = 0
        self.problems = 0
        self.problem: str | None = None
        self.problem_at: Where | None = None
        self.plot_max = Decimator() if plot else None
        self.plot_p99 = Decimator() if plot else None
        self.one = False
        """A ``"one"`` task's windows (with ``slots``, SPEC §14)."""

    @property
    def first_index(self) -> int:
        """First run index covered."""
        return self.segs[0].first_index

    @property
    def last_index(self) -> int:
        """Last run index covered."""
        return self.segs[-1].last_index

    @property
    def last_slot(self) -> int:
        """Last slot accounted, on the last segment's lattice."""
        return self.segs[-1].last_slot

    def problem_seen(self, at: Where, text: str) -> None:
        """Record an accounting problem (keeps the first one's text)."""
        self.problems += 1
        if self.problem is None:
            self.problem, self.problem_at = text, at

    def _seam(self, at: Where, number: int, first_index: int, prev_slot: int) -> bool:
        """Check a window (or a later chunk) starting after our last one; True if it
        continues our last segment, False if it starts another."""
        seg = self.segs[-1]
        if first_index != seg.last_index + 1:
            self.problem_seen(
                at,
                f"cycle_window starts at index {first_index}, expected {seg.last_index + 1} "
                f"(the previous window ended at index {seg.last_index})",
            )
        elif number == seg.number and prev_slot != seg.last_slot:
            self.problem_seen(
                at,
                f"cycle_window slots do not follow on: the previous window ended at slot "
                f"{seg.last_slot}, this one accounts from slot {prev_slot + 1}",
            )
        if number < seg.number:
            self.problem_seen(at, f"cycle_window of segment {number} follows segment {seg.number}")
        return number == seg.number

    def add(
        self,
        at: Where,
        values: tuple[Any, ...],
        paused: int,
        segment: int,
        drift_ci: tuple[bool, float | None] = (False, None),
        split: list[int] | None = None,
        hist: list[int] | None = None,
        one: bool = False,
        between: int = 0,
    ) -> None:
        """One window: ``values`` are its fields in spec order (``_logschema``), checked;
        ``drift_ci``: whether it has ``drift_ci_ns_per_cycle``, and its value; ``split``:
        its lateness split sums (``_logacc.window_split``), if it has one; ``hist``: its
        lateness histogram (``window_hist``), if it has one, checked here; ``one``: a
        ``"one"`` task's (it has ``slots``): slots its task's grid moved on by past the
        previous window without a run, skip or pause here were owned elsewhere
        (``standby``), not a gap. ``between``: the slots between the window's started
        ``slots`` ranges (``window_between``): a release and re-acquire inside the window
        moved the grid on by the slots owned elsewhere meanwhile (standby and handover
        slots), which the window's span holds but no count of it does; at an instance's
        or a segment's first window (no previous one to follow on from) up to that many
        slots of the span are owned elsewhere, not a gap."""
        if split is not None:
            self._add_split(split)
        (
            _scheduler,
            _pid,
            _task,
            period_ns,
            cycles,
            first_index,
            last_index,
            first_slot,
            last_slot,
            skipped,
            overruns,
            faults,
            lmin,
            lmean,
            lmax,
            p99,
            drift,
            _ws,
            _we,
        ) = values
        prev_slot = last_slot - cycles - skipped - paused
        if one:
            self.one = True
        if self.one and self.segs and segment == self.segs[-1].number:
            jump = prev_slot - self.segs[-1].last_slot
            if jump > 0:
                self.segs[-1].standby += jump
                prev_slot -= jump
        if not self.segs or not self._seam(at, segment, first_index, prev_slot):
            opens = first_index == 0 or (bool(self.segs) and segment > self.segs[-1].number)
            elsewhere = prev_slot - first_slot + 1
            elsewhere = elsewhere if self.one and 0 < elsewhere <= between else 0
            prev_slot -= elsewhere
            self.segs.append(
                WinSeg(segment, opens, at, first_index, first_slot, prev_slot, paused)
            )
            self.segs[-1].standby += elsewhere
        seg = self.segs[-1]
        if cycles != last_index - first_index + 1:
            self.problem_seen(
                at,
                f"cycle_window covers index {first_index}..{last_index} "
                f"but counts {cycles} cycles",
            )
        elif prev_slot >= first_slot:
            also = f" + {paused} paused" if paused else ""
            self.problem_seen(
                at,
                f"cycle_window spans slots {first_slot}..{last_slot} "
                f"but accounts for {cycles} cycles + {skipped} skipped{also}",
            )
        if cycles:  # a window of no cycle (skipped or paused slots only) has 0 lateness
            if self.plot_max is not None and self.plot_p99 is not None:
                self.plot_max.add(self.n, lmax)
                self.plot_p99.add(self.n, p99)
            self.mean_sum += lmean * cycles
            self.lmin = _opt_min(self.lmin, lmin)
            self.lmax = _opt_max(self.lmax, lmax)
            self.p99max = _opt_max(self.p99max, p99)
            if hist is None:
                self.hist = None
        if hist is not None:
            _add_hist(BucketSum() if self.hist is None else self.hist, hist, at, values)
        self.n += 1
        seg.last_index, seg.last_slot = last_index, last_slot
        seg.cycles += cycles
        seg.skipped += skipped
        seg.paused += paused
        seg.drift = float(drift)
        seg.ci_logged, seg.drift_ci = drift_ci
        self.cycles += cycles
        self.skipped += skipped
        self.paused += paused
        self.overruns += overruns
        self.faults += faults
        self.period_ns = period_ns

    def _add_split(self, split: list[int]) -> None:
        if self.split is None:
            self.split = list(split)
        else:
            self.split = [a + b for a, b in zip(self.split, split, strict=True)]

    def extend(self, later: WindowAcc) -> None:
        """Fold in ``later``, the same instance's next windows, checking the seam."""
        if later.split is not None:
            self._add_split(later.split)
        first, rest = later.segs[0], later.segs[1:]
        self.one = self.one or later.one
        if self.one and first.number == self.segs[-1].number:
            jump = first.first_prev_slot - self.segs[-1].last_slot
            if jump > 0:
                first.standby += jump
                first.first_prev_slot -= jump
        if self._seam(first.first_at, first.number, first.first_index, first.first_prev_slot):
            seg = self.segs[-1]
            seg.last_index, seg.last_slot = first.last_index, first.last_slot
            seg.cycles += first.cycles
            seg.skipped += first.skipped
            seg.paused += first.paused
            seg.standby += first.standby
            seg.drift = first.drift
            seg.ci_logged, seg.drift_ci = first.ci_logged, first.drift_ci
        else:
            first.opens = first.opens or first.number > self.segs[-1].number
            rest = later.segs
        self.segs += rest
        if later.problem is not None and later.problem_at is not None:
            self.problem_seen(later.problem_at, later.problem)
            self.problems += later.problems - 1
        self.n += later.n
        self.cycles += later.cycles
        self.skipped += later.skipped
        self.paused += later.paused
        self.overruns += later.overruns
        self.faults += later.faults
        self.mean_sum += later.mean_sum
        self.lmin = _opt_min(self.lmin, later.lmin)
        self.lmax = _opt_max(self.lmax, later.lmax)
        self.p99max = _opt_max(self.p99max, later.p99max)
        if self.hist is not None:
            if later.hist is None:
                self.hist = None
            else:
                self.hist.merge(later.hist)
        self.period_ns = later.period_ns
        if self.plot_max is not None and later.plot_max is not None:
            self.plot_max.extend(later.plot_max)
        if self.plot_p99 is not None and later.plot_p99 is not None:
            self.plot_p99.extend(later.plot_p99)

    def relocate(self, path: str, offset: int) -> None:
        """Shift every stored line number by ``offset``."""
        for s in self.segs:
            s.first_at = (path, s.first_at[1] + offset)
        if self.problem_at is not None:
            self.problem_at = (path, self.problem_at[1] + offset)


def _opt_min(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else min(a, b)


def _opt_max(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else max(a, b)
