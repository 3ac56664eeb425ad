"""``sched.run_in_thread()``: a scheduler on its own event loop in a dedicated thread.

A cooperative loop cannot preempt: in a loop shared with a busy service a tick
waits behind every callback queued ahead of it. In a thread of its own the
scheduler has a loop of its own, and what remains shared is the interpreter
lock. A thread that wants the lock gets it when the holder releases it (any
blocking call) or, from a CPU-bound holder, only after the interpreter's
*switch interval* (``sys.setswitchinterval``, 5 ms by default): a 1 kHz task
would wait up to five periods behind a busy request handler. While a run is
active the switch interval is shortened (default 200 µs), and restored when the
last active run stops. The switch interval is **process-wide**: every thread
of the process switches more often (a small throughput cost for CPU-bound
threads, measured in the how-to).

Thread safety. The scheduler's state belongs to its loop thread: ``stats()``
folds telemetry buffers the dispatcher fills, so a read from another thread
would race with it. ``ThreadRun.stats()`` therefore asks the loop thread for a
snapshot (``call_soon_threadsafe``) and waits for it on a concurrent future;
``stop()`` is handed over the same way. After the run ended, the final
statistics (taken in the loop thread as it finished) are returned.

Signals are delivered to the main thread, never to the run's thread: a
``KeyboardInterrupt`` that leaves a ``with``/``async with`` block stops the run
there; a run still active when the interpreter exits is stopped and joined
cleanly by an ``atexit`` hook (its thread is a daemon, so a forgotten run
cannot hang the exit).
"""

from __future__ import annotations

import asyncio
import atexit
import concurrent.futures
import contextlib
import sys
import threading
import time
import weakref
from collections.abc import Callable
from types import TracebackType
from typing import Literal

from .._exceptions import ConfigurationError, SchedulerStateError
from .._record._stats import TaskStats
from .._runner import loop_factory
from .._scheduler import Scheduler, SchedulerState
from .._units import to_ns

__all__ = ["SWITCH_INTERVAL", "ThreadRun", "run_in_thread", "set_done", "start_dispatch"]

DEFAULT_SWITCH_INTERVAL = 200e-6
"""Seconds: the interpreter switch interval while a run is active."""

_START_TIMEOUT = 30.0  # seconds for the thread to start dispatching (a new loop: ~1 ms)


class _SwitchInterval:
    """The process-wide switch interval: the smallest one any active run asked for.

    The value found before the first run is restored when the last one stops.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: dict[int, float] = {}
        self._saved: float | None = None

    def hold(self, key: int, seconds: float) -> None:
        with self._lock:
            if not self._active:
                self._saved = sys.getswitchinterval()
            self._active[key] = seconds
            sys.setswitchinterval(min(self._active.values()))

    def release(self, key: int) -> None:
        with self._lock:
            if self._active.pop(key, None) is None:
                return
            if self._active:
                sys.setswitchinterval(min(self._active.values()))
            elif self._saved is not None:
                sys.setswitchinterval(self._saved)
                self._saved = None


SWITCH_INTERVAL = _SwitchInterval()
_CLAIMED: weakref.WeakSet[Scheduler] = weakref.WeakSet()  # schedulers given to a thread
_CLAIM_LOCK = threading.Lock()


class ThreadRun:
    """A scheduler running on its own event loop in a dedicated thread.

    Made by ``sched.run_in_thread()``, which returns once dispatch has started.
    A sync and async context manager: leaving the block stops the run and waits
    for it (re-raising the scheduler's error, if it failed). Every method is
    safe from any thread.
    """

    def __init__(self, scheduler: Scheduler) -> None:
        self.scheduler = scheduler
        """The scheduler this run drives."""
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None  # while it dispatches
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._done = threading.Event()
        self._error: BaseException | None = None
        self._final: dict[str, TaskStats] | None = None
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._entered = False
        self._stop_requested = False
        self._dispatched = False  # the start succeeded (a later failure is join()'s)

    # ------------------------------------------------------------------ start

    def _start(
        self,
        factory: Callable[[], asyncio.AbstractEventLoop],
        switch_interval: float | None,
        duration: object,
    ) -> None:
        name = f"gridtick:{self.scheduler.name}"
        thread = threading.Thread(
            target=self._main, args=(factory, duration), name=name, daemon=True
        )
        self._thread = thread
        if switch_interval is not None:
            SWITCH_INTERVAL.hold(id(self), switch_interval)
        try:
            thread.start()
            deadline = time.monotonic() + _START_TIMEOUT
            while not self._started.wait(0.05):
                if time.monotonic() > deadline:
                    raise SchedulerStateError(
                        f"scheduler {self.scheduler.name!r} did not start dispatching within "
                        f"{_START_TIMEOUT:g} s in its thread"
                    )
        except BaseException:  # KeyboardInterrupt while starting, too: leave nothing running
            self.stop()
            if thread.ident is not None:
                thread.join()
            SWITCH_INTERVAL.release(id(self))
            raise
        if self._error is not None and not self._dispatched:  # the start failed
            thread.join()
            raise self._error
        atexit.register(self._at_exit)

    def _main(self, factory: Callable[[], asyncio.AbstractEventLoop], duration: object) -> None:
        try:
            with asyncio.Runner(loop_factory=factory) as runner:
                runner.run(self._dispatch(duration))
        except BaseException as exc:
            if self._error is None:
                self._error = exc
        finally:
            SWITCH_INTERVAL.release(id(self))
            with self._lock:  # with the lock: a wait() either sees it done or is woken
                self._loop = None
                self._done.set()
                waiters, self._waiters = self._waiters, []
            self._started.set()  # a start that failed wakes the caller too
            for loop, future in waiters:
                with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits
                    loop.call_soon_threadsafe(set_done, future)

    async def _dispatch(self, duration: object) -> None:
        sched = self.scheduler
        try:
            run = await start_dispatch(sched, duration)
            if not run.done():
                with self._lock:
                    self._loop = asyncio.get_running_loop()
                    if self._stop_requested:  # asked before the loop was known
                        sched.stop()
                self._dispatched = True
                self._started.set()
            await run
        finally:
            with self._lock:
                self._loop = None
            self._final = sched.stats()  # in the loop thread: nothing else mutates it now

    # ------------------------------------------------------------------ control

    @property
    def running(self) -> bool:
        """Whether the run's thread is still alive (dispatching or stopping)."""
        return self._thread is not None and not self._done.is_set()

    def stop(self) -> None:
        """Ask the scheduler to stop (idempotent, returns at once); ``join()`` waits."""
        with self._lock:
            self._stop_requested = True
            loop = self._loop
            if loop is None:
                return  # not dispatching yet (told when it starts), or over
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: it is over
                loop.call_soon_threadsafe(self.scheduler.stop)

    def join(self, timeout: float | None = None) -> dict[str, TaskStats]:
        """Wait for the run to end; its final statistics. Does not stop it (see ``stop``).

        Re-raises the scheduler's error if it failed. ``TimeoutError`` if it is
        still running after ``timeout`` seconds.
        """
        thread = self._thread
        assert thread is not None
        if thread is threading.current_thread():
            raise SchedulerStateError("join() was called from the run's own thread")
        if not self._done.wait(timeout):
            raise TimeoutError(
                f"scheduler {self.scheduler.name!r} still running after join(timeout={timeout})"
            )
        thread.join()
        return self._result()

    async def wait(self) -> dict[str, TaskStats]:
        """``join()`` for a coroutine: waits without blocking the calling loop."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        with self._lock:
            if not self._done.is_set():
                self._waiters.append((loop, future))
            else:
                future.set_result(None)
        try:
            await future
        finally:
            with self._lock:
                if (loop, future) in self._waiters:
                    self._waiters.remove((loop, future))
        assert self._thread is not None
        self._thread.join()  # it has set _done: only its last steps are left
        return self._result()

    def _result(self) -> dict[str, TaskStats]:
        atexit.unregister(self._at_exit)  # over: nothing to stop at exit
        if self._error is not None:
            raise self._error
        assert self._final is not None
        return self._final

    def stats(self, *, timeout: float = 1.0) -> dict[str, TaskStats]:
        """A snapshot of the scheduler's statistics, taken in its loop thread.

        Costs the loop one callback (the same work as ``sched.stats()``).
        ``TimeoutError`` if the loop thread does not answer within ``timeout``
        seconds (it is blocked); after the run ended, its final statistics.
        """
        if threading.current_thread() is self._thread:
            return self.scheduler.stats()
        answer: concurrent.futures.Future[dict[str, TaskStats]] = concurrent.futures.Future()

        def snapshot() -> None:
            if answer.set_running_or_notify_cancel():
                try:
                    answer.set_result(self.scheduler.stats())
                except BaseException as exc:
                    answer.set_exception(exc)

        with self._lock:
            loop = self._loop
            if loop is not None:
                try:
                    loop.call_soon_threadsafe(snapshot)
                except RuntimeError:
                    loop = None
        if loop is not None:
            deadline = time.monotonic() + timeout
            while True:
                try:
                    return answer.result(min(0.05, max(deadline - time.monotonic(), 0)))
                except concurrent.futures.TimeoutError:
                    if self._done.is_set() and answer.cancel():
                        break  # the loop ended before it got to the snapshot
                    if time.monotonic() >= deadline:
                        answer.cancel()
                        raise TimeoutError(
                            f"scheduler {self.scheduler.name!r}'s loop thread did not answer "
                            f"stats() within {timeout:g} s"
                        ) from None
        if self._done.is_set():
            self._done.wait()
            if self._final is not None:
                return self._final
        raise SchedulerStateError(
            f"scheduler {self.scheduler.name!r} has no statistics: its run failed to start"
        )

    def _at_exit(self) -> None:
        self.stop()
        if self._thread is not None:
            self._thread.join()

    # ------------------------------------------------------------------ context managers

    def _enter(self) -> None:
        if self._entered:
            raise SchedulerStateError(
                "a ThreadRun is a single-use context manager (it was already entered)"
            )
        self._entered = True

    def __enter__(self) -> ThreadRun:
        self._enter()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        try:
            self.join()
        except BaseException:
            if exc is None:
                raise
            # the block's own exception goes on; the scheduler's error was logged

    async def __aenter__(self) -> ThreadRun:
        self._enter()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        try:
            await self.wait()
        except asyncio.CancelledError:
            # cancelled while waiting: the run was asked to stop, it ends within its
            # stop_timeout; wait for it here rather than leave it behind
            with contextlib.suppress(BaseException):
                self.join()
            raise
        except BaseException:
            if exc is None:
                raise

    def __repr__(self) -> str:
        state = "running" if self.running else ("failed" if self._error else "stopped")
        if self._thread is None:
            state = "new"
        return f"<ThreadRun {self.scheduler.name!r} {state}>"


async def start_dispatch(
    sched: Scheduler, duration: object = None, *, duration_ns: int | None = None
) -> asyncio.Task[None]:
    """Start ``sched.run()`` in a task of the running loop; return it once dispatching.

    What prevented the start (``RealtimeError``, ``TimerError``, ...) is raised here.
    """
    run = asyncio.get_running_loop().create_task(
        sched.run(duration, duration_ns=duration_ns), name=f"gridtick:{sched.name}"
    )
    # run() starts dispatching in its first step (state RUNNING, timer armed) or fails
    # there: a loop pass or two.
    try:
        while not run.done() and sched.state is SchedulerState.CREATED:
            await asyncio.sleep(0)
    except asyncio.CancelledError:
        run.cancel()
        raise
    if run.done() or sched.state is not SchedulerState.RUNNING:
        await run  # its error; or it ended at once (a run that finished is returned)
    return run


def set_done(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


def run_in_thread(
    sched: Scheduler,
    *,
    loop: Literal["auto", "asyncio", "uvloop"] = "auto",
    switch_interval: object = DEFAULT_SWITCH_INTERVAL,
    duration: object = None,
) -> ThreadRun:
    """Start ``sched`` on a new event loop in a dedicated thread; return once it dispatches.

    * ``loop``: ``"auto"`` (uvloop when installed), ``"asyncio"`` or ``"uvloop"``.
    * ``switch_interval``: seconds (or ``timedelta``) to set the interpreter's switch
      interval to while the run is active (process-wide; restored when the last
      active run stops); ``None`` leaves it alone.
    * ``duration``: as for ``sched.run()``.

    The scheduler's ``priority=``, ``cpus=`` and timer slack apply to the new thread.
    A start that fails (``RealtimeError``, ``TimerError``, ...) raises here, with the
    thread gone; a scheduler that has run (or runs) already raises ``SchedulerStateError``.
    """
    factory = loop_factory(loop)
    interval: float | None = None
    if switch_interval is not None:
        ns = to_ns(switch_interval, "switch_interval")
        if ns < 1000:
            raise ConfigurationError(
                f"`switch_interval` must be at least 1 µs (got {switch_interval!r})"
            )
        interval = ns / 1e9
    if duration is not None:
        to_ns(duration, "duration")  # refused here, before a thread starts
    with _CLAIM_LOCK:
        state = sched.state.value
        if state == "created" and sched in _CLAIMED:
            state = "starting in another thread"
        if state != "created":
            raise SchedulerStateError(
                f"run_in_thread() needs a scheduler that has not run yet (state is {state}); "
                "a scheduler runs once, create a new one"
            )
        _CLAIMED.add(sched)
    run = ThreadRun(sched)
    run._start(factory, interval, duration)
    return run
