"""Honest drift: the uncertainty of a lateness slope, from a fit one host stall cannot tilt.

Theory of operation
-------------------
``drift_ns_per_cycle`` stays the exact least-squares slope of lateness over the
run index (``_stats.LinearFit``). Its companion ``drift_ci_ns_per_cycle`` is the
half-width ``h`` of an interval ``slope ± h`` that holds the true slope with at
least 95 % probability, built from a robust line through *block medians*:

1. **Block medians in bounded memory** (``MedianBlocks``). The run index ``x`` is
   cut into aligned blocks of ``3**k`` runs (block ``j`` of level ``k`` covers
   ``[j * 3**k, (j + 1) * 3**k)``, on the absolute index, not on the segment's
   start). A level-0 block is one value; a block of level ``k + 1`` is
   represented by the median of its three children (a *remedian*, Rousseeuw &
   Bassett 1990), or of those of them inside the segment at its two ends. The
   level used is the lowest at which the segment spans at most ``MAX_BLOCKS``
   blocks: up to 48 runs, the points themselves; beyond, 16 to 48 medians of
   ever longer blocks. The state is the canonical decomposition of the segment
   into maximal aligned blocks, each kept as ``(level, id, median)``: at most
   ``MAX_BLOCKS`` plus two per level at each end, whatever the run count. Being
   canonical, it does not depend on how the values were batched: two summaries
   of adjacent index ranges merge into exactly the summary of one pass (the
   audit scans big logs in chunks, in parallel, and must get the same figures).
   A median of three needs two of them corrupted to move: one stall (a single
   late value, or a burst of them) moves at most one or two blocks.
2. **Theil-Sen line** through the block medians: the median of the pairwise
   slopes, with Sen's distribution-free 95 % interval (the pairwise slopes at
   the ranks ``(N ∓ C) / 2``, ``C = z * sqrt(m (m - 1) (2m + 5) / 18)`` for ``m``
   blocks and ``N`` pairs). It breaks down only when ~29 % of the blocks are bad.
3. **A wander allowance**. Lateness of a task that does not drift still wanders:
   load on the host comes in regimes, and the median lateness of a 10 Hz task
   can sit at 100 µs for two seconds and at 250 µs for the next two. Over ``n``
   cycles a level change ``D`` tilts a fitted line by about ``1.5 * D / n``, which
   for a short segment dwarfs any limit (150 µs over 50 cycles: 4 500 ns/cycle).
   No sampling interval sees this, autocorrelation corrections included (the
   data look like a trend, because over that span they are one). So the half
   width gets ``WANDER * (p90 - p10) / n`` on top, where ``p90 - p10`` is the
   spread of the block medians about the robust line: noise the detrended
   series keeps is not evidence of drift until the line has moved by more than
   it. A true slip leaves small residuals, so this term stays small for it.
4. The least-squares slope is the figure reported (its definition is fixed);
   the half-width is the robust one plus ``|least squares - Theil-Sen|``, so the
   interval around the reported slope contains the robust interval. A stall
   that tilts the least-squares slope widens the interval by as much: it can
   never make a task drifting. Tilting against a real drift of a short
   segment, it can widen the interval past 0 (``bounded``) until more cycles
   dilute it (a 10 ms stall moves the slope of ``n`` cycles by at most
   ``~6e7 / n**2`` ns/cycle: 24 000 at 50 cycles, 15 at 2 000).

Chosen by trying. On real runs of this VM (61 GRID segments of 20-5 900
cycles: the robot example, the gateway's pollers, 1-100 ms tasks on asyncio and
uvloop; 18 LEGACY ones), an OLS slope with its i.i.d. standard error called 4
GRID segments drifting, Theil-Sen on the raw points with Sen's interval 2 (of
the 49 short enough to try), the same with an AR(1)-widened interval 1; on
synthetic level regimes and AR(1) noise, block medians with an AR(1)-widened
interval but no allowance still called 4-9 % of 20-30-cycle series drifting.
Block medians plus the allowance: no GRID segment drifting (of 300 synthetic
series per family and length, one regime series of 20 cycles), 16 of the 18
LEGACY segments drifting (every 1 ms one; the other two, 20 ms tasks of 70
cycles whose lateness jumped by 48 ms once, are ``bounded``), and a known slope
inside the interval in >= 99 % of synthetic series (steady slip plus log-normal
noise, one 10 ms stall, a burst of ten, Pareto tails, AR(1), regimes).

Limits. The interval is conservative (wider than 95 % for i.i.d. noise) and,
below ``MIN_CYCLES`` runs, not given at all (``None``). A level change of more
than ~2x the noise's own spread in a short segment can still look like drift
(it is: over that span, lateness moved); series shorter than ~100 cycles rarely
resolve 1 µs/cycle. Medians of medians are approximate medians, and a block's
x is the centre of its runs inside the segment.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial

__all__ = ["MAX_BLOCKS", "MIN_CYCLES", "WANDER", "MedianBlocks", "drift_ci"]

MAX_BLOCKS = 48
"""Blocks a segment is summarized by, at most (the Theil-Sen fit is O(blocks²))."""
MIN_CYCLES = 20
"""Runs a segment needs before its drift gets an interval (``None`` below)."""
WANDER = 2.0
"""Wander allowance: this many times the detrended p90 - p10 spread, over the run count."""
_Z = 1.959963984540054
"""The standard normal 97.5 % quantile."""
_FANOUT = 3


def _med3s(a: Sequence[int], b: Sequence[int], c: Sequence[int]) -> list[int]:
    """Elementwise medians of three lists (branches on specialized int comparisons: about
    45 ns a triple on the reference VM, 8x less than min/max maps)."""
    return [
        (y if y < z else (z if z > x else x)) if x < y else (x if x < z else (z if z > y else y))
        for x, y, z in zip(a, b, c, strict=True)
    ]


def _median(values: list[int]) -> int:
    """Median of 1-3 ints (of two: their mean, rounded down)."""
    if len(values) == 1:
        return values[0]
    if len(values) == 2:
        return (values[0] + values[1]) // 2
    a, b, c = values
    return a + b + c - max(a, b, c) - min(a, b, c)


_Entry = tuple[int, int, int]
"""``(level, block id, median)`` of one whole block inside the segment."""


class MedianBlocks:
    """Block medians of one series ``y(x)`` over consecutive ``x`` (see the module docstring)."""

    __slots__ = ("_cache", "_entries", "_first", "_last", "_level", "_pairs", "_points")

    def __init__(self) -> None:
        self._first = 0
        self._last = -1  # empty while _last < _first
        self._level = 0
        self._entries: list[_Entry] = []
        self._cache: tuple[float, float] | None = None
        self._pairs = _PairSlopes()  # the fit's pairwise slopes, kept for the next one
        self._points: tuple[list[int], list[int]] | None = None  # points(), until a change

    def __repr__(self) -> str:
        return (
            f"<MedianBlocks x={self._first}..{self._last} level={self._level} "
            f"entries={len(self._entries)}>"
        )

    @property
    def count(self) -> int:
        """Values added (count)."""
        return self._last - self._first + 1 if self._entries else 0

    @property
    def first(self) -> int | None:
        """The first ``x`` added; ``None`` if empty."""
        return self._first if self._entries else None

    @property
    def last(self) -> int | None:
        """The last ``x`` added; ``None`` if empty."""
        return self._last if self._entries else None

    def state(self) -> tuple[int, int, int, tuple[_Entry, ...]]:
        """``(first x, last x, level, entries)``: equal for equal inputs, however batched."""
        return self._first, self._last, self._level, tuple(self._entries)

    @classmethod
    def from_state(cls, state: tuple[int, int, int, tuple[_Entry, ...]]) -> MedianBlocks:
        """The blocks of ``state()``."""
        blocks = cls()
        blocks._first, blocks._last, blocks._level, entries = state
        blocks._entries = list(entries)
        return blocks

    def add_run(self, x0: int, ys: Sequence[int]) -> None:
        """Add the points ``(x0 + k, ys[k])``; ``x0`` must follow the last ``x`` added."""
        if not ys:
            return
        if not self._entries:
            self._first, self._last, self._level = x0, x0 - 1, 0
        elif x0 != self._last + 1:
            raise ValueError(f"`x0` must be {self._last + 1}, after the last point (got {x0})")
        last = x0 + len(ys) - 1
        level = self._level_for(last)
        self._cache = self._points = None
        if level != self._level:
            self._level = level
            self._entries = self._canonical(self._entries, level)
        self._last = last
        entries = self._entries
        for entry in self._bulk(x0, list(ys), level):
            self._push(entries, entry, level)

    def extend(self, later: MedianBlocks) -> None:
        """Add ``later``'s points (its range must follow ours): as if added here in one pass."""
        if not later._entries:
            return
        if not self._entries:
            self._first, self._last, self._level = later._first, later._last, later._level
            self._entries = list(later._entries)
            self._cache, self._points = later._cache, None
            return
        if later._first != self._last + 1:
            raise ValueError(
                f"`later` must start at x {self._last + 1}, after our last point "
                f"(got {later._first})"
            )
        level = self._level_for(later._last)
        self._entries = self._canonical([*self._entries, *later._entries], level)
        self._level, self._last, self._cache, self._points = level, later._last, None, None

    def _level_for(self, last: int) -> int:
        """The lowest level at which ``[first, last]`` spans at most ``MAX_BLOCKS`` blocks."""
        level, first = self._level, self._first
        size = _FANOUT**level
        while last // size - first // size + 1 > MAX_BLOCKS:
            level += 1
            size *= _FANOUT
        return level

    @staticmethod
    def _push(entries: list[_Entry], entry: _Entry, cap: int) -> None:
        """Append ``entry``; merge three sibling blocks into their parent, up to level ``cap``."""
        entries.append(entry)
        while len(entries) >= 3:
            k3, j3, y3 = entries[-1]
            k2, j2, y2 = entries[-2]
            k1, j1, y1 = entries[-3]
            if not (k1 == k2 == k3 < cap and j1 % _FANOUT == 0 and j2 == j1 + 1 and j3 == j1 + 2):
                return
            del entries[-3:]
            y = y1 + y2 + y3 - max(y1, y2, y3) - min(y1, y2, y3)
            entries.append((k1 + 1, j1 // _FANOUT, y))

    @classmethod
    def _canonical(cls, entries: list[_Entry], cap: int) -> list[_Entry]:
        out: list[_Entry] = []
        for entry in entries:
            cls._push(out, entry, cap)
        return out

    @staticmethod
    def _bulk(x0: int, ys: list[int], cap: int) -> list[_Entry]:
        """Whole blocks tiling ``[x0, x0 + len(ys))``, the aligned triples of each level
        merged at once (C-level maps), up to level ``cap``; in ``x`` order."""
        heads: list[_Entry] = []
        tails: list[list[_Entry]] = []
        level, j0, reps = 0, x0, ys
        while level < cap:
            h = -j0 % _FANOUT
            m = (len(reps) - h) // _FANOUT
            if m <= 0:
                break
            heads += [(level, j0 + i, reps[i]) for i in range(h)]
            end = h + _FANOUT * m
            tail_j = j0 + end
            tails.append([(level, tail_j + i, y) for i, y in enumerate(reps[end:])])
            reps = _med3s(reps[h:end:3], reps[h + 1 : end : 3], reps[h + 2 : end : 3])
            j0, level = (j0 + h) // _FANOUT, level + 1
        out = heads
        out += [(level, j0 + i, y) for i, y in enumerate(reps)]
        for tail in reversed(tails):
            out += tail
        return out

    def points(self) -> tuple[list[int], list[int]]:
        """The fit's points: ``(2x, median)`` per block of the level in use, ``x`` its centre.

        Kept until a point is added (the lists are shared: not to be changed).
        """
        if self._points is None:
            self._points = self._compute_points()
        return self._points

    def _compute_points(self) -> tuple[list[int], list[int]]:
        level, first, last = self._level, self._first, self._last
        size = _FANOUT**level
        xs: list[int] = []
        ys: list[int] = []
        group: list[_Entry] = []  # the whole blocks of one block that is partly outside
        group_block = 0

        def close() -> None:
            lo = max(first, group_block * size)
            xs.append(lo + min(last, lo - lo % size + size - 1))
            ys.append(self._partial(group, level))

        for entry in self._entries:
            k, j, y = entry
            if k == level:  # a whole block of the level: most of them
                if group:
                    close()
                    group = []
                xs.append(2 * j * size + size - 1)
                ys.append(y)
                continue
            block = j // _FANOUT ** (level - k)
            if group and block != group_block:
                close()
                group = []
            group_block = block
            group.append(entry)
        if group:
            close()
        return xs, ys

    @classmethod
    def _partial(cls, group: list[_Entry], level: int) -> int:
        """The median of one block of ``level`` from the whole blocks it holds (all of its
        children, or those inside the segment at its ends)."""
        if len(group) == 1 and group[0][0] == level:
            return group[0][2]
        child = level - 1
        values: list[int] = []
        sub_group: list[_Entry] = []
        current = None
        for entry in group:
            k, j, _ = entry
            ancestor = j // _FANOUT ** (child - k)
            if sub_group and ancestor != current:
                values.append(cls._partial(sub_group, child))
                sub_group = []
            current = ancestor
            sub_group.append(entry)
        values.append(cls._partial(sub_group, child))
        return _median(values)

    def robust(self) -> tuple[float, float] | None:
        """``(Theil-Sen slope, robust half-width)`` in y per x; ``None`` below ``MIN_CYCLES``."""
        n = self.count
        if n < MIN_CYCLES:
            return None
        if self._cache is None:
            self._cache = _theil_sen(*self.points(), n, self._pairs)
        return self._cache


_Ranked = tuple[list[float], list[float], Callable[[int], float]]
"""The fit's points as floats and their pairwise slopes by rank."""


class _PairSlopes:
    """The sorted pairwise slopes among the fit's first points, for the next fit.

    Between two fits of a growing segment only the last block's median moves and
    a block is appended now and then: the points before them are the same, and so
    are the slopes of every pair of them. Those are kept sorted (with the points
    they come from, to check they are still the fit's first); a fit computes the
    pairs that involve a later point only (a rank is found by bisection between
    the two sorted lists). The same slopes as computing all pairs
    afresh, so the same order statistics: ~95 pairs instead of ~1 100 for 48 blocks.
    """

    __slots__ = ("_last", "fx", "fy", "sorted")

    def __init__(self) -> None:
        self.fx: list[float] = []
        self.fy: list[float] = []
        self.sorted: list[float] = []
        self._last: tuple[list[int], list[int], _Ranked] | None = None  # ranked_for's last

    def ranked_for(self, xs2: list[int], ys: list[int]) -> _Ranked:
        """The points as floats and ``ranked`` of them; kept for the same point lists
        (``MedianBlocks.points()`` gives the same lists until a point is added)."""
        last = self._last
        if last is not None and last[0] is xs2 and last[1] is ys:
            return last[2]
        fx, fy = list(map(float, xs2)), list(map(float, ys))  # float arithmetic: 3x faster
        answer = (fx, fy, self.ranked(fx, fy))
        self._last = (xs2, ys, answer)
        return answer

    def ranked(self, fx: list[float], fy: list[float]) -> Callable[[int], float]:
        """The pairwise slopes of the points ``(fx, fy)`` by rank (0-based, ascending).

        The kept slopes and those of the moving points are two sorted lists; a rank is
        found by bisection between them, without merging them.
        """
        m = len(fx)
        kept = len(self.fx)
        if kept > m or fx[:kept] != self.fx or fy[:kept] != self.fy:
            kept = 0  # the points moved (a new level, a new segment): afresh
            self.fx, self.fy, self.sorted = [], [], []
        stable = max(kept, m - 2)  # the last points still move: kept apart
        if stable > kept:  # pairs that reach into the newly stable points
            self.sorted = sorted(self.sorted + _slopes(fx, fy, kept, stable))
            self.fx, self.fy = fx[:stable], fy[:stable]
        return partial(_kth, self.sorted, sorted(_slopes(fx, fy, stable, m)))


def _kth(a: list[float], b: list[float], k: int) -> float:
    """The ``k``-th smallest (0-based) of the union of the sorted lists ``a`` and ``b``."""
    lo, hi = max(0, k + 1 - len(a)), min(k + 1, len(b))  # how many of b come first
    while lo < hi:
        i = (lo + hi) // 2  # i of b and k + 1 - i of a: too few of b if b[i] < a[k - i]
        if b[i] < a[k - i]:
            lo = i + 1
        else:
            hi = i
    i = lo
    j = k + 1 - i  # of a
    if i == 0:
        return a[j - 1]
    if j == 0:
        return b[i - 1]
    return max(a[j - 1], b[i - 1])


def _slopes(fx: list[float], fy: list[float], lo: int, hi: int) -> list[float]:
    """The slopes of the pairs ``(i, j)``, ``i < j``, ``lo <= j < hi``."""
    return [(fy[j] - fy[i]) / (fx[j] - fx[i]) for j in range(lo, hi) for i in range(j)]


def _theil_sen(
    xs2: list[int], ys: list[int], n: int, kept: _PairSlopes | None = None
) -> tuple[float, float]:
    """Theil-Sen slope of ``(xs2 / 2, ys)``, Sen's 95 % half-width plus the wander allowance.

    ``kept``: the slopes of the last fit's points, to reuse those still the same.
    """
    m = len(xs2)
    at = (kept or _PairSlopes()).ranked_for(xs2, ys)[2]
    pairs = m * (m - 1) // 2
    mid = pairs // 2
    slope = 2 * (at(mid) if pairs % 2 else (at(mid - 1) + at(mid)) / 2)
    c = _Z * math.sqrt(m * (m - 1) * (2 * m + 5) / 18)
    lower = max(1, math.floor((pairs - c) / 2))  # 1-based ranks of the interval's ends
    upper = min(pairs, math.ceil((pairs + c) / 2) + 1)
    half = max(slope - 2 * at(lower - 1), 2 * at(upper - 1) - slope)
    residuals = sorted(y - slope * x / 2 for x, y in zip(xs2, ys, strict=True))
    spread = residuals[math.ceil(0.9 * m) - 1] - residuals[math.ceil(0.1 * m) - 1]
    return slope, half + WANDER * spread / n


def drift_ci(slope: float, blocks: MedianBlocks | None) -> float | None:
    """Half-width of the 95 % interval around ``slope`` (least squares, ns per cycle).

    The robust half-width plus the distance from ``slope`` to the robust slope;
    ``None`` without blocks or below ``MIN_CYCLES`` points.
    """
    fit = None if blocks is None else blocks.robust()
    if fit is None:
        return None
    robust_slope, half = fit
    return abs(slope - robust_slope) + half
