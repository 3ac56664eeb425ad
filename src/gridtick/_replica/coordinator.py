"""The ``Coordinator`` protocol: what a replica set's store must do, and ``Grant``.

A ``Scheduler(replicas=coordinator)`` is one *member* of the replica set named
after the scheduler (``group`` below is ``Scheduler(name=...)``). Its
``placement="one"`` tasks are spread over the live members by rendezvous
hashing; a member runs a "one" task only while it holds the task's grant in
the store. The store is reached only from a background asyncio task: nothing on
the tick's path awaits the coordinator.

Times
    Every ``*_ns`` instant is integer ns on the clock handed to ``join`` (the
    scheduler's timebase clock: CLOCK_REALTIME on the realtime timebase, else
    CLOCK_MONOTONIC, or a virtual clock in tests). ``ttl_ns`` and ``guard_ns`` are
    durations. ``timeout`` arguments are seconds (float), bounds on one call.

Slots
    A slot number in the protocol, its grants and the replica events is the task's
    *absolute* slot ``(nominal_ns - offset_ns) // period_ns`` on that clock, the same on
    every member of a shared grid (on the realtime timebase it is ``Cycle.slot``'s
    lattice index from the clock's origin; with ``align=True`` on the monotonic
    timebase it counts from CLOCK_MONOTONIC's origin).

Lease rule (the start check)
    ``renew()`` returns the instant taken *before* its request was sent; once it
    returns, the member's lease (covering all its grants) is valid until
    ``send_ns + ttl_ns - guard_ns`` on its own clock (``ttl_ns == 0``: the lease lives
    as long as the process, as kernel file locks do; valid for ever). The dispatch
    pass starts slot ``k`` (nominal ``n``) of a "one" task only if it holds the
    task's grant and ``n < valid_until`` and ``n >= grant.not_before_ns`` and
    ``k > grant.after_slot`` (when set): integer comparisons only. A store must
    therefore never let another member acquire a task before the holder's lease
    has ended in the store's view, and must give the new grant a ``not_before_ns``
    at or after that end plus ``guard_ns`` (a store whose locks die with the
    holder's process, such as ``Local``, may use 0).

Fencing
    ``Grant.fence`` strictly increases each time a task's grant is acquired,
    whoever acquires it (etcd: the ownership key's revision; Redis and ``Local``: a
    counter kept with the task's lock). Every run carries it as ``Cycle.fence``.

Clean release
    ``release(task, last_slot)`` records the last slot the releasing owner started
    (``None``: it started none under this grant); the next grant of that task
    carries it as ``after_slot`` and the successor starts at the first slot after
    it. A grant acquired after a crash or an expired lease has ``after_slot=None``.
    Acquiring clears the record, so a later crash never hands on a stale one.

Lifecycle
    ``join`` (bounded by ``timeout``: a ``ReplicaError`` naming ``endpoint``, nothing
    held, if the store cannot be reached), then any of ``renew``, ``members``,
    ``acquire``, ``release``, ``changed`` from the one background task (never
    concurrently), then ``leave`` (release everything, leave the set) and
    ``close``. After a lost lease the scheduler calls ``leave`` (errors ignored) and
    ``join`` again with the same arguments, so ``join`` must work after ``leave``.
    Every method may raise ``ReplicaError`` (the store is unreachable or refused);
    the scheduler retries in the background and stops its "one" tasks when its
    lease runs out (``replica_lease_lost``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["Coordinator", "Grant", "ReplicaStats"]


@dataclass(frozen=True, slots=True)
class Grant:
    """A member's right to start slots of one "one" task (see the module docstring)."""

    task: str
    fence: int
    """Strictly increasing per task across every acquisition, by any member."""
    not_before_ns: int
    """The first slot this grant may start is the first with nominal at or after this
    (the previous lease's end + guard; 0 when the previous owner cannot start anything,
    a clean release or a lock that died with its process)."""
    after_slot: int | None = None
    """The previous owner's last started slot, from a clean release (start after it)."""


@runtime_checkable
class Coordinator(Protocol):
    """The store a replica set coordinates through: one object per member.

    ``gridtick.replicas.Local``, ``Etcd`` and ``Redis`` and
    ``gridtick.testing.MemoryCoordinator`` implement it; anything else with these
    attributes and coroutine methods can be passed as ``Scheduler(replicas=...)``.
    """

    kind: str
    """Short name for logs and errors: ``"local"``, ``"etcd"``, ``"redis"``, ``"memory"``."""
    endpoint: str
    """Where the store is (a path, URLs), named in errors."""
    ttl_ns: int
    """The member lease's time to live (0: it lives with the process)."""
    guard_ns: int
    """Bound on the disagreement of the members' clocks (0 for one host)."""
    requires_realtime: bool
    """Members on several hosts: the scheduler must use ``timebase="realtime"``."""

    async def join(
        self, group: str, member: str, now_ns: Callable[[], int], *, timeout: float
    ) -> None:
        """Become a live member of ``group`` (its lease starts now)."""
        ...

    async def renew(self) -> int:
        """Renew the member lease (it covers every grant held); return the send instant.

        Raises ``ReplicaError`` if the renewal was not confirmed (the lease is then not
        extended: the scheduler keeps the previous ``valid_until``).
        """
        ...

    async def members(self) -> frozenset[str]:
        """The live members of the group, this one included."""
        ...

    async def acquire(self, task: str) -> Grant | None:
        """Take the task's grant if no other live member holds it (never waits for it)."""
        ...

    async def release(self, task: str, last_slot: int | None) -> None:
        """Give the grant back, recording the last slot started under it."""
        ...

    async def leave(self) -> None:
        """Release every grant still held (no ``after_slot`` record) and leave the set."""
        ...

    async def changed(self, timeout: float) -> None:
        """Return when the membership or a grant may have changed, or after ``timeout``.

        A watch where the store has one, else a poll; returning early is harmless.
        """
        ...

    async def close(self) -> None:
        """Free the client's resources (after ``leave``, or instead of it on shutdown)."""
        ...


@dataclass(frozen=True, slots=True)
class ReplicaStats:
    """``Scheduler.replica_stats()``: this member's view of its replica set."""

    replica: str
    """This member's id (``host:pid:nonce``)."""
    replica_set: str
    """The set's name (the scheduler's ``name``)."""
    coordinator: str
    """The coordinator's ``kind``."""
    endpoint: str
    members: tuple[str, ...]
    """The live members as last seen, sorted."""
    owned: tuple[str, ...]
    """The "one" tasks this member holds a grant for, in registration order."""
    standby: tuple[str, ...]
    """The "one" tasks another member owns (or nobody yet), in registration order."""
    lease_valid_until_ns: int | None
    """Until when its lease is valid as it conservatively knows it (``None``: no lease
    yet, or lost; for a lease that lives with the process, ``2**63 - 1``)."""
    lease_lost: int
    """Times the lease ran out before a renewal was confirmed."""
    renewals: int
    """Confirmed renewals."""
    errors: int
    """Coordinator calls that raised ``ReplicaError`` (retried in the background)."""
