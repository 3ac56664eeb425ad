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
``events``
    A pub/sub channel: every join, leave and release publishes on it, and ``changed``
    waits for it. A member that dies publishes nothing: ``members()`` also learns when
    the first other member key will expire (its ``PTTL``), and ``changed`` returns then,
    so a dead member is seen as its key expires, with no polling in between and no
    keyspace-notification setup on the server.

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
from .network import TaskRecord, bounded, call_bound_s, key_part, parse_lease, require_module

__all__ = ["Redis"]

T = TypeVar("T")

# KEYS: member key, members set; ARGV: token, ttl ms, member name, events channel.
_JOIN = """
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
redis.call('SADD', KEYS[2], ARGV[3])
redis.call('PUBLISH', ARGV[4], 'join')
return 1
"""


def _members_lua(members: str, prefix: str, me: str) -> str:
    """Lua: ``live``, the live members (expired ones removed from the set ``members``),
    then the least time to live of the others' keys (ms, -1: none)."""
    return f"""
local live = {{}}
local least = -1
for _, name in ipairs(redis.call('SMEMBERS', {members})) do
  local pttl = redis.call('PTTL', {prefix} .. name)
  if pttl == -2 then
    redis.call('SREM', {members}, name)
  else
    live[#live + 1] = name
    if name ~= {me} and pttl >= 0 and (least < 0 or pttl < least) then
      least = pttl
    end
  end
end
live[#live + 1] = least
"""


# KEYS: members set, member key, then the owner keys held; ARGV: token, ttl ms, member key
# prefix, this member's name. Returns {the 1-based positions (member key first) of the
# keys that no longer hold the token, the members as _MEMBERS returns them}: the round
# that follows a renewal needs no second call for the members.
_RENEW = (
    """
local lost = {}
for i = 2, #KEYS do
  if redis.call('GET', KEYS[i]) == ARGV[1] then
    redis.call('PEXPIRE', KEYS[i], ARGV[2])
  else
    lost[#lost + 1] = i - 1
  end
end
"""
    + _members_lua("KEYS[1]", "ARGV[3]", "ARGV[4]")
    + """
return {lost, live}
"""
)

# KEYS: members set; ARGV: member key prefix, this member's name.
_MEMBERS = (
    _members_lua("KEYS[1]", "ARGV[1]", "ARGV[2]")
    + """
return live
"""
)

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

# KEYS: owner, state; ARGV: token, record, events channel.
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('DEL', KEYS[1])
  redis.call('SET', KEYS[2], ARGV[2])
  redis.call('PUBLISH', ARGV[3], 'release')
  return 1
end
return 0
"""

# KEYS: member, members set, then owner keys; ARGV: token, member name, events channel.
_LEAVE = """
for i = 3, #KEYS do
  if redis.call('GET', KEYS[i]) == ARGV[1] then
    redis.call('DEL', KEYS[i])
  end
end
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('DEL', KEYS[1])
end
redis.call('SREM', KEYS[2], ARGV[2])
redis.call('PUBLISH', ARGV[3], 'leave')
return 1
"""

_HELD = TaskRecord(True, 0, None).encode().decode()
_FRESH_S = 0.05  # members() right after renew() uses what the renewal read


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
        self._ttl_ms = str(max(1, -(-self.ttl_ns // 1_000_000)))  # whole ms, rounded up
        self._client: Any = None
        self._scripts: dict[str, Any] = {}
        self._grants: dict[str, Grant] = {}
        self._now: Callable[[], int] = lambda: 0
        self._member = ""
        self._token = ""
        self._base = ""
        self._pubsub: Any = None
        self._expiry_at: float | None = None  # loop time: the first other member key expires
        self._fresh: tuple[float, frozenset[str]] | None = None  # members read by renew()

    def __repr__(self) -> str:
        return f"Redis({self.endpoint!r}, ttl_ns={self.ttl_ns}, member={self._member!r})"

    def _key(self, kind: str, name: str = "") -> str:
        return f"{self._base}{kind}" + (f":{key_part(name)}" if name else "")

    async def _call(
        self, what: str, coro: Coroutine[Any, Any, T], bound: float | None = None
    ) -> T:
        """``coro`` bounded in time, its failures as ``ReplicaError`` naming the endpoint."""
        limit = self._call_s if bound is None else bound
        return await bounded(f"redis {self.endpoint}", what, coro, limit)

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
        self._expiry_at = None
        self._fresh = None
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
                    [self._key("member", member), self._key("members")],
                    [self._token, self._ttl_ms, key_part(member), self._key("events")],
                ),
                timeout,
            )
            await self._subscribe(max(timeout, self._call_s))
        except ReplicaError as error:
            await self._drop_connection()
            raise ReplicaError(
                f"redis {self.endpoint} cannot be reached (gave up after {timeout:g} s): {error}"
            ) from error.__cause__

    async def renew(self) -> int:
        """Extend the member key and every owner key still holding this member's token
        (and read the members on the way, for the ``members()`` call that follows)."""
        self._require("renew")
        tasks = list(self._grants)
        keys = [self._key("members"), self._key("member", self._member)]
        keys += [self._key("owner", t) for t in tasks]
        args = [self._token, self._ttl_ms, self._key("member") + ":", key_part(self._member)]
        sent = self._now()
        lost, live = await self._call("renew", self._run("renew", keys, args))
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
        self._fresh = (asyncio.get_running_loop().time(), self._seen_members(live))
        return sent

    async def members(self) -> frozenset[str]:
        """The members whose key has not expired (the expired ones are pruned); right after
        a renewal, the members that renewal read."""
        self._require("members")
        fresh, self._fresh = self._fresh, None
        if fresh is not None and asyncio.get_running_loop().time() - fresh[0] < _FRESH_S:
            return fresh[1]
        reply = await self._call(
            "members",
            self._run(
                "members",
                [self._key("members")],
                [self._key("member") + ":", key_part(self._member)],
            ),
        )
        return self._seen_members(reply)

    def _seen_members(self, reply: list[Any]) -> frozenset[str]:
        least_ms = int(reply[-1])
        loop = asyncio.get_running_loop()
        self._expiry_at = None if least_ms < 0 else loop.time() + least_ms / 1e3 + 0.002
        return frozenset(unquote(name) for name in reply[:-1])

    async def acquire(self, task: str) -> Grant | None:
        """``SET NX`` of the task's owner key, with the member key's time to live."""
        self._require("acquire")
        self._fresh = None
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
        self._fresh = None
        grant = self._grants.pop(task, None)
        if grant is None:
            return
        record = TaskRecord(False, grant.not_before_ns, last_slot).encode().decode()
        keys = [self._key("owner", task), self._key("state", task)]
        args = [self._token, record, self._key("events")]
        await self._call("release", self._run("release", keys, args))

    async def leave(self) -> None:
        """Delete this member's owner keys and member key, leave the member set."""
        self._require("leave")
        keys = [self._key("member", self._member), self._key("members")]
        keys += [self._key("owner", task) for task in self._grants]
        self._grants.clear()
        args = [self._token, key_part(self._member), self._key("events")]
        try:
            await self._call("leave", self._run("leave", keys, args))
        finally:
            await self._drop_connection()

    async def changed(self, timeout: float) -> None:
        """Return at the next join, leave or release in the set, when the first other
        member key seen by ``members()`` expires, or after ``timeout``."""
        self._require("changed")
        self._fresh = None  # what renew() read may be older than what changed() reports
        if self._pubsub is None:
            loop = asyncio.get_running_loop()
            started = loop.time()
            try:
                await self._subscribe(min(timeout, self._call_s))
            except ReplicaError:
                # not back yet: wait the timeout out, so that a caller looping on
                # changed() does not spin while the store is down
                await asyncio.sleep(max(0.0, timeout - (loop.time() - started)))
                raise
            return  # messages may have been missed meanwhile
        loop = asyncio.get_running_loop()
        wait = timeout
        if self._expiry_at is not None:
            wait = min(wait, max(self._expiry_at - loop.time(), 0.0))
        pubsub = self._pubsub

        async def next_message() -> None:
            message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=wait)
            if message is None:
                if self._expiry_at is not None and loop.time() >= self._expiry_at:
                    self._expiry_at = None  # members() sets the next one
                return
            while await pubsub.get_message(ignore_subscribe_messages=True, timeout=0):
                pass  # one return for everything that came together

        try:
            await self._call("changed", next_message(), wait + self._call_s)
        except ReplicaError:
            await self._drop_pubsub()
            raise

    async def close(self) -> None:
        """Close the connections (grants still held run out with their ttl)."""
        await self._drop_connection()

    # -- internals

    def _require(self, method: str) -> None:
        if self._client is None:
            raise ReplicaError(f"redis {self.endpoint}: {method}() before join()")

    async def _subscribe(self, bound: float) -> None:
        await self._drop_pubsub()
        pubsub = self._client.pubsub()
        try:
            await self._call("subscribe", pubsub.subscribe(self._key("events")), bound)
        except ReplicaError:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(pubsub.aclose(), 1.0)
            raise
        self._pubsub = pubsub

    async def _drop_pubsub(self) -> None:
        pubsub, self._pubsub = self._pubsub, None
        if pubsub is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(pubsub.aclose(), 1.0)

    async def _drop_connection(self) -> None:
        await self._drop_pubsub()
        client, self._client = self._client, None
        if client is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.aclose(), 1.0)
