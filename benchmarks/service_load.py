"""A 1 kHz task beside a busy aiohttp service: shared loop, own thread or own process.

Each run is a fresh subprocess: an aiohttp server (every request burns about
300 µs of CPU in its handler) loaded by N keep-alive HTTP clients running in a
load-generator process of their own (aiohttp's client, over loopback), and a
1 kHz gridtick task with an empty body placed one of three ways:

* ``shared``: ``async with sched:`` in the server's own event loop;
* ``thread``: ``sched.run_in_thread()`` (its own loop, switch interval 200 µs);
* ``process``: ``gridtick.Worker`` (a child process, target ``service_load:build``);
* ``tickfirst``: ``shared`` with the ``benchmarks/tick_first.py`` prototype (a due
  tick served at the loop's next callback boundary), for its evaluation only.

Each set-up runs without and with ``priority=`` (SCHED_FIFO on the task's
thread: for ``shared`` that is the server's loop thread). A priority the system
refuses (``RealtimeError``) is reported as "n/a". Per run: the task's lateness
p50/p99/p99.9, skipped slots of all slots (runs + skipped), and the requests per
second the service answered while the task ran. Runs are interleaved: every
round runs every (clients, set-up, priority) once, in an order rotated each
round; the table shows the median over rounds and the spread [min, max].

    python benchmarks/service_load.py [--duration 4] [--rounds 3] [--clients 1,4,16]
        [--setups shared,thread,process] [--priority 50] [--loop asyncio] [--json FILE]

``--clients 0`` adds an idle run (no load generator). One run alone, printing
its result as one JSON line (what each round's subprocess does; CI uses it)::

    python benchmarks/service_load.py --one process --clients 16 --priority 50 --duration 3
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gridtick

HERE = Path(__file__).resolve()
HOST = "127.0.0.1"
MS = 1_000_000
WARMUP_S = 0.5  # load running before the task starts
RESULT = "RESULT "  # the prefix of a run's JSON line on stdout
SETUPS = ("shared", "thread", "process", "tickfirst")


# ---------------------------------------------------------------------- the task


def build(
    image: object = None, *, priority: int | None = None, logger: Any = None
) -> gridtick.Scheduler:
    """The scheduler under test: one 1 kHz task ``tick`` with an empty body.

    The ``gridtick.Worker`` target (``service_load:build``); for ``shared`` and
    ``thread`` it is called in the service's process with ``priority``.
    """
    sched = gridtick.Scheduler(name="load", log_window=None, priority=priority, logger=logger)
    sched.add_cyclic(lambda: None, period_ns=MS, name="tick")
    return sched


def burn(us: int) -> None:
    """Spend ``us`` µs of this thread's CPU time (a request handler's work)."""
    end = time.thread_time_ns() + us * 1000
    while time.thread_time_ns() < end:
        pass


class _Quiet:
    """A structlog-shaped logger that drops everything (stdout carries the result)."""

    def bind(self, **_: object) -> _Quiet:
        return self

    def _drop(self, *_: object, **__: object) -> None:
        pass

    debug = info = warning = error = critical = exception = _drop


# ---------------------------------------------------------------------- load generator


async def generate_load(port: int, clients: int) -> None:
    """``clients`` keep-alive clients, each sending GET / back to back, until killed."""
    import aiohttp

    url = f"http://{HOST}:{port}/"
    ready = 0

    async def client(session: aiohttp.ClientSession) -> None:
        nonlocal ready
        first = True
        while True:
            async with session.get(url) as response:
                await response.read()
            if first:
                first = False
                ready += 1
                if ready == clients:
                    print("ready", flush=True)

    connector = aiohttp.TCPConnector(limit=clients, force_close=False)
    async with aiohttp.ClientSession(connector=connector) as session:
        await asyncio.gather(*(client(session) for _ in range(clients)))


# ---------------------------------------------------------------------- one run


async def one_run(
    setup: str, clients: int, priority: int | None, duration: float, burn_us: int, loop: str
) -> dict[str, Any]:
    """Server + load + task for ``duration`` s; the task's figures and the request rate."""
    from aiohttp import web

    served = 0

    async def handle(request: web.Request) -> web.Response:
        nonlocal served
        burn(burn_us)
        served += 1
        return web.Response(text="ok")

    app = web.Application()
    app.router.add_get("/", handle)
    runner = web.AppRunner(app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, HOST, 0)
    await site.start()
    port = runner.addresses[0][1]
    load: asyncio.subprocess.Process | None = None
    result: dict[str, Any] = {
        "setup": setup,
        "clients": clients,
        "priority": priority,
        "duration_s": duration,
        "burn_us": burn_us,
        "loop": loop,
    }
    try:
        if clients:
            load = await asyncio.create_subprocess_exec(
                sys.executable,
                str(HERE),
                "--load",
                str(port),
                "--clients",
                str(clients),
                stdout=asyncio.subprocess.PIPE,
            )
            assert load.stdout is not None
            line = await asyncio.wait_for(load.stdout.readline(), 30)
            if line.strip() != b"ready":
                raise RuntimeError(f"load generator did not start (printed {line!r})")
        await asyncio.sleep(WARMUP_S)
        try:
            stats, rate = await _measure(setup, priority, duration, loop, lambda: served)
        except gridtick.RealtimeError as exc:
            return {**result, "status": "n/a", "reason": str(exc).splitlines()[0]}
    finally:
        if load is not None:
            if load.returncode is None:
                load.kill()
            await load.wait()
        await runner.cleanup()
    tick = stats["tick"]
    slots = tick.cycles + tick.skipped_slots
    return {
        **result,
        "status": "ok",
        "p50_ns": tick.lateness.p50_ns,
        "p99_ns": tick.lateness.p99_ns,
        "p999_ns": tick.lateness.p999_ns,
        "max_ns": tick.lateness.max_ns,
        "cycles": tick.cycles,
        "skipped": tick.skipped_slots,
        "slots": slots,
        "skipped_pct": 100.0 * tick.skipped_slots / slots if slots else 0.0,
        "req_per_s": rate,
        # the task's lateness split (shared loop on asyncio; None where not measured)
        "lateness_split": None if tick.lateness_split is None else tick.lateness_split.to_dict(),
    }


async def _measure(
    setup: str, priority: int | None, duration: float, loop: str, served: Any
) -> tuple[dict[str, gridtick.TaskStats], float]:
    """Run the task the ``setup`` way; its final statistics and the requests/s meanwhile."""
    if setup == "shared":
        sched = build(priority=priority, logger=_Quiet())
        async with sched:
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
        return sched.stats(), (n1 - n0) / (t1 - t0)
    if setup == "tickfirst":
        from tick_first import install, uninstall

        sched = build(priority=priority, logger=_Quiet())
        async with sched:
            queue = install(asyncio.get_running_loop(), sched)
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
            uninstall(asyncio.get_running_loop())
        print(f"tickfirst: {queue.early} ticks served ahead of callbacks", file=sys.stderr)
        return sched.stats(), (n1 - n0) / (t1 - t0)
    if setup == "thread":
        sched = build(priority=priority, logger=_Quiet())
        async with sched.run_in_thread(loop=loop) as run:
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
        return run.scheduler.stats(), (n1 - n0) / (t1 - t0)
    if setup == "process":
        worker = gridtick.Worker(
            "service_load:build", priority=priority, loop=loop, logger=_Quiet()
        )
        async with worker:
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
        return worker.stats(), (n1 - n0) / (t1 - t0)
    raise ValueError(f"unknown set-up {setup!r}")


# ---------------------------------------------------------------------- rounds and the table


def _spawn_one(args: argparse.Namespace, setup: str, clients: int, prio: int | None) -> Any:
    cmd = [
        sys.executable,
        str(HERE),
        "--one",
        setup,
        "--clients",
        str(clients),
        "--duration",
        str(args.duration),
        "--burn-us",
        str(args.burn_us),
        "--loop",
        args.loop,
    ]
    if prio is not None:
        cmd += ["--priority", str(prio)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.duration + 120)
    for line in proc.stdout.splitlines():
        if line.startswith(RESULT):
            return json.loads(line.removeprefix(RESULT))
    raise RuntimeError(f"run {cmd[3:]} failed (exit {proc.returncode}):\n{proc.stderr}")


def _us(ns: float) -> str:
    return f"{ns / 1e3:.0f} µs" if ns < 999_500 else f"{ns / 1e6:.1f} ms"


def _cell(values: list[float], fmt: Any) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return fmt(med)
    return f"{fmt(med)} [{fmt(min(values))}, {fmt(max(values))}]"


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (clients, set-up, priority): medians and [min, max] over rounds."""
    keys: list[tuple[int, str, int | None]] = []
    for r in results:
        key = (r["clients"], r["setup"], r["priority"])
        if key not in keys:
            keys.append(key)
    rows = []
    for key in keys:
        clients, setup, prio = key
        runs = [r for r in results if (r["clients"], r["setup"], r["priority"]) == key]
        ok = [r for r in runs if r["status"] == "ok"]
        row: dict[str, Any] = {"clients": clients, "setup": setup, "priority": prio}
        row["rounds"] = len(ok)
        if not ok:
            row["status"] = "n/a"
            row["reason"] = runs[0].get("reason", "")
        else:
            row["status"] = "ok"
            for field in ("p50_ns", "p99_ns", "p999_ns", "skipped", "slots", "req_per_s"):
                values = [r[field] for r in ok]
                row[field] = {
                    "median": statistics.median(values),
                    "min": min(values),
                    "max": max(values),
                }
            row["skipped_pct_median"] = 100.0 * row["skipped"]["median"] / row["slots"]["median"]
        rows.append(row)
    return rows


def table(rows: list[dict[str, Any]], results: list[dict[str, Any]]) -> str:
    """The summary as a Markdown table: median [min, max] over rounds."""
    lines = [
        "| clients | set-up | p50 | p99 | p99.9 | skipped of slots | req/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        label = row["setup"] + (f" + FIFO {row['priority']}" if row["priority"] else "")
        if row["status"] != "ok":
            lines.append(f"| {row['clients']} | {label} | n/a | n/a | n/a | n/a | n/a |")
            continue
        ok = [
            r
            for r in results
            if (r["clients"], r["setup"], r["priority"])
            == (row["clients"], row["setup"], row["priority"])
            and r["status"] == "ok"
        ]

        def col(field: str, fmt: Any, runs: list[dict[str, Any]] = ok) -> str:
            return _cell([r[field] for r in runs], fmt)

        skipped = col("skipped", lambda v: f"{v:.0f}")
        slots = statistics.median(r["slots"] for r in ok)
        pct = row["skipped_pct_median"]
        lines.append(
            f"| {row['clients']} | {label} | {col('p50_ns', _us)} | {col('p99_ns', _us)} | "
            f"{col('p999_ns', _us)} | {skipped} of {slots:.0f} ({pct:.1f} %) | "
            f"{col('req_per_s', lambda v: f'{v:.0f}')} |"
        )
    return "\n".join(lines)


def rounds(args: argparse.Namespace) -> None:
    clients = [int(c) for c in args.clients.split(",") if c.strip()]
    setups = [s.strip() for s in args.setups.split(",") if s.strip()]
    for s in setups:
        if s not in SETUPS:
            raise SystemExit(f"--setups: unknown set-up {s!r} ({', '.join(SETUPS)})")
    fifo = 50 if args.priority is None else args.priority
    prios: list[int | None] = [None, fifo] if fifo else [None]
    plan = [(s, c, p) for c in clients for s in setups for p in prios]
    results: list[dict[str, Any]] = []
    began = time.monotonic()
    for k in range(args.rounds):
        shift = k * len(plan) // max(args.rounds, 1)
        for setup, c, prio in plan[shift:] + plan[:shift]:
            r = _spawn_one(args, setup, c, prio)
            r["round"] = k + 1
            results.append(r)
            what = f"round {k + 1}  {setup:<7} {'FIFO' if prio else '    '} {c:>2} clients"
            if r["status"] == "ok":
                print(
                    f"{what}: p50 {_us(r['p50_ns'])}  p99 {_us(r['p99_ns'])}  "
                    f"p99.9 {_us(r['p999_ns'])}  skipped {r['skipped']} of {r['slots']}  "
                    f"{r['req_per_s']:.0f} req/s",
                    flush=True,
                )
            else:
                print(f"{what}: n/a ({r['reason']})", flush=True)
    rows = summarise(results)
    print(
        f"\n1 kHz task beside an aiohttp server ({args.burn_us} µs CPU per request), "
        f"{args.duration:g} s per run, {args.rounds} interleaved rounds, loop {args.loop}, "
        f"{os.cpu_count()} CPUs, Python {sys.version.split()[0]}; "
        f"median [min, max] over rounds ({time.monotonic() - began:.0f} s in all):\n"
    )
    print(table(rows, results))
    if args.json:
        Path(args.json).write_text(
            json.dumps({"options": vars(args), "runs": results, "summary": rows}, indent=1)
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="seconds per run")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--clients", default="1,4,16", help="comma-separated; 0 = no load")
    parser.add_argument("--setups", default="shared,thread,process")
    parser.add_argument(
        "--priority",
        type=int,
        help="SCHED_FIFO priority of the runs with one (default 50; 0: runs without only); "
        "with --one: the run's priority (default none)",
    )
    parser.add_argument("--burn-us", type=int, default=300, help="CPU µs per request")
    parser.add_argument("--loop", choices=["asyncio", "uvloop"], default="asyncio")
    parser.add_argument("--json", help="write every run and the summary to this file")
    parser.add_argument("--table", metavar="FILE", help="print the table of a --json file")
    parser.add_argument("--one", choices=SETUPS, help=argparse.SUPPRESS)
    parser.add_argument("--load", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.load is not None:
        asyncio.run(generate_load(args.load, int(args.clients)))
    elif args.table is not None:
        saved = json.loads(Path(args.table).read_text())
        print(table(saved["summary"], saved["runs"]))
    elif args.one is not None:
        factory = gridtick.loop_factory(args.loop)
        with asyncio.Runner(loop_factory=factory) as runner:
            prio = args.priority or None
            r = runner.run(
                one_run(args.one, int(args.clients), prio, args.duration, args.burn_us, args.loop)
            )
        print(RESULT + json.dumps(r), flush=True)
    else:
        rounds(args)


if __name__ == "__main__":
    main()
