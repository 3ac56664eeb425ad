"""The supervisor thread of a ``gridtick.Worker``: start, serve, reap, restart.

One thread per worker owns its child process from start to reaping. It starts
the child (``spawn``), serves its status pipe (statistics snapshots, forwarded
structlog events, replies to live changes, the start-up and final outcome),
kills a child that does not start or does not stop in time, reaps it (no
zombie) and, with ``restart="on-failure"``, starts it again after a back-off.
What it saw of one child is an ``_Outcome``; a failure becomes the exception
that ``start()`` or ``stop()``/``wait()`` raises in the caller's thread.

``Supervisor`` owns the worker's lifecycle: its state, its thread, the child
process and its control pipe, the stop request, the outcome. The façade
``Worker`` (``_worker._parent``) holds it and hands it requests (``begin``,
``request_stop``); the live calls (``_worker._calls.LiveCalls``) send through
``sending``, and their replies and the child's statistics rows are routed from
here to the ``LiveCalls`` and the ``StreamMirror`` it is given.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import socket
import threading
import time
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any

import structlog

from ..._exceptions import (
    ConfigurationError,
    SchedulerStateError,
    SignatureError,
    WorkerFailedError,
)
from ..._modes import SchedulerState
from ..._wake._realtime import RealtimeError
from ._calls import LiveCalls
from ._child import ChildConfig, child_main, decode_stats
from ._stream import StreamMirror

__all__ = ["RestartPolicy", "Supervisor", "set_result"]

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


@dataclasses.dataclass(frozen=True)
class RestartPolicy:
    """``restart``, ``max_restarts`` and the back-off (seconds) of a worker."""

    restart: str
    max_restarts: int
    backoff: float
    max_backoff: float

    def delay(self, restarts: int) -> float | None:
        """Seconds before the next start after ``restarts`` restarts; ``None``: give up."""
        if self.restart != "on-failure" or restarts >= self.max_restarts:
            return None
        return min(self.backoff * 2**restarts, self.max_backoff)


class Supervisor:
    """One worker's child process from start to reaping, and the thread that serves it."""

    def __init__(
        self,
        config: ChildConfig,
        policy: RestartPolicy,
        *,
        logger: Any,
        start_timeout: float,
        stop_timeout: float,
        control_timeout: float,
        stream: StreamMirror,
    ) -> None:
        self.name = config.name
        self._config = config
        self._policy = policy
        self._logger = logger
        self._log: Any = None
        self._start_timeout = start_timeout
        self._stop_timeout = stop_timeout
        self._stream = stream
        self.calls = LiveCalls(self.name, control_timeout, stream, self.sending)
        self.death_signal = config.death_signal  # tests turn it off to see the pipe watchdog

        self._lock = threading.Lock()
        self.state = SchedulerState.CREATED
        self._begun = False
        self._thread: threading.Thread | None = None
        self._control: Connection | None = None
        self._stop_requested = False
        self._stop_event = threading.Event()
        self._kill_after = stop_timeout
        self.started: concurrent.futures.Future[None] = concurrent.futures.Future()
        self.done: concurrent.futures.Future[None] = concurrent.futures.Future()
        self.failed: WorkerFailedError | None = None
        self.pid: int | None = None
        self.restarts = 0
        self._backoff_ns = 0

    # ------------------------------------------------------------------ requests

    def begin(self) -> concurrent.futures.Future[None]:
        """Start the supervisor thread (once); the future resolves when the child dispatches."""
        with self._lock:
            if self._begun:
                raise SchedulerStateError(
                    f"start() needs a worker that has not started yet (state is "
                    f"{self.state.value}); a worker runs once, create a new one"
                )
            self._begun = True
        self._log = self._logger if self._logger is not None else structlog.get_logger("gridtick")
        thread = threading.Thread(
            target=self._supervise, name=f"gridtick-worker:{self.name}", daemon=True
        )
        self._thread = thread
        atexit.register(self._at_exit)
        thread.start()
        return self.started

    def request_stop(self, kill_after: float | None) -> None:
        """Ask the child to stop; kill it ``kill_after`` s later (``None``: ``stop_timeout``)."""
        with self._lock:
            if kill_after is not None:
                self._kill_after = kill_after
            self._stop_requested = True
            if self.state is SchedulerState.RUNNING:
                self.state = SchedulerState.STOPPING
            self._stop_event.set()
            self._send_stop()

    def close_unstarted(self) -> bool:
        """Close a worker never started (and say so); ``False`` if it was started."""
        with self._lock:
            if self._begun:
                return False
            self._begun = True
            self.state = SchedulerState.CLOSED
            set_result(self.started)
            set_result(self.done)
            return True

    def check_begun(self, method: str) -> None:
        """Refuse ``method`` on a worker never started."""
        if not self._begun:
            raise SchedulerStateError(f"{method}() needs a started worker (state is created)")

    def raise_failure(self) -> None:
        """Raise the failure that ended the worker, if one did."""
        if self.failed is not None:
            raise self.failed

    def join(self) -> None:
        """Wait for the supervisor thread to end (not from that thread itself)."""
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()

    @contextlib.contextmanager
    def sending(self, op: str) -> Iterator[Connection]:
        """The running child's control pipe, under the lock; or refuse ``op``."""
        with self._lock:
            control = self._control
            if self.state is not SchedulerState.RUNNING or control is None:
                state = "restarting" if self.state is SchedulerState.RUNNING else self.state.value
                raise SchedulerStateError(
                    f"{op}() needs a running worker (worker {self.name!r} is {state})"
                )
            yield control

    def _at_exit(self) -> None:
        with contextlib.suppress(BaseException):
            self.request_stop(None)
            self.done.result()
            self.join()

    def _send_stop(self) -> None:  # with the lock held
        if self._control is not None:
            with contextlib.suppress(OSError):
                self._control.send(("stop",))

    # ------------------------------------------------------------------ the thread

    def _supervise(self) -> None:
        try:
            while True:
                outcome = self._run_child()
                if not self.started.done():  # the first start failed: raise it from start()
                    stopped = self._stop_requested and outcome.failure is None
                    self.state = SchedulerState.CLOSED if stopped else SchedulerState.FAILED
                    self.started.set_exception(self._start_error(outcome))
                    return
                if outcome.clean or (self._stop_requested and not outcome.failure):
                    self.state = SchedulerState.CLOSED
                    self._event(
                        "info",
                        "worker_stopped",
                        worker_pid=outcome.pid,
                        exitcode=outcome.exitcode,
                        restarts=self.restarts,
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
                    restarts=self.restarts,
                    exception=failure.traceback,
                )
                delay = self._policy.delay(self.restarts)
                if delay is not None:
                    self._backoff_ns = round(delay * 1e9)
                    if self._stop_event.wait(delay):  # asked to stop meanwhile
                        self.state = SchedulerState.CLOSED
                        return
                    self.restarts += 1
                    continue
                if self._policy.restart == "on-failure":
                    failure = WorkerFailedError(
                        f"{failure} (gave up after {self.restarts} restarts)",
                        traceback=failure.traceback,
                        exitcode=failure.exitcode,
                    )
                self.failed = failure
                self.state = SchedulerState.FAILED
                return
        except BaseException as exc:  # a bug here must not leave callers waiting forever
            self.failed = WorkerFailedError(f"worker {self.name!r} supervisor failed: {exc!r}")
            self.state = SchedulerState.FAILED
            if not self.started.done():
                self.started.set_exception(self.failed)
        finally:
            atexit.unregister(self._at_exit)
            set_result(self.started)
            set_result(self.done)

    def _run_child(self) -> _Outcome:
        """Start one child, serve its pipe until it ends, reap it."""
        ctx = multiprocessing.get_context("spawn")
        config = dataclasses.replace(
            self._config, parent_pid=os.getpid(), death_signal=self.death_signal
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
            self._control = control_w
        try:
            self._serve_pipe(proc, status_r, out)
        finally:
            with self._lock:
                self._control = None
            self.calls.fail_all(out.pid)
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
            self.calls.answer(message[1], message[2], message[3])
        elif kind == "started":
            out.started = True
            self.pid = message[1]
            self._stream.reset(time.monotonic_ns(), decode_stats(message[2]))
            first = not self.started.done()
            with self._lock:
                if self.state is SchedulerState.CREATED:
                    self.state = SchedulerState.RUNNING
                if self._stop_requested:
                    self._send_stop()
            if first:
                self._event(
                    "info",
                    "worker_started",
                    worker_pid=self.pid,
                    target=self._config.target,
                    priority=self._config.priority,
                    cpus=list(self._config.cpus) if self._config.cpus is not None else None,
                    loop=self._config.loop,
                )
                set_result(self.started)
            else:
                self._event(
                    "warning",
                    "worker_restarted",
                    worker_pid=self.pid,
                    restarts=self.restarts,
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
