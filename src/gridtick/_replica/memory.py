"""An in-memory coordinator for tests: ``gridtick.testing.MemoryCoordinator``.

One ``MemoryStore`` is the shared store; each member gets its own
``MemoryCoordinator`` handle on it (one per scheduler, as with a real client).
The test controls everything a real store leaves to chance: a member's lease
expires when its time to live passes without a renewal (``store.expire`` ends
it at once), ``store.kill`` makes a member dead (its handle fails every call;
with ``ttl=0`` its grants go at once, as a ``Local`` lock dies with its
process, else when its lease expires), and ``handle.reachable = False`` cuts
one member off the store (every call raises ``ReplicaError``) until set back.

Time is the clock each member hands to ``join`` (a ``VirtualTime`` clock in
tests); ``changed`` waits on the ``VirtualTime`` given to the store (or on real
time without one), so the background work of a scheduler moves with
``vt.advance``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .._exceptions import ConfigurationError, ReplicaError
from .._units import exact_ns, to_ns
from .coordinator import Grant

if TYPE_CHECKING:
    from ..testing import VirtualTime

__all__ = ["MemoryCoordinator", "MemoryStore"]

FOREVER = 2**63 - 1


@dataclass(slots=True)
class _TaskRecord:
    fence: int = 0
    holder: str | None = None
    not_before_ns: int = 0
    after_slot: int | None = None


@dataclass(slots=True)
class _Member:
    lease_end_ns: int  # FOREVER: it lives with its process (ttl 0)
    dead: bool = False
    grants: set[str] = field(default_factory=set)


class MemoryStore:
    """The shared state of ``MemoryCoordinator`` handles, and the test's controls."""

    def __init__(self, vt: VirtualTime | None = None) -> None:
        self.vt = vt
        self._groups: dict[str, dict[str, _Member]] = {}
        self._tasks: dict[tuple[str, str], _TaskRecord] = {}
        self._now: Callable[[], int] | None = None
        self._waiters: list[asyncio.Future[None]] = []
        self._dead: set[str] = set()
        self.version = 0
        """Changes of membership or grants so far (``changed`` returns at once after one)."""
        self.calls: list[tuple[str, str]] = []
        """Every call that reached the store, as ``(member, method)``, in order."""

    # -- the test's view and controls

    def now_ns(self) -> int:
        if self._now is None:
            return 0 if self.vt is None else self.vt.clock.now_ns()
        return self._now()

    def members(self, group: str) -> frozenset[str]:
        """The live members of ``group`` (leases expired by now are ended first)."""
        self._purge(group)
        return frozenset(self._groups.get(group, {}))

    def holder(self, group: str, task: str) -> str | None:
        """Who holds ``task``'s grant now (``None``: nobody)."""
        self._purge(group)
        record = self._tasks.get((group, task))
        return None if record is None else record.holder

    def fence(self, group: str, task: str) -> int:
        """The task's last fence handed out (0: never acquired)."""
        record = self._tasks.get((group, task))
        return 0 if record is None else record.fence

    def expire(self, member: str, *, guard_ns: int = 0) -> None:
        """End ``member``'s lease now, as if its time to live had passed: its grants are free
        (without a release record), a new grant starts at now + ``guard_ns``."""
        for group, members in self._groups.items():
            if member in members:
                self._end(group, member, self.now_ns() + guard_ns)
        self._notify()

    def kill(self, member: str) -> None:
        """``member``'s process dies: its handle fails every call from now on; its lease
        ends at once if it lives with the process (ttl 0), else when it expires."""
        self._dead.add(member)
        for group, members in list(self._groups.items()):
            state = members.get(member)
            if state is not None:
                state.dead = True
                if state.lease_end_ns == FOREVER:
                    self._end(group, member, 0)
        self._notify()

    # -- for the handles

    def _purge(self, group: str) -> None:
        members = self._groups.get(group)
        if not members:
            return
        now = self.now_ns()
        expired = [m for m, state in members.items() if state.lease_end_ns <= now]
        for member in expired:
            end = members[member].lease_end_ns
            self._end(group, member, end)
        if expired:
            self._notify()

    def _watch(self, group: str, lease_end_ns: int) -> None:
        """Purge (and wake the waiters) when this lease would end, as a store's watch
        reports an expired key (on virtual time; without it, at the next call)."""
        if self.vt is None or lease_end_ns == FOREVER:
            return
        at = lease_end_ns - (self.now_ns() - self.vt.clock.now_ns())  # on the vt's queue
        self.vt._at(at, lambda: self._purge(group))

    def _end(self, group: str, member: str, not_before_ns: int) -> None:
        state = self._groups[group].pop(member)
        for task in state.grants:
            record = self._tasks[(group, task)]
            record.holder = None
            record.after_slot = None
            record.not_before_ns = max(record.not_before_ns, not_before_ns)

    def _notify(self) -> None:
        self.version += 1
        waiters, self._waiters = self._waiters, []
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(None)

    async def _wait(self, timeout_ns: int) -> None:
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        self._waiters.append(waiter)

        def wake() -> None:
            if not waiter.done():
                waiter.set_result(None)

        if self.vt is not None:
            self.vt._at(self.vt.clock.now_ns() + timeout_ns, wake)
            await waiter
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(waiter, timeout_ns / 1e9)


class MemoryCoordinator:
    """One member's handle on a ``MemoryStore`` (the ``Coordinator`` protocol).

    ``ttl`` (seconds, ``timedelta`` or text) or ``ttl_ns``: the member lease's time to
    live (default 1 s; 0: it lives with the member, like ``Local``); ``guard_ns``: the
    clock agreement bound the grants honour (default 0); ``requires_realtime``: refuse
    the monotonic timebase, as a cross-host store does.
    """

    kind = "memory"

    def __init__(
        self,
        store: MemoryStore,
        *,
        ttl: object = None,
        ttl_ns: int | None = None,
        guard_ns: int = 0,
        requires_realtime: bool = False,
    ) -> None:
        if not isinstance(store, MemoryStore):
            raise ConfigurationError(f"`store` must be a MemoryStore (got {store!r})")
        if ttl is not None and ttl_ns is not None:
            raise ConfigurationError("give at most one of `ttl` and `ttl_ns` (both were given)")
        if ttl_ns is not None:
            self.ttl_ns = exact_ns(ttl_ns, "ttl_ns", allow_zero=True)
        elif ttl is not None:
            self.ttl_ns = to_ns(ttl, "ttl", allow_zero=True)
        else:
            self.ttl_ns = 1_000_000_000
        self.guard_ns = exact_ns(guard_ns, "guard_ns", allow_zero=True)
        self.requires_realtime = bool(requires_realtime)
        self.store = store
        self.endpoint = f"memory:{id(store):x}"
        self.reachable = True
        """Set False to cut this member off the store (calls raise ``ReplicaError``)."""
        self.group: str | None = None
        self.member: str | None = None
        self._now: Callable[[], int] | None = None
        self._seen = -1

    def __repr__(self) -> str:
        return f"<MemoryCoordinator member={self.member!r} ttl_ns={self.ttl_ns}>"

    def _check(self, method: str) -> tuple[str, str, dict[str, _Member]]:
        group, member = self.group, self.member
        if group is None or member is None:
            raise ReplicaError(f"memory coordinator {self.endpoint}: {method}() before join()")
        store = self.store
        if not self.reachable or member in store._dead:
            raise ReplicaError(f"memory coordinator {self.endpoint} cannot be reached")
        store.calls.append((member, method))
        store._purge(group)
        return group, member, store._groups.setdefault(group, {})

    def _lease_end(self, now: int) -> int:
        return FOREVER if self.ttl_ns == 0 else now + self.ttl_ns

    async def join(
        self, group: str, member: str, now_ns: Callable[[], int], *, timeout: float
    ) -> None:
        if not self.reachable:
            raise ReplicaError(
                f"memory coordinator {self.endpoint} cannot be reached (gave up after "
                f"{timeout:g} s)"
            )
        self.group, self.member, self._now = group, member, now_ns
        if self.store._now is None:
            self.store._now = now_ns
        group, _, members = self._check("join")
        members[member] = _Member(self._lease_end(now_ns()))
        self.store._watch(group, members[member].lease_end_ns)
        self.store._notify()

    async def renew(self) -> int:
        assert self._now is not None
        sent = self._now()
        group, member, members = self._check("renew")
        state = members.get(member)
        if state is None:
            raise ReplicaError(f"memory coordinator {self.endpoint}: lease of {member} expired")
        state.lease_end_ns = self._lease_end(sent)
        self.store._watch(group, state.lease_end_ns)
        return sent

    async def members(self) -> frozenset[str]:
        _, _, members = self._check("members")
        return frozenset(members)

    async def acquire(self, task: str) -> Grant | None:
        group, member, members = self._check("acquire")
        state = members.get(member)
        if state is None:
            raise ReplicaError(f"memory coordinator {self.endpoint}: lease of {member} expired")
        record = self.store._tasks.setdefault((group, task), _TaskRecord())
        if record.holder is not None and record.holder != member:
            return None
        record.fence += 1
        grant = Grant(task, record.fence, record.not_before_ns, record.after_slot)
        record.holder, record.after_slot = member, None
        state.grants.add(task)
        return grant

    async def release(self, task: str, last_slot: int | None) -> None:
        group, member, members = self._check("release")
        record = self.store._tasks.get((group, task))
        if record is None or record.holder != member:
            return
        record.holder = None
        record.after_slot = last_slot
        state = members.get(member)
        if state is not None:
            state.grants.discard(task)
        self.store._notify()

    async def leave(self) -> None:
        group, member, members = self._check("leave")
        if member in members:
            self.store._end(group, member, 0)
            self.store._notify()

    async def changed(self, timeout: float) -> None:
        store = self.store
        if store.version == self._seen:  # nothing changed since the last look: wait
            await store._wait(max(int(timeout * 1e9), 1))
        self._seen = store.version

    async def close(self) -> None:
        return None
