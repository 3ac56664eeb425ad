"""A 1 kHz cyclic task in the background of an asyncio service.

``async with sched:`` starts the scheduler inside the service's own main
coroutine and stops it on the way out, so cyclic tasks and ordinary asyncio
code (here an ``aiohttp.web`` server) share one event loop. A 1 kHz "sensor
filter" smooths a noisy simulated signal; the server reports on it while it
runs:

* ``GET /``      the current filtered value, as text;
* ``GET /stats`` live ``sched.stats()`` as JSON (``TaskStats.to_dict()`` per task);
* ``GET /metrics`` the same statistics for Prometheus (``gridtick.export``), rendered
  in a worker thread, never on the event loop the 1 kHz task shares.

Ctrl-C (SIGINT) or SIGTERM stops the service cleanly and prints a summary.

Needs aiohttp and prometheus_client (``pip install 'gridtick[web]'`` installs both). Run::

    python examples/service.py                   # port 8080, until Ctrl-C
    python examples/service.py --port 0          # any free port (printed)
    python examples/service.py --duration 10 --loop uvloop
    python examples/service.py --log /tmp/service.jsonl   # then: gridtick audit /tmp/service.jsonl
    curl -s http://127.0.0.1:8080/stats
    curl -s http://127.0.0.1:8080/metrics
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import math
import random
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import structlog
from aiohttp import web  # optional dependency: pip install 'gridtick[web]'

import gridtick
from gridtick.export import PrometheusCollector  # pip install 'gridtick[prometheus]'

HOST = "127.0.0.1"
SHUTDOWN_TIMEOUT_S = 2.0  # requests still being answered at shutdown get this long


class SensorFilter:
    """A noisy simulated sensor, smoothed by a first-order low-pass filter."""

    def __init__(self, time_constant_s: float = 0.05, seed: int = 1) -> None:
        self.time_constant_s = time_constant_s
        self.raw = 0.0
        self.value = 0.0
        self.samples = 0
        self._rng = random.Random(seed)
        self._last_start_ns: int | None = None

    def read_sensor(self, t: float) -> float:
        """A 0.2 Hz swing around 20.0 plus white noise (stand-in for real I/O)."""
        return 20.0 + 0.5 * math.sin(2 * math.pi * 0.2 * t) + self._rng.gauss(0.0, 0.2)

    async def update(self, cycle: gridtick.Cycle) -> None:
        """One filter step, weighted by the real time since the previous step."""
        self.raw = self.read_sensor(cycle.start_ns / 1e9)
        if self._last_start_ns is None:
            self.value = self.raw
        else:
            dt = (cycle.start_ns - self._last_start_ns) / 1e9
            self.value += (1.0 - math.exp(-dt / self.time_constant_s)) * (self.raw - self.value)
        self._last_start_ns = cycle.start_ns
        self.samples += 1


def stats_body(sched: gridtick.Scheduler) -> dict[str, object]:
    """Live ``sched.stats()`` as plain JSON-ready dicts, one per task."""
    return {name: s.to_dict() for name, s in sched.stats().items()}


def make_app(sched: gridtick.Scheduler, sensor: SensorFilter) -> web.Application:
    """The HTTP API: ``GET /``, ``/stats``, ``/metrics`` (aiohttp answers 404/405 for the rest)."""

    async def index(request: web.Request) -> web.Response:
        text = (
            f"sensor filter: {sensor.value:.3f} (raw {sensor.raw:.3f}, "
            f"{sensor.samples} samples)\nGET /stats for the timing statistics\n"
        )
        return web.Response(text=text)

    async def stats(request: web.Request) -> web.Response:
        body = json.dumps(stats_body(sched), indent=2) + "\n"
        return web.Response(text=body, content_type="application/json")

    collector = PrometheusCollector(sched)

    async def metrics(request: web.Request) -> web.Response:
        # Rendered in a thread: the snapshot is taken on this loop in short slices,
        # and the text is built off it (a scrape never holds the loop for long).
        body = await asyncio.get_running_loop().run_in_executor(None, collector.render)
        return web.Response(body=body, headers={"Content-Type": collector.CONTENT_TYPE})

    app = web.Application()
    app.add_routes([web.get("/", index), web.get("/stats", stats), web.get("/metrics", metrics)])
    return app


def json_logger(file: TextIO) -> Any:
    """A structlog logger writing one JSON object per line to ``file`` (no global config)."""
    return structlog.wrap_logger(
        structlog.WriteLogger(file),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    )


async def serve(
    port: int, duration: float | None, log_file: TextIO | None = None
) -> dict[str, gridtick.TaskStats]:
    """Run the scheduler and the HTTP server until a signal or ``duration``."""
    sensor = SensorFilter()
    if log_file is None:  # structlog's default console output
        sched = gridtick.Scheduler(name="service")
    else:  # JSON lines for `gridtick audit`, a cycle_window per task every second
        sched = gridtick.Scheduler(name="service", logger=json_logger(log_file), log_window=1.0)
    sched.add_cyclic(sensor.update, period=0.001, name="sensor_filter")
    runner = web.AppRunner(
        make_app(sched, sensor), access_log=None, shutdown_timeout=SHUTDOWN_TIMEOUT_S
    )

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    async with sched:  # the scheduler now ticks in the background of this coroutine
        await runner.setup()
        try:
            site = web.TCPSite(runner, HOST, port)
            await site.start()
            bound = runner.addresses[0][1]
            print(f"listening on http://{HOST}:{bound}/ (Ctrl-C to stop)", flush=True)
            try:
                async with asyncio.timeout(duration):
                    await stop.wait()
            except TimeoutError:
                pass  # --duration elapsed
        finally:
            await runner.cleanup()  # stop accepting, close idle connections
    # Leaving ``async with sched`` stopped the scheduler; its stats stay readable.
    return sched.stats()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=8080, help="0 picks a free port")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: forever)")
    parser.add_argument("--loop", choices=["asyncio", "uvloop"], default="asyncio")
    parser.add_argument("--log", type=Path, default=None, help="JSON-lines log for audit")
    args = parser.parse_args()

    loop_factory: Callable[[], asyncio.AbstractEventLoop] | None = None
    if args.loop == "uvloop":
        import uvloop  # optional dependency: pip install 'gridtick[uvloop]'

        loop_factory = uvloop.new_event_loop

    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            if args.log is None:
                stats = runner.run(serve(args.port, args.duration))
            else:
                with args.log.open("w") as log_file:
                    stats = runner.run(serve(args.port, args.duration, log_file))
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        print(
            f"service.py: error: port {args.port} on {HOST} is in use (--port 0 picks a free one)",
            file=sys.stderr,
        )
        raise SystemExit(2) from None
    print("stopped; final statistics:")
    print(gridtick.format_stats(stats))
    if args.log is not None:
        print(f"log: {args.log} (check it with: gridtick audit {args.log})")


if __name__ == "__main__":
    main()
