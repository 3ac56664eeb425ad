"""A 1 kHz task beside a busy aiohttp service: shared loop, own thread or own process.

Each run is a fresh subprocess: an aiohttp server (every request burns about
300 µs of CPU in its handler) loaded by N keep-alive HTTP clients running in a
load-generator process of their own (aiohttp's client, over loopback), and a
1 kHz gridtick task with an empty body placed one of three ways:

* ``shared``: ``async with sched:`` in the server's own event loop;
* ``thread``: ``sched.run_in_thread()`` (its own loop, switch interval 200 µs);
* ``process``: ``gridtick.Worker`` (a child process, target ``service_load:build``);
* ``probe``: no gridtick, the bare reference for ``thread``: a plain thread running an
  asyncio loop with a timerfd reader (switch interval 200 µs, SCHED_FIFO on the thread's
  native id with ``--priority``), its lateness the read's return against the expiry;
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
import gc
import itertools
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import gridtick

HERE = Path(__file__).resolve()
HOST = "127.0.0.1"
MS = 1_000_000
WARMUP_S = 0.5  # load running before the task starts
RESULT = "RESULT "  # the prefix of a run's JSON line on stdout
SETUPS = ("shared", "thread", "process", "tickfirst", "probe")
VARIANTS = {"held", "trace", "base", "si50", "si100", "si500"}  # experiments (_spawn_one)
SWITCH_S = float(os.environ.get("SERVICE_LOAD_SWITCH_US", "200")) * 1e-6  # thread, probe
HELD_READ = os.environ.get("SERVICE_LOAD_HELD_READ") == "1"  # experiment: see held_read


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


def build_traced(image: object = None) -> gridtick.Scheduler:
    """``build`` for a traced worker: the child's own account of where its time went.

    Records every run's start, every garbage collection, every statistics snapshot
    and every message sent to the parent (stats, logs), and at exit writes them with
    the thread's scheduler counters and the host's steal time to the file named by
    ``SERVICE_LOAD_TRACE`` (read back by the parent: ``child_trace``).
    """
    import atexit

    from gridtick._isolation._worker import _child as _worker_child

    starts: list[tuple[int, int, int, int]] = []  # start, select call, its return, origin
    spans: dict[str, list[tuple[int, int]]] = {"gc": [], "snapshot": [], "send": [], "fold": []}
    pieces: list[tuple[int, int, int]] = []  # start, end, room at the start
    folds: list[tuple[int, int, int]] = []  # the same for each background fold call
    parts: dict[str, list[int]] = {part: [] for part in PARTS + UPKEEP_PARTS}
    now = time.monotonic_ns
    sched = gridtick.Scheduler(name="load", log_window=None)

    def tick() -> None:
        probe = sched._wakes.probe
        if probe is not None:
            starts.append((now(), probe.call_ns, probe.return_ns, sched._tick_origin_ns))

    sched.add_cyclic(tick, period_ns=MS, name="tick")
    # a statistics message's rows (a tree with the account stream), else its snapshot
    take_row = getattr(_worker_child, "take_row", None)
    stats_of = getattr(sched, "_stats_of", None)

    def timed(real: Any) -> Any:
        def call(*args: Any) -> Any:
            t0 = now()
            try:
                return real(*args)
            finally:
                spans["snapshot"].append((t0, now()))

        return call

    if take_row is not None:
        _worker_child.take_row = timed(take_row)  # type: ignore[attr-defined]
    elif stats_of is not None:
        sched._stats_of = timed(stats_of)  # type: ignore[attr-defined]
    fold = sched._background.fold

    def timed_fold(*args: Any) -> None:
        t0 = now()
        room = sched._idle_ns()
        try:
            fold(*args)
        finally:
            spans["fold"].append((t0, now()))
            folds.append((t0, now(), room))

    for part in UPKEEP_PARTS:  # the scheduler's own steps of a fold
        owner: Any = sched
        *path, attr = part.split(".")
        for step in path:  # a collaborator's method: patched on the collaborator
            owner = getattr(owner, step)
        real_part = getattr(owner, attr)

        def timed_upkeep(*a: Any, _real: Any = real_part, _part: str = part) -> Any:
            t0 = now()
            try:
                return _real(*a)
            finally:
                parts[_part].append(now() - t0)

        setattr(owner, attr, timed_upkeep)

    sched._background.fold = timed_fold  # type: ignore[method-assign,assignment]
    telemetry = type(sched._tasks.by_name["tick"].telemetry)
    # the background fold's pieces (fold_some outside a query in a tree before the pieces,
    # else Background.fold_piece) and their parts; each with the room it had at its start
    in_piece = [False]
    fold_some = getattr(telemetry, "fold_some", None)

    def timed_fold_some(self: Any, *, everything: bool = False) -> bool:
        if everything or in_piece[0]:
            return fold_some(self, everything=everything)
        in_piece[0] = True
        room = sched._idle_ns()
        t0 = now()
        try:
            return fold_some(self)
        finally:
            pieces.append((t0, now(), room))
            in_piece[0] = False

    if fold_some is not None:
        telemetry.fold_some = timed_fold_some  # type: ignore[attr-defined]
    fold_piece = getattr(sched._background, "fold_piece", None)
    if fold_piece is not None:  # a tree with bounded pieces: those are the pieces

        def timed_fold_piece() -> bool:
            in_piece[0] = True
            room = sched._idle_ns()
            t0 = now()
            try:
                done: bool = fold_piece()
                return done
            finally:
                if done:
                    pieces.append((t0, now(), room))
                in_piece[0] = False

        sched._background.fold_piece = timed_fold_piece  # type: ignore[method-assign]
    for part in PARTS:
        real = getattr(telemetry, part)

        def timed_part(self: Any, *a: Any, _real: Any = real, _part: str = part) -> Any:
            if not in_piece[0]:
                return _real(self, *a)
            t0 = now()
            try:
                return _real(self, *a)
            finally:
                parts[_part].append(now() - t0)

        setattr(telemetry, part, timed_part)
    fold_telemetry = telemetry.fold

    def timed_fold_telemetry(self: Any) -> None:
        t0 = now()
        try:
            fold_telemetry(self)
        finally:
            spans["snapshot"].append((t0, now()))

    telemetry.fold = timed_fold_telemetry  # type: ignore[method-assign]
    send = _worker_child._Sender.send

    def timed_send(self: Any, message: tuple[Any, ...]) -> None:
        t0 = now()
        try:
            send(self, message)
        finally:
            spans["send"].append((t0, now()))

    _worker_child._Sender.send = timed_send  # type: ignore[method-assign]
    gc_start = [0]

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            gc_start[0] = now()
        else:
            spans["gc"].append((gc_start[0], now()))

    gc.callbacks.append(on_gc)
    steal0 = _steal_ns()
    counters0 = _thread_counters(threading.get_native_id())

    def dump() -> None:
        counters = _delta(counters0, _thread_counters(threading.get_native_id()), 1.0)
        trace = {
            "starts": starts,
            "spans": spans,
            "pieces": pieces,
            "folds": folds,
            "parts": parts,
            "steal_ns": _steal_ns() - steal0,
            "counters": counters,
        }
        Path(os.environ["SERVICE_LOAD_TRACE"]).write_text(json.dumps(trace))

    atexit.register(dump)
    return sched


def _steal_ns() -> int:
    """The host's steal time over all CPUs (``/proc/stat``, in ns)."""
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")


KINDS = ("gc", "snapshot", "send", "fold")
PARTS = ("_replay", "_split", "_fill_lateness", "_fill_exec", "_fill_jitter")
"""The steps of a background fold piece (``TaskTelemetry.fold_piece``), timed in a trace."""
UPKEEP_PARTS = ("_wakes.fold", "_background.trim_journal")
"""The scheduler's own steps of a background fold (``Background.fold``), timed in a trace."""


def _quantiles(ns: list[int]) -> dict[str, int]:
    d = sorted(ns)

    def q(p: float) -> int:
        return d[min(len(d) - 1, int(p * len(d)))] if d else 0

    return {"n": len(d), "p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": d[-1] if d else 0}


def explain(trace: dict[str, Any]) -> dict[str, Any]:
    """Each gap between runs longer than 1.5 periods: the host's or the loop's, and why.

    The run after the gap knows the ``select()`` that delivered its wake: called
    after the first slot it missed, the loop was busy (``loop``: blamed on the
    first kind of span that overlapped the gap, else ``loop, nothing seen``);
    called before it, the thread slept in ``epoll_wait`` past the expiry: the
    host's wake (``host``: a FIFO thread with no involuntary switch and no steal
    time is the hypervisor's or the kernel's).
    """
    rows = trace["starts"][50:-50]  # the start and the stop excluded
    spans = trace["spans"]
    blame: dict[str, int] = {"host": 0, **{f"loop, {k}": 0 for k in KINDS}}
    blame["loop, nothing seen"] = 0
    slots: dict[str, int] = dict.fromkeys(blame, 0)
    gaps, host_ns = [], []
    for (a, _, _, origin), (b, call, ret, origin_b) in itertools.pairwise(rows):
        if b - a <= 1.5 * MS or origin != origin_b:
            continue
        gaps.append(b - a)
        expiry = origin + ((a - origin) // MS + 1) * MS  # the first slot missed
        if call <= expiry:
            kind = "host"
            host_ns.append(ret - expiry)
        else:
            seen = [k for k in KINDS if any(s < b and e > a for s, e in spans[k])]
            kind = f"loop, {seen[0] if seen else 'nothing seen'}"
        blame[kind] += 1
        slots[kind] += max(round((b - a) / MS) - 1, 0)
    out: dict[str, Any] = {"gaps": len(gaps), "gap_max_ns": max(gaps, default=0)}
    out.update({f"gaps [{k}]": v for k, v in blame.items()})
    out.update({f"slots [{k}]": v for k, v in slots.items()})
    out["host_wake_max_ns"] = max(host_ns, default=0)
    for kind in KINDS:
        d = sorted(e - s for s, e in spans[kind])
        out[f"{kind}_n"] = len(d)
        out[f"{kind}_max_ns"] = max(d, default=0)
        out[f"{kind}_p50_ns"] = d[len(d) // 2] if d else 0
    folds = trace.get("folds", [])
    if folds:  # each background fold call: durations, and the room it started with
        out["fold"] = _quantiles([e - s for s, e, _ in folds])
        out["fold_past_room"] = sum(1 for s, e, room in folds if e - s > room)
        out["fold_durations_ns"] = [e - s for s, e, _ in folds]
        out["fold_rooms_ns"] = [room for _, _, room in folds]
    out["parts"] = {k: _quantiles(v) for k, v in trace.get("parts", {}).items() if v}
    pieces = trace.get("pieces", [])
    if pieces:  # the background fold's pieces: durations, and the room each started with
        out["piece"] = _quantiles([e - s for s, e, _ in pieces])
        out["piece_over_250us"] = sum(1 for s, e, _ in pieces if e - s > 250_000)
        out["piece_over_500us"] = sum(1 for s, e, _ in pieces if e - s > 500_000)
        out["piece_past_room"] = sum(1 for s, e, room in pieces if e - s > room)
        out["piece_durations_ns"] = [e - s for s, e, _ in pieces]
        out["piece_rooms_ns"] = [room for _, _, room in pieces]
    out["steal_ms"] = trace["steal_ns"] / 1e6
    out["counters"] = trace["counters"]
    return out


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
            with _GcWatch() as gcw:
                figures, rate = await _measure(setup, priority, duration, loop, lambda: served)
            figures["service_gc"] = gcw.summary()
        except gridtick.RealtimeError as exc:
            return {**result, "status": "n/a", "reason": str(exc).splitlines()[0]}
    finally:
        if load is not None:
            if load.returncode is None:
                load.kill()
            await load.wait()
        await runner.cleanup()
    return {**result, "status": "ok", **figures, "req_per_s": rate}


def _figures(tick: gridtick.TaskStats) -> dict[str, Any]:
    """A gridtick task's figures for the table."""
    slots = tick.cycles + tick.skipped_slots
    return {
        "p50_ns": tick.lateness.p50_ns,
        "p99_ns": tick.lateness.p99_ns,
        "p999_ns": tick.lateness.p999_ns,
        "max_ns": tick.lateness.max_ns,
        "cycles": tick.cycles,
        "skipped": tick.skipped_slots,
        "slots": slots,
        "skipped_pct": 100.0 * tick.skipped_slots / slots if slots else 0.0,
        # the task's lateness split (shared loop on asyncio; None where not measured)
        "lateness_split": None if tick.lateness_split is None else tick.lateness_split.to_dict(),
    }


async def _measure(
    setup: str, priority: int | None, duration: float, loop: str, served: Any
) -> tuple[dict[str, Any], float]:
    """Run the task the ``setup`` way; its figures and the requests/s meanwhile."""
    if setup == "shared":
        sched = build(priority=priority, logger=_Quiet())
        async with sched:
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
        return _figures(sched.stats()["tick"]), (n1 - n0) / (t1 - t0)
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
        return _figures(sched.stats()["tick"]), (n1 - n0) / (t1 - t0)
    if setup == "thread":
        sched = build(priority=priority, logger=_Quiet())
        async with sched.run_in_thread(loop=loop, switch_interval=SWITCH_S) as run:
            timeline = Timeline()
            assert run._loop is not None
            run._loop.call_soon_threadsafe(_trace_drain, sched, timeline)
            tid = run._thread.native_id if run._thread is not None else None
            main = threading.get_native_id()
            before, main0 = _thread_counters(tid), _thread_counters(main)
            n0, t0 = served(), time.monotonic()
            seen = await _watch(duration, tid)
            n1, t1 = served(), time.monotonic()
            after, main1 = _thread_counters(tid), _thread_counters(main)
        figures = _figures(run.scheduler.stats()["tick"])
        figures["timeline"] = timeline.summary()
        counters = {**_delta(before, after, duration), **_delta(main0, main1, duration, "main")}
        return {**figures, **seen, **counters}, (n1 - n0) / (t1 - t0)
    if setup == "probe":
        probe = BareProbe(priority, duration + 0.2)
        probe.start()
        try:
            main = threading.get_native_id()
            before, main0 = _thread_counters(probe.native_id), _thread_counters(main)
            n0, t0 = served(), time.monotonic()
            seen = await _watch(duration, probe.native_id)
            n1, t1 = served(), time.monotonic()
            after, main1 = _thread_counters(probe.native_id), _thread_counters(main)
        finally:
            probe.join()
        counters = {**_delta(before, after, duration), **_delta(main0, main1, duration, "main")}
        return {**probe.figures(), **seen, **counters}, (n1 - n0) / (t1 - t0)
    if setup == "process":
        trace = os.environ.get("SERVICE_LOAD_TRACE")
        target = "service_load:build_traced" if trace else "service_load:build"
        worker = gridtick.Worker(target, priority=priority, loop=loop, logger=_Quiet())
        async with worker:
            n0, t0 = served(), time.monotonic()
            await asyncio.sleep(duration)
            n1, t1 = served(), time.monotonic()
        figures = _figures(worker.stats()["tick"])
        if trace:
            figures["child_trace"] = explain(json.loads(Path(trace).read_text()))
        return figures, (n1 - n0) / (t1 - t0)
    raise ValueError(f"unknown set-up {setup!r}")


# ---------------------------------------------------------------------- a wake's timeline


class Timeline:
    """Per wake: when the loop's ``select()`` returned, and the timerfd read's duration.

    ``select() return - expiry`` is the kernel's wake plus the interpreter lock's first
    hand-over (the thread needs the lock back after ``epoll_wait``); the read's duration
    is the second hand-over when ``os.read`` releases the lock (it does) and the
    service's thread takes it meanwhile.
    """

    def __init__(self) -> None:
        self.rows: list[tuple[int, int, int, int, int]] = []  # expiry, n, select, r0, r1
        self.busy = 0  # wakes whose select() was called after the expiry: the loop was busy

    def summary(self) -> dict[str, Any]:
        rows = self.rows[50:]  # the start excluded
        if not rows:
            return {}
        wake = sorted(max(sel - e, 0) for e, _, sel, _, _ in rows)
        read = sorted(r1 - r0 for _, _, _, r0, r1 in rows)
        gap = sorted(r0 - sel for _, _, sel, r0, _ in rows)
        merged = [row for row in rows if row[1] > 1]

        def q(v: list[int], p: float) -> int:
            return v[min(len(v) - 1, int(p * len(v)))]

        out: dict[str, Any] = {
            "wakes": len(rows),
            "merged_wakes": len(merged),
            "busy_wakes": self.busy,
        }
        for name, v in (("wake", wake), ("gap", gap), ("read", read)):
            out[f"{name}_p50_ns"] = q(v, 0.5)
            out[f"{name}_p99_ns"] = q(v, 0.99)
            out[f"{name}_mean_ns"] = sum(v) / len(v)
            out[f"{name}_over_200us"] = sum(1 for x in v if x > 200_000)
        if merged:  # where the time of the wakes that skipped slots went
            out["merged_wake_mean_ns"] = sum(max(r[2] - r[0], 0) for r in merged) / len(merged)
            out["merged_read_mean_ns"] = sum(r[4] - r[3] for r in merged) / len(merged)
        return out


def held_read(fd: int) -> Any:
    """A timerfd read that keeps the interpreter lock (``ctypes.PyDLL``): 0 if none pending."""
    import ctypes

    libc = ctypes.PyDLL(None, use_errno=True)
    libc.read.restype = ctypes.c_ssize_t
    fn, buf = libc.read, ctypes.c_uint64()
    ref = ctypes.byref(buf)

    def read() -> int:
        return buf.value if fn(fd, ref, 8) == 8 else 0

    return read


# ---------------------------------------------------------------------- the bare probe


class BareProbe:
    """A plain thread with an asyncio loop and a 1 kHz timerfd reader: no gridtick.

    What ``thread`` is compared with: the lateness of each read's return against the
    first expiry it read (as the scheduler measures a run that skipped slots against
    the first slot it missed), expirations beyond one per read counted as skipped slots.
    """

    def __init__(self, priority: int | None, seconds: float) -> None:
        self.priority, self.seconds = priority, seconds
        self.late: list[int] = []
        self.skipped = 0
        self.native_id: int | None = None
        self.timeline = Timeline()
        self.error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="bare-probe", daemon=True)

    def start(self) -> None:
        self._saved = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_S)
        self._thread.start()
        self._ready.wait(10)
        if self.error is not None:
            raise self.error

    def join(self) -> None:
        self._thread.join()
        sys.setswitchinterval(self._saved)
        if self.error is not None:
            raise self.error

    def _main(self) -> None:
        from gridtick._wake._timer import TimerFd

        try:
            self.native_id = threading.get_native_id()
            if self.priority:
                try:
                    os.sched_setscheduler(
                        self.native_id, os.SCHED_FIFO, os.sched_param(self.priority)
                    )
                except PermissionError as exc:
                    raise gridtick.RealtimeError(f"SCHED_FIFO refused: {exc}") from None
            loop = asyncio.new_event_loop()
            timer = TimerFd()
            first = (time.monotonic_ns() // MS + 2) * MS
            timer.arm_absolute(first, MS)
            read = held_read(timer.fileno()) if HELD_READ else timer.read_expirations
            now, late, rows, count = time.monotonic_ns, self.late, self.timeline.rows, 0
            selector = loop._selector  # type: ignore[attr-defined]
            select, returned, called = selector.select, [0], [0]

            def stamped(timeout: float | None = None) -> Any:
                called[0] = now()
                try:
                    return select(timeout)
                finally:
                    returned[0] = now()

            selector.select = stamped

            def on_ready() -> None:
                nonlocal count
                r0 = now()
                n = read()
                if n:
                    t = now()
                    expiry = first + count * MS
                    late.append(t - expiry)  # the first expiry, as gridtick
                    rows.append((expiry, n, returned[0], r0, t))
                    if called[0] > expiry:
                        self.timeline.busy += 1
                    count += n
                    self.skipped += n - 1

            loop.add_reader(timer.fileno(), on_ready)
            loop.call_later(self.seconds, loop.stop)
        except BaseException as exc:
            self.error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.remove_reader(timer.fileno())
            timer.close()
            loop.close()

    def figures(self) -> dict[str, Any]:
        late = sorted(self.late)
        n = len(late)

        def q(p: float) -> int:
            return late[min(n - 1, int(p * n))]

        slots = n + self.skipped
        return {
            "p50_ns": q(0.5),
            "p99_ns": q(0.99),
            "p999_ns": q(0.999),
            "max_ns": late[-1],
            "cycles": n,
            "skipped": self.skipped,
            "slots": slots,
            "skipped_pct": 100.0 * self.skipped / slots if slots else 0.0,
            "lateness_split": None,
            "timeline": self.timeline.summary(),
        }


def _trace_drain(sched: Any, timeline: Timeline) -> None:
    """In the loop thread: wrap the scheduler's timer drain to fill ``timeline``."""
    real = held_read(sched._timer._fd) if HELD_READ else sched._drain
    now, rows = time.monotonic_ns, timeline.rows

    def drain() -> int:
        expiry = sched._tick_origin_ns + (sched._ticks + 1) * sched._base_ns
        r0 = now()
        n: int = real()
        if n:
            probe = sched._wakes.probe
            rows.append((expiry, n, probe.return_ns if probe is not None else r0, r0, now()))
            if probe is not None and probe.call_ns > expiry:
                timeline.busy += 1
        return n

    sched._drain = drain


class _GcWatch:
    """The garbage collections of this process (any thread) while the task runs."""

    def __init__(self) -> None:
        self.done: list[tuple[int, int]] = []  # generation, ns
        self._t0 = 0

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
        else:
            self.done.append((info["generation"], time.perf_counter_ns() - self._t0))

    def __enter__(self) -> _GcWatch:
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *_: object) -> None:
        gc.callbacks.remove(self._callback)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for g in (0, 1, 2):
            ns = [d for gen, d in self.done if gen == g]
            out[f"gen{g}"] = len(ns)
            out[f"gen{g}_max_ns"] = max(ns, default=0)
            out[f"gen{g}_over_200us"] = sum(1 for d in ns if d > 200_000)
        return out


# ---------------------------------------------------------------------- what the thread saw


async def _watch(duration: float, tid: int | None) -> dict[str, Any]:
    """Sleep ``duration`` s, sampling the switch interval and the thread's policy meanwhile."""
    intervals: set[float] = set()
    policies: set[tuple[int, int]] = set()
    end = time.monotonic() + duration
    while (left := end - time.monotonic()) > 0:
        intervals.add(sys.getswitchinterval())
        if tid is not None:
            policies.add((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
        await asyncio.sleep(min(left, 0.25))
    return {
        "switch_intervals_s": sorted(intervals),
        "thread_policies": sorted(policies),
    }


def _thread_counters(tid: int | None) -> dict[str, int]:
    """The thread's context switches and scheduler times (``/proc``), where readable."""
    if tid is None:
        return {}
    try:
        with open(f"/proc/self/task/{tid}/status") as f:
            status = dict(line.split(":", 1) for line in f if ":" in line)
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            run_ns, wait_ns, slices = (int(v) for v in f.read().split())
    except OSError:
        return {}
    return {
        "voluntary": int(status["voluntary_ctxt_switches"]),
        "involuntary": int(status["nonvoluntary_ctxt_switches"]),
        "cpu_ns": run_ns,
        "runqueue_wait_ns": wait_ns,
        "slices": slices,
    }


def _delta(
    before: dict[str, int], after: dict[str, int], seconds: float, who: str = "thread"
) -> dict[str, Any]:
    """Per-second rates of a thread's counters over the measured interval."""
    if not before or not after:
        return {}
    return {f"{who}_{k}_per_s": (after[k] - before[k]) / seconds for k in before}


# ---------------------------------------------------------------------- rounds and the table


def _spawn_one(args: argparse.Namespace, setup: str, clients: int, prio: int | None) -> Any:
    base, *variants = setup.split("+")
    env = {**os.environ, "SERVICE_LOAD_HELD_READ": "1" if "held" in variants else "0"}
    for v in variants:
        if v.startswith("si"):
            env["SERVICE_LOAD_SWITCH_US"] = v[2:]
    if "trace" in variants:
        env["SERVICE_LOAD_TRACE"] = f"/tmp/service_load_trace_{os.getpid()}.json"
    if "base" in variants and os.environ.get("SERVICE_LOAD_BASE"):  # A/B: another tree
        env["PYTHONPATH"] = os.environ["SERVICE_LOAD_BASE"]
    cmd = [
        sys.executable,
        str(HERE),
        "--one",
        base,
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
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=args.duration + 120, env=env
    )
    for line in proc.stdout.splitlines():
        if line.startswith(RESULT):
            result = json.loads(line.removeprefix(RESULT))
            result["setup"] = setup
            return result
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
        base, *variants = s.split("+")
        if base not in SETUPS or not set(variants) <= VARIANTS:
            raise SystemExit(f"--setups: unknown set-up {s!r} ({', '.join(SETUPS)})")
    fifo = 50 if args.priority is None else args.priority
    prios: list[int | None] = [None, fifo] if fifo else [None]
    if args.fifo_only and fifo:
        prios = [fifo]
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


def _refusal(args: argparse.Namespace) -> str | None:
    """Why the options cannot run (checked before the first run, so a long run is not
    lost to a typo at its end), or None."""
    if not (math.isfinite(args.duration) and args.duration > 0):
        return f"--duration must be a positive number of seconds (got {args.duration:g})"
    if args.rounds < 1:
        return f"--rounds must be >= 1 (got {args.rounds})"
    if args.burn_us < 0:
        return f"--burn-us must be >= 0 (got {args.burn_us})"
    if args.priority is not None and not 0 <= args.priority <= 99:
        return f"--priority must be in [0, 99] (got {args.priority})"
    words = [c.strip() for c in args.clients.split(",") if c.strip()]
    if not words or not all(w.isdigit() for w in words):
        return f"--clients must be comma-separated counts >= 0 (got {args.clients!r})"
    if args.json and not Path(args.json).resolve().parent.is_dir():
        return f"--json must be in an existing directory (got {args.json!r})"
    return None


def _saved(path: str) -> dict[str, Any]:
    """The runs a ``--json`` file holds; a one-line exit 2 if it is not one."""
    problem = None
    try:
        saved = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        problem = exc.strerror
    except (UnicodeDecodeError, ValueError) as exc:
        problem = f"not JSON ({exc})"
    else:
        if not isinstance(saved, dict) or not {"summary", "runs"} <= saved.keys():
            problem = "not a --json file of this benchmark (no 'summary' and 'runs')"
    if problem is not None:
        print(f"service_load.py: error: --table {path}: {problem}", file=sys.stderr)
        raise SystemExit(2)
    return dict(saved)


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
    parser.add_argument(
        "--fifo-only", action="store_true", help="only the runs with a priority (rounds)"
    )
    parser.add_argument("--burn-us", type=int, default=300, help="CPU µs per request")
    parser.add_argument("--loop", choices=["asyncio", "uvloop"], default="asyncio")
    parser.add_argument("--json", help="write every run and the summary to this file")
    parser.add_argument("--table", metavar="FILE", help="print the table of a --json file")
    parser.add_argument("--one", choices=SETUPS, help=argparse.SUPPRESS)
    parser.add_argument("--load", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    refusal = _refusal(args)
    if refusal is not None:
        print(f"service_load.py: error: {refusal}", file=sys.stderr)
        raise SystemExit(2)
    if args.load is not None:
        asyncio.run(generate_load(args.load, int(args.clients)))
    elif args.table is not None:
        saved = _saved(args.table)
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
