"""examples/gateway.py: pollers added, re-timed, paused and removed over real HTTP on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import aiohttp
import pytest

from helpers import read_until

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "gateway.py"
MS = 1_000_000
LIVE_EVENTS = {"task_added", "task_removed", "task_paused", "task_resumed", "task_rescheduled"}
BASE_PERIOD_REFUSED = (
    "`period` would make the base period (the gcd of every period and non-zero offset) "
    "50000 ns, below `min_base_period` 100000 ns"
)


def load_example() -> ModuleType:
    """examples/gateway.py as a module (examples/ is not a package)."""
    spec = importlib.util.spec_from_file_location("gateway_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def gateway_process(log: Path) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """The gateway on a free port, logging to ``log``; killed if the test leaves it running."""
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLE), "--port", "0", "--log", str(log)],
        cwd=log.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        bufsize=0,
    )
    try:
        port = int(read_until(proc, r"listening on http://127\.0\.0\.1:(\d+)/", 15.0)[1])
        yield proc, f"http://127.0.0.1:{port}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def stop(proc: subprocess.Popen[bytes]) -> str:
    """SIGINT, as Ctrl-C: the gateway must exit 0 without a traceback; its stdout."""
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err, err.decode()
    return out.decode()


async def call(
    http: aiohttp.ClientSession, method: str, path: str, body: object = None, *, raw: str = ""
) -> tuple[int, Any]:
    """One request (a JSON body, or ``raw`` text); the status and the decoded JSON answer."""
    data = raw if raw else None if body is None else json.dumps(body)
    async with http.request(method, path, data=data) as response:
        return response.status, await response.json(content_type=None)


async def until_connections(http: aiohttp.ClientSession, expected: int) -> int:
    """Wait (2 s at most) for the simulator to see ``expected`` open connections."""
    deadline = time.monotonic() + 2.0
    while True:
        _, devices = await call(http, "GET", "/devices")
        if devices["connections"] == expected or time.monotonic() > deadline:
            return int(devices["connections"])
        await asyncio.sleep(0.02)


def slot_bounds(before: float, after: float, window: tuple[float, float], p: float) -> range:
    """Slots of period ``p`` s a change could span: it took effect in ``[before, ..]`` and
    ended in ``[.., after]``, ``window`` being the innermost known instants."""
    low = math.floor((window[1] - window[0]) / p) - 1
    return range(max(0, low), math.ceil((after - before) / p) + 2)


async def live_scenario(base: str) -> dict[str, Any]:
    """Drive the gateway as an operator would; the figures the test checks afterwards."""
    seen: dict[str, Any] = {}
    timeout = aiohttp.ClientTimeout(total=5)
    async with aiohttp.ClientSession(base, timeout=timeout) as http:
        t0 = time.monotonic()
        _, first = await call(http, "GET", "/stats")
        seen["control_first"], seen["control_from"] = first["control"], (t0, time.monotonic())
        t_add = time.monotonic()
        status, pump = await call(http, "POST", "/pollers", {"name": "pump", "period": "20ms"})
        assert status == 201, pump
        assert (pump["stats"]["period_ns"], pump["stats"]["cycles"]) == (20 * MS, 0)
        status, valve = await call(http, "POST", "/pollers", {"name": "valve", "period": 0.01})
        assert status == 201, valve
        assert valve["stats"]["period_ns"] == 10 * MS
        assert await until_connections(http, 2) == 2
        await asyncio.sleep(0.3)

        t0 = time.monotonic()
        status, pump = await call(http, "PATCH", "/pollers/pump", {"period": "5ms"})
        t1 = time.monotonic()
        assert status == 200, pump  # applied now, or after the run in flight (if one is)
        seen["retime"] = (t0, t1)
        seen["pump_cycles_at_retime"] = pump["stats"]["cycles"]

        t0 = time.monotonic()
        status, valve = await call(http, "PATCH", "/pollers/valve", {"paused": True})
        t1 = time.monotonic()
        assert status == 200, valve
        assert valve["stats"]["paused"] is True
        await asyncio.sleep(0.3)
        _, paused_view = await call(http, "GET", "/pollers")
        await asyncio.sleep(0.1)
        _, still_paused = await call(http, "GET", "/pollers")
        t2 = time.monotonic()
        status, valve = await call(http, "PATCH", "/pollers/valve", {"paused": False})
        t3 = time.monotonic()
        assert status == 200, valve
        assert valve["stats"]["paused"] is False
        seen["paused_view"], seen["still_paused"] = paused_view["valve"], still_paused["valve"]
        seen["retimed"] = still_paused["pump"]["stats"]
        seen["pause"] = (t0, t1, t2, t3)
        await asyncio.sleep(0.2)

        t0 = time.monotonic()
        status, removed = await call(http, "DELETE", "/pollers/pump")
        t1 = time.monotonic()
        assert status == 200, removed
        seen["removed"], seen["remove"], seen["t_add"] = removed, (t0, t1), t_add
        assert await until_connections(http, 1) == 1  # its connection was closed

        t0 = time.monotonic()
        _, seen["stats"] = await call(http, "GET", "/stats")
        seen["control_to"] = (t0, time.monotonic())
        _, seen["pollers"] = await call(http, "GET", "/pollers")
        status, readded = await call(http, "POST", "/pollers", {"name": "pump", "period": "20ms"})
        assert status == 201, readded
        seen["readded"] = readded
    return seen


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str, Path]:
    """One run of the scenario, stopped with SIGINT: what it saw, its stdout, its log."""
    log = tmp_path_factory.mktemp("gateway") / "gateway.jsonl"
    with gateway_process(log) as (proc, base):
        seen = asyncio.run(live_scenario(base))
        out = stop(proc)
    return seen, out, log


@pytest.mark.realtime
def test_gateway_live_task_set(live_run: tuple[dict[str, Any], str, Path]) -> None:
    """Add, re-time, pause/resume and delete pollers over HTTP; stats and log agree."""
    seen, out, log = live_run

    # valve, paused: not one run between two reads 100 ms apart, and every run did its
    # request/response with the device, but for those cancelled at their budget (overruns:
    # on a loaded machine a stalled loop can hold a 10 ms round trip past it).
    before, after = seen["paused_view"], seen["still_paused"]
    ran = before["stats"]["cycles"]
    assert ran == after["stats"]["cycles"] > 0
    assert ran - before["stats"]["overruns"] <= before["device"]["reads"] <= ran, before
    assert before["stats"]["faults"] == 0
    t0, t1, t2, t3 = seen["pause"]
    valve = seen["stats"]["valve"]
    assert valve["paused_slots"] in slot_bounds(t0, t3, (t1, t2), 0.010)
    assert valve["cycles"] > after["stats"]["cycles"]  # resumed
    assert seen["pollers"]["valve"]["device"]["reads"] >= after["stats"]["cycles"]

    retimed = seen["retimed"]
    assert (retimed["period_ns"], retimed["segment"], retimed["paused"]) == (5 * MS, 1, False)

    # pump, removed: the answer carries its final stats, over both segments.
    removed = seen["removed"]["stats"]
    assert (removed["name"], removed["period_ns"], removed["segment"]) == ("pump", 5 * MS, 1)
    assert removed["cycles"] > seen["pump_cycles_at_retime"]
    slots = removed["cycles"] + removed["skipped_slots"]
    (r0, r1), (d0, d1) = seen["retime"], seen["remove"]
    old = slot_bounds(seen["t_add"], r1, (seen["t_add"], r0), 0.020)
    new = slot_bounds(r0, d1, (r1, d0), 0.005)
    assert old.start + new.start <= slots < old.stop + new.stop
    assert "pump" not in seen["pollers"]
    assert seen["readded"]["stats"]["cycles"] == 0  # a new task, fresh statistics

    # control: ran all along, on its grid; every 1 ms slot between two reads of /stats
    # is a cycle or a skipped slot, and most of them ran, on time.
    first, control = seen["control_first"], seen["stats"]["control"]
    assert set(seen["stats"]) == {"control", "valve"}
    assert (control["period_ns"], control["paused_slots"], control["segment"]) == (MS, 0, 0)
    cycles = control["cycles"] - first["cycles"]
    skipped = control["skipped_slots"] - first["skipped_slots"]
    (f0, f1), (l0, l1) = seen["control_from"], seen["control_to"]
    assert cycles + skipped in slot_bounds(f0, l1, (f1, l0), 0.001)
    # Generous: with the 2-core VM loaded by other work (load 3-5) 5-40 % were seen skipped,
    # 2-5 % when it was quiet; a 1 ms lateness median would mean the grid was lost.
    assert skipped < cycles
    assert control["lateness"]["p50_ns"] < MS

    assert "final statistics" in out
    events = [json.loads(line) for line in log.read_text().splitlines()]
    changes: dict[str, list[str]] = {}
    for e in events:
        if e["event"] in LIVE_EVENTS:
            changes.setdefault(e["task"], []).append(e["event"])
    assert changes == {
        "pump": ["task_added", "task_rescheduled", "task_removed", "task_added"],
        "valve": ["task_added", "task_paused", "task_resumed"],
    }
    (gone,) = [e for e in events if e["event"] == "task_removed"]
    assert gone["cycles"] == removed["cycles"]
    (resumed,) = [e for e in events if e["event"] == "task_resumed"]
    assert resumed["paused_slots"] == valve["paused_slots"]


@pytest.mark.realtime
def test_gateway_log_passes_audit(live_run: tuple[dict[str, Any], str, Path]) -> None:
    """`gridtick audit` of the gateway's log: exit 0, every slot of every task accounted."""
    _, _, log = live_run
    # The default drift limit: the pollers' segments are a few dozen cycles long, and a late
    # wake that tilts their least-squares slope widens its interval as much (never drifting).
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(log), "--json", "-"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr
    report = json.loads(audit.stdout)
    tasks = {t["task"]: t for t in report["tasks"]}
    assert {"control", "pump", "valve"} <= set(tasks)
    assert {t["slot_accounting"]["status"] for t in report["tasks"]} == {"ok"}
    assert {t["verdict"] for t in report["tasks"]} <= {"bounded", "n/a"}
    control = tasks["control"]  # ~1000 cycles: an interval, and it reaches within the limit
    assert control["verdict"] == "bounded" and control["drift_ci_ns_per_cycle"] is not None
    assert abs(control["drift_ns_per_cycle"]) - control["drift_ci_ns_per_cycle"] <= 1000


async def rejected_requests(base: str) -> None:
    """Each bad request gets its status and message, and changes nothing."""
    timeout = aiohttp.ClientTimeout(total=5)
    async with aiohttp.ClientSession(base, timeout=timeout) as http:
        status, _ = await call(http, "POST", "/pollers", {"name": "pump", "period": "20ms"})
        assert status == 201
        _, before = await call(http, "GET", "/pollers")

        cases: list[tuple[str, str, object, int, str]] = [
            ("POST", "/pollers", {"name": "pump", "period": 1}, 409, "`name` 'pump' is al"),
            ("POST", "/pollers", {"name": "control", "period": 1}, 409, "`name` 'control' is"),
            ("POST", "/pollers", {"name": "x", "period": "-5ms"}, 400, "`period` must be pos"),
            ("POST", "/pollers", {"name": "x", "period": -0.005}, 400, "`period` must be pos"),
            ("POST", "/pollers", {"name": "x", "period": "2 parsecs"}, 400, "`period` has an u"),
            ("POST", "/pollers", {"name": "x", "period": "150us"}, 400, BASE_PERIOD_REFUSED),
            ("POST", "/pollers", {"name": "x", "period": True}, 400, "`period` must be sec"),
            ("POST", "/pollers", {"name": "a b", "period": 1}, 400, "`name` must be 1-64"),
            ("POST", "/pollers", {"name": "x"}, 400, "missing field(s) period"),
            ("POST", "/pollers", [1], 400, "the body must be a JSON object"),
            ("PATCH", "/pollers/nope", {"paused": True}, 404, "no poller named 'nope'"),
            ("PATCH", "/pollers/control", {"paused": True}, 404, "no poller named 'control'"),
            ("DELETE", "/pollers/nope", None, 404, "no poller named 'nope'"),
            ("PATCH", "/pollers/pump", {"paused": "yes"}, 400, "`paused` must be true or f"),
            ("PATCH", "/pollers/pump", {"period": "0ms"}, 400, "`period` must be positive"),
            ("PATCH", "/pollers/pump", {"period": "1ms", "paused": 1}, 400, "`paused` must"),
            ("PATCH", "/pollers/pump", {}, 400, "give `period` and/or `paused`"),
            ("PATCH", "/pollers/pump", {"speed": 2}, 400, "unknown field(s) speed"),
        ]
        for method, path, body, expected, message in cases:
            status, answer = await call(http, method, path, body)
            assert (status, answer["error"][: len(message)]) == (expected, message), (path, body)
        status, answer = await call(http, "POST", "/pollers", raw="{not json")
        assert status == 400
        assert answer["error"].startswith("the body must be JSON")

        _, after = await call(http, "GET", "/pollers")
        assert set(after) == {"pump"}
        for field in ("period_ns", "segment", "paused", "paused_slots"):
            assert after["pump"]["stats"][field] == before["pump"]["stats"][field], field
        _, stats = await call(http, "GET", "/stats")
        assert set(stats) == {"control", "pump"}
        assert await until_connections(http, 1) == 1  # no connection left by a rejected add
        async with http.put("/pollers") as response:
            assert response.status == 405


@pytest.mark.realtime
def test_gateway_rejects_bad_requests(tmp_path: Path) -> None:
    """404 unknown poller, 409 name in use, 400 bad body or period with gridtick's message."""
    with gateway_process(tmp_path / "gateway.jsonl") as (proc, base):
        asyncio.run(rejected_requests(base))
        stop(proc)


@pytest.mark.asyncio
async def test_poller_talks_to_device_and_reconnects() -> None:
    """One READ per poll over loopback TCP; a lost device is a fault, the next poll reconnects."""
    example = load_example()
    simulator = example.DeviceSimulator()
    port = await simulator.start("127.0.0.1")
    poller = example.Poller("p", "127.0.0.1", port)
    try:
        for _ in range(3):
            await poller.poll()
        assert (poller.reads, simulator.requests, simulator.connections) == (3, 3, 1)
        assert 20.0 < poller.value < 22.5  # device 1: 21 ± a 0.5 swing and a little noise
        await simulator.close()
        with pytest.raises(ConnectionError):  # the device hung up: this cycle's fault
            await poller.poll()
        restarted = example.DeviceSimulator()
        await restarted.start("127.0.0.1", port)
        try:
            await poller.poll()
            assert (poller.reads, restarted.requests, restarted.connections) == (4, 1, 1)
        finally:
            poller.close()
            await restarted.close()
    finally:
        poller.close()
        await simulator.close()


@contextlib.asynccontextmanager
async def in_process_gateway() -> Any:
    """The gateway's app, scheduler (on virtual time) and simulator in this process."""
    from aiohttp.test_utils import TestClient, TestServer

    from gridtick.testing import VirtualTime

    example = load_example()
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    simulator = example.DeviceSimulator()
    gateway = example.Gateway(sched, "127.0.0.1", await simulator.start("127.0.0.1"))
    sched.add_cyclic(gateway.control, period_ns=MS, name="control", group="control")
    await sched.__aenter__()
    client = TestClient(TestServer(example.make_app(gateway, simulator)))
    await client.start_server()
    try:
        yield client, sched
    finally:
        await client.close()
        await sched.__aexit__(None, None, None)
        gateway.close()
        await simulator.close()
        await asyncio.sleep(0.05)  # the device side's handlers see their connections close


async def answer(client: Any, method: str, path: str, body: object = None) -> tuple[int, Any]:
    """One request to the in-process gateway: its status and its JSON answer."""
    data = None if body is None else json.dumps(body)
    async with client.request(method, path, data=data) as response:
        assert response.content_type == "application/json", await response.text()
        return response.status, await response.json()


@pytest.mark.asyncio
async def test_patch_with_the_same_period_keeps_the_segment() -> None:
    """PATCH with the period a poller has (as text or seconds) keeps its telemetry segment;
    a new period starts the next one."""
    async with in_process_gateway() as (client, sched):
        status, _ = await answer(client, "POST", "/pollers", {"name": "pump", "period": "20ms"})
        assert status == 201
        for period in ("20ms", 0.02, "20000us"):
            status, pump = await answer(client, "PATCH", "/pollers/pump", {"period": period})
            assert (status, pump["stats"]["segment"]) == (200, 0), period
        status, pump = await answer(client, "PATCH", "/pollers/pump", {"period": "5ms"})
        assert (status, pump["stats"]["period_ns"], pump["stats"]["segment"]) == (200, 5 * MS, 1)
        assert sched.stats()["pump"].segment == 1


@pytest.mark.asyncio
async def test_get_one_poller_and_json_errors() -> None:
    """GET /pollers/{name} answers one poller (404 for another name); an unknown path is a
    JSON 404 and an unknown method a JSON 405 naming the allowed ones."""
    async with in_process_gateway() as (client, _):
        await answer(client, "POST", "/pollers", {"name": "pump", "period": "20ms"})
        status, pump = await answer(client, "GET", "/pollers/pump")
        assert (status, pump["name"], pump["stats"]["period_ns"]) == (200, "pump", 20 * MS)
        assert set(pump) == {"name", "device", "stats"}
        status, missing = await answer(client, "GET", "/pollers/valve")
        assert (status, missing) == (404, {"error": "no poller named 'valve'"})
        status, no_route = await answer(client, "GET", "/nope")
        assert (status, no_route) == (404, {"error": "GET /nope: Not Found"})
        async with client.put("/pollers") as response:
            assert (response.status, response.content_type) == (405, "application/json")
            error = (await response.json())["error"]
            assert error.startswith("PUT /pollers: Method Not Allowed (allowed: ")
            assert {"GET", "POST"} <= set(response.headers["Allow"].split(","))
