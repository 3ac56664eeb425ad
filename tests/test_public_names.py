"""Public names live in the public namespace: ``gridtick.X``, not the private module."""

from __future__ import annotations

import pickle
import subprocess
import sys

import pytest

import gridtick


@pytest.mark.parametrize("name", sorted(set(gridtick.__all__) - {"__version__"}))
def test_a_public_name_reports_gridtick_as_its_module(name: str) -> None:
    """Every public class and function says ``gridtick`` is its module."""
    assert getattr(gridtick, name).__module__ == "gridtick"


def test_reprs_and_pickles_use_the_public_name() -> None:
    """A repr shows ``gridtick.Scheduler``; an enum member and an error pickle by it."""
    assert repr(gridtick.Scheduler) == "<class 'gridtick.Scheduler'>"
    state = pickle.loads(pickle.dumps(gridtick.SchedulerState.RUNNING))
    assert state is gridtick.SchedulerState.RUNNING
    error = pickle.loads(pickle.dumps(gridtick.ConfigurationError("`x` must be 1 (got 2)")))
    assert type(error) is gridtick.ConfigurationError


def test_an_error_raised_before_its_name_is_looked_up_shows_the_public_name() -> None:
    """A scheduler refusing an option names ``gridtick.ConfigurationError`` in a fresh process
    that never touched ``gridtick.ConfigurationError`` itself."""
    code = (
        "import gridtick\n"
        "try:\n"
        "    gridtick.Scheduler(name='')\n"
        "except Exception as exc:\n"
        "    print(type(exc).__module__, type(exc).__qualname__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.split() == ["gridtick", "ConfigurationError"]


@pytest.mark.parametrize(
    "name", ["Coordinator", "Etcd", "Grant", "Local", "Redis", "ReplicaStats"]
)
def test_a_replicas_name_reports_gridtick_replicas_as_its_module(name: str) -> None:
    """``gridtick.replicas.Local`` and its siblings say ``gridtick.replicas`` is their module,
    and a coordinator pickles by that name."""
    import gridtick.replicas as replicas

    assert getattr(replicas, name).__module__ == "gridtick.replicas"
    assert type(pickle.loads(pickle.dumps(replicas.Local("/tmp/x")))) is replicas.Local
