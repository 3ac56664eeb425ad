"""Log-linear histograms of signed integer nanoseconds, and their frozen summaries.

Theory of operation
-------------------
Everything here is integer nanoseconds and reads no clock, does no I/O and
never touches asyncio.

``Histogram`` is an HDR-style log-linear histogram of signed ints. A value
``v`` with ``|v| < 2**(SUB_BITS + 1)`` has a bucket of its own (exact). Above
that, each power-of-two range ``[2**b, 2**(b+1))`` is split into
``2**SUB_BITS`` equal sub-buckets of width ``w = 2**(b - SUB_BITS)``; the
bucket of ``|v|`` is ``|v| >> e`` on the exponent ``e``, and a bucket's lower
bound ``lo`` is at least ``2**SUB_BITS * w``. A percentile reports the
bucket's midpoint ``lo + w/2``, so its error against the true order statistic
is at most ``w/2 <= lo / 2**(SUB_BITS + 1)``: with ``SUB_BITS = 6`` that is
``1/128 = 0.78 %`` relative (the same resolution as HdrHistogram with two
significant digits, at half its buckets). Negative values use the negated
bucket index of ``|v|``, so one dict sorted by key is sorted by value.

Counts live in a sparse ``dict`` (bucket index -> count): only touched buckets
cost memory, and values from 1 ns to 1 s touch at most ~1 600 of them.
``total``, ``min`` and ``max`` are kept exactly beside the buckets (``count``
is the sum of the bucket counts, not a separate counter on the hot path);
``percentile(0)`` and ``percentile(100)`` are the exact min and max, and every
reported percentile is clamped into ``[min, max]``.

Percentiles use the nearest-rank rule: the smallest recorded value such that
at least ``q`` percent of the values are ``<=`` it, i.e. the value of rank
``max(1, ceil(q * count / 100))`` (``q`` taken to 1e-6 %, so 99.9 means
exactly 999/10). Querying an empty histogram raises ``ValueError``;
``summary()`` is the total form (all zeros when empty).

The bucket counts of an interval travel in the log (``cycle_window``'s
``lateness_hist``) as one list of ints, ``encode_buckets``: the first bucket's
index, then the counts in bucket order, ``-k`` for ``k`` empty buckets between two
counted ones. The body of a distribution is a run of adjacent buckets (a count
each) and its tail a few skips, so a window of a 1 kHz task costs about 160-190
items, 600-950 bytes; added up (``add_buckets``, or ``BucketSum`` for many lists) they
give the same percentiles as the histogram they were taken from, bucket for bucket.
"""

from __future__ import annotations

from bisect import bisect_left
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from itertools import accumulate, compress
from operator import add, itemgetter
from typing import Any, ClassVar

__all__ = [
    "MAX_BUCKET",
    "MIN_BUCKET",
    "BucketRangeError",
    "BucketSum",
    "Histogram",
    "Summary",
    "add_buckets",
    "bucket_of",
    "bucket_value",
    "decode_buckets",
    "encode_buckets",
    "key_and_upper",
]

_SUB_BITS = 6
"""log2 of the sub-buckets per power of two; relative error <= 2**-(_SUB_BITS + 1)."""
_EXACT = 1 << (_SUB_BITS + 1)
"""Values with ``|v| < _EXACT`` have a bucket each (exact)."""
_SHIFT = _SUB_BITS + 1
"""``e = v.bit_length() - _SHIFT`` is the bucket exponent of ``v >= _EXACT``."""

_CHUNK = 32
"""Buckets summed per step (in C) when a percentile's rank is searched."""

_Q_SCALE = 1_000_000
"""Percentiles are resolved to 1e-6 % (``q`` is rounded to this many parts)."""
_Q_FULL = 100 * _Q_SCALE


def bucket_value(key: int) -> int:
    """The representative (midpoint) value of bucket ``key``."""
    if key < 0:
        return -bucket_value(-key)
    if key < _EXACT:
        return key
    e = (key >> _SUB_BITS) - 1
    return ((key - (e << _SUB_BITS)) << e) + (1 << (e - 1))


def key_and_upper(value: int) -> tuple[int, int]:
    """The bucket key of ``value`` and the smallest value above its bucket."""
    if value >= 0:
        if value < _EXACT:
            return value, value + 1
        e = value.bit_length() - _SHIFT
        top = value >> e
        return (e << _SUB_BITS) + top, (top + 1) << e
    a = -value
    if a < _EXACT:
        return value, value + 1
    e = a.bit_length() - _SHIFT
    top = a >> e
    return -((e << _SUB_BITS) + top), 1 - (top << e)


def bucket_of(value: int) -> int:
    """The bucket index of ``value`` (what ``Histogram.record`` counts it under)."""
    return key_and_upper(value)[0]


MIN_BUCKET = bucket_of(-(1 << 63))
"""The bucket index of the smallest int64 value (-3712)."""
MAX_BUCKET = bucket_of((1 << 63) - 1)
"""The bucket index of the largest int64 value (3711)."""


def encode_buckets(buckets: Iterable[tuple[int, int]]) -> list[int]:
    """Sparse bucket counts, in bucket order, as one compact list of ints.

    The first item is the first bucket's index; then each bucket's count (> 0), in
    order, a negative ``-k`` standing for ``k`` empty buckets skipped between two
    counted ones: ``[(5, 2), (6, 1), (9, 4)]`` is ``[5, 2, 1, -2, 4]``. Adjacent buckets
    (the body of a distribution) cost a count each; ``[]`` is no value.
    """
    out: list[int] = []
    append = out.append
    following = None
    for key, n in buckets:
        if following is None:
            append(key)
        elif key != following:
            append(following - key)
        append(n)
        following = key + 1
    return out


def add_buckets(into: defaultdict[int, int], encoded: list[int]) -> tuple[int, int, int]:
    """Add ``encode_buckets``'s list to the bucket counts ``into``; returns ``(values
    added, first bucket, last bucket)``.

    The items are not type-checked here (the caller validates them): a count must be
    ``> 0`` and a skip ``< 0``; 0 raises ``ValueError``, and so does a list of no count
    or ending in a skip (``into`` is then unchanged). One pass, no list or dict of its
    own (a log holds a window's list per task and window): ``into`` is a
    ``defaultdict(int)``, twice as fast here as ``get`` on a dict.
    """
    if len(encoded) < 2:
        raise ValueError("no count")
    if encoded[-1] < 0:
        raise ValueError("no count after the last skip")
    if 0 in encoded[1:]:
        raise ValueError("a bucket count of 0")
    first = key = encoded[0]
    total = 0
    for n in encoded[1:]:
        if n > 0:
            into[key] += n
            total += n
            key += 1
        else:
            key -= n
    return total, first, key - 1


def decode_buckets(encoded: list[int]) -> tuple[dict[int, int], int, int]:
    """``encode_buckets``'s list back as ``(bucket counts, first bucket, last bucket)``
    (``ValueError`` as ``add_buckets``)."""
    counts: defaultdict[int, int] = defaultdict(int)
    _, first, last = add_buckets(counts, encoded)
    return dict(counts), first, last


class BucketRangeError(ValueError):
    """An ``encode_buckets`` list reaching past the buckets of int64 values."""

    def __init__(self, first: int, last: int) -> None:
        super().__init__(f"buckets {first}..{last} lie outside {MIN_BUCKET}..{MAX_BUCKET}")
        self.first, self.last = first, last


class BucketSum:
    """``encode_buckets`` lists added up, bucket for bucket: what ``add_buckets`` gives,
    in a third of its time.

    The counts are a dense list over the buckets touched so far (``base`` is the first
    one's index), so a count goes to a list index (no hashing, no ``defaultdict``
    lookup), and the list's total and span come from two sums in C before the one
    Python pass. The span only grows, within ``MIN_BUCKET..MAX_BUCKET``: at most
    7 424 entries, 58 KiB, per sum, and about 1 000 for a lateness from 1 us to 10 ms.
    """

    __slots__ = ("base", "counts")

    def __init__(self) -> None:
        self.base = 0
        self.counts: list[int] = []
        """Count of bucket ``base + i`` at ``i`` (0 for an empty bucket)."""

    def __bool__(self) -> bool:
        return any(self.counts)  # a span is only made for a list with counts > 0

    def _span(self, first: int, last: int) -> list[int]:
        """Grow the dense range to cover ``first..last``; the counts list."""
        counts = self.counts
        if not counts:
            self.base = first
            counts += [0] * (last - first + 1)
            return counts
        if first < self.base:
            counts[:0] = [0] * (self.base - first)
            self.base = first
        end = self.base + len(counts)
        if last >= end:
            counts += [0] * (last - end + 1)
        return counts

    def add(self, encoded: list[int]) -> tuple[int, int, int]:
        """Add ``encode_buckets``'s list; returns ``(values added, first bucket, last
        bucket)``, as ``add_buckets``.

        Items are not type-checked. ``ValueError`` (nothing added) as ``add_buckets``,
        and ``BucketRangeError`` for a bucket outside ``MIN_BUCKET..MAX_BUCKET``.
        """
        if len(encoded) < 2:
            raise ValueError("no count")
        rest = encoded[1:]
        if rest[-1] < 0:
            raise ValueError("no count after the last skip")
        if 0 in rest:
            raise ValueError("a bucket count of 0")
        first = encoded[0]
        plain = sum(rest)  # counts - skipped
        both = sum(map(abs, rest))  # counts + skipped
        # The last bucket, plus one per skip item: within the span, and exact without skips.
        upper = first + len(rest) - 1 + ((both - plain) >> 1)
        if first < MIN_BUCKET or upper > MAX_BUCKET:  # rare: the exact span first
            _, first, upper = add_buckets(defaultdict(int), encoded)
            if first < MIN_BUCKET or upper > MAX_BUCKET:
                raise BucketRangeError(first, upper)
        counts = self._span(first, upper)
        key = first - self.base
        for n in rest:
            if n > 0:
                counts[key] += n
                key += 1
            else:
                key -= n
        return (both + plain) >> 1, first, self.base + key - 1

    def merge(self, other: BucketSum) -> None:
        """Add ``other``'s counts to ours."""
        if not other.counts:
            return
        counts = self._span(other.base, other.base + len(other.counts) - 1)
        at = other.base - self.base
        end = at + len(other.counts)
        counts[at:end] = map(add, counts[at:end], other.counts)

    def as_dict(self) -> dict[int, int]:
        """The non-empty buckets' counts, ``{bucket: count}`` in bucket order (what
        ``add_buckets`` fills in)."""
        counts = self.counts
        keys = range(self.base, self.base + len(counts))
        return dict(compress(zip(keys, counts, strict=True), counts))


def _rank(q_scaled: int, count: int) -> int:
    """Nearest rank (1-based) of the ``q_scaled / _Q_FULL`` quantile among ``count``."""
    return max(1, -(-q_scaled * count // _Q_FULL))


def _scale_q(q: float) -> int:
    """``q`` in [0, 100] as an int in [0, _Q_FULL]; ``ValueError`` outside (or NaN)."""
    if not 0 <= q <= 100:
        raise ValueError(f"`q` must be in [0, 100] (got {q!r})")
    return round(q * _Q_SCALE)


_EMPTY_MESSAGE = "histogram is empty (check `count`, or use `summary()`)"


class Histogram:
    """Log-linear histogram of signed integer values (ns), <= 0.78 % relative error.

    ``record`` is the hot path: constant time, no container or object of
    ours allocated per value (CPython still boxes the new count and total
    once they pass 256). ``min``, ``max``, ``mean()`` and ``percentile()`` raise
    ``ValueError`` on an empty histogram; ``summary()`` never does.
    """

    SUB_BITS: ClassVar[int] = _SUB_BITS
    """log2 of the sub-buckets each power-of-two range is split into."""
    MAX_RELATIVE_ERROR: ClassVar[float] = 1 / (1 << (_SUB_BITS + 1))
    """Bound on ``|percentile - exact| / |exact|`` for any ``q`` (1/128)."""

    __slots__ = ("_counts", "_max", "_min", "_order", "_summary", "_total")

    def __init__(self) -> None:
        self._counts: dict[int, int] = {}
        self._order: tuple[list[int], Any] | None = None  # sorted keys, their itemgetter
        self._summary: Summary | None = None  # the last summary(), until a value comes in
        self._total = 0
        self._min = 0
        self._max = 0

    def __repr__(self) -> str:
        if not self._counts:
            return "<Histogram count=0>"
        return (
            f"<Histogram count={self.count} min={self._min} max={self._max} "
            f"buckets={len(self._counts)}>"
        )

    def record(self, value: int) -> None:
        """Count one value (an int, ns); not type-checked, for speed."""
        if value >= 0:
            if value < _EXACT:
                key = value
            else:
                e = value.bit_length() - _SHIFT
                key = (e << _SUB_BITS) + (value >> e)
        else:
            a = -value
            if a < _EXACT:
                key = value
            else:
                e = a.bit_length() - _SHIFT
                key = -((e << _SUB_BITS) + (a >> e))
        # No separate counter: an empty dict means "no value yet", and
        # ``count`` is summed on demand (saves ~10 % of this method).
        counts = self._counts
        if counts:
            if value < self._min:
                self._min = value
            elif value > self._max:
                self._max = value
        else:
            self._min = self._max = value
        counts[key] = counts.get(key, 0) + 1
        self._total += value
        self._summary = None

    def record_many(self, values: Iterable[int]) -> tuple[int, int, int] | None:
        """Count many values at once: the same result as ``record`` on each, cheaper.

        The batch is sorted (in C) and each touched bucket is counted with one
        bisect, so the Python-level work is per bucket, not per value. Returns
        the batch's ``(min, max, sum)`` (``None`` if it is empty), which come
        for free here and which a caller summing the same values would redo.
        """
        ordered = sorted(values)
        n = len(ordered)
        if not n:
            return None
        self._summary = None
        counts = self._counts
        first, last = ordered[0], ordered[-1]
        if counts:
            if first < self._min:
                self._min = first
            if last > self._max:
                self._max = last
        else:
            self._min, self._max = first, last
        total = sum(ordered)
        self._total += total
        get = counts.get
        i = 0
        while i < n:
            value = ordered[i]
            if value >= _EXACT:  # key_and_upper, inlined for the common cases
                e = value.bit_length() - _SHIFT
                top = value >> e
                key, upper = (e << _SUB_BITS) + top, (top + 1) << e
            elif value >= 0:  # a bucket of its own
                key, upper = value, value + 1
            else:
                key, upper = key_and_upper(value)
            j = bisect_left(ordered, upper, i) if last >= upper else n
            counts[key] = get(key, 0) + j - i
            i = j
        return first, last, total

    def state(self) -> tuple[dict[int, int], int, int, int]:
        """``(bucket counts, exact sum, min, max)``, copied: what ``from_state`` rebuilds."""
        return dict(self._counts), self._total, self._min, self._max

    @classmethod
    def from_state(cls, state: tuple[dict[int, int], int, int, int]) -> Histogram:
        """The histogram of ``state()`` (the counts are taken, not copied)."""
        h = cls()
        h._counts, h._total, h._min, h._max = state
        return h

    def counts(self) -> dict[int, int]:
        """A copy of the bucket counts, to measure a later interval with ``percentile_since``."""
        return dict(self._counts)

    def counts_since(self, earlier: dict[int, int]) -> list[tuple[int, int]]:
        """``(bucket, count)`` of the values recorded since ``earlier = self.counts()``,
        the non-empty buckets in order (what ``encode_buckets`` writes)."""
        if not earlier:
            return sorted(self._counts.items())
        get = earlier.get
        counts = self._counts.items()
        return sorted((key, n - get(key, 0)) for key, n in counts if n != get(key, 0))

    def percentile_since(
        self, earlier: dict[int, int], q: float, delta: list[tuple[int, int]] | None = None
    ) -> int:
        """The ``q`` percentile of the values recorded since ``earlier = self.counts()``
        (``delta``: their ``counts_since(earlier)``, if already taken).

        Bucket resolution (the bucket's representative value), not clamped: the
        caller knows the interval's exact min and max.
        """
        if delta is None:
            delta = self.counts_since(earlier)
        total = sum(n for _, n in delta)
        if not total:
            raise ValueError(_EMPTY_MESSAGE)
        rank = _rank(_scale_q(q), total)
        seen = 0
        for key, n in delta:
            seen += n
            if seen >= rank:
                return bucket_value(key)
        return bucket_value(delta[-1][0])  # pragma: no cover - rank <= total

    @property
    def count(self) -> int:
        """Number of recorded values (summed over the buckets: O(buckets))."""
        return sum(self._counts.values())

    @property
    def total(self) -> int:
        """Exact sum of the recorded values (ns)."""
        return self._total

    @property
    def min(self) -> int:
        """Exact smallest recorded value (ns); ``ValueError`` if empty."""
        if not self._counts:
            raise ValueError(_EMPTY_MESSAGE)
        return self._min

    @property
    def max(self) -> int:
        """Exact largest recorded value (ns); ``ValueError`` if empty."""
        if not self._counts:
            raise ValueError(_EMPTY_MESSAGE)
        return self._max

    @property
    def bucket_count(self) -> int:
        """Number of non-empty buckets (the size of the sparse count map)."""
        return len(self._counts)

    def mean(self) -> float:
        """Arithmetic mean (ns), correctly rounded from the exact sum; ``ValueError`` if empty."""
        if not self._counts:
            raise ValueError(_EMPTY_MESSAGE)
        return self._total / self.count

    def percentile(self, q: float) -> int:
        """Nearest-rank ``q``-th percentile (ns), ``q`` in [0, 100].

        ``q = 0`` is the exact min, ``q = 100`` the exact max; otherwise the
        bucket midpoint of the ranked value, clamped into ``[min, max]``.
        ``ValueError`` if ``q`` is out of range or the histogram is empty.
        """
        scaled = _scale_q(q)
        if not self._counts:
            raise ValueError(_EMPTY_MESSAGE)
        return self._at_ranks(lambda n: [_rank(scaled, n)])[1][0]

    def _at_ranks(self, ranks_of: Callable[[int], list[int]]) -> tuple[int, list[int]]:
        """The count ``n`` and the values at the 1-based ranks ``ranks_of(n)`` (ascending).

        Exact at ranks 1 and n. The buckets' order is kept between calls (buckets
        are only ever added, so it is stale exactly when their number changed);
        their counts are read in that order in one C call and summed in chunks of
        ``_CHUNK`` in C (which gives ``n`` too: one pass over the buckets, which
        are cold in the CPU's caches between snapshots), and only the chunk
        holding a rank is walked in Python.
        """
        lo, hi = self._min, self._max
        counts = self._counts
        order = self._order
        if order is None or len(order[0]) != len(counts):
            keys = sorted(counts)
            order = (keys, itemgetter(*keys))
            self._order = order
        keys, read = order
        values: tuple[int, ...] = read(counts) if len(keys) > 1 else (counts[keys[0]],)
        ends = list(accumulate(sum(values[i : i + _CHUNK]) for i in range(0, len(values), _CHUNK)))
        n = ends[-1]
        out: list[int] = []
        for rank in ranks_of(n):
            if rank == 1:
                out.append(lo)
            elif rank == n:
                out.append(hi)
            else:
                chunk = bisect_left(ends, rank)
                seen = ends[chunk - 1] if chunk else 0
                i = chunk * _CHUNK
                seen += values[i]
                while seen < rank:
                    i += 1
                    seen += values[i]
                out.append(min(max(bucket_value(keys[i]), lo), hi))
        return n, out

    def reset(self) -> None:
        """Forget every value (and release the buckets)."""
        self._counts.clear()
        self._order = self._summary = None
        self._total = 0
        self._min = 0
        self._max = 0

    def merge(self, other: Histogram) -> None:
        """Add ``other``'s values to this histogram, as if recorded here too."""
        if not other._counts:
            return
        self._summary = None
        counts = self._counts
        if counts:
            self._min = min(self._min, other._min)
            self._max = max(self._max, other._max)
        else:
            self._min, self._max = other._min, other._max
        for key, c in list(other._counts.items()):
            counts[key] = counts.get(key, 0) + c
        self._total += other._total

    def summary(self) -> Summary:
        """Frozen snapshot: count, exact min/max/mean, p50/p90/p99/p99.9 (all 0 if empty).

        Kept until the next value comes in: asking again costs nothing (a paused
        or slow task's statistics are snapshotted as often as a busy one's).
        """
        if self._summary is not None:
            return self._summary
        if not self._counts:
            return Summary.empty()
        n, (p50, p90, p99, p999) = self._at_ranks(
            lambda n: [
                max(1, -(-n * k // d)) for k, d in ((1, 2), (9, 10), (99, 100), (999, 1000))
            ]
        )
        self._summary = Summary(
            count=n,
            min_ns=self._min,
            max_ns=self._max,
            mean_ns=(2 * self._total + n) // (2 * n),
            p50_ns=p50,
            p90_ns=p90,
            p99_ns=p99,
            p999_ns=p999,
        )
        return self._summary


@dataclass(frozen=True, slots=True)
class Summary:
    """Distribution of one measured quantity (ns); every field 0 when ``count == 0``.

    Percentiles are nearest-rank, within 0.78 % of the exact value (see
    ``Histogram``); ``min_ns`` and ``max_ns`` are exact.
    """

    count: int
    """Number of values (dimensionless)."""
    min_ns: int
    """Smallest value, ns, exact."""
    max_ns: int
    """Largest value, ns, exact."""
    mean_ns: int
    """Mean, ns, exact sum / count rounded half up to an int."""
    p50_ns: int
    """Median, ns."""
    p90_ns: int
    """90th percentile, ns."""
    p99_ns: int
    """99th percentile, ns."""
    p999_ns: int
    """99.9th percentile, ns."""

    @classmethod
    def empty(cls) -> Summary:
        """The summary of no values: every field 0."""
        return _EMPTY_SUMMARY

    def to_dict(self) -> dict[str, int]:
        """The fields as a plain ``{name: int}`` dict (JSON-serialisable)."""
        return {
            "count": self.count,
            "min_ns": self.min_ns,
            "max_ns": self.max_ns,
            "mean_ns": self.mean_ns,
            "p50_ns": self.p50_ns,
            "p90_ns": self.p90_ns,
            "p99_ns": self.p99_ns,
            "p999_ns": self.p999_ns,
        }


_EMPTY_SUMMARY = Summary(0, 0, 0, 0, 0, 0, 0, 0)
