"""What the networked coordinators (``Etcd``, ``Redis``) share: option parsing, key names,
the record a task's ownership history is kept in, and error wording."""

from __future__ import annotations

import asyncio
import importlib.util
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar
from urllib.parse import quote

from .._exceptions import ConfigurationError, ReplicaError
from .._units import to_ns

__all__ = [
    "TaskRecord",
    "bounded",
    "call_bound_s",
    "key_part",
    "parse_lease",
    "require_module",
]

T = TypeVar("T")


async def bounded(
    where: str,
    what: str,
    coro: Coroutine[Any, Any, T],
    limit: float,
    describe: Callable[[BaseException], str] = str,
) -> T:
    """``coro`` bounded by ``limit`` seconds, its failures as ``ReplicaError``.

    ``where`` names the store (``"etcd host:port"``), ``what`` the call; a client's own
    errors and lost connections are described by ``describe``.
    """
    try:
        return await asyncio.wait_for(coro, limit)
    except ReplicaError:
        raise
    except TimeoutError:
        raise ReplicaError(f"{where}: {what} got no answer within {limit:g} s") from None
    except Exception as error:  # the client's errors, lost connections
        raise ReplicaError(f"{where}: {what} failed: {describe(error)}") from error


def parse_lease(kind: str, ttl: object, guard: object) -> tuple[int, int]:
    """``ttl`` and ``guard`` (seconds, ``timedelta`` or text such as ``"2s"``) as ns.

    The rule: ``ttl`` is positive and longer than ``guard``, ``guard`` is not negative.
    """
    ttl_ns = to_ns(ttl, "ttl")
    guard_ns = to_ns(guard, "guard", allow_zero=True)
    if guard_ns >= ttl_ns:
        raise ConfigurationError(
            f"{kind}: `ttl` must be longer than `guard` (got ttl={ttl!r}, guard={guard!r}): a "
            "lease is valid for ttl - guard after each renewal"
        )
    return ttl_ns, guard_ns


def require_module(kind: str, module: str, extra: str) -> None:
    """Refuse to build a coordinator whose optional client library is not installed."""
    if importlib.util.find_spec(module) is None:
        raise ConfigurationError(
            f"gridtick.replicas.{kind} needs the `{module}` client: "
            f"pip install 'gridtick[{extra}]'"
        )


def key_part(name: str) -> str:
    """``name`` (a replica set, member or task) as one path segment of a store key."""
    return quote(name, safe="")


def call_bound_s(ttl_ns: int) -> float:
    """Seconds one store call may take before it counts as failed: half the ttl (a renewal
    that takes longer could not extend the lease usefully), at least 50 ms."""
    return max(ttl_ns / 2e9, 0.05)


@dataclass(frozen=True, slots=True)
class TaskRecord:
    """A task's ownership history as kept in the store, next to its owner key.

    ``held``: the last grant was acquired and not released cleanly (its holder may have
    died; its lease ended when the owner key vanished). ``not_before_ns`` is carried from
    grant to grant, so a grant released before it started anything passes the bound on.
    ``after_slot`` is the last slot a clean release recorded.
    """

    held: bool
    not_before_ns: int
    after_slot: int | None

    def encode(self) -> bytes:
        after = "-" if self.after_slot is None else str(self.after_slot)
        return f"{'held' if self.held else 'released'} {self.not_before_ns} {after}".encode()

    @classmethod
    def decode(cls, raw: bytes | str | None) -> TaskRecord | None:
        if raw is None:
            return None
        text = raw.decode() if isinstance(raw, bytes) else raw
        try:
            state, not_before, after = text.split()
            return cls(state == "held", int(not_before), None if after == "-" else int(after))
        except ValueError:
            return None  # not ours: treated as unknown history
