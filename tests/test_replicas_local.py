"""gridtick.replicas.Local: kernel file locks on one host, with real processes and faults."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from gridtick import ReplicaError
from gridtick.replicas import Coordinator, Local
from helpers import read_until

CHILD = Path(__file__).with_name("replica_children.py")
PERIOD_MS = 20


def spawn(path: Path, out: Path, tasks: int = 1) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), str(path), str(out), str(PERIOD_MS), str(tasks)],
        stdout=subprocess.PIPE,
    )
    read_until(proc, r"running \S+", timeout=30)
    return proc


def starts(out: Path) -> list[tuple[str, int, int, int]]:
    rows = []
    for line in out.read_text().splitlines():
        task, slot, fence, pid = line.split()
        rows.append((task, int(slot), int(fence), int(pid)))
    return rows


def wait_for(condition, timeout: float = 20.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.02)


def owner_pid(out: Path, task: str = "dev0") -> int:
    return [row for row in starts(out) if row[0] == task][-1][3]


@pytest.fixture
def procs() -> list[subprocess.Popen[bytes]]:
    running: list[subprocess.Popen[bytes]] = []
    yield running
    for proc in running:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()


def handover(out: Path, old: int, task: str = "dev0") -> tuple[int, int, int]:
    """The old owner's last slot, the next start's slot and its fence."""
    rows = [row for row in starts(out) if row[0] == task]
    last_old = max(slot for _, slot, _, pid in rows if pid == old)
    first_new, fence = min((s, f) for _, s, f, pid in rows if pid != old and s > last_old)
    return last_old, first_new, fence


def test_sigkill_of_the_owner_moves_its_task_within_a_few_slots(
    tmp_path: Path, procs: list[subprocess.Popen[bytes]]
) -> None:
    """SIGKILL the owner: the other process starts the task a few 20 ms slots later."""
    out = tmp_path / "starts.txt"
    a = spawn(tmp_path / "set", out)
    procs.append(a)
    b = spawn(tmp_path / "set", out)
    procs.append(b)
    gaps = []
    for _ in range(2):
        wait_for(lambda: len(starts(out)) > 20)
        owner = owner_pid(out)
        victim = next(p for p in procs if p.pid == owner and p.poll() is None)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        wait_for(lambda victim=victim: owner_pid(out) != victim.pid)
        last, first, fence = handover(out, victim.pid)
        gaps.append(first - last - 1)
        assert fence > max(f for _, _, f, pid in starts(out) if pid == victim.pid)
        procs.append(spawn(tmp_path / "set", out))  # a worker restarted after the kill
    counts = Counter((task, slot) for task, slot, _, _ in starts(out))
    assert max(counts.values()) == 1  # no slot started twice
    assert max(gaps) <= 10, gaps  # target <= 2 at 20 ms; generous under a loaded host
    print(f"handover slots after SIGKILL at {PERIOD_MS} ms: {gaps}")


def test_clean_stop_hands_over_at_the_next_slot(
    tmp_path: Path, procs: list[subprocess.Popen[bytes]]
) -> None:
    """SIGTERM the owner: it releases after its last run; the other takes the next slot."""
    out = tmp_path / "starts.txt"
    procs.append(spawn(tmp_path / "set", out, tasks=4))
    procs.append(spawn(tmp_path / "set", out, tasks=4))
    wait_for(lambda: len(starts(out)) > 40)
    owner = owner_pid(out)
    victim = next(p for p in procs if p.pid == owner)
    victim.send_signal(signal.SIGTERM)
    assert victim.wait(timeout=20) == 0
    wait_for(lambda: owner_pid(out) != victim.pid)
    last, first, _ = handover(out, victim.pid)
    assert first - last - 1 <= 3, (last, first)  # exactly the next slot unless loaded
    counts = Counter((task, slot) for task, slot, _, _ in starts(out))
    assert max(counts.values()) == 1


@pytest.mark.asyncio
async def test_local_locks_exclude_within_a_process_and_keep_fences(tmp_path: Path) -> None:
    """Two Local members in one process exclude each other; fences and releases persist."""
    a, b = Local(tmp_path), Local(tmp_path)
    assert isinstance(a, Coordinator) and a.ttl_ns == 0 and a.guard_ns == 0
    await a.join("svc", "a", time.monotonic_ns, timeout=1)
    await b.join("svc", "b", time.monotonic_ns, timeout=1)
    assert await a.members() == await b.members() == frozenset({"a", "b"})
    grant = await a.acquire("t/1")  # any task name: files are percent-encoded
    assert grant is not None and grant.fence == 1 and grant.after_slot is None
    assert await b.acquire("t/1") is None
    await a.release("t/1", 41)
    again = await b.acquire("t/1")
    assert again is not None and again.fence == 2 and again.after_slot == 41
    await b.leave()  # no release record: the next grant starts afresh
    assert await a.members() == frozenset({"a"})
    third = await a.acquire("t/1")
    assert third is not None and third.fence == 3 and third.after_slot is None
    await a.close()
    c = Local(tmp_path)
    await c.join("svc", "c", time.monotonic_ns, timeout=1)
    fourth = await c.acquire("t/1")
    assert fourth is not None and fourth.fence == 4
    await c.close()


@pytest.mark.asyncio
async def test_local_sees_a_killed_member_gone(tmp_path: Path) -> None:
    """A member whose process was killed is not live any more (its lock died with it)."""
    code = (
        "import asyncio, sys, time\n"
        "from gridtick.replicas import Local\n"
        "async def main():\n"
        f"    local = Local({str(tmp_path)!r})\n"
        "    await local.join('svc', 'child', time.monotonic_ns, timeout=1)\n"
        "    await local.acquire('t')\n"
        "    print('joined', flush=True)\n"
        "    await asyncio.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    try:
        read_until(proc, "joined", timeout=30)
        local = Local(tmp_path)
        await local.join("svc", "me", time.monotonic_ns, timeout=1)
        assert await local.members() == frozenset({"me", "child"})
        assert await local.acquire("t") is None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        died_ns = time.monotonic_ns()
        assert await local.members() == frozenset({"me"})
        assert not (tmp_path / "svc" / "members" / "child").exists()
        grant = await local.acquire("t")
        # no release record: its first slot is one whose nominal time comes after the death
        assert grant is not None and grant.fence == 2 and grant.after_slot is None
        assert died_ns <= grant.not_before_ns <= time.monotonic_ns()
        await local.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()


@pytest.mark.asyncio
async def test_local_that_cannot_create_its_directory_fails_at_start(tmp_path: Path) -> None:
    """A path that cannot be created: ReplicaError naming it at start, nothing running."""
    import gridtick

    blocker = tmp_path / "file"
    blocker.write_text("")
    sched = gridtick.Scheduler(replicas=Local(blocker / "sub"), align=True)
    sched.add_cyclic(lambda: None, period="100ms", placement="one")
    with pytest.raises(ReplicaError, match=str(blocker / "sub")):
        await sched.run()
    assert sched.state.value == "created"
    assert not asyncio.all_tasks() - {asyncio.current_task()}


def test_local_default_path_is_per_user() -> None:
    """Local() keeps its files in the user's runtime directory or a per-user temp one."""
    path = Local().path
    assert path.name in ("gridtick", f"gridtick-{os.getuid()}")


@pytest.mark.asyncio
async def test_a_worker_process_is_a_replica_through_its_build_function(tmp_path: Path) -> None:
    """A Worker's scheduler (built with replicas=) and the parent's share one slot each."""
    import gridtick
    from helpers import NullLogger

    out = tmp_path / "starts.txt"
    kwargs = {"path": str(tmp_path / "set"), "out": str(out)}
    sched = gridtick.Scheduler(
        name="svc", replicas=Local(tmp_path / "set"), align=True, log_window=None
    )
    sink = out.open("a", buffering=1)
    period = 20_000_000

    def poll(cycle: gridtick.Cycle) -> None:
        sink.write(f"{cycle.nominal_ns // period} {cycle.fence} {os.getpid()}\n")

    sched.add_cyclic(poll, period_ns=period, name="poll", placement="one")
    worker = gridtick.Worker("worker_targets:replica", kwargs=kwargs, logger=NullLogger())
    async with sched:
        async with worker:
            await asyncio.sleep(1.0)
            stats = sched.replica_stats()
            assert stats is not None and len(stats.members) == 2  # the worker joined
            streamed = worker.stats()["poll"]  # the child's replica fields stream back
            assert streamed.owner is not None and streamed.owner != sched.stats()["poll"].owner
            assert streamed.standby_slots + streamed.cycles > 0
        await asyncio.sleep(0.5)  # the worker stopped cleanly: the parent has the task
    sink.close()
    rows = [tuple(map(int, line.split())) for line in out.read_text().splitlines()]
    counts = Counter(slot for slot, _, _ in rows)
    assert max(counts.values()) == 1
    assert rows[-1][2] == os.getpid() and len(rows) > 40


def test_a_stopped_owner_keeps_its_tasks_and_nothing_starts_twice(
    tmp_path: Path, procs: list[subprocess.Popen[bytes]]
) -> None:
    """SIGSTOP the owner: its locks stay held, nobody else starts its slots; SIGCONT resumes."""
    out = tmp_path / "starts.txt"
    procs.append(spawn(tmp_path / "set", out))
    procs.append(spawn(tmp_path / "set", out))
    wait_for(lambda: len(starts(out)) > 20)
    owner = owner_pid(out)
    victim = next(p for p in procs if p.pid == owner)
    victim.send_signal(signal.SIGSTOP)
    before = len(starts(out))
    time.sleep(0.5)
    frozen = len(starts(out))
    victim.send_signal(signal.SIGCONT)
    wait_for(lambda: len(starts(out)) > frozen + 10)
    assert frozen - before <= 1  # at most a run that was being written
    assert {pid for _, _, _, pid in starts(out)[before - 1 :]} == {owner}
    counts = Counter((task, slot) for task, slot, _, _ in starts(out))
    assert max(counts.values()) == 1
