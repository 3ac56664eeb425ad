"""Cost of the drift interval (``gridtick._record._drift``): per fold and per ``stats()``.

Run: ``python benchmarks/drift_cost.py``. The interval's block medians are fed
in the fold (batched, off the hot path: ``push`` is unchanged) and the Theil-Sen
fit runs at query time (``stats()``, ``cycle_window``), cached until new runs
come in. Reports, as medians over interleaved rounds (with the spread):

- fold: ns per value of what a fold does with each lateness batch (histogram,
  least squares) and of what the block medians add, for batches of 64 (a fold
  after a phase) and 1 024 (a histogram batch), at a short and a long segment;
- query: µs per uncached ``MedianBlocks.robust()`` (the Theil-Sen fit over at
  most 48 block medians) at several segment lengths, and per whole
  ``TaskTelemetry.stats()`` (first query after new runs) with the interval and
  with it stubbed out;
- memory: entries kept per segment, whatever its length.
"""

from __future__ import annotations

import math
import random
import statistics
import time
from collections.abc import Callable

from gridtick._record import _telemetry
from gridtick._record._drift import MedianBlocks
from gridtick._record._histogram import Histogram
from gridtick._record._stats import LinearFit
from gridtick._record._telemetry import TaskTelemetry

ROUNDS = 7
real_ci = vars(_telemetry)["drift_ci"]


def no_ci(slope: float, blocks: MedianBlocks | None) -> float | None:
    """The interval stubbed out: what ``stats()`` cost before it."""
    return None


def lateness(n: int, seed: int = 1) -> list[int]:
    """Log-normal lateness around 60 µs (the shape measured on the reference VM)."""
    rng = random.Random(seed)
    return [int(rng.lognormvariate(math.log(60_000), 0.6)) for _ in range(n)]


def timed(fn: Callable[[], object]) -> int:
    t0 = time.perf_counter_ns()
    fn()
    return time.perf_counter_ns() - t0


def fold_costs(batch: int, before: int, batches: int = 200) -> dict[str, list[float]]:
    """ns per value, per round: the existing fold work vs the block medians, interleaved."""
    values = lateness(before + batch * batches)
    out: dict[str, list[float]] = {"histogram + least squares": [], "block medians": []}
    for _ in range(ROUNDS):
        hist, fit, blocks = Histogram(), LinearFit(), MedianBlocks()
        hist.record_many(values[:before])
        fit.add_run(0, values[:before])
        blocks.add_run(0, values[:before])
        old = new = 0
        for k in range(batches):
            x0 = before + k * batch
            chunk = values[x0 : x0 + batch]

            t0 = time.perf_counter_ns()
            _, _, total = hist.record_many(chunk) or (0, 0, 0)
            fit.add_run(x0, chunk, total)
            t1 = time.perf_counter_ns()
            blocks.add_run(x0, chunk)
            t2 = time.perf_counter_ns()
            old += t1 - t0
            new += t2 - t1
        out["histogram + least squares"].append(old / (batch * batches))
        out["block medians"].append(new / (batch * batches))
    return out


def query_cost(n: int) -> list[float]:
    """µs per uncached ``robust()`` of a segment of ``n`` runs, per round."""
    blocks = MedianBlocks()
    blocks.add_run(0, lateness(n))
    out = []
    for _ in range(ROUNDS):
        reps = 20
        t = 0
        for _ in range(reps):
            blocks._cache = None  # as after new runs
            t += timed(blocks.robust)
        out.append(t / reps / 1000)
    return out


def stats_cost(n: int) -> dict[str, list[float]]:
    """µs per ``TaskTelemetry.stats()`` right after one more run (so never cached), with the
    interval and with it stubbed out, in interleaved rounds."""
    tel = TaskTelemetry("t", 1_000_000)
    values = lateness(n + 1000)
    tel.record(values[0], values[0] + 1000, 0, values[0], 0, False, False)
    for i, v in enumerate(values[1:n], 1):
        tel.push(i * 1_000_000 + v, i * 1_000_000 + v + 1000)
    out: dict[str, list[float]] = {"with the interval": [], "interval stubbed out": []}
    i = n
    for _ in range(ROUNDS):
        for label in out:
            vars(_telemetry)["drift_ci"] = real_ci if label == "with the interval" else no_ci
            t = 0
            for _ in range(20):
                start = i * 1_000_000 + values[i]
                tel.push(start, start + 1000)
                i += 1
                t += timed(tel.stats)
            out[label].append(t / 20 / 1000)
    vars(_telemetry)["drift_ci"] = real_ci
    return out


def show(label: str, samples: list[float], unit: str) -> None:
    med = statistics.median(samples)
    print(f"  {label:<62} {med:9.2f} {unit}  (min {min(samples):.2f}, max {max(samples):.2f})")


def main() -> None:
    print(f"median of {ROUNDS} rounds (min, max)")
    for batch in (64, 1024):
        for before in (0, 100_000):
            print(f"fold, batches of {batch}, segment from {before} runs:")
            for label, samples in fold_costs(batch, before).items():
                show(label, samples, "ns/value")
    print("query:")
    for n in (20, 48, 49, 1_000, 100_000, 1_000_000):
        show(f"robust() uncached, {n:,} runs", query_cost(n), "µs")
    for n in (1_000, 100_000):
        for label, samples in stats_cost(n).items():
            show(f"TaskTelemetry.stats(), {n:,} runs, {label}", samples, "µs")
    print("memory (entries kept per segment):")
    for n in (48, 1_000, 100_000, 1_000_000):
        blocks = MedianBlocks()
        blocks.add_run(12_345, lateness(n))
        print(f"  {n:>9,} runs: {len(blocks.state()[3])} entries, level {blocks.state()[2]}")


if __name__ == "__main__":
    main()
