"""A replica member in a process of its own, for the fault tests.

``python owner_child.py KIND ENDPOINT GROUP TASK TTL``: joins as ``child``, acquires TASK,
prints ``acquired <fence> <send_ns>``, then renews four times per ttl, printing
``renewed <send_ns>`` after each confirmed renewal, until it is killed.
"""

from __future__ import annotations

import asyncio
import sys
import time

from gridtick import replicas
from gridtick.replicas import Coordinator


def coordinator(kind: str, endpoint: str, ttl: str) -> Coordinator:
    if kind == "etcd":
        return replicas.Etcd(endpoint, ttl=ttl, prefix="test/")
    if kind == "redis":
        return replicas.Redis(endpoint, ttl=ttl, prefix="test:")
    return replicas.Local(endpoint)


async def main(kind: str, endpoint: str, group: str, task: str, ttl: str) -> None:
    member = coordinator(kind, endpoint, ttl)
    await member.join(group, "child", time.time_ns, timeout=10)
    sent = await member.renew()
    grant = await member.acquire(task)
    assert grant is not None, "the task was not free"
    print(f"acquired {grant.fence} {sent}", flush=True)
    period = member.ttl_ns / 4e9 if member.ttl_ns else 0.05
    while True:
        await asyncio.sleep(period)
        sent = await member.renew()
        print(f"renewed {sent}", flush=True)


if __name__ == "__main__":
    asyncio.run(main(*sys.argv[1:6]))
