"""The replica set as one scheduler sees it: membership, placement, grants, leases.

``Placement`` owns everything a ``Scheduler(replicas=...)`` knows about its
replica set: its member id, the live members as last seen, which "one" task
each member should own (rendezvous hashing with bounded loads), the grants it
holds, its lease's validity, and each "one" task's counters (``ReplicaTask``).
A background asyncio task does all the talking to the coordinator: renewals,
membership, acquiring and releasing. Nothing of it runs inside a dispatch pass.

The dispatch pass sees two things, both integers:

* ``Scheduler._lease_until``: the lease's end while this member runs any "one"
  task, else ``FOREVER``. A phase whose nominal time has reached it calls
  ``lapse`` first (all "one" tasks stop before anything starts:
  ``replica_lease_lost``), one comparison per phase.
* ``Task.parked``: a "one" task this member may not start now (another member
  owns it, or its grant's first slot has not come) is parked: out of service
  (``Task.disabled``), so the pass hands it to ``Dispatcher._submit``, which asks
  ``admit``. A task it runs is not parked and costs the pass nothing more than
  an "each" task.

A task's states: ``STANDBY`` (another member should own it, or nobody yet),
``WANTED`` (this member should, and has no grant yet), ``GRANTED`` (it holds
the grant, before its first slot), ``RUNNING`` (admitted: not parked),
``RELEASING`` (parked, its grant given back once its run in flight is done).

Slots here are absolute: ``(nominal_ns - offset_ns) // period_ns`` on the
scheduling clock, the same on every member of a shared grid.

Placement: members whose task-set digest (in their member id, after ``#``)
differs from this member's are not given this member's tasks (and a
``replica_set_mismatch`` event names them); among the others each task goes
to its highest-scoring member that has room, in a fixed task order, with room
for ``max(ceil(N/M), floor(1.25 N / (1 + 1.25 (M - 1))))`` tasks per member, so
owned counts stay within a ratio of 1.25 and a join or leave moves little more
than the 1/M of plain rendezvous hashing.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import os
import socket
from collections.abc import Awaitable, Iterable
from typing import TYPE_CHECKING, Any, TypeVar

from .._exceptions import ConfigurationError, ReplicaError
from .._record._log import FOREVER
from .coordinator import Coordinator, Grant, ReplicaStats

if TYPE_CHECKING:
    from .._core._task import Task
    from .._scheduler import Scheduler

T = TypeVar("T")

__all__ = ["FOREVER", "Placement", "ReplicaTask", "check_one_task", "new_placement", "place"]

STANDBY, WANTED, GRANTED, RUNNING, RELEASING = (
    "standby",
    "wanted",
    "granted",
    "running",
    "releasing",
)


def _score(member: str, task: str) -> int:
    digest = hashlib.blake2b(f"{member}\0{task}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def _task_key(task: str) -> bytes:
    return hashlib.blake2b(task.encode(), digest_size=8).digest()


def place(members: Iterable[str], tasks: Iterable[str]) -> dict[str, str]:
    """Each task's owner among ``members``: rendezvous hashing with bounded loads.

    The same on every member for the same members and tasks (see the module docstring).
    """
    ranked = sorted(members)
    names = sorted(set(tasks), key=_task_key)
    if not ranked:
        return {}
    n, m = len(names), len(ranked)
    room = max(math.ceil(n / m), math.floor(1.25 * n / (1 + 1.25 * (m - 1))))
    load = dict.fromkeys(ranked, 0)
    owners: dict[str, str] = {}
    for task in names:
        for member in sorted(ranked, key=lambda member: -_score(member, task)):
            if load[member] < room:
                owners[task] = member
                load[member] += 1
                break
    return owners


def digest_of(names: Iterable[str]) -> str:
    """A short digest of a set of task names (the same set: the same digest)."""
    text = "\0".join(sorted(names)).encode()
    return hashlib.blake2b(text, digest_size=4).hexdigest()


class ReplicaTask:
    """A "one" task's replica state and counters (``Task.replica``)."""

    __slots__ = (
        "abs_base",
        "after_slot",
        "carried",
        "fence",
        "grant",
        "handover",
        "last_slot",
        "lo_ns",
        "pending_handover",
        "ran",
        "range_start",
        "ranges",
        "seen",
        "standby",
        "state",
        "task",
        "tel_base",
        "w_standby",
    )

    def __init__(self, task: Task) -> None:
        self.task = task
        self.state = STANDBY
        self.grant: Grant | None = None
        self.fence: int | None = None  # the grant's, while held
        self.lo_ns = 0  # the grant's not_before_ns
        self.after_slot: int | None = None  # the grant's after_slot
        self.standby = 0  # slots owned elsewhere (or by nobody, before this member wanted it)
        self.handover = 0
        self.pending_handover = 0  # slots while this member wanted it and could not start
        self.w_standby = 0  # standby slots in the current window
        self.ran = False  # started a slot under the current grant
        self.last_slot: int | None = None  # the last slot this member started (any grant)
        self.abs_base = 0  # absolute slot of the run that opened the current stretch
        self.tel_base = 0  # ... and its slot on the task's telemetry grid
        self.range_start = 0  # first slot of the open range (RUNNING)
        self.ranges: list[list[int]] = []  # closed ranges started in the current window
        self.seen: int | None = None  # the slot of the last dispatch while parked
        # slots abandoned by the admitting dispatch's skip-realign: the grid reports them
        # with the next dispatch, but they came before the first run here (see carry)
        self.carried = 0

    def slot_of(self, nominal_ns: int) -> int:
        task = self.task
        return (nominal_ns - task.offset_ns) // task.period_ns

    def slot_at_or_after(self, instant_ns: int) -> int:
        """The first slot whose nominal time is at or after ``instant_ns``."""
        task = self.task
        return -((task.offset_ns - instant_ns) // task.period_ns)

    def started_slot(self) -> int | None:
        """The last slot started by this member (its run accounted or buffered)."""
        if self.state is not RUNNING and self.state is not RELEASING:
            return self.last_slot
        if not self.ran:
            return self.last_slot
        telemetry = self.task.telemetry
        return self.abs_base + telemetry.slot + len(telemetry._starts) - self.tel_base

    def carry(self, slot: int, skipped: int) -> int:
        """A running task's dispatch reports ``skipped`` abandoned slots: those this member
        owned (returned), the range broken there.

        The grid reports a skip-realign's abandoned slots with the dispatch after it; when
        the realign was the admitting dispatch's, they came before this member's first run
        (``admit`` counted them as standby or handover slots): not this task's skips.
        """
        carried, self.carried = self.carried, 0
        if carried:
            skipped -= min(carried, skipped)
        self.split(slot, skipped)
        return skipped

    def split(self, slot: int, skipped: int) -> None:
        """A run of ``slot`` after ``skipped`` abandoned slots: the range breaks there."""
        if self.state is RUNNING and self.ran and skipped:
            last = slot - skipped - 1
            if last >= self.range_start:
                self.ranges.append([self.range_start, last])
            self.range_start = slot

    def close_range(self) -> None:
        last = self.started_slot()
        if self.ran and last is not None and last >= self.range_start:
            self.ranges.append([self.range_start, last])
        self.last_slot = last
        self.range_start = (last or 0) + 1

    def window(
        self, window: dict[str, Any] | None, start_ns: int, end_ns: int
    ) -> dict[str, Any] | None:
        """A ``cycle_window``'s replica fields (``slots``, ``fence``, ``standby``)."""
        ranges = self.ranges
        self.ranges = []
        if self.state is RUNNING and self.ran:
            last = self.started_slot()
            if last is not None and last >= self.range_start:
                ranges.append([self.range_start, last])
                self.range_start = last + 1
        standby, self.w_standby = self.w_standby, 0
        if window is None:
            if not standby and not ranges:
                return None
            telemetry = self.task.telemetry
            window = {
                "period_ns": telemetry.period_ns,
                "cycles": 0,
                "first_index": telemetry.cycles,
                "last_index": telemetry.cycles - 1,
                "first_slot": telemetry.slot + 1,
                "last_slot": telemetry.slot,
                "skipped": 0,
                "paused": 0,
                "segment": telemetry.segment,
                "overruns": 0,
                "faults": 0,
                "lateness_min_ns": 0,
                "lateness_mean_ns": 0,
                "lateness_max_ns": 0,
                "lateness_p99_ns": 0,
                **telemetry._drift(),
                "window_start_ns": start_ns,
                "window_end_ns": end_ns,
            }
        window["slots"] = ranges
        window["fence"] = self.fence
        window["standby"] = standby
        return window


def member_id(digest: str) -> str:
    """``host:pid:nonce#digest``: unique per scheduler run, with its task set's digest."""
    return f"{socket.gethostname()}:{os.getpid()}:{os.urandom(3).hex()}#{digest}"


def new_placement(
    scheduler: Scheduler,
    coordinator: object,
    timeout: object,
    replica_id: object,
    *,
    timebase: str,
    align: bool,
) -> Placement:
    """``Scheduler(replicas=...)``, checked: a coordinator, on a grid the replicas share."""
    if not isinstance(coordinator, Coordinator):
        raise ConfigurationError(
            "`replicas` must be a coordinator: gridtick.replicas.Local(), Etcd(...), "
            f"Redis(...) or an object implementing gridtick.replicas.Coordinator (got "
            f"{coordinator!r})"
        )
    if scheduler.mode.value != "grid":
        raise ConfigurationError(
            "`replicas` needs mode=DispatchMode.GRID: replicas coordinate by grid slot "
            f"(got mode={scheduler.mode!r})"
        )
    if coordinator.requires_realtime and timebase != "realtime":
        raise ConfigurationError(
            f"`replicas={coordinator!r}` coordinates replicas across hosts and needs "
            f'timebase="realtime" (got timebase={timebase!r}): slots must mean the same '
            "instants on every host"
        )
    if timebase != "realtime" and not align:
        raise ConfigurationError(
            f"`replicas={coordinator!r}` needs a grid the replicas share: align=True or "
            f'timebase="realtime" (got align=False on the {timebase} timebase, where each '
            "process has its own epoch)"
        )
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, (int, float))
        or not 0 < timeout < float("inf")
    ):
        raise ConfigurationError(
            f"`replica_timeout` must be a positive number of seconds (got {timeout!r})"
        )
    if replica_id is not None and (
        not isinstance(replica_id, str) or not replica_id or "#" in replica_id
    ):
        raise ConfigurationError(
            f"`replica_id` must be a non-empty str without '#' (got {replica_id!r})"
        )
    return Placement(scheduler, coordinator, float(timeout), replica_id)


def check_one_task(placement: str, replica: Placement | None, period_ns: int) -> bool:
    """``placement=`` of a cyclic task, checked; whether it is a "one" task."""
    if placement == "each":
        return False
    if placement != "one":
        raise ConfigurationError(f'`placement` must be "each" or "one" (got {placement!r})')
    if replica is None:
        raise ConfigurationError(
            '`placement="one"` needs a scheduler with replicas= (a coordinator such as '
            "gridtick.replicas.Local()): without one, every process runs every task"
        )
    coordinator = replica.coordinator
    ttl, guard = coordinator.ttl_ns, coordinator.guard_ns
    if ttl and ttl <= period_ns + guard:
        raise ConfigurationError(
            f"`placement=\"one\"` needs the coordinator's ttl above the task's period plus its "
            f"guard (got ttl_ns={ttl} for period_ns={period_ns} + guard_ns={guard}): a "
            "lease must outlive a slot"
        )
    return True


class Placement:
    """One scheduler's replica set: the state, and the background task that keeps it."""

    def __init__(
        self,
        scheduler: Scheduler,
        coordinator: Coordinator,
        timeout: float,
        replica_id: str | None = None,
    ) -> None:
        self.sched = scheduler
        self.replica_id = replica_id
        self.coordinator = coordinator
        self.timeout = timeout
        self.group = scheduler.name
        self.member = ""
        self.digest = ""
        self.tasks: dict[str, Task] = {}  # the "one" tasks, in registration order
        self.members: frozenset[str] = frozenset()
        self.owners: dict[str, str] = {}
        self.valid_until: int | None = None
        self.next_renew = 0
        self.renewals = self.errors = self.lost = 0
        self.joined = False
        self.rejoin = False
        self.mismatch: frozenset[str] = frozenset()
        self._background: asyncio.Task[None] | None = None
        # parked tasks whose grant goes back once their run in flight is done, by name
        self._releasing: dict[str, tuple[ReplicaTask, str]] = {}
        self._stopping = False
        self.dirty = True  # place every task at the next round
        self._wanted: dict[str, Task] = {}  # WANTED tasks, acquired at each round
        self._waiting: asyncio.Task[None] | None = None  # the background's wait
        self._woken = False
        self._now = scheduler._now

    # ------------------------------------------------------------------ the task set

    def add(self, task: Task) -> None:
        """A "one" task registered (any thread; live, ``wake`` follows on the loop)."""
        task.replica = replica = ReplicaTask(task)
        task.telemetry.window_hook = replica.window
        task.parked = task.disabled = True
        self.tasks[task.name] = task
        self.dirty = True

    def wake(self) -> None:
        """Placement must be looked at again (on the loop): a task came or went."""
        self.dirty = True
        waiting = self._waiting
        if waiting is not None and not self._woken:
            self._woken = True
            waiting.cancel()

    def drop(self, task: Task) -> None:
        """A "one" task removed: its grant is given back in the background."""
        if self.tasks.get(task.name) is task:
            del self.tasks[task.name]
        replica = task.replica
        if replica is not None and replica.state in (GRANTED, RUNNING):
            self._park(replica, RELEASING)
            self._releasing[task.name] = (replica, "stop")  # this task's stop
        self.wake()

    def retimed(self, task: Task, at_ns: int) -> None:
        """A "one" task is re-timed (before its new segment): its slots change meaning, so
        a running grant starts afresh at the new lattice's first slot after ``at_ns``
        (``task_acquired`` again, the same fence)."""
        replica: ReplicaTask = task.replica
        if replica.state is RUNNING:
            self._park(replica, GRANTED)
            replica.ran = False
            replica.lo_ns, replica.after_slot = at_ns + 1, None
        replica.last_slot = replica.seen = None  # the old lattice's slot numbers
        replica.range_start = 0

    # ------------------------------------------------------------------ the pass's side

    def admit(self, task: Task, skipped: int, nominal: int) -> bool:
        """A parked task's slot: start it (True: the caller runs it) or count it."""
        replica: ReplicaTask = task.replica
        sched = self.sched
        slot = replica.slot_of(nominal)
        seen, replica.seen = replica.seen, slot
        if (
            replica.state is GRANTED
            and nominal >= replica.lo_ns
            and (replica.after_slot is None or slot > replica.after_slot)
            and self.valid_until is not None
            and nominal < self.valid_until
        ):
            # The slots nobody ran while the task moved here: after a clean release,
            # exactly those after the predecessor's last; after an expired lease, at
            # least those from its end on; else those this replica waited for it.
            # A skip-realign at this dispatch abandoned the slots since the last one:
            # reported with the next dispatch (dropped there, see carry), counted here.
            realigned = slot - seen - 1 if seen is not None and seen < slot else 0
            replica.carried = realigned
            pending = replica.pending_handover + skipped + realigned
            if replica.after_slot is not None:
                handover = max(slot - replica.after_slot - 1, 0)
            elif replica.lo_ns > 0:
                handover = max(slot - replica.slot_at_or_after(replica.lo_ns), pending, 0)
            else:
                handover = pending
            counted = handover - pending  # ... counted as standby before it was wanted here
            if counted > 0:
                replica.standby = max(replica.standby - counted, 0)
                replica.w_standby = max(replica.w_standby - counted, 0)
            replica.handover += handover
            replica.pending_handover = 0
            telemetry = task.telemetry
            if telemetry.anchored and replica.last_slot is not None:
                # the telemetry's grid moves on by the slots not run here (the caller
                # starts this run with no skip of its own: they were not this member's)
                gap = slot - replica.last_slot - 1
                if gap > 0:
                    telemetry.skip_over(gap)
                replica.tel_base = telemetry.slot + len(telemetry._starts) + 1
            else:
                replica.tel_base = 0
            replica.abs_base = replica.range_start = slot
            replica.state, replica.ran = RUNNING, True
            task.parked = False
            sched._lease_until = self.valid_until
            sched._events.defer(
                "info",
                "task_acquired",
                {
                    "task": task.name,
                    "replica": self.member,
                    "fence": replica.fence,
                    "first_slot": slot,
                    "handover_slots": handover,
                },
            )
            return True
        if replica.state is WANTED or replica.state is GRANTED:
            replica.pending_handover += 1 + skipped
        else:
            replica.standby += 1 + skipped
            replica.w_standby += 1 + skipped
        return False

    def lapse(self, nominal: int) -> None:
        """The lease ran out before this phase's slots: stop every "one" task (in the pass)."""
        sched = self.sched
        sched._lease_until = FOREVER
        lost = []
        for task in self.tasks.values():
            replica: ReplicaTask = task.replica
            if replica.state in (GRANTED, RUNNING, RELEASING):
                lost.append(task.name)
                self._park(replica, STANDBY)
                self._released(replica, "lease_lost")
        self.lost += 1
        valid_until, self.valid_until = self.valid_until, None
        self.rejoin = True
        sched._events.defer(
            "warning",
            "replica_lease_lost",
            {"replica": self.member, "tasks": lost, "valid_until_ns": valid_until},
        )
        sched._events.defer(
            "warning",
            "replica_left",
            {"replica": self.member, "replica_set": self.group, "reason": "lease_lost"},
        )
        self.wake()

    # ------------------------------------------------------------------ state changes

    def _park(self, replica: ReplicaTask, state: str) -> None:
        task = replica.task
        if replica.state is RUNNING:
            replica.close_range()
            replica.seen = replica.last_slot  # its last dispatch: its last run
        replica.carried = 0
        replica.state = state
        task.parked = task.disabled = True
        if not any(t.replica.state is RUNNING for t in self.tasks.values()):
            self.sched._lease_until = FOREVER

    def _released(self, replica: ReplicaTask, reason: str) -> None:
        last = replica.last_slot if replica.ran else replica.after_slot
        self.sched._events.defer(
            "info",
            "task_released",
            {
                "task": replica.task.name,
                "replica": self.member,
                "fence": replica.fence,
                "last_slot": last,
                "reason": reason,
            },
        )
        replica.grant = replica.fence = None
        replica.ran = False

    def _granted(self, replica: ReplicaTask, grant: Grant) -> None:
        replica.grant = grant
        replica.fence = grant.fence
        replica.task.telemetry.fence = grant.fence
        replica.lo_ns = grant.not_before_ns
        replica.after_slot = grant.after_slot
        replica.ran = False
        replica.state = GRANTED

    # ------------------------------------------------------------------ lifecycle

    def new_member(self) -> None:
        self.digest = digest_of(self.tasks)
        if self.replica_id is not None:
            self.member = f"{self.replica_id}#{self.digest}"
        else:
            self.member = member_id(self.digest)

    async def join(self) -> None:
        """Join the set, see the members, take this member's grants: before start.

        Each call to the coordinator is bounded by the timeout (not the whole: the first
        round acquires every task placed here, one call each, renewing when due between
        them). On failure nothing is held: a ``ReplicaError`` naming the endpoint.
        """
        coordinator = self.coordinator
        self.new_member()
        try:
            await self._join_once()
        except (ReplicaError, TimeoutError, OSError) as exc:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(coordinator.leave(), self.timeout)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(coordinator.close(), self.timeout)
            reason = (
                f"no answer within {self.timeout:g} s"
                if isinstance(exc, TimeoutError)
                else str(exc)
            )
            raise ReplicaError(
                f"the {coordinator.kind} coordinator at {coordinator.endpoint} cannot be "
                f"reached: {reason}"
            ) from exc

    async def _join_once(self) -> None:
        coordinator = self.coordinator
        await self._bounded(
            coordinator.join(self.group, self.member, self._now, timeout=self.timeout)
        )
        self.joined = True
        await self._renew()
        await self._round()

    def log_joined(self) -> None:
        self.sched._events.defer(
            "info",
            "replica_joined",
            {"replica": self.member, "replica_set": self.group, "members": sorted(self.members)},
        )

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.log_joined()
        self._background = loop.create_task(self._run(), name=f"gridtick:{self.group}:replicas")

    async def stop(self) -> None:
        """Clean stop (after the last runs): release with the last slots, leave, close."""
        self._stopping = True
        background, self._background = self._background, None
        if background is not None:
            background.cancel()
            await asyncio.wait([background], timeout=self.timeout)
        coordinator = self.coordinator
        for task in list(self.tasks.values()):
            replica: ReplicaTask = task.replica
            if replica.state in (GRANTED, RUNNING, RELEASING):
                self._park(replica, RELEASING)
                self._releasing[task.name] = (replica, "stop")
        for replica, reason in list(self._releasing.values()):
            await self._release(replica, reason)  # the runs are done: the shutdown waited
        self._releasing.clear()
        try:
            if self.joined:
                await asyncio.wait_for(coordinator.leave(), self.timeout)
        except Exception as exc:
            self.errors += 1
            self._error("leave", exc)
        finally:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(coordinator.close(), self.timeout)
        if self.joined:
            self.sched._events.defer(
                "info",
                "replica_left",
                {"replica": self.member, "replica_set": self.group, "reason": "stop"},
            )
        self.joined = False

    def _error(self, call: str, exc: BaseException) -> None:
        """A coordinator call failed (retried): ``replica_error``, the first per interval."""
        coordinator, events = self.coordinator, self.sched._events
        if events._throttled(("", "replica_error")):
            return
        events.defer(
            "warning",
            "replica_error",
            {
                "replica": self.member,
                "call": call,
                "coordinator": coordinator.kind,
                "endpoint": coordinator.endpoint,
                "error": str(exc) or repr(exc),
            },
        )

    # ------------------------------------------------------------------ the background

    async def _run(self) -> None:
        coordinator = self.coordinator
        loop = asyncio.get_running_loop()
        while not self._stopping:  # (a cancellation alone can be lost in a wait_for)
            try:  # each call bounded by the timeout: a store that hangs is retried
                if self.rejoin:
                    await self._rejoin()
                if self.joined and not self.rejoin:
                    await self._renew_if_due()
                    await self._round()
            except (ReplicaError, TimeoutError) as exc:
                self.errors += 1
                self._error("background", exc)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a coordinator's bug: logged, retried
                self.errors += 1
                self._error("background", exc)
            if (
                self.valid_until is not None
                and self._now() >= self.valid_until
                and self.sched._lease_until != FOREVER
            ):
                self.lapse(self._now())  # no tick came to notice it (all tasks long)
            if self._woken:  # woken during the round: go again at once
                self._woken = False
                continue
            # The wait: cancelled by wake() (a task came or went, the lease was lost).
            self._waiting = loop.create_task(coordinator.changed(self._wait_ns() / 1e9))
            try:
                await self._waiting
            except asyncio.CancelledError:
                if self._stopping or not self._woken:
                    raise
            finally:
                self._waiting = None
                self._woken = False

    def _wait_ns(self) -> int:
        if self._releasing:  # a release waits for a run in flight: look again soon
            return 2_000_000
        ttl = self.coordinator.ttl_ns
        if not ttl:
            return 1_000_000_000
        return max(self.next_renew - self._now(), 1_000_000)

    async def _bounded(self, call: Awaitable[T]) -> T:
        """One coordinator call, bounded by the timeout (``TimeoutError`` past it)."""
        return await asyncio.wait_for(call, self.timeout)

    async def _renew(self) -> None:
        coordinator = self.coordinator
        sent = await self._bounded(coordinator.renew())
        ttl = coordinator.ttl_ns
        self.renewals += 1
        self.valid_until = FOREVER if not ttl else sent + ttl - coordinator.guard_ns
        self.next_renew = self._now() + ttl // 3
        if self.sched._lease_until != FOREVER:
            self.sched._lease_until = self.valid_until

    async def _renew_if_due(self) -> None:
        if self.coordinator.ttl_ns and self._now() >= self.next_renew:
            try:
                await self._renew()
            except ReplicaError:
                # retried soon, not only at the next third of the ttl
                self.next_renew = self._now() + max(self.coordinator.ttl_ns // 20, 1_000_000)
                raise

    async def _rejoin(self) -> None:
        coordinator = self.coordinator
        with contextlib.suppress(Exception):
            await self._bounded(coordinator.leave())
        self.joined = False
        await self._bounded(
            coordinator.join(self.group, self.member, self._now, timeout=self.timeout)
        )
        self.joined, self.rejoin = True, False
        await self._renew()
        self.log_joined()

    async def _round(self) -> None:
        """See the members, then release what moved away and take what moved here."""
        members = await self._bounded(self.coordinator.members())
        if self.member not in members:  # our lease is gone in the store's view: stop now
            if self.sched._lease_until != FOREVER or any(
                t.replica.state is GRANTED for t in self.tasks.values()
            ):
                self.lapse(self._now())
            self.rejoin = True
            raise ReplicaError(
                f"the {self.coordinator.kind} coordinator at {self.coordinator.endpoint} "
                f"no longer lists {self.member!r}"
            )
        if members != self.members:
            self.members = members
            others = frozenset(m for m in members if m.rpartition("#")[2] != self.digest)
            if others != self.mismatch:
                self.mismatch = others
                if others:
                    self.sched._events.defer(
                        "warning",
                        "replica_set_mismatch",
                        {
                            "replica": self.member,
                            "replica_set": self.group,
                            "members": sorted(members),
                            "other_task_sets": sorted(others),
                        },
                    )
            self.dirty = True
        if self.dirty:  # the members or the tasks changed: place them all again
            self.dirty = False
            self.owners = place(members - self.mismatch, self.tasks)
            moved = []
            for name, task in list(self.tasks.items()):
                replica: ReplicaTask = task.replica
                mine = self.owners.get(name) == self.member
                state = replica.state
                if mine and state is STANDBY:
                    replica.state = WANTED
                    self._wanted[name] = task
                elif not mine and state in (GRANTED, RUNNING):
                    self._park(replica, RELEASING)
                    moved.append(replica)
                elif not mine and state is WANTED:
                    replica.state = STANDBY
                    self._wanted.pop(name, None)
            for replica in moved:
                self._releasing[replica.task.name] = (replica, "rebalance")
        for name, (replica, reason) in list(self._releasing.items()):
            task = replica.task
            if task.run_task is not None or task in task.group.phase:
                continue  # its run in flight first: at a round soon (see _wait_ns)
            del self._releasing[name]
            await self._release(replica, reason)
        for name, task in list(self._wanted.items()):  # usually none: a cheap round
            replica = task.replica
            if replica.state is not WANTED or self.tasks.get(name) is not task:
                self._wanted.pop(name, None)
                continue
            # a round that takes many tasks (the first, with many "one" tasks on a store
            # of tens of ms a call) keeps the lease renewed between them
            await self._renew_if_due()
            grant = await self._bounded(self.coordinator.acquire(name))
            if grant is None:
                continue  # another member still holds it: again at the next round
            self._wanted.pop(name, None)
            if self.tasks.get(name) is task and replica.state is WANTED:
                self._granted(replica, grant)
            else:  # removed or lost meanwhile
                await self._bounded(self.coordinator.release(name, grant.after_slot))

    async def _release(self, replica: ReplicaTask, reason: str) -> None:
        """Give a parked task's grant back (its run in flight, if any, is done)."""
        task = replica.task
        if replica.state is not RELEASING:
            return  # lost meanwhile
        if replica.ran:
            replica.close_range()  # the run that was in flight is accounted now
        last = replica.last_slot if replica.ran else replica.after_slot
        grant = replica.grant
        try:
            async with asyncio.timeout(self.timeout):
                await self.coordinator.release(task.name, last)
        except Exception as exc:
            self.errors += 1
            self._error("release", exc)
        if replica.state is not RELEASING or replica.grant is not grant:
            return  # the lease ran out meanwhile: that release is logged (lease_lost)
        self._released(replica, reason)
        replica.state = STANDBY

    # ------------------------------------------------------------------ statistics

    def stats(self) -> ReplicaStats:
        owned: list[str] = []
        standby: list[str] = []
        for name, task in self.tasks.items():
            state = task.replica.state
            (owned if state in (GRANTED, RUNNING) else standby).append(name)
        return ReplicaStats(
            replica=self.member,
            replica_set=self.group,
            coordinator=self.coordinator.kind,
            endpoint=self.coordinator.endpoint,
            members=tuple(sorted(self.members)),
            owned=tuple(owned),
            standby=tuple(standby),
            lease_valid_until_ns=(2**63 - 1 if self.valid_until == FOREVER else self.valid_until),
            lease_lost=self.lost,
            renewals=self.renewals,
            errors=self.errors,
        )
