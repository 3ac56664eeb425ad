"""Cost of ``gridtick._record._histogram.Histogram.record`` and of a histogram's memory.

Run: ``python benchmarks/histogram_cost.py``. Compares, on realistic lateness
values (20 µs .. 2 ms), the ns per ``record()`` of gridtick's histogram with
``hdrh.histogram.HdrHistogram.record_value`` (2 significant digits, if the
``hdrhistogram`` package is installed) and with appending raw samples to a
list (the floor of any pure-Python recorder). Also reports the footprint
after 100 000 records, from ``sys.getsizeof`` of the objects and their
containers, for a realistic and a worst-case (uniform) spread.
"""

from __future__ import annotations

import ctypes
import gc
import math
import platform
import random
import sys
import time
from collections.abc import Callable
from typing import Any

from gridtick._record._histogram import Histogram

N = 100_000
REPEATS = 7
LO_NS, HI_NS = 20_000, 2_000_000


def realistic_lateness(n: int, seed: int = 1) -> list[int]:
    """Log-normal lateness around 60 µs with a tail, clipped to [20 µs, 2 ms]."""
    rng = random.Random(seed)
    return [
        min(HI_NS, max(LO_NS, int(rng.lognormvariate(math.log(60_000), 0.6)))) for _ in range(n)
    ]


def uniform_lateness(n: int, seed: int = 2) -> list[int]:
    """Lateness uniform over [20 µs, 2 ms]: every bucket of the range gets touched."""
    rng = random.Random(seed)
    return [rng.randrange(LO_NS, HI_NS) for _ in range(n)]


def ns_per_call(make: Callable[[], Callable[[int], object]], values: list[int]) -> float:
    """Best-of-REPEATS ns per call of a fresh ``make()`` recorder over ``values``."""
    best = math.inf
    for _ in range(REPEATS):
        fn = make()
        gc.disable()
        t0 = time.perf_counter_ns()
        for v in values:
            fn(v)
        elapsed = time.perf_counter_ns() - t0
        gc.enable()
        best = min(best, elapsed / len(values))
    return best


def raw_appender() -> Callable[[int], None]:
    """``append`` of a fresh list of raw samples."""
    samples: list[int] = []
    return samples.append


def _noop(value: int) -> None:
    """The loop-and-call overhead every recorder pays."""


def int_size(i: int) -> int:
    """Bytes of an int object, 0 for the cached small ints (-5 .. 256)."""
    return 0 if -5 <= i <= 256 else sys.getsizeof(i)


def gridtick_footprint(h: Histogram) -> tuple[int, int]:
    """(bytes, buckets) of a Histogram: object, dict, and non-cached key/count ints."""
    counts: dict[int, int] = h._counts  # the private map is what we measure
    size = sys.getsizeof(h) + sys.getsizeof(counts)
    size += sum(int_size(k) + int_size(c) for k, c in counts.items())
    size += int_size(h.total) + int_size(h.min) + int_size(h.max)
    return size, len(counts)


def hdrh_footprint(h: Any) -> tuple[int, int]:
    """(bytes, counters) of an HdrHistogram: object, its __dict__, the ctypes counts array."""
    return (
        sys.getsizeof(h) + sys.getsizeof(vars(h)) + ctypes.sizeof(h.counts),
        len(h.counts),
    )


def main() -> None:
    """Measure and print the table."""
    try:
        from hdrh.histogram import (  # type: ignore[import-untyped]  # optional, has no stubs
            HdrHistogram,
        )
    except ImportError:  # the comparison is optional
        HdrHistogram = None

    real = realistic_lateness(N)
    uniform = uniform_lateness(N)
    print(
        f"Python {platform.python_version()} on {platform.machine()}, "
        f"{N} values, best of {REPEATS}"
    )
    print()

    overhead = ns_per_call(lambda: _noop, real)
    # (name, ns per call, is a Python-level function so "net of loop" applies)
    rows: list[tuple[str, float, bool]] = [
        ("gridtick Histogram.record", ns_per_call(lambda: Histogram().record, real), True),
        ("list.append (raw samples, C method)", ns_per_call(raw_appender, real), False),
    ]
    if HdrHistogram is not None:
        rows.insert(
            1,
            (
                "hdrh HdrHistogram.record_value (2 digits)",
                ns_per_call(lambda: HdrHistogram(1, 3600 * 10**9, 2).record_value, real),
                True,
            ),
        )
    else:
        print("(hdrhistogram not installed: `pip install hdrhistogram` to compare)")
    print(f"{'recorder':44} {'ns/call':>8} {'net of loop':>12}")
    for name, ns, python_level in rows:
        net = f"{ns - overhead:12.0f}" if python_level else f"{'-':>12}"
        print(f"{name:44} {ns:8.0f} {net}")
    print(f"{'(loop + call of a no-op function)':44} {overhead:8.0f}")
    print()

    print(f"{'footprint after 100 000 records':44} {'bytes':>8} {'buckets':>8}")
    for label, values in (("realistic", real), ("uniform 20us..2ms", uniform)):
        h = Histogram()
        for v in values:
            h.record(v)
        size, buckets = gridtick_footprint(h)
        print(f"{'gridtick Histogram, ' + label:44} {size:8d} {buckets:8d}")
    if HdrHistogram is not None:
        hh = HdrHistogram(1, 3600 * 10**9, 2)
        for v in real:
            hh.record_value(v)
        size, buckets = hdrh_footprint(hh)
        print(f"{'hdrh HdrHistogram (dense, any data)':44} {size:8d} {buckets:8d}")
    raw: list[int] = list(real)
    raw_size = sys.getsizeof(raw) + sum(int_size(v) for v in raw)
    print(f"{'list of raw samples':44} {raw_size:8d} {'-':>8}")
    print()

    h = Histogram()
    for v in real:
        h.record(v)
    t0 = time.perf_counter_ns()
    for _ in range(100):
        h.summary()
    summary_us = (time.perf_counter_ns() - t0) / 100 / 1000
    s = h.summary()
    print(f"summary() on the realistic histogram: {summary_us:.0f} us per call")
    exact = sorted(real)
    for name, got, (k, d) in (
        ("p50", s.p50_ns, (1, 2)),
        ("p99", s.p99_ns, (99, 100)),
        ("p999", s.p999_ns, (999, 1000)),
    ):
        ref = exact[max(1, -(-k * N // d)) - 1]  # nearest rank, exact integer ceil
        print(f"  {name}: {got} ns (exact {ref}, error {100 * (got - ref) / ref:+.2f} %)")


if __name__ == "__main__":
    main()
