"""Replica soak: 3 replicas of ``placement="one"`` tasks under faults, then the audit.

    python benchmarks/replica_soak.py [--coordinator local|etcd|redis|all]
        [--duration 60] [--tasks 100] [--period 20ms] [--ttl 2s] [--every 10]
        [--log-window 0.5] [--keep DIR]

Per coordinator: three replica processes (this script's ``child``), each a
``timebase="realtime"`` scheduler with ``--tasks`` "one" tasks of period ``--period``
and its own JSON-lines log (``log_window`` ``--log-window`` s); ``Etcd`` and ``Redis``
on a real server on a free loopback port with a temporary data directory
(``tests/replicas/servers.py``), ``Local`` on a temporary directory. Once the three run,
every ``--every`` seconds one fault, in turn:

- ``kill``: SIGKILL a replica and start a new one in its place (a new log);
- ``stop-replica``: SIGSTOP a replica for ttl + 1 s (``Local``: 3 s), then SIGCONT;
- ``stop-store`` (``Etcd``, ``Redis``): SIGSTOP the server for ttl + 1 s, then SIGCONT.

The victim replica rotates. After ``--duration`` seconds the replicas get SIGTERM and
``gridtick audit --json`` runs over all their logs. Printed per coordinator: double
starts (the audit's; any is a violation, named with its slots and replicas), handovers
(count; median and max length in slots), slots started against slots on the grid (per
task from the first start anywhere to the last), and CPU per replica process (from
``/proc``, over its life).

A replica killed with SIGKILL has not logged its last window, so the audit cannot see a
double start inside it. As a cross-check that does not depend on the logs, every start
also marks its slot in a memory-mapped file of its process (the page cache keeps it
through SIGKILL); the marks of all processes are compared too (``marks``).
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

TICK_S = os.sysconf("SC_CLK_TCK")


# --- the replica ------------------------------------------------------------------------------


def json_logger(file: Any) -> Any:
    """A structlog logger writing one JSON object per line to ``file``."""
    import structlog

    return structlog.wrap_logger(
        structlog.WriteLogger(file),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    )


def child(args: argparse.Namespace) -> None:
    """One replica: runs until SIGTERM; prints ``ready`` once it has joined the set."""
    import gridtick
    from gridtick import replicas

    if args.kind == "etcd":
        coord: Any = replicas.Etcd(args.endpoint, ttl=args.ttl, prefix="soak/")
    elif args.kind == "redis":
        coord = replicas.Redis(args.endpoint, ttl=args.ttl, prefix="soak:")
    else:
        coord = replicas.Local(args.endpoint)
    with open(args.marks, "r+b") as f:
        marks = mmap.mmap(f.fileno(), 0)
    log = open(args.log, "a", buffering=1)  # noqa: SIM115 - a line at a time: a kill loses little
    sched = gridtick.Scheduler(
        name="soak",
        timebase="realtime",
        replicas=coord,
        replica_timeout=60.0,  # joining under load takes a while
        logger=json_logger(log),
        log_window=args.log_window,
    )
    period_ns = args.period_ns
    base, slots = args.base, args.slots

    def make(i: int) -> Any:
        offset = i * slots - base

        def body(cycle: gridtick.Cycle) -> None:
            k = cycle.nominal_ns // period_ns
            if base <= k < base + slots:
                at = offset + k
                marks[at] = min(marks[at] + 1, 255)

        return body

    for i in range(args.tasks):
        sched.add_cyclic(make(i), period_ns=period_ns, name=f"t{i:03}", placement="one")

    @sched.cyclic(period="1s", name="ready")
    def ready(cycle: gridtick.Cycle) -> None:
        if cycle.index == 0:
            print("ready", flush=True)

    gridtick.run(sched, loop="asyncio")


# --- the parent -------------------------------------------------------------------------------


def cpu_ticks(pid: int) -> int | None:
    """utime + stime of ``pid`` in clock ticks (``None`` once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])


@dataclass
class Replica:
    """One replica process (one incarnation of a slot of the set)."""

    index: int
    generation: int
    proc: subprocess.Popen[bytes]
    log: Path
    marks: Path
    out: Path
    started: float = field(default_factory=time.monotonic)
    cpu: int = 0
    ended: float | None = None
    how: str = "running"

    @property
    def name(self) -> str:
        return f"r{self.index}.{self.generation}"

    def sample(self) -> None:
        ticks = cpu_ticks(self.proc.pid)
        if ticks is not None:
            self.cpu = ticks

    def ready(self) -> bool:
        return b"ready" in self.out.read_bytes()

    def cpu_percent(self) -> float:
        end = self.ended if self.ended is not None else time.monotonic()
        return 100 * self.cpu / TICK_S / max(end - self.started, 1e-9)


class Soak:
    """One coordinator's run."""

    def __init__(self, args: argparse.Namespace, kind: str, tmp: Path) -> None:
        self.args, self.kind, self.tmp = args, kind, tmp
        self.server: Any = None
        self.replicas: list[Replica] = []
        self.all: list[Replica] = []
        self.faults: list[str] = []
        duration_slots = int((args.duration + 180) * 1e9) // args.period_ns
        self.base = time.time_ns() // args.period_ns
        self.slots = duration_slots
        self.generation = [0, 0, 0]

    @property
    def endpoint(self) -> str:
        if self.kind == "local":
            return str(self.tmp / "locks")
        assert self.server is not None
        endpoint: str = self.server.endpoint
        return endpoint

    def spawn(self, index: int) -> Replica:
        gen = self.generation[index]
        self.generation[index] += 1
        name = f"r{index}.{gen}"
        log, marks, out = (self.tmp / f"{name}{ext}" for ext in (".jsonl", ".marks", ".out"))
        with marks.open("wb") as f:
            f.truncate(self.args.tasks * self.slots)
        a = self.args
        cmd = [sys.executable, __file__, "child", self.kind, self.endpoint]
        cmd += ["--log", str(log), "--marks", str(marks), "--tasks", str(a.tasks)]
        cmd += ["--period-ns", str(a.period_ns), "--ttl", a.ttl, "--log-window", str(a.log_window)]
        cmd += ["--base", str(self.base), "--slots", str(self.slots)]
        with out.open("wb") as sink:
            proc = subprocess.Popen(cmd, stdout=sink, stdin=subprocess.DEVNULL)
        r = Replica(index, gen, proc, log, marks, out)
        self.all.append(r)
        return r

    def wait_ready(self, replicas: list[Replica], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not all(r.ready() for r in replicas):
            for r in replicas:
                if r.proc.poll() is not None:
                    raise SystemExit(
                        f"{self.kind}: replica {r.name} exited with {r.proc.returncode}"
                    )
            if time.monotonic() > deadline:
                raise SystemExit(f"{self.kind}: replicas not ready within {timeout} s")
            time.sleep(0.1)

    def pause_s(self) -> float:
        from gridtick._units import to_ns

        return to_ns(self.args.ttl, "ttl") / 1e9 + 1.0

    def fault(self, k: int) -> None:
        kinds = ["kill", "stop-replica"] + ([] if self.kind == "local" else ["stop-store"])
        what = kinds[k % len(kinds)]
        nth = k // len(kinds)  # the how-manieth fault of this kind: the victim rotates
        victim = self.replicas[(nth + (what == "stop-replica")) % 3]
        at = time.monotonic()
        if what == "kill":
            victim.sample()
            victim.proc.send_signal(signal.SIGKILL)
            victim.proc.wait()
            victim.ended, victim.how = time.monotonic(), "SIGKILL"
            self.replicas[victim.index] = self.spawn(victim.index)
            detail = f"{victim.name} (pid {victim.proc.pid}) -> {self.replicas[victim.index].name}"
        elif what == "stop-replica":
            victim.proc.send_signal(signal.SIGSTOP)
            time.sleep(self.pause_s())
            victim.proc.send_signal(signal.SIGCONT)
            detail = f"{victim.name} (pid {victim.proc.pid}) for {self.pause_s():.1f} s"
        else:
            self.server.pause()
            time.sleep(self.pause_s())
            self.server.resume()
            detail = f"{self.server.name} for {self.pause_s():.1f} s"
        line = f"  t={at - self.t0:5.1f} s {what}: {detail}"
        self.faults.append(line)
        print(line, flush=True)

    def run(self) -> dict[str, Any]:
        a = self.args
        if self.kind != "local":
            from replicas.servers import EtcdServer, RedisServer

            self.server = EtcdServer() if self.kind == "etcd" else RedisServer(fsync="everysec")
            self.server.start()
        try:
            self.replicas = [self.spawn(i) for i in range(3)]
            self.wait_ready(self.replicas, 120)
            self.t0 = time.monotonic()
            print(f"{self.kind}: 3 replicas running; faults every {a.every} s", flush=True)
            k = 0
            while True:
                due = self.t0 + (k + 1) * a.every
                end = self.t0 + a.duration
                if due >= end - 1:
                    break
                time.sleep(max(due - time.monotonic(), 0))
                self.fault(k)
                k += 1
            time.sleep(max(end - time.monotonic(), 0))
            store_cpu = None
            if self.server is not None:
                store_cpu = cpu_ticks(self.server.proc.pid)
            for r in self.replicas:
                r.sample()
                r.proc.send_signal(signal.SIGTERM)
            for r in self.replicas:
                try:
                    r.proc.wait(30)
                    r.how = f"SIGTERM, exit {r.proc.returncode}"
                except subprocess.TimeoutExpired:
                    r.proc.kill()
                    r.proc.wait()
                    r.how = "SIGTERM timed out: SIGKILL"
                r.ended = time.monotonic()
            wall = time.monotonic() - self.t0
        finally:
            for r in self.all:
                if r.proc.poll() is None:
                    r.proc.kill()
                    r.proc.wait()
            if self.server is not None:
                self.server.close()
        result = self.audit()
        result["faults"] = self.faults
        result["cpu"] = {r.name: (round(r.cpu_percent(), 1), r.how) for r in self.all}
        if store_cpu is not None:
            result["store_cpu_percent"] = round(100 * store_cpu / TICK_S / wall, 1)
        result["marks"] = self.marks()
        return result

    def audit(self) -> dict[str, Any]:
        logs = [str(r.log) for r in self.all]
        out = self.tmp / "audit.json"
        cmd = [sys.executable, "-m", "gridtick", "audit", "--json", str(out), *logs]
        done = subprocess.run(cmd, capture_output=True, text=True)
        report = json.loads(out.read_text())
        (self.tmp / "audit.txt").write_text(done.stdout + done.stderr)
        doubles, lengths, run, grid = [], [], 0, 0
        for t in report.get("replicas", []):
            for d in t["double_starts"]:
                doubles.append({"task": t["task"], **d})
            lengths += [h["slots"] for h in t["handovers"]]
            ranges = sorted(tuple(s) for o in t["owners"] for s in o["slots"])
            if not ranges:
                continue
            grid += max(b for _, b in ranges) - ranges[0][0] + 1
            covered, upto = 0, ranges[0][0] - 1
            for lo, hi in ranges:
                if hi > upto:
                    covered += hi - max(lo, upto + 1) + 1
                    upto = hi
            run += covered
        other = sorted({v["check"] for v in report["violations"]})
        return {
            "audit_exit": done.returncode,
            "other_checks_failed": other,
            "tasks": len(report.get("replicas", [])),
            "double_starts": doubles,
            "double_started_slots": sum(d["slots"] for d in doubles),
            "handovers": len(lengths),
            "handover_median": statistics.median(lengths) if lengths else None,
            "handover_max": max(lengths) if lengths else None,
            "slots_run": run,
            "slots_grid": grid,
        }

    def marks(self) -> dict[str, Any]:
        """The cross-check from every process's marks: double starts (a slot marked by two
        processes, or twice by one), handovers (the owner changes from one marked slot
        to the next; the slots between) and slots started against the grid."""
        rows = {r.name: r.marks.read_bytes() for r in self.all}
        n = self.slots
        doubles: list[str] = []
        lengths: list[int] = []
        run = grid = 0
        for t in range(self.args.tasks):
            ranges: list[tuple[int, int, str]] = []
            for name, data in rows.items():
                row = data[t * n : (t + 1) * n]
                for m in re.finditer(b"[^\x00]+", row):
                    ranges.append((m.start(), m.end() - 1, name))
                    if max(m.group()) > 1:
                        doubles.append(f"t{t:03} slots {self.base + m.start()}.. twice in {name}")
            if not ranges:
                continue
            ranges.sort()
            grid += max(b for _, b, _ in ranges) - ranges[0][0] + 1
            upto = ranges[0][0] - 1
            prev = ranges[0]
            for lo, hi, name in ranges:
                if hi > upto:
                    run += hi - max(lo, upto + 1) + 1
                if lo <= upto:  # overlaps what an earlier range covered
                    doubles.append(
                        f"t{t:03} slots {self.base + lo}..{self.base + min(hi, upto)} "
                        f"({prev[2]}, {name})"
                    )
                elif name != prev[2]:
                    lengths.append(lo - prev[1] - 1)
                if hi >= upto:
                    upto, prev = hi, (lo, hi, name)
        return {
            "double_count": len(doubles),
            "doubles": doubles[:20],
            "handovers": len(lengths),
            "handover_median": statistics.median(lengths) if lengths else None,
            "handover_max": max(lengths) if lengths else None,
            "slots_run": run,
            "slots_grid": grid,
        }


def report(kind: str, r: dict[str, Any], args: argparse.Namespace) -> None:
    print(
        f"== {kind}: {args.duration:g} s, 3 replicas x {args.tasks} 'one' tasks at "
        f"{args.period}, ttl {args.ttl}"
    )
    for line in r["faults"]:
        print(line)
    ok = "OK" if r["double_started_slots"] == 0 else "VIOLATION"
    print(
        f"  double starts (audit): {r['double_started_slots']} slot(s) {ok}; "
        f"audit exit {r['audit_exit']}, other checks failed: {r['other_checks_failed'] or '-'}"
    )
    for d in r["double_starts"][:20]:
        print(
            f"    {d['task']} slots {d['first_slot']}..{d['last_slot']} by {d['replicas']} "
            f"(pids {d['pids']})"
        )
    m = r["marks"]
    print(f"  double starts (marks): {m['double_count']}")
    for d in m["doubles"]:
        print(f"    {d}")
    for src, x in (("audit", r), ("marks", m)):
        pct = 100 * x["slots_run"] / x["slots_grid"] if x["slots_grid"] else 0.0
        print(
            f"  {src}: handovers {x['handovers']}, median {x['handover_median']} slot(s), "
            f"max {x['handover_max']}; slots started {x['slots_run']:,} of "
            f"{x['slots_grid']:,} on the grid ({pct:.2f} %)"
        )
    cpu = ", ".join(f"{n} {c} % ({how})" for n, (c, how) in r["cpu"].items())
    print(f"  cpu per replica (% of one core, over its life): {cpu}")
    if "store_cpu_percent" in r:
        print(f"  store cpu: {r['store_cpu_percent']} %")


def parent(args: argparse.Namespace) -> None:
    from gridtick._units import to_ns

    args.period_ns = to_ns(args.period, "period")
    kinds = ["local", "etcd", "redis"] if args.coordinator == "all" else [args.coordinator]
    results = {}
    for kind in kinds:
        tmp = Path(tempfile.mkdtemp(prefix=f"gridtick-soak-{kind}-", dir=args.keep))
        results[kind] = Soak(args, kind, tmp).run()
        report(kind, results[kind], args)
        print(f"  logs and audit: {tmp}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    bad = sum(r["double_started_slots"] + r["marks"]["double_count"] for r in results.values())
    raise SystemExit(1 if bad else 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    c = sub.add_parser("child")
    c.add_argument("kind")
    c.add_argument("endpoint")
    c.add_argument("--log", required=True)
    c.add_argument("--marks", required=True)
    c.add_argument("--tasks", type=int, required=True)
    c.add_argument("--period-ns", type=int, required=True)
    c.add_argument("--ttl", required=True)
    c.add_argument("--log-window", type=float, required=True)
    c.add_argument("--base", type=int, required=True)
    c.add_argument("--slots", type=int, required=True)
    parser.add_argument("--coordinator", choices=["local", "etcd", "redis", "all"], default="all")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of faults")
    parser.add_argument("--tasks", type=int, default=100)
    parser.add_argument("--period", default="20ms")
    parser.add_argument("--ttl", default="2s", help="Etcd/Redis lease ttl")
    parser.add_argument("--every", type=float, default=10.0, help="seconds between faults")
    parser.add_argument("--log-window", type=float, default=0.5)
    parser.add_argument("--keep", default=None, help="directory for the run's files")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    args = parser.parse_args()
    if args.command == "child":
        child(args)
    else:
        parent(args)


if __name__ == "__main__":
    main()
