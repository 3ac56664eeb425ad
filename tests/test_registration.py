"""Registration: every bad input gets a clear error and leaves the scheduler unchanged."""

from __future__ import annotations

import functools
import math
from datetime import timedelta
from typing import Any

import pytest

import gridtick
from gridtick import ConfigurationError, GridtickError, SchedulerStateError, SignatureError


async def noop() -> None:
    pass


def snapshot(sched: gridtick.Scheduler) -> tuple[Any, ...]:
    return (sched.task_names, sched.base_period_ns, sched.state, repr(sched))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"period": 0}, r"^`period` must be positive \(got 0\)$"),
        ({"period": -0.001}, r"^`period` must be positive \(got -0\.001\)$"),
        ({"period": math.nan}, r"^`period` must be a finite number \(got nan\)$"),
        ({"period": math.inf}, r"^`period` must be a finite number \(got inf\)$"),
        ({"period": 1e-12}, r"^`period` must be at least 1 ns \(got 1e-12 s, sub-nanosecond\)$"),
        ({"period": "fast"}, r"^`period` must be a number with an optional unit"),
        ({"period": "2Ms"}, r"^`period` has an unknown unit 'Ms'"),
        ({"period": "-1ms"}, r"^`period` must be positive \(got '-1ms'\)$"),
        ({"period": "1.5ns"}, r"^`period` must be a whole number of nanoseconds"),
        ({"period": True}, r"^`period` must be seconds \(int or float\), a timedelta or text"),
        (
            {"period": timedelta(0)},
            r"^`period` must be positive \(got datetime\.timedelta\(0\)\)$",
        ),
        ({"period": 1e300}, r"^`period` must be at most 2\*\*63 - 1 ns \(got 1e\+300\)$"),
        ({"period": 10**400}, r"^`period` must be at most 2\*\*63 - 1 ns"),
        ({"period": -1e-12}, r"^`period` must be positive \(got -1e-12\)$"),
        ({"period_ns": 2**63}, r"^`period_ns` must be at most 2\*\*63 - 1 ns"),
        ({"period_ns": 0}, r"^`period_ns` must be positive \(got 0\)$"),
        ({"period_ns": 1.5}, r"^`period_ns` must be an int of nanoseconds \(got 1\.5\)$"),
        (
            {},
            r"^exactly one of `period` \(seconds\) or `period_ns` .* \(neither was given\)$",
        ),
        (
            {"period": 0.001, "period_ns": 1_000_000},
            r"^exactly one of `period` \(seconds\) or `period_ns` \(int ns\) is required \(both",
        ),
        (
            {"period_ns": 1000, "offset_ns": 1000},
            r"^`offset_ns` must be in \[0, period\) = \[0, 1000 ns\) \(got 1000\)$",
        ),
        ({"period_ns": 1000, "offset_ns": -1}, r"^`offset_ns` must not be negative \(got -1\)$"),
        (
            {"period": 0.001, "offset": 0.002},
            r"^`offset` must be in \[0, period\) = \[0, 1000000 ns\) \(got 0\.002\)$",
        ),
        (
            {"period_ns": 1000, "offset": 0, "offset_ns": 0},
            r"^give at most one of `offset` and `offset_ns`",
        ),
        ({"period_ns": 1000, "name": ""}, r"^`name` must be a non-empty str \(got ''\)$"),
        ({"period_ns": 1000, "group": 5}, r"^`group` must be a non-empty str or None \(got 5\)$"),
    ],
)
def test_bad_period_offset_name(kwargs: dict[str, Any], message: str) -> None:
    """Bad periods, offsets, names and groups raise ConfigurationError; nothing registered."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period_ns=2_000_000, name="existing")
    before = snapshot(sched)
    with pytest.raises(ConfigurationError, match=message) as info:
        sched.add_cyclic(noop, **kwargs)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, GridtickError)
    assert snapshot(sched) == before


def two_args(a: object, b: object) -> None:
    pass


def kw_only(*, cycle: object) -> None:
    pass


def gen() -> Any:
    yield 1


async def agen() -> Any:
    yield 1


@pytest.mark.parametrize(
    ("fn", "message"),
    [
        (42, r"^`fn` must be a function or coroutine function \(got 42\)$"),
        (two_args, r"^`fn` must take no argument or one gridtick\.Cycle \(got two_args\(a, b\)"),
        (kw_only, r"^`fn` must take no argument or one gridtick\.Cycle"),
        (gen, r"not a generator function"),
        (agen, r"not a generator function"),
    ],
)
def test_bad_callables(fn: Any, message: str) -> None:
    """Non-callables, generators and bodies needing two arguments raise SignatureError."""
    sched = gridtick.Scheduler()
    before = snapshot(sched)
    with pytest.raises(SignatureError, match=message) as info:
        sched.add_cyclic(fn, period_ns=1_000_000)
    assert isinstance(info.value, TypeError)
    assert snapshot(sched) == before


def test_coroutine_object_instead_of_function() -> None:
    """Passing ``f()`` instead of ``f`` is explained."""
    sched = gridtick.Scheduler()
    coro = noop()
    with pytest.raises(SignatureError, match=r"not a coroutine object .* without calling it"):
        sched.add_cyclic(coro, period_ns=1_000_000)
    coro.close()
    assert sched.task_names == []


def test_duplicate_name() -> None:
    """A second task with the same name is refused and the first one stays."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period_ns=1_000_000, name="t")
    with pytest.raises(ConfigurationError, match=r"^`name` must be unique .*'t' is already"):
        sched.add_cyclic(lambda: None, period_ns=5_000_000, name="t")
    assert sched.task_names == ["t"]
    assert sched.base_period_ns == 1_000_000


def test_cyclic_and_event_at_once() -> None:
    """The same function cannot be both cyclic and event-triggered."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period_ns=1_000_000, name="a")
    with pytest.raises(ConfigurationError, match=r"already registered as a cyclic task"):
        sched.add_event(noop, gridtick.Trigger(), name="b")
    assert sched.task_names == ["a"]


def test_fd_out_of_range() -> None:
    """A file descriptor beyond what the OS can have is refused at registration."""
    sched = gridtick.Scheduler()
    with pytest.raises(ConfigurationError, match=r"^`trigger` file descriptor must be in"):
        sched.add_event(noop, 10**30)
    assert sched.task_names == []


def test_exact_fractions() -> None:
    """A Fraction of a second converts exactly; 1/3 ms rounds to the nearest ns."""
    from fractions import Fraction

    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period=Fraction(1, 3000), name="a")
    assert sched.base_period_ns == 333_333


@pytest.mark.parametrize("trigger", [None, "fd", 1.5, True, object()])
def test_bad_trigger(trigger: object) -> None:
    """A trigger must be a Trigger, an int fd or have fileno()."""
    sched = gridtick.Scheduler()
    with pytest.raises(SignatureError, match=r"^`trigger` must be a gridtick\.Trigger"):
        sched.add_event(noop, trigger)
    assert sched.task_names == []


def test_period_with_units() -> None:
    """Text with a unit is exact: "1.5ms" is 1 500 000 ns, "250us" 250 000 ns, "0ms" is 0."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period="1.5ms", offset="500us", name="a")
    sched.add_cyclic(noop, period="250us", offset="0ms", name="b")
    stats = sched.stats()
    assert (stats["a"].period_ns, stats["b"].period_ns) == (1_500_000, 250_000)
    assert sched.base_period_ns == 250_000  # gcd(1.5 ms, 250 µs, 500 µs)


def test_accepted_forms() -> None:
    """Seconds, timedelta, ns, partials, callables and the decorator all register."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(noop, period=0.001, name="float")
    sched.add_cyclic(noop, period=1, name="int")
    sched.add_cyclic(noop, period=timedelta(milliseconds=2), offset=timedelta(microseconds=500))
    sched.add_cyclic(functools.partial(two_args, 1), period_ns=1_000_000, name="partial")

    class Body:
        async def __call__(self) -> None:
            pass

    sched.add_cyclic(Body(), period_ns=1_000_000, name="callable")

    @sched.cyclic(period_ns=4_000_000)
    def decorated(cycle: gridtick.Cycle) -> None:
        pass

    @sched.event(gridtick.Trigger())
    async def on_event() -> None:
        pass

    assert sched.task_names == [
        "float",
        "int",
        "noop",
        "partial",
        "callable",
        "decorated",
        "on_event",
    ]
    assert sched.base_period_ns == 500_000  # gcd of 1 ms, 1 s, 2 ms, 0.5 ms, 1 ms and 4 ms


@pytest.mark.asyncio
async def test_no_registration_once_closed() -> None:
    """Adding to a running scheduler works; to a closed one raises SchedulerStateError."""
    from gridtick.testing import VirtualTime

    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(noop, period_ns=1_000_000, name="t")
    async with sched:
        sched.add_cyclic(noop, period_ns=1_000_000, name="u")
    with pytest.raises(
        SchedulerStateError,
        match=r"^tasks can only be changed while the scheduler is created or running "
        r"\(state is closed\)$",
    ):
        sched.add_cyclic(noop, period_ns=1_000_000, name="v")
    assert sched.task_names == ["t", "u"]


@pytest.mark.parametrize(
    ("kwargs", "exc", "message"),
    [
        ({"mode": "grid"}, ConfigurationError, r"^`mode` must be a gridtick\.DispatchMode"),
        ({"on_cycle": 3}, SignatureError, r"^`on_cycle` must be callable \(got 3\)$"),
        ({"clock": 3}, SignatureError, r"^`clock` must have a now_ns\(\) method"),
        ({"log_window": -1}, ConfigurationError, r"^`log_window` must be positive \(got -1\)$"),
        ({"name": ""}, ConfigurationError, r"^`name` must be a non-empty str"),
    ],
)
def test_bad_scheduler_options(kwargs: dict[str, Any], exc: type[Exception], message: str) -> None:
    """Scheduler options are validated with the same kind of message."""
    with pytest.raises(exc, match=message):
        gridtick.Scheduler(**kwargs)


@pytest.mark.asyncio
async def test_bad_duration() -> None:
    """run() rejects a bad duration before starting anything."""
    sched = gridtick.Scheduler()
    with pytest.raises(ConfigurationError, match=r"^`duration` must be positive \(got 0\)$"):
        await sched.run(duration=0)
    assert sched.state is gridtick.SchedulerState.CREATED


def test_public_names() -> None:
    """__all__ is sorted, complete and exposes nothing private."""
    names = gridtick.__all__
    assert names == sorted(names)
    public = {n for n in dir(gridtick) if n.isidentifier() and not n.startswith("_")}
    modules = {"export", "replicas", "testing"}  # public subpackages, imported on demand
    assert public - modules - {"annotations"} == set(names) - {"__version__"}
    for name in names:
        assert getattr(gridtick, name) is not None


def test_lazy_names_match_the_typing_imports() -> None:
    """The on-demand table and the imports type checkers read name the same things."""
    import ast
    from pathlib import Path

    tree = ast.parse(Path(gridtick.__file__).read_text())
    guarded = next(n for n in tree.body if isinstance(n, ast.If))  # if TYPE_CHECKING:
    imported = {
        alias.name: f".{node.module}"
        for node in guarded.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    assert imported == gridtick._LAZY
    assert set(imported) == set(gridtick.__all__) - {"__version__"}
