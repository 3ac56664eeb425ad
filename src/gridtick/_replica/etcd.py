"""``gridtick.replicas.Etcd``: a replica set coordinated through etcd v3.

Keys, under ``<prefix><set>/`` (names percent-encoded as one segment each):

``members/<member>``
    The member's name, bound to its lease, and after each renewal the end of its
    validity as the member itself counts it (``<member> <valid_until_ns>``: the
    renewal's send instant + ttl - guard). The lease is granted at ``join``
    (``ceil(ttl)`` whole seconds, as etcd counts them) and kept alive by ``renew``
    (one keep-alive on a long-lived stream, then the member key rewritten only if it
    is still the one this member last wrote: a renewal whose write fails does not
    extend the member's validity); when it is not kept alive etcd revokes it and
    deletes every key bound to it.
``owner/<task>``
    The task's grant: created only if absent (a transaction comparing its create
    revision with 0), bound to the owner's lease. Its create revision is the grant's
    fence: etcd's revision only grows, so every acquisition, by any member, gets a
    larger one.
``state/<task>``
    The task's ownership history (``TaskRecord``, no lease), written in the same
    transaction as the owner key: ``held`` while a grant is out, ``released`` with the
    last slot on a clean release. A member that acquires after a ``held`` grant's lease
    ran out starts at the first slot at or after the instant the answer reached it plus
    ``guard``: by then the previous lease has ended in etcd, which was at least ``ttl``
    after the previous owner's last renewal was sent.

Clock-based takeover: etcd checks for expired leases only every 500 ms, so a dead
member's keys may outlive its lease by that much. A member that lists the set and
finds another member's ``valid_until`` + ``guard`` passed on its own clock deletes
that member's key and owner keys itself, in one transaction that holds only if the
member key is still the one read (a renewal written meanwhile wins), then revokes
its lease. The other member started nothing at or after its ``valid_until`` (its
renewal's write did not land, so it never counted a later one), and the clocks agree
within ``guard``: no slot starts twice, and the handover comes within ttl + one
period. ``changed`` waits on a watch of the set's keys (any put or delete), at most
until the next such takeover is due.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Coroutine, Sequence
from typing import Any, TypeVar
from urllib.parse import unquote

from .._exceptions import ConfigurationError, ReplicaError
from .coordinator import Grant
from .network import TaskRecord, bounded, call_bound_s, key_part, parse_lease, require_module

__all__ = ["Etcd"]

T = TypeVar("T")


def _parse_endpoints(endpoints: object) -> tuple[tuple[str, int], ...]:
    items: Sequence[object]
    if isinstance(endpoints, str):
        items = [part for part in endpoints.split(",") if part.strip()]
    elif isinstance(endpoints, Sequence):
        items = list(endpoints)
    else:
        raise ConfigurationError(
            f"`endpoints` must be 'host:port' text or a sequence of them (got {endpoints!r})"
        )
    if not items:
        raise ConfigurationError(f"`endpoints` must name at least one etcd (got {endpoints!r})")
    parsed = []
    for item in items:
        if not isinstance(item, str):
            raise ConfigurationError(f"`endpoints` entries must be text (got {item!r})")
        text = item.strip()
        for scheme in ("http://", "https://"):
            if text.startswith(scheme):
                if scheme == "https://":
                    raise ConfigurationError(
                        f"`endpoints`: TLS is not supported, use a plain endpoint (got {item!r})"
                    )
                text = text[len(scheme) :]
        host, sep, port_text = text.rstrip("/").rpartition(":")
        if not sep:
            host, port_text = text, "2379"
        host = host.strip("[]")
        if not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise ConfigurationError(f"`endpoints` entries must be 'host:port' (got {item!r})")
        parsed.append((host, int(port_text)))
    return tuple(parsed)


def _prefix_end(prefix: bytes) -> bytes:
    """The end of the key range of everything starting with ``prefix``."""
    return prefix[:-1] + bytes([prefix[-1] + 1])


class Etcd:
    """A replica set coordinated through etcd v3 (leases, transactions and a watch).

    ``endpoints``: ``"host:port"`` (``http://`` allowed), several comma-separated or as a
    sequence; ``join`` uses the first that answers. ``ttl``: the member lease's time to
    live (seconds, ``timedelta`` or text such as ``"2s"``; etcd grants whole seconds and
    may raise a short ttl to its minimum, which only lengthens a handover). ``guard``: the
    bound on the members' clock disagreement. ``prefix``: where the keys live.
    Needs the extra ``gridtick[etcd]`` (the ``aetcd`` client).
    """

    kind = "etcd"
    requires_realtime = True

    def __init__(
        self,
        endpoints: str | Sequence[str],
        *,
        ttl: object = "2s",
        guard: object = "1ms",
        prefix: str = "gridtick/",
    ) -> None:
        self._endpoints = _parse_endpoints(endpoints)
        self.endpoint = ",".join(f"{host}:{port}" for host, port in self._endpoints)
        self.ttl_ns, self.guard_ns = parse_lease("Etcd", ttl, guard)
        if not isinstance(prefix, str) or not prefix:
            raise ConfigurationError(f"`prefix` must be non-empty text (got {prefix!r})")
        require_module("Etcd", "aetcd", "etcd")
        self.prefix = prefix
        self._call_s = call_bound_s(self.ttl_ns)
        self._client: Any = None
        self._connected = ""
        self._lease_id = 0
        self._keepalive: Any = None
        self._watch_call: Any = None
        self._watch_task: asyncio.Task[None] | None = None
        self._event = asyncio.Event()
        self._grants: dict[str, Grant] = {}
        self._now: Callable[[], int] = lambda: 0
        self._member_mod = 0  # the mod revision of this member's key as it last wrote it
        self._takeover_ns: int | None = None  # when another member's validity + guard ends
        self._group = ""
        self._member = ""
        self._base = b""

    def __repr__(self) -> str:
        return f"Etcd({self.endpoint!r}, ttl_ns={self.ttl_ns}, member={self._member!r})"

    # -- keys

    def _key(self, kind: str, name: str) -> bytes:
        return self._base + f"{kind}/{key_part(name)}".encode()

    # -- calls

    async def _call(
        self, what: str, coro: Coroutine[Any, Any, T], bound: float | None = None
    ) -> T:
        """``coro`` bounded in time, its failures as ``ReplicaError`` naming the endpoint."""
        limit = self._call_s if bound is None else bound
        where = f"etcd {self._connected or self.endpoint}"
        return await bounded(where, what, coro, limit, _describe)

    def _rpc(self) -> Any:
        from aetcd import rpc

        return rpc

    # -- the protocol

    async def join(
        self, group: str, member: str, now_ns: Callable[[], int], *, timeout: float
    ) -> None:
        """Connect (the first endpoint that answers within ``timeout``), grant the member
        lease, put the member key and start the watch."""
        import aetcd

        rpc = self._rpc()
        await self._drop_connection()
        self._now, self._group, self._member = now_ns, group, member
        self._base = f"{self.prefix}{key_part(group)}/".encode()
        self._grants.clear()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        failures = []
        for host, port in self._endpoints:
            remaining = deadline - loop.time()
            if remaining <= 0:
                failures.append(f"{host}:{port}: not tried (time was up)")
                continue
            client = aetcd.Client(host=host, port=port, options=self._channel_options())
            self._client, self._connected = client, f"{host}:{port}"
            try:
                await self._call("connect", client.connect(), remaining)
                ttl_s = max(1, math.ceil(self.ttl_ns / 1e9))
                granted = await self._call(
                    "lease grant",
                    client.leasestub.LeaseGrant(rpc.LeaseGrantRequest(TTL=ttl_s)),
                    max(deadline - loop.time(), 0.001),
                )
                if granted.error:
                    raise ReplicaError(f"etcd {host}:{port}: lease grant refused: {granted.error}")
                if self.ttl_ns > granted.TTL * 1_000_000_000:
                    self.ttl_ns = granted.TTL * 1_000_000_000  # never believe more than etcd
                self._lease_id = granted.ID
                put = rpc.PutRequest(
                    key=self._key("members", member), value=member.encode(), lease=granted.ID
                )
                written = await self._call(
                    "member put", client.kvstub.Put(put), max(deadline - loop.time(), 0.001)
                )
                self._member_mod = written.header.revision
                await self._start_watch(max(deadline - loop.time(), 0.001))
                return
            except ReplicaError as error:
                failures.append(str(error))
                await self._drop_connection()
        raise ReplicaError(
            f"etcd {self.endpoint} cannot be reached (gave up after {timeout:g} s): "
            + "; ".join(failures)
        )

    async def renew(self) -> int:
        """One keep-alive of the member lease; the send instant, taken before sending."""
        rpc = self._rpc()
        client = self._require("renew")
        sent = self._now()

        async def keepalive() -> Any:
            if self._keepalive is None:
                self._keepalive = client.leasestub.LeaseKeepAlive()
            await self._keepalive.write(rpc.LeaseKeepAliveRequest(ID=self._lease_id))
            return await self._keepalive.read()

        try:
            reply = await self._call("lease keep-alive", keepalive())
        except ReplicaError:
            self._reset_keepalive()
            raise
        if reply is None or not hasattr(reply, "TTL"):  # grpc's EOF: the stream ended
            self._reset_keepalive()
            raise ReplicaError(f"etcd {self._connected}: lease keep-alive stream ended")
        if reply.TTL <= 0:
            raise ReplicaError(
                f"etcd {self._connected}: lease of {self._member} expired (renewal too late)"
            )
        # the validity this renewal gives, published for a clock-based takeover: only once
        # it is written does it count (a member taken over meanwhile fails here)
        key = self._key("members", self._member)
        value = f"{self._member} {sent + self.ttl_ns - self.guard_ns}".encode()
        txn = rpc.TxnRequest(
            compare=[_modified_at(rpc, key, self._member_mod)],
            success=[
                rpc.RequestOp(
                    request_put=rpc.PutRequest(key=key, value=value, lease=self._lease_id)
                )
            ],
        )
        written = await self._call("member validity put", client.kvstub.Txn(txn))
        if not written.succeeded:
            raise ReplicaError(
                f"etcd {self._connected}: {self._member} was taken over (its validity ended)"
            )
        self._member_mod = written.header.revision
        return sent

    async def members(self) -> frozenset[str]:
        """The members whose key (bound to a live lease) is in the set; a member whose
        published validity + guard has passed is taken over first (see the module)."""
        rpc = self._rpc()
        client = self._require("members")
        start = self._base + b"members/"
        request = rpc.RangeRequest(key=start, range_end=_prefix_end(start))
        reply = await self._call("members range", client.kvstub.Range(request))
        live = set()
        self._takeover_ns = None
        for kv in reply.kvs:
            name = unquote(kv.key[len(start) :].decode())
            valid_until = _valid_until(kv.value)
            if name != self._member and valid_until is not None:
                due = valid_until + self.guard_ns
                if self._now() >= due:
                    if await self._take_over(kv):
                        continue
                elif self._takeover_ns is None or due < self._takeover_ns:
                    self._takeover_ns = due
            live.add(name)
        return frozenset(live)

    async def _take_over(self, member: Any) -> bool:
        """Delete a member whose validity has ended, with its owner keys, if its key is
        still the one read (else it renewed meanwhile: False); then revoke its lease."""
        rpc = self._rpc()
        client = self._require("members")
        start = self._base + b"owner/"
        owned = await self._call(
            "owner range",
            client.kvstub.Range(rpc.RangeRequest(key=start, range_end=_prefix_end(start))),
        )
        mine = [kv for kv in owned.kvs if kv.lease == member.lease]
        txn = rpc.TxnRequest(
            compare=[
                _modified_at(rpc, member.key, member.mod_revision),
                *(_created_at(rpc, kv.key, kv.create_revision) for kv in mine),
            ],
            success=[
                rpc.RequestOp(request_delete_range=rpc.DeleteRangeRequest(key=kv.key))
                for kv in (member, *mine)
            ],
        )
        reply = await self._call("takeover transaction", client.kvstub.Txn(txn))
        if not reply.succeeded:
            return False
        with contextlib.suppress(ReplicaError):
            await self._call(
                "lease revoke",
                client.leasestub.LeaseRevoke(rpc.LeaseRevokeRequest(ID=member.lease)),
            )
        return True

    async def acquire(self, task: str) -> Grant | None:
        """Create the task's owner key if absent, bound to this member's lease."""
        rpc = self._rpc()
        client = self._require("acquire")
        owner, state = self._key("owner", task), self._key("state", task)
        held = self._grants.get(task)
        if held is not None:
            reply = await self._call("owner get", client.kvstub.Range(rpc.RangeRequest(key=owner)))
            if reply.kvs and reply.kvs[0].create_revision == held.fence:
                return held
            del self._grants[task]
        txn = rpc.TxnRequest(
            compare=[_created_at(rpc, owner, 0)],
            success=[
                rpc.RequestOp(request_range=rpc.RangeRequest(key=state)),
                rpc.RequestOp(
                    request_put=rpc.PutRequest(
                        key=owner, value=self._member.encode(), lease=self._lease_id
                    )
                ),
                rpc.RequestOp(request_put=rpc.PutRequest(key=state, value=_HELD)),
            ],
            failure=[rpc.RequestOp(request_range=rpc.RangeRequest(key=owner))],
        )
        reply = await self._call("acquire transaction", client.kvstub.Txn(txn))
        answered = self._now()
        kvs = reply.responses[0].response_range.kvs
        if not reply.succeeded:
            if kvs and kvs[0].lease == self._lease_id and kvs[0].value == self._member.encode():
                # ours, though this handle had lost track of it: start after a guard
                grant = Grant(task, kvs[0].create_revision, answered + self.guard_ns, None)
                self._grants[task] = grant
                return grant
            return None
        record = TaskRecord.decode(kvs[0].value if kvs else None)
        grant = _grant_after(task, reply.header.revision, record, answered, self.guard_ns)
        self._grants[task] = grant
        return grant

    async def release(self, task: str, last_slot: int | None) -> None:
        """Delete the owner key if it is still this grant's, recording ``last_slot``."""
        rpc = self._rpc()
        client = self._require("release")
        grant = self._grants.pop(task, None)
        if grant is None:
            return
        owner, state = self._key("owner", task), self._key("state", task)
        record = TaskRecord(False, grant.not_before_ns, last_slot)
        txn = rpc.TxnRequest(
            compare=[_created_at(rpc, owner, grant.fence)],
            success=[
                rpc.RequestOp(request_delete_range=rpc.DeleteRangeRequest(key=owner)),
                rpc.RequestOp(request_put=rpc.PutRequest(key=state, value=record.encode())),
            ],
        )
        await self._call("release transaction", client.kvstub.Txn(txn))

    async def leave(self) -> None:
        """Revoke the member lease: etcd deletes the member key and every owner key."""
        rpc = self._rpc()
        client = self._require("leave")
        self._grants.clear()
        lease, self._lease_id = self._lease_id, 0
        try:
            if lease:
                await self._call(
                    "lease revoke", client.leasestub.LeaseRevoke(rpc.LeaseRevokeRequest(ID=lease))
                )
        finally:
            await self._drop_connection()

    async def changed(self, timeout: float) -> None:
        """Return at the next put or delete under the set's keys, or after ``timeout``."""
        if self._client is None:
            raise ReplicaError(f"etcd {self.endpoint}: changed() before join()")
        if self._watch_task is None or self._watch_task.done():
            loop = asyncio.get_running_loop()
            started = loop.time()
            try:
                await self._start_watch(timeout)
            except ReplicaError:
                # not back yet: wait the timeout out, so that a caller looping on
                # changed() does not spin while the store is down
                await asyncio.sleep(max(0.0, timeout - (loop.time() - started)))
                raise
            return  # events may have been missed while it was down
        if self._takeover_ns is not None:  # a look when another member's validity ends
            timeout = min(timeout, max((self._takeover_ns - self._now()) / 1e9, 0.001))
        try:
            await asyncio.wait_for(self._event.wait(), timeout)
        except TimeoutError:
            return
        self._event.clear()

    async def close(self) -> None:
        """Close the client (the lease, if still held, runs out on its own)."""
        await self._drop_connection()

    # -- internals

    def _require(self, method: str) -> Any:
        if self._client is None or not self._lease_id:
            raise ReplicaError(f"etcd {self.endpoint}: {method}() before join()")
        return self._client

    def _channel_options(self) -> dict[str, int]:
        """Reconnect quickly after a lost connection (gRPC's own backoff starts at 1 s and
        grows to 2 min, longer than a lease): at most a quarter of the ttl apart."""
        most = max(100, self.ttl_ns // 4_000_000)
        return {
            "grpc.initial_reconnect_backoff_ms": 100,
            "grpc.min_reconnect_backoff_ms": 100,
            "grpc.max_reconnect_backoff_ms": most,
        }

    def _reset_keepalive(self) -> None:
        call, self._keepalive = self._keepalive, None
        if call is not None:
            call.cancel()

    async def _start_watch(self, timeout: float) -> None:
        rpc = self._rpc()
        if self._watch_task is not None:
            self._watch_task.cancel()
        if self._watch_call is not None:
            self._watch_call.cancel()
        call = rpc.WatchStub(self._client.channel).Watch()
        self._watch_call = call
        create = rpc.WatchCreateRequest(key=self._base, range_end=_prefix_end(self._base))

        async def created() -> None:
            await call.write(rpc.WatchRequest(create_request=create))
            reply = await call.read()
            if reply is None or not getattr(reply, "created", False):
                raise ReplicaError(f"etcd {self._connected}: the watch was not created")

        try:
            await self._call("watch", created(), timeout)
        except ReplicaError:
            call.cancel()
            self._watch_call = None
            raise
        self._event.clear()
        self._watch_task = asyncio.get_running_loop().create_task(self._watch(call))

    async def _watch(self, call: Any) -> None:
        event = self._event
        try:
            while True:
                reply = await call.read()
                if reply is None or not hasattr(reply, "events"):  # EOF
                    break
                if reply.events or reply.canceled:
                    event.set()
                if reply.canceled:
                    break
        except Exception:
            pass  # the watch broke; changed() starts another one
        event.set()

    async def _drop_connection(self) -> None:
        self._reset_keepalive()
        task, self._watch_task = self._watch_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        call, self._watch_call = self._watch_call, None
        if call is not None:
            call.cancel()
        client, self._client = self._client, None
        self._lease_id = 0
        if client is not None and client.channel is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.channel.close(), 1.0)


_HELD = TaskRecord(True, 0, None).encode()


def _created_at(rpc: Any, key: bytes, revision: int) -> Any:
    """The comparison "``key`` was created at ``revision``" (0: it does not exist)."""
    return rpc.Compare(
        key=key, target=rpc.Compare.CREATE, result=rpc.Compare.EQUAL, create_revision=revision
    )


def _modified_at(rpc: Any, key: bytes, revision: int) -> Any:
    """The comparison "``key`` was last written at ``revision``" (0: it does not exist)."""
    return rpc.Compare(
        key=key, target=rpc.Compare.MOD, result=rpc.Compare.EQUAL, mod_revision=revision
    )


def _valid_until(value: bytes) -> int | None:
    """The validity a member key publishes (None: not yet renewed, or not ours)."""
    parts = value.split(b" ")
    if len(parts) != 2:
        return None
    try:
        return int(parts[1])
    except ValueError:
        return None


def _grant_after(
    task: str, fence: int, record: TaskRecord | None, answered_ns: int, guard_ns: int
) -> Grant:
    """The grant acquired with ``fence`` after history ``record`` (etcd keeps history
    durably, so no record means the task was never held)."""
    if record is None:
        return Grant(task, fence, 0, None)
    if record.held:
        return Grant(task, fence, max(record.not_before_ns, answered_ns + guard_ns), None)
    return Grant(task, fence, record.not_before_ns, record.after_slot)


def _describe(error: BaseException) -> str:
    details = getattr(error, "details", None)
    if callable(details):
        try:
            text = details()
            if text:
                return str(text)
        except Exception:
            pass
    return f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
