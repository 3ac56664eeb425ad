"""Replicas: one run per slot of a ``placement="one"`` task across a service's processes.

``Scheduler(replicas=coordinator)`` makes the scheduler a member of the replica set
named after it (``Scheduler(name=...)``); every member computes the same slots on the
shared grid, and each slot of a "one" task starts on at most one member. The
coordinators:

* ``Local(path=None)``: the processes of one host, no server (kernel file locks
  that die with their process).
* ``Etcd(endpoints, *, ttl="2s", prefix="gridtick/")``: etcd v3 (extra ``gridtick[etcd]``).
* ``Redis(url, *, ttl="2s", prefix="gridtick:")``: Redis (extra ``gridtick[redis]``).

Any object implementing ``Coordinator`` can be given instead (the protocol and its
rules are documented in ``Coordinator``'s module, ``gridtick._replica.coordinator``).
``Etcd`` and ``Redis`` are imported on first use, so their clients are only needed
when they are used.
"""

from __future__ import annotations

import typing as _typing
from importlib import import_module as _import_module

from ._replica.coordinator import Coordinator, Grant, ReplicaStats

if _typing.TYPE_CHECKING:
    from ._replica.etcd import Etcd
    from ._replica.local import Local
    from ._replica.redis_store import Redis

__all__ = ["Coordinator", "Etcd", "Grant", "Local", "Redis", "ReplicaStats"]


def _publish(value: object) -> None:
    """Say a public name's home is ``gridtick.replicas`` (reprs, tracebacks, pickles)."""
    if getattr(value, "__module__", "").startswith("gridtick._"):
        value.__module__ = __name__


for _name in ("Coordinator", "Grant", "ReplicaStats"):
    _publish(globals()[_name])

_LAZY = {
    "Etcd": "gridtick._replica.etcd",
    "Local": "gridtick._replica.local",
    "Redis": "gridtick._replica.redis_store",
}


def __getattr__(name: str) -> _typing.Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_import_module(module), name)
    _publish(value)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
