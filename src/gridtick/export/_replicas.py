"""The replica metrics of the exporters (SPEC §14): who owns each ``"one"`` task, and the
slots its handovers cost.

``gridtick_task_owner{scheduler,task,group}`` (gauge, 1 while this replica holds the
task, else 0) and ``gridtick_task_handover_slots_total`` (counter: the slots no replica
ran while ownership moved to this replica, as it counted them), the values of
``TaskStats.owner`` and ``TaskStats.handover_slots``. Only ``placement="one"`` tasks
have them (an ``"each"`` task has no sample; a scheduler without ``replicas=`` none).

They are read in the exporter's thread, not in the loop's snapshot: two attributes of
each ``"one"`` task's replica state (a string and an int, each read atomically), the
same that ``Scheduler.stats()`` reports; a value read while ownership moves is the one
before or the one after the move.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from .._scheduler import Scheduler

__all__ = ["HANDOVER", "OWNER", "ReplicaSample", "replica_samples", "text_lines"]

OWNER = ("gridtick_task_owner", '1 while this replica owns the placement="one" task, else 0.')
HANDOVER = (
    "gridtick_task_handover_slots",
    "Slots no replica ran while ownership of the task moved to this replica.",
)

_HELD = frozenset({"granted", "running"})
"""The replica states in which this replica owns the task (``TaskStats.owner``)."""


class ReplicaSample(NamedTuple):
    """One ``"one"`` task's replica metrics."""

    task: str
    group: str
    owner: int
    """1 or 0."""
    handover_slots: int


def replica_samples(sched: Scheduler) -> list[ReplicaSample]:
    """Each ``"one"`` task's owner flag and handover slots, now (empty without replicas)."""
    out = []
    for task in list(sched._tasks.by_name.values()):
        replica = task.replica
        if replica is None:
            continue
        out.append(
            ReplicaSample(
                task.name, task.group.name, int(replica.state in _HELD), int(replica.handover)
            )
        )
    return out


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def text_lines(scheduler: str, samples: list[ReplicaSample]) -> list[bytes]:
    """The two families in the Prometheus text format (headers always, as the collector's
    ``describe`` has them; a sample per ``"one"`` task)."""
    owner, handover = OWNER[0], HANDOVER[0]
    out = [f"# HELP {owner} {OWNER[1]}\n# TYPE {owner} gauge".encode()]
    label = _escape(scheduler)
    rows = [
        (f'scheduler="{label}",task="{_escape(s.task)}",group="{_escape(s.group)}"', s)
        for s in samples
    ]
    out += [f"{owner}{{{labels}}} {s.owner}".encode() for labels, s in rows]
    out.append(f"# HELP {handover} {HANDOVER[1]}\n# TYPE {handover} counter".encode())
    out += [f"{handover}_total{{{labels}}} {s.handover_slots}".encode() for labels, s in rows]
    return out
