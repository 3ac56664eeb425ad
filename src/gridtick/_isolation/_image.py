"""ProcessImage: named, fixed-type fields in shared memory, like a PLC's I/O image.

One segment of POSIX shared memory (``multiprocessing.shared_memory``, under
``/dev/shm`` on Linux) holds two sides, ``inputs`` and ``outputs``; each side is
a fixed set of fields of type ``float`` (IEEE f64), ``int`` (signed 64-bit) or
``bool``, declared as a mapping of field name to type. Every field starts at
zero (``0.0``, ``0``, ``False``). The segment's layout, header and mapping are in
``gridtick._isolation._image_segment``; this module is the protocol and the public classes.

Theory of operation: a sequence counter over two copies
--------------------------------------------------------
Each side is ``[counter u64][writer pid i64][copy 0][copy 1]``, 64-byte aligned
so the two sides never share a cache line; each copy holds the whole payload,
one precompiled native ``struct.Struct`` of the side's fields in declaration
order. This is the seqlock variant Linux calls a *latch*
(``raw_write_seqcount_latch``): readers read the copy selected by the counter's
low bit, and the writer only ever changes the copy readers are not directed to.

* The writer (one per side) packs the new payload into a local ``bytes``
  first, so a rejected value leaves nothing behind. Then, from an even counter
  ``s``: store ``s + 1`` (readers move to copy 1), copy the payload into copy 0
  with one ``memcpy``, store ``s + 2`` (readers move back to copy 0), copy it
  into copy 1.
* A reader loads the counter ``s``, unpacks copy ``s & 1``, loads the counter
  again and keeps the snapshot if it is still ``s``; otherwise the writer moved
  on meanwhile and the reader retries (after 64 retries it yields the CPU
  between tries). Readers take no lock and never write: any number may read.
* A reader object keeps its last snapshot with the counter it was read at. Every
  write moves the counter on, so a read that finds the counter unchanged returns
  the kept values (``read()`` a copy of its dict) without touching the copies.

Why not the plain seqlock (one copy, readers retry while the counter is odd):
there a writer preempted or killed between its two counter stores blocks every
reader until it runs again (measured beside a flat-out writer on a busy 2-core
VM: reads stalled 7 ms at p99.9, 16 ms at worst; 50 µs and 0.2 ms here), or
forever. Here a reader only retries when the writer
made progress during its read, and a writer that died anywhere in a write
leaves one complete copy that readers are directed to; the next writer's claim
copies it over the other one and evens the counter. The price is a second
``memcpy`` and counter store per write (up to 0.2 µs measured on that VM).

Memory-ordering assumptions. The counter and payload accesses are separate C
calls (a memoryview item store or load for the counter, ``memcpy`` or
``unpack`` for a copy), so the C compiler cannot reorder them; the hardware
must keep stores in order with stores and loads with loads. x86-64 guarantees
this (TSO), and an aligned 8-byte counter access is single-copy atomic there.
Weakly ordered CPUs (aarch64) need fences that CPython does not expose; there
the protocol is not proven (untested here). Within a writer process, one
thread writes a side: its steps are not atomic under the GIL.

One writer per side, enforced
-----------------------------
A side's first ``write()`` through an image object claims the side with a Linux
open-file-description lock (``F_OFD_SETLK``) on one byte of the segment; the
kernel drops the lock when that object is closed or its process dies (even by
SIGKILL), so a restarted worker can claim the side again. A second writer, in
another process or through another object, gets ``ImageError`` naming the
holder's pid. Nothing ties a side to a process: by convention the service (the
creator) writes ``inputs`` and the cyclic tasks write ``outputs``, in a child
process or in the creator's own loop or thread.

Pickling contract (what ``gridtick.Worker`` relies on)
------------------------------------------------------
* ``pickle.dumps(image)`` carries only the segment's name and the field layout;
  this is what ``multiprocessing`` does with a ``Process`` argument under the
  ``spawn`` and ``forkserver`` start methods.
* Unpickling attaches to the same segment by opening ``/dev/shm/<name>`` and
  mapping it. It does not use ``SharedMemory(name=...)``, so nothing is
  registered with ``multiprocessing.resource_tracker`` in the child: the child
  can neither unlink the segment at its exit nor warn about a "leak".
  (``SharedMemory(name=...)`` registers the name with the attaching process's
  tracker on every version unless ``track=False``, which only 3.13 has; that
  tracker unlinks it when the process exits. Unregistering by hand on 3.11-3.12
  would also drop the creator's registration when a spawn child shares its
  parent's tracker, so a killed creator would leak.) The attached
  image may read both sides and write a side it can claim; ``close()`` (or its
  exit) only unmaps it and drops its claims. It never unlinks.
* Only the creating object in the creating process unlinks: on ``close()``, on
  leaving ``with``, when garbage-collected or at interpreter exit
  (``weakref.finalize``). If the creator is killed, ``multiprocessing``'s
  resource tracker (a process of its own, shared by a process tree) unlinks the
  segment: the creator's ``SharedMemory`` is the one registration.
* Unpickling raises ``ImageError`` if the segment no longer exists or holds
  another layout; pickling a closed image raises ``ImageError``.
* Under ``fork`` the child inherits the object as is: it does not unlink (the
  creator's pid is checked) and its write claims are dropped at the fork, so it
  claims a side anew on its first write.
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import secrets
import struct
import weakref
from collections import namedtuple
from collections.abc import Mapping
from multiprocessing import shared_memory
from types import MappingProxyType
from typing import Any

from .._exceptions import ConfigurationError, ImageError, ImageFieldError
from ._image_segment import (
    CODES,
    HEADER,
    MAGIC,
    RULES,
    SHM_DIR,
    ClosedCounter,
    Segment,
    Value,
    dict_builder,
    layout_digest,
    parse_layout,
    side_offsets,
)

__all__ = ["ImageSide", "ProcessImage"]

_SPIN = 64  # tight retries before a reader starts yielding the CPU
_FLOCK = "@hhqqi4x"  # struct flock on Linux: type, whence, start, len, pid

# Sides holding a write claim in this process, forgotten in a forked child.
_CLAIMED: weakref.WeakSet[ImageSide] = weakref.WeakSet()


class ImageSide:
    """One side (``inputs`` or ``outputs``) of a ``ProcessImage``.

    ``read()`` and ``snapshot()`` return a consistent snapshot of every field
    (never a mix of two writes) and take no lock; ``write(**fields)`` updates
    some or all fields at once. Readers may be many; a side has one writer at
    a time (see ``ProcessImage``).
    """

    __slots__ = (
        "__weakref__",
        "_bool_set",
        "_bools",
        "_build",
        "_claim_fd",
        "_codes",
        "_copies",
        "_counter",
        "_current",
        "_image",
        "_kept",
        "_lock_byte",
        "_make",
        "_names",
        "_pack",
        "_pid",
        "_seq",
        "_unpack",
        "fields",
        "name",
    )

    def __init__(
        self,
        image: ProcessImage,
        name: str,
        layout: tuple[tuple[str, type], ...],
        offset: int,
        index: int,
    ) -> None:
        seg = image._segment
        fmt = struct.Struct("@" + "".join(CODES[k] for _, k in layout))
        self._image = image  # keeps the image (and its segment) alive while a side is used
        self.name = name
        #: Field name -> type (``float``, ``int`` or ``bool``), in declaration order.
        self.fields: Mapping[str, type] = MappingProxyType(dict(layout))
        self._names = tuple(n for n, _ in layout)
        self._codes = {n: CODES[k] for n, k in layout}
        self._bools = tuple(n for n, k in layout if k is bool)
        self._bool_set = frozenset(self._bools)
        self._pack = fmt.pack
        self._unpack = fmt.unpack
        snapshot_type: Any = namedtuple(f"{name.capitalize()}Snapshot", self._names)  # type: ignore[misc]  # names are data
        self._make = snapshot_type._make
        self._build = dict_builder(self._names)
        # The last snapshot read: the counter it was read at (-1: none yet), its values,
        # and the dict and named tuple made of them (None until asked for). One tuple,
        # replaced whole, so that threads sharing this object never see a mix.
        self._kept: tuple[
            int, tuple[Value, ...], dict[str, Value] | None, tuple[Value, ...] | None
        ] = (
            -1,
            (),
            None,
            None,
        )
        base = seg.base
        self._counter: Any = seg.keep(base[offset : offset + 8].cast("Q"))
        self._pid = seg.keep(base[offset + 8 : offset + 16].cast("q"))
        copy = -(-fmt.size // 8) * 8
        start = offset + 16
        self._copies = (
            seg.keep(base[start : start + fmt.size]),
            seg.keep(base[start + copy : start + copy + fmt.size]),
        )
        self._lock_byte = index
        self._claim_fd = -1
        self._seq = 0
        self._current: dict[str, Value] = {}

    def read(self) -> dict[str, Value]:
        """A consistent snapshot of every field as a new ``{name: value}`` dict.

        A side not written since the last read costs one counter load and a dict copy.
        """
        counter = self._counter
        seq = counter[0]
        kept = self._kept
        if seq == kept[0]:  # the same counter: the same values (every write moves it)
            last = kept[2]
            if last is None:
                last = self._build(kept[1])
                self._kept = (seq, kept[1], last, kept[3])
            return last.copy()
        values = self._unpack(self._copies[seq & 1])
        if counter[0] != seq:
            seq, values = self._retry()
        self._kept = (seq, values, None, None)
        return self._build(values)

    def snapshot(self) -> tuple[Value, ...]:
        """The same consistent snapshot as a named tuple (``snap.speed``), cheaper than ``read``.

        Its fields are in declaration order; ``snap._asdict()`` gives the dict.
        """
        counter = self._counter
        seq = counter[0]
        kept = self._kept
        if seq == kept[0]:
            snap = kept[3]
            if snap is None:
                snap = self._make(kept[1])
                self._kept = (seq, kept[1], kept[2], snap)
            return snap
        values = self._unpack(self._copies[seq & 1])
        if counter[0] != seq:
            seq, values = self._retry()
        snap = self._make(values)
        self._kept = (seq, values, None, snap)
        return snap

    def write(self, values: Mapping[str, Value] | None = None, /, **fields: Value) -> None:
        """Set the given fields in one consistent update; the others keep their values.

        Fields come as keywords, ``write(speed=1.5)``, or as one mapping,
        ``write({"speed": 1.5})`` (both: the keywords win), like ``dict.update``;
        a prepared mapping skips the keyword dict and costs less.

        A ``float`` field takes a real number (``int`` and ``bool`` convert, as for
        the annotation ``float``), an ``int`` field an integer in [-2**63, 2**63)
        (anything with ``__index__``), a ``bool`` field exactly ``True`` or
        ``False``. An unknown field or a wrong value raises ``ImageFieldError``
        and writes nothing. The first write claims the side for this object: a
        side with another writer raises ``ImageError``.
        """
        given: Mapping[str, Value] = fields
        try:
            if values is not None:
                given = {**values, **fields} if fields else values
            new = {**self._current, **given}
        except TypeError:
            raise ImageFieldError(
                f"`{self.name}.write()` takes a mapping of field names to values"
                f" (got {values!r}); nothing was written"
            ) from None
        if self._claim_fd < 0:
            self._check(given)  # a rejected first write claims nothing
            self._claim()
            new = {**self._current, **given}
        if len(new) != len(self._names):
            self._check(given)
        bools = self._bools  # `?` would pack any object: bools are checked by type
        if bools and (len(given) > len(bools) or not self._bool_set.isdisjoint(given)):
            for field in bools:  # `new` holds every field (and no other) now
                if type(new[field]) is not bool:
                    self._check(given)
        try:
            data = self._pack(*new.values())
        except Exception as exc:
            self._check(given)
            raise ImageFieldError(f"`{self.name}` rejected {given!r}: {exc}") from exc
        counter = self._counter
        copies = self._copies
        seq = self._seq
        counter[0] = seq + 1  # readers: copy 1
        copies[0][:] = data
        counter[0] = seq + 2  # readers: copy 0
        copies[1][:] = data
        self._seq = seq + 2
        self._current = new

    def _check(self, fields: Mapping[str, Value]) -> None:
        """Raise ImageFieldError for the first unknown field or rejected value."""
        for field, value in fields.items():
            code = self._codes.get(field)
            if code is None:
                raise ImageFieldError(
                    f"`{self.name}` has no field {field!r} (got {field}={value!r});"
                    f" its fields are {', '.join(self._names) or 'none'}; nothing was written"
                )
            if code == "?":
                ok = type(value) is bool
            else:
                try:
                    struct.pack(code, value)
                    ok = True
                except Exception:
                    ok = False
            if not ok:
                raise ImageFieldError(
                    f"`{self.name}.{field}` {RULES[code]} (got {value!r}); nothing was written"
                )

    def _retry(self) -> tuple[int, tuple[Value, ...]]:
        """Read again until the counter holds still across the read of its copy."""
        counter, unpack, copies = self._counter, self._unpack, self._copies
        spins = 0
        while True:
            seq = counter[0]
            values: tuple[Value, ...] = unpack(copies[seq & 1])
            if counter[0] == seq:
                return seq, values
            spins += 1
            if spins > _SPIN:
                os.sched_yield()

    def _claim(self) -> None:
        """Take the side's write lock for this object and load its current values."""
        seg = self._image._segment
        if seg.closed:
            raise ImageError(f"`{self.name}` of process image {seg.name!r} is closed")
        fd = os.open(seg.path, os.O_RDWR | os.O_CLOEXEC)
        lock = struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, self._lock_byte, 1, 0)
        try:
            fcntl.fcntl(fd, fcntl.F_OFD_SETLK, lock)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            raise ImageError(
                f"`{self.name}` of process image {seg.name!r} already has a writer"
                f" (pid {self._pid[0]}); a side takes one writer at a time, until that"
                " writer's image is closed or its process exits"
            ) from None
        seg.claims[fd] = self._pid
        self._pid[0] = os.getpid()
        self._claim_fd = fd
        _CLAIMED.add(self)
        # The side is ours alone now. Make both copies the one readers are directed
        # to (a writer that died mid-write left the other incomplete), counter even.
        counter, copies = self._counter, self._copies
        seq = counter[0]
        good = bytes(copies[seq & 1])
        copies[1 - (seq & 1)][:] = good
        if seq & 1:
            counter[0] = seq = seq + 1
        self._seq = seq
        self._current = dict(zip(self._names, self._unpack(good), strict=True))

    def _forget_claim(self) -> None:
        """In a forked child: the inherited claim is the parent's; claim anew."""
        if self._claim_fd >= 0:
            self._image._segment.drop_claim(self._claim_fd, in_child=True)
            self._claim_fd = -1

    def _close(self) -> None:
        self._counter = ClosedCounter(self.name, self._image.name)
        self._claim_fd = -1
        _CLAIMED.discard(self)

    def __repr__(self) -> str:
        kinds = ", ".join(f"{n}: {k.__name__}" for n, k in self.fields.items())
        return f"<ImageSide {self.name} {{{kinds}}}>"


def _forget_claims_in_child() -> None:
    for side in list(_CLAIMED):
        side._forget_claim()
    _CLAIMED.clear()


os.register_at_fork(after_in_child=_forget_claims_in_child)


def _attach(
    name: str, inputs: tuple[tuple[str, type], ...], outputs: tuple[tuple[str, type], ...]
) -> ProcessImage:
    """Unpickle: attach to the creator's segment (never unlinks, no resource tracker)."""
    spec = (inputs, outputs)
    _, size = side_offsets(spec)
    path = os.path.join(SHM_DIR, name)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ImageError(
            f"process image {name!r} no longer exists: its creator closed it or exited"
        ) from None
    try:
        if os.fstat(fd).st_size < size:
            raise ImageError(f"process image {name!r} is smaller than its layout ({size} bytes)")
        mm = mmap.mmap(fd, size)
    finally:
        os.close(fd)
    magic, digest = HEADER.unpack_from(mm, 0)
    if magic != MAGIC or digest != layout_digest(spec):
        mm.close()
        raise ImageError(f"process image {name!r} holds another layout than its handle")
    image = ProcessImage.__new__(ProcessImage)
    image._setup(Segment(name, None, mm), spec)
    return image


class ProcessImage:
    """Named, fixed-type fields in shared memory: ``inputs`` and ``outputs``.

    ``ProcessImage(inputs={"setpoint": float, "mode": int},
    outputs={"position": float, "ok": bool})`` maps a new segment; every field
    starts at zero. ``image.inputs.write(setpoint=1.5)`` and
    ``image.outputs.read()`` (or ``.snapshot()``) are the access; reads are
    consistent snapshots without locks (a sequence counter over two copies).
    Each side has one writer at a time, claimed at its first write. By
    convention the service writes ``inputs`` and the cyclic tasks write
    ``outputs``.

    Pickle it to hand it to a child process (``multiprocessing``, spawn or
    forkserver, or ``gridtick.Worker``): the child attaches to the same segment
    and never unlinks it. The creator unlinks it on ``close()`` (idempotent), on
    leaving ``with``, when collected, or at interpreter exit. The full contract
    and the memory-ordering assumptions are in the module docstring of
    ``gridtick._isolation._image``. Linux only (``/dev/shm``).
    """

    inputs: ImageSide
    outputs: ImageSide

    def __init__(
        self,
        *,
        inputs: Mapping[str, type] | None = None,
        outputs: Mapping[str, type] | None = None,
    ) -> None:
        spec = (parse_layout("inputs", inputs), parse_layout("outputs", outputs))
        if not spec[0] and not spec[1]:
            raise ConfigurationError(
                "`inputs` and `outputs` must declare at least one field between them (got none)"
            )
        if not os.path.isdir(SHM_DIR):
            raise ImageError(f"ProcessImage needs POSIX shared memory under {SHM_DIR} (Linux)")
        _, size = side_offsets(spec)
        for _ in range(8):
            name = f"gridtick_{os.getpid()}_{secrets.token_hex(4)}"
            try:
                shm = shared_memory.SharedMemory(name=name, create=True, size=size)
                break
            except FileExistsError:  # pragma: no cover  # 32 random bits collided
                continue
        else:  # pragma: no cover
            raise ImageError("could not find a free shared memory name")
        seg = Segment(name, shm, None)
        HEADER.pack_into(seg.base, 0, MAGIC, layout_digest(spec))
        self._setup(seg, spec)

    def _setup(self, seg: Segment, spec: tuple[tuple[tuple[str, type], ...], ...]) -> None:
        self._segment = seg
        self._spec = spec
        self._finalizer = weakref.finalize(self, seg.close)
        offsets, _ = side_offsets(spec)
        try:
            self.inputs = ImageSide(self, "inputs", spec[0], offsets[0], 0)
            self.outputs = ImageSide(self, "outputs", spec[1], offsets[1], 1)
        except BaseException:  # pragma: no cover  # the names were validated
            self._finalizer()
            raise

    @property
    def name(self) -> str:
        """The shared memory segment's name (``/dev/shm/<name>``)."""
        return self._segment.name

    @property
    def closed(self) -> bool:
        """Whether ``close()`` was called on this object."""
        return self._segment.closed

    @property
    def creator(self) -> bool:
        """True for the object that created the segment (it unlinks it); False for a handle."""
        return self._segment.shm is not None and self._segment.creator_pid == os.getpid()

    def close(self) -> None:
        """Unmap the segment and drop this object's write claims; the creator also unlinks it.

        Idempotent. Any later access raises ``ImageError``.
        """
        if self._segment.closed:
            return
        self.inputs._close()
        self.outputs._close()
        self._finalizer()

    def __enter__(self) -> ProcessImage:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __reduce__(self) -> tuple[Any, tuple[str, Any, Any]]:
        if self._segment.closed:
            raise ImageError(f"cannot pickle {self!r}: it is closed")
        return (_attach, (self._segment.name, self._spec[0], self._spec[1]))

    def __repr__(self) -> str:
        seg = self._segment
        role = "creator" if self.creator else "handle"
        state = "closed" if seg.closed else "open"
        return (
            f"<ProcessImage {seg.name!r} inputs={len(self._spec[0])}"
            f" outputs={len(self._spec[1])} {role} {state}>"
        )
