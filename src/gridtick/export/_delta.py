"""Scrape-to-scrape deltas of a scheduler's histograms, for a renderer that keeps state.

Theory of operation
-------------------
A loop histogram changes only when the loop moves a series' pending values into
it (``TaskTelemetry._fill_*``: all of them, or the oldest piece of them in the
background fold; a new pending list, empty or of the rest, takes the old one's
place); in between, its pending list only grows (appends, extends).
So the loop's part of a scrape (``capture``, one task per call, in the slices
of ``take_snapshot``) remembers per series which histogram and which pending
list it saw, how many values that list held, and the histogram's sum and
bucket count; next time, if all of that still holds, it copies only the values
appended since (into one ``array`` for the whole scrape, and one tuple per
task: a scrape keeps few objects alive that the cyclic garbage collector counts,
so it does not set off collections, which stop both threads for milliseconds),
and not the histogram's buckets. Otherwise it copies the buckets and the whole pending
list, as a snapshot does.

The exporter thread (``SeriesState.apply``) keeps the cumulative counts of the
buckets and of the values seen so far, and adds the new values' counts. A
delta that does not follow from the state it has (a missed capture) raises
``OutOfStep``: the caller forgets both sides and takes everything afresh.

Both sides live in one renderer, under its lock: the loop writes its memory
during the capture, the exporter thread reads the capture after it (the
future's result orders the two).
"""

from __future__ import annotations

import operator
from array import array
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from .._record._stats import LinearFit
from ._snapshot import BoundKeys, cumulative_base, cumulative_raw

if TYPE_CHECKING:
    from .._core._task import Task
    from .._scheduler import Scheduler

__all__ = ["Capture", "OutOfStep", "SeriesState", "capture"]

Capture = tuple[Any, ...]
"""One task at a scrape (see ``capture``): task, name, group, period_ns, segment, cycles,
skipped, paused, overruns, faults, the fit's (n, sx, sy, sxy, sxx, x0), then per series
(lateness, jitter, exec_time) its buckets (``None``: as at the last capture), the
histogram's sum, where its new pending values start in the capture's buffer, and
their offset in the pending list."""

FIT = slice(10, 16)
"""Where the drift fit's state is in a ``Capture``."""
SERIES = (16, 20, 24)
"""Where each series' four fields start in a ``Capture``."""


class OutOfStep(Exception):
    """A delta that does not follow from the exporter's state: take everything afresh."""


def _series(
    seen: list[Any], hist: Any, values: list[int], buf: array[int]
) -> tuple[Any, int, int, int]:
    """One series' fields of a capture; ``seen`` (hist, list, n, sum, buckets) updated."""
    counts = hist._counts
    n = len(values)
    start = len(buf)
    if (
        seen[0] is hist
        and seen[1] is values
        and seen[3] == hist._total
        and seen[4] == len(counts)
        and n >= seen[2]
    ):
        offset = seen[2]
        if n > offset:
            buf.fromlist(values[offset:])
            seen[2] = n
        return None, hist._total, start, offset
    seen[0], seen[1], seen[2], seen[3], seen[4] = hist, values, n, hist._total, len(counts)
    if n:
        buf.fromlist(values)
    return dict(counts), hist._total, start, 0


def capture(
    memory: dict[object, list[list[Any]]], buf: array[int], sched: Scheduler, task: Task
) -> Capture:
    """One task's counters and series deltas (on the loop).

    ``memory``: the loop's side (see the module docstring); ``buf``: where the new
    pending values of every series go, one after the other (each series' fields say
    where its own start; the next one's start, or the end, is where they stop).
    """
    tel = task.telemetry
    tel.replay_buffered()  # the accounting of the buffered runs (C-level maps), not a fold
    seen = memory.get(task)
    if seen is None:
        seen = memory[task] = [[None, None, 0, 0, 0] for _ in range(3)]
    return (
        task,
        task.name,
        task.group.name,
        tel.period_ns,
        tel.segment,
        tel.cycles,
        tel.skipped + task.pending_skips,
        tel.paused + sched._paused_now(task),
        tel.overruns,
        tel.faults,
        *tel.fit.state(),
        tel._fit_index0,
        *_series(seen[0], tel.lateness, tel._lat, buf),
        *_series(seen[1], tel.jitter, tel._jit, buf),
        *_series(seen[2], tel.exec_time, tel._exe, buf),
    )


class SeriesState:
    """The exporter's side of one series: cumulative counts of everything seen so far."""

    __slots__ = (
        "base_cum",
        "base_n",
        "base_total",
        "fit",
        "fit_state",
        "pend_cum",
        "pend_n",
        "pend_sum",
    )

    def __init__(self) -> None:
        self.base_cum: list[int] | None = None
        self.base_n = self.base_total = self.pend_n = self.pend_sum = 0
        self.pend_cum: list[int] | None = None
        self.fit: LinearFit | None = None  # the lateness series: the fit with its values
        self.fit_state: tuple[int, ...] | None = None

    def apply(
        self,
        base: dict[int, int] | None,
        base_total: int,
        tail: Sequence[int] | None,
        offset: int,
        keys_at: BoundKeys,
    ) -> tuple[list[int], int, int]:
        """Take one capture's fields; the cumulative counts, their count and sum (ns)."""
        if base is not None:
            if offset:
                raise OutOfStep
            self.base_cum, self.base_n = cumulative_base(base, keys_at)
            self.base_total = base_total
            self.pend_cum, self.pend_n, self.pend_sum = None, 0, 0
        elif self.base_cum is None or offset != self.pend_n or base_total != self.base_total:
            raise OutOfStep
        if tail:
            raw = cumulative_raw(tail, keys_at)
            cum = self.pend_cum
            self.pend_cum = raw if cum is None else list(map(operator.add, cum, raw))
            self.pend_n += len(tail)
            self.pend_sum += sum(tail)
            if self.fit is not None:
                self.fit.add_run(self.fit_state[5] + offset, tail)  # type: ignore[index]
        assert self.base_cum is not None
        cum = self.pend_cum
        running = self.base_cum if cum is None else list(map(operator.add, self.base_cum, cum))
        return running, self.base_n + self.pend_n, self.base_total + self.pend_sum

    def refit(self, state: tuple[int, ...], rebased: bool) -> None:
        """The lateness series' drift fit, before ``apply``: from ``state`` if ``rebased``."""
        if rebased:
            n, sx, sy, sxy, sxx = state[:5]
            self.fit = LinearFit.from_state((n, sx, sy, sxy, sxx))
            self.fit_state = state
        elif state != self.fit_state:
            raise OutOfStep
