"""What a metrics scrape costs the grid: 100 tasks, a 1 kHz task, scraped 5 times a second.

Run: ``python benchmarks/metrics_scrape.py`` (``--rounds``, ``--seconds``, ``--variants``).
A/B of two source trees: ``--trees old=/path/to/old/src,new=src`` runs every round in
a fresh interpreter with that tree first on ``PYTHONPATH``, interleaved tree by tree
and variant by variant.

One scheduler per round on the standard asyncio loop of the main thread (the
shared-loop set-up of ``examples/service.py``): a 1 kHz task ``fast`` and 99
tasks at 10/20/50/100 ms, trivial bodies. A second thread scrapes every 200 ms
in one of these ways, and the rounds of all variants are interleaved (ABCABC…)
so the machine's slow changes hit them alike:

- ``none``: no scrape (the reference);
- ``render``: ``PrometheusCollector.render()`` (the cheap renderer; snapshot on the
  loop in 200 µs slices, text made in the scraping thread with the switch interval
  shortened to 200 µs while it runs);
- ``render-50us``: as ``render`` with a 50 µs switch interval;
- ``render-nogate``: as ``render`` without ``GRID_GATE`` (the scraping thread does not
  step aside before the grid's wakes);
- ``render-fine``: as ``render`` with 100 µs slices;
- ``render-5ms``: as ``render`` with the default 5 ms switch interval;
- ``<variant>-si<N>``: as ``<variant>`` with an N µs switch interval while scraping
  (``registry-si200``);
- ``<variant>-nopoll``: as ``<variant>`` without the gate's wait, after a wake, for the
  loop to start that wake's runs (``GATE_LONGEST_NS = 0``);
- ``registry``: ``prometheus_client.generate_latest`` over a registry holding the
  collector (the registry path: ``collect()``, its gated sample lists);
- ``registry-nogate``: as ``registry`` without ``GRID_GATE`` (its samples formatted
  without stepping aside for the grid);
- ``registry-gc``: as ``registry`` without ``GC_PAUSE`` (automatic garbage collection
  left on while its thousands of samples are alive);
- ``registry-coarse``: as ``registry`` with 6 bounds (``buckets=``, 1-10-100… from
  10 µs to 1 s) instead of the default 19: what the bucket count costs;
- ``http-registry``: ``prometheus_client.start_http_server`` over a registry holding
  the collector (``register()``, the "script" set-up), scraped over loopback by a
  client in another process with the request headers the Prometheus server sends
  (OpenMetrics preferred, gzip);
- ``http-gridtick``: ``gridtick.export.start_http_server(sched, port)`` (``render()``),
  the same client.

Per variant: median and spread (min..max over rounds) of ``fast``'s p99
lateness and skipped slots per round. Then the cost of one collection of the
100 tasks: wall time of ``render()`` and of ``generate_latest``, the slices the
snapshot took on the loop and the longest one, and the longest time a probe
thread (sleeping 0.5 ms in a loop) waited beyond its sleep while collections ran,
i.e. the longest the interpreter lock (or the CPU) was away from another thread.
Wall-clock figures include the host's preemptions; the CPU figures
(``time.thread_time_ns``) are the work itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import structlog
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client import start_http_server as prometheus_http_server

import gridtick
from gridtick.export import PrometheusCollector, instrument_otel
from gridtick.export import _prometheus as prom_module
from gridtick.export import _snapshot as snapshot_module

SCRAPE_EVERY_S = 0.2
PERIODS_MS = (10, 20, 50, 100)
COARSE_BUCKETS_S = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)

# The scraping client of the http-* variants, in a process of its own (as Prometheus is):
# the headers Prometheus 2.x sends, one GET every SCRAPE_EVERY_S until killed.
CLIENT = """
import sys, time, urllib.request
url, every = sys.argv[1], float(sys.argv[2])
opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
headers = {
    "Accept": "application/openmetrics-text;version=1.0.0,application/openmetrics-text;"
    "version=0.0.1;q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1",
    "Accept-Encoding": "gzip",
}
while True:
    time.sleep(every)
    with opener.open(urllib.request.Request(url, headers=headers), timeout=30) as r:
        r.read()
"""


def build(name: str) -> gridtick.Scheduler:
    sched = gridtick.Scheduler(name=name)
    sched.add_cyclic(lambda: None, period=0.001, name="fast")
    for i in range(99):
        period = PERIODS_MS[i % len(PERIODS_MS)] / 1000
        sched.add_cyclic(lambda: None, period=period, name=f"t{i:02d}", group=f"g{i % 4}")
    return sched


def scraper(
    variant: str, collector: PrometheusCollector, stop: threading.Event
) -> Callable[[], None]:
    registry = CollectorRegistry()
    if variant.startswith("registry"):
        collector.register(registry)

    def run() -> None:
        while not stop.wait(SCRAPE_EVERY_S):
            if variant.startswith("registry"):
                generate_latest(registry)
            else:
                collector.render()

    return run


def serve(variant: str, sched: gridtick.Scheduler) -> tuple[Any, subprocess.Popen[bytes]]:
    """An http-* variant's server (port 0) and its scraping client process."""
    if variant == "http-registry":
        registry = CollectorRegistry()
        PrometheusCollector(sched).register(registry)
        server, _ = prometheus_http_server(0, addr="127.0.0.1", registry=registry)
    else:
        from gridtick.export import start_http_server  # newer than the --trees A/B's old trees

        server, _ = start_http_server(sched, 0)
    url = f"http://127.0.0.1:{server.server_address[1]}/metrics"
    client = subprocess.Popen(
        [sys.executable, "-c", CLIENT, url, str(SCRAPE_EVERY_S)], stderr=subprocess.DEVNULL
    )
    return server, client


async def one_round(variant: str, seconds: float) -> tuple[int, int]:
    """``fast``'s p99 lateness (ns) and skipped slots over one round of ``variant``."""
    sched = build(f"bench-{variant}")
    coarse = variant == "registry-coarse"
    collector = PrometheusCollector(sched, buckets=COARSE_BUCKETS_S if coarse else None)
    stop = threading.Event()
    thread = None
    served: tuple[Any, subprocess.Popen[bytes]] | None = None
    saved = (prom_module.SCRAPE_SWITCH_INTERVAL, snapshot_module.SLICE_BUDGET_NS)
    gate = getattr(prom_module, "GRID_GATE", None)
    if variant == "registry-gc":
        prom_module.GC_PAUSE = False  # type: ignore[attr-defined,unused-ignore]
    if variant in ("render-nogate", "registry-nogate"):
        prom_module.GRID_GATE = False  # type: ignore[attr-defined,unused-ignore]
    if variant == "render-5ms":
        prom_module.SCRAPE_SWITCH_INTERVAL = None
    elif variant == "render-50us":
        prom_module.SCRAPE_SWITCH_INTERVAL = 50e-6
    if variant.endswith("-nopoll"):  # the gate's wait for the wake's runs left out
        snapshot_module.GATE_LONGEST_NS = 0  # type: ignore[attr-defined,unused-ignore]
        variant = variant.removesuffix("-nopoll")
    if "-si" in variant:  # e.g. registry-si200: a 200 µs switch interval while scraping
        prom_module.SCRAPE_SWITCH_INTERVAL = int(variant.rsplit("-si", 1)[1]) * 1e-6
    elif variant == "render-fine":
        snapshot_module.SLICE_BUDGET_NS = 100_000
    try:
        async with sched:
            if variant.startswith("http-"):
                served = serve(variant, sched)
            elif variant != "none":
                thread = threading.Thread(target=scraper(variant, collector, stop), daemon=True)
                thread.start()
            await asyncio.sleep(seconds)
            stop.set()
            if thread is not None:
                await asyncio.to_thread(thread.join)
            if served is not None:
                server, client = served
                client.kill()
                client.wait()
                await asyncio.to_thread(server.shutdown)
                server.server_close()
    finally:
        prom_module.SCRAPE_SWITCH_INTERVAL, snapshot_module.SLICE_BUDGET_NS = saved
        if hasattr(snapshot_module, "GATE_LONGEST_NS"):
            snapshot_module.GATE_LONGEST_NS = 2_000_000  # type: ignore[attr-defined,unused-ignore]
        if gate is not None:
            prom_module.GRID_GATE = gate  # type: ignore[attr-defined,unused-ignore]
        if hasattr(prom_module, "GC_PAUSE"):
            prom_module.GC_PAUSE = True  # type: ignore[attr-defined,unused-ignore]
    fast = sched.stats()["fast"]
    return fast.lateness.p99_ns, fast.skipped_slots


class Probe:
    """A thread that sleeps 0.5 ms in a loop and keeps its longest overshoot."""

    def __init__(self) -> None:
        self.longest_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.perf_counter_ns()
            time.sleep(0.0005)
            self.longest_ns = max(self.longest_ns, time.perf_counter_ns() - t0 - 500_000)

    def __enter__(self) -> Probe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class ApiOnly:
    """A meter provider seen through the API only: instrument_otel feeds its histograms."""

    def __init__(self, provider: Any) -> None:
        self.get_meter = provider.get_meter


async def otel_cost(sched: gridtick.Scheduler, producer: bool) -> tuple[float, float]:
    """instrument_otel + InMemoryMetricReader: ms per collection, µs per run-value."""
    from opentelemetry.sdk.metrics import MeterProvider
    from opentelemetry.sdk.metrics.export import InMemoryMetricReader

    reader = InMemoryMetricReader()
    provider = MeterProvider(metric_readers=[reader])
    instrument_otel(sched, meter_provider=provider if producer else ApiOnly(provider))

    def runs() -> int:
        return sum(s.cycles for s in sched.stats().values())

    await asyncio.to_thread(reader.get_metrics_data)  # everything so far: fed once
    last = runs()
    took, per_value = [], []
    for _ in range(5):
        await asyncio.sleep(0.2)
        t0 = time.perf_counter_ns()
        await asyncio.to_thread(reader.get_metrics_data)
        ns = time.perf_counter_ns() - t0
        now = runs()
        # about 3 values per run (lateness, jitter, execution time) since the last one
        took.append(ns / 1e6)
        per_value.append(ns / 1e3 / max(3 * (now - last), 1))
        last = now
    return statistics.median(took), statistics.median(per_value)


async def collection_cost(times: int) -> dict[str, float]:
    """One collection of 100 tasks, ``times`` over: medians, and the longest holds."""
    sched = build("cost")
    collector = PrometheusCollector(sched)
    registry = CollectorRegistry()
    collector.register(registry)
    render_ms, render_cpu_ms, registry_ms = [], [], []
    slices, longest_slice, longest_cpu = [], [], []
    idle_probe = busy_probe = 0
    async with sched:
        await asyncio.sleep(1.0)  # histograms filled

        def measure() -> tuple[int, int]:
            with Probe() as idle:
                time.sleep(0.5)
            with Probe() as busy:
                for _ in range(times):
                    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                    collector.render()
                    render_ms.append((time.perf_counter_ns() - t0) / 1e6)
                    render_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
                    snap = collector.last_snapshot
                    assert snap is not None
                    slices.append(snap.slices)
                    longest_slice.append(snap.longest_slice_ns / 1e3)
                    longest_cpu.append(snap.longest_slice_cpu_ns / 1e3)
                    time.sleep(0.05)
            return idle.longest_ns, busy.longest_ns

        idle_probe, busy_probe = await asyncio.to_thread(measure)
        otel_ms, _ = await otel_cost(sched, producer=True)
        fed_ms, fed_us = await otel_cost(sched, producer=False)
        for _ in range(max(3, times // 4)):
            t0 = time.perf_counter_ns()
            await asyncio.to_thread(generate_latest, registry)
            registry_ms.append((time.perf_counter_ns() - t0) / 1e6)
    return {
        "render ms, wall (median)": statistics.median(render_ms),
        "render ms, CPU of the scraping thread (median)": statistics.median(render_cpu_ms),
        "generate_latest ms (median)": statistics.median(registry_ms),
        "snapshot slices on the loop (median)": statistics.median(slices),
        "longest slice on the loop, µs wall (median of max)": statistics.median(longest_slice),
        "longest slice on the loop, µs CPU (median of max)": statistics.median(longest_cpu),
        "OpenTelemetry collection ms, MetricProducer (median)": otel_ms,
        "OpenTelemetry collection ms, fed histograms (median)": fed_ms,
        "  the same, µs per value fed (3 per run)": fed_us,
        "probe's longest wait, idle, µs": idle_probe / 1e3,
        "probe's longest wait during renders, µs": busy_probe / 1e3,
    }


def in_tree(src: str, *args: str) -> Any:
    """This script's ``--one`` mode in a fresh interpreter with ``src`` first on the path."""
    env = {**os.environ, "PYTHONPATH": os.path.abspath(src)}
    out = subprocess.run(
        [sys.executable, __file__, *args], env=env, check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def report(results: dict[str, list[tuple[int, int]]], rounds: int, seconds: float) -> None:
    print(
        f"{len(results)} variants x {rounds} rounds of {seconds:g} s, interleaved; "
        f"scrape every {SCRAPE_EVERY_S * 1e3:.0f} ms; 100 tasks, 'fast' at 1 kHz"
    )
    print(
        f"{'variant':<22} {'p99 µs median':>14} {'p99 µs min..max':>18} {'skipped med (max)':>18}"
    )
    for v, rows in results.items():
        p99 = [p / 1e3 for p, _ in rows]
        skipped = [s for _, s in rows]
        print(
            f"{v:<22} {statistics.median(p99):>14.1f} {min(p99):>8.1f}..{max(p99):<9.1f} "
            f"{statistics.median(skipped):>10g} ({max(skipped)})"
        )
    bases = {v: rows for v, rows in results.items() if v.split(":")[-1] == "none"}
    for v, rows in bases.items():
        base = statistics.median(p / 1e3 for p, _ in rows)
        print(f"target after {v}: p99 <= 1.3 x {base:.1f} + 50 = {1.3 * base + 50:.1f} µs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds per variant")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per round")
    parser.add_argument("--variants", default="none,render,registry", help="comma-separated")
    parser.add_argument("--trees", help="A/B: label=src,label=src (a fresh process per round)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # one round of a variant, as JSON
    parser.add_argument("--cost", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-cost", action="store_true", help="skip the collection cost")
    args = parser.parse_args()
    # the skipped-slot warnings of a loaded machine would flood the terminal
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    variants = args.variants.split(",")
    if args.one:
        print(json.dumps(asyncio.run(one_round(args.one, args.seconds))))
        return
    if args.cost:
        print(json.dumps(asyncio.run(collection_cost(20))))
        return
    trees = dict(t.split("=", 1) for t in args.trees.split(",")) if args.trees else {}
    runs = [f"{label}:{v}" for label in trees for v in variants] if trees else variants
    results: dict[str, list[tuple[int, int]]] = {r: [] for r in runs}
    for r in range(args.rounds):
        for run in runs if r % 2 == 0 else reversed(runs):
            if trees:
                label, v = run.split(":", 1)
                one = ["--one", v, "--seconds", str(args.seconds)]
                results[run].append(tuple(in_tree(trees[label], *one)))  # type: ignore[arg-type]
            else:
                results[run].append(asyncio.run(one_round(run, args.seconds)))
    if args.rounds:  # --rounds 0: the collection cost only
        report(results, args.rounds, args.seconds)
    if args.no_cost:
        return
    for label, src in trees.items() or [("", "")]:
        print(f"one collection of 100 tasks{f' ({label})' if label else ''}:")
        cost = in_tree(src, "--cost") if label else asyncio.run(collection_cost(20))
        for key, value in cost.items():
            print(f"  {key:<54} {value:10.2f}")


if __name__ == "__main__":
    main()
