"""Replicas (SPEC §14) on virtual time: placement="one" with the in-memory coordinator.

Every rule is checked exactly: which replica starts which slot, with which fence,
and what each one counts.
"""

from __future__ import annotations

import asyncio
import random
from collections import Counter
from typing import Any

import pytest

from gridtick import ConfigurationError, Cycle, ReplicaError, Scheduler
from gridtick._replica.placement import place
from gridtick.replicas import Coordinator, Grant
from gridtick.testing import MemoryCoordinator, MemoryStore, VirtualTime

MS = 1_000_000
S = 1_000_000_000
P = 100 * MS  # the "one" tasks' period


class Recorder:
    """A structlog-like logger that keeps every event (per scheduler)."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def bind(self, **fields: Any) -> Recorder:
        return self

    def _log(self, event: str, **fields: Any) -> None:
        self.events.append({"event": event, **fields})

    info = warning = error = debug = _log

    def of(self, event: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == event]


class Replica:
    """One replica: a scheduler on the shared virtual time, its handle and its starts."""

    def __init__(
        self,
        vt: VirtualTime,
        store: MemoryStore,
        starts: list[tuple[str, int, str, int | None]],
        tag: str,
        tasks: int = 1,
        *,
        ttl: object = "1s",
        each: bool = False,
        extra: str | None = None,
        busy_ns: int = 0,
        **options: Any,
    ) -> None:
        self.tag = tag
        self.coordinator = MemoryCoordinator(store, ttl=ttl)
        self.log = Recorder()
        options.setdefault("align", True)
        options.setdefault("log_window", None)
        options.setdefault("replica_id", tag)
        self.sched = vt.scheduler(
            replicas=self.coordinator, name="svc", logger=self.log, **options
        )
        # one task: "poll4", which "a" owns among a, b, c and d (see test_placement_is_known)
        names = ["poll4"] if tasks == 1 else [f"dev{i}" for i in range(tasks)]
        names += [extra] if extra else []
        self.in_flight: set[str] = set()
        for name in names:

            def body(cycle: Cycle, name: str = name) -> None:
                starts.append((name, (cycle.nominal_ns) // P, tag, cycle.fence))

            async def busy(cycle: Cycle, name: str = name) -> None:  # runs for busy_ns
                starts.append((name, (cycle.nominal_ns) // P, tag, cycle.fence))
                self.in_flight.add(name)
                await vt.sleep(busy_ns)
                self.in_flight.discard(name)

            fn = busy if busy_ns else body
            self.sched.add_cyclic(fn, period_ns=P, name=name, placement="one")
        self.each_runs = 0
        if each:

            def every() -> None:
                self.each_runs += 1

            self.sched.add_cyclic(every, period_ns=P, name="every")
        self.run: asyncio.Task[None] | None = None

    async def start(self, vt: VirtualTime) -> None:
        self.run = asyncio.get_running_loop().create_task(self.sched.run())
        await vt.settle()

    async def stop(self, vt: VirtualTime) -> None:
        self.sched.stop()
        assert self.run is not None
        while not self.run.done():
            await vt.advance(MS)
        await self.run

    @property
    def member(self) -> str:
        stats = self.sched.replica_stats()
        assert stats is not None
        return stats.replica


def slots_of(starts: list[tuple[str, int, str, int | None]], task: str, tag: str) -> list[int]:
    return [slot for name, slot, who, _ in starts if name == task and who == tag]


def assert_once_per_slot(starts: list[tuple[str, int, str, int | None]]) -> None:
    counts = Counter((name, slot) for name, slot, _, _ in starts)
    doubles = {key: n for key, n in counts.items() if n > 1}
    assert not doubles


@pytest.fixture
def vt() -> VirtualTime:
    return VirtualTime(start_ns=10 * S)


# -- placement ---------------------------------------------------------------------------


def test_placement_balances_300_tasks_over_3_members_and_a_join_moves_few() -> None:
    """300 tasks over 3 members: max/min owned <= 1.25; a 4th member moves <= 1.5/4 of them."""
    tasks = [f"device-{i}" for i in range(300)]
    rng = random.Random(7)
    for _ in range(20):
        members = [f"host{rng.randrange(10)}:{rng.randrange(99999)}:{rng.randrange(16**6):06x}"]
        members += [f"host{rng.randrange(10)}:{rng.randrange(99999)}:{i:06x}" for i in range(3)]
        three = place(members[:3], tasks)
        owned = Counter(three.values())
        assert len(owned) == 3 and max(owned.values()) / min(owned.values()) <= 1.25
        four = place(members, tasks)
        moved = sum(three[t] != four[t] for t in tasks)
        assert moved <= 1.5 * len(tasks) / 4
        assert place(reversed(members), reversed(tasks)) == four  # order-free


def test_placement_is_known() -> None:
    """The placement these tests rely on: "a" owns "poll4" among a, b (c, d)."""
    from gridtick._replica.placement import digest_of

    member = f"a#{digest_of(['poll4'])}"
    assert place([member, member.replace("a", "b", 1)], ["poll4"])["poll4"] == member
    others = [member.replace("a", x, 1) for x in "bcd"]
    assert place([member, *others], ["poll4"])["poll4"] == member


def test_memory_coordinator_is_a_coordinator() -> None:
    """The in-memory coordinator implements the documented Coordinator protocol."""
    assert isinstance(MemoryCoordinator(MemoryStore()), Coordinator)
    assert Grant("t", 3, 0).after_slot is None


# -- one start per slot ------------------------------------------------------------------


@pytest.mark.asyncio
async def test_one_replica_runs_each_slot_and_the_other_counts_standby(vt: VirtualTime) -> None:
    """Two replicas, one "one" task: the first owner runs every slot, the other stands by."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", each=True)
    b = Replica(vt, store, starts, "b", each=True)
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S)
    assert slots_of(starts, "poll4", "a") == list(range(101, 111))
    assert slots_of(starts, "poll4", "b") == []
    assert {fence for *_, fence in starts} == {1}
    stats_a, stats_b = a.sched.stats(), b.sched.stats()
    assert (stats_a["poll4"].owner, stats_b["poll4"].owner) == (True, False)
    assert stats_b["poll4"].standby_slots == 10 and stats_b["poll4"].cycles == 0
    assert stats_a["poll4"].standby_slots == 0
    assert stats_a["every"].owner is None and a.each_runs == b.each_runs == 10
    await a.stop(vt)
    await b.stop(vt)


@pytest.mark.asyncio
async def test_clean_stop_hands_over_at_the_next_slot(vt: VirtualTime) -> None:
    """An owner's clean stop releases after its last run; the other starts the next slot."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    b = Replica(vt, store, starts, "b")
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S + P // 2)
    await a.stop(vt)
    await vt.advance(S)
    last_a = slots_of(starts, "poll4", "a")[-1]
    first_b = slots_of(starts, "poll4", "b")[0]
    assert first_b == last_a + 1
    assert_once_per_slot(starts)
    (released,) = a.log.of("task_released")
    assert released["reason"] == "stop" and released["last_slot"] == last_a
    (acquired,) = b.log.of("task_acquired")
    assert acquired["first_slot"] == first_b and acquired["handover_slots"] == 0
    assert acquired["fence"] == 2 and {f for n, s, w, f in starts if w == "b"} == {2}
    assert b.sched.stats()["poll4"].handover_slots == 0
    assert b.sched.stats()["poll4"].standby_slots == last_a - 100
    await b.stop(vt)


@pytest.mark.asyncio
async def test_crashed_owner_moves_at_its_lease_end(vt: VirtualTime) -> None:
    """A dead owner's task starts on another replica at the first slot after its lease."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    b = Replica(vt, store, starts, "b")
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S + P // 2)
    valid_until = a.sched.replica_stats().lease_valid_until_ns  # type: ignore[union-attr]
    store.kill(a.member)  # its calls fail from now on; its lease runs out in the store
    await vt.advance(3 * S)
    slots_a, slots_b = slots_of(starts, "poll4", "a"), slots_of(starts, "poll4", "b")
    assert slots_a[-1] * P < valid_until <= (slots_a[-1] + 1) * P  # ran up to its lease
    first_b = -(-valid_until // P)  # the first slot at or after the lease's end
    assert slots_b[0] == first_b and slots_b == list(range(first_b, slots_b[-1] + 1))
    assert_once_per_slot(starts)
    (acquired,) = b.log.of("task_acquired")
    assert acquired["fence"] == 2 and acquired["handover_slots"] == 0
    (lost,) = a.log.of("replica_lease_lost")
    assert lost["tasks"] == ["poll4"] and lost["valid_until_ns"] == valid_until
    assert a.sched.stats()["poll4"].owner is False
    a.run.cancel()  # type: ignore[union-attr]
    await b.stop(vt)


@pytest.mark.asyncio
async def test_frozen_owner_starts_nothing_its_lease_no_longer_covers(vt: VirtualTime) -> None:
    """A replica frozen past its lease (a long stall) resumes without starting a slot."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    frozen = {"done": False}

    async def stall(cycle: Cycle) -> None:
        if cycle.nominal_ns // P == 103 and not frozen["done"]:
            frozen["done"] = True
            vt.consume(3 * S)  # the whole process stops: no wake, no renewal

    a.sched.add_cyclic(stall, period_ns=P, name="stall")  # "each"
    await a.start(vt)
    await vt.advance(S)  # the stall moved the clock 3 s past this
    await vt.advance(S)
    valid_until = a.log.of("replica_lease_lost")[0]["valid_until_ns"]
    ran = slots_of(starts, "poll4", "a")
    assert max(s for s in ran if s * P < valid_until) == 103  # the slot of the stall
    after = [s for s in ran if s > 103]
    resumed = after[0]
    assert resumed * P > 10 * S + 3 * S + 3 * P  # not before it re-joined and re-acquired
    fences = [f for name, slot, who, f in starts if slot > 103]
    assert set(fences) == {2}
    assert_once_per_slot(starts)
    await a.stop(vt)


@pytest.mark.asyncio
async def test_unreachable_store_stops_one_tasks_at_the_lease_end_each_tasks_go_on(
    vt: VirtualTime,
) -> None:
    """Cut off from the store: "one" tasks stop when the lease ends, "each" ones run on."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", tasks=3, each=True)
    await a.start(vt)
    await vt.advance(S + P // 2)
    a.coordinator.reachable = False
    valid_until = a.sched.replica_stats().lease_valid_until_ns  # type: ignore[union-attr]
    each_before = a.each_runs
    await vt.advance(2 * S)
    for name in ("dev0", "dev1", "dev2"):
        assert max(slots_of(starts, name, "a")) == (valid_until - 1) // P
    assert a.each_runs == each_before + 20
    (lost,) = a.log.of("replica_lease_lost")
    assert sorted(lost["tasks"]) == ["dev0", "dev1", "dev2"]
    released = a.log.of("task_released")
    assert {r["reason"] for r in released} == {"lease_lost"} and len(released) == 3
    stats = a.sched.replica_stats()
    assert stats is not None and stats.owned == () and stats.lease_lost == 1
    assert stats.errors > 0
    a.coordinator.reachable = True  # back: it joins again and takes new grants
    await vt.advance(2 * S)
    assert {f for n, s, w, f in starts if s * P > 10 * S + 4 * S} == {2}
    assert len(a.log.of("replica_joined")) == 2
    assert_once_per_slot(starts)
    await a.stop(vt)


@pytest.mark.asyncio
async def test_join_and_leave_rebalance_at_exact_slots(vt: VirtualTime) -> None:
    """A join moves tasks to the newcomer at the slot after their last; a leave moves back."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", tasks=30)
    await a.start(vt)
    await vt.advance(S + P // 2)
    b = Replica(vt, store, starts, "b", tasks=30)
    await b.start(vt)
    await vt.advance(S)
    moved = {e["task"]: e for e in a.log.of("task_released")}
    assert 8 <= len(moved) <= 22
    assert {e["reason"] for e in moved.values()} == {"rebalance"}
    first_of_b = (b.sched.epoch_ns + P) // P  # its grid's first slot (one period after)
    for event in b.log.of("task_acquired"):
        last = moved[event["task"]]["last_slot"]
        assert event["first_slot"] == max(last + 1, first_of_b)
        assert event["handover_slots"] == event["first_slot"] - last - 1
        assert event["fence"] == 2
    assert set(moved) == {e["task"] for e in b.log.of("task_acquired")}
    owned_a = a.sched.replica_stats().owned  # type: ignore[union-attr]
    owned_b = b.sched.replica_stats().owned  # type: ignore[union-attr]
    assert sorted(owned_a + owned_b) == sorted(f"dev{i}" for i in range(30))
    assert not set(owned_a) & set(owned_b)
    await b.stop(vt)
    await vt.advance(S)
    assert sorted(a.sched.replica_stats().owned) == sorted(  # type: ignore[union-attr]
        f"dev{i}" for i in range(30)
    )
    back = {e["task"]: e for e in a.log.of("task_acquired") if e["fence"] == 3}
    released_b = {e["task"]: e for e in b.log.of("task_released")}
    assert set(back) == set(released_b)
    for task, event in back.items():
        assert event["first_slot"] == released_b[task]["last_slot"] + 1
        assert event["handover_slots"] == 0
    assert_once_per_slot(starts)
    for i in range(30):  # every slot ran exactly once but the handovers counted by b
        ran = sorted(s for n, s, w, f in starts if n == f"dev{i}")
        handover = sum(
            e["handover_slots"] for e in b.log.of("task_acquired") if e["task"] == f"dev{i}"
        )
        assert len(ran) + handover == ran[-1] - 100
        assert b.sched.stats()[f"dev{i}"].handover_slots == handover
    await a.stop(vt)


@pytest.mark.asyncio
async def test_fence_strictly_increases_across_owners(vt: VirtualTime) -> None:
    """Every handover gives a higher fence, and each run carries its grant's fence."""
    store, starts = MemoryStore(vt), []
    replicas = []
    for tag in "abcd":
        replica = Replica(vt, store, starts, tag)
        replicas.append(replica)
        await replica.start(vt)
        await vt.advance(S // 2)
    for replica in replicas[:-1]:
        await replica.stop(vt)
        await vt.advance(S // 2)
    runs = sorted((slot, fence, who) for name, slot, who, fence in starts)
    owners = [(fence, who) for fence, who in dict.fromkeys((f, w) for _, f, w in runs)]
    fences = [fence for fence, _ in owners]
    assert fences == sorted(fences) and len(set(fences)) == len(fences) >= 2
    assert all(fence == store.fence("svc", "poll4") for fence, _ in owners[-1:])
    assert_once_per_slot(starts)
    await replicas[-1].stop(vt)


@pytest.mark.asyncio
async def test_live_added_one_task_is_placed_and_runs_once(vt: VirtualTime) -> None:
    """A "one" task added to running replicas is placed and starts on one of them."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    b = Replica(vt, store, starts, "b")
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S // 2)
    for replica in (a, b):

        def late(cycle: Cycle, tag: str = replica.tag) -> None:
            starts.append(("late", cycle.nominal_ns // P, tag, cycle.fence))

        replica.sched.add_cyclic(late, period_ns=P, name="late", placement="one")
    await vt.advance(S)
    ran = sorted(s for n, s, w, f in starts if n == "late")
    assert ran == list(range(ran[0], ran[0] + len(ran))) and len(ran) >= 8
    assert_once_per_slot(starts)
    await a.stop(vt)
    await b.stop(vt)


@pytest.mark.asyncio
async def test_cycle_window_carries_slots_fence_and_standby(vt: VirtualTime) -> None:
    """A "one" task's cycle_window names the slots started and standby; "each" has none."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", each=True, log_window=1)
    b = Replica(vt, store, starts, "b", each=True, log_window=1)
    await a.start(vt)
    await b.start(vt)
    await vt.advance(2 * S + P // 2)
    await a.stop(vt)
    await vt.advance(S)
    await b.stop(vt)
    windows_a = [w for w in a.log.of("cycle_window") if w["task"] == "poll4"]
    windows_b = [w for w in b.log.of("cycle_window") if w["task"] == "poll4"]
    started_a = [
        s for w in windows_a for first, last in w["slots"] for s in range(first, last + 1)
    ]
    assert started_a == slots_of(starts, "poll4", "a")
    started_b = [
        s for w in windows_b for first, last in w["slots"] for s in range(first, last + 1)
    ]
    assert started_b == slots_of(starts, "poll4", "b")
    assert sum(w["standby"] for w in windows_b) == b.sched.stats()["poll4"].standby_slots > 0
    assert {w["fence"] for w in windows_a} == {1}
    for window in a.log.of("cycle_window"):
        if window["task"] == "every":
            assert "slots" not in window and "fence" not in window and "standby" not in window


@pytest.mark.asyncio
async def test_cycle_events_carry_the_fence(vt: VirtualTime) -> None:
    """With log_cycles, a "one" task's cycle events carry its fence; "each" ones do not."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", each=True, log_cycles=True)
    await a.start(vt)
    await vt.advance(S // 2)
    await a.stop(vt)
    cycles = a.log.of("cycle")
    assert {c["fence"] for c in cycles if c["task"] == "poll4"} == {1}
    assert all("fence" not in c for c in cycles if c["task"] == "every")


@pytest.mark.asyncio
async def test_replica_set_mismatch_is_logged(vt: VirtualTime) -> None:
    """Two replicas of one name with different "one" task sets log replica_set_mismatch."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    b = Replica(vt, store, starts, "b", extra="other")
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S)
    (event,) = b.log.of("replica_set_mismatch")
    assert event["other_task_sets"] == [a.member] and event["replica_set"] == "svc"
    assert a.log.of("replica_set_mismatch")[0]["other_task_sets"] == [b.member]
    assert_once_per_slot(starts)
    assert len(slots_of(starts, "other", "b")) == 10  # its own task still runs
    await a.stop(vt)
    await b.stop(vt)


# -- bad input ---------------------------------------------------------------------------


def test_placement_one_needs_replicas(vt: VirtualTime) -> None:
    """placement="one" without replicas= is refused, naming the rule; nothing registered."""
    sched = vt.scheduler()
    with pytest.raises(ConfigurationError, match=r'placement="one"` needs a scheduler with'):
        sched.add_cyclic(lambda: None, period="1s", placement="one")
    assert sched.task_names == []


def test_unknown_placement_is_refused(vt: VirtualTime) -> None:
    """An unknown placement names the value and the two allowed ones."""
    sched = vt.scheduler(replicas=MemoryCoordinator(MemoryStore(vt)), align=True)
    with pytest.raises(ConfigurationError, match=r"`placement` must be \"each\" or \"one\""):
        sched.add_cyclic(lambda: None, period="1s", placement="all")
    assert sched.task_names == []


def test_cross_host_coordinator_needs_the_realtime_timebase(vt: VirtualTime) -> None:
    """A coordinator across hosts is refused on the monotonic timebase."""
    coordinator = MemoryCoordinator(MemoryStore(vt), requires_realtime=True)
    with pytest.raises(ConfigurationError, match=r'needs timebase="realtime"'):
        vt.scheduler(replicas=coordinator, align=True)
    vt.scheduler(replicas=coordinator, timebase="realtime")


def test_replicas_need_a_shared_grid(vt: VirtualTime, tmp_path: Any) -> None:
    """Local (or any coordinator) without align=True or the realtime timebase is refused."""
    from gridtick.replicas import Local

    with pytest.raises(ConfigurationError, match=r"needs a grid the replicas share"):
        vt.scheduler(replicas=Local(tmp_path))
    vt.scheduler(replicas=Local(tmp_path), align=True)


def test_not_a_coordinator_is_refused(vt: VirtualTime) -> None:
    """Anything but a Coordinator as replicas= is a clear error."""
    with pytest.raises(ConfigurationError, match=r"`replicas` must be a coordinator"):
        vt.scheduler(replicas="localhost:2379", align=True)


def test_ttl_must_be_above_the_period_plus_guard(vt: VirtualTime) -> None:
    """A "one" task whose period reaches the lease's ttl (minus guard) is refused."""
    coordinator = MemoryCoordinator(MemoryStore(vt), ttl="1s", guard_ns=MS)
    sched = vt.scheduler(replicas=coordinator, align=True)
    with pytest.raises(ConfigurationError, match=r"ttl_ns=1000000000 for period_ns=999000000"):
        sched.add_cyclic(lambda: None, period_ns=S - MS, placement="one")
    assert sched.task_names == []
    sched.add_cyclic(lambda: None, period_ns=S - 2 * MS, placement="one")
    sched.add_cyclic(lambda: None, period="2s", name="each")  # "each" tasks: no lease


@pytest.mark.asyncio
async def test_unreachable_store_at_start_raises_and_holds_nothing(vt: VirtualTime) -> None:
    """A coordinator unreachable at start: ReplicaError naming the endpoint, nothing held."""
    store = MemoryStore(vt)
    coordinator = MemoryCoordinator(store)
    coordinator.reachable = False
    sched = vt.scheduler(replicas=coordinator, align=True, replica_timeout=0.5)
    sched.add_cyclic(lambda: None, period="100ms", placement="one")
    with pytest.raises(ReplicaError, match=coordinator.endpoint):
        await sched.run()
    assert sched.state.value == "created"
    assert store.members("svc") == frozenset() and store.holder("svc", "<lambda>") is None


@pytest.mark.asyncio
async def test_a_hanging_store_at_start_times_out(vt: VirtualTime) -> None:
    """A store that never answers: ReplicaError after replica_timeout, nothing joined."""

    class Hanging(MemoryCoordinator):
        async def join(self, *args: Any, **kwargs: Any) -> None:
            await asyncio.Event().wait()

    sched = vt.scheduler(replicas=Hanging(MemoryStore(vt)), align=True, replica_timeout=0.05)
    with pytest.raises(ReplicaError, match=r"no answer within 0.05 s"):
        await sched.run()


def test_replica_timeout_must_be_positive(vt: VirtualTime) -> None:
    """replica_timeout must be a positive number of seconds."""
    for bad in (0, -1, float("nan"), "5s", True):
        with pytest.raises(ConfigurationError, match=r"`replica_timeout` must be a positive"):
            vt.scheduler(
                replicas=MemoryCoordinator(MemoryStore(vt)), align=True, replica_timeout=bad
            )


def test_without_replicas_there_are_no_replica_stats(vt: VirtualTime) -> None:
    """replica_stats() is None without replicas= and TaskStats.owner None."""
    sched: Scheduler = vt.scheduler()
    assert sched.replica_stats() is None


@pytest.mark.asyncio
async def test_rescheduled_one_task_runs_once_per_slot_of_its_new_lattice(
    vt: VirtualTime,
) -> None:
    """A re-timed "one" task keeps its grant and runs each slot of its new lattice once."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a")
    b = Replica(vt, store, starts, "b")
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S + P // 2)
    for replica in (a, b):
        replica.sched.reschedule("poll4", period_ns=2 * P)
    await vt.advance(S)
    nominals = sorted(slot * P for name, slot, who, _ in starts if name == "poll4")
    before = [n for n in nominals if n <= 11 * S]
    after = [n for n in nominals if n > 11 * S + P // 2]
    assert before == [n * P for n in range(101, 111)]
    assert after == list(range(112 * P, 120 * P + 1, 2 * P))  # every 200 ms, once
    assert {f for n, s, w, f in starts} == {1} and {w for *_, w, _ in starts} == {"a"}
    await a.stop(vt)
    await b.stop(vt)


@pytest.mark.asyncio
async def test_a_moved_task_is_released_after_its_run_in_flight(vt: VirtualTime) -> None:
    """A rebalance releases a task whose run is in flight only once that run is done."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", tasks=30, busy_ns=P // 2)
    await a.start(vt)
    await vt.advance(S + P // 4)  # a's runs of slot 110 are in flight
    assert len(a.in_flight) == 30
    b = Replica(vt, store, starts, "b", tasks=30, busy_ns=P // 2)
    released_at: dict[str, tuple[int, bool]] = {}
    release = a.coordinator.release

    async def watched(task: str, last_slot: int | None) -> None:
        released_at[task] = (vt.clock.now_ns(), task in a.in_flight)
        await release(task, last_slot)

    a.coordinator.release = watched  # type: ignore[method-assign]
    await b.start(vt)
    await vt.advance(S)
    assert len(released_at) >= 8
    assert not any(in_flight for _, in_flight in released_at.values())
    assert all(at >= 11 * S + P // 2 for at, _ in released_at.values())  # after the runs
    assert_once_per_slot(starts)
    await a.stop(vt)
    await b.stop(vt)


@pytest.mark.asyncio
async def test_a_new_owner_stalled_before_its_first_run_keeps_its_grid(vt: VirtualTime) -> None:
    """A new owner whose loop stalled before its first run: no skip, no shifted nominal."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", ttl=0)
    b = Replica(vt, store, starts, "b", ttl=0, log_cycles=True)
    await a.start(vt)
    await b.start(vt)
    await vt.advance(S + P // 2)
    a.run.cancel()  # type: ignore[union-attr]
    store.kill(a.member)  # its locks die with it: b is granted the task at once
    await vt.settle()
    assert b.sched.replica_stats().owned == ("poll4",)  # type: ignore[union-attr]
    vt.consume(4 * P)  # then b's loop stalls: its first run comes after a skip-realign
    await vt.advance(S)
    last_a, ran_b = slots_of(starts, "poll4", "a")[-1], slots_of(starts, "poll4", "b")
    assert last_a == 110 and ran_b == list(range(114, 125))
    runs = [c for c in b.log.of("cycle") if c["task"] == "poll4"]
    assert [c["nominal_ns"] // P for c in runs] == ran_b  # the grid of the slots it ran
    assert {c["skipped"] for c in runs} == {0} and min(c["lateness_ns"] for c in runs) >= 0
    (acquired,) = b.log.of("task_acquired")
    assert acquired["first_slot"] == 114 and acquired["handover_slots"] == 3  # 111-113
    stats = b.sched.stats()["poll4"]
    assert stats.skipped_slots == 0 and stats.handover_slots == 3
    assert stats.standby_slots + stats.handover_slots + stats.cycles == 124 - 100
    await b.stop(vt)


@pytest.mark.asyncio
async def test_a_task_taken_back_after_a_stall_keeps_its_grid(vt: VirtualTime) -> None:
    """A task that comes back after a clean release, its first run after a stall: the
    telemetry moves on by the slots run elsewhere, nothing is reported as skipped."""
    store, starts = MemoryStore(vt), []
    b = Replica(vt, store, starts, "b", log_cycles=True)
    await b.start(vt)
    await vt.advance(S // 2)
    a = Replica(vt, store, starts, "a")  # "a" is placed the task: b gives it up
    await a.start(vt)
    await vt.advance(S // 2)
    await a.stop(vt)  # a releases after its last run; b is granted the task back at once
    await vt.settle()
    vt.consume(4 * P)  # b's loop stalls before its first run of the new grant
    await vt.advance(S)
    assert slots_of(starts, "poll4", "a") == list(range(106, 111))
    ran_b = slots_of(starts, "poll4", "b")
    assert ran_b == [*range(101, 106), *range(114, 125)]
    runs = [c for c in b.log.of("cycle") if c["task"] == "poll4"]
    assert [c["nominal_ns"] // P for c in runs] == ran_b
    assert [c["slot"] for c in runs] == [s - 101 for s in ran_b]  # on its own grid
    assert {c["skipped"] for c in runs} == {0}
    acquired = b.log.of("task_acquired")[-1]
    assert acquired["first_slot"] == 114 and acquired["handover_slots"] == 3  # 111-113
    stats = b.sched.stats()["poll4"]
    assert (stats.skipped_slots, stats.handover_slots, stats.standby_slots) == (0, 3, 5)
    await b.stop(vt)


@pytest.mark.asyncio
async def test_a_release_in_progress_when_the_lease_runs_out_is_logged_once(
    vt: VirtualTime,
) -> None:
    """A rebalance release still waiting on the store when the lease runs out logs only
    the lease_lost release: no second task_released without a fence."""
    store, starts = MemoryStore(vt), []
    a = Replica(vt, store, starts, "a", tasks=30)
    await a.start(vt)
    await vt.advance(S + P // 4)
    answer = asyncio.Event()
    release = a.coordinator.release
    waiting: list[str] = []

    async def slow(task: str, last_slot: int | None) -> None:  # the store does not answer
        waiting.append(task)
        await answer.wait()
        await release(task, last_slot)

    a.coordinator.release = slow  # type: ignore[method-assign]
    b = Replica(vt, store, starts, "b", tasks=30)
    await b.start(vt)
    await vt.advance(P)
    assert len(waiting) == 1  # a's first rebalance release hangs
    a.coordinator.reachable = False
    await vt.advance(2 * S)  # a's lease runs out: every task it held is released, lost
    answer.set()
    await vt.advance(S)
    released = a.log.of("task_released")
    assert all(type(r["fence"]) is int for r in released)
    assert len({(r["task"], r["fence"]) for r in released}) == len(released)
    assert [r["reason"] for r in released if r["task"] == waiting[0]] == ["lease_lost"]
    a.coordinator.reachable = True
    await a.stop(vt)
    await b.stop(vt)
