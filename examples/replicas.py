"""Replicas: a device gateway under ``uvicorn --workers 3``, each device polled by one worker.

The gateway is a Starlette app; uvicorn runs it in three worker processes, and each
worker embeds the same gridtick ``Scheduler``. Without coordination every worker
would poll every device in every slot. Here each device's poller is a
``placement="one"`` task and the workers form one replica set through
``gridtick.replicas.Local()`` (kernel file locks, no server), on
``timebase="realtime"``: each device is polled by exactly one worker per slot, and
when a worker dies its devices move to the others at the next slot.

The devices speak Modbus TCP (``pymodbus``); the device side is simulated by
pymodbus's own server (``python examples/replicas.py devices``), one unit id per
device. Each device keeps, in its registers, its value (0) and how many times it was
polled (1).

Each worker writes its own JSON-lines log (``<dir>/logs/worker-<pid>.jsonl``) and
publishes once a second what it owns (``<dir>/status/<pid>.json``, an "each" task:
every worker runs it), so ``GET /stats`` on any worker shows who owns what:

* ``GET /stats``   this worker, the replica set's live members and each device's owner;
* ``GET /devices`` this worker's pollers: the last value read and the reads.

Configuration (environment, as uvicorn's workers import the module): ``GATEWAY_DIR``
(default ``gateway-run``), ``GATEWAY_MODBUS`` (``host:port`` of the devices, default
``127.0.0.1:5020``), ``GATEWAY_DEVICES`` (default 6), ``GATEWAY_PERIOD_MS`` (default
100).

Needs ``pip install 'gridtick[replicas-example]'`` (pymodbus, starlette, uvicorn). Run::

    python examples/replicas.py devices --port 5020 --count 6 &
    uvicorn replicas:app --app-dir examples --workers 3 --port 8000
    curl -s localhost:8000/stats
    kill -9 <pid of a worker>              # its devices move at the next slot
    gridtick audit gateway-run/logs/*.jsonl  # who polled which slots: no double start

or all of it, with a worker killed half-way and the audit at the end::

    python examples/replicas.py demo
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import structlog

import gridtick
from gridtick.replicas import Local

HOST = "127.0.0.1"
VALUE, READS = 0, 1  # the device registers
EXAMPLES = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Config:
    """What every worker reads from its environment."""

    dir: Path
    modbus_host: str
    modbus_port: int
    devices: int
    period_ms: int

    @classmethod
    def from_env(cls) -> Config:
        host, _, port = os.environ.get("GATEWAY_MODBUS", f"{HOST}:5020").rpartition(":")
        return cls(
            dir=Path(os.environ.get("GATEWAY_DIR", "gateway-run")),
            modbus_host=host or HOST,
            modbus_port=int(port),
            devices=int(os.environ.get("GATEWAY_DEVICES", "6")),
            period_ms=int(os.environ.get("GATEWAY_PERIOD_MS", "100")),
        )

    def env(self) -> dict[str, str]:
        return {
            "GATEWAY_DIR": str(self.dir),
            "GATEWAY_MODBUS": f"{self.modbus_host}:{self.modbus_port}",
            "GATEWAY_DEVICES": str(self.devices),
            "GATEWAY_PERIOD_MS": str(self.period_ms),
        }


# --- the device side: pymodbus's server ---------------------------------------------------


class Devices:
    """Simulated Modbus devices, unit ids 1..count, on one pymodbus TCP server.

    A poll reads registers 0-1 (value, reads); every read at address 0 is counted.
    """

    def __init__(self, count: int) -> None:
        self.count = count
        self.reads = [0] * (count + 1)

    async def _action(
        self,
        unit: int,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: Any,
    ) -> None:
        if address == VALUE:
            self.reads[unit] += 1
        t = time.time()
        current_registers[VALUE - start_address] = int(2000 + 100 * unit + 50 * math.sin(t))
        current_registers[READS - start_address] = self.reads[unit] & 0xFFFF

    async def serve(self, host: str, port: int) -> None:
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        devices = [
            SimDevice(
                id=unit,
                simdata=[SimData(0, count=2, values=0, datatype=DataType.REGISTERS)],
                action=functools.partial(self._action, unit),
            )
            for unit in range(1, self.count + 1)
        ]
        server = ModbusTcpServer(devices, address=(host, port))
        print(f"{self.count} Modbus devices on {host}:{port}", flush=True)
        await server.serve_forever()


# --- the gateway: a Starlette app, one scheduler per worker ------------------------------


class Poller:
    """One device: its Modbus client (connected on first use) and the last reading."""

    def __init__(self, unit: int, host: str, port: int) -> None:
        self.unit, self.name = unit, f"device-{unit}"
        self.reads = 0
        self.value: int | None = None
        self._address = (host, port)
        self._client: Any = None

    async def poll(self, cycle: gridtick.Cycle) -> None:
        """One Modbus read of the device (a failure is the cycle's fault; the client is
        then dropped, so the next slot starts on a fresh connection)."""
        from pymodbus.client import AsyncModbusTcpClient

        try:
            if self._client is None:
                host, port = self._address
                self._client = AsyncModbusTcpClient(host, port=port, timeout=1, retries=0)
                if not await self._client.connect():
                    raise ConnectionError(f"no Modbus device at {host}:{port}")
            reply = await self._client.read_holding_registers(VALUE, count=2, device_id=self.unit)
            if reply.isError():
                raise RuntimeError(f"device {self.unit}: {reply}")
            self.value = reply.registers[VALUE]
            self.reads += 1
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = None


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


class Worker:
    """One uvicorn worker's scheduler, pollers and status file."""

    def __init__(self, config: Config, log: TextIO) -> None:
        self.config = config
        (config.dir / "status").mkdir(parents=True, exist_ok=True)
        self.status_path = config.dir / "status" / f"{os.getpid()}.json"
        self.sched = gridtick.Scheduler(
            name="gateway",
            timebase="realtime",
            replicas=Local(config.dir / "locks"),
            logger=json_logger(log),
            log_window=0.5,
            log_cycles=True,
        )
        self.pollers = [
            Poller(unit, config.modbus_host, config.modbus_port)
            for unit in range(1, config.devices + 1)
        ]
        for p in self.pollers:
            self.sched.add_cyclic(
                p.poll, period_ns=config.period_ms * 1_000_000, name=p.name, placement="one"
            )
        # every worker runs this one ("each", the default): what it owns, for /stats
        self.sched.add_cyclic(self.publish, period="500ms", name="status")

    def me(self) -> dict[str, Any]:
        replica = self.sched.replica_stats()
        assert replica is not None
        return {
            "pid": os.getpid(),
            "replica": replica.replica,
            "owned": list(replica.owned),
            "members": list(replica.members),
        }

    def publish(self) -> None:
        """Write this worker's ownership where the other workers read it (atomically)."""
        tmp = self.status_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.me()))
        tmp.replace(self.status_path)

    def stats(self) -> dict[str, Any]:
        me = self.me()
        owners: dict[str, Any] = {p.name: None for p in self.pollers}
        for path in sorted((self.config.dir / "status").glob("*.json")):
            with contextlib.suppress(OSError, ValueError):
                other = json.loads(path.read_text())
                if other["replica"] in me["members"]:  # a live member's (the dead's are stale)
                    for name in other["owned"]:
                        owners[name] = {"pid": other["pid"], "replica": other["replica"]}
        tasks = self.sched.stats()
        return {
            "worker": me,
            "owners": owners,
            "tasks": {
                p.name: {
                    "owner": tasks[p.name].owner,
                    "cycles": tasks[p.name].cycles,
                    "standby_slots": tasks[p.name].standby_slots,
                    "handover_slots": tasks[p.name].handover_slots,
                }
                for p in self.pollers
            },
        }

    def close(self) -> None:
        for p in self.pollers:
            p.close()
        with contextlib.suppress(OSError):
            self.status_path.unlink()


def make_app() -> Any:
    """The Starlette app; its lifespan runs the worker's scheduler."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        config = Config.from_env()
        (config.dir / "logs").mkdir(parents=True, exist_ok=True)
        path = config.dir / "logs" / f"worker-{os.getpid()}.jsonl"
        with path.open("a", buffering=1) as log:  # a line at a time: a kill loses little
            worker = Worker(config, log)
            try:
                async with worker.sched:  # joins the replica set, then ticks
                    app.state.worker = worker
                    yield
            finally:
                worker.close()

    async def stats(request: Request) -> JSONResponse:
        return JSONResponse(request.app.state.worker.stats())

    async def devices(request: Request) -> JSONResponse:
        worker: Worker = request.app.state.worker
        return JSONResponse({p.name: {"value": p.value, "reads": p.reads} for p in worker.pollers})

    return Starlette(
        routes=[Route("/stats", stats), Route("/devices", devices)], lifespan=lifespan
    )


app = make_app()


# --- the demo: devices, three workers, a kill, the audit ---------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        port: int = s.getsockname()[1]
        return port


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=2) as reply:
        return json.load(reply)


def wait_for(url: str, ready: Any, timeout: float) -> Any:
    """``GET url`` until ``ready(answer)``; the answer (``TimeoutError`` after ``timeout``)."""
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(OSError, ValueError):
            answer = get_json(url)
            if ready(answer):
                return answer
        if time.monotonic() > deadline:
            raise TimeoutError(f"{url} not ready after {timeout} s")
        time.sleep(0.1)


def start_devices(config: Config) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            str(EXAMPLES / "replicas.py"),
            "devices",
            "--port",
            str(config.modbus_port),
            "--count",
            str(config.devices),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    proc.stdout.readline()  # "N Modbus devices on host:port": listening
    return proc


def start_workers(config: Config, port: int, workers: int = 3) -> subprocess.Popen[bytes]:
    """``uvicorn replicas:app --workers N`` with the configuration in its environment."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "replicas:app",
            "--app-dir",
            str(EXAMPLES),
            "--workers",
            str(workers),
            "--host",
            HOST,
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        env={**os.environ, **config.env()},
    )


def all_owned(workers: int) -> Any:
    def ready(stats: Any) -> bool:
        return len(stats["worker"]["members"]) == workers and all(stats["owners"].values())

    return ready


def show(stats: Any) -> None:
    for name, owner in stats["owners"].items():
        print(f"  {name}: {'nobody' if owner is None else 'worker ' + str(owner['pid'])}")


def demo(args: argparse.Namespace) -> int:
    """Devices, three workers, one of them killed half-way, then the audit of the logs."""
    run_dir = Path(args.dir or tempfile.mkdtemp(prefix="gridtick-replicas-"))
    config = Config(run_dir, HOST, free_port(), args.devices, args.period_ms)
    port = free_port()
    base = f"http://{HOST}:{port}"
    devices = start_devices(config)
    server = start_workers(config, port)
    try:
        stats = wait_for(f"{base}/stats", all_owned(3), 30.0)
        print(f"3 workers, {config.devices} devices, a poll every {config.period_ms} ms:")
        show(stats)
        time.sleep(args.seconds / 2)
        owners = [o["pid"] for o in stats["owners"].values() if o is not None]
        victim = max(set(owners), key=owners.count)
        os.kill(victim, signal.SIGKILL)
        print(f"killed worker {victim} (SIGKILL)")
        stats = wait_for(
            f"{base}/stats",
            lambda s: all(o is not None and o["pid"] != victim for o in s["owners"].values()),
            10.0,
        )
        print("its devices moved:")
        show(stats)
        time.sleep(args.seconds / 2)
    finally:
        server.send_signal(signal.SIGTERM)  # a clean stop: each worker releases its devices
        with contextlib.suppress(subprocess.TimeoutExpired):
            server.wait(15)
        if server.poll() is None:
            server.kill()
        devices.terminate()
        devices.communicate()  # and its stdout closed
    logs = sorted(str(p) for p in (run_dir / "logs").glob("*.jsonl"))
    print(f"gridtick audit {' '.join(logs)}")
    return subprocess.call([sys.executable, "-m", "gridtick", "audit", *logs])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    dev = sub.add_parser("devices", help="the simulated Modbus devices (pymodbus server)")
    dev.add_argument("--host", default=HOST)
    dev.add_argument("--port", type=int, default=5020)
    dev.add_argument("--count", type=int, default=6)
    run = sub.add_parser("demo", help="devices, 3 workers, a kill, the audit")
    run.add_argument("--dir", default=None, help="logs, status and locks (default: a temp dir)")
    run.add_argument("--devices", type=int, default=6)
    run.add_argument("--period-ms", type=int, default=100)
    run.add_argument("--seconds", type=float, default=6.0, help="how long it runs")
    args = parser.parse_args()
    if args.command == "devices":
        simulator = Devices(args.count)
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(simulator.serve(args.host, args.port))
    else:
        sys.exit(demo(args))


if __name__ == "__main__":
    main()
