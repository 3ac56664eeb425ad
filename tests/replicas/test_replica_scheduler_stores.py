"""Scheduler(replicas=Etcd/Redis) across real processes: a killed replica's "one" tasks move
to the survivor within ttl + one period (plus the store's expiry granularity), each slot
starts at most once, and fences increase at every move."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from .servers import EtcdServer, RedisServer

pytestmark = pytest.mark.realtime

CHILD = Path(__file__).with_name("scheduler_child.py")
PERIOD_S = 0.1
TTL_S = 1.0
TASKS = 4
SLACK_S = {"etcd": 0.75, "redis": 0.25}  # etcd revokes expired leases every 500 ms


def read_starts(out: bytes) -> list[tuple[str, int, int, str]]:
    starts = []
    for line in out.decode().splitlines():
        word, task, nominal_ns, fence, member = line.split()
        assert word == "start", line
        starts.append((task, round(int(nominal_ns) / (PERIOD_S * 1e9)), int(fence), member))
    return starts


@pytest.mark.parametrize("kind", ["etcd", "redis"])
def test_a_killed_replica_s_tasks_move_without_a_double_start(
    kind: str, request: pytest.FixtureRequest
) -> None:
    """SIGKILL of one of two replicas: no slot of a "one" task starts twice, every move of a
    task raises its fence, and the dead replica's tasks start again on the survivor within
    ttl + one period (+ the store's expiry granularity)."""
    server: EtcdServer | RedisServer = request.getfixturevalue(f"{kind}_server")
    group = f"sched-{kind}-{time.monotonic_ns()}"

    def spawn(member: str, duration: float) -> subprocess.Popen[bytes]:
        args = [kind, server.endpoint, group, member, str(TASKS), f"{PERIOD_S}s", f"{TTL_S}s"]
        return subprocess.Popen(
            [sys.executable, str(CHILD), *args, str(duration)], stdout=subprocess.PIPE
        )

    survivor = spawn("survivor", 60.0)
    victim = spawn("victim", 60.0)
    try:
        assert victim.stdout is not None
        first = victim.stdout.readline()  # blocks until the victim starts a task it owns
        assert first.startswith(b"start"), first
        time.sleep(1.0)
        victim.send_signal(signal.SIGKILL)
        killed_slot = int(time.time() / PERIOD_S)
        victim_out = first + victim.communicate(timeout=10)[0]
        time.sleep(TTL_S + 2.0)
        survivor.send_signal(signal.SIGTERM)
        survivor_out, _ = survivor.communicate(timeout=30)
    finally:
        for proc in (survivor, victim):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    starts = read_starts(victim_out) + read_starts(survivor_out)
    by_slot: dict[tuple[str, int], list[str]] = defaultdict(list)
    for task, slot, _, member in starts:
        by_slot[(task, slot)].append(member)
    doubles = {key: who for key, who in by_slot.items() if len(who) > 1}
    assert not doubles, doubles
    victim_tasks = {task for task, _, _, member in starts if member == "victim"}
    assert victim_tasks, "the victim owned nothing: the tasks were not spread"
    for task in sorted({s[0] for s in starts}):
        runs = sorted((slot, fence, member) for t, slot, fence, member in starts if t == task)
        for (_, fence_a, member_a), (_, fence_b, member_b) in itertools.pairwise(runs):
            if member_a != member_b:
                assert fence_b > fence_a, (task, fence_a, fence_b)
            else:
                assert fence_b >= fence_a
    bound = int((TTL_S + PERIOD_S + SLACK_S[kind]) / PERIOD_S) + 1
    moved = {}
    for task in victim_tasks:
        after = [slot for t, slot, _, m in starts if t == task and m == "survivor"]
        after = [slot for slot in after if slot >= killed_slot]
        assert after, f"{task} never moved to the survivor"
        moved[task] = min(after) - killed_slot
    print(f"{kind}: slots from the kill to the survivor's first start: {moved}")
    assert max(moved.values()) <= bound, (moved, bound)


@pytest.mark.asyncio
async def test_a_hundred_one_tasks_join_on_etcd_at_a_two_second_ttl(
    etcd_server: EtcdServer,
) -> None:
    """100 "one" tasks on etcd at ttl 2 s: the first round's acquisitions (one write each)
    renew the lease between them and are not bounded as a whole: the join succeeds."""
    import asyncio

    import structlog

    import gridtick
    from gridtick import replicas

    sched = gridtick.Scheduler(
        name=f"hundred-{time.monotonic_ns()}",
        timebase="realtime",
        replicas=replicas.Etcd(etcd_server.endpoint, ttl="2s", prefix="test/"),
        replica_timeout=0.5,  # each call's bound: well above a write, far below the join
        logger=structlog.wrap_logger(structlog.ReturnLogger()),
        log_window=None,
    )
    for i in range(100):
        sched.add_cyclic(lambda: None, period="100ms", name=f"t{i}", placement="one")
    began = time.monotonic()
    async with sched:
        joined = time.monotonic() - began
        at_start = sched.replica_stats()
        assert at_start is not None and len(at_start.owned) == 100
        # renewed while joining: every ttl / 3 (0.67 s) and a call
        assert at_start.renewals >= max(1, int(joined / 0.8))
        await asyncio.sleep(0.5)
        stats = sched.replica_stats()
        assert stats is not None and len(stats.owned) == 100 and stats.lease_lost == 0
        ran = sched.stats()
    print(f"etcd: 100 tasks joined in {joined:.2f} s ({at_start.renewals} renewals)")
    assert all(s.cycles >= 1 for s in ran.values())
