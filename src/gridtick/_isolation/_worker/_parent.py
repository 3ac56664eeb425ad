"""``gridtick.Worker``: a scheduler in a child process of its own.

A cooperative loop cannot preempt, and threads share one interpreter lock: a
busy service delays a tick in its own loop and, less, in a thread beside it. A
child process has its own interpreter: only the kernel's scheduler stands
between its timer and its tasks, and ``priority=`` (SCHED_FIFO) puts it first.

The parent side is one *supervisor* thread per worker
(``gridtick._isolation._worker._supervisor``). It starts the child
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
import pickle
import re
import threading
from collections.abc import Iterable, Mapping
from types import TracebackType
from typing import Any, Literal

import structlog

from ..._exceptions import (
    ConfigurationError,
    GridtickError,
    SchedulerStateError,
    WorkerFailedError,
)
from ..._record._stats import TaskStats
from ..._runner import loop_factory
from ..._scheduler import SchedulerState
from ..._units import to_ns
from ..._wake._realtime import RealtimeSettings
from .._thread import set_done
from ._stream import StreamMirror
from ._supervisor import Supervisor, set_result

__all__ = ["Worker"]

_TARGET = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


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


class Worker(Supervisor):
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
    exception, with nothing changed (see ``gridtick._isolation._worker._live``).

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
        self._stream = StreamMirror()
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
        return self._stream.stats()

    @property
    def stats_ns(self) -> int:
        """When the latest snapshot was taken (CLOCK_MONOTONIC ns; 0 before the first)."""
        return self._stream.ns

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
            set_result(self._started)
            set_result(self._done)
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


async def _wait(future: concurrent.futures.Future[None]) -> None:
    """Await a concurrent future without cancelling it if the awaiting task is cancelled."""
    loop = asyncio.get_running_loop()
    relay: asyncio.Future[None] = loop.create_future()

    def done(_: object) -> None:
        with contextlib.suppress(RuntimeError):  # that loop is closed: nobody waits
            loop.call_soon_threadsafe(set_done, relay)

    future.add_done_callback(done)
    await relay
    future.result()
