"""The segment of a ``ProcessImage``: its layout, header and mapping.

A segment is ``[header][side inputs][side outputs]``: the header holds a magic
and a digest of the field layout (checked when a handle attaches, so two
layouts never read each other's bytes); each side starts on a 64-byte boundary
and holds ``[counter u64][writer pid i64][copy 0][copy 1]``, each copy the
side's payload packed with one native ``struct`` format. ``Segment`` owns the
mapping, the memoryviews into it and the write-claim descriptors, and closes
them without the image (it is what the image's finalizer calls); only the
creating object in the creating process unlinks. The protocol over the two
copies is in ``gridtick._isolation._image``.
"""

from __future__ import annotations

import contextlib
import hashlib
import keyword
import os
import struct
from collections.abc import Callable, Mapping
from multiprocessing import shared_memory
from typing import Any, TypeAlias, cast

from .._exceptions import ConfigurationError, ImageError

__all__ = [
    "ALIGN",
    "CODES",
    "HEADER",
    "MAGIC",
    "RULES",
    "SHM_DIR",
    "ClosedCounter",
    "Segment",
    "Value",
    "dict_builder",
    "layout_digest",
    "parse_layout",
    "side_offsets",
]

Value: TypeAlias = float | int | bool

SHM_DIR = "/dev/shm"
MAGIC = b"gridtick"
HEADER = struct.Struct("@8s16s")  # magic, layout digest
CODES: dict[type, str] = {float: "d", int: "q", bool: "?"}
RULES = {
    "d": "must be a real number (float or int)",
    "q": "must be an integer in [-2**63, 2**63)",
    "?": "must be True or False",
}
ALIGN = 64


def parse_layout(side: str, fields: object) -> tuple[tuple[str, type], ...]:
    """Validate one side's declaration; returns (name, type) pairs in order."""
    if fields is None:
        return ()
    if not isinstance(fields, Mapping):
        raise ConfigurationError(
            f"`{side}` must be a mapping of field name to type (got {fields!r})"
        )
    pairs = []
    for name, kind in fields.items():
        if not (
            isinstance(name, str)
            and name.isidentifier()
            and not keyword.iskeyword(name)
            and not name.startswith("_")
        ):
            raise ConfigurationError(
                f"`{side}` field names must be identifiers, not keywords, not starting"
                f" with '_' (got {name!r})"
            )
        if not (isinstance(kind, type) and kind in CODES):
            raise ConfigurationError(
                f"`{side}[{name!r}]` must be one of the types float, int, bool (got {kind!r})"
            )
        pairs.append((name, kind))
    return tuple(pairs)


def layout_digest(spec: tuple[tuple[tuple[str, type], ...], ...]) -> bytes:
    """16 bytes naming the layout, checked when a handle attaches."""
    text = repr([[(n, CODES[k]) for n, k in side] for side in spec])
    return hashlib.blake2b(text.encode(), digest_size=16).digest()


def side_offsets(spec: tuple[tuple[tuple[str, type], ...], ...]) -> tuple[list[int], int]:
    """Start of each side and the total size of the segment."""
    offsets, at = [], ALIGN
    for side in spec:
        offsets.append(at)
        copy = -(-struct.calcsize("@" + "".join(CODES[k] for _, k in side)) // 8) * 8
        at += -(-(16 + 2 * copy) // ALIGN) * ALIGN
    return offsets, at


def dict_builder(names: tuple[str, ...]) -> Callable[[tuple[Value, ...]], dict[str, Value]]:
    """``values -> {name: value}`` for one side's fields, compiled for its layout.

    A dict display with constant keys is built in one presized step; ``dict(zip())``
    or a template's ``update`` insert key by key (measured 0.7 against 1.1-1.2 µs for
    16 fields). The names are validated identifiers (not keywords, no leading
    ``_``), so the source is safe to compile, as ``namedtuple`` compiles its own.
    """
    if not names:
        return lambda values: {}
    source = (
        f"def build(values):\n    {', '.join(names)}, = values\n"
        f"    return {{{', '.join(f'{n!r}: {n}' for n in names)}}}\n"
    )
    namespace: dict[str, Any] = {}
    exec(source, {"__builtins__": {}}, namespace)
    build: Callable[[tuple[Value, ...]], dict[str, Value]] = namespace["build"]
    return build


class Segment:
    """The mapping, the views into it and the claims on it; closes without the image."""

    def __init__(self, name: str, shm: shared_memory.SharedMemory | None, mm: Any) -> None:
        self.name = name
        self.path = os.path.join(SHM_DIR, name)
        self.shm = shm  # set in the creating object only: it unlinks
        self.creator_pid = os.getpid() if shm is not None else -1
        self.mm = mm
        self.base = memoryview(mm) if shm is None else cast(memoryview, shm.buf)
        self.views: list[memoryview] = []
        self.claims: dict[int, memoryview] = {}  # claim fd -> that side's pid view
        self.closed = False

    def keep(self, view: memoryview) -> memoryview:
        """Register a view into the mapping, to release it before unmapping."""
        self.views.append(view)
        return view

    def drop_claim(self, fd: int, *, in_child: bool = False) -> None:
        pid_view = self.claims.pop(fd, None)
        if pid_view is not None and not in_child and pid_view[0] == os.getpid():
            pid_view[0] = 0
        os.close(fd)  # releases the lock unless a forked copy still holds it

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for fd in list(self.claims):
            self.drop_claim(fd)
        for v in self.views:
            v.release()
        self.views.clear()
        if self.shm is None:
            self.base.release()
            self.mm.close()
            return
        self.shm.close()
        if os.getpid() == self.creator_pid:
            with contextlib.suppress(FileNotFoundError):  # removed by hand: nothing leaks
                self.shm.unlink()


class ClosedCounter:
    """Stands in for a side's counter once the image is closed."""

    def __init__(self, side: str, segment: str) -> None:
        self.what = f"`{side}` of process image {segment!r}"

    def __getitem__(self, index: int) -> int:
        raise ImageError(f"{self.what} is closed")

    def __setitem__(self, index: int, value: int) -> None:
        raise ImageError(f"{self.what} is closed")
