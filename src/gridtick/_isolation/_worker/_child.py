"""The child side of ``gridtick.Worker``, and the wire format both sides share.

The child is started with the ``spawn`` method (a fresh interpreter: the parent
has an event loop and threads, which ``fork`` would copy half-alive). It gets
two one-way pipes: *status* (child -> parent) and *control* (parent -> child).

Start-up, in order: bind its life to the parent (``PR_SET_PDEATHSIG`` =
SIGKILL, then check the parent is still the one that started it), ignore
SIGINT (a Ctrl-C reaches the whole process group; the parent decides), send
structlog events over the pipe, attach the image, import the target, build the
scheduler, apply priority and CPUs to the thread that will run it, start it.
The first message is the outcome: ``started`` or ``failed``, so the parent's
``start()`` knows it before it returns.

Messages on *status* (pickled tuples):

* ``("started", pid, stats)``: dispatching; the first statistics snapshot.
* ``("rows", taken_ns, rows)``: every ``stats_interval`` while running, what changed
  in each task's account (``_worker._stream``: the parent keeps the account).
* ``("log", level, event_dict)``: one structlog event (exceptions rendered
  to text, values that do not pickle sent as their ``repr``).
* ``("failed", kind, message, traceback_text)``: ``kind`` is the family of
  the error, for the parent to raise the matching one (``realtime``,
  ``configuration``, ``signature``, ``state``, ``error``); before ``started``
  it is a failed start.
* ``("stopped", stats, stream_cpu_ns, snapshots, run_cpu_ns)``: a clean end,
  with the CPU time the statistics stream took, and the process's CPU time from
  the start of dispatch to its end.

Complete statistics (``started``, ``stopped``, a removed task's) travel in a compact
form (tuples of the fields, ``encode_stats``): building and pickling the frozen
objects costs several times more.

On *control*: ``("stop",)``, and ``("call", call_id, op, args)`` (a live change,
answered on *status* with ``("reply", call_id, ok, value)``; see ``_worker._calls``
and ``_worker._answer``). End of file on it means the parent is gone (the watchdog
beside ``PR_SET_PDEATHSIG``): the scheduler stops at once.

Two things the child does for its grid, found by tracing a loaded worker
(``docs/benchmarks.md``, "Under load"): it collects before the first tick and
freezes its start-up heap once dispatching (the run's first generation-1
collection otherwise traversed the ~29 000 objects start-up left young, 1.4-3 ms:
one or two slots), and each piece of the statistics stream starts only where the
scheduler's own room before its next tick fits the piece's last cost
(``_clear_of_ticks``, below; a piece ahead of an overdue tick used to take it past
the next expiry).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import dataclasses
import gc
import importlib
import os
import pickle
import signal
import sys
import threading
import time
import traceback
import typing
from collections.abc import Callable, Mapping, MutableMapping
from functools import partial
from multiprocessing.connection import Connection
from typing import Any

import structlog

from ..._exceptions import ConfigurationError, SchedulerStateError, SignatureError
from ..._modes import SchedulerState
from ..._record._histogram import Summary
from ..._record._stats import TaskStats
from ..._wake._realtime import RealtimeError, RealtimeSettings
from ._stream import Row, take_row

__all__ = ["ChildConfig", "child_main", "decode_stats", "encode_stats"]

_PR_SET_PDEATHSIG = 1

# ---------------------------------------------------------------------- wire format

_FIELDS = [f.name for f in dataclasses.fields(TaskStats)]
_HINTS = typing.get_type_hints(TaskStats)
_SUMMARY_AT = frozenset(i for i, name in enumerate(_FIELDS) if _HINTS[name] is Summary)
_SUMMARY_FIELDS = [f.name for f in dataclasses.fields(Summary)]

Encoded = list[tuple[Any, ...]]


def encode_stats(stats: Mapping[str, TaskStats]) -> Encoded:
    """``{name: TaskStats}`` as a list of plain tuples (fields in declaration order)."""
    out = []
    for s in stats.values():
        row = []
        for i, name in enumerate(_FIELDS):
            value = getattr(s, name)
            if i in _SUMMARY_AT:
                value = tuple(getattr(value, f) for f in _SUMMARY_FIELDS)
            row.append(value)
        out.append(tuple(row))
    return out


def decode_stats(rows: Encoded) -> dict[str, TaskStats]:
    """The inverse of ``encode_stats``."""
    result = {}
    for row in rows:
        values: list[Any] = [Summary(*v) if i in _SUMMARY_AT else v for i, v in enumerate(row)]
        stats = TaskStats(*values)
        result[stats.name] = stats
    return result


# ---------------------------------------------------------------------- the child


@dataclasses.dataclass(frozen=True)
class ChildConfig:
    """What the child needs, pickled by the parent (so a failure to pickle shows there)."""

    name: str
    target: str
    image: bytes  # pickled apart, so that attaching it in the child is a reported step
    kwargs: bytes
    priority: int | None
    cpus: tuple[int, ...] | None
    loop: str
    duration_ns: int | None
    stats_interval_ns: int | None
    parent_pid: int
    death_signal: bool = True


class _Sender:
    """The status pipe, shared by the loop thread and any thread that logs."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._lock = threading.Lock()
        self.broken = False

    def send(self, message: tuple[Any, ...]) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self.broken:
                return
            try:
                self._conn.send_bytes(data)
            except OSError:  # the parent is gone; the watchdog stops us
                self.broken = True


def _plain(value: object) -> object:
    if value is None or type(value) in (str, int, float, bool):
        return value
    try:
        pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        return repr(value)
    return value


class _Forward:
    """The last structlog processor in the child: hand the event to the parent."""

    def __init__(self, sender: _Sender) -> None:
        self._sender = sender

    def __call__(self, logger: object, method: str, event_dict: MutableMapping[str, Any]) -> Any:
        level = event_dict.pop("level", method)
        fields = {str(k): _plain(v) for k, v in event_dict.items()}
        self._sender.send(("log", level, fields))
        raise structlog.DropEvent


def _configure_logging(sender: _Sender) -> None:
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.format_exc_info,
            _Forward(sender),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(0),
        logger_factory=structlog.ReturnLoggerFactory(),
        cache_logger_on_first_use=False,
    )


def _bind_to_parent(parent_pid: int) -> None:
    """SIGKILL when the thread that started us ends; and exit if the parent is gone."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pipe watchdog alone
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl: nobody to serve
        os._exit(0)


def _kind(exc: BaseException) -> str:
    if isinstance(exc, RealtimeError):
        return "realtime"
    if isinstance(exc, SignatureError):
        return "signature"
    if isinstance(exc, ConfigurationError):
        return "configuration"
    return "error"


class _Failure(Exception):
    """A start-up step failed; ``kind`` and ``message`` say how to report it."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message


def _build(config: ChildConfig) -> tuple[Any, object]:
    """The image (attached) and the scheduler the target builds with it."""
    from ..._scheduler import Scheduler

    try:
        image = pickle.loads(config.image)
    except Exception as exc:
        raise _Failure(
            "configuration",
            f"`image` could not be attached in the worker process: {type(exc).__name__}: {exc}",
        ) from exc
    kwargs = pickle.loads(config.kwargs)

    module_name, _, attr = config.target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as exc:
        raise _Failure(
            "configuration",
            f"`target` {config.target!r} could not be imported in the worker process: "
            f"{type(exc).__name__}: {exc}",
        ) from exc
    if not callable(obj):
        raise _Failure(
            "signature", f"`target` {config.target!r} must be callable (got {type(obj).__name__})"
        )
    try:
        sched = obj(image, **kwargs)
    except Exception as exc:
        kind = _kind(exc)  # a ConfigurationError of the build's own is raised as one
        raise _Failure(
            kind,
            str(exc)
            if kind != "error"
            else f"`target` {config.target!r} raised {exc!r} while building the scheduler",
        ) from exc
    if not isinstance(sched, Scheduler):
        raise _Failure(
            "signature",
            f"`target` {config.target!r} must return a gridtick.Scheduler "
            f"(got {type(sched).__name__})",
        )
    if sched.state is not SchedulerState.CREATED:
        raise _Failure(
            "state",
            f"`target` {config.target!r} must return a scheduler that has not run yet "
            f"(state is {sched.state.value})",
        )
    return sched, image


async def _serve(
    sched: Any,
    image: object,
    config: ChildConfig,
    sender: _Sender,
    control: Connection,
    cpu: list[int],
) -> None:
    from .._thread import start_dispatch
    from ._answer import answer_call

    loop = asyncio.get_running_loop()
    run = await start_dispatch(sched, duration_ns=config.duration_ns)
    gc.freeze()  # the start-up heap, collected just before (see child_main)
    cpu[2] = time.process_time_ns()
    sender.send(("started", os.getpid(), encode_stats(sched.stats())))

    def on_control() -> None:
        try:
            message = control.recv()
        except (EOFError, OSError):  # the parent is gone
            loop.remove_reader(control.fileno())
            sched.stop()
            return
        if message == ("stop",):
            sched.stop()
        elif message[0] == "call":
            answer_call(sched, image, message, sender.send)

    loop.add_reader(control.fileno(), on_control)
    loop.add_signal_handler(signal.SIGTERM, sched.stop)
    streamer = None
    if config.stats_interval_ns:
        streamer = loop.create_task(_stream(sched, config.stats_interval_ns / 1e9, sender, cpu))
    try:
        await run
    finally:
        if streamer is not None:
            streamer.cancel()
        loop.remove_reader(control.fileno())
        loop.remove_signal_handler(signal.SIGTERM)


_STREAM_BUDGET = 0.01
"""Share of a core the statistics stream may use on average: with many tasks (a row
costs 0.1-0.3 ms per busy 1 kHz task with cold caches, mostly accounting its buffered
runs) messages come less often."""
_SLICE_NS = 200_000
"""CPU time a message's rows may take in one loop pass before they let the ticks through."""


async def _clear_of_ticks(sched: Any, need_ns: float) -> None:
    """Return when ``need_ns`` fit before the scheduler's next wake, or right after one.

    A piece of the stream that would still run when a tick expires delays that
    tick by what is left of it (a 1 kHz task lost a slot to most snapshots taken
    late in a period). The room is the scheduler's own (``_idle_ns``: to its next
    wake for a slot); when it is too small, or gone because a tick is already
    overdue (the previous piece ran past it and the loop has not served it yet),
    the piece is held as the scheduler's background work is (``Background.postponed``, see
    ``Background.yield_to_grid``) until that wake has started its runs, and the room
    is looked at again: after a late wake it can still be too small (a piece of
    1.2 ms let go 0.5 ms after a late wake took the next tick past the one after
    it, a skipped slot). A loop pass alone would not do: the piece would run
    before the overdue tick in it. At most three quarters of a period are asked
    for (a piece longer than that cannot fit: it starts right after a wake), and
    after ``_MAX_HOLDS`` wakes without room it goes right after the last one (a
    task set that leaves less room each period does not starve the stream).
    Without a grid, or with the scheduler not running, there is nothing to keep
    clear of. The scheduler's clock is the one that counts (virtual time included).
    """
    base: int = getattr(sched, "_base_ns", 0)
    if not base:
        return
    need = min(need_ns, base * 3 // 4)
    for _ in range(_MAX_HOLDS):
        if sched.state is not SchedulerState.RUNNING:  # nothing would hand the piece back
            return
        if sched._idle_ns() >= need:
            return
        held: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        sched._background.postponed.append((_release, (held,)))
        await held


_MAX_HOLDS = 4
"""Wakes a stream piece waits at most for room before the next tick (then goes)."""


def _release(held: asyncio.Future[None]) -> None:
    if not held.done():  # the stream may have been cancelled meanwhile
        held.set_result(None)


async def _stream(
    sched: Any,
    interval: float,
    sender: _Sender,
    cpu: list[int],
    take: Callable[[str], Row | None] | None = None,
) -> None:
    """Send the statistics stream's rows every ``interval`` s, counting its CPU time in ``cpu``.

    A message is one row per task (``_worker._stream.take_row``, or ``take``): what
    changed in its account since the last one. The rows are taken in slices of
    ``_SLICE_NS`` with a loop pass between them, so a scheduler with many tasks is
    never blocked for long; the interval stretches so that the stream stays within
    ``_STREAM_BUDGET`` on average (a moving average of the cost, so one slow message
    does not delay the next). Every slice starts where it fits between two ticks
    (``_clear_of_ticks``, with a row's cost as last measured).
    """
    clock = time.thread_time_ns
    take_one = take or partial(take_row, sched)
    wait = interval
    cost = 0.0  # moving average of a message's CPU time, s
    each = {"take": 0.0, "send": 0.0}  # last cost of one item, ns

    while True:
        await asyncio.sleep(wait)
        spent = 0
        rows: list[Row] = []
        names = list(sched.task_names)
        i = 0
        while i < len(names):
            await _clear_of_ticks(sched, each["take"])
            first = i
            t0 = end = clock()
            while i < len(names) and end - t0 < _SLICE_NS:
                row = take_one(names[i])
                if row is not None:
                    rows.append(row)
                i += 1
                end = clock()
            each["take"] = (end - t0) / (i - first)
            spent += end - t0
            if i < len(names):
                await asyncio.sleep(0)  # a loop pass between slices (an overdue tick: see above)
        await _clear_of_ticks(sched, each["send"])
        t0 = clock()
        sender.send(("rows", time.monotonic_ns(), rows))
        each["send"] = float(clock() - t0)
        spent += int(each["send"])
        cpu[0] += spent
        cpu[1] += 1
        cost = spent / 1e9 if cpu[1] == 1 else 0.9 * cost + 0.1 * spent / 1e9
        wait = max(interval, cost / _STREAM_BUDGET)


def child_main(payload: bytes, status: Connection, control: Connection) -> None:
    """The worker process's entry point (``multiprocessing.Process`` target)."""
    config: ChildConfig = pickle.loads(payload)
    if config.death_signal:
        _bind_to_parent(config.parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sender = _Sender(status)
    _configure_logging(sender)
    cpu = [0, 0, 0]  # CPU ns spent streaming statistics, snapshots sent, CPU ns at start
    image: object = None
    try:
        try:
            sched, image = _build(config)
            RealtimeSettings(None, config.priority, config.cpus).apply()
        except RealtimeError as exc:
            raise _Failure("realtime", str(exc)) from exc
        except ConfigurationError as exc:
            raise _Failure(_kind(exc), str(exc)) from exc
        from ..._runner import loop_factory

        # The start-up heap (the interpreter, the target's imports, the scheduler just
        # built: ~29 000 objects for a bare target) is collected here, before any tick,
        # and frozen once the scheduler dispatches (_serve): the collector's older
        # generations then hold only what the run itself keeps. Left to it, the first
        # generation-1 collection of the run traversed the start-up leftovers for
        # 1.4-3 ms on the reference VM (a skipped slot at 1 kHz, in every run), and a
        # full collection of that heap takes 17-27 ms.
        gc.collect()
        with asyncio.Runner(loop_factory=loop_factory(config.loop)) as runner:
            runner.run(_serve(sched, image, config, sender, control, cpu))
        final = encode_stats(sched.stats())
        sender.send(("stopped", final, cpu[0], cpu[1], time.process_time_ns() - cpu[2]))
    except BaseException as exc:
        cause: BaseException | None = exc
        if isinstance(exc, _Failure):  # our own check: only the cause's traceback tells more
            kind, message, cause = exc.kind, exc.message, exc.__cause__
        else:
            kind = "state" if isinstance(exc, SchedulerStateError) else _kind(exc)
            message = f"{type(exc).__name__}: {exc}"
        text = "".join(traceback.format_exception(cause)) if cause is not None else ""
        sender.send(("failed", kind, message, text))
        status.close()
        sys.exit(1)
    finally:
        close = getattr(image, "close", None)
        if callable(close):
            with contextlib.suppress(Exception):  # best effort: the parent owns the segment
                close()
    status.close()
