"""The scheduler: the public façade, its options, its task-set calls and its lifecycle.

``Scheduler`` parses the options, owns the public state and the lifecycle (run, stop,
``async with``), checks each task-set call against the registry and hands the rest to
what it holds (``docs/architecture.md`` has the picture):

* ``_core._registration.Registry``: the tasks by name, their kinds and groups, the
  base period of the set, every check of a registration or a change;
* ``_core._wakes.WakeAccount``: the master timer's wakes, accounted;
* ``_core._upkeep.Background``: the work that never sits inside a phase;
* ``_core._clock_steps.ClockSteps``: the realtime timebase's clock steps (or None);
* ``_wake._lead.LeadState``: the precision wake's lead (or None).

Three layers of the class itself remain, one file each: ``_core._lifecycle.Lifecycle``
(what ``run`` arms before the first tick and undoes after it), ``_core._live.LiveSet``
(changes applied on the loop between passes) and ``_core._dispatch.Dispatcher`` (the
dispatch pass, with the state it owns).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import threading
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, TypeVar

from ._core._clock_steps import ClockSteps
from ._core._dispatch import Group, in_loop_thread, no_wake, use_body
from ._core._eager import CurrentTaskStandIn
from ._core._lifecycle import Lifecycle
from ._core._live import Future
from ._core._registration import Registry, resolve_trigger
from ._core._task import Task, resolve_fault_options, resolve_period
from ._core._upkeep import Background
from ._core._wakes import WakeAccount
from ._due._gcdset import GcdSet
from ._exceptions import ConfigurationError, SchedulerStateError, SignatureError, TaskFailedError
from ._modes import DispatchMode, SchedulerState
from ._record._log import FOREVER, EventLog
from ._record._stats import TaskStats, WakeStats
from ._records import CycleRecord
from ._replica.placement import Placement, check_one_task, new_placement
from ._units import exact_ns, to_ns
from ._wake._clock import as_now_ns
from ._wake._lead import LeadState, parse_lead, spin_until
from ._wake._realtime import GcIdle, RealtimeSettings
from ._wake._timebase import resolve_timebase
from ._wake._timer import MasterTimer, RealtimeTimerFdMaster, RelativeTimer
from ._wake._trigger import Trigger

if TYPE_CHECKING:
    from ._isolation._thread import ThreadRun
    from ._replica.coordinator import ReplicaStats

__all__ = ["DispatchMode", "RelativeTimer", "Scheduler", "SchedulerState"]

F = TypeVar("F", bound=Callable[..., Any])


class Scheduler(Lifecycle):
    """Runs cyclic and event tasks in the running asyncio (or uvloop) event loop.

    Options (all keyword-only):

    * ``mode``: ``DispatchMode.GRID`` (default) or ``DispatchMode.LEGACY``.
    * ``timebase``: ``"monotonic"`` (default) or ``"realtime"``: the grid on
      CLOCK_REALTIME, anchored on its origin (slot ``k`` at ``offset + k*period``
      realtime ns, so hosts with synchronised clocks tick in phase), a
      CLOCK_REALTIME timerfd with cancel-on-set as the master timer, and clock
      steps handled by slot index (``clock_stepped``). Every ``*_ns`` instant
      (epoch, records, ``Cycle``, logs) is then realtime. GRID only.
    * ``clock``: scheduling clock, ``now_ns()`` of absolute CLOCK_MONOTONIC ns
      (inject another only together with a matching ``timer``, as
      ``gridtick.testing`` does); on the realtime timebase an object with
      ``now_ns()`` (realtime) and ``monotonic_ns()`` (its reference).
    * ``telemetry_clock``: the clock lateness is measured on (default: a
      separate read of CLOCK_MONOTONIC, or of the realtime view on the realtime
      timebase), independent of the scheduling clock.
    * ``logger``: a structlog logger (default ``structlog.get_logger("gridtick")``);
      gridtick never configures structlog.
    * ``name``: the scheduler's name in logs (default ``"scheduler"``).
    * ``align``: round the epoch up to a multiple of the base period on the
      CLOCK_MONOTONIC timeline, so schedulers and processes tick in phase
      (implied, and stronger, on the realtime timebase: every lattice is anchored).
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
    * ``min_base_period`` (seconds or ``timedelta``) / ``min_base_period_ns``: the
      finest base period the set may reach (default 100 µs); a task or re-timing
      that would make the gcd of all periods and offsets finer is refused.
    * ``congestion_threshold``: seconds; a wake later than this mostly because the
      loop was busy with other callbacks logs ``loop_congested`` (default: a
      quarter of the base period, at least 50 µs). See ``wake_stats()``.
    * ``lead`` (``None``, ``"auto"``, or a duration: seconds, a ``timedelta`` or text
      such as ``"150us"``) / ``lead_ns``: precision wake (see ``_wake._lead``): arm the
      master timer this much before each grid point and spin on the clock to the
      point itself; ``"auto"`` learns it from the timer's own wake lateness. GRID
      only, and below the base period. Its cost is in ``wake_stats()``.
    * ``cpu_latency_us``: hold a PM QoS CPU latency request (µs, 0 = no idle
      state with an exit latency) while running: per CPU for ``cpus=``, else
      ``/dev/cpu_dma_latency``; undone at stop (``RealtimeError`` where refused).
    * ``timer``: factory of the master timer (default: timerfd, or absolute
      ``call_at`` where timerfd is missing); ``relative_timer``: factory of
      LEGACY's relative timer, given the loop.
    * ``replicas``: a coordinator (``gridtick.replicas.Local()``, ``Etcd``, ``Redis``,
      or any ``gridtick.replicas.Coordinator``): the scheduler is a member of the
      replica set named ``name``, and each slot of a ``placement="one"`` task starts
      on one member only (see ``gridtick.replicas``). Needs a shared grid
      (``align=True`` or ``timebase="realtime"``; the realtime timebase for a
      coordinator across hosts). ``replica_timeout``: seconds for each call to the
      coordinator: while joining the set at start (a ``ReplicaError`` naming the
      coordinator's endpoint after it; the first round takes one call per "one" task,
      renewing the lease when due between them), in the background, and for each
      release and leave at stop (default 5). ``replica_id``: this member's name in
      the set (unique among its members; default ``host:pid:random``); the member id
      in logs is it plus ``#`` and a digest of the "one" task names.

    A scheduler runs once: after ``stop()`` it is closed (``run()`` again raises
    ``SchedulerStateError``); create a new one to run again.
    """

    def __init__(
        self,
        *,
        mode: DispatchMode = DispatchMode.GRID,
        timebase: str = "monotonic",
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
        min_base_period: object = None,
        min_base_period_ns: int | None = None,
        congestion_threshold: object = None,
        lead: object = None,
        lead_ns: int | None = None,
        cpu_latency_us: int | None = None,
        replicas: object = None,
        replica_timeout: float = 5.0,
        replica_id: str | None = None,
    ) -> None:
        if not isinstance(mode, DispatchMode):
            raise ConfigurationError(
                f"`mode` must be a gridtick.DispatchMode (GRID or LEGACY) (got {mode!r})"
            )
        wall, clock_arg, telemetry_clock = resolve_timebase(
            timebase, mode, clock, telemetry_clock, timer
        )
        if on_cycle is not None and not callable(on_cycle):
            raise SignatureError(f"`on_cycle` must be callable (got {on_cycle!r})")
        if not isinstance(name, str) or not name:
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        if min_base_period is not None and min_base_period_ns is not None:
            raise ConfigurationError(
                "give at most one of `min_base_period` and `min_base_period_ns` (both were given)"
            )
        if min_base_period_ns is not None:
            min_base_ns = exact_ns(min_base_period_ns, "min_base_period_ns", allow_zero=False)
        elif min_base_period is not None:
            min_base_ns = to_ns(min_base_period, "min_base_period")
        else:
            min_base_ns = 100_000
        self._mode = mode
        self._now: Callable[[], int] = as_now_ns(clock_arg, "clock")  # type: ignore[assignment]
        self._telemetry_now: Callable[[], int] = as_now_ns(telemetry_clock, "telemetry_clock")  # type: ignore[assignment]
        # One clock for both (the default): a telemetry instant may stand for "now".
        self._one_clock = self._now == self._telemetry_now
        self._window_ns = 0 if log_window is None else to_ns(log_window, "log_window")
        self._stop_timeout = to_ns(stop_timeout, "stop_timeout", allow_zero=True) / 1e9
        stall_ns = 0 if stall_threshold is None else to_ns(stall_threshold, "stall_threshold")
        lead_setting = parse_lead(lead, lead_ns)
        if lead_setting is not None and mode is DispatchMode.LEGACY:
            argument = "lead" if lead is not None else "lead_ns"
            value = lead if lead is not None else lead_ns
            raise ConfigurationError(
                f"`{argument}` needs mode=DispatchMode.GRID: LEGACY has no grid to wake "
                f"ahead of (got {argument}={value!r} with LEGACY)"
            )
        self._lead = None if lead_setting is None else LeadState(lead_setting)
        # the spin of a precision wake: on the scheduling clock, or the clock's own
        # (a virtual clock moves to the target instead of being read in a loop)
        spin = getattr(clock, "spin_until", None)  # the given clock (virtual time: its own)
        self._spin = spin if callable(spin) else functools.partial(spin_until, self._now)
        self._spin_to = 0  # set by a precision wake for its first phase (see _wake._lead)
        self._spin_result = (0, 0)
        self._realtime = RealtimeSettings(timer_slack_ns, priority, cpus, cpu_latency_us)
        if gc not in ("auto", "idle"):
            raise ConfigurationError(f'`gc` must be "auto" or "idle" (got {gc!r})')
        gc_idle = GcIdle() if gc == "idle" else None
        self.name = name
        self._align = bool(align)
        self._on_cycle = on_cycle
        self._log_cycles = bool(log_cycles)
        self._timer_factory = timer
        if wall is not None and timer is None:
            self._timer_factory = RealtimeTimerFdMaster
        self._timebase = timebase
        self._relative_factory = relative_timer or RelativeTimer
        self._events = EventLog(logger, name, self._window_ns, self._telemetry_now)
        if self._lead is not None:
            self._events.wake_fields = self._lead.fields

        self._state = SchedulerState.CREATED
        self._tasks = Registry(min_base_ns, self._lead)
        self._live_gcd = GcdSet()
        self._removing: set[Task] = set()
        self._removals = 0
        self._changes = []
        self._changes_lock = threading.Lock()
        self._changes_scheduled = False
        self._grid_groups: list[Group] = []
        self._loop: Any = None  # the running loop, from run() on
        self._timer: MasterTimer | None = None
        self._drain: Callable[[], int] = no_wake  # the timer's drain while it runs
        self._relative: Any = None
        self._legacy_handles: dict[Task, Any] = {}
        self._stopped: asyncio.Future[None] | None = None
        self._started: asyncio.Future[None] | None = None
        self._run_task: asyncio.Task[None] | None = None
        self._stop_reason = "stopped"
        self._epoch_ns: int | None = None
        self._start_ns: int | None = None
        self._base_ns = 0
        self._end_ns = FOREVER
        self._event_wake_scheduled = False
        self._queued_threadsafe: set[str] = set()
        self._threadsafe_lock = threading.Lock()
        self._want_records = False
        self._failure: TaskFailedError | None = None  # set by an on_fault="stop" task
        self._ticks = 0  # master timer expirations since it was armed
        self._tick_origin_ns = 0
        self._background = Background(self, gc_idle)
        self._stand_in = CurrentTaskStandIn()  # the current task of a dispatch pass (see _eager)
        self._wakes = WakeAccount(
            self._events,
            stall_ns,
            0
            if congestion_threshold is None
            else to_ns(congestion_threshold, "congestion_threshold"),
        )
        self._default_clock = clock is None
        # the realtime timebase's clock steps (none on the monotonic one)
        self._steps = None if wall is None else ClockSteps(wall, self)
        self._lease_until = FOREVER  # the replica lease's end while "one" tasks run
        self._replica: Placement | None = None
        if replicas is not None:
            self._replica = new_placement(
                self, replicas, replica_timeout, replica_id, timebase=timebase, align=self._align
            )

    # ------------------------------------------------------------------ public state

    @property
    def state(self) -> SchedulerState:
        return self._state

    @property
    def mode(self) -> DispatchMode:
        return self._mode

    @property
    def epoch_ns(self) -> int | None:
        """The scheduling epoch (scheduling clock), once running; 0 on the realtime timebase
        (the grid is anchored on the CLOCK_REALTIME origin)."""
        return self._epoch_ns

    @property
    def timebase(self) -> str:
        """``"monotonic"`` or ``"realtime"``: the clock the grid and every ``*_ns`` instant
        are on."""
        return self._timebase

    @property
    def start_ns(self) -> int | None:
        """When dispatch started (scheduling clock), once running."""
        return self._start_ns

    @property
    def clock_steps(self) -> int:
        """Steps of the realtime clock handled so far (always 0 on the monotonic timebase)."""
        return 0 if self._steps is None else self._steps.count

    @property
    def base_period_ns(self) -> int:
        """The master timer's period: gcd of all periods and non-zero offsets of the set."""
        return self._tasks.gcd.gcd

    @property
    def min_base_period_ns(self) -> int:
        """The finest base period the task set may reach."""
        return self._tasks.min_base_ns

    @property
    def task_names(self) -> list[str]:
        return list(self._tasks.by_name)

    def stats(self) -> dict[str, TaskStats]:
        """A frozen snapshot of every task's statistics, by task name.

        Removed tasks are not in it (their final statistics are in the future
        ``remove`` returned); a re-added name shows its new task.
        """
        return {t.name: self._task_stats(t) for t in self._task_list()}

    def wake_stats(self) -> WakeStats:
        """The master timer's wakes: lateness and, on asyncio, its host and loop parts."""
        wakes = self._wakes
        wakes.fold()
        lateness, host, loop = (h.summary() for h in wakes.hists)
        split = wakes.measured()
        lead = self._lead
        if lead is not None:
            lead.fold()
        return WakeStats(
            wakes=lateness.count,
            lateness=lateness,
            host=host if split else None,
            loop=loop if split else None,
            congested_wakes=wakes.congested,
            split=split,
            lead_ns=None if lead is None else lead.lead_ns,
            spin=None if lead is None else lead.spin.summary(),
            preempted_spins=0 if lead is None else lead.preempted,
            late_wakes=0 if lead is None else lead.late_wakes,
            early_starts=sum(t.telemetry.early_starts() for t in self._task_list()),
            stalls=wakes.stalls,
            host_stalls=wakes.measured_host_stalls(),
        )

    def replica_stats(self) -> ReplicaStats | None:
        """This replica's view of its replica set (``None`` without ``replicas=``): its
        member id, the live members, the "one" tasks it owns and its lease."""
        return None if self._replica is None else self._replica.stats()

    def run_in_thread(self, **options: Any) -> ThreadRun:
        """Run on a new event loop in a dedicated thread (see ``gridtick.ThreadRun``)."""
        from ._isolation._thread import run_in_thread

        return run_in_thread(self, **options)

    # ------------------------------------------------------------------ the task set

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
        placement: str = "each",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run every period on the grid; returns ``fn``.

        ``period``/``offset`` are seconds (int, float), ``timedelta`` or text
        with a unit (``"20ms"``, ``"250us"``, exact);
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

        Replicas (``Scheduler(replicas=...)``): ``placement="each"`` (default) runs
        the task on every replica; ``placement="one"`` runs each of its slots on one
        replica of the set only (see ``gridtick.replicas``); its runs carry
        ``Cycle.fence``.

        On a running scheduler the task starts at the first slot of its lattice
        strictly after now (the scheduler's epoch is kept), and runs in a copy of
        the caller's context. From another thread it joins at the loop's next
        iteration.
        """
        lattice = resolve_period(period, period_ns, offset, offset_ns)
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        one = check_one_task(placement, self._replica, lattice[0])
        tasks = self._tasks
        with tasks.lock:
            running = self._check_open()
            argument = "period_ns" if period is None else "period"
            task = tasks.new_task(fn, name, group, "cyclic", lattice, faults, argument)
            tasks.register(task, "cyclic", running)
            if one:
                assert self._replica is not None
                self._replica.add(task)
        if running:
            self._on_loop(self._join_live, task)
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
        period: without a ``budget`` it never overruns). On a running
        scheduler it is watched from the loop's next iteration on.
        """
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        fd = resolve_trigger(trigger)
        tasks = self._tasks
        with tasks.lock:
            running = self._check_open()
            task = tasks.new_task(fn, name, group, "event", (0, 0), faults, "period")
            if isinstance(trigger, Trigger):
                task.triggers.append(trigger)
                trigger._attach(self, task)
            else:
                task.fd = fd
            tasks.register(task, "event", running)
        if running:
            self._on_loop(self._join_live, task)
        return fn

    def event(self, trigger: object, **options: Any) -> Callable[[F], F]:
        """Decorator form of ``add_event``; takes the same keyword arguments."""

        def register(fn: F) -> F:
            self.add_event(fn, trigger, **options)
            return fn

        return register

    def clear_fault(self, name: str) -> None:
        """Return a faulted or disabled task to service (its own body, from its next slot)."""
        task = self._tasks.lookup(name)
        loop = self._loop
        if loop is not None and not in_loop_thread(loop):
            loop.call_soon_threadsafe(self.clear_fault, name)
            return
        if task.fault_state is None:
            return
        task.fault_state, task.consecutive_faults = None, 0
        task.disabled = task.pending_skips > 0 or task.parked  # the next run reports them
        use_body(task, task.body)
        self._events.defer("info", "fault_cleared", {"task": task.name})

    # -- changes

    def remove(self, name: str, *, cancel: bool = False) -> Future:
        """Take the task out; returns a future of its final ``TaskStats``.

        From the moment this returns the task is never submitted again. A run
        in flight finishes (with ``cancel=True`` it is cancelled, which is not
        counted as a fault); the future resolves once it is accounted. The name
        is free at once: a task added under it is a new task, with fresh
        statistics. In the loop's thread (or in any running loop before the
        scheduler runs) the future is an ``asyncio.Future``; from any other
        thread a ``concurrent.futures.Future``.
        """
        tasks = self._tasks
        with tasks.lock:
            running = self._check_open()
            task = tasks.lookup(name)
            tasks.unregister(task)
            task.removed = task.held = task.disabled = True
        future = self._new_future()
        if not running:
            self._drop_unstarted(task)
            future.set_result(self._task_stats(task))
        elif not self._on_loop(self._leave_live, task, bool(cancel), [future]):
            future.set_result(self._task_stats(task))  # the loop is gone: the account is final
        return future

    def pause(self, name: str) -> None:
        """Stop submitting the task; its missed slots count as ``paused_slots``.

        A no-op for a paused task. Applied at the loop's next iteration when
        called from another thread.
        """
        with self._tasks.lock:
            running = self._check_open()
            task = self._tasks.lookup(name)
            if not running:
                task.paused = task.held = task.disabled = True  # paused from the start
                return
        self._on_loop(self._pause_live, task)

    def resume(self, name: str) -> None:
        """Submit the task again from its next slot after now (phase kept, never a burst).

        A no-op for a task that is not paused.
        """
        with self._tasks.lock:
            running = self._check_open()
            task = self._tasks.lookup(name)
            if not running:
                if task.paused:
                    task.paused = task.held = False
                    task.disabled = task.fault_state == "disabled" or task.parked
                return
        self._on_loop(self._resume_live, task)

    def reschedule(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
    ) -> None:
        """Move a cyclic task to a new lattice on the same epoch, after its current slot.

        The task runs from the first slot of its new lattice strictly after now
        (after its run in flight, if one is). An omitted period keeps the
        current one; an omitted offset keeps the current one if it fits the
        new period. A paused task stays paused. Telemetry starts a new segment:
        lateness, jitter and drift of the old lattice are not mixed into the
        new one; the counts go on. The lattice the task already has (the same
        period and offset, or those of a change still on its way to the loop)
        is no change: no new segment, no ``task_rescheduled`` event.
        """
        with self._tasks.lock:
            running = self._check_open()
            task = self._tasks.lookup(name)
            if task.replica is not None and (period is not None or period_ns is not None):
                # a "one" task's lease must outlive its new slot (checked before any change)
                check_one_task("one", self._replica, resolve_period(period, period_ns, None, 0)[0])
            lattice = self._tasks.retime(task, period, period_ns, offset, offset_ns)
            if lattice is None:
                return  # the lattice it has (or is about to get): nothing to re-time
            p, o = lattice
            if not running:
                task.period_ns, task.offset_ns = p, o
                task.telemetry.period_ns = p
                task.telemetry.overrun_ns = task.budget_ns or p
                return
        self._on_loop(self._retime_live, task, p, o)

    def _check_open(self) -> bool:
        """Whether the scheduler runs (changes go to the loop); raises if it is over."""
        state = self._state
        if state is SchedulerState.RUNNING:
            return True
        if state is SchedulerState.CREATED:
            return False
        raise SchedulerStateError(
            "tasks can only be changed while the scheduler is created or running "
            f"(state is {state.value})"
        )

    def _new_future(self) -> Future:
        """An asyncio future on the loop we are in; a concurrent one in any other thread."""
        loop = self._loop
        if loop is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                return concurrent.futures.Future()
        elif not in_loop_thread(loop):
            return concurrent.futures.Future()
        future: asyncio.Future[Any] = loop.create_future()
        return future

    def _drop_unstarted(self, task: Task) -> None:
        """A task removed before the scheduler ran: out of its group and its triggers."""
        task.group.cyclic.pop(task.grid_index, None)
        for trigger in task.triggers:
            trigger._detach(self, task)

    def _task_list(self) -> list[Task]:
        return self._tasks.tasks()

    def __repr__(self) -> str:
        tasks = self._task_list()
        cycles = sum(t.telemetry.runs for t in tasks)
        return (
            f"<Scheduler {self.name!r} {self._state.value} mode={self._mode.value} "
            f"tasks={len(tasks)} base_period_ns={self.base_period_ns} cycles={cycles}>"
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
        if self._replica is not None:  # bounded; on failure nothing is held or running
            await self._replica.join()
        self._loop = loop
        self._stopped = loop.create_future()
        cancelled = False
        try:
            with self._tasks.lock:  # a task added from another thread now joins at start or live
                self._state = SchedulerState.RUNNING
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
        self._halt()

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
