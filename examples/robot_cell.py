"""A robot cell: a 1 kHz controller in its own process, an aiohttp API in this one.

The service and the control loop do not share an event loop, a thread or an
interpreter: a ``gridtick.Worker`` runs the controller (``build`` in
``robot_cell_controller.py``) in a child process, optionally under SCHED_FIFO
(``--priority``), and the two exchange data through a ``gridtick.ProcessImage``
in shared memory, like a PLC's I/O image: the service writes the *inputs*
(setpoint, mode), the controller reads a consistent snapshot of them each
millisecond and writes the *outputs* (measurement, effort, cycle count...). A
busy API delays its own requests, not the controller's cycles.

HTTP API (JSON):

* ``GET /setpoint``  ``{"setpoint": rad, "mode": "track" | "off"}``;
* ``PUT /setpoint``  the same fields (either or both), e.g. ``{"setpoint": 1.0}``;
* ``GET /state``     the outputs snapshot: position, velocity, effort, error, ...;
* ``GET /stats``     the worker's live statistics, ``TaskStats.to_dict()`` per task.

With ``--log FILE`` the service and the worker write one structlog JSON-lines
log (the worker forwards its events to the parent's logger), so a single
``gridtick audit FILE`` covers both processes. Ctrl-C (SIGINT) or SIGTERM stops
the service, then the worker, and unlinks the image: no process and nothing in
``/dev/shm`` is left behind.

Run (needs aiohttp: ``pip install 'gridtick[web]'``)::

    python examples/robot_cell.py --log cell.jsonl          # port 8080, until Ctrl-C
    python examples/robot_cell.py --port 0 --priority 50    # any free port; SCHED_FIFO 50
    curl -s -X PUT -d '{"setpoint": 1.0}' http://127.0.0.1:8080/setpoint
    curl -s http://127.0.0.1:8080/state
    gridtick audit cell.jsonl
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any, TextIO

import structlog
from aiohttp import web
from robot_cell_controller import INPUTS, MODE_OFF, MODE_TRACK, OUTPUTS

import gridtick

HOST = "127.0.0.1"
MODES = {"off": MODE_OFF, "track": MODE_TRACK}
LIMIT_RAD = math.pi  # setpoints beyond this are refused


class BadRequest(Exception):
    """A request body that breaks the API's rules (answered with 400 and the reason)."""


def parse_setpoint(body: object) -> dict[str, float | int]:
    """The image inputs to write for a ``PUT /setpoint`` body, or ``BadRequest``."""
    if not isinstance(body, dict):
        raise BadRequest(
            "the body must be a JSON object with `setpoint` and/or `mode`, like "
            f'{{"setpoint": 1.0}} (got {body!r})'
        )
    if not body:
        raise BadRequest(
            'give `setpoint` (rad) and/or `mode` ("track" or "off"), like {"setpoint": 1.0} '
            "(got an empty object)"
        )
    unknown = sorted(set(body) - {"setpoint", "mode"})
    if unknown:
        raise BadRequest(f"unknown field(s) {unknown}: only setpoint and mode")
    fields: dict[str, float | int] = {}
    if "setpoint" in body:
        value = body["setpoint"]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise BadRequest(f"`setpoint` must be a number in rad (got {value!r})")
        if not math.isfinite(value) or abs(value) > LIMIT_RAD:
            raise BadRequest(f"`setpoint` must be within ±{LIMIT_RAD:.4f} rad (got {value!r})")
        fields["setpoint"] = float(value)
    if "mode" in body:
        if body["mode"] not in MODES:
            raise BadRequest(f"`mode` must be one of {sorted(MODES)} (got {body['mode']!r})")
        fields["mode"] = MODES[body["mode"]]
    return fields


def make_app(image: Any, worker: gridtick.Worker, log: Any) -> web.Application:
    """The HTTP API over the process image and the worker's statistics."""
    names = {v: k for k, v in MODES.items()}

    def inputs() -> dict[str, Any]:
        snap = image.inputs.read()
        return {"setpoint": snap["setpoint"], "mode": names.get(snap["mode"], snap["mode"])}

    async def get_setpoint(request: web.Request) -> web.Response:
        return web.json_response(inputs())

    async def put_setpoint(request: web.Request) -> web.Response:
        try:
            try:
                body = await request.json()
            except ValueError:
                raise BadRequest("the body must be JSON") from None
            fields = parse_setpoint(body)
        except BadRequest as exc:
            return web.json_response({"error": str(exc)}, status=400)
        image.inputs.write(fields)
        log.info("setpoint_changed", **inputs())
        return web.json_response(inputs())

    async def get_state(request: web.Request) -> web.Response:
        return web.json_response(image.outputs.read())

    async def get_stats(request: web.Request) -> web.Response:
        return web.json_response({name: s.to_dict() for name, s in worker.stats().items()})

    app = web.Application()
    app.router.add_get("/setpoint", get_setpoint)
    app.router.add_put("/setpoint", put_setpoint)
    app.router.add_get("/state", get_state)
    app.router.add_get("/stats", get_stats)
    return app


def json_logger(file: TextIO) -> Any:
    """A structlog logger writing one JSON object per line to ``file`` (no global config).

    Every event carries this process's ``pid``; the worker's events keep the child's.
    """
    logger = structlog.wrap_logger(
        structlog.WriteLogger(file),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    )
    return logger.bind(pid=os.getpid())


async def serve(args: argparse.Namespace, log: Any) -> dict[str, gridtick.TaskStats]:
    """Run the cell until Ctrl-C, SIGTERM, ``--duration`` or a worker failure."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    with gridtick.ProcessImage(inputs=INPUTS, outputs=OUTPUTS) as image:
        image.inputs.write(setpoint=0.0, mode=MODE_TRACK)
        worker = gridtick.Worker(
            "robot_cell_controller:build",
            image=image,
            priority=args.priority,
            name="robot_cell",
            logger=log,
        )
        async with worker:  # returns once the controller dispatches
            runner = web.AppRunner(make_app(image, worker, log), access_log=None)
            await runner.setup()
            try:  # the service stops first: no new requests while the worker stops
                site = web.TCPSite(runner, HOST, args.port)
                await site.start()
                port = runner.addresses[0][1]
                print(f"controller: worker pid {worker.pid}, image /dev/shm/{image.name}")
                print(f"listening on http://{HOST}:{port}/", flush=True)
                ended = loop.create_task(worker.wait())  # ends early only if it fails
                stopped = loop.create_task(stop.wait())
                await asyncio.wait(
                    {ended, stopped}, timeout=args.duration, return_when="FIRST_COMPLETED"
                )
                stopped.cancel()
                if ended.done():
                    ended.result()  # its WorkerFailedError
                ended.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await ended
            finally:
                await runner.cleanup()
        return worker.stats()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=8080, help="0: any free port")
    parser.add_argument("--log", type=Path, help="one JSON-lines log for service and worker")
    parser.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    parser.add_argument("--priority", type=int, help="SCHED_FIFO priority of the controller")
    args = parser.parse_args()
    with contextlib.ExitStack() as stack:
        if args.log is not None:
            log = json_logger(stack.enter_context(args.log.open("w")))
        else:
            log = structlog.get_logger("robot_cell")
        try:
            stats = asyncio.run(serve(args, log))
        except (gridtick.RealtimeError, gridtick.WorkerFailedError) as exc:
            print(f"robot_cell: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:  # the worker has stopped and the image is unlinked
            if exc.errno != errno.EADDRINUSE:
                raise
            print(
                f"robot_cell.py: error: port {args.port} on {HOST} is in use "
                "(--port 0 picks a free one)",
                file=sys.stderr,
            )
            return 2
    print("final statistics (controller in the worker process):")
    print(gridtick.format_stats(stats))
    if args.log is not None:
        print(f"log: {args.log}  (check it: gridtick audit {args.log})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
