"""The supervisor thread of a ``gridtick.Worker``: start, serve, reap, restart.

One thread per worker owns its child process from start to reaping. It starts
the child (``spawn``), serves its status pipe (statistics snapshots, forwarded
structlog events, replies to live changes, the start-up and final outcome),
kills a child that does not start or does not stop in time, reaps it (no
zombie) and, with ``restart="on-failure"``, starts it again after a back-off.
What it saw of one child is an ``_Outcome``; a failure becomes the exception
that ``start()`` or ``stop()``/``wait()`` raises in the caller's thread.

A mixin of ``Worker`` (``gridtick._isolation._worker._parent``): the state is the worker's, set up
in ``Worker.__init__``; the public methods there hand requests to this thread.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from ..._exceptions import (
    ConfigurationError,
    SchedulerStateError,
    SignatureError,
    WorkerFailedError,
)
from ..._modes import SchedulerState
from ..._wake._realtime import RealtimeError
from ._child import ChildConfig, child_main, decode_stats
from ._live import LiveControl

__all__ = ["Supervisor", "set_result"]

_POLL_S = 0.1  # the supervisor's wake-up for deadlines (messages wake it at once)
_START_ERRORS: dict[str, type[Exception]] = {
    "realtime": RealtimeError,
    "configuration": ConfigurationError,
    "signature": SignatureError,
    "state": SchedulerStateError,
}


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


class Supervisor(LiveControl):
    """The supervisor thread's side of ``Worker`` (a mixin: the state is the worker's)."""

    target: str
    image: object
    _log: Any
    _priority: int | None
    _cpus: tuple[int, ...] | None
    _restart: str
    _max_restarts: int
    _backoff: float
    _max_backoff: float
    _backoff_ns: int
    _loop: str
    _duration_ns: int | None
    _stats_ns: int | None
    _start_timeout: float
    _stop_timeout: float
    _kill_after: float
    _image_bytes: bytes
    _kwargs_bytes: bytes
    _death_signal: bool
    _proc: Any
    _stop_requested: bool
    _stop_event: threading.Event
    _started: concurrent.futures.Future[None]
    _done: concurrent.futures.Future[None]
    _failed: WorkerFailedError | None
    _pid: int | None
    _restarts: int
    _at_exit: Callable[[], None]

    def _send_stop(self) -> None:  # with the lock held
        if self._control is not None:
            with contextlib.suppress(OSError):
                self._control.send(("stop",))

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
            set_result(self._started)
            set_result(self._done)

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
        elif kind == "rows":
            self._stream.apply(message[1], message[2])
        elif kind == "reply":
            self._on_reply(message[1], message[2], message[3])
        elif kind == "started":
            out.started = True
            self._pid = message[1]
            self._stream.reset(time.monotonic_ns(), decode_stats(message[2]))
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
                set_result(self._started)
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
            self._stream.reset(time.monotonic_ns(), decode_stats(message[1]))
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


def set_result(future: concurrent.futures.Future[None]) -> None:
    """Resolve ``future`` with ``None`` unless it is already done."""
    with contextlib.suppress(concurrent.futures.InvalidStateError):
        future.set_result(None)
