"""The Coordinator protocol's rules, checked the same way on every coordinator: the
in-memory one, and Etcd and Redis against real servers."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio

from gridtick import ReplicaError
from gridtick.replicas import Coordinator, Etcd, Grant, Local, Redis
from gridtick.testing import MemoryCoordinator, MemoryStore

from .backends import (
    GUARD_NS,
    TTL_NS,
    Backend,
    black_hole,
    closed_port,
    etcd_backend,
    eventually,
    local_backend,
    memory_backend,
    now_ns,
    redis_backend,
)
from .servers import EtcdServer, RedisServer

pytestmark = [pytest.mark.asyncio, pytest.mark.realtime]

KINDS = ["memory", "local", "etcd", "redis"]
LEASED = ["memory", "etcd", "redis"]  # Local's locks live with the process (ttl 0)


def build(kind: str, request: pytest.FixtureRequest) -> Backend:
    if kind == "memory":
        return memory_backend()
    if kind == "local":
        return local_backend(request.getfixturevalue("tmp_path") / "replicas")
    if kind == "etcd":
        return etcd_backend(request.getfixturevalue("etcd_server").endpoint)
    return redis_backend(request.getfixturevalue("redis_server").endpoint)


@pytest_asyncio.fixture(params=KINDS)
async def backend(request: pytest.FixtureRequest) -> AsyncIterator[Backend]:
    """Each coordinator, on a fresh replica set."""
    made = build(request.param, request)
    try:
        yield made
    finally:
        await made.close_all()


@pytest_asyncio.fixture(params=LEASED)
async def leased(request: pytest.FixtureRequest) -> AsyncIterator[Backend]:
    """Each coordinator whose member lease has a ttl."""
    made = build(request.param, request)
    try:
        yield made
    finally:
        await made.close_all()


def assert_grant(grant: Grant | None, task: str) -> Grant:
    assert isinstance(grant, Grant), grant
    assert grant.task == task
    assert isinstance(grant.fence, int) and grant.fence > 0
    return grant


async def test_the_protocol_attributes(backend: Backend) -> None:
    """Every coordinator has the protocol's attributes: kind, endpoint, ttl and guard in ns."""
    handle = backend.make()
    assert isinstance(handle, Coordinator)
    assert handle.kind == backend.kind
    assert handle.ttl_ns == backend.ttl_ns
    assert handle.guard_ns == backend.guard_ns
    assert handle.requires_realtime is backend.realtime
    assert backend.endpoint.split("//")[-1].split("/")[0] in handle.endpoint


async def test_acquire_is_exclusive(backend: Backend) -> None:
    """While a live member holds a task, another member's acquire returns None."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    grant = assert_grant(await a.acquire("poll"), "poll")
    assert await b.acquire("poll") is None
    assert await b.acquire("poll") is None
    assert grant.fence > 0
    other = assert_grant(await b.acquire("other"), "other")  # other tasks are free
    assert await a.acquire("other") is None
    assert other.task == "other"


async def test_fence_increases_across_owners(backend: Backend) -> None:
    """Each acquisition by another member gets a strictly larger fence."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    fences = []
    for owner in (a, b, a, b):
        grant = assert_grant(await owner.acquire("t"), "t")
        fences.append(grant.fence)
        await owner.release("t", None)
    assert fences == sorted(fences) and len(set(fences)) == 4, fences


async def test_release_hands_the_last_slot_to_the_next_grant(backend: Backend) -> None:
    """A clean release records its last slot: the next grant starts after it, at once."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    first = assert_grant(await a.acquire("t"), "t")
    await a.release("t", 41)
    released = now_ns()
    second = assert_grant(await b.acquire("t"), "t")
    assert second.after_slot == 41
    assert second.fence > first.fence
    assert second.not_before_ns <= max(first.not_before_ns, released)
    # the record is used once: after a leave without release the next grant has none
    await b.leave()
    third = assert_grant(await a.acquire("t"), "t")
    assert third.after_slot is None
    assert third.fence > second.fence


async def test_release_without_a_started_slot(backend: Backend) -> None:
    """release(task, None) hands on no last slot, and the task is free at once."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    assert_grant(await a.acquire("t"), "t")
    await a.release("t", None)
    grant = assert_grant(await b.acquire("t"), "t")
    assert grant.after_slot is None
    await a.release("never-held", 3)  # nothing held: nothing happens
    assert await a.acquire("t") is None


async def test_an_expired_lease_frees_its_grants_not_before_ttl_minus_guard(
    leased: Backend,
) -> None:
    """A member that stops renewing loses its grants after ttl (never before ttl - guard);
    the successor's grant starts at or after the old lease's end."""
    backend = leased
    a = await backend.joined("a")
    b = await backend.joined("b")
    sent = await a.renew()
    valid_until = sent + a.ttl_ns - a.guard_ns
    old = assert_grant(await a.acquire("t"), "t")
    assert await b.members() == {"a", "b"}

    async def take() -> Grant | None:
        await b.renew()  # b stays alive meanwhile
        return await b.acquire("t")

    grant, _ = await eventually(take, within=3 * TTL_NS / 1e9)
    freed = now_ns()
    grant = assert_grant(grant, "t")
    assert freed >= valid_until, (freed - valid_until) / 1e6
    assert freed <= sent + a.ttl_ns + (backend.expiry_slack_s + 0.5) * 1e9
    assert grant.fence > old.fence
    assert grant.after_slot is None
    assert grant.not_before_ns >= valid_until
    assert "a" not in await b.members()
    with pytest.raises(ReplicaError):
        await a.renew()


async def test_renewals_keep_the_grants(backend: Backend) -> None:
    """A member that renews within its ttl keeps its grants past the ttl."""
    period = max(backend.ttl_ns, TTL_NS) / 1e9
    a = await backend.joined("a")
    b = await backend.joined("b")
    assert_grant(await a.acquire("t"), "t")
    start = time.monotonic()
    while time.monotonic() - start < 2.2 * period:
        sent = await a.renew()
        if backend.ttl_ns:  # the send instant (a lease that lives with the process: any)
            assert abs(sent - now_ns()) < TTL_NS
        await b.renew()
        assert await b.acquire("t") is None
        await asyncio.sleep(period / 4)
    assert await a.members() == {"a", "b"}


async def test_leave_frees_everything(backend: Backend) -> None:
    """leave() releases every grant (without a last slot) and leaves the set at once."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    assert_grant(await a.acquire("t1"), "t1")
    assert_grant(await a.acquire("t2"), "t2")
    await a.leave()
    assert await b.members() == {"b"}
    for task in ("t1", "t2"):
        grant = assert_grant(await b.acquire(task), task)
        assert grant.after_slot is None
        assert grant.not_before_ns <= now_ns() + 2 * GUARD_NS


async def test_members_follow_joins_and_leaves(backend: Backend) -> None:
    """members() is the live set, seen the same from every member, self included."""
    a = await backend.joined("a")
    assert await a.members() == {"a"}
    b = await backend.joined("b/with:odd chars")
    assert await a.members() == {"a", "b/with:odd chars"}
    assert await b.members() == {"a", "b/with:odd chars"}
    await b.leave()
    assert await a.members() == {"a"}
    await b.join(backend.group, "b/with:odd chars", now_ns, timeout=5)  # join after leave
    assert await a.members() == {"a", "b/with:odd chars"}
    assert_grant(await b.acquire("t"), "t")


async def test_changed_returns_on_a_release_or_leave(backend: Backend) -> None:
    """changed() returns soon after another member releases or leaves, and by its timeout."""
    a = await backend.joined("a")
    b = await backend.joined("b")
    await a.members()
    assert_grant(await b.acquire("t"), "t")
    for step in (lambda: b.release("t", 7), b.leave):
        await a.changed(0.01)  # drain what came before
        waiter = asyncio.ensure_future(a.changed(10.0))
        await asyncio.sleep(0.05)
        started = time.monotonic()
        await step()
        await asyncio.wait_for(waiter, 5.0)
        assert time.monotonic() - started < 2.0
    started = time.monotonic()
    await a.changed(0.3)  # nothing changes: returns at the timeout (or earlier: a poll)
    assert time.monotonic() - started < 0.3 + 1.0


async def test_groups_are_separate(backend: Backend) -> None:
    """Two replica sets on one store share nothing: same task names, separate grants."""
    a = await backend.joined("a")
    other = backend.make()
    await other.join(backend.group + "-other", "a", now_ns, timeout=5)
    assert_grant(await a.acquire("t"), "t")
    assert_grant(await other.acquire("t"), "t")
    assert await other.members() == {"a"}


@pytest.mark.parametrize("kind", ["etcd", "redis"])
@pytest.mark.parametrize("how", ["refused", "silent"])
async def test_an_unreachable_store_at_join(kind: str, how: str) -> None:
    """join() against a closed or silent port raises ReplicaError naming the endpoint, within
    the bound, and leaves nothing open."""
    with black_hole() if how == "silent" else closed_port() as port:
        endpoint = f"127.0.0.1:{port}"
        handle: Etcd | Redis = (
            Etcd(endpoint, ttl="1s") if kind == "etcd" else Redis(f"redis://{endpoint}/0")
        )
        before = len(asyncio.all_tasks())
        started = time.monotonic()
        with pytest.raises(ReplicaError, match=endpoint) as caught:
            await handle.join("set", "a", now_ns, timeout=0.5)
        took = time.monotonic() - started
        assert took < 0.5 + 1.0, took
        assert "cannot be reached" in str(caught.value)
        assert len(asyncio.all_tasks()) == before
        with pytest.raises(ReplicaError, match="before join"):
            await handle.renew()
        await handle.close()


async def test_an_unusable_local_directory_at_join(tmp_path: Path) -> None:
    """Local on a path it cannot create raises ReplicaError naming the path."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    handle = Local(blocker / "sub")
    with pytest.raises(ReplicaError, match=str(blocker)):
        await handle.join("set", "a", now_ns, timeout=0.5)


async def test_an_unreachable_memory_store_at_join() -> None:
    """The in-memory coordinator cut off its store refuses join with ReplicaError."""
    handle = MemoryCoordinator(MemoryStore(), ttl="1s")
    handle.reachable = False
    with pytest.raises(ReplicaError, match="memory"):
        await handle.join("set", "a", now_ns, timeout=0.5)


async def test_the_renewal_returns_the_send_instant(
    etcd_server: EtcdServer, redis_server: RedisServer
) -> None:
    """renew() returns the clock reading taken before the request went out."""
    for handle in (Etcd(etcd_server.endpoint, ttl="2s"), Redis(redis_server.endpoint)):
        readings: list[int] = []

        def clock(readings: list[int] = readings) -> int:
            readings.append(time.time_ns())
            return readings[-1]

        await handle.join("send-instant", "a", clock, timeout=5)
        before = len(readings)
        sent = await handle.renew()
        assert readings[before:] == [sent]  # one reading, before the request
        await handle.leave()
        await handle.close()


@pytest_asyncio.fixture(params=["etcd", "redis"])
async def networked(request: pytest.FixtureRequest) -> AsyncIterator[Backend]:
    """The coordinators on a real server."""
    made = build(request.param, request)
    try:
        yield made
    finally:
        await made.close_all()


async def test_changed_returns_when_a_dead_member_s_lease_ends(networked: Backend) -> None:
    """A member that dies publishes nothing: changed() still returns once its lease has
    ended in the store, and members() no longer lists it."""
    a = await networked.joined("a", ttl="5s")  # outlives the wait without renewing
    b = await networked.joined("b")
    assert_grant(await b.acquire("t"), "t")
    sent = await b.renew()  # b's last renewal: it "dies" here
    await a.renew()
    assert await a.members() == {"a", "b"}
    calls = 0
    while True:  # early returns are allowed (the protocol's), a late one is not
        await a.changed(5.0)
        calls += 1
        if "b" not in await a.members():
            break
        assert calls < 20
    returned = now_ns()
    assert returned >= sent + b.ttl_ns - b.guard_ns
    assert returned <= sent + b.ttl_ns + (networked.expiry_slack_s + 0.5) * 1e9
    await a.renew()
    assert_grant(await a.acquire("t"), "t")
