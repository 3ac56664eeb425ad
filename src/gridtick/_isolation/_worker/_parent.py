"""``gridtick.Worker``: a scheduler in a child process of its own.

A cooperative loop cannot preempt, and threads share one interpreter lock: a
busy service delays a tick in its own loop and, less, in a thread beside it. A
child process has its own interpreter: only the kernel's scheduler stands
between its timer and its tasks, and ``priority=`` (SCHED_FIFO) puts it first.

The parent side is one *supervisor* thread per worker
(``_worker._supervisor.Supervisor``, which ``Worker`` holds: the façade
validates the arguments and delegates; the live calls are
``_worker._calls.LiveCalls``, the statistics ``_worker._stream.StreamMirror``). It starts the child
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
import concurrent.futures
import contextlib
import os
import pickle
from collections.abc import Iterable, Mapping
from types import TracebackType
from typing import Any, Literal

from ..._exceptions import ConfigurationError, GridtickError, WorkerFailedError
from ..._record._stats import TaskStats
from ..._runner import loop_factory
from ..._scheduler import SchedulerState
from ..._units import to_ns
from ..._wake._realtime import RealtimeSettings
from .._thread import set_done
from ._calls import TARGET, add_args, check_name, lattice_args
from ._child import ChildConfig
from ._stream import StreamMirror
from ._supervisor import RestartPolicy, Supervisor

__all__ = ["Worker"]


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


def _kill_after(timeout: object) -> float | None:
    return None if timeout is None else _seconds(timeout, "timeout")


class Worker:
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
    exception, with nothing changed (see ``gridtick._isolation._worker._calls``).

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
        if not isinstance(target, str) or not TARGET.match(target):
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
        RealtimeSettings(None, priority, cpus)  # validated here, applied there
        loop_factory(loop)  # an unknown loop, or uvloop missing, is refused here
        self.target = target
        self.name = name or target
        self.image = image
        policy = RestartPolicy(
            restart,
            max_restarts,
            _seconds(backoff, "backoff"),
            _seconds(max_backoff, "max_backoff"),
        )
        duration_ns = None if duration is None else to_ns(duration, "duration")
        stats_ns = None if stats_interval is None else to_ns(stats_interval, "stats_interval")
        timeouts = {
            "start_timeout": _seconds(start_timeout, "start_timeout"),
            "stop_timeout": _seconds(stop_timeout, "stop_timeout"),
            "control_timeout": _seconds(control_timeout, "control_timeout"),
        }
        config = ChildConfig(
            name=self.name,
            target=target,
            image=_pickled(image, "image"),
            kwargs=_pickled(dict(kwargs or {}), "kwargs"),
            priority=priority,
            cpus=None if cpus is None else tuple(sorted({int(c) for c in cpus})),
            loop=loop,
            duration_ns=duration_ns,
            stats_interval_ns=stats_ns,
            parent_pid=os.getpid(),
        )
        self._stream = StreamMirror()
        self._supervisor = Supervisor(
            config,
            policy,
            logger=logger,
            stream=self._stream,
            **timeouts,
        )
        self._calls = self._supervisor.calls

    # ------------------------------------------------------------------ state

    @property
    def state(self) -> SchedulerState:
        """created -> running -> stopping -> closed (or failed)."""
        return self._supervisor.state

    @property
    def pid(self) -> int | None:
        """The current (or last) child's process id."""
        return self._supervisor.pid

    @property
    def restarts(self) -> int:
        """How many times the child was started again after a failure."""
        return self._supervisor.restarts

    @property
    def failed(self) -> WorkerFailedError | None:
        """The failure that ended the worker, once it has (``None`` otherwise)."""
        return self._supervisor.failed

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
        return f"<Worker {self.name!r} {self.state.value} pid={self.pid} restarts={self.restarts}>"

    # ------------------------------------------------------------------ start, stop, wait

    async def start(self) -> None:
        """Start the child; return once its scheduler dispatches.

        A failed start raises what prevented it, with the child gone:
        ``ConfigurationError`` (target not importable, bad option in the child),
        ``SignatureError`` (target did not return a ``Scheduler``),
        ``RealtimeError`` (priority or CPUs refused), ``WorkerFailedError``
        (the build raised, or the child died), with the child's traceback.
        """
        started = self._supervisor.begin()
        try:
            await _wait(started)
        except asyncio.CancelledError:
            self._supervisor.request_stop(None)
            raise
        except BaseException:
            self._supervisor.join()
            raise

    def start_sync(self) -> None:
        """``start()`` for a plain thread (blocks until the child dispatches)."""
        started = self._supervisor.begin()
        try:
            started.result()
        except BaseException:
            self._supervisor.request_stop(None)
            self._supervisor.join()
            raise

    async def stop(self, timeout: object = None) -> None:
        """Stop the child and wait for it to end; raise ``WorkerFailedError`` if it failed.

        ``timeout`` (default ``stop_timeout``): seconds before a child that does
        not stop is killed. Idempotent; a worker never started is just closed.
        """
        supervisor = self._supervisor
        if not supervisor.close_unstarted():
            supervisor.request_stop(_kill_after(timeout))
            await _wait(supervisor.done)
            supervisor.join()
        supervisor.raise_failure()

    def stop_sync(self, timeout: object = None) -> None:
        """``stop()`` for a plain thread."""
        supervisor = self._supervisor
        if not supervisor.close_unstarted():
            supervisor.request_stop(_kill_after(timeout))
            supervisor.done.result()
            supervisor.join()
        supervisor.raise_failure()

    async def wait(self) -> None:
        """Wait for the worker to end by itself (its ``duration``, or a failure)."""
        supervisor = self._supervisor
        supervisor.check_begun("wait")
        await _wait(supervisor.done)
        supervisor.join()
        supervisor.raise_failure()

    def wait_sync(self, timeout: float | None = None) -> None:
        """``wait()`` for a plain thread; ``TimeoutError`` if still running after ``timeout``."""
        supervisor = self._supervisor
        supervisor.check_begun("wait_sync")
        try:
            supervisor.done.result(timeout)
        except concurrent.futures.TimeoutError:
            raise TimeoutError(
                f"worker {self.name!r} still running after wait_sync(timeout={timeout})"
            ) from None
        supervisor.join()
        supervisor.raise_failure()

    # ------------------------------------------------------------------ live changes

    async def pause(self, name: str, *, timeout: object = None) -> None:
        """Pause the child's task ``name`` (a no-op if paused); see ``Scheduler.pause``."""
        await self._calls.ask("pause", (check_name(name),), timeout)

    def pause_sync(self, name: str, *, timeout: object = None) -> None:
        """``pause()`` for a plain thread."""
        self._calls.ask_sync("pause", (check_name(name),), timeout)

    async def resume(self, name: str, *, timeout: object = None) -> None:
        """Resume the child's task ``name`` at its next slot; see ``Scheduler.resume``."""
        await self._calls.ask("resume", (check_name(name),), timeout)

    def resume_sync(self, name: str, *, timeout: object = None) -> None:
        """``resume()`` for a plain thread."""
        self._calls.ask_sync("resume", (check_name(name),), timeout)

    async def reschedule(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        timeout: object = None,
    ) -> None:
        """Move the child's task to a new lattice; see ``Scheduler.reschedule``."""
        args = (check_name(name), lattice_args(period, period_ns, offset, offset_ns))
        await self._calls.ask("reschedule", args, timeout)

    def reschedule_sync(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        timeout: object = None,
    ) -> None:
        """``reschedule()`` for a plain thread."""
        args = (check_name(name), lattice_args(period, period_ns, offset, offset_ns))
        self._calls.ask_sync("reschedule", args, timeout)

    async def remove(
        self, name: str, *, cancel: bool = False, timeout: object = None
    ) -> TaskStats:
        """Remove the child's task; return its final ``TaskStats`` (see ``Scheduler.remove``).

        Returns once its run in flight (if any) is done, or cancelled with ``cancel=True``.
        """
        args = (check_name(name), bool(cancel))
        stats: TaskStats = await self._calls.ask("remove", args, timeout)
        return stats

    def remove_sync(self, name: str, *, cancel: bool = False, timeout: object = None) -> TaskStats:
        """``remove()`` for a plain thread."""
        stats: TaskStats = self._calls.ask_sync(
            "remove", (check_name(name), bool(cancel)), timeout
        )
        return stats

    async def add_cyclic(
        self,
        target: str,
        *,
        factory: bool = False,
        kwargs: Mapping[str, Any] | None = None,
        timeout: object = None,
        **options: Any,
    ) -> str:
        """Add a cyclic task to the child's running scheduler; return its name.

        ``target`` is an import path ``"package.module:body"`` resolved in the
        child: the task's body itself, or with ``factory=True`` a callable
        ``make(image, **kwargs)`` that returns the body (so it can hold the
        image and its parameters). ``options`` are ``Scheduler.add_cyclic``'s
        (``period``, ``offset``, ``name``, ``group``, ``budget``, ...; an
        ``on_fault`` policy by name). The child validates them as its scheduler
        does; a refusal is raised here, and nothing was added. A module not yet
        imported in the child is imported in its loop (import it in the build
        to keep that off the grid).
        """
        args = add_args(target, factory, kwargs, options)
        name: str = await self._calls.ask("add_cyclic", args, timeout)
        return name

    def add_cyclic_sync(
        self,
        target: str,
        *,
        factory: bool = False,
        kwargs: Mapping[str, Any] | None = None,
        timeout: object = None,
        **options: Any,
    ) -> str:
        """``add_cyclic()`` for a plain thread."""
        name: str = self._calls.ask_sync(
            "add_cyclic", add_args(target, factory, kwargs, options), timeout
        )
        return name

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
