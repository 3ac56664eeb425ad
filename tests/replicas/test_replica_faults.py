"""Faults with real processes and real servers: a killed owner, a paused store, a restarted
store. The Etcd and Redis coordinators must keep the lease rule through each."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import time
from pathlib import Path

import pytest

from gridtick import ReplicaError
from gridtick.replicas import Coordinator, Etcd, Grant, Local, Redis

from .backends import eventually, now_ns
from .servers import EtcdServer, RedisServer, Server

pytestmark = [pytest.mark.asyncio, pytest.mark.realtime]

CHILD = Path(__file__).with_name("owner_child.py")
SLACK_S = {"etcd": 1.25, "redis": 0.5, "local": 0.5}  # etcd revokes expired leases every 0.5 s
HANDOVERS: dict[str, float] = {}


def make(kind: str, endpoint: str, ttl: str) -> Etcd | Redis | Local:
    if kind == "local":
        return Local(endpoint)
    if kind == "etcd":
        return Etcd(endpoint, ttl=ttl, prefix="test/")
    return Redis(endpoint, ttl=ttl, prefix="test:")


def server_of(kind: str, request: pytest.FixtureRequest) -> EtcdServer | RedisServer:
    server: EtcdServer | RedisServer = request.getfixturevalue(f"{kind}_server")
    return server


async def read_line(stream: asyncio.StreamReader, prefix: str, within: float) -> list[str]:
    line = (await asyncio.wait_for(stream.readline(), within)).decode()
    assert line.startswith(prefix), repr(line)
    return line.split()


async def renew_until_ok(member: Coordinator, within: float) -> int:
    """Renew, retrying while the store is coming back; the send instant of the first success."""
    deadline = time.monotonic() + within
    while True:
        try:
            return await member.renew()
        except ReplicaError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


@pytest.mark.parametrize("kind", ["local", "etcd", "redis"])
async def test_a_killed_owner_s_task_moves_after_its_ttl(
    kind: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """SIGKILL of the owner's process: its grant expires after ttl (Local: at once, the lock
    dies with it) and another member acquires it with a higher fence, starting after the
    dead owner's lease."""
    endpoint = str(tmp_path) if kind == "local" else server_of(kind, request).endpoint
    group = f"kill-{kind}-{time.monotonic_ns()}"
    ttl_s = 0.0 if kind == "local" else 1.0
    child = await asyncio.create_subprocess_exec(
        sys.executable,
        str(CHILD),
        kind,
        endpoint,
        group,
        "t",
        f"{ttl_s}s",
        stdout=asyncio.subprocess.PIPE,
    )
    survivor = make(kind, endpoint, f"{ttl_s}s")
    try:
        assert child.stdout is not None
        _, fence, _ = await read_line(child.stdout, "acquired", 20)
        await survivor.join(group, "survivor", now_ns, timeout=5)
        await survivor.renew()
        assert await survivor.acquire("t") is None
        assert await survivor.members() == {"child", "survivor"}
        _, sent = await read_line(child.stdout, "renewed", 5)  # kill right after a renewal
        child.send_signal(signal.SIGKILL)
        killed, killed_ns = time.monotonic(), now_ns()
        await child.wait()

        async def take() -> Grant | None:
            await survivor.renew()
            return await survivor.acquire("t")

        grant, taken = await eventually(take, within=ttl_s + 5, every=0.01)
        handover = taken - killed
        HANDOVERS[kind] = handover
        print(f"{kind}: handover {handover * 1000:.0f} ms after SIGKILL (ttl {ttl_s} s)")
        assert grant.fence > int(fence)
        assert grant.after_slot is None
        if survivor.ttl_ns:
            assert grant.not_before_ns >= int(sent) + survivor.ttl_ns - survivor.guard_ns
            assert grant.not_before_ns >= killed_ns
        else:
            # the dead owner started nothing after the lock was found free
            assert killed_ns <= grant.not_before_ns <= now_ns()
        assert handover <= ttl_s + SLACK_S[kind], handover
        assert await survivor.members() == {"survivor"}
    finally:
        if child.returncode is None:
            child.kill()
            await child.wait()
        await survivor.close()


@pytest.mark.parametrize("kind", ["etcd", "redis"])
async def test_a_store_paused_past_the_ttl(kind: str, fresh_server: object) -> None:
    """SIGSTOP of the store: the renewal fails within its bound (ReplicaError); once the
    store resumes past the ttl, the lease is gone and another member takes the task."""
    server: Server = fresh_server(kind)  # type: ignore[operator]
    owner = make(kind, server.endpoint, "1s")
    other = make(kind, server.endpoint, "1s")
    try:
        await owner.join("paused", "owner", now_ns, timeout=5)
        await owner.renew()
        old = await owner.acquire("t")
        assert old is not None
        server.pause()
        started = time.monotonic()
        with pytest.raises(ReplicaError, match=r"no answer|failed"):
            await owner.renew()
        assert time.monotonic() - started < 0.5 + 0.5  # the call bound is ttl / 2
        await asyncio.sleep(1.5)  # past the ttl, the store still paused
        server.resume()
        with pytest.raises(ReplicaError, match="expired"):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:  # the first calls may meet the old connection
                try:
                    await owner.renew()
                except ReplicaError as error:
                    if "expired" in str(error):
                        raise
                await asyncio.sleep(0.1)
        await other.join("paused", "other", now_ns, timeout=5)

        async def take() -> Grant | None:
            await other.renew()
            return await other.acquire("t")

        grant, _ = await eventually(take, within=3)
        assert grant.fence > old.fence
        assert await other.members() == {"other"}
    finally:
        server.resume()
        await owner.close()
        await other.close()


@pytest.mark.parametrize("kind", ["etcd", "redis"])
async def test_a_restarted_store_keeps_the_grants(kind: str, fresh_server: object) -> None:
    """A store restarted within the ttl keeps the member's lease and grants: the renewal
    succeeds again once it is back, fences still increase, changed() keeps working."""
    server: Server = fresh_server(kind)  # type: ignore[operator]
    owner = make(kind, server.endpoint, "4s")
    other = make(kind, server.endpoint, "4s")
    try:
        await owner.join("restart", "owner", now_ns, timeout=5)
        await other.join("restart", "other", now_ns, timeout=5)
        old = await owner.acquire("t")
        assert old is not None
        await owner.members()
        server.restart()
        await renew_until_ok(owner, within=3)
        await renew_until_ok(other, within=3)
        assert await other.acquire("t") is None
        assert await owner.members() == {"owner", "other"}
        await owner.changed(0.2)  # a watch broken by the restart is set up again
        await owner.release("t", 9)
        grant = await other.acquire("t")
        assert grant is not None
        assert grant.fence > old.fence
        assert grant.after_slot == 9
    finally:
        await owner.close()
        await other.close()


@pytest.mark.parametrize("kind", ["etcd", "redis"])
async def test_changed_does_not_spin_while_the_store_is_down(
    kind: str, fresh_server: object
) -> None:
    """With the store stopped, changed() fails (ReplicaError) only once its timeout has passed,
    so a background loop around it does not spin; it works again once the store is back."""
    server: Server = fresh_server(kind)  # type: ignore[operator]
    member = make(kind, server.endpoint, "4s")
    try:
        await member.join("down", "m", now_ns, timeout=5)
        await member.members()
        server.stop()
        took = []
        for _ in range(5):
            started = time.monotonic()
            with contextlib.suppress(ReplicaError):
                await member.changed(0.5)
            took.append(time.monotonic() - started)
        # the calls that notice the lost connection may return early, not the later ones
        assert min(took[2:]) >= 0.4, took
        server.start()
        await renew_until_ok(member, within=3)
        for _ in range(2):  # the first call sets the watch or subscription up again
            with contextlib.suppress(ReplicaError):
                await member.changed(0.2)
        await member.changed(0.2)
        assert await member.members() == {"m"}
    finally:
        await member.close()


async def test_etcd_takes_over_a_member_at_its_published_validity(
    etcd_server: EtcdServer,
) -> None:
    """Etcd: a member that stops renewing is taken over by another at its published
    validity + guard, before etcd's own expiry (its lease is whole seconds: 2 s for a
    1.5 s ttl), and its grant starts no earlier; its next renewal fails."""
    group = f"takeover-{time.monotonic_ns()}"
    a = Etcd(etcd_server.endpoint, ttl="1.5s", prefix="test/")
    b = Etcd(etcd_server.endpoint, ttl="1.5s", prefix="test/")
    try:
        await a.join(group, "a", now_ns, timeout=5)
        await b.join(group, "b", now_ns, timeout=5)
        assert await a.acquire("t") is not None
        sent = await a.renew()  # a "dies" here: it renews no more
        valid_until = sent + a.ttl_ns - a.guard_ns
        assert a.ttl_ns == 1_500_000_000 and await b.members() == {"a", "b"}

        async def gone() -> frozenset[str] | None:
            await b.renew()
            members = await b.members()
            return members if "a" not in members else None

        _, _ = await eventually(gone, within=5, every=0.01)
        freed = now_ns()
        assert valid_until + a.guard_ns <= freed < sent + 2_000_000_000  # before etcd's expiry
        grant = await b.acquire("t")
        assert grant is not None and grant.not_before_ns >= valid_until + a.guard_ns
        with pytest.raises(ReplicaError):
            await a.renew()
        print(f"etcd: taken over {(freed - valid_until) / 1e6:.0f} ms after the validity")
    finally:
        await a.close()
        await b.close()
