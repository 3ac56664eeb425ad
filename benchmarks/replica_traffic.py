"""Replicas over etcd and Redis: background CPU per replica, and the handover after a kill.

``cpu``: two replica processes, each a realtime-timebase scheduler with 100
``placement="one"`` tasks of period 1.5 s (just under the ttl of 2 s; the runs of an
empty body cost little), on a real etcd or Redis. Each process measures its own CPU time
(every thread: the client's too) over ``--window`` seconds once both have joined;
against a baseline of two schedulers without ``replicas=`` running 50 tasks each (what a
replica owns). Rounds interleave the coordinators; medians and spread are printed.

``loop``: the coordinator alone, driven as the scheduler's background task drives it
(renew every ttl / 3, ``members()`` after every ``changed()``), ttl 2 s, two members
holding 50 of the 100 tasks each: the CPU time per member over ``--window`` seconds.

``handover``: two replica processes with ``ttl`` 1 s and ``--tasks`` (20) "one" tasks of period
``--period`` (default 100 ms); one is SIGKILLed; the survivor reports the nominal time of
every run, so the handover of each task it took over is its first run after the kill
minus the kill.
The bound of SPEC §14 is ttl + one period (the issue's figure: ttl + 2 periods).

Run::

    python benchmarks/replica_traffic.py cpu --rounds 3 --window 20
    python benchmarks/replica_traffic.py handover --rounds 3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

TASKS = 100


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def coordinator(kind: str, endpoint: str, ttl: str) -> Any:
    from gridtick import replicas

    if kind == "etcd":
        return replicas.Etcd(endpoint, ttl=ttl, prefix="bench/")
    if kind == "redis":
        return replicas.Redis(endpoint, ttl=ttl, prefix="bench:")
    return None


def child(args: argparse.Namespace) -> None:
    """One replica: run, measure, print one JSON object."""
    import asyncio

    from _twoproc import quiet_logger

    import gridtick

    coord = coordinator(args.kind, args.endpoint, args.ttl)
    sched = gridtick.Scheduler(
        name=args.group,
        timebase="realtime",
        replicas=coord,
        replica_timeout=30.0,  # joining takes a round of acquisitions: slow under load
        logger=quiet_logger(),
        log_window=None,
    )
    runs: dict[str, list[int]] = {}
    placement = "each" if coord is None else "one"

    def make(name: str) -> Any:
        mine = runs.setdefault(name, [])

        def body(cycle: gridtick.Cycle) -> None:
            mine.append(cycle.nominal_ns)

        return body

    for i in range(args.tasks):
        sched.add_cyclic(
            make(f"t{i:03}"), period=args.period, name=f"t{i:03}", placement=placement
        )
    result: dict[str, Any] = {}

    async def ready() -> None:
        """Print ``ready`` once this replica runs "one" tasks in a set of two."""
        while True:
            stats = sched.replica_stats()
            two = stats is not None and len(stats.members) >= 2 and bool(stats.owned)
            if two and stats is not None and all(runs[name] for name in stats.owned):
                print("ready", flush=True)
                return
            await asyncio.sleep(0.05)

    async def main() -> None:
        runner = asyncio.ensure_future(sched.run())
        if coord is not None:
            readiness = asyncio.ensure_future(ready())
        await asyncio.sleep(args.settle)
        wall0, cpu0 = time.monotonic(), cpu_s()
        ended = asyncio.Event()  # SIGINT ends the window early
        asyncio.get_running_loop().add_signal_handler(signal.SIGINT, ended.set)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(ended.wait(), args.window)
        wall1, cpu1 = time.monotonic(), cpu_s()
        result["cpu_percent"] = 100 * (cpu1 - cpu0) / (wall1 - wall0)
        if coord is not None:
            readiness.cancel()
        stats = sched.replica_stats()
        if stats is not None:
            result["owned"] = len(stats.owned)
            result["members"] = len(stats.members)
            result["renewals"] = stats.renewals
            result["errors"] = stats.errors
            result["lease_lost"] = stats.lease_lost
        result["runs_ns"] = runs if args.record else {}
        sched.stop()
        await runner

    with asyncio.Runner(loop_factory=gridtick.loop_factory("asyncio")) as runner:
        runner.run(main())
    json.dump(result, sys.stdout)


def loop_child(args: argparse.Namespace) -> None:
    """One member driving its coordinator like the scheduler's background task."""
    import asyncio

    async def main() -> None:
        coord = coordinator(args.kind, args.endpoint, args.ttl)
        await coord.join(args.group, f"m{args.index}", time.time_ns, timeout=10)
        valid_until = 0
        next_renew = 0
        rounds = renewals = 0

        async def renew_if_due() -> None:
            nonlocal valid_until, next_renew, renewals
            if time.time_ns() >= next_renew:
                sent = await coord.renew()
                renewals += 1
                valid_until = sent + coord.ttl_ns - coord.guard_ns
                next_renew = time.time_ns() + coord.ttl_ns // 3

        await renew_if_due()
        owned = 0
        for i in range(args.index, args.tasks, 2):
            await renew_if_due()
            owned += (await coord.acquire(f"t{i:03}")) is not None
        loop = asyncio.get_running_loop()
        start = loop.time()
        measuring = False
        wall0 = cpu0 = 0.0
        while True:
            now = loop.time()
            if not measuring and now - start >= args.settle:
                measuring, wall0, cpu0 = True, time.monotonic(), cpu_s()
                rounds = renewals = 0
            if measuring and time.monotonic() - wall0 >= args.window:
                break
            await renew_if_due()
            await coord.members()
            rounds += 1
            wait = max(next_renew - time.time_ns(), 1_000_000) / 1e9
            await coord.changed(wait)
        wall1, cpu1 = time.monotonic(), cpu_s()
        await coord.leave()
        await coord.close()
        json.dump(
            {
                "cpu_percent": 100 * (cpu1 - cpu0) / (wall1 - wall0),
                "owned": owned,
                "rounds": rounds,
                "renewals": renewals,
                "valid": valid_until > time.time_ns(),
            },
            sys.stdout,
        )

    asyncio.run(main())


def loop(args: argparse.Namespace) -> None:
    running = servers()
    figures: dict[str, list[float]] = {"etcd": [], "redis": []}
    try:
        for round_ in range(args.rounds):
            for kind in ("etcd", "redis"):
                group = f"loop-{kind}-{round_}-{os.getpid()}"
                options = {"ttl": "2s", "window": args.window, "settle": 2, "tasks": TASKS}
                pair = [
                    spawn(kind, running[kind].endpoint, group, mode="loop", index=i, **options)
                    for i in range(2)
                ]
                results = [finish(p, args.window + 60) for p in pair]
                for result in results:
                    figures[kind].append(result["cpu_percent"])
                print(f"round {round_} {kind}: {results}", flush=True)
    finally:
        for server in running.values():
            server.close()
    for kind, values in figures.items():
        print(f"{kind}: coordinator loop, cpu % of one core per member: {spread(values)}")


def spawn(kind: str, endpoint: str, group: str, **options: Any) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, __file__, "child", kind, endpoint, group]
    for key, value in options.items():
        cmd += [f"--{key}", str(value)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE)


def finish(proc: subprocess.Popen[bytes], timeout: float) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise SystemExit(f"a replica exited with {proc.returncode}")
    result: dict[str, Any] = json.loads(out.decode().splitlines()[-1])
    return result


def wait_ready(proc: subprocess.Popen[bytes], timeout: float) -> None:
    """Block until ``proc`` prints ``ready`` (it runs its share of a set of two)."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit("a replica ended before it was ready")
        if line.strip() == b"ready":
            return
    raise SystemExit(f"a replica was not ready within {timeout} s")


def servers() -> dict[str, Any]:
    from replicas.servers import EtcdServer, RedisServer

    started = {"etcd": EtcdServer(), "redis": RedisServer(fsync="everysec")}
    for server in started.values():
        server.start()
    return started


def spread(values: list[float]) -> str:
    return f"median {statistics.median(values):.3f}, min {min(values):.3f}, max {max(values):.3f}"


def cpu(args: argparse.Namespace) -> None:
    running = servers()
    figures: dict[str, list[float]] = {kind: [] for kind in args.kinds.split(",")}
    try:
        for round_ in range(args.rounds):
            for kind in args.kinds.split(","):
                endpoint = running[kind].endpoint if kind in running else "-"
                group = f"cpu-{kind}-{round_}-{os.getpid()}"
                options = {"ttl": args.ttl, "period": args.task_period, "window": args.window}
                options["settle"] = 4
                options["tasks"] = TASKS // 2 if kind == "none" else TASKS
                pair = [spawn(kind, endpoint, group, **options) for _ in range(2)]
                results = [finish(p, args.window + 60) for p in pair]
                for result in results:
                    figures[kind].append(result["cpu_percent"])
                owned = [r.get("owned") for r in results]
                print(
                    f"round {round_} {kind}: cpu % {[round(r['cpu_percent'], 3) for r in results]}"
                    f" owned {owned}",
                    flush=True,
                )
    finally:
        for server in running.values():
            server.close()
    for kind, values in figures.items():
        print(f"{kind}: cpu % of one core per replica: {spread(values)}")
    base = statistics.median(figures.get("none") or [0.0])
    for kind in set(figures) - {"none"}:
        print(f"{kind} minus no replicas: {statistics.median(figures[kind]) - base:.3f} %")


def handover(args: argparse.Namespace) -> None:
    running = servers()
    from gridtick._units import to_ns

    period_s = to_ns(args.period, "period") / 1e9
    figures: dict[str, list[float]] = {"etcd": [], "redis": []}
    try:
        for round_ in range(args.rounds):
            for kind in ("etcd", "redis"):
                group = f"handover-{kind}-{round_}-{os.getpid()}"
                options = {"ttl": "1s", "period": args.period, "window": 60, "settle": 0}
                options["tasks"] = args.tasks
                options["record"] = 1
                survivor = spawn(kind, running[kind].endpoint, group, **options)
                victim = spawn(kind, running[kind].endpoint, group, **options)
                wait_ready(victim, 60)
                wait_ready(survivor, 60)
                time.sleep(2.0)  # steady: both run their share
                victim.send_signal(signal.SIGKILL)
                killed_ns = time.time_ns()
                victim.wait()
                time.sleep(4.0)
                survivor.send_signal(signal.SIGINT)  # ends the window early: the result
                result = finish(survivor, 60)
                moved = []
                for nominals in result["runs_ns"].values():
                    before = [ns for ns in nominals if killed_ns - 10**9 <= ns <= killed_ns]
                    after = [ns for ns in nominals if ns > killed_ns]
                    if not before and after:  # the victim's: the survivor took it over
                        moved.append(min(after) - killed_ns)
                worst = max(moved) / 1e9 if moved else float("nan")
                figures[kind].append(worst)
                print(
                    f"round {round_} {kind}: {len(moved)} tasks moved, handover median "
                    f"{statistics.median(moved) / 1e9:.3f} s, max {worst:.3f} s "
                    f"(ttl + 2 periods = {1 + 2 * period_s:.3f} s)",
                    flush=True,
                )
    finally:
        for server in running.values():
            server.close()
    for kind, values in figures.items():
        print(f"{kind}: worst handover after SIGKILL per round: {spread(values)} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("child")
    c.add_argument("kind")
    c.add_argument("endpoint")
    c.add_argument("group")
    c.add_argument("--ttl", default="2s")
    c.add_argument("--period", default="10s")
    c.add_argument("--window", type=float, default=20.0)
    c.add_argument("--settle", type=float, default=4.0)
    c.add_argument("--tasks", type=int, default=TASKS)
    c.add_argument("--mode", default="scheduler")
    c.add_argument("--record", type=int, default=0)
    c.add_argument("--index", type=int, default=0)
    for name in ("cpu", "loop", "handover"):
        p = sub.add_parser(name)
        p.add_argument("--rounds", type=int, default=3)
        p.add_argument("--window", type=float, default=20.0)
        p.add_argument("--period", default="100ms")
        p.add_argument("--tasks", type=int, default=20)
        p.add_argument("--kinds", default="none,etcd,redis")
        p.add_argument("--ttl", default="2s")
        p.add_argument("--task-period", default="1.5s", help="cpu: the tasks' period (< ttl)")
    args = parser.parse_args()
    if args.command == "child" and args.mode == "loop":
        loop_child(args)
        return
    {"child": child, "cpu": cpu, "loop": loop, "handover": handover}[args.command](args)


if __name__ == "__main__":
    main()
