"""The networked coordinators on uvloop (the loop gridtick.run picks when installed)."""

from __future__ import annotations

import asyncio

import pytest
import uvloop

from gridtick.replicas import Grant

from .backends import etcd_backend, redis_backend

pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("kind", ["etcd", "redis"])
def test_the_networked_coordinators_on_uvloop(kind: str, request: pytest.FixtureRequest) -> None:
    """Etcd's gRPC client and Redis's client work on uvloop too: join, exclusive acquire,
    a release handing its last slot on, changed() on a leave, members."""
    endpoint = request.getfixturevalue(f"{kind}_server").endpoint
    made = etcd_backend(endpoint) if kind == "etcd" else redis_backend(endpoint)

    async def scenario() -> None:
        try:
            a = await made.joined("a")
            b = await made.joined("b")
            first = await a.acquire("t")
            assert isinstance(first, Grant)
            assert await b.acquire("t") is None
            await a.release("t", 5)
            second = await b.acquire("t")
            assert isinstance(second, Grant)
            assert second.after_slot == 5 and second.fence > first.fence
            await a.members()
            waiter = asyncio.ensure_future(a.changed(10.0))
            await asyncio.sleep(0.05)
            await b.leave()
            await asyncio.wait_for(waiter, 5.0)
            assert await a.members() == {"a"}
        finally:
            await made.close_all()

    uvloop.run(scenario())
