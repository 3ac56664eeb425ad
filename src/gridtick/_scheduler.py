"""The scheduler: one master timer, wake phases, barriers and telemetry.

One place drives: ``_on_wake`` drains the master timer and starts a phase in
every barrier group whose barrier is closed; ``_start_phase`` asks the group's
grid which tasks are due, snapshots that set and submits each task once;
``_close_barrier`` runs when the last of them has finished, records their
telemetry, and hands anything that came due meanwhile to a fresh phase.

The wake-to-start path is kept short, because code that runs once per
millisecond runs with cold caches (about 50 ns per bytecode on the reference
VM): when the wake falls in the grid's announced phase (``GridTimer.upcoming``,
most wakes), its runs start before the grid is updated, and the tick is
counted after them; an ordinary run goes into a telemetry buffer that is
accounted in batches after the phase.

Barrier semantics. A phase ends when every task submitted in it has finished.
A task already submitted and not yet past its barrier is never submitted
again: grid ticks that arrive while a group's barrier is open are drained and
served when it closes, through the grid's skip-realign (the abandoned slots
are counted, never replayed); an event task whose triggers fire during its run
runs once more after the barrier. Groups (``group=``) share the master timer
but each has its own barrier, so a slow group never stalls another. Exceptions
in a task are never swallowed: the run is recorded as faulted and logged with
its traceback; the other tasks keep their grid.
"""

from __future__ import annotations

import asyncio
import collections
import contextvars
import dataclasses
import enum
import functools
import inspect
import threading
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, TypeVar

from ._clock import as_now_ns
from ._eager import (
    RUN_DONE,
    StandIn,
    continue_in_task,
    enter_task,
    leave_task,
    new_driver,
    one_run,
)
from ._exceptions import (
    ConfigurationError,
    SchedulerStateError,
    SignatureError,
    TaskFailedError,
)
from ._grid import GridTimer, base_period_ns
from ._log import FOREVER, EventLog
from ._realtime import GcIdle, RealtimeSettings
from ._stats import TaskStats
from ._task import (
    Body,
    Task,
    exact_ns,
    inspect_callable,
    resolve_fault_options,
    resolve_period,
    to_ns,
)
from ._telemetry import CycleRecord, TaskTelemetry
from ._timer import MasterTimer, default_master_timer
from ._trigger import Trigger

if TYPE_CHECKING:
    from ._thread import ThreadRun

__all__ = ["DispatchMode", "RelativeTimer", "Scheduler", "SchedulerState"]

F = TypeVar("F", bound=Callable[..., Any])


class DispatchMode(enum.Enum):
    """How cyclic tasks are woken."""

    GRID = "grid"
    """One absolute master timer at the base period; no drift (the default)."""
    LEGACY = "legacy"
    """``loop.call_at(loop.time() + period)`` re-armed after each run: drifts, for comparison."""


class SchedulerState(enum.Enum):
    """Lifecycle: created → running → stopping → closed (or failed). Closed is final."""

    CREATED = "created"
    RUNNING = "running"
    STOPPING = "stopping"
    CLOSED = "closed"
    FAILED = "failed"


class RelativeTimer:
    """LEGACY's wake: ``loop.call_at(loop.time() + delay)``, exactly that naive."""

    __slots__ = ("_loop",)

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def call_later(self, delay_ns: int, callback: Callable[[], None]) -> asyncio.TimerHandle:
        loop = self._loop
        return loop.call_at(loop.time() + delay_ns / 1e9, callback)


class _Group:
    """A barrier group: its tasks, its grid and its open phase."""

    __slots__ = ("cyclic", "grid", "legacy", "name", "open", "pending", "phase")

    def __init__(self, name: str, *, legacy: bool = False) -> None:
        self.name = name
        self.legacy = legacy
        self.cyclic: list[Task] = []
        self.grid: GridTimer | None = None
        self.open = 0  # suspended runs of the current phase still in flight, + the submit guard
        self.phase: list[Task] = []
        self.pending: list[Task] = []  # event tasks fired, waiting for the barrier

    def __repr__(self) -> str:
        return f"<group {self.name!r} tasks={len(self.cyclic)} open={self.open}>"


_Method = TypeVar("_Method", bound=Callable[..., None])


def _loop_callback(method: _Method) -> _Method:
    """Guard a method the event loop calls: a dispatcher error fails the scheduler loudly.

    Task errors never get here (they are recorded as faults); this catches bugs
    and broken injected clocks, which would otherwise be printed once by the
    loop and leave a barrier open forever.
    """

    @functools.wraps(method)
    def guarded(self: Scheduler, *args: Any) -> None:
        try:
            method(self, *args)
        except Exception as exc:
            self._fail(exc)

    return guarded  # type: ignore[return-value]


def _apply_fault_options(task: Task, options: tuple[str, Body | None, int, int, bool]) -> None:
    task.fault_policy, task.fault_handler, task.max_faults, task.budget_ns, cancel = options
    task.cancel_overrun = cancel
    task.telemetry.overrun_ns = task.budget_ns or task.period_ns


def _no_wake() -> int:
    return 0


def _in_loop_thread(loop: asyncio.AbstractEventLoop) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


def _use_body(task: Task, body: Body) -> None:
    task.fn, task.is_coro, task.takes_cycle = body.fn, body.is_coro, body.takes_cycle
    task.drive = None  # the next run drives the new body


class Scheduler:
    """Runs cyclic and event tasks in the running asyncio (or uvloop) event loop.

    Options (all keyword-only):

    * ``mode``: ``DispatchMode.GRID`` (default) or ``DispatchMode.LEGACY``.
    * ``clock``: scheduling clock, ``now_ns()`` of absolute CLOCK_MONOTONIC ns
      (inject another only together with a matching ``timer``, as
      ``gridtick.testing`` does).
    * ``telemetry_clock``: the clock lateness is measured on (default: a
      separate read of CLOCK_MONOTONIC), independent of the scheduling clock.
    * ``logger``: a structlog logger (default ``structlog.get_logger("gridtick")``);
      gridtick never configures structlog.
    * ``name``: the scheduler's name in logs (default ``"scheduler"``).
    * ``align``: round the epoch up to a multiple of the base period on the
      CLOCK_MONOTONIC timeline, so schedulers and processes tick in phase.
    * ``on_cycle``: called with each ``CycleRecord`` after its barrier.
    * ``log_window``: seconds between per-task ``cycle_window`` events (None: off).
    * ``log_cycles``: also log one ``cycle`` event per run (batched off the hot path).
    * ``stop_timeout``: seconds to let runs in flight finish at stop before
      they are cancelled.
    * ``stall_threshold``: seconds; a master-timer wake later than this after its
      expiry logs ``loop_stalled`` (default None: only when ticks were merged, i.e.
      the loop was blocked for more than a whole base period).
    * ``timer_slack_ns``: the dispatch thread's timer slack while running
      (default 1 µs; None leaves it); ``priority``: a SCHED_FIFO priority for it
      (needs privileges: ``RealtimeError`` otherwise); ``cpus``: CPUs to pin it
      to; ``gc="idle"``: no automatic garbage collection inside phases, young
      collections after them instead. All undone at stop.
    * ``timer``: factory of the master timer (default: timerfd, or absolute
      ``call_at`` where timerfd is missing); ``relative_timer``: factory of
      LEGACY's relative timer, given the loop.

    A scheduler runs once: after ``stop()`` it is closed (``run()`` again raises
    ``SchedulerStateError``); create a new one to run again.
    """

    def __init__(
        self,
        *,
        mode: DispatchMode = DispatchMode.GRID,
        clock: object = None,
        telemetry_clock: object = None,
        logger: Any = None,
        name: str = "scheduler",
        align: bool = False,
        on_cycle: Callable[[CycleRecord], object] | None = None,
        log_window: float | None = 10.0,
        log_cycles: bool = False,
        stop_timeout: float = 1.0,
        stall_threshold: object = None,
        timer_slack_ns: int | None = 1000,
        priority: int | None = None,
        cpus: Iterable[int] | None = None,
        gc: str = "auto",
        timer: Callable[[], MasterTimer] | None = None,
        relative_timer: Callable[[asyncio.AbstractEventLoop], Any] | None = None,
    ) -> None:
        if not isinstance(mode, DispatchMode):
            raise ConfigurationError(
                f"`mode` must be a gridtick.DispatchMode (GRID or LEGACY) (got {mode!r})"
            )
        if on_cycle is not None and not callable(on_cycle):
            raise SignatureError(f"`on_cycle` must be callable (got {on_cycle!r})")
        if not isinstance(name, str) or not name:
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        self._mode = mode
        self._now: Callable[[], int] = as_now_ns(clock, "clock")  # type: ignore[assignment]
        self._tnow: Callable[[], int] = as_now_ns(telemetry_clock, "telemetry_clock")  # type: ignore[assignment]
        # One clock for both (the default): a telemetry instant may stand for "now".
        self._one_clock = self._now == self._tnow
        self._window_ns = 0 if log_window is None else to_ns(log_window, "log_window")
        self._stop_timeout = to_ns(stop_timeout, "stop_timeout", allow_zero=True) / 1e9
        self._stall_ns = (
            0 if stall_threshold is None else to_ns(stall_threshold, "stall_threshold")
        )
        self._realtime = RealtimeSettings(timer_slack_ns, priority, cpus)
        if gc not in ("auto", "idle"):
            raise ConfigurationError(f'`gc` must be "auto" or "idle" (got {gc!r})')
        self._gc_idle: GcIdle | None = GcIdle() if gc == "idle" else None
        self.name = name
        self._align = bool(align)
        self._on_cycle = on_cycle
        self._log_cycles = bool(log_cycles)
        self._timer_factory = timer
        self._relative_factory = relative_timer or RelativeTimer
        self._events = EventLog(logger, name, self._window_ns, self._tnow)

        self._state = SchedulerState.CREATED
        self._tasks: list[Task] = []
        self._by_name: dict[str, Task] = {}
        self._kind_of: dict[int, str] = {}  # id(fn) -> "cyclic" | "event"
        self._groups: dict[str, _Group] = {}
        self._grid_groups: list[_Group] = []
        self._loop: Any = None  # the running loop, from run() on
        self._timer: MasterTimer | None = None
        self._drain: Callable[[], int] = _no_wake  # the timer's drain while it runs
        self._relative: Any = None
        self._legacy_handles: dict[str, Any] = {}
        self._stopped: asyncio.Future[None] | None = None
        self._started: asyncio.Future[None] | None = None
        self._run_task: asyncio.Task[None] | None = None
        self._stop_reason = "stopped"
        self._epoch_ns: int | None = None
        self._base_ns = 0
        self._end_ns = FOREVER
        self._event_wake_scheduled = False
        self._queued_threadsafe: set[str] = set()
        self._threadsafe_lock = threading.Lock()
        self._want_records = False
        self._failure: TaskFailedError | None = None  # set by an on_fault="stop" task
        self._ticks = 0  # master timer expirations so far
        self._stalls = 0  # wakes that found merged ticks
        self._to_fold: collections.deque[TaskTelemetry] = collections.deque()
        self._fold_scheduled = False
        self._fold_budget_ns = 250_000
        self._stand_in = StandIn()  # the current task of a dispatch pass (see _eager)

    # ------------------------------------------------------------------ registration

    def add_cyclic(
        self,
        fn: Callable[..., Any],
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        name: str | None = None,
        group: str | None = None,
        on_fault: str | Callable[..., Any] = "continue",
        max_faults: int = 3,
        budget: object = None,
        budget_ns: int | None = None,
        on_overrun: str = "continue",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run every period on the grid; returns ``fn``.

        ``period``/``offset`` are seconds (int, float) or ``timedelta``;
        ``period_ns``/``offset_ns`` exact ints. Exactly one period form, at most
        one offset form (default 0, ``0 <= offset < period``). ``fn`` is an
        ``async def`` or a plain function (run inline in the dispatch pass),
        taking no argument or one ``gridtick.Cycle``.

        Faults (the body raised): ``on_fault="continue"`` records and logs them
        and keeps the task on its grid; ``"disable"`` takes it out of service
        after ``max_faults`` consecutive faults (its slots count as skipped until
        ``clear_fault``); ``"stop"`` stops the scheduler, whose ``run()`` then
        raises ``TaskFailedError``; a function runs as the fault handler in the
        task's place, on its grid, from the first fault until ``clear_fault``.

        Overruns: a run longer than ``budget`` (default: the period) is counted
        and logged as an overrun. ``on_overrun="cancel"`` cancels a suspended
        run once it has outlived its budget (or, without one, its next slot);
        CPU-bound code cannot be preempted: see ``loop_stalled``.
        """
        self._check_can_register()
        p, o = resolve_period(period, period_ns, offset, offset_ns)
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        is_coro, takes_cycle, task_name, group_obj = self._check_task(fn, name, group, "cyclic")
        task = Task(fn, task_name, is_coro, takes_cycle, p, o, group_obj)
        _apply_fault_options(task, faults)
        self._register(task, "cyclic")
        group_obj.cyclic.append(task)
        return fn

    def cyclic(self, **options: Any) -> Callable[[F], F]:
        """Decorator form of ``add_cyclic``; takes the same keyword arguments."""

        def register(fn: F) -> F:
            self.add_cyclic(fn, **options)
            return fn

        return register

    def add_event(
        self,
        fn: Callable[..., Any],
        trigger: object,
        *,
        name: str | None = None,
        group: str | None = None,
        on_fault: str | Callable[..., Any] = "continue",
        max_faults: int = 3,
        budget: object = None,
        budget_ns: int | None = None,
        on_overrun: str = "continue",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run when ``trigger`` fires; returns ``fn``.

        ``trigger`` is a ``gridtick.Trigger``, an int file descriptor or an
        object with ``fileno()`` (readable = fire; the fd is not watched again
        until the task has run, so the task should read it). The fault and
        overrun options are those of ``add_cyclic`` (an event task has no
        period: without a ``budget`` it never overruns).
        """
        self._check_can_register()
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        fd: int | None = None
        if isinstance(trigger, Trigger):
            pass
        elif isinstance(trigger, int) and not isinstance(trigger, bool):
            fd = trigger
        elif callable(getattr(trigger, "fileno", None)):
            try:
                fd = int(trigger.fileno())  # type: ignore[attr-defined]
            except Exception as exc:
                raise SignatureError(
                    f"`trigger` has a fileno() that failed ({exc!r}) (got {trigger!r})"
                ) from exc
        else:
            raise SignatureError(
                "`trigger` must be a gridtick.Trigger, an int file descriptor or an "
                f"object with fileno() (got {trigger!r})"
            )
        if fd is not None and not 0 <= fd < 2**31:
            raise ConfigurationError(f"`trigger` file descriptor must be in [0, 2**31) (got {fd})")
        is_coro, takes_cycle, task_name, group_obj = self._check_task(fn, name, group, "event")
        task = Task(fn, task_name, is_coro, takes_cycle, 0, 0, group_obj)
        _apply_fault_options(task, faults)
        self._register(task, "event")
        if isinstance(trigger, Trigger):
            task.triggers.append(trigger)
            trigger._attach(self, task)
        else:
            task.fd = fd
        return fn

    def event(self, trigger: object, **options: Any) -> Callable[[F], F]:
        """Decorator form of ``add_event``; takes the same keyword arguments."""

        def register(fn: F) -> F:
            self.add_event(fn, trigger, **options)
            return fn

        return register

    def clear_fault(self, name: str) -> None:
        """Return a faulted or disabled task to service (its own body, from its next slot)."""
        task = self._by_name.get(name) if isinstance(name, str) else None
        if task is None:
            raise ConfigurationError(f"`name` must be a registered task (got {name!r})")
        loop = self._loop
        if loop is not None and not _in_loop_thread(loop):
            loop.call_soon_threadsafe(self.clear_fault, name)
            return
        if task.fault_state is None:
            return
        task.fault_state, task.consecutive_faults = None, 0
        task.disabled = task.pending_skips > 0  # the next run still reports them
        _use_body(task, task.body)
        self._events.defer("info", "fault_cleared", {"task": task.name})

    def _check_can_register(self) -> None:
        if self._state is not SchedulerState.CREATED:
            raise SchedulerStateError(
                f"tasks can only be added before the scheduler runs (state is {self._state.value})"
            )

    def _check_task(
        self, fn: object, name: str | None, group: str | None, kind: str
    ) -> tuple[bool, bool, str, _Group]:
        is_coro, takes_cycle, default_name = inspect_callable(fn)
        task_name = default_name if name is None else name
        if not isinstance(task_name, str) or not task_name:
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        if task_name in self._by_name:
            raise ConfigurationError(
                f"`name` must be unique in the scheduler ({task_name!r} is already registered)"
            )
        other = self._kind_of.get(id(fn))
        if other is not None and other != kind:
            raise ConfigurationError(
                f"`fn` {default_name} is already registered as a {other} task; a task is "
                "either cyclic or event-triggered, not both"
            )
        group_name = "default" if group is None else group
        if not isinstance(group_name, str) or not group_name:
            raise ConfigurationError(f"`group` must be a non-empty str or None (got {group!r})")
        group_obj = self._groups.get(group_name) or _Group(group_name)
        return is_coro, takes_cycle, task_name, group_obj

    def _register(self, task: Task, kind: str) -> None:
        # Only reached after every check passed: registration is all or nothing.
        self._groups.setdefault(task.group.name, task.group)
        self._tasks.append(task)
        self._by_name[task.name] = task
        self._kind_of[id(task.fn)] = kind

    # ------------------------------------------------------------------ public state

    @property
    def state(self) -> SchedulerState:
        return self._state

    @property
    def mode(self) -> DispatchMode:
        return self._mode

    @property
    def epoch_ns(self) -> int | None:
        """The scheduling epoch (scheduling clock), once running."""
        return self._epoch_ns

    @property
    def base_period_ns(self) -> int:
        """The master timer's period: gcd of all periods and non-zero offsets."""
        values = [t.period_ns for t in self._tasks if t.period_ns]
        values += [t.offset_ns for t in self._tasks if t.offset_ns]
        return base_period_ns(values)

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self._tasks]

    def stats(self) -> dict[str, TaskStats]:
        """A frozen snapshot of every task's statistics, by task name."""
        return {t.name: self._task_stats(t) for t in self._tasks}

    def run_in_thread(self, **options: Any) -> ThreadRun:
        """Run on a new event loop in a dedicated thread (see ``gridtick.ThreadRun``)."""
        from ._thread import run_in_thread

        return run_in_thread(self, **options)

    def _stats_of(self, names: Iterable[str]) -> dict[str, TaskStats]:
        """``stats()`` of some tasks (unknown names left out), for a Worker's sliced stream."""
        return {n: self._task_stats(self._by_name[n]) for n in names if n in self._by_name}

    @staticmethod
    def _task_stats(task: Task) -> TaskStats:
        stats = task.telemetry.stats(task.fault_state or "ok", task.consecutive_faults)
        if task.pending_skips:  # skipped while disabled, reported with its next run
            stats = dataclasses.replace(
                stats, skipped_slots=stats.skipped_slots + task.pending_skips
            )
        return stats

    def __repr__(self) -> str:
        cycles = sum(t.telemetry.cycles for t in self._tasks)
        return (
            f"<Scheduler {self.name!r} {self._state.value} mode={self._mode.value} "
            f"tasks={len(self._tasks)} base_period_ns={self.base_period_ns} cycles={cycles}>"
        )

    # ------------------------------------------------------------------ lifecycle

    async def run(self, duration: object = None, *, duration_ns: int | None = None) -> None:
        """Dispatch until ``stop()``, cancellation, or ``duration`` has elapsed.

        ``duration`` is seconds (int/float) or a ``timedelta``; ``duration_ns`` an
        exact int. The slot at exactly epoch + duration is still served.
        """
        if self._state is not SchedulerState.CREATED:
            raise SchedulerStateError(
                f"run() needs a scheduler that has not run yet (state is {self._state.value}); "
                "a stopped scheduler is closed for good, create a new one"
            )
        if duration is not None and duration_ns is not None:
            raise ConfigurationError(
                "give at most one of `duration` and `duration_ns` (both were given)"
            )
        if duration_ns is not None:
            duration_value: int | None = exact_ns(duration_ns, "duration_ns", allow_zero=False)
        elif duration is not None:
            duration_value = to_ns(duration, "duration")
        else:
            duration_value = None
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._stopped = loop.create_future()
        self._state = SchedulerState.RUNNING
        cancelled = False
        try:
            self._start(loop, duration_value)
            if self._started is not None and not self._started.done():
                self._started.set_result(None)
            await self._stopped
        except asyncio.CancelledError:
            cancelled = True
            self._stop_reason = "cancelled"
            raise
        except BaseException:
            if self._stop_reason != "failed":
                self._stop_reason = "failed"
                if self._events.log is not None:
                    self._events.log.error("scheduler_failed", exc_info=True)
            self._state = SchedulerState.FAILED
            raise
        finally:
            await self._shutdown(cancelled)
        if self._failure is not None:
            raise self._failure

    def stop(self) -> None:
        """Stop dispatching; idempotent, wakes the loop at once. Safe from any thread."""
        loop = self._loop
        if loop is None or self._state is not SchedulerState.RUNNING:
            return
        if not _in_loop_thread(loop):
            loop.call_soon_threadsafe(self.stop)
            return
        self._state = SchedulerState.STOPPING
        self._close_wakes()
        if self._stopped is not None and not self._stopped.done():
            self._stopped.set_result(None)

    async def __aenter__(self) -> Scheduler:
        loop = asyncio.get_running_loop()
        self._started = loop.create_future()
        self._run_task = loop.create_task(self.run(), name=f"gridtick:{self.name}")
        started = self._started
        await asyncio.wait([started, self._run_task], return_when=asyncio.FIRST_COMPLETED)
        if self._run_task.done():
            self._run_task.result()  # re-raise what prevented the start
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.stop()
        if self._run_task is not None:
            await self._run_task

    def _start(self, loop: asyncio.AbstractEventLoop, duration: int | None) -> None:
        self._events.start(lambda: self._call_soon(self._flush_log))
        timer_factory = self._timer_factory or functools.partial(default_master_timer, self._now)
        self._realtime.apply()
        if self._gc_idle is not None:
            self._gc_idle.start()
        self._base_ns = base = self.base_period_ns
        # a quarter of the base period per fold slice, within [50 µs, 1 ms]
        self._fold_budget_ns = min(max(base // 4, 50_000), 1_000_000)
        epoch = self._now()  # sampled once, before arming, so no tick lands just before a slot
        if self._align and base:
            epoch = -(-epoch // base) * base
        self._epoch_ns = epoch
        self._end_ns = FOREVER if duration is None else epoch + duration

        # One bound method for all: per-task objects made here are what every full
        # garbage collection traverses while the scheduler runs (10 000 tasks: many).
        on_full, on_anomaly = self._fold_soon, self._on_telemetry_anomaly
        for task in self._tasks:
            # Each task runs in its own context, copied from run()'s and kept across runs.
            task.context = contextvars.copy_context()
            task.telemetry.on_full = on_full
            task.telemetry.on_anomaly = on_anomaly
        self._want_records = self._on_cycle is not None or self._log_cycles

        legacy = self._mode is DispatchMode.LEGACY
        for group in self._groups.values():
            if group.cyclic and not legacy:
                for i, task in enumerate(group.cyclic):
                    task.grid_index = i
                group.grid = GridTimer(
                    epoch, [t.period_ns for t in group.cyclic], [t.offset_ns for t in group.cyclic]
                )
                self._grid_groups.append(group)
        self._relative = self._relative_factory(loop)  # LEGACY's wakes, overrun cancels
        if legacy:
            for group in list(self._groups.values()):
                for task in group.cyclic:
                    task.group = _Group(f"legacy:{task.name}", legacy=True)
                    task.group.cyclic.append(task)
                    self._arm_legacy(task)

        timer = timer_factory()
        self._timer = timer
        self._drain = timer.drain
        if self._grid_groups:
            timer.start(loop, self._on_wake, epoch + base, base)
        elif duration is not None:
            timer.start(loop, self._on_wake, self._end_ns, 0)
        for task in self._tasks:
            if task.fd is not None:
                loop.add_reader(task.fd, self._on_fd_ready, task)
            if task.pending:  # fired before the start
                task.pending = False
                self._fire(task)
        self._events.log.info(
            "scheduler_started",
            mode=self._mode.value,
            epoch_ns=epoch,
            base_period_ns=base,
            tasks=len(self._tasks),
            loop=type(loop).__module__.split(".")[0],
        )

    def _close_wakes(self) -> None:
        """Remove every wake source from the loop (idempotent)."""
        timer, self._timer = self._timer, None
        self._drain = _no_wake
        try:
            if timer is not None:
                timer.close()
        finally:
            for handle in self._legacy_handles.values():
                handle.cancel()
            self._legacy_handles.clear()
            loop = self._loop
            if loop is not None and not loop.is_closed():
                for task in self._tasks:
                    if task.fd is not None:
                        loop.remove_reader(task.fd)

    async def _shutdown(self, cancelled: bool) -> None:
        if self._state is SchedulerState.RUNNING:
            self._state = SchedulerState.STOPPING
        self._close_wakes()
        try:
            runs = [t.run_task for t in self._tasks if t.run_task is not None]
            if runs:
                _, late = await asyncio.wait(runs, timeout=self._stop_timeout)
                for run in late:
                    run.cancel()
                if late:
                    await asyncio.wait(late, timeout=max(self._stop_timeout, 0.1))
                await asyncio.sleep(0)  # let their done callbacks close the barriers
        finally:
            for task in self._tasks:  # overrun watches still armed (runs are done now)
                if task.cancel_handle is not None:
                    task.cancel_handle.cancel()
                    task.cancel_handle = None
            for group in {t.group for t in self._tasks}:
                if group.phase:  # left open by a KeyboardInterrupt/SystemExit in a body
                    self._close_barrier(group, self._tnow())
            self._realtime.restore()
            if self._gc_idle is not None:
                self._gc_idle.stop()
            self._account_pending_skips()
            self._flush_windows()
            self._flush_log()
            if self._state is not SchedulerState.FAILED:
                self._state = SchedulerState.CLOSED
            self._events.log.info(  # bound: _start binds it before anything can fail
                "scheduler_stopped",
                reason=self._stop_reason if not cancelled else "cancelled",
                cycles=sum(t.telemetry.cycles for t in self._tasks),
                skipped=sum(t.telemetry.skipped for t in self._tasks),
                faults=sum(t.telemetry.faults for t in self._tasks),
                overruns=sum(t.telemetry.overruns for t in self._tasks),
                loop_stalls=self._stalls,
            )

    def _account_pending_skips(self) -> None:
        # Slots abandoned just before the last run are normally reported on the next
        # dispatch; at stop there is none, so they go into the final account here.
        for group in self._grid_groups:
            if group.grid is not None:
                for i, skipped in group.grid.take_pending_skips():
                    group.cyclic[i].telemetry.add_skipped(skipped)
        for task in self._tasks:  # slots skipped while disabled, not yet reported
            if task.pending_skips:
                task.telemetry.add_skipped(task.pending_skips)
                task.pending_skips = 0

    # ------------------------------------------------------------------ the dispatch pass

    def _on_wake(self) -> None:
        # The guard of _loop_callback, inlined: this runs once per tick.
        try:
            expirations = self._drain()
            if not expirations:
                return  # spurious, or already drained
            now = self._now()
            if now < self._end_ns:  # _serve, inlined for the common tick
                for group in self._grid_groups:
                    if not group.open:
                        self._start_phase(group, now)
            else:
                self._serve(self._grid_groups, now)
            # The wake is accounted after its runs started, off the wake-to-start path.
            self._ticks += expirations
            if expirations > 1 or (
                self._stall_ns and now - self._last_tick_ns() > self._stall_ns
            ):  # ticks merged (blocked past a whole tick), or a wake later than the threshold
                self._loop_stalled(expirations, now)
        except Exception as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        """An error in the dispatcher itself (not in a task): stop and raise it from run()."""
        if self._state in (SchedulerState.CLOSED, SchedulerState.FAILED):
            return
        self._stop_reason = "failed"
        if self._events.log is not None:
            self._events.log.error("scheduler_failed", error=repr(exc), exc_info=exc)
        self._state = SchedulerState.FAILED
        try:
            self._close_wakes()
        finally:
            if self._stopped is not None and not self._stopped.done():
                self._stopped.set_exception(exc)

    def _start_phase(self, group: _Group, now: int) -> None:
        grid = group.grid
        upcoming = grid.upcoming if grid is not None else None
        planned = None  # the grid, if this is the phase it announced
        if upcoming is not None and upcoming[0] <= now < upcoming[1]:
            # Most wakes: the runs start first and the grid is updated after them,
            # off the wake-to-start path (see _grid).
            planned = grid
            start, _, members, skipped = upcoming
            late_by, nominal = now - start, start
            due = None
        else:
            due = grid.take_due_lattices(now) if grid is not None else []
            if not due and not group.pending:
                return
            if len(due) == 1:
                members, skipped, late_by, nominal = due[0]
                due = None
        group.open = 1  # held until every submit is done, so no run closes the phase early
        cyclic = group.cyclic
        loop, tnow, submit = self._loop, self._tnow, self._submit
        stand_in = self._stand_in
        enter_task(loop, stand_in)  # the current task of the pass (see _eager)
        try:
            t = tnow()  # each run's end is the next one's start: one clock read per run
            if due is not None:  # no lattice, or several: submit in registration order
                for i, (_, skipped, late_by, nominal) in sorted(
                    (i, lattice) for lattice in due for i in lattice[0]
                ):
                    t = submit(cyclic[i], skipped, late_by, nominal, t)
            elif skipped or self._want_records:
                for i in members:
                    t = submit(cyclic[i], skipped, late_by, nominal, t)
            else:
                # The common tick: one lattice, no skip to report, no record wanted.
                # _submit inlined for a coroutine task in steady state (driven before,
                # anchored, in service, no fault streak); any other task goes through
                # _submit, and a run that raises, suspends or overruns leaves through
                # the same steps as there.
                for i in members:
                    task = cyclic[i]
                    drive = task.drive
                    telemetry = task.telemetry
                    if (
                        drive is None
                        or task.disabled
                        or task.consecutive_faults
                        or not telemetry.anchored
                    ):
                        t = submit(task, 0, late_by, nominal, t)
                        stand_in = self._stand_in  # a new one if that run suspended
                        continue
                    arg = telemetry.peek(t, 0, late_by, nominal) if task.takes_cycle else None
                    stand_in.name, stand_in.cancel_requested = task.name, False
                    try:
                        yielded = task.context.run(drive, arg)
                    except BaseException as exc:
                        t = self._raised(task, exc, 0, late_by, nominal, t)
                        continue
                    if yielded is not RUN_DONE:
                        t = self._suspended(task, drive, yielded, 0, late_by, nominal, t)
                        stand_in = self._stand_in
                        continue
                    end = tnow()
                    if end - t <= telemetry.overrun_ns:
                        telemetry.push(t, end)
                    else:
                        self._to_barrier(task, 0, late_by, nominal, t, end)
                    t = end
            pending = group.pending
            if pending:
                group.pending = []
                for task in pending:
                    task.pending = False
                    t = submit(task, 0, None, task.fire_ns, t)
        finally:
            if planned is not None:
                planned.take_upcoming(now)
            leave_task(loop, self._stand_in)
        group.open -= 1
        if not group.open:
            self._close_barrier(group, t)

    def _submit(
        self, task: Task, skipped: int, late_by: int | None, nominal: int, start: int
    ) -> int:
        """The one place a run starts; returns the telemetry time it finished (or left).

        The task is not in flight (the barrier's rule). The caller holds the
        phase open; a run that suspends holds it too (``group.open``) until its
        Task is done. An ordinary run that finishes here (no skip, fault or
        overrun, nothing to report) goes straight into its telemetry buffer;
        every other run waits in ``group.phase`` to be accounted at the barrier.
        """
        if task.disabled:
            if task.fault_state == "disabled":
                # Out of service: this slot (and any abandoned before it) is skipped,
                # reported with the task's next run like a skip-realign's.
                if task.period_ns:
                    task.pending_skips += 1 + skipped
                return start
            skipped += task.pending_skips  # back in service: hand the skips over
            task.pending_skips, task.disabled = 0, False
        if late_by is not None and not task.telemetry.anchored:
            # The anchor run: take late_by at the body's start, not at the wake, so the
            # wake-to-start delay of this first run is not hidden from every later one.
            late_by = self._now() - nominal
            start = self._tnow()
        context = task.context
        yielded: object = RUN_DONE
        stand_in = self._stand_in  # the pass's current task, named after this run's
        stand_in.name, stand_in.cancel_requested = task.name, False
        try:
            if task.is_coro:  # its driver calls the function (see _eager)
                drive = task.drive
                if drive is None:
                    drive = task.drive = new_driver(task.fn, task.takes_cycle).send
                arg = (
                    task.telemetry.peek(start, skipped, late_by, nominal)
                    if task.takes_cycle
                    else None
                )
            else:  # a plain body runs here, in its task's context
                if task.takes_cycle:
                    coro = context.run(
                        task.fn, task.telemetry.peek(start, skipped, late_by, nominal)
                    )
                else:
                    coro = context.run(task.fn)
                # a coroutine it returned runs on; any other result is ignored
                drive = one_run(coro).send if inspect.iscoroutine(coro) else None
                arg = None
            if drive is not None:  # eager start (see _eager): the first step here
                yielded = context.run(drive, arg)
        except BaseException as exc:
            return self._raised(task, exc, skipped, late_by, nominal, start)
        if yielded is not RUN_DONE:
            return self._suspended(task, drive, yielded, skipped, late_by, nominal, start)
        end = self._tnow()
        telemetry = task.telemetry
        if (
            not skipped
            and end - start <= telemetry.overrun_ns  # no overrun (never for events)
            and telemetry.anchored
            and not task.consecutive_faults
            and not self._want_records
        ):
            telemetry.push(start, end)  # the ordinary run: accounted later, in a batch
        else:
            self._to_barrier(task, skipped, late_by, nominal, start, end)
        return end

    def _to_barrier(
        self, task: Task, skipped: int, late_by: int | None, nominal: int, start: int, end: int
    ) -> None:
        """A run to account at the barrier (not an ordinary one): it keeps what it needs."""
        task.skipped, task.late_by, task.nominal = skipped, late_by, nominal
        task.run_start, task.run_end = start, end
        task.group.phase.append(task)

    def _raised(
        self,
        task: Task,
        exc: BaseException,
        skipped: int,
        late_by: int | None,
        nominal: int,
        start: int,
    ) -> int:
        """A run that raised: a fault, accounted and logged at the barrier.

        A ``BaseException`` that is not an ``Exception`` (KeyboardInterrupt,
        SystemExit) is accounted the same way, then propagates.
        """
        task.drive = None  # a run that raised ended its driver
        task.run_exc = exc
        end = self._tnow()
        self._to_barrier(task, skipped, late_by, nominal, start, end)
        if not isinstance(exc, Exception):
            raise exc
        return end

    def _suspended(
        self,
        task: Task,
        drive: Any,
        yielded: object,
        skipped: int,
        late_by: int | None,
        nominal: int,
        start: int,
    ) -> int:
        """A run that suspended in its eager step: it finishes in its own Task."""
        task.drive = None  # the Task owns its driver now
        self._to_barrier(task, skipped, late_by, nominal, start, start)  # end: when done
        task.group.open += 1  # and holds the barrier until it is done
        self._continue_in_task(task, drive.__self__, yielded)
        return self._tnow()

    def _continue_in_task(self, task: Task, driver: Any, yielded: object) -> None:
        loop, stand_in = self._loop, self._stand_in
        # The stand-in now forwards to the run's Task; the pass goes on under a new one.
        leave_task(loop, stand_in)
        run = continue_in_task(loop, driver, yielded, task.context, stand_in)
        self._stand_in = StandIn()
        enter_task(loop, self._stand_in)
        task.run_task = run
        run.add_done_callback(functools.partial(self._on_run_done, task))
        if task.cancel_overrun:
            self._watch_overrun(task)

    @_loop_callback
    def _on_run_done(self, task: Task, run: asyncio.Future[Any]) -> None:
        task.run_end = self._tnow()
        task.run_task = None
        if task.cancel_handle is not None:
            task.cancel_handle.cancel()
            task.cancel_handle = None
        if not run.cancelled():
            task.run_exc = run.exception()
        elif task.cancelling:  # cancelled for its overrun: counted as one, not a fault
            task.overran = True
        elif self._state is SchedulerState.RUNNING:  # cancelled by someone else: a fault
            task.run_exc = asyncio.CancelledError()
        # else cancelled by our own shutdown: recorded, not a fault
        task.cancelling = False
        self._finish(task)

    def _finish(self, task: Task) -> None:
        group = task.group
        group.open -= 1
        if not group.open:
            self._close_barrier(group, task.run_end)

    def _close_barrier(self, group: _Group, now_tns: int) -> None:
        """The phase is over: account the runs that waited for it, then what comes next.

        ``now_tns`` is the telemetry time the last run ended.
        """
        phase = group.phase
        if phase:  # the runs that waited for the barrier (usually none)
            group.phase = []
            self._account(phase)
        gc_idle = self._gc_idle
        if (self._to_fold or (gc_idle is not None and gc_idle.due())) and not self._fold_scheduled:
            self._fold_scheduled = True
            self._call_soon(self._fold)
        if now_tns >= self._events.next_window_ns and self._events.window_due(now_tns):
            self._call_soon(self._flush_windows_soon)
        if self._state is not SchedulerState.RUNNING:
            return
        grid = group.grid
        if group.legacy:
            self._arm_legacy(group.cyclic[0])
        elif group.pending or (
            grid is not None
            and grid.upcoming is not None
            and grid.upcoming[0] <= (now_tns if self._one_clock else self._now())
        ):
            self._call_soon(self._resume_group, group)  # ticks that came while it was open

    def _account(self, phase: list[Task]) -> None:
        """Account the runs that waited for the barrier: records, faults, fd triggers."""
        want = self._want_records
        for task in phase:
            exc = task.run_exc
            telemetry = task.telemetry
            if (
                exc is None
                and not task.skipped
                and not want
                and telemetry.anchored
                and not task.overran
                and task.run_end - task.run_start <= telemetry.overrun_ns
            ):  # an ordinary run that suspended: buffered like the others
                telemetry.push(task.run_start, task.run_end)
                if task.consecutive_faults and task.fault_state is None:
                    task.consecutive_faults = 0
                continue
            record = telemetry.record(
                task.run_start,
                task.run_end,
                task.skipped,
                task.late_by,
                task.nominal,
                exc is not None,
                want,
                overran=task.overran,
            )
            task.overran = False
            if exc is not None:
                task.run_exc = None
                self._events.task_failed(task.name, telemetry.cycles - 1, exc)
                self._apply_fault_policy(task, exc)
            elif task.consecutive_faults and task.fault_state is None:
                task.consecutive_faults = 0
            if record is not None:
                self._emit(record)
            if task.fd is not None and self._state is SchedulerState.RUNNING:
                self._loop.add_reader(task.fd, self._on_fd_ready, task)

    def _apply_fault_policy(self, task: Task, exc: BaseException) -> None:
        if task.fault_state == "faulted":
            return  # the fault handler itself failed: logged, the task stays faulted
        task.consecutive_faults += 1
        policy = task.fault_policy
        if policy == "continue":
            return
        if policy == "stop":
            if self._failure is None:
                self._failure = TaskFailedError(
                    f"task {task.name!r} failed and its on_fault policy is 'stop': {exc!r}"
                )
                self._failure.__cause__ = exc
                self._stop_reason = "task_failed"
                self.stop()
        elif policy == "disable":
            if task.consecutive_faults >= task.max_faults:
                task.fault_state, task.disabled = "disabled", True
                self._events.defer(
                    "error",
                    "task_disabled",
                    {"task": task.name, "consecutive_faults": task.consecutive_faults},
                )
        elif task.fault_handler is not None:  # a handler stands in until clear_fault()
            task.fault_state = "faulted"
            _use_body(task, task.fault_handler)
            self._events.defer("error", "task_faulted", {"task": task.name, "handler": True})

    def _watch_overrun(self, task: Task) -> None:
        # A run that suspended, of a task with on_overrun="cancel": cancel it once it has
        # outlived its budget (or, without one, its period), on the relative timer so it
        # works alike for cyclic and event tasks, GRID and LEGACY, real and virtual time.
        limit = task.budget_ns or task.period_ns
        if limit:
            left = task.run_start + limit - self._tnow()
            task.cancel_handle = self._relative.call_later(
                max(left, 0), functools.partial(self._cancel_overrun, task, task.run_task)
            )

    @_loop_callback
    def _cancel_overrun(self, task: Task, run: asyncio.Task[Any] | None) -> None:
        task.cancel_handle = None
        if run is not None and task.run_task is run and not run.done():
            task.cancelling = True
            run.cancel()

    def _last_tick_ns(self) -> int:
        """When the latest master-timer expiry was due."""
        return (self._epoch_ns or 0) + self._ticks * self._base_ns

    def _loop_stalled(self, expirations: int, now: int) -> None:
        # The first tick of this wake was due at `first`; the loop was blocked since.
        first = (self._epoch_ns or 0) + (self._ticks - expirations + 1) * self._base_ns
        self._stalls += 1
        self._events.loop_stalled(now - first, expirations - 1, self._stalls)

    def _emit(self, record: CycleRecord) -> None:
        if self._log_cycles:
            self._events.defer("debug", "cycle", record._asdict())
        on_cycle = self._on_cycle
        if on_cycle is not None:
            try:
                on_cycle(record)
            except Exception as exc:
                task = self._by_name[record.task]
                self._events.anomaly(task.name, "on_cycle_failed", error=repr(exc), exc_info=exc)

    def _call_soon(self, callback: Callable[..., object], *args: Any) -> None:
        assert self._loop is not None
        self._loop.call_soon(callback, *args)

    def _fold_soon(self, telemetry: TaskTelemetry) -> None:
        # Full buffers are folded after a phase, a bounded slice at a time, so folding
        # never sits inside a phase and never piles up into one long stall.
        self._to_fold.append(telemetry)
        if not self._fold_scheduled:
            self._fold_scheduled = True
            self._call_soon(self._fold)

    @_loop_callback
    def _fold(self) -> None:
        self._fold_scheduled = False
        to_fold = self._to_fold
        deadline = self._tnow() + self._fold_budget_ns
        while to_fold:
            telemetry = to_fold.popleft()
            if telemetry.fold_some():  # another series to fill: in turn, after the others
                to_fold.append(telemetry)
            if self._tnow() >= deadline:
                break
        # what is left waits for the next phase to close (see _close_barrier)
        gc_idle = self._gc_idle
        if gc_idle is not None and gc_idle.due() and self._idle_ns() >= self._fold_budget_ns:
            gc_idle.collect()

    def _idle_ns(self) -> int:
        """Time until the next grid slot of any group (scheduling clock)."""
        deadlines = [g.grid.next_deadline_ns() for g in self._grid_groups if g.grid is not None]
        nearest = min((d for d in deadlines if d is not None), default=None)
        return FOREVER if nearest is None else nearest - self._now()

    def _on_telemetry_anomaly(
        self, telemetry: TaskTelemetry, index: int, slot: int, skipped: int, overrun_ns: int
    ) -> None:
        name = telemetry.name
        if skipped:
            self._events.anomaly(name, "slot_skipped", index=index, skipped=skipped, slot=slot)
        if overrun_ns:
            self._events.anomaly(
                name,
                "task_overrun",
                index=index,
                exec_ns=overrun_ns,
                period_ns=telemetry.period_ns,
                limit_ns=telemetry.overrun_ns,  # the budget, or the period
            )

    @_loop_callback
    def _resume_group(self, group: _Group) -> None:
        if self._state is SchedulerState.RUNNING and not group.open:
            now = self._now()
            # At or past the end, every group gets its last slots before the stop, as at
            # a tick (so back-to-back overrunning phases also end on time).
            self._serve(self._grid_groups if now >= self._end_ns else (group,), now)

    def _serve(self, groups: Iterable[_Group], now: int) -> None:
        """Start a phase in each of ``groups`` whose barrier is closed; stop at the end.

        No slot after the end is served: past it, the grid is asked at the end instant
        (a late last wake serves the last slot of the run, late, not a later one).
        """
        end = self._end_ns
        at = now if now < end else end
        for group in groups:
            if not group.open:
                self._start_phase(group, at)
        if now >= end:
            self._stop_reason = "duration"
            self.stop()

    # ------------------------------------------------------------------ LEGACY

    def _arm_legacy(self, task: Task) -> None:
        self._legacy_handles[task.name] = self._relative.call_later(
            task.period_ns, functools.partial(self._on_legacy_wake, task)
        )

    @_loop_callback
    def _on_legacy_wake(self, task: Task) -> None:
        if self._state is not SchedulerState.RUNNING:
            return
        group = task.group
        group.open = 1
        loop = self._loop
        enter_task(loop, self._stand_in)  # a pass of one run (see _start_phase)
        try:
            end = self._submit(task, 0, None, 0, self._tnow())
        finally:
            leave_task(loop, self._stand_in)
        group.open -= 1
        if not group.open:
            self._close_barrier(group, end)

    # ------------------------------------------------------------------ events

    def _fire(self, task: Task) -> None:
        if task.pending:
            return  # merged with a fire not yet served
        task.pending = True
        task.fire_ns = self._tnow()
        if self._state is not SchedulerState.RUNNING:
            return  # kept; served at start
        task.group.pending.append(task)
        if not self._event_wake_scheduled:
            self._event_wake_scheduled = True
            assert self._loop is not None
            self._loop.call_soon(self._on_event_wake)

    def _fire_threadsafe(self, task: Task) -> None:
        loop = self._loop
        if loop is None:
            task.pending = True  # not started yet: served at start
            return
        with self._threadsafe_lock:
            if task.name in self._queued_threadsafe:
                return  # a wake for this task is already on its way
            self._queued_threadsafe.add(task.name)
        try:
            loop.call_soon_threadsafe(self._fire_from_thread, task)
        except RuntimeError:  # loop closed: the scheduler is gone
            with self._threadsafe_lock:
                self._queued_threadsafe.discard(task.name)

    @_loop_callback
    def _fire_from_thread(self, task: Task) -> None:
        with self._threadsafe_lock:
            self._queued_threadsafe.discard(task.name)
        self._fire(task)

    @_loop_callback
    def _on_fd_ready(self, task: Task) -> None:
        assert self._loop is not None and task.fd is not None
        self._loop.remove_reader(task.fd)  # level-triggered: watch again after the run
        self._fire(task)

    @_loop_callback
    def _on_event_wake(self) -> None:
        self._event_wake_scheduled = False
        if self._state is not SchedulerState.RUNNING:
            return
        now = self._now()
        for group in self._groups.values():  # event tasks stay in their groups in LEGACY too
            if group.pending and not group.open:
                self._start_phase(group, now)

    # ------------------------------------------------------------------ logging, off the hot path

    @_loop_callback
    def _flush_log(self) -> None:
        self._events.flush()

    @_loop_callback
    def _flush_windows(self) -> None:
        # At stop: every window summary that is left, at once.
        if self._epoch_ns is not None:
            self._events.flush_windows(t.telemetry for t in self._tasks)

    @_loop_callback
    def _flush_windows_soon(self) -> None:
        # While running: a fold budget's worth of tasks per loop pass, so summarizing
        # many tasks never blocks a tick for long (ticks are served between passes).
        if self._state is not SchedulerState.RUNNING:
            return  # the final account at stop does what is left
        deadline = self._tnow() + self._fold_budget_ns
        if self._events.flush_windows_until((t.telemetry for t in self._tasks), deadline):
            self._call_soon(self._flush_windows_soon)
