"""``gridtick.Worker``: a scheduler in a child process of its own.

A cooperative loop cannot preempt, and threads share one interpreter lock: a
busy service delays a tick in its own loop and, less, in a thread beside it. A
child process has its own interpreter: only the kernel's scheduler stands
between its timer and its tasks, and ``priority=`` (SCHED_FIFO) puts it first.

The parent side is one *supervisor* thread per worker. It starts the child
(the ``spawn`` method: a fresh interpreter, never a copy of a parent that has
an event loop and threads), reads the child's status pipe (statistics
snapshots, forwarded structlog events, the start-up and final outcome), reaps
the child when it ends (no zombie) and restarts it with ``restart="on-failure"``.
The child is bound to that thread: ``PR_SET_PDEATHSIG`` kills it when the
thread (or the whole parent) ends, and the end of file on its control pipe
stops it cleanly when the parent is gone; the supervisor thread never ends
before its child has been reaped. The public methods hand requests to it and
wait for its answers, from a coroutine (``start``, ``stop``, ``wait``) or a
plain thread (``start_sync``, ``stop_sync``, ``wait_sync``).

Events (structlog, through ``logger``): the child's own, re-emitted with their
names and fields plus ``worker`` (its name; ``pid`` and ``host`` stay the child's,
so one ``gridtick audit`` keeps the processes apart), and the parent's
``worker_started``, ``worker_failed``, ``worker_restarted``, ``worker_stopped``.
"""

from __future__ import annotations

import asyncio
import atexit
import concurrent.futures
import contextlib
import multiprocessing
import multiprocessing.connection
import os
import pickle
import re
import signal
import socket
import threading
import time
from collections.abc import Iterable, Mapping
from types import TracebackType
from typing import Any, Literal

import structlog

from ._exceptions import (
    ConfigurationError,
    GridtickError,
    SchedulerStateError,
    SignatureError,
    WorkerFailedError,
)
from ._realtime import RealtimeError, RealtimeSettings
from ._runner import loop_factory
from ._scheduler import SchedulerState
from ._stats import TaskStats
from ._task import to_ns
from ._thread import _set_done
from ._worker_child import ChildConfig, child_main, decode_stats
from ._worker_live import LiveControl

__all__ = ["Worker"]

_TARGET = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
_POLL_S = 0.1  # the supervisor's wake-up for deadlines (messages wake it at once)
_START_ERRORS: dict[str, type[Exception]] = {
    "realtime": RealtimeError,
    "configuration": ConfigurationError,
    "signature": SignatureError,
    "state": SchedulerStateError,
}


def _pickled(value: object, argument: str) -> bytes:
    try:
        return pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    except GridtickError:  # the value's own clear refusal (a closed ProcessImage)
        raise
    except Exception as exc:
        raise ConfigurationError(
            f"`{argument}` must be picklable to be sent to the worker process "
            f"({type(exc).__name__}: {exc}) (got {value!r})"
        ) from None


def _seconds(value: object, argument: str) -> float:
    return to_ns(value, argument) / 1e9


class _Outcome:
    """What one child did, as the supervisor saw it."""

    __slots__ = ("clean", "cpu", "exitcode", "failure", "killed", "pid", "started")

    def __init__(self) -> None:
        self.started = False
        self.clean = False
        self.failure: tuple[str, str, str] | None = None  # kind, message, traceback
        self.killed = ""  # why the supervisor killed it, if it did
        self.exitcode: int | None = None
        self.pid: int | None = None
        self.cpu = (0, 0, 0)  # stats stream CPU ns, snapshots, CPU ns while dispatching


class Worker(LiveControl):
    """A scheduler built and run in a child process, supervised from this one.

    ``target`` is an import path ``"package.module:build"``; in the child,
    ``build(image, **kwargs)`` returns a configured ``gridtick.Scheduler``,
    which the child runs with ``priority`` (SCHED_FIFO) and ``cpus`` applied to
    its loop thread, on ``loop`` (``"auto"``, ``"asyncio"``, ``"uvloop"``), for
    ``duration`` (``None``: until stopped).

    * ``image``: a ``gridtick.ProcessImage`` (or any picklable handle) given to
      ``build``; ``kwargs``: more keyword arguments for it (picklable).
    * ``restart``: ``"never"`` (a failure is reported by ``stop()``/``wait()``
      as ``WorkerFailedError``) or ``"on-failure"``: a child that fails after a
      successful start is started again after ``backoff`` seconds, doubling per
      restart up to ``max_backoff``, at most ``max_restarts`` times in all.
      A failed first start is never retried: ``start()`` raises it.
    * ``stats_interval``: seconds between the statistics snapshots the child
      sends (``None``: only at start and at the end).
    * ``logger``: where the child's structlog events are re-emitted (default
      ``structlog.get_logger("gridtick")``); ``name``: the ``worker`` field of
      every event (default: ``target``).
    * ``start_timeout``, ``stop_timeout``: seconds before a child that does not
      start, or does not stop when asked, is killed.
    * ``control_timeout``: seconds a live change (``pause``, ``resume``,
      ``reschedule``, ``remove``, ``add_cyclic``, each also as ``*_sync``)
      waits for the child's answer before ``TimeoutError``.

    Live changes name the child's tasks (a task body cannot cross the process
    boundary; ``add_cyclic`` takes an import path): the child's scheduler
    applies them and answers, and what it refuses is raised here as the same
    exception, with nothing changed (see ``gridtick._worker_live``).

    The child configures structlog to forward its events; a ``build`` that
    calls ``structlog.configure()`` itself, or gives its scheduler a logger of
    its own, takes that over. A script that starts workers must guard its
    entry point with ``if __name__ == "__main__":`` (``spawn`` imports it).
    """

    def __init__(
        self,
        target: str,
        *,
        image: object = None,
        priority: int | None = None,
        cpus: Iterable[int] | None = None,
        restart: Literal["never", "on-failure"] = "never",
        max_restarts: int = 5,
        backoff: object = 0.1,
        max_backoff: object = 10.0,
        loop: Literal["auto", "asyncio", "uvloop"] = "auto",
        duration: object = None,
        kwargs: Mapping[str, Any] | None = None,
        name: str | None = None,
        logger: Any = None,
        stats_interval: object = 0.1,
        start_timeout: object = 30.0,
        stop_timeout: object = 5.0,
        control_timeout: object = 5.0,
    ) -> None:
        if not isinstance(target, str) or not _TARGET.match(target):
            raise ConfigurationError(
                f"`target` must be an import path 'package.module:callable' (got {target!r})"
            )
        if restart not in ("never", "on-failure"):
            raise ConfigurationError(
                f'`restart` must be "never" or "on-failure" (got {restart!r})'
            )
        if type(max_restarts) is not int or max_restarts < 0:
            raise ConfigurationError(f"`max_restarts` must be an int >= 0 (got {max_restarts!r})")
        if name is not None and (not isinstance(name, str) or not name):
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        if kwargs is not None and not isinstance(kwargs, Mapping):
            raise ConfigurationError(f"`kwargs` must be a mapping or None (got {kwargs!r})")
        settings = RealtimeSettings(None, priority, cpus)  # validated here, applied there
        loop_factory(loop)  # an unknown loop, or uvloop missing, is refused here
        self.target = target
        self.name = name or target
        self.image = image
        self._priority = priority
        self._cpus = None if cpus is None else tuple(sorted({int(c) for c in cpus}))
        self._restart = restart
        self._max_restarts = max_restarts
        self._backoff = _seconds(backoff, "backoff")
        self._max_backoff = _seconds(max_backoff, "max_backoff")
        self._loop = loop
        self._duration_ns = None if duration is None else to_ns(duration, "duration")
        self._stats_ns = (
            None if stats_interval is None else to_ns(stats_interval, "stats_interval")
        )
        self._start_timeout = _seconds(start_timeout, "start_timeout")
        self._stop_timeout = _seconds(stop_timeout, "stop_timeout")
        self._control_timeout = _seconds(control_timeout, "control_timeout")
        self._image_bytes = _pickled(image, "image")
        self._kwargs_bytes = _pickled(dict(kwargs or {}), "kwargs")
        del settings
        self._logger = logger
        self._log: Any = None
        self._death_signal = True  # tests turn it off to see the pipe watchdog alone

        self._lock = threading.Lock()
        self._state = SchedulerState.CREATED
        self._begun = False
        self._thread: threading.Thread | None = None
        self._proc: Any = None
        self._control: multiprocessing.connection.Connection | None = None
        self._stop_requested = False
        self._stop_event = threading.Event()
        self._kill_after = self._stop_timeout
        self._started: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._done: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._failed: WorkerFailedError | None = None
        self._snapshot: tuple[int, dict[str, TaskStats]] = (0, {})
        self._pid: int | None = None
        self._restarts = 0
        self._backoff_ns = 0
        self._init_calls()

    # ------------------------------------------------------------------ state

    @property
    def state(self) -> SchedulerState:
        """created -> running -> stopping -> closed (or failed)."""
        return self._state

    @property
    def pid(self) -> int | None:
        """The current (or last) child's process id."""
        return self._pid

    @property
    def restarts(self) -> int:
        """How many times the child was started again after a failure."""
        return self._restarts

    @property
    def failed(self) -> WorkerFailedError | None:
        """The failure that ended the worker, once it has (``None`` otherwise)."""
        return self._failed

    def stats(self) -> dict[str, TaskStats]:
        """The child's latest statistics snapshot, by task name (``{}`` before the start).

        Snapshots arrive every ``stats_interval`` (default 100 ms), and once more
        at the end; after a restart, they are the new child's.
        """
        return dict(self._snapshot[1])

    @property
    def stats_ns(self) -> int:
        """When the latest snapshot was taken (CLOCK_MONOTONIC ns; 0 before the first)."""
        return self._snapshot[0]

    def __repr__(self) -> str:
        return (
            f"<Worker {self.name!r} {self._state.value} pid={self._pid} restarts={self._restarts}>"
        )

    # ------------------------------------------------------------------ control

    def _begin(self) -> concurrent.futures.Future[None]:
        with self._lock:
            if self._begun:
                raise SchedulerStateError(
                    f"start() needs a worker that has not started yet (state is "
                    f"{self._state.value}); a worker runs once, create a new one"
                )
            self._begun = True
        self._log = self._logger if self._logger is not None else structlog.get_logger("gridtick")
        thread = threading.Thread(
            target=self._supervise, name=f"gridtick-worker:{self.name}", daemon=True
        )
        self._thread = thread
        atexit.register(self._at_exit)
        thread.start()
        return self._started

    async def start(self) -> None:
        """Start the child; return once its scheduler dispatches.

        A failed start raises what prevented it, with the child gone:
        ``ConfigurationError`` (target not importable, bad option in the child),
        ``SignatureError`` (target did not return a ``Scheduler``),
        ``RealtimeError`` (priority or CPUs refused), ``WorkerFailedError``
        (the build raised, or the child died), with the child's traceback.
        """
        started = self._begin()
        try:
            await _wait(started)
        except asyncio.CancelledError:
            self._request_stop(None)
            raise
        except BaseException:
            self._join_thread()
            raise

    def start_sync(self) -> None:
        """``start()`` for a plain thread (blocks until the child dispatches)."""
        started = self._begin()
        try:
            started.result()
        except BaseException:
            self._request_stop(None)
            self._join_thread()
            raise

    def _request_stop(self, timeout: object) -> None:
        with self._lock:
            if timeout is not None:
                self._kill_after = _seconds(timeout, "timeout")
            self._stop_requested = True
            if self._state is SchedulerState.RUNNING:
                self._state = SchedulerState.STOPPING
            self._stop_event.set()
            self._send_stop()

    def _send_stop(self) -> None:  # with the lock held
        if self._control is not None:
            with contextlib.suppress(OSError):
                self._control.send(("stop",))

    async def stop(self, timeout: object = None) -> None:
        """Stop the child and wait for it to end; raise ``WorkerFailedError`` if it failed.

        ``timeout`` (default ``stop_timeout``): seconds before a child that does
        not stop is killed. Idempotent; a worker never started is just closed.
        """
        if not self._stop_unstarted():
            self._request_stop(timeout)
            await _wait(self._done)
            self._join_thread()
        self._raise_failure()

    def stop_sync(self, timeout: object = None) -> None:
        """``stop()`` for a plain thread."""
        if not self._stop_unstarted():
            self._request_stop(timeout)
            self._done.result()
            self._join_thread()
        self._raise_failure()

    async def wait(self) -> None:
        """Wait for the worker to end by itself (its ``duration``, or a failure)."""
        self._check_begun("wait")
        await _wait(self._done)
        self._join_thread()
        self._raise_failure()

    def wait_sync(self, timeout: float | None = None) -> None:
        """``wait()`` for a plain thread; ``TimeoutError`` if still running after ``timeout``."""
        self._check_begun("wait_sync")
        try:
            self._done.result(timeout)
        except concurrent.futures.TimeoutError:
            raise TimeoutError(
                f"worker {self.name!r} still running after wait_sync(timeout={timeout})"
            ) from None
        self._join_thread()
        self._raise_failure()

    def _stop_unstarted(self) -> bool:
        with self._lock:
            if self._begun:
                return False
            self._begun = True
            self._state = SchedulerState.CLOSED
            _set_result(self._started)
            _set_result(self._done)
            return True

    def _check_begun(self, method: str) -> None:
        if not self._begun:
            raise SchedulerStateError(f"{method}() needs a started worker (state is created)")

    def _raise_failure(self) -> None:
        if self._failed is not None:
            raise self._failed

    def _join_thread(self) -> None:
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()

    def _at_exit(self) -> None:
        with contextlib.suppress(BaseException):
            self.stop_sync()

    # ------------------------------------------------------------------ context managers

    async def __aenter__(self) -> Worker:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            await self.stop()
        except WorkerFailedError:
            if exc is None:
                raise  # else the block's own exception goes on; the failure was logged

    def __enter__(self) -> Worker:
        self.start_sync()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.stop_sync()
        except WorkerFailedError:
            if exc is None:
                raise

    # ------------------------------------------------------------------ the supervisor thread

    def _supervise(self) -> None:
        try:
            while True:
                outcome = self._run_child()
                if not self._started.done():  # the first start failed: raise it from start()
                    stopped = self._stop_requested and outcome.failure is None
                    self._state = SchedulerState.CLOSED if stopped else SchedulerState.FAILED
                    self._started.set_exception(self._start_error(outcome))
                    return
                if outcome.clean or (self._stop_requested and not outcome.failure):
                    self._state = SchedulerState.CLOSED
                    self._event(
                        "info",
                        "worker_stopped",
                        worker_pid=outcome.pid,
                        exitcode=outcome.exitcode,
                        restarts=self._restarts,
                        reason=outcome.killed or ("stopped" if outcome.clean else "killed"),
                        stats_stream_cpu_ns=outcome.cpu[0],
                        stats_snapshots=outcome.cpu[1],
                        run_cpu_ns=outcome.cpu[2],
                    )
                    return
                failure = self._run_error(outcome)
                self._event(
                    "error",
                    "worker_failed",
                    worker_pid=outcome.pid,
                    exitcode=outcome.exitcode,
                    error=str(failure),
                    restarts=self._restarts,
                    exception=failure.traceback,
                )
                if self._restart == "on-failure" and self._restarts < self._max_restarts:
                    delay = min(self._backoff * 2**self._restarts, self._max_backoff)
                    self._backoff_ns = round(delay * 1e9)
                    if self._stop_event.wait(delay):  # asked to stop meanwhile
                        self._state = SchedulerState.CLOSED
                        return
                    self._restarts += 1
                    continue
                if self._restart == "on-failure":
                    failure = WorkerFailedError(
                        f"{failure} (gave up after {self._restarts} restarts)",
                        traceback=failure.traceback,
                        exitcode=failure.exitcode,
                    )
                self._failed = failure
                self._state = SchedulerState.FAILED
                return
        except BaseException as exc:  # a bug here must not leave callers waiting forever
            self._failed = WorkerFailedError(f"worker {self.name!r} supervisor failed: {exc!r}")
            self._state = SchedulerState.FAILED
            if not self._started.done():
                self._started.set_exception(self._failed)
        finally:
            atexit.unregister(self._at_exit)
            _set_result(self._started)
            _set_result(self._done)

    def _run_child(self) -> _Outcome:
        """Start one child, serve its pipe until it ends, reap it."""
        ctx = multiprocessing.get_context("spawn")
        config = ChildConfig(
            name=self.name,
            target=self.target,
            image=self._image_bytes,
            kwargs=self._kwargs_bytes,
            priority=self._priority,
            cpus=self._cpus,
            loop=self._loop,
            duration_ns=self._duration_ns,
            stats_interval_ns=self._stats_ns,
            parent_pid=os.getpid(),
            death_signal=self._death_signal,
        )
        status_r, status_w = ctx.Pipe(duplex=False)
        control_r, control_w = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=child_main,
            args=(pickle.dumps(config), status_w, control_r),
            name=f"gridtick-worker:{self.name}",
        )
        out = _Outcome()
        try:
            proc.start()
        except BaseException:
            for conn in (status_r, status_w, control_r, control_w):
                conn.close()
            raise
        status_w.close()  # the child's ends: EOF on status once the child is gone
        control_r.close()
        out.pid = proc.pid
        with self._lock:
            self._proc, self._control = proc, control_w
        try:
            self._serve_pipe(proc, status_r, out)
        finally:
            with self._lock:
                self._control = None
            self._fail_calls(out.pid)
            control_w.close()
            status_r.close()
            proc.join(self._stop_timeout)
            if proc.exitcode is None:  # closed its pipe but lingers
                proc.kill()
                proc.join()
            out.exitcode = proc.exitcode
            proc.close()
        return out

    def _serve_pipe(
        self, proc: Any, status: multiprocessing.connection.Connection, out: _Outcome
    ) -> None:
        start_deadline = time.monotonic() + self._start_timeout
        kill_at: float | None = None
        while True:
            ready = multiprocessing.connection.wait([status, proc.sentinel], _POLL_S)
            if status in ready:
                try:
                    data = status.recv_bytes()
                except (EOFError, OSError):
                    return
                self._on_message(pickle.loads(data), out)
                continue
            if proc.sentinel in ready:  # gone; what it sent before is still in the pipe
                with contextlib.suppress(EOFError, OSError):
                    while status.poll():
                        self._on_message(pickle.loads(status.recv_bytes()), out)
                return
            now = time.monotonic()
            if kill_at is None and self._stop_requested:
                # a child still starting is not listening yet: stopped at once
                kill_at = now + (self._kill_after if out.started else 0.0)
            if not out.started and now > start_deadline and not out.killed:
                out.killed = "start_timeout"
                proc.kill()
            if kill_at is not None and now >= kill_at and not out.killed:
                out.killed = "stop_timeout" if out.started else "stopped_while_starting"
                proc.kill()

    def _on_message(self, message: tuple[Any, ...], out: _Outcome) -> None:
        kind = message[0]
        if kind == "log":
            self._reemit(message[1], message[2], out.pid)
        elif kind == "stats":
            self._snapshot = (message[1], decode_stats(message[2]))
        elif kind == "reply":
            self._on_reply(message[1], message[2], message[3])
        elif kind == "started":
            out.started = True
            self._pid = message[1]
            self._snapshot = (time.monotonic_ns(), decode_stats(message[2]))
            first = not self._started.done()
            with self._lock:
                if self._state is SchedulerState.CREATED:
                    self._state = SchedulerState.RUNNING
                if self._stop_requested:
                    self._send_stop()
            if first:
                self._event(
                    "info",
                    "worker_started",
                    worker_pid=self._pid,
                    target=self.target,
                    priority=self._priority,
                    cpus=list(self._cpus) if self._cpus is not None else None,
                    loop=self._loop,
                )
                _set_result(self._started)
            else:
                self._event(
                    "warning",
                    "worker_restarted",
                    worker_pid=self._pid,
                    restarts=self._restarts,
                    backoff_ns=self._backoff_ns,
                )
        elif kind == "failed":
            out.failure = (message[1], message[2], message[3])
        elif kind == "stopped":
            out.clean = True
            self._snapshot = (time.monotonic_ns(), decode_stats(message[1]))
            out.cpu = (message[2], message[3], message[4])

    def _reemit(self, level: str, fields: dict[str, Any], pid: int | None) -> None:
        event = fields.pop("event", "")
        fields.setdefault("pid", pid)
        fields["worker"] = self.name
        method = getattr(self._log, level, None)
        if not callable(method):
            method = self._log.info
        with contextlib.suppress(Exception):  # a failing logger must not stop the supervisor
            method(event, **fields)

    def _event(self, level: str, event: str, **fields: Any) -> None:
        with contextlib.suppress(Exception):
            getattr(self._log, level)(
                event, worker=self.name, pid=os.getpid(), host=socket.gethostname(), **fields
            )

    def _describe(self, out: _Outcome) -> tuple[str, str | None]:
        """The message and traceback of a child that did not end cleanly."""
        if out.failure is not None:
            _, message, text = out.failure
            return f"worker {self.name!r} (pid {out.pid}) failed: {message}", text
        if out.killed == "start_timeout":
            return (
                f"worker {self.name!r} (pid {out.pid}) did not start within "
                f"{self._start_timeout:g} s and was killed"
            ), None
        code = out.exitcode
        if code is not None and code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
        else:
            how = (
                f"exited with code {code} without reporting (see its stderr; a script "
                "that starts workers must guard its entry point with "
                '`if __name__ == "__main__":`, as the child imports it)'
            )
        return f"worker {self.name!r} (pid {out.pid}) {how}", None

    def _start_error(self, out: _Outcome) -> Exception:
        if out.failure is not None and out.failure[0] in _START_ERRORS:
            kind, message, child_traceback = out.failure
            error = _START_ERRORS[kind](message)
            if child_traceback:
                error.add_note(f"Traceback in the worker process:\n{child_traceback.rstrip()}")
            return error
        return self._run_error(out)

    def _run_error(self, out: _Outcome) -> WorkerFailedError:
        message, text = self._describe(out)
        return WorkerFailedError(message, traceback=text, exitcode=out.exitcode)


def _set_result(future: concurrent.futures.Future[None]) -> None:
    with contextlib.suppress(concurrent.futures.InvalidStateError):
        future.set_result(None)


async def _wait(future: concurrent.futures.Future[None]) -> None:
    """Await a concurrent future without cancelling it if the awaiting task is cancelled."""
    loop = asyncio.get_running_loop()
    relay: asyncio.Future[None] = loop.create_future()

    def done(_: object) -> None:
        with contextlib.suppress(RuntimeError):  # that loop is closed: nobody waits
            loop.call_soon_threadsafe(_set_done, relay)

    future.add_done_callback(done)
    await relay
    future.result()
