"""``gridtick.replicas.Local``: the replica set of one host's processes, without a server.

Layout under ``path`` (default ``$XDG_RUNTIME_DIR/gridtick``, else
``<tmpdir>/gridtick-<uid>``)::

    <group>/members/<member>      one file per live member, locked by it
    <group>/tasks/<task>          one file per "one" task: its lock, fence and release record

Locks are ``flock`` locks: the kernel drops them when the process that holds them
dies (however it dies), and they belong to the open file, so two schedulers of one
process exclude each other too. A member is live while its file is locked; a
member that finds another's file unlocked removes it (the member died). A task's
grant is its file's lock; the file holds ``fence after_slot`` as text, rewritten
under the lock on acquire (fence + 1, no record) and on release (the last slot
started). A lock that died with its process needs no lease and no guard: the
lease lives with the process (``ttl_ns == 0``), a dead owner starts nothing, and
the next grant may start at once: after a clean release, at the slot after the
released one (``not_before_ns == 0``); after a death, at the first slot whose
nominal time is at or after the lock was found free (``not_before_ns``: the
acquirer's clock then), so a tick served late never starts a slot the dead owner
may have started just before it died.

File names are the group's and task's names, percent-encoded. A process that
forks after joining shares its locks with the child (an open file is shared);
start workers with ``spawn`` or before the scheduler runs, as servers do.

Waking (``changed``): on Linux an inotify watch on both directories wakes a
member when a member file is closed after writing (its process died or left),
created or removed, or a task's record is written (``<group>/tasks/.released``
is touched after each release, once the lock is free). Probes and lock attempts
open files read-only, so they wake nobody. A close is reported just before the
kernel drops the closing file's locks, so a wake is followed by a second look a
couple of milliseconds later; ``poll`` is the safety net between wakes (default
100 ms, and the only means where inotify is missing). Idle, a member costs a
look per ``poll``.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import fcntl
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote, unquote

from .._exceptions import ConfigurationError, ReplicaError
from .._units import to_ns
from .coordinator import Grant

__all__ = ["Local", "default_path"]


def default_path() -> Path:
    """Where ``Local()`` keeps its files: the user's runtime directory, or a temp one."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime) / "gridtick"
    return Path(tempfile.gettempdir()) / f"gridtick-{os.getuid()}"


def _file_name(name: str) -> str:
    return quote(name, safe="") or "%00"


_IN_CLOSE_WRITE, _IN_MOVED_TO, _IN_CREATE, _IN_DELETE = 0x8, 0x80, 0x100, 0x200
_IN_NONBLOCK, _IN_CLOEXEC = os.O_NONBLOCK, os.O_CLOEXEC
_RECHECK_S = 0.002  # the second look after a wake (see the module docstring)


def _inotify(paths: list[Path]) -> int | None:
    """An inotify fd watching ``paths`` for the events above (None where unavailable)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        init, add = libc.inotify_init1, libc.inotify_add_watch
    except (OSError, AttributeError):
        return None
    fd = init(_IN_NONBLOCK | _IN_CLOEXEC)
    if fd < 0:
        return None
    mask = _IN_CLOSE_WRITE | _IN_MOVED_TO | _IN_CREATE | _IN_DELETE
    for path in paths:
        if add(fd, os.fsencode(path), mask) < 0:
            os.close(fd)
            return None
    return int(fd)


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


class Local:
    """Coordinates the processes of one host through kernel file locks (no server).

    ``path``: the directory shared by the set's processes (created if missing);
    ``poll``: the longest wait between looks at the membership and free grants
    (seconds, ``timedelta`` or text; default 100 ms); on Linux a member is woken at
    once by a death, a join, a leave or a release (inotify), so a dead member's
    tasks move at the next slot.
    """

    kind = "local"
    ttl_ns = 0
    guard_ns = 0
    requires_realtime = False

    def __init__(
        self, path: str | os.PathLike[str] | None = None, *, poll: object = "100ms"
    ) -> None:
        if path is not None and not isinstance(path, (str, os.PathLike)):
            raise ConfigurationError(f"`path` must be a path or None (got {path!r})")
        self.path = Path(path) if path is not None else default_path()
        self.poll_ns = to_ns(poll, "poll")
        self.endpoint = str(self.path)
        self.group: str | None = None
        self.member: str | None = None
        self._dir: Path | None = None
        self._member_fd: int | None = None
        self._member_file: Path | None = None
        self._held: dict[str, tuple[int, int]] = {}  # task -> (fd, fence)
        self._notify_fd: int | None = None
        self._notified: asyncio.Event | None = None
        self._recheck = False
        self._now: Callable[[], int] | None = None

    def __repr__(self) -> str:
        return f"Local({str(self.path)!r})"

    def _error(self, what: str, exc: OSError) -> ReplicaError:
        return ReplicaError(f"local coordinator at {self.endpoint}: {what}: {exc}")

    def _members_dir(self) -> Path:
        assert self._dir is not None
        return self._dir / "members"

    def _task_file(self, task: str) -> Path:
        assert self._dir is not None
        return self._dir / "tasks" / _file_name(task)

    async def join(
        self, group: str, member: str, now_ns: Callable[[], int], *, timeout: float
    ) -> None:
        if self._member_fd is not None:
            raise ReplicaError(f"local coordinator at {self.endpoint}: already joined")
        base = self.path / _file_name(group)
        try:
            (base / "members").mkdir(parents=True, exist_ok=True)
            (base / "tasks").mkdir(exist_ok=True)
        except OSError as exc:
            raise self._error("cannot create its directory", exc) from None
        self._dir = base
        final = base / "members" / _file_name(member)
        temp = base / "members" / f".{_file_name(member)}.joining"
        try:
            fd = os.open(temp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise self._error("cannot create its member file", exc) from None
        try:
            if not _try_lock(fd):
                raise ReplicaError(
                    f"local coordinator at {self.endpoint}: member {member!r} is already live"
                )
            os.rename(temp, final)  # visible only once locked
        except BaseException as exc:
            os.close(fd)
            with contextlib.suppress(OSError):
                temp.unlink()
            if isinstance(exc, OSError):
                raise self._error("cannot publish its member file", exc) from None
            raise
        self.group, self.member = group, member
        self._member_fd, self._member_file = fd, final
        self._now = now_ns

    async def renew(self) -> int:
        # The lock lives with the process: nothing to renew (ttl_ns == 0).
        if self._member_fd is None:
            raise ReplicaError(f"local coordinator at {self.endpoint}: not joined")
        return 0

    async def members(self) -> frozenset[str]:
        directory = self._members_dir()
        try:
            names = os.listdir(directory)
        except OSError as exc:
            raise self._error("cannot list its members", exc) from None
        live = set()
        own = None if self._member_file is None else self._member_file.name
        for name in names:
            if name.startswith("."):
                if name.endswith(".joining"):  # a member killed while joining leaves one
                    self._remove_stale(directory / name)
                continue
            if name == own:
                live.add(name)
                continue
            file = directory / name
            try:
                fd = os.open(file, os.O_RDONLY)  # read-only: its close wakes nobody
            except FileNotFoundError:
                continue
            except OSError as exc:
                raise self._error(f"cannot open member file {name!r}", exc) from None
            try:
                if _try_lock(fd):  # nobody holds it: that member died
                    with contextlib.suppress(FileNotFoundError):
                        file.unlink()
                else:
                    live.add(name)
            finally:
                os.close(fd)
        return frozenset(unquote(name) for name in live)

    @staticmethod
    def _remove_stale(file: Path) -> None:
        """Remove a member's joining file left for a minute (not locked: its joiner died;
        a fresh one is not locked yet while its member joins)."""
        try:
            if time.time() - file.stat().st_mtime < 60:
                return
            fd = os.open(file, os.O_RDONLY)
        except OSError:
            return
        try:
            if _try_lock(fd):
                with contextlib.suppress(FileNotFoundError):
                    file.unlink()
        finally:
            os.close(fd)

    async def acquire(self, task: str) -> Grant | None:
        if task in self._held:
            raise ReplicaError(f"local coordinator at {self.endpoint}: {task!r} already held")
        file = self._task_file(task)
        try:  # the lock's fd read-only (a failed attempt wakes nobody), created if new
            fd = os.open(file, os.O_RDONLY | os.O_CREAT, 0o644)
        except OSError as exc:
            raise self._error(f"cannot open the lock of task {task!r}", exc) from None
        try:
            if not _try_lock(fd):
                os.close(fd)
                return None
            fence, after_slot = _read_record(fd)
            fence += 1
            _write_record(file, fence, None)
        except OSError as exc:
            os.close(fd)  # the lock goes with it
            raise self._error(f"cannot take task {task!r}", exc) from None
        self._held[task] = (fd, fence)
        if after_slot is not None or self._now is None:
            return Grant(task, fence, 0, after_slot)
        # no release record: the holder died (or never was); it started nothing after now
        return Grant(task, fence, self._now(), None)

    async def release(self, task: str, last_slot: int | None) -> None:
        held = self._held.pop(task, None)
        if held is None:
            return
        fd, fence = held
        try:
            _write_record(self._task_file(task), fence, last_slot)
        except OSError as exc:
            raise self._error(f"cannot record the release of task {task!r}", exc) from None
        finally:
            os.close(fd)  # unlocks
        self._touch_released()

    def _touch_released(self) -> None:
        """Wake the other members once the lock is free (see the module docstring)."""
        assert self._dir is not None
        with contextlib.suppress(OSError):
            os.close(os.open(self._dir / "tasks" / ".released", os.O_WRONLY | os.O_CREAT, 0o644))

    async def leave(self) -> None:
        held = bool(self._held)
        for fd, _ in self._held.values():
            os.close(fd)
        self._held.clear()
        if held:
            self._touch_released()
        if self._member_fd is not None:
            assert self._member_file is not None
            with contextlib.suppress(FileNotFoundError):
                self._member_file.unlink()
            os.close(self._member_fd)
            self._member_fd = self._member_file = None

    async def changed(self, timeout: float) -> None:
        wait = min(timeout, self.poll_ns / 1e9)
        if self._recheck:  # the second look after a wake
            self._recheck = False
            await asyncio.sleep(min(wait, _RECHECK_S))
            return
        notified = self._watch()
        if notified is None:
            await asyncio.sleep(wait)
            return
        if not notified.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait):
                    await notified.wait()
        if notified.is_set():
            notified.clear()
            self._recheck = True

    def _watch(self) -> asyncio.Event | None:
        """The inotify watch's event, set by the loop's reader (made at the first call)."""
        if self._notified is not None or self._dir is None:
            return self._notified
        fd = _inotify([self._dir / "members", self._dir / "tasks"])
        if fd is None:
            return None
        notified = asyncio.Event()

        def drain() -> None:
            with contextlib.suppress(OSError):
                while os.read(fd, 65536):
                    pass
            notified.set()

        asyncio.get_running_loop().add_reader(fd, drain)
        self._notify_fd, self._notified = fd, notified
        return notified

    async def close(self) -> None:
        await self.leave()
        fd, self._notify_fd, self._notified = self._notify_fd, None, None
        if fd is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(fd)
            os.close(fd)


def _read_record(fd: int) -> tuple[int, int | None]:
    data = os.pread(fd, 64, 0).split()  # "fence after_slot" ("-": no record)
    if not data:
        return 0, None
    try:
        fence = int(data[0])
        after = None if len(data) < 2 or data[1] == b"-" else int(data[1])
    except ValueError:
        return 0, None
    return fence, after


def _write_record(file: Path, fence: int, after_slot: int | None) -> None:
    # One fixed-width write in place (never a truncate first): a process killed around
    # it leaves the old record or the new one, so the fence never goes back.
    # Written through an fd of its own, closed at once (that close wakes the others).
    after = "-" if after_slot is None else str(after_slot)
    fd = os.open(file, os.O_WRONLY)
    try:
        os.pwrite(fd, f"{fence:>20} {after:>21}\n".encode(), 0)
    finally:
        os.close(fd)
