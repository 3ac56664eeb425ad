"""One benchmark run in a fresh process: ``python -m gridtick._cli._bench_worker``.

The parent (``gridtick bench``) starts one of these per run so that no run
inherits another's heap, caches or loop state. The worker prints exactly one
JSON object on stdout: the run's result, or ``{"error": ...}`` with exit 2.

Every mode is measured the same way: per cycle, the start (raw: the wake)
minus its point on the absolute grid ``epoch + k*period`` (task ``t0`` for
the scheduler modes), summarised here with exact nearest-rank percentiles and
the same least-squares slope. The scheduler's own ``stats()`` (lateness
anchored as SPEC §5 says) are reported beside them, under ``"stats"``.

``grid+lead`` is GRID with a precision wake (``Scheduler(lead=...)``, ``--lead``);
its spin per cycle, preempted spins and early starts come from ``wake_stats()``.
``--cpu-latency`` holds the same PM QoS request around every mode's run.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import importlib
import json
import logging
import os
import sys
import time
from array import array
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass
from typing import Any

import structlog

import gridtick

from .._exceptions import ConfigurationError
from .._record._drift import MedianBlocks, drift_ci
from .._record._stats import LinearFit
from .._wake._realtime import CpuLatency, RealtimeError, set_timer_slack_ns
from .._wake._timer import TimerFd

__all__ = ["MODES", "WorkerConfig", "WorkerError", "downsample", "main", "run_worker", "summarize"]

MODES = ("grid", "grid+lead", "legacy", "raw")
LOOPS = ("asyncio", "uvloop")


class WorkerError(Exception):
    """A run could not start for a reason the user can fix (message says how)."""


@dataclass(frozen=True, slots=True)
class WorkerConfig:
    """What one run measures."""

    mode: str
    loop: str
    period_ns: int
    duration_ns: int
    tasks: int = 1
    cpu: int | None = None
    fifo: int | None = None
    slack_ns: int | None = 1000
    """Timer slack of the dispatch thread (None: leave the kernel's); for every mode."""
    gc: str = "auto"
    """Garbage collector mode of grid/legacy runs ("auto" or "idle")."""
    series_points: int = 0
    """Downsample the lateness series to at most this many points (0 = no series)."""
    lead: str = "auto"
    """The lead of grid+lead runs: "auto" or a duration text."""
    cpu_latency_us: int | None = None
    """A PM QoS CPU latency request held around every mode's run (None: none)."""


@dataclass(slots=True)
class _Measured:
    lateness: array[int]
    skipped: int
    cpu_ns: int
    wall_ns: int
    stats: dict[str, object] | None = None
    wake: dict[str, Any] | None = None


# --- placement ---------------------------------------------------------------------------


def apply_placement(cpu: int | None, fifo: int | None) -> None:
    """Pin to ``cpu`` and switch to SCHED_FIFO ``fifo``, before the loop starts."""
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:
            raise WorkerError(
                f"`--cpu` cannot pin to CPU {cpu}: {exc.strerror} (got {cpu})"
            ) from None
    if fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except PermissionError:
            raise WorkerError(
                f"`--fifo` needs permission to use SCHED_FIFO (got {fifo}): run as root, "
                "grant CAP_SYS_NICE, or raise RLIMIT_RTPRIO; or drop --fifo"
            ) from None
        except OSError as exc:
            raise WorkerError(f"`--fifo` failed: {exc.strerror} (got {fifo})") from None


# --- the three modes ---------------------------------------------------------------------


async def _measure_raw(period_ns: int, duration_ns: int) -> _Measured:
    """A bare absolute timerfd read from ``add_reader``: the floor with no framework."""
    loop = asyncio.get_running_loop()
    slots = duration_ns // period_ns
    lateness: array[int] = array("q")
    done: asyncio.Future[None] = loop.create_future()
    timer = TimerFd()
    k = 0
    skipped = 0

    def on_readable() -> None:
        nonlocal k, skipped
        n = timer.read_expirations()
        if not n:
            return  # spurious wake: nothing was due
        # Stamp after the read: an expiry between a stamp and the read would count a
        # grid point later than `now` and show as negative lateness.
        now = time.monotonic_ns()
        if done.done():
            return
        # Ticks merged past the end: the last slot of the run is served, late, not a later
        # one (as the scheduler does), so every run accounts for exactly `slots` slots.
        n = min(n, slots - k)
        k += n
        skipped += n - 1  # merged ticks: grid points that passed unserved
        lateness.append(now - (epoch + k * period_ns))
        if k >= slots and not done.done():
            done.set_result(None)

    _settle()
    cpu0 = time.process_time_ns()
    # Sampled before arming, so the first expiry can never precede its target.
    epoch = time.monotonic_ns()
    try:
        timer.arm_absolute(epoch + period_ns, period_ns)
        loop.add_reader(timer.fileno(), on_readable)
        await done
    finally:
        loop.remove_reader(timer.fileno())
        timer.close()
    cpu_ns = time.process_time_ns() - cpu0
    return _Measured(lateness, skipped, cpu_ns, time.monotonic_ns() - epoch)


def _drop(_logger: object, _method: str, _event: object) -> Any:
    raise structlog.DropEvent


def _silent_logger() -> Any:
    """A structlog logger that drops everything, without I/O or global configuration."""
    return structlog.wrap_logger(
        structlog.ReturnLogger(),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
        processors=[_drop],
    )


async def _noop() -> None:
    pass


async def _measure_scheduler(
    mode: str,
    period_ns: int,
    duration_ns: int,
    tasks: int,
    *,
    slack_ns: int | None = 1000,
    gc_mode: str = "auto",
    lead: str | None = None,
) -> _Measured:
    """GRID or LEGACY through the public API, ``tasks`` no-op tasks of one period."""
    # t0 stamps CLOCK_MONOTONIC as its body starts, as raw stamps its wake: the same
    # cost and the same witness for every mode. Its grid point is found afterwards.
    stamps: array[int] = array("q")
    stamp = stamps.append
    now = time.monotonic_ns

    async def t0() -> None:
        stamp(now())

    grid = mode != "legacy"
    dispatch = gridtick.DispatchMode.GRID if grid else gridtick.DispatchMode.LEGACY
    try:
        sched = gridtick.Scheduler(
            mode=dispatch,
            logger=_silent_logger(),
            timer_slack_ns=slack_ns,
            gc=gc_mode,
            lead=lead if mode == "grid+lead" else None,
        )
    except ConfigurationError as exc:
        raise WorkerError(str(exc).replace("`lead`", "`--lead`")) from None
    try:
        sched.add_cyclic(t0, period_ns=period_ns, name="t0")
    except ConfigurationError as exc:  # a fixed lead not below the period
        raise WorkerError(str(exc).replace("`lead`", "`--lead`")) from None
    for i in range(1, tasks):
        sched.add_cyclic(_noop, period_ns=period_ns, name=f"t{i}")
    _settle()
    cpu0 = time.process_time_ns()
    wall0 = time.monotonic_ns()
    await sched.run(duration_ns=duration_ns)
    cpu_ns = time.process_time_ns() - cpu0
    wall_ns = time.monotonic_ns() - wall0
    stats = sched.stats()["t0"]
    epoch = sched.epoch_ns
    assert epoch is not None  # it ran
    lateness = grid_lateness(stamps, epoch, period_ns, follow_grid=grid)
    wake = sched.wake_stats()
    return _Measured(
        lateness,
        stats.skipped_slots,
        cpu_ns,
        wall_ns,
        stats=stats.to_dict(),
        wake=wake.to_dict() if grid else None,
    )


def grid_lateness(
    stamps: Sequence[int], epoch_ns: int, period_ns: int, *, follow_grid: bool
) -> array[int]:
    """Each stamp minus its point ``epoch + k*period`` on the absolute grid (k >= 1).

    LEGACY has no notion of a grid point: its n-th run belongs to slot n, so its
    slip shows as it is. GRID serves the last grid point at or before its wake,
    and the body's stamp comes a little after the wake, so a stamp can cross into
    the next slot; the served points are the greatest increasing sequence with
    ``k_i <= floor((stamp_i - epoch) / period)``, found backwards.
    """
    n = len(stamps)
    points = list(range(1, n + 1))
    if follow_grid:
        latest = [(stamp - epoch_ns) // period_ns for stamp in stamps]
        for i in range(n - 1, -1, -1):
            points[i] = latest[i] if i == n - 1 else min(latest[i], points[i + 1] - 1)
    return array(
        "q", (stamp - (epoch_ns + k * period_ns) for stamp, k in zip(stamps, points, strict=True))
    )


def _settle() -> None:
    # Same for every mode: collect setup garbage and move it out of the collector's way,
    # but leave gc enabled (a benchmark that hides gc pauses would flatter everyone).
    gc.collect()
    gc.freeze()


def _loop_factory(loop: str) -> Callable[[], asyncio.AbstractEventLoop]:
    if loop == "asyncio":
        return asyncio.new_event_loop
    try:
        uvloop: Any = importlib.import_module("uvloop")
    except ImportError:
        raise WorkerError("`--loop uvloop` needs uvloop: pip install 'gridtick[uvloop]'") from None
    factory: Callable[[], asyncio.AbstractEventLoop] = uvloop.new_event_loop
    return factory


def _run(loop: str, coro: Callable[[], Coroutine[Any, Any, _Measured]]) -> _Measured:
    # asyncio.Runner takes a loop_factory from 3.11 on: no global policy to install.
    with asyncio.Runner(loop_factory=_loop_factory(loop)) as runner:
        return runner.run(coro())


# --- summary -----------------------------------------------------------------------------


def summarize(lateness: Sequence[int]) -> dict[str, Any]:
    """Exact nearest-rank p50/p99/p99.9/max, least-squares drift with the half-width of its
    95 % interval (``gridtick._record._drift``, as in ``TaskStats``) and final lateness."""
    n = len(lateness)
    if not n:
        return {
            "cycles": 0,
            "lateness_ns": {"p50": None, "p99": None, "p999": None, "max": None},
            "drift_ns_per_cycle": None,
            "drift_ci_ns_per_cycle": None,
            "final_lateness_ns": None,
        }
    ordered = sorted(lateness)

    def rank(num: int, den: int) -> int:
        return ordered[max(1, -(-n * num // den)) - 1]

    fit = LinearFit()
    fit.add_run(0, lateness)
    blocks = MedianBlocks()
    blocks.add_run(0, lateness)
    return {
        "cycles": n,
        "lateness_ns": {
            "p50": rank(1, 2),
            "p99": rank(99, 100),
            "p999": rank(999, 1000),
            "max": ordered[-1],
        },
        "drift_ns_per_cycle": fit.slope(),
        "drift_ci_ns_per_cycle": drift_ci(fit.slope(), blocks),
        "final_lateness_ns": lateness[-1],
    }


def downsample(values: Sequence[int], max_points: int) -> tuple[list[int], list[int]]:
    """At most ``max_points`` (index, value) pairs: per bucket, the value farthest from 0."""
    n = len(values)
    if n <= max_points:
        return list(range(n)), list(values)
    xs: list[int] = []
    ys: list[int] = []
    for b in range(max_points):
        lo, hi = b * n // max_points, (b + 1) * n // max_points
        best = max(range(lo, hi), key=lambda i: abs(values[i]))
        xs.append(best)
        ys.append(values[best])
    return xs, ys


def run_worker(config: WorkerConfig) -> dict[str, Any]:
    """Measure one run in this process and return its JSON-ready result."""
    if config.mode not in MODES:
        raise WorkerError(f"`--mode` must be one of {', '.join(MODES)} (got {config.mode!r})")
    apply_placement(config.cpu, config.fifo)
    if config.slack_ns is not None:  # raw gets what the scheduler sets for itself
        set_timer_slack_ns(config.slack_ns)
    qos = None
    if config.cpu_latency_us is not None:  # the same request for every mode
        qos = CpuLatency(config.cpu_latency_us, None if config.cpu is None else [config.cpu])
        try:
            qos.apply()
        except RealtimeError as exc:
            raise WorkerError(str(exc).replace("`cpu_latency_us`", "`--cpu-latency`")) from None
    try:
        measured = _measure(config)
    finally:
        if qos is not None:
            qos.restore()
    summary = summarize(measured.lateness)
    cycles = summary["cycles"]
    wake = measured.wake
    spin = None if wake is None or wake["spin"] is None else wake["spin"]
    result: dict[str, Any] = {
        "mode": config.mode,
        "loop": config.loop,
        "period_ns": config.period_ns,
        **summary,
        "skipped_slots": measured.skipped,
        "cpu_ns_per_cycle": round(measured.cpu_ns / cycles) if cycles else None,
        # Extras beyond SPEC §7's schema.
        "lead_ns": None if wake is None else wake["lead_ns"],
        "spin_ns_per_cycle": None if spin is None else spin["mean_ns"],
        "preempted_spins": None if wake is None or spin is None else wake["preempted_spins"],
        "early_starts": None if wake is None else wake["early_starts"],
        "cpu_latency_us": config.cpu_latency_us,
        "tasks": 0 if config.mode == "raw" else config.tasks,
        "duration_ns": config.duration_ns,
        "wall_ns": measured.wall_ns,
        "cpu_ns": measured.cpu_ns,
        "python": sys.version.split()[0],
        "cpu": config.cpu,
        "fifo": config.fifo,
        "slack_ns": config.slack_ns,
        "gc": config.gc,
    }
    if measured.stats is not None:
        result["stats"] = measured.stats
    if wake is not None:
        result["wake"] = wake
    if config.series_points:
        xs, ys = downsample(measured.lateness, config.series_points)
        result["series"] = {"x": xs, "y": ys}
    return result


def _measure(config: WorkerConfig) -> _Measured:
    if config.mode == "raw":
        measured = _run(config.loop, lambda: _measure_raw(config.period_ns, config.duration_ns))
    else:
        measured = _run(
            config.loop,
            lambda: _measure_scheduler(
                config.mode,
                config.period_ns,
                config.duration_ns,
                config.tasks,
                slack_ns=config.slack_ns,
                gc_mode=config.gc,
                lead=config.lead,
            ),
        )
    return measured


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gridtick._cli._bench_worker", description=__doc__)
    p.add_argument("--mode", choices=MODES, required=True)
    p.add_argument("--loop", choices=LOOPS, required=True)
    p.add_argument("--period-ns", type=int, required=True)
    p.add_argument("--duration-ns", type=int, required=True)
    p.add_argument("--tasks", type=int, default=1)
    p.add_argument("--cpu", type=int, default=None)
    p.add_argument("--fifo", type=int, default=None)
    p.add_argument("--slack-ns", type=int, default=1000, help="0: leave the kernel's")
    p.add_argument("--gc", choices=("auto", "idle"), default="auto")
    p.add_argument("--series-points", type=int, default=0)
    p.add_argument("--lead", default="auto")
    p.add_argument("--cpu-latency-us", type=int, default=None)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run one measurement; print its JSON on stdout. Exit 0, or 2 with ``{"error"}``."""
    args = _parser().parse_args(argv)
    config = WorkerConfig(
        mode=args.mode,
        loop=args.loop,
        period_ns=args.period_ns,
        duration_ns=args.duration_ns,
        tasks=args.tasks,
        cpu=args.cpu,
        fifo=args.fifo,
        slack_ns=args.slack_ns or None,
        gc=args.gc,
        series_points=args.series_points,
        lead=args.lead,
        cpu_latency_us=args.cpu_latency_us,
    )
    try:
        result = run_worker(config)
    except WorkerError as exc:
        print(json.dumps({"error": str(exc)}), flush=True)
        return 2
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
