"""A 1 kHz cyclic task in the background of an asyncio service.

``async with sched:`` starts the scheduler inside the service's own main
coroutine and stops it on the way out, so cyclic tasks and ordinary asyncio
code (here a tiny HTTP/1.1 server built on ``asyncio.start_server``) share one
event loop. A 1 kHz "sensor filter" smooths a noisy simulated signal; the
server reports on it while it runs:

* ``GET /``      the current filtered value, as text;
* ``GET /stats`` live ``sched.stats()`` as JSON (``TaskStats.to_dict()`` per task).

Ctrl-C (SIGINT) or SIGTERM stops the service cleanly and prints a summary.

Run::

    python examples/service.py                   # port 8080, until Ctrl-C
    python examples/service.py --port 0          # any free port (printed)
    python examples/service.py --duration 10 --loop uvloop
    curl -s http://127.0.0.1:8080/stats
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import random
import signal
from collections.abc import Callable

import gridtick

HOST = "127.0.0.1"
REQUEST_TIMEOUT_S = 5.0  # a client that sends nothing cannot hold up the shutdown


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


def http_response(status: str, body: str, content_type: str = "text/plain") -> bytes:
    """A complete HTTP/1.1 response that closes the connection."""
    data = body.encode()
    head = (
        f"HTTP/1.1 {status}\r\n"
        f"Content-Type: {content_type}; charset=utf-8\r\n"
        f"Content-Length: {len(data)}\r\n"
        "Connection: close\r\n\r\n"
    )
    return head.encode("latin-1") + data


def route(method: str, path: str, sched: gridtick.Scheduler, sensor: SensorFilter) -> bytes:
    """The response to one request."""
    if method != "GET":
        return http_response("405 Method Not Allowed", "only GET is supported\n")
    if path == "/stats":
        stats = {name: s.to_dict() for name, s in sched.stats().items()}
        return http_response("200 OK", json.dumps(stats, indent=2) + "\n", "application/json")
    if path == "/":
        text = (
            f"sensor filter: {sensor.value:.3f} (raw {sensor.raw:.3f}, "
            f"{sensor.samples} samples)\nGET /stats for the timing statistics\n"
        )
        return http_response("200 OK", text)
    return http_response("404 Not Found", f"no such path: {path}\n")


class HttpApi:
    """Minimal HTTP/1.1 (one request per connection, no body) over asyncio streams."""

    def __init__(self, sched: gridtick.Scheduler, sensor: SensorFilter) -> None:
        self.sched = sched
        self.sensor = sensor
        self._connections: set[asyncio.StreamWriter] = set()
        self._closing = False

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """The ``asyncio.start_server`` callback: serve one request, then close."""
        self._connections.add(writer)
        try:
            response = None if self._closing else await self.respond(reader)
            if response is not None:
                writer.write(response)
                await writer.drain()
        except ConnectionError:
            pass  # the client went away
        finally:
            self._connections.discard(writer)
            writer.close()

    async def respond(self, reader: asyncio.StreamReader) -> bytes | None:
        """Read one request and build its response (None: closed before a request)."""
        try:
            async with asyncio.timeout(REQUEST_TIMEOUT_S):
                request_line = await reader.readline()
                while await reader.readline() not in (b"\r\n", b"\n", b""):
                    pass  # the headers are not needed here
        except TimeoutError:
            return http_response("408 Request Timeout", "request timed out\n")
        except ValueError:  # a line longer than the stream's limit
            return http_response("431 Request Header Fields Too Large", "line too long\n")
        if not request_line:
            return None  # the client (or our shutdown) closed the connection
        try:
            method, target, _version = request_line.decode("latin-1").split(" ", 2)
        except ValueError:
            return http_response("400 Bad Request", "malformed request line\n")
        return route(method, target.split("?", 1)[0], self.sched, self.sensor)

    def close(self) -> None:
        """Drop open connections (and any accepted later), so shutdown need not wait."""
        self._closing = True
        for writer in self._connections:
            writer.close()


async def serve(port: int, duration: float | None) -> dict[str, gridtick.TaskStats]:
    """Run the scheduler and the HTTP server until a signal or ``duration``."""
    sensor = SensorFilter()
    sched = gridtick.Scheduler(name="service")
    sched.add_cyclic(sensor.update, period=0.001, name="sensor_filter")
    api = HttpApi(sched, sensor)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    async with sched:  # the scheduler now ticks in the background of this coroutine
        server = await asyncio.start_server(api.handle, HOST, port)
        async with server:
            bound = server.sockets[0].getsockname()[1]
            print(f"listening on http://{HOST}:{bound}/ (Ctrl-C to stop)", flush=True)
            try:
                async with asyncio.timeout(duration):
                    await stop.wait()
            except TimeoutError:
                pass  # --duration elapsed
            server.close()  # stop accepting, then drop idle clients
            api.close()
    # Leaving ``async with sched`` stopped the scheduler; its stats stay readable.
    return sched.stats()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=8080, help="0 picks a free port")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: forever)")
    parser.add_argument("--loop", choices=["asyncio", "uvloop"], default="asyncio")
    args = parser.parse_args()

    loop_factory: Callable[[], asyncio.AbstractEventLoop] | None = None
    if args.loop == "uvloop":
        import uvloop  # optional dependency: pip install 'gridtick[uvloop]'

        loop_factory = uvloop.new_event_loop

    with asyncio.Runner(loop_factory=loop_factory) as runner:
        stats = runner.run(serve(args.port, args.duration))
    print("stopped; final statistics:")
    print(gridtick.format_stats(stats))


if __name__ == "__main__":
    main()
