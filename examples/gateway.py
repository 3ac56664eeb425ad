"""A device gateway: pollers added, re-timed, paused and removed over HTTP while it runs.

The gateway reads field devices for a service. Here the devices are simulated by a small
TCP server on loopback (``asyncio.start_server``) speaking a line protocol: ``READ\\n`` is
answered with the device's current value, ``"21.4375\\n"``. Each poller is a gridtick
cyclic task that keeps one connection to its device open and does one request/response
per cycle, in a barrier group of its own, so a slow device holds up nothing else. A 1 kHz
``control`` task (a filter over the latest readings) runs all the time; the pollers come
and go through the HTTP API (``aiohttp.web``, same event loop, ``async with sched:``):

* ``POST /pollers``          ``{"name": "pump", "period": "20ms"}`` (a period in seconds,
  ``0.02``, or with a unit: ``ns``, ``us``, ``ms``, ``s``); 201 and the new poller;
* ``PATCH /pollers/{name}``  ``{"period": "5ms"}`` re-times it on the same epoch,
  ``{"paused": true}`` / ``{"paused": false}`` pauses / resumes it (both may be given);
* ``DELETE /pollers/{name}`` removes it; the answer carries its final statistics;
* ``GET /pollers``           each poller: device readings and task statistics;
* ``GET /pollers/{name}``    the same for one poller;
* ``GET /stats``             ``sched.stats()``, ``TaskStats.to_dict()`` per task (``control``
  too), with ``paused_slots`` and ``skipped_slots`` apart;
* ``GET /devices``           the simulator's side: connections open, requests served;
* ``GET /metrics``           the tasks' statistics for Prometheus (``gridtick.export``),
  following the pollers as they come and go, rendered in a worker thread.

Rejected requests change nothing: 400 for a bad body or period (with gridtick's message:
``period`` must be positive, a set whose base period would fall below ``min_base_period``,
...), 404 for an unknown poller, 409 for a name already in use. Every error answer is a
JSON object ``{"error": "..."}``, an unknown path (404) or method (405) too. A ``PATCH``
with the period a poller already has changes nothing (its statistics go on as they were).

Needs aiohttp and prometheus_client (``pip install 'gridtick[web]'`` installs both). Run::

    python examples/gateway.py --log gateway.jsonl        # port 8080, until Ctrl-C
    python examples/gateway.py --port 0 --duration 30     # any free port (printed), 30 s
    curl -s -X POST localhost:8080/pollers -d '{"name": "pump", "period": "20ms"}'
    curl -s -X PATCH localhost:8080/pollers/pump -d '{"paused": true}'
    curl -s localhost:8080/stats
    gridtick audit gateway.jsonl                          # after Ctrl-C
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import math
import random
import re
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TextIO

import structlog
from aiohttp import web  # optional dependency: pip install 'gridtick[web]'

import gridtick
from gridtick.export import PrometheusCollector  # pip install 'gridtick[prometheus]'

HOST = "127.0.0.1"
CONTROL_PERIOD_S = 0.001
SHUTDOWN_TIMEOUT_S = 2.0  # requests still being answered at shutdown get this long
NAME_RULE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class DeviceSimulator:
    """Simulated field devices on loopback: each connection is one device.

    Line protocol: ``READ`` is answered with the device's value (a slow swing
    plus noise, ``"21.4375"``); anything else with ``ERR unknown command``.
    """

    def __init__(self, seed: int = 1) -> None:
        self.requests = 0
        self._rng = random.Random(seed)
        self._devices = 0
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    @property
    def connections(self) -> int:
        """Device connections open now (one per poller)."""
        return len(self._writers)

    async def start(self, host: str, port: int = 0) -> int:
        """Listen on ``host:port``; the bound port."""
        self._server = await asyncio.start_server(self._serve, host, port)
        port_bound: int = self._server.sockets[0].getsockname()[1]
        return port_bound

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._devices += 1
        device, t0 = self._devices, time.monotonic()
        self._writers.add(writer)
        try:
            while line := await reader.readline():
                if line.strip() == b"READ":
                    t = time.monotonic() - t0
                    value = 20.0 + device + 0.5 * math.sin(t) + self._rng.gauss(0.0, 0.05)
                    reply = f"{value:.4f}\n"
                else:
                    reply = "ERR unknown command\n"
                self.requests += 1
                writer.write(reply.encode())
                await writer.drain()
        except ConnectionError:
            pass  # the poller went away
        finally:
            self._writers.discard(writer)
            writer.close()

    async def close(self) -> None:
        """Stop listening and drop every device connection."""
        if self._server is not None:
            self._server.close()
            for writer in list(self._writers):
                writer.close()
            await self._server.wait_closed()


class Poller:
    """One device connection and its latest reading; ``poll`` is the cyclic task's body."""

    def __init__(self, name: str, host: str, port: int) -> None:
        self.name = name
        self.reads = 0
        self.value: float | None = None
        self._address = (host, port)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def connect(self) -> None:
        self._reader, self._writer = await asyncio.open_connection(*self._address)

    async def poll(self) -> None:
        """One request/response. A failure is the cycle's fault (gridtick counts and logs it);
        the connection is then dropped, so the next cycle starts on a fresh one."""
        try:
            if self._reader is None or self._writer is None:
                await self.connect()
                assert self._reader is not None and self._writer is not None
            self._writer.write(b"READ\n")
            line = await self._reader.readline()
            if not line:
                raise ConnectionResetError("the device closed the connection")
            self.value = float(line)  # ValueError on an "ERR ..." reply
            self.reads += 1
        except BaseException:  # also a cancellation (overrun, stop): a reply may be pending
            self.close()
            raise

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

    def device(self) -> dict[str, object]:
        return {"reads": self.reads, "value": self.value}


class ApiError(Exception):
    """A rejected request: its HTTP status and a message naming the field and the rule."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def period_arguments(value: object) -> dict[str, Any]:
    """A JSON ``period`` as gridtick arguments: seconds (a number) or a string with a unit.

    gridtick takes both as they are ("20ms" exactly) and validates them.
    """
    return {"period": value}


class Gateway:
    """The live task set behind the HTTP API: the control task and one task per poller."""

    def __init__(self, sched: gridtick.Scheduler, device_host: str, device_port: int) -> None:
        self.sched = sched
        self.pollers: dict[str, Poller] = {}
        self.output = 0.0
        self._device = (device_host, device_port)

    def control(self) -> None:
        """1 kHz: a first-order filter over the latest readings (plain ``def``: inline)."""
        values = [p.value for p in self.pollers.values() if p.value is not None]
        target = sum(values) / len(values) if values else 0.0
        self.output += 0.01 * (target - self.output)

    def view(self, poller: Poller, stats: gridtick.TaskStats) -> dict[str, object]:
        return {"name": poller.name, "device": poller.device(), "stats": stats.to_dict()}

    def _poller(self, name: str) -> Poller:
        poller = self.pollers.get(name)
        if poller is None:
            raise ApiError(404, f"no poller named {name!r}")
        return poller

    def _check_free(self, name: str) -> None:
        if name in self.pollers or name in self.sched.task_names:
            raise ApiError(409, f"`name` {name!r} is already in use")

    async def add(self, body: dict[str, Any]) -> dict[str, object]:
        """Connect to a device and add its poller to the running scheduler."""
        check_keys(body, required={"name", "period"}, optional=set())
        name = body["name"]
        if not isinstance(name, str) or NAME_RULE.fullmatch(name) is None:
            raise ApiError(
                400, f"`name` must be 1-64 letters, digits, '_', '.' or '-' (got {name!r})"
            )
        period = period_arguments(body["period"])
        self._check_free(name)
        poller = Poller(name, *self._device)
        try:
            await poller.connect()
        except OSError as exc:
            raise ApiError(502, f"cannot reach the device: {exc}") from None
        try:
            self._check_free(name)  # a request for the same name may have won the race
            # Its own barrier group: a slow device delays only its own poller; a run
            # that outlives its period is cancelled rather than held on to.
            self.sched.add_cyclic(
                poller.poll, **period, name=name, group=name, on_overrun="cancel"
            )
        except BaseException:
            poller.close()  # a rejected add leaves nothing behind
            raise
        self.pollers[name] = poller
        return self.view(poller, self.sched.stats()[name])

    def change(self, name: str, body: dict[str, Any]) -> dict[str, object]:
        """Re-time and/or pause or resume a poller; all checked before anything changes."""
        poller = self._poller(name)
        check_keys(body, required=set(), optional={"period", "paused"})
        if not body:
            raise ApiError(400, "give `period` and/or `paused` (got an empty object)")
        paused = body.get("paused")
        if "paused" in body and not isinstance(paused, bool):
            raise ApiError(400, f"`paused` must be true or false (got {paused!r})")
        if "period" in body:
            self.sched.reschedule(name, **period_arguments(body["period"]))  # may raise: no change
        if paused is True:
            self.sched.pause(name)
        elif paused is False:
            self.sched.resume(name)
        return self.view(poller, self.sched.stats()[name])

    async def remove(self, name: str) -> dict[str, object]:
        """Remove a poller; its final statistics once a run in flight has finished."""
        poller = self._poller(name)
        final = self.sched.remove(name)  # never submitted again from here on
        del self.pollers[name]  # the name is free again at once
        assert isinstance(final, asyncio.Future)  # in the loop's thread (else concurrent)
        try:
            stats = await final
        finally:
            poller.close()
        return self.view(poller, stats)

    def one(self, name: str) -> dict[str, object]:
        return self.view(self._poller(name), self.sched.stats()[name])

    def views(self) -> dict[str, object]:
        stats = self.sched.stats()
        return {name: self.view(p, stats[name]) for name, p in self.pollers.items()}

    def close(self) -> None:
        for poller in self.pollers.values():
            poller.close()


def check_keys(body: object, *, required: set[str], optional: set[str]) -> None:
    if not isinstance(body, dict):
        raise ApiError(400, f"the body must be a JSON object (got {body!r})")
    if missing := sorted(required - body.keys()):
        raise ApiError(400, f"missing field(s) {', '.join(missing)}")
    if unknown := sorted(body.keys() - required - optional):
        raise ApiError(400, f"unknown field(s) {', '.join(unknown)}")


def reply(data: object, status: int = 200) -> web.Response:
    return web.Response(
        text=json.dumps(data, indent=2) + "\n", status=status, content_type="application/json"
    )


Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


@web.middleware
async def errors_as_json(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Map rejected requests and gridtick's errors to HTTP statuses with a JSON message."""
    try:
        return await handler(request)
    except ApiError as exc:
        return reply({"error": str(exc)}, exc.status)
    except gridtick.ConfigurationError as exc:  # bad period, base period below the minimum
        return reply({"error": str(exc)}, 400)
    except gridtick.SchedulerStateError as exc:  # the gateway is shutting down
        return reply({"error": str(exc)}, 503)
    except web.HTTPException as exc:  # aiohttp's own answers: no route (404), no method (405)
        if exc.status < 400:
            raise
        message = f"{request.method} {request.path}: {exc.reason}"
        allowed = exc.headers.get("Allow")
        if allowed:
            message += f" (allowed: {allowed.replace(',', ', ')})"
        answer = reply({"error": message}, exc.status)
        if allowed:
            answer.headers["Allow"] = allowed
        return answer


async def json_body(request: web.Request) -> Any:
    try:
        return await request.json()
    except ValueError as exc:
        raise ApiError(400, f"the body must be JSON ({exc})") from None


def make_app(gateway: Gateway, simulator: DeviceSimulator) -> web.Application:
    """The HTTP API over ``gateway`` (an unknown route is 404 or 405, in JSON too)."""

    async def add(request: web.Request) -> web.Response:
        return reply(await gateway.add(await json_body(request)), 201)

    async def change(request: web.Request) -> web.Response:
        return reply(gateway.change(request.match_info["name"], await json_body(request)))

    async def remove(request: web.Request) -> web.Response:
        return reply(await gateway.remove(request.match_info["name"]))

    async def pollers(request: web.Request) -> web.Response:
        return reply(gateway.views())

    async def poller(request: web.Request) -> web.Response:
        return reply(gateway.one(request.match_info["name"]))

    async def stats(request: web.Request) -> web.Response:
        return reply({name: s.to_dict() for name, s in gateway.sched.stats().items()})

    async def devices(request: web.Request) -> web.Response:
        return reply({"connections": simulator.connections, "requests": simulator.requests})

    collector = PrometheusCollector(gateway.sched)

    async def metrics(request: web.Request) -> web.Response:
        # Off the loop: the snapshot is taken on it in short slices, the text in a thread.
        body = await asyncio.get_running_loop().run_in_executor(None, collector.render)
        return web.Response(body=body, headers={"Content-Type": collector.CONTENT_TYPE})

    app = web.Application(middlewares=[errors_as_json])
    app.add_routes(
        [
            web.post("/pollers", add),
            web.get("/pollers", pollers),
            web.get("/pollers/{name}", poller),
            web.patch("/pollers/{name}", change),
            web.delete("/pollers/{name}", remove),
            web.get("/stats", stats),
            web.get("/devices", devices),
            web.get("/metrics", metrics),
        ]
    )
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
    port: int, duration: float | None, log_file: TextIO | None
) -> dict[str, gridtick.TaskStats]:
    """Run the devices, the scheduler and the HTTP API until a signal or ``duration``."""
    if log_file is None:  # structlog's default console output, a window every 10 s
        sched = gridtick.Scheduler(name="gateway")
    else:
        sched = gridtick.Scheduler(name="gateway", logger=json_logger(log_file), log_window=1.0)
    simulator = DeviceSimulator()
    gateway = Gateway(sched, HOST, await simulator.start(HOST))
    sched.add_cyclic(gateway.control, period=CONTROL_PERIOD_S, name="control", group="control")
    runner = web.AppRunner(
        make_app(gateway, simulator), access_log=None, shutdown_timeout=SHUTDOWN_TIMEOUT_S
    )

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        async with sched:  # ticks in the background; tasks can be added from now on too
            await runner.setup()
            try:
                await web.TCPSite(runner, HOST, port).start()
                bound = runner.addresses[0][1]
                print(f"listening on http://{HOST}:{bound}/ (Ctrl-C to stop)", flush=True)
                try:
                    async with asyncio.timeout(duration):
                        await stop.wait()
                except TimeoutError:
                    pass  # --duration elapsed
            finally:
                await runner.cleanup()  # answers in progress finish, idle clients are dropped
    finally:
        gateway.close()
        await simulator.close()
    return sched.stats()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=8080, help="0 picks a free port")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: forever)")
    parser.add_argument("--log", type=Path, default=None, help="JSON-lines log for audit")
    parser.add_argument("--loop", choices=["auto", "asyncio", "uvloop"], default="auto")
    args = parser.parse_args()

    try:
        with asyncio.Runner(loop_factory=gridtick.loop_factory(args.loop)) as runner:
            if args.log is None:
                stats = runner.run(serve(args.port, args.duration, None))
            else:
                with args.log.open("w") as log_file:
                    stats = runner.run(serve(args.port, args.duration, log_file))
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE:
            raise
        print(
            f"gateway.py: error: port {args.port} on {HOST} is in use (--port 0 picks a free one)",
            file=sys.stderr,
        )
        raise SystemExit(2) from None
    print("stopped; final statistics:")
    print(gridtick.format_stats(stats))
    if args.log is not None:
        print(f"log: {args.log} (check it with: gridtick audit {args.log})")


if __name__ == "__main__":
    main()
