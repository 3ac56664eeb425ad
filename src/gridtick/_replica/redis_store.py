"""``gridtick.replicas.Redis``: a replica set coordinated through one Redis.

Keys, under ``<prefix>{<set>}:`` (the braces keep a set's keys in one cluster slot;
names percent-encoded):

``member:<member>``
    The member's token (its name and a nonce drawn at ``join``), with a ``PX`` of the
    ttl; ``members`` is the set of member names, pruned of those whose key expired.
``owner:<task>``
    The task's grant: the owner's token, set only if absent, with the ``PX`` the member
    key has left, so both expire together. ``renew`` is one Lua script that extends the
    member key and every owner key of this member, each only if it still holds the
    member's token (compare-and-renew).
``fence:<task>``
    The fence counter, raised under the acquire script to ``max(counter + 1, server
    time in µs)``: it increases at every acquisition, and still does after a restart that
    lost or rolled back the data.
``state:<task>``
    The ownership history (``TaskRecord``). A release is a compare-and-delete of the
    owner key recording the last slot. A task without history (never held, or its
    record lost with the data) is first started one ttl + guard after acquisition, so a
    holder that Redis forgot can no longer be starting slots.
``epoch``
    Raised at every join, leave and release; ``changed`` polls it with the live
    members (a fraction of the ttl apart), so no keyspace notification setup is needed.

Redis must keep keys with a time to live (``maxmemory-policy noeviction`` or an
``allkeys`` policy that never selects them); an owner key evicted early makes the
next renewal fail (``ReplicaError``).
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar
from urllib.parse import unquote, urlsplit

from .._exceptions import ConfigurationError, ReplicaError
from .coordinator import Grant
from .network import TaskRecord, call_bound_s, key_part, parse_lease, require_module

__all__ = ["Redis"]

T = TypeVar("T")

_JOIN = """
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
redis.call('SADD', KEYS[2], ARGV[3])
return redis.call('INCR', KEYS[3])
"""

# KEYS: member key, then the owner keys held; ARGV: token, ttl ms.
# Returns the 1-based positions of the keys that no longer hold the token.
_RENEW = """
local lost = {}
for i, key in ipairs(KEYS) do
  if redis.call('GET', key) == ARGV[1] then
    redis.call('PEXPIRE', key, ARGV[2])
  else
    lost[#lost + 1] = i
  end
end
return lost
"""

# KEYS: members set, epoch; ARGV: member key prefix. The live members (expired ones
# removed), then the epoch.
_MEMBERS = """
local live = {}
for _, name in ipairs(redis.call('SMEMBERS', KEYS[1])) do
  if redis.call('EXISTS', ARGV[1] .. name) == 1 then
    live[#live + 1] = name
  else
    redis.call('SREM', KEYS[1], name)
  end
end
live[#live + 1] = redis.call('GET', KEYS[2]) or '0'
return live
"""

# KEYS: owner, state, fence, member; ARGV: token, held record.
# {-1}: this member's lease is gone; {0, holder, fence}: held; {1, fence, previous record}.
_ACQUIRE = """
if redis.call('GET', KEYS[4]) ~= ARGV[1] then
  return {-1}
end
local holder = redis.call('GET', KEYS[1])
if holder then
  return {0, holder, redis.call('GET', KEYS[3]) or '0'}
end
local pttl = redis.call('PTTL', KEYS[4])
if pttl <= 0 then
  return {-1}
end
local now = redis.call('TIME')
local micros = tonumber(now[1]) * 1000000 + tonumber(now[2])
local fence = math.max(tonumber(redis.call('GET', KEYS[3]) or '0') + 1, micros)
redis.call('SET', KEYS[3], string.format('%d', fence))
redis.call('SET', KEYS[1], ARGV[1], 'PX', pttl)
local previous = redis.call('GET', KEYS[2]) or ''
redis.call('SET', KEYS[2], ARGV[2])
return {1, string.format('%d', fence), previous}
"""

# KEYS: owner, state, epoch; ARGV: token, record.
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('DEL', KEYS[1])
  redis.call('SET', KEYS[2], ARGV[2])
  redis.call('INCR', KEYS[3])
  return 1
end
return 0
"""

# KEYS: member, members set, epoch, then owner keys; ARGV: token, member name.
_LEAVE = """
for i = 4, #KEYS do
  if redis.call('GET', KEYS[i]) == ARGV[1] then
    redis.call('DEL', KEYS[i])
  end
end
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('DEL', KEYS[1])
end
redis.call('SREM', KEYS[2], ARGV[2])
return redis.call('INCR', KEYS[3])
"""

_HELD = TaskRecord(True, 0, None).encode().decode()


def _check_url(url: object) -> str:
    if not isinstance(url, str):
        raise ConfigurationError(f"`url` must be text such as 'redis://host:6379/0' (got {url!r})")
    parts = urlsplit(url)
    if parts.scheme not in ("redis", "rediss", "unix") or (
        parts.scheme != "unix" and not parts.hostname
    ):
        raise ConfigurationError(
            f"`url` must be a redis://, rediss:// or unix:// URL (got {url!r})"
        )
    return url


def _public(url: str) -> str:
    """``url`` without its password, to name in errors and logs."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.rsplit("@", 1)[1]
    user = f"{parts.username}:***@" if parts.username else ":***@"
    return parts._replace(netloc=user + netloc).geturl()


class Redis:
    """A replica set coordinated through one Redis (``SET NX PX``, Lua compare-and-renew).

    ``url``: ``redis://[user:password@]host:port/db`` (``rediss://`` for TLS). ``ttl``:
    the member lease's time to live (seconds, ``timedelta`` or text such as ``"2s"``);
    ``guard``: the bound on the members' clock disagreement; ``prefix``: where the keys
    live. Needs the extra ``gridtick[redis]`` (redis-py).
    """

    kind = "redis"
    requires_realtime = True

    def __init__(
        self,
        url: str,
        *,
        ttl: object = "2s",
        guard: object = "1ms",
        prefix: str = "gridtick:",
    ) -> None:
        self._url = _check_url(url)
        self.endpoint = _public(self._url)
        self.ttl_ns, self.guard_ns = parse_lease("Redis", ttl, guard)
        if not isinstance(prefix, str) or not prefix:
            raise ConfigurationError(f"`prefix` must be non-empty text (got {prefix!r})")
        require_module("Redis", "redis", "redis")
        self.prefix = prefix
        self._call_s = call_bound_s(self.ttl_ns)
        self._poll_s = max(self.ttl_ns / 8e9, 0.01)
        self._ttl_ms = str(max(1, -(-self.ttl_ns // 1_000_000)))  # whole ms, rounded up
        self._client: Any = None
        self._scripts: dict[str, Any] = {}
        self._grants: dict[str, Grant] = {}
        self._now: Callable[[], int] = lambda: 0
        self._member = ""
        self._token = ""
        self._base = ""
        self._seen: tuple[str, frozenset[str]] | None = None

    def __repr__(self) -> str:
        return f"Redis({self.endpoint!r}, ttl_ns={self.ttl_ns}, member={self._member!r})"

    def _key(self, kind: str, name: str = "") -> str:
        return f"{self._base}{kind}" + (f":{key_part(name)}" if name else "")

    async def _call(
        self, what: str, coro: Coroutine[Any, Any, T], bound: float | None = None
    ) -> T:
        limit = self._call_s if bound is None else bound
        try:
            return await asyncio.wait_for(coro, limit)
        except ReplicaError:
            raise
        except TimeoutError:
            raise ReplicaError(
                f"redis {self.endpoint}: {what} got no answer within {limit:g} s"
            ) from None
        except Exception as error:  # redis-py's errors, lost connections
            raise ReplicaError(f"redis {self.endpoint}: {what} failed: {error}") from error

    def _run(self, name: str, keys: list[str], args: list[str]) -> Coroutine[Any, Any, Any]:
        script = self._scripts[name]
        result: Coroutine[Any, Any, Any] = script(keys=keys, args=args)
        return result

    # -- the protocol

    async def join(
        self, group: str, member: str, now_ns: Callable[[], int], *, timeout: float
    ) -> None:
        """Connect within ``timeout``, put the member key and enter the member set."""
        import redis.asyncio as aioredis
        from redis.asyncio.retry import Retry
        from redis.backoff import NoBackoff

        await self._drop_connection()
        self._now, self._member = now_ns, member
        self._token = f"{member}#{secrets.token_hex(8)}"
        self._base = f"{self.prefix}{{{key_part(group)}}}:"
        self._grants.clear()
        self._seen = None
        client = aioredis.Redis.from_url(
            self._url,
            socket_connect_timeout=timeout,
            socket_timeout=self._call_s,
            retry=Retry(NoBackoff(), 0),
            decode_responses=True,
        )
        self._client = client
        self._scripts = {
            name: client.register_script(source)
            for name, source in (
                ("join", _JOIN),
                ("renew", _RENEW),
                ("members", _MEMBERS),
                ("acquire", _ACQUIRE),
                ("release", _RELEASE),
                ("leave", _LEAVE),
            )
        }
        try:
            await self._call(
                "join",
                self._run(
                    "join",
                    [self._key("member", member), self._key("members"), self._key("epoch")],
                    [self._token, self._ttl_ms, key_part(member)],
                ),
                timeout,
            )
        except ReplicaError as error:
            await self._drop_connection()
            raise ReplicaError(
                f"redis {self.endpoint} cannot be reached (gave up after {timeout:g} s): {error}"
            ) from error.__cause__

    async def renew(self) -> int:
        """Extend the member key and every owner key still holding this member's token."""
        self._require("renew")
        tasks = list(self._grants)
        keys = [self._key("member", self._member)] + [self._key("owner", t) for t in tasks]
        sent = self._now()
        lost = await self._call("renew", self._run("renew", keys, [self._token, self._ttl_ms]))
        if lost:
            gone = [tasks[i - 2] for i in lost if i >= 2]
            if 1 in lost:
                raise ReplicaError(
                    f"redis {self.endpoint}: lease of {self._member} expired (renewal too late)"
                )
            for task in gone:
                del self._grants[task]
            raise ReplicaError(
                f"redis {self.endpoint}: grants of {', '.join(gone)} vanished before their "
                "lease ended (evicted or deleted)"
            )
        return sent

    async def members(self) -> frozenset[str]:
        """The members whose key has not expired (the expired ones are pruned)."""
        self._require("members")
        epoch, live = await self._poll()
        self._seen = (epoch, live)
        return live

    async def acquire(self, task: str) -> Grant | None:
        """``SET NX`` of the task's owner key, with the member key's time to live."""
        self._require("acquire")
        held = self._grants.get(task)
        keys = [
            self._key("owner", task),
            self._key("state", task),
            self._key("fence", task),
            self._key("member", self._member),
        ]
        reply = await self._call("acquire", self._run("acquire", keys, [self._token, _HELD]))
        answered = self._now()
        status = int(reply[0])
        if status == -1:
            self._grants.clear()
            raise ReplicaError(
                f"redis {self.endpoint}: lease of {self._member} expired (cannot acquire)"
            )
        if status == 0:
            if reply[1] != self._token:
                self._grants.pop(task, None)
                return None
            if held is None:  # ours, though this handle had lost track of it
                held = Grant(task, int(reply[2]), answered + self.ttl_ns + self.guard_ns, None)
                self._grants[task] = held
            return held
        fence, previous = int(reply[1]), TaskRecord.decode(reply[2] or None)
        if previous is None:  # never held, or the record was lost: wait out any holder
            grant = Grant(task, fence, answered + self.ttl_ns + self.guard_ns, None)
        elif previous.held:
            grant = Grant(task, fence, max(previous.not_before_ns, answered + self.guard_ns))
        else:
            grant = Grant(task, fence, previous.not_before_ns, previous.after_slot)
        self._grants[task] = grant
        return grant

    async def release(self, task: str, last_slot: int | None) -> None:
        """Compare-and-delete of the owner key, recording ``last_slot``."""
        self._require("release")
        grant = self._grants.pop(task, None)
        if grant is None:
            return
        record = TaskRecord(False, grant.not_before_ns, last_slot).encode().decode()
        keys = [self._key("owner", task), self._key("state", task), self._key("epoch")]
        await self._call("release", self._run("release", keys, [self._token, record]))

    async def leave(self) -> None:
        """Delete this member's owner keys and member key, leave the member set."""
        self._require("leave")
        keys = [self._key("member", self._member), self._key("members"), self._key("epoch")]
        keys += [self._key("owner", task) for task in self._grants]
        self._grants.clear()
        try:
            await self._call(
                "leave", self._run("leave", keys, [self._token, key_part(self._member)])
            )
        finally:
            await self._drop_connection()

    async def changed(self, timeout: float) -> None:
        """Poll the members and the epoch until either differs from the last seen."""
        self._require("changed")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            seen = await self._poll()
            if seen != self._seen:
                first = self._seen is None
                self._seen = seen
                if not first:
                    return
            remaining = deadline - loop.time()
            if remaining <= 0:
                return
            await asyncio.sleep(min(self._poll_s, remaining))

    async def close(self) -> None:
        """Close the connections (grants still held run out with their ttl)."""
        await self._drop_connection()

    # -- internals

    def _require(self, method: str) -> None:
        if self._client is None:
            raise ReplicaError(f"redis {self.endpoint}: {method}() before join()")

    async def _poll(self) -> tuple[str, frozenset[str]]:
        reply = await self._call(
            "members",
            self._run(
                "members",
                [self._key("members"), self._key("epoch")],
                [self._key("member") + ":"],
            ),
        )
        return str(reply[-1]), frozenset(unquote(name) for name in reply[:-1])

    async def _drop_connection(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.aclose(), 1.0)
