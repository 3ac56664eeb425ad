"""Property tests: random task sets drive the real dispatcher on virtual time.

Every example builds a fresh scheduler on a fresh ``VirtualTime`` and event loop,
runs it, and checks the dispatcher's accounts against what the bodies observed.
The grid point a run served is computed independently: a dispatch pass is one
event-loop callback, every run of a pass is served against the pass's ``now``
(the instant the pass's first body entered: nothing else moves virtual time
inside a pass), and the served point is the last ``epoch + O + k·P <= now``.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import timedelta
from fractions import Fraction
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gridtick
from gridtick import CycleRecord, GridtickError
from gridtick.testing import VirtualTime
from helpers import NullLogger

MS = 1_000_000
BASES = (MS, MS // 2)
OFFSET_UNIT = 250_000  # offsets on a 250 µs lattice keep the master tick >= 250 µs
FUZZ = settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


class Boom(Exception):
    """A task body failing on purpose."""


# ---------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class Behaviour:
    """What one run does: consume (sync, blocks the loop), then await, then maybe raise."""

    consume_ns: int = 0
    sleep_ns: int | None = None  # None: never suspends (async bodies only)
    fail: bool = False


@dataclass(frozen=True)
class TaskSpec:
    name: str
    period_ns: int
    offset_ns: int
    group: str
    is_async: bool
    takes_cycle: bool
    behaviours: tuple[Behaviour, ...]


@dataclass
class Entry:
    """One observed run: when its body entered and left, and in which dispatch pass."""

    task: str
    enter_ns: int
    pass_now_ns: int
    exit_ns: int | None = None
    failed: bool = False
    cycle: gridtick.Cycle | None = None


@dataclass
class Observed:
    entries: dict[str, list[Entry]] = field(default_factory=lambda: defaultdict(list))
    records: dict[str, list[CycleRecord]] = field(default_factory=lambda: defaultdict(list))
    in_flight: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    max_in_flight: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    passes: dict[int, tuple[object, int]] = field(default_factory=dict)  # id -> (handle, now)
    stalls: list[tuple[int, int]] = field(default_factory=list)  # (from, to) virtual ns


_HANDLE_RUN = asyncio.events.Handle._run.__code__


def current_callback() -> object:
    """The event-loop callback (``asyncio.Handle``) the calling body runs in."""
    frame = sys._getframe(2)
    while frame is not None:
        if frame.f_code is _HANDLE_RUN:
            return frame.f_locals["self"]
        frame = frame.f_back
    raise AssertionError("a task body ran outside an event-loop callback")


def make_body(spec: TaskSpec, vt: VirtualTime, obs: Observed) -> Any:
    """A plain or async body (no argument or one Cycle) that logs every run."""

    def enter(cycle: gridtick.Cycle | None) -> tuple[Entry, Behaviour]:
        handle = current_callback()
        now = vt.now_ns()
        pass_now = obs.passes.setdefault(id(handle), (handle, now))[1]
        runs = obs.entries[spec.name]
        entry = Entry(spec.name, now, pass_now, cycle=cycle)
        behaviour = spec.behaviours[len(runs) % len(spec.behaviours)]
        runs.append(entry)
        obs.in_flight[spec.name] += 1
        obs.max_in_flight[spec.name] = max(obs.max_in_flight[spec.name], obs.in_flight[spec.name])
        return entry, behaviour

    def leave(entry: Entry, failed: bool) -> None:
        obs.in_flight[spec.name] -= 1
        entry.exit_ns, entry.failed = vt.now_ns(), failed

    def plain(cycle: gridtick.Cycle | None) -> None:
        entry, behaviour = enter(cycle)
        vt.consume(behaviour.consume_ns)
        leave(entry, behaviour.fail)
        if behaviour.fail:
            raise Boom(spec.name)

    async def coro(cycle: gridtick.Cycle | None) -> None:
        entry, behaviour = enter(cycle)
        try:
            vt.consume(behaviour.consume_ns)
            if behaviour.sleep_ns is not None:
                await vt.sleep(behaviour.sleep_ns)
        finally:
            leave(entry, behaviour.fail)
        if behaviour.fail:
            raise Boom(spec.name)

    impl = coro if spec.is_async else plain
    if spec.is_async:
        if spec.takes_cycle:

            async def body(cycle: gridtick.Cycle) -> None:
                await impl(cycle)
        else:

            async def body() -> None:  # type: ignore[misc]
                await impl(None)
    elif spec.takes_cycle:

        def body(cycle: gridtick.Cycle) -> None:  # type: ignore[misc]
            impl(cycle)
    else:

        def body() -> None:  # type: ignore[misc]
            impl(None)

    return body


@dataclass(frozen=True)
class Scenario:
    tasks: tuple[TaskSpec, ...]
    latencies: tuple[int, ...]  # per master tick, cycled; () = punctual
    plan: tuple[tuple[int, int], ...]  # (advance, stall) steps, in master ticks / ns
    duration_ticks: int


async def run_scenario(scenario: Scenario) -> tuple[gridtick.Scheduler, Observed]:
    """Run the scenario to its end on virtual time; the scheduler and what was observed."""
    vt = VirtualTime()
    obs = Observed()
    latencies = scenario.latencies

    def on_cycle(record: CycleRecord) -> None:
        obs.records[record.task].append(record)

    sched = vt.scheduler(on_cycle=on_cycle, logger=NullLogger(), log_window=None)
    for spec in scenario.tasks:
        sched.add_cyclic(
            make_body(spec, vt, obs),
            period_ns=spec.period_ns,
            offset_ns=spec.offset_ns,
            name=spec.name,
            group=spec.group,
        )
    base = sched.base_period_ns
    if latencies:
        vt.wake_latency_ns = lambda expiry: latencies[(expiry // base) % len(latencies)]
    run = asyncio.get_running_loop().create_task(
        sched.run(duration_ns=scenario.duration_ticks * base)
    )
    await vt.settle()
    for advance_ticks, stall_ns in scenario.plan:
        if run.done():
            break
        await vt.advance(advance_ticks * base)
        if stall_ns:
            start = vt.now_ns()
            vt.consume(stall_ns)  # the loop is blocked between two callbacks
            obs.stalls.append((start, vt.now_ns()))
    while not run.done():  # the rest of the duration, and runs in flight at stop
        await vt.advance(base)
    await run
    vt.close()
    return sched, obs


# ---------------------------------------------------------------------------- strategies


def durations(period_ns: int, *, allow_zero: bool = True) -> st.SearchStrategy[int]:
    """0 .. 3 P, with the interesting values (0, P/2, P, 2.5 P, 3 P) frequent."""
    specials = [period_ns // 2, period_ns, 5 * period_ns // 2, 3 * period_ns]
    if allow_zero:
        specials.append(0)
    return st.one_of(st.sampled_from(specials), st.integers(0 if allow_zero else 1, 3 * period_ns))


@st.composite
def behaviours(
    draw: st.DrawFn, period_ns: int, is_async: bool, *, quiet: bool, consume: bool
) -> Behaviour:
    if quiet:  # zero duration (an async one may still suspend for 0 ns)
        sleep = draw(st.sampled_from([None, 0])) if is_async else None
        return Behaviour(0, sleep, draw(st.booleans()))
    consume_ns = draw(st.one_of(st.just(0), durations(period_ns))) if consume else 0
    sleep = draw(st.one_of(st.none(), durations(period_ns))) if is_async else None
    return Behaviour(consume_ns, sleep, draw(st.integers(0, 4)) == 0)


@st.composite
def task_specs(
    draw: st.DrawFn,
    base: int,
    index: int,
    group: str,
    *,
    quiet: bool = False,
    is_async: bool | None = None,
    consume: bool = True,
) -> TaskSpec:
    period = draw(st.integers(1, 8)) * base
    offset = draw(st.integers(0, period // OFFSET_UNIT - 1)) * OFFSET_UNIT
    if is_async is None:
        is_async = draw(st.booleans())
    runs = draw(
        st.lists(
            behaviours(period, is_async, quiet=quiet, consume=consume), min_size=1, max_size=5
        )
    )
    return TaskSpec(f"t{index}", period, offset, group, is_async, draw(st.booleans()), tuple(runs))


@st.composite
def scenarios(
    draw: st.DrawFn, *, quiet: bool = False, punctual: bool = False, stalls: bool = True
) -> Scenario:
    base = draw(st.sampled_from(BASES))
    n = draw(st.integers(1, 6))
    group_names = draw(st.lists(st.sampled_from("abc"), min_size=n, max_size=n))
    tasks = tuple(draw(task_specs(base, i, group_names[i], quiet=quiet)) for i in range(n))
    latencies: tuple[int, ...] = ()
    if not punctual:
        latencies = tuple(
            draw(st.lists(st.one_of(st.just(0), st.integers(0, 2 * base)), min_size=1, max_size=6))
        )
    stall = st.one_of(st.just(0), st.integers(1, 4 * base)) if stalls else st.just(0)
    plan = tuple(draw(st.lists(st.tuples(st.integers(1, 6), stall), max_size=12)))
    return Scenario(tasks, latencies, plan, draw(st.integers(4, 60)))


def served_slot(spec: TaskSpec, epoch_ns: int, now_ns: int, end_ns: int) -> int:
    """k of the last grid point ``epoch + O + k·P <= min(now, end)``: no slot past the end."""
    return (min(now_ns, end_ns) - epoch_ns - spec.offset_ns) // spec.period_ns


def check_accounts(sched: gridtick.Scheduler, obs: Observed, scenario: Scenario) -> None:
    """(a) one run in flight, (b) slot accounting, (c) gap-free indices, lateness >= 0."""
    epoch = sched.epoch_ns
    assert epoch is not None
    stats = sched.stats()
    for spec in scenario.tasks:
        name, period = spec.name, spec.period_ns
        entries, records, st_ = obs.entries[name], obs.records[name], stats[name]
        # (a) never two runs of one task at once, and every run finished
        assert obs.max_in_flight[name] <= 1, name
        assert obs.in_flight[name] == 0, name
        # (c) one record per run, indices gap-free, faults included and flagged
        assert len(records) == len(entries) == st_.cycles
        assert [r.index for r in records] == list(range(len(entries)))
        assert [r.faulted for r in records] == [e.failed for e in entries]
        assert st_.faults == sum(e.failed for e in entries)
        if not entries:
            continue
        # the grid point each run served, from the pass it ran in
        end = epoch + scenario.duration_ticks * sched.base_period_ns
        ks = [served_slot(spec, epoch, e.pass_now_ns, end) for e in entries]
        assert ks[0] >= 1, "the epoch itself is never a slot"
        assert all(b > a for a, b in itertools.pairwise(ks)), f"{name} re-served {ks}"
        first_point = epoch + spec.offset_ns + ks[0] * period
        for i, (entry, record) in enumerate(zip(entries, records, strict=True)):
            assert record.start_ns == entry.enter_ns
            assert entry.exit_ns is not None and record.end_ns >= entry.exit_ns
            assert record.exec_ns == record.end_ns - record.start_ns
            assert record.overrun == (record.exec_ns > period)
            # skips are reported on the next dispatch, once
            expected_slot = 0 if i == 0 else ks[i - 1] - ks[0] + 1
            expected_skipped = 0 if i < 2 else ks[i - 1] - ks[i - 2] - 1
            assert (record.slot, record.skipped) == (expected_slot, expected_skipped), (name, i)
            assert record.nominal_ns == first_point + record.slot * period
            assert record.lateness_ns == record.start_ns - record.nominal_ns >= 0
            if entry.cycle is not None:
                cycle = entry.cycle
                assert (cycle.index, cycle.slot, cycle.nominal_ns, cycle.start_ns) == (
                    record.index,
                    record.slot,
                    record.nominal_ns,
                    record.start_ns,
                )
                assert (cycle.skipped, cycle.period_ns) == (record.skipped, period)
        # (b) every slot from the first served through the last served: run or skipped
        assert st_.cycles + st_.skipped_slots == ks[-1] - ks[0] + 1, (name, ks)
        assert st_.overruns == sum(r.overrun for r in records)
        assert st_.last_lateness_ns == records[-1].lateness_ns


# ---------------------------------------------------------------------------- dispatch properties


@FUZZ
@given(scenarios())
def test_random_task_sets_keep_exact_accounts(scenario: Scenario) -> None:
    """Random tasks, bodies, latencies and stalls: one run in flight, every slot accounted."""
    sched, obs = asyncio.run(run_scenario(scenario))
    check_accounts(sched, obs, scenario)


@settings(FUZZ, max_examples=60)
@given(scenarios(quiet=True, punctual=True))
def test_punctual_zero_duration_runs_are_never_late_except_after_a_stall(
    scenario: Scenario,
) -> None:
    """Zero latency, zero-duration bodies: lateness 0 but for a task's first run after a stall."""
    sched, obs = asyncio.run(run_scenario(scenario))
    check_accounts(sched, obs, scenario)
    for spec in scenario.tasks:
        records = obs.records[spec.name]
        excused = set()
        for _, stall_end in obs.stalls:
            after = [i for i, r in enumerate(records) if r.start_ns >= stall_end]
            if after:
                excused.add(after[0])
        late = {i for i, r in enumerate(records) if r.lateness_ns}
        assert late <= excused, (spec.name, [(r.start_ns, r.lateness_ns) for r in records])
        if not obs.stalls:
            assert sched.stats()[spec.name].skipped_slots == 0


@st.composite
def isolation_scenarios(draw: st.DrawFn) -> tuple[Scenario, frozenset[str]]:
    """Quiet groups (zero-duration bodies) next to noisy ones (long awaits, faults)."""
    base = draw(st.sampled_from(BASES))
    quiet_groups = frozenset(draw(st.sets(st.sampled_from("abc"), min_size=1, max_size=2)))
    noisy_groups = sorted(set("abc") - quiet_groups)
    n = draw(st.integers(2, 6))
    tasks = []
    for i in range(n):
        if i == 0:
            group, quiet = min(quiet_groups), True
        elif i == 1:
            group, quiet = noisy_groups[0], False
        else:
            group = draw(st.sampled_from(sorted(quiet_groups) + noisy_groups))
            quiet = group in quiet_groups
        # noisy tasks only await: a body that consumes blocks the one loop, for every group
        is_async = None if quiet else True
        tasks.append(
            draw(task_specs(base, i, group, quiet=quiet, is_async=is_async, consume=False))
        )
    plan = tuple(draw(st.lists(st.tuples(st.integers(1, 6), st.just(0)), max_size=8)))
    return Scenario(tuple(tasks), (), plan, draw(st.integers(4, 60))), quiet_groups


@settings(FUZZ, max_examples=60)
@given(isolation_scenarios())
def test_groups_are_never_delayed_by_another_groups_long_run(
    case: tuple[Scenario, frozenset[str]],
) -> None:
    """A group of zero-duration tasks keeps its exact grid whatever the other groups await."""
    scenario, quiet_groups = case
    sched, obs = asyncio.run(run_scenario(scenario))
    check_accounts(sched, obs, scenario)
    epoch = sched.epoch_ns
    assert epoch is not None
    duration = scenario.duration_ticks * sched.base_period_ns
    for spec in scenario.tasks:
        if spec.group not in quiet_groups:
            continue
        stats = sched.stats()[spec.name]
        records = obs.records[spec.name]
        assert stats.skipped_slots == 0
        assert {r.lateness_ns for r in records} <= {0}
        # every slot up to and including the one at epoch + duration is served
        expected = max(0, (duration - spec.offset_ns) // spec.period_ns)
        assert len(records) == expected
        assert [r.start_ns for r in records] == [
            epoch + spec.offset_ns + k * spec.period_ns for k in range(1, len(records) + 1)
        ]


# ---------------------------------------------------------------------------- registration

ARGUMENT_NAMES = ("fn", "period", "period_ns", "offset", "offset_ns", "name", "group", "trigger")
# Magnitudes stay below ~1e290: larger seconds overflow the float conversion
# (OverflowError, not a GridtickError; reported separately).
LIMIT = 10**30


async def _a0() -> None:
    pass


async def _a1(cycle: object) -> None:
    pass


async def _a2(a: object, b: object) -> None:
    pass


def _gen() -> Any:
    yield


async def _agen() -> Any:
    yield


class _Sync:
    def __call__(self) -> None:
        pass


class _Async:
    async def __call__(self, cycle: object) -> None:
        pass


class _TwoArgs:
    def __call__(self, a: object, b: object) -> None:
        pass


class _Method:
    def tick(self) -> None:
        pass


class _FileLike:
    def __init__(self, fd: object) -> None:
        self.fd = fd

    def fileno(self) -> object:
        if isinstance(self.fd, BaseException):
            raise self.fd
        return self.fd


COROUTINE_OBJECT = object()  # stands for a fresh coroutine object, `_a0()`

CALLABLES = [
    lambda: None,
    lambda c: None,
    lambda a, b: None,
    lambda a, b, c: None,
    lambda a, b=1: None,
    lambda *a: None,
    lambda *, k: None,
    lambda **kw: None,
    _a0,
    _a1,
    _a2,
    _gen,
    _agen,
    _Sync(),
    _Async(),
    _TwoArgs(),
    _Method().tick,
    functools.partial(_a2, 1),
    functools.partial(_a2, 1, 2),
    print,
    len,
    int,
    object,
    _Sync,
]

numbers_ = st.one_of(
    st.integers(-LIMIT, LIMIT),
    st.integers(-10, 10**10),
    st.floats(-1e30, 1e30),
    st.floats(-1e-6, 1e-6),
    st.sampled_from(
        [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 4e-10, 6e-10, 1e-9, 1.5e-9, 0.001]
    ),
    st.fractions(max_denominator=10**12).filter(lambda f: abs(f) < LIMIT),
    st.timedeltas(),
)
weird = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=5),
    st.sampled_from([object(), [], {}, b"1", 1j, "1ms", timedelta]),
    st.builds(object),
)
values = st.one_of(numbers_, weird)
callables = st.one_of(
    st.sampled_from(CALLABLES),
    st.just(COROUTINE_OBJECT),  # made in the test: an unused one would warn
    st.builds(_gen),
    values,
)
triggers = st.one_of(
    st.builds(gridtick.Trigger),
    st.integers(-3, 1000),
    st.builds(_FileLike, st.one_of(st.integers(-3, 100), values, st.builds(OSError))),
    values,
)


@st.composite
def registrations(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    kind = draw(st.sampled_from(["cyclic", "cyclic", "event"]))
    kwargs: dict[str, Any] = {"fn": draw(callables)}
    if kind == "event":
        kwargs["trigger"] = draw(triggers)
        keys = ("name", "group")
    else:
        keys = ("period", "period_ns", "offset", "offset_ns", "name", "group")
    plausible = {
        "period": st.one_of(st.integers(1, 5), st.floats(1e-6, 10.0), st.timedeltas()),
        "period_ns": st.integers(1, 10**10),
        "offset": st.one_of(st.just(0), st.floats(0, 1e-3)),
        "offset_ns": st.integers(0, 10**6),
        "name": st.text(min_size=1, max_size=4),
        "group": st.sampled_from(["a", "b"]),
    }
    for key in keys:
        choice = draw(st.integers(0, 3))
        if choice == 1:
            kwargs[key] = draw(plausible[key])
        elif choice == 2:
            kwargs[key] = draw(values)
    return kind, kwargs


def snapshot(sched: gridtick.Scheduler, trigger: gridtick.Trigger) -> tuple[Any, ...]:
    stats = sched.stats()
    return (
        sched.task_names,
        sched.base_period_ns,
        sched.state,
        repr(sched),
        {name: s.period_ns for name, s in stats.items()},
        repr(trigger),
    )


def expected_period_ns(kwargs: dict[str, Any]) -> int | None:
    """The period an accepted registration must have, where it is exactly known."""
    if kwargs.get("period_ns") is not None:
        return int(kwargs["period_ns"])
    period = kwargs.get("period")
    if isinstance(period, timedelta):
        return (period // timedelta(microseconds=1)) * 1000
    if isinstance(period, int):
        return period * 1_000_000_000
    if isinstance(period, float):
        return round(period * 1e9)
    return None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(registrations(), min_size=1, max_size=6))
def test_random_registrations_are_clean_errors_or_valid(
    calls: list[tuple[str, dict[str, Any]]],
) -> None:
    """Any arguments: a valid task, or a GridtickError naming the argument, state unchanged."""
    sched = gridtick.Scheduler(logger=NullLogger())
    trigger = gridtick.Trigger("existing")
    sched.add_cyclic(_a0, period_ns=3_000_000, name="existing")
    sched.add_event(lambda: None, trigger, name="existing_event")
    coroutines = []
    try:
        for kind, kwargs in calls:
            before = snapshot(sched, trigger)
            args = dict(kwargs)
            fn = args.pop("fn")
            if fn is COROUTINE_OBJECT:
                fn = _a0()
                coroutines.append(fn)
            try:
                if kind == "cyclic":
                    sched.add_cyclic(fn, **args)
                else:
                    sched.add_event(fn, args.pop("trigger"), **args)
            except GridtickError as exc:
                assert isinstance(exc, ValueError | TypeError), repr(exc)
                message = str(exc)
                assert any(f"`{arg}`" in message for arg in ARGUMENT_NAMES), message
                assert snapshot(sched, trigger) == before
            else:
                names = sched.task_names
                assert names[:-1] == before[0]
                stats = sched.stats()[names[-1]]
                if kind == "event":
                    assert stats.period_ns == 0
                    assert sched.base_period_ns == before[1]
                else:
                    assert stats.period_ns > 0
                    expected = expected_period_ns(kwargs)
                    if expected is not None:
                        assert stats.period_ns == expected
                    new_base = sched.base_period_ns
                    assert before[1] % new_base == 0 and stats.period_ns % new_base == 0
    finally:
        for coroutine in coroutines:
            coroutine.close()


def test_fraction_periods_are_accepted() -> None:
    """A Fraction of a second is a Real number of seconds: accepted, to the nanosecond."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(_a0, period=Fraction(1, 1000), name="t")
    assert sched.stats()["t"].period_ns == MS
