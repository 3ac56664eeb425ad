"""The coordinators the replica tests run against, built the same way for every test:
``Backend.make()`` gives one member's handle, ``Backend.unreachable()`` one whose store
cannot be reached."""

from __future__ import annotations

import asyncio
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gridtick.replicas import Coordinator, Etcd, Local, Redis
from gridtick.testing import MemoryCoordinator, MemoryStore

TTL = "1s"
TTL_NS = 1_000_000_000
GUARD_NS = 1_000_000
JOIN_S = 5.0


def now_ns() -> int:
    """The clock every member in these tests shares (one host: CLOCK_REALTIME)."""
    return time.time_ns()


@dataclass
class Backend:
    """One kind of coordinator: how to build a member's handle on one shared store."""

    kind: str
    make_one: Callable[..., Any]
    endpoint: str
    expiry_slack_s: float
    """How late after ttl the store may free an expired lease's grants (etcd revokes
    expired leases in a loop every 500 ms)."""
    ttl_ns: int = TTL_NS
    guard_ns: int = GUARD_NS
    realtime: bool = True
    group: str = field(default_factory=lambda: f"set-{uuid.uuid4().hex[:8]}")
    handles: list[Any] = field(default_factory=list)

    def make(self, **options: Any) -> Coordinator:
        handle = self.make_one(**options)
        self.handles.append(handle)
        return handle  # type: ignore[no-any-return]

    async def joined(self, member: str, **options: Any) -> Coordinator:
        handle = self.make(**options)
        await handle.join(self.group, member, now_ns, timeout=JOIN_S)
        return handle

    async def close_all(self) -> None:
        for handle in self.handles:
            try:
                await handle.close()
            except Exception as error:  # pragma: no cover - shown if a close ever fails
                raise AssertionError(f"{self.kind} close() raised {error!r}") from error


def memory_backend() -> Backend:
    store = MemoryStore()
    return Backend(
        "memory",
        lambda ttl=TTL: MemoryCoordinator(store, ttl=ttl, guard_ns=GUARD_NS),
        f"memory:{id(store):x}",
        0.0,
        realtime=False,
    )


def local_backend(path: Path) -> Backend:
    return Backend(
        "local", lambda: Local(path), str(path), 0.0, ttl_ns=0, guard_ns=0, realtime=False
    )


def etcd_backend(endpoint: str) -> Backend:
    return Backend("etcd", lambda ttl=TTL: Etcd(endpoint, ttl=ttl, prefix="test/"), endpoint, 0.75)


def redis_backend(url: str) -> Backend:
    return Backend("redis", lambda ttl=TTL: Redis(url, ttl=ttl, prefix="test:"), url, 0.0)


@contextmanager
def black_hole() -> Iterator[int]:
    """A loopback port whose connections are accepted by the kernel and never answered."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(16)
        port: int = listener.getsockname()[1]
        yield port


@contextmanager
def closed_port() -> Iterator[int]:
    """A loopback port nothing listens on (connections are refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    yield port


async def eventually(
    call: Callable[[], Any], *, within: float, every: float = 0.02
) -> tuple[Any, float]:
    """Await ``call()`` until it returns something not ``None``; (that, the instant)."""
    deadline = time.monotonic() + within
    while True:
        result = await call()
        if result is not None:
            return result, time.monotonic()
        if time.monotonic() > deadline:
            raise AssertionError(f"still None after {within} s")
        await asyncio.sleep(every)
