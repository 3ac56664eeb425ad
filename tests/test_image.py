"""ProcessImage: typed fields in shared memory, seqlock snapshots, one writer, no leaks."""

from __future__ import annotations

import asyncio
import gc
import math
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

import gridtick
from gridtick import ConfigurationError, ImageError, ImageFieldError, ProcessImage
from gridtick._isolation._image import _attach
from helpers import NullLogger
from image_children import (
    HAMMER_FIELDS,
    echo,
    hammer_counter,
    hammer_values,
    hammer_writer,
    write_then_die,
)

SHM = Path("/dev/shm")
SRC = str(Path(gridtick.__file__).resolve().parents[1])
TESTS = str(Path(__file__).resolve().parent)
SPAWN = multiprocessing.get_context("spawn")
TYPES = {"x": float, "n": int, "on": bool}


def ours() -> set[str]:
    """Segments this test process created (the pid in the name keeps other runs out)."""
    return {p.name for p in SHM.glob(f"gridtick_{os.getpid()}_*")}


@pytest.fixture
def image() -> Iterator[ProcessImage]:
    """An image with every type on each side, closed after the test."""
    with ProcessImage(inputs=TYPES, outputs={"y": float, "m": int, "ok": bool}) as img:
        yield img


def run_python(code: str, *args: str) -> subprocess.Popen[str]:
    """A fresh interpreter running ``code`` with gridtick importable."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([SRC, TESTS])}
    return subprocess.Popen(
        [sys.executable, "-c", code, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_gone(path: Path, timeout: float) -> bool:
    """Poll until ``path`` no longer exists."""
    deadline = time.monotonic() + timeout
    while path.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    return not path.exists()


# -- values ---------------------------------------------------------------------------------


def test_fields_start_at_zero(image: ProcessImage) -> None:
    """Every field starts at 0.0, 0 or False; snapshot() agrees with read()."""
    assert image.inputs.read() == {"x": 0.0, "n": 0, "on": False}
    assert image.outputs.read() == {"y": 0.0, "m": 0, "ok": False}
    assert tuple(image.inputs.snapshot()) == (0.0, 0, False)
    assert dict(image.inputs.fields) == TYPES


@pytest.mark.parametrize(
    ("x", "n", "on"),
    [
        (1.5, -(2**63), True),
        (-0.0, 2**63 - 1, False),
        (math.inf, -1, True),
        (-math.inf, 0, False),
        (1e308, 1, True),
        (5e-324, 12345678901234, False),
    ],
)
def test_round_trip_every_type(image: ProcessImage, x: float, n: int, on: bool) -> None:
    """A written value reads back exactly, with its type (float, int, bool)."""
    image.inputs.write(x=x, n=n, on=on)
    snap = image.inputs.read()
    assert snap == {"x": x, "n": n, "on": on}
    assert [type(v) for v in snap.values()] == [float, int, bool]
    assert math.copysign(1.0, snap["x"]) == math.copysign(1.0, x)
    named = image.inputs.snapshot()
    assert (named.x, named.n, named.on) == (x, n, on)  # type: ignore[attr-defined]
    assert named._asdict() == snap  # type: ignore[attr-defined]


def test_nan_and_conversions(image: ProcessImage) -> None:
    """NaN round-trips; an int or bool in a float field reads as float, a bool in int as int."""
    image.inputs.write(x=math.nan)
    assert math.isnan(image.inputs.read()["x"])
    image.inputs.write(x=3, n=True)
    snap = image.inputs.read()
    assert snap == {"x": 3.0, "n": 1, "on": False}
    assert (type(snap["x"]), type(snap["n"])) == (float, int)


def test_partial_writes_keep_other_fields(image: ProcessImage) -> None:
    """A write of some fields leaves the others as they were; the other side is untouched."""
    image.inputs.write(x=1.25, n=7, on=True)
    image.inputs.write(n=8)
    assert image.inputs.read() == {"x": 1.25, "n": 8, "on": True}
    image.inputs.write({"on": False, "x": 2.5}, x=3.5)  # a mapping, keywords win
    assert image.inputs.read() == {"x": 3.5, "n": 8, "on": False}
    assert image.outputs.read() == {"y": 0.0, "m": 0, "ok": False}


def test_repeated_reads_are_new_dicts_and_see_every_write(image: ProcessImage) -> None:
    """A read kept between writes is handed out as a copy; any writer's write is seen."""
    first = image.inputs.read()
    first["x"] = 99.0  # the caller's own dict
    first["extra"] = 1
    assert image.inputs.read() == {"x": 0.0, "n": 0, "on": False}
    assert image.inputs.read() is not image.inputs.read()
    assert image.inputs.snapshot() is image.inputs.snapshot()  # immutable: kept as is
    handle = pickle.loads(pickle.dumps(image))
    try:
        before = handle.inputs.snapshot()
        assert handle.inputs.read() == {"x": 0.0, "n": 0, "on": False}
        image.inputs.write(n=5)  # through another object
        assert handle.inputs.read() == {"x": 0.0, "n": 5, "on": False}
        assert handle.inputs.snapshot() == (0.0, 5, False) != before
        image.inputs.write(n=5)  # the same values again: a new write all the same
        assert handle.inputs.snapshot() == (0.0, 5, False)
        handle.close()
        with pytest.raises(ImageError, match=r"is closed$"):
            handle.inputs.read()  # a kept snapshot is not served from a closed image
    finally:
        handle.close()


def test_field_names_that_shadow_the_reader_s_own_names() -> None:
    """Fields named like locals or builtins of the read path read back as themselves."""
    fields = {"values": float, "build": int, "dict": bool, "print": float, "seq": int}
    with ProcessImage(outputs=fields) as img:
        img.outputs.write(values=1.5, build=2, dict=True, print=-3.0, seq=4)
        expected = {"values": 1.5, "build": 2, "dict": True, "print": -3.0, "seq": 4}
        assert img.outputs.read() == expected
        assert img.outputs.read() == expected
        assert img.outputs.snapshot()._asdict() == expected  # type: ignore[attr-defined]


def test_sides_may_share_field_names() -> None:
    """Each side has its own fields; the same name on both sides is two fields."""
    with ProcessImage(inputs={"v": float}, outputs={"v": float}) as img:
        img.inputs.write(v=1.0)
        img.outputs.write(v=2.0)
        assert (img.inputs.read(), img.outputs.read()) == ({"v": 1.0}, {"v": 2.0})


# -- rejected writes --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        (
            {"x": 9.0, "sped": 1.0},
            r"`inputs` has no field 'sped' \(got sped=1.0\); its fields are x, n, on;"
            r" nothing was written",
        ),
        (
            {"x": "fast"},
            r"`inputs.x` must be a real number \(float or int\) \(got 'fast'\);"
            r" nothing was written",
        ),
        ({"x": None}, r"`inputs.x` must be a real number \(float or int\) \(got None\);"),
        ({"n": 1.5}, r"`inputs.n` must be an integer in \[-2\*\*63, 2\*\*63\) \(got 1.5\);"),
        (
            {"x": 9.0, "n": 2**63},
            r"`inputs.n` must be an integer in .* \(got 9223372036854775808\)",
        ),
        ({"n": -(2**63) - 1}, r"`inputs.n` must be an integer in .* \(got -9223372036854775809\)"),
        ({"on": 1}, r"`inputs.on` must be True or False \(got 1\); nothing was written"),
        ({"x": 9.0, "on": None}, r"`inputs.on` must be True or False \(got None\);"),
    ],
)
def test_rejected_write_changes_nothing(
    image: ProcessImage, fields: dict[str, object], message: str
) -> None:
    """An unknown field or a wrong value: ImageFieldError naming it, and no field changes."""
    image.inputs.write(x=1.0, n=2, on=True)
    for attempt in (fields, dict(reversed(fields.items()))):
        with pytest.raises(ImageFieldError, match="^" + message):
            image.inputs.write(**attempt)  # type: ignore[arg-type]
        assert image.inputs.read() == {"x": 1.0, "n": 2, "on": True}
    assert issubclass(ImageFieldError, ConfigurationError)
    assert issubclass(ImageFieldError, TypeError)


def test_write_rejects_a_non_mapping(image: ProcessImage) -> None:
    """write() with a positional non-mapping: ImageFieldError, nothing written."""
    with pytest.raises(ImageFieldError, match=r"^`inputs.write\(\)` takes a mapping .* \(got 3\)"):
        image.inputs.write(3)  # type: ignore[arg-type]
    assert image.inputs.read() == {"x": 0.0, "n": 0, "on": False}


def test_rejected_first_write_claims_nothing(image: ProcessImage) -> None:
    """A handle whose first write is rejected holds no claim: the creator can still write."""
    handle = pickle.loads(pickle.dumps(image))
    with pytest.raises(ImageFieldError):
        handle.outputs.write(y="no")
    image.outputs.write(y=1.0)
    assert handle.outputs.read()["y"] == 1.0
    handle.close()


# -- declarations -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"inputs": {"a": str}},
            r"`inputs\['a'\]` must be one of the types float, int, bool \(got <class 'str'>\)",
        ),
        (
            {"outputs": {"a": 0.0}},
            r"`outputs\['a'\]` must be one of the types float, int, bool \(got 0.0\)",
        ),
        ({"inputs": {"a": list[int]}}, r"`inputs\['a'\]` must be one of the types .*"),
        ({"inputs": {"_a": int}}, r"`inputs` field names must be identifiers, .* \(got '_a'\)"),
        ({"inputs": {"a-b": int}}, r"`inputs` field names must be identifiers, .* \(got 'a-b'\)"),
        ({"inputs": {"class": int}}, r"`inputs` field names must be .* \(got 'class'\)"),
        ({"inputs": {1: int}}, r"`inputs` field names must be identifiers, .* \(got 1\)"),
        (
            {"inputs": [("a", float)]},
            r"`inputs` must be a mapping of field name to type"
            r" \(got \[\('a', <class 'float'>\)\]\)",
        ),
        ({}, r"`inputs` and `outputs` must declare at least one field between them \(got none\)"),
        ({"inputs": {}, "outputs": {}}, r"`inputs` and `outputs` must declare at least one .*"),
    ],
)
def test_bad_declaration_leaves_nothing(kwargs: dict[str, object], message: str) -> None:
    """A bad declaration: ConfigurationError naming it, and no segment is created."""
    before = ours()
    with pytest.raises(ConfigurationError, match="^" + message + "$"):
        ProcessImage(**kwargs)  # type: ignore[arg-type]
    assert ours() == before


def test_an_empty_side_is_allowed() -> None:
    """One side may declare no field: it reads as an empty snapshot."""
    with ProcessImage(outputs={"y": float}) as img:
        assert img.inputs.read() == {}
        assert tuple(img.inputs.snapshot()) == ()
        img.inputs.write()
        assert img.outputs.read() == {"y": 0.0}


# -- one writer per side ---------------------------------------------------------------------


def test_second_writer_is_rejected_until_the_first_closes(image: ProcessImage) -> None:
    """A side takes one writer object at a time; closing the writer frees the side."""
    handle = pickle.loads(pickle.dumps(image))
    image.inputs.write(x=1.0)
    handle.outputs.write(y=2.0)
    with pytest.raises(
        ImageError,
        match=rf"^`outputs` of process image '{image.name}' already has a writer"
        rf" \(pid {os.getpid()}\); a side takes one writer at a time",
    ):
        image.outputs.write(y=9.0)
    with pytest.raises(ImageError, match=r"^`inputs` of .* already has a writer"):
        handle.inputs.write(x=9.0)
    assert image.outputs.read() == {"y": 2.0, "m": 0, "ok": False}
    assert handle.inputs.read() == {"x": 1.0, "n": 0, "on": False}
    handle.close()
    image.outputs.write(m=3)  # the side's values carry over to the new writer
    assert image.outputs.read() == {"y": 2.0, "m": 3, "ok": False}


# -- lifetime ---------------------------------------------------------------------------------


def test_close_unlinks_and_is_idempotent() -> None:
    """close() removes the segment from /dev/shm; again is a no-op; later use is an error."""
    img = ProcessImage(inputs=TYPES)
    path = SHM / img.name
    assert path.exists() and img.creator and not img.closed
    img.inputs.write(x=1.0)
    img.close()
    assert not path.exists() and img.closed
    img.close()
    for use in (img.inputs.read, img.inputs.snapshot, lambda: img.inputs.write(x=2.0)):
        with pytest.raises(
            ImageError, match=rf"^`inputs` of process image '{img.name}' is closed$"
        ):
            use()
    with pytest.raises(ImageError, match=r"^cannot pickle .* it is closed$"):
        pickle.dumps(img)


def test_context_manager_and_collection_unlink() -> None:
    """Leaving ``with`` unlinks; so does garbage collection of a forgotten image."""
    with ProcessImage(inputs=TYPES) as img:
        path = SHM / img.name
        assert path.exists()
    assert not path.exists()
    forgotten = ProcessImage(inputs=TYPES)
    path = SHM / forgotten.name
    del forgotten
    gc.collect()
    assert not path.exists()


def test_handle_shares_the_segment_and_never_unlinks(image: ProcessImage) -> None:
    """A handle sees the creator's writes and vice versa; its close leaves the segment."""
    handle = pickle.loads(pickle.dumps(image))
    assert not handle.creator and handle.name == image.name
    image.inputs.write(x=4.0, on=True)
    handle.outputs.write(m=5)
    assert handle.inputs.read() == {"x": 4.0, "n": 0, "on": True}
    assert image.outputs.read() == {"y": 0.0, "m": 5, "ok": False}
    again = pickle.loads(pickle.dumps(handle))  # a handle passes on as a handle
    assert not again.creator and again.outputs.read()["m"] == 5
    again.close()
    handle.close()
    handle.close()
    assert (SHM / image.name).exists()
    assert image.outputs.read()["m"] == 5


def test_attach_to_a_gone_or_different_segment_fails() -> None:
    """Unpickling after the creator closed, or with another layout: ImageError."""
    img = ProcessImage(inputs=TYPES)
    data = pickle.dumps(img)
    with pytest.raises(ImageError, match=rf"^process image '{img.name}' holds another layout"):
        _attach(img.name, (("x", int),), ())
    img.close()
    with pytest.raises(
        ImageError,
        match=rf"^process image '{img.name}' no longer exists: its creator closed it or exited$",
    ):
        pickle.loads(data)


def test_exit_without_close_unlinks_quietly() -> None:
    """A creator that exits without close() unlinks at exit, with no tracker warning."""
    proc = run_python(
        "import gridtick\n"
        "img = gridtick.ProcessImage(inputs={'x': float})\n"
        "img.inputs.write(x=1.0)\n"
        "print(img.name, flush=True)\n"
    )
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    name = out.strip()
    assert name.startswith("gridtick_")
    assert wait_gone(SHM / name, 5.0)
    assert err == ""


def test_killed_creator_is_cleaned_by_its_resource_tracker() -> None:
    """SIGKILL on the creator: the resource tracker it started unlinks the segment."""
    proc = run_python(
        "import sys, time, gridtick\n"
        "img = gridtick.ProcessImage(inputs={'x': float})\n"
        "print(img.name, flush=True)\n"
        "time.sleep(60)\n"
    )
    assert proc.stdout is not None
    name = proc.stdout.readline().strip()
    assert (SHM / name).exists()
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert wait_gone(SHM / name, 10.0)


# -- other processes --------------------------------------------------------------------------


def test_handle_in_a_fresh_interpreter_neither_unlinks_nor_warns(image: ProcessImage) -> None:
    """A handle unpickled in an unrelated process (its own resource tracker) leaves the segment.

    Attaching with ``SharedMemory(name)`` on 3.11-3.12 would register the segment with
    that process's tracker, which unlinks it, with a "leaked" warning, when it exits.
    """
    image.inputs.write(n=41)
    proc = run_python(
        "import pickle, sys\n"
        "img = pickle.loads(bytes.fromhex(sys.argv[1]))\n"
        "img.outputs.write(m=img.inputs.read()['n'] + 1)\n",
        pickle.dumps(image).hex(),
    )
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert err == ""
    time.sleep(0.2)  # a tracker would unlink just after the process exits
    assert (SHM / image.name).exists()
    assert image.outputs.read()["m"] == 42


ECHO_OUT = {"total": float, "doubled": int, "flag": bool, "rejected": bool}


def test_spawn_child_reads_inputs_and_writes_outputs() -> None:
    """A spawn child gets the image by pickle: reads inputs, writes outputs, never unlinks."""
    with ProcessImage(inputs={"a": float, "b": int, "flag": bool}, outputs=ECHO_OUT) as img:
        img.inputs.write(a=1.5, b=20, flag=True)
        child = SPAWN.Process(target=echo, args=(img,))
        child.start()
        child.join(30)
        assert child.exitcode == 0
        assert img.outputs.read() == {
            "total": 21.5,
            "doubled": 40,
            "flag": False,
            "rejected": True,
        }
        assert (SHM / img.name).exists()
        img.inputs.write(b=21)  # still ours
        assert img.inputs.read() == {"a": 1.5, "b": 21, "flag": True}
    assert not (SHM / img.name).exists()


def test_crashed_child_leaves_nothing_and_frees_its_side() -> None:
    """A child killed after a write: the segment survives, its claim dies, close unlinks."""
    img = ProcessImage(inputs={"a": float}, outputs={"total": float, "flag": bool})
    path = SHM / img.name
    child = SPAWN.Process(target=write_then_die, args=(img,))
    child.start()
    child.join(30)
    assert child.exitcode == -signal.SIGKILL
    assert path.exists()
    assert img.outputs.read() == {"total": 42.0, "flag": True}
    img.outputs.write(total=1.0)  # the dead child's claim is gone
    assert img.outputs.read() == {"total": 1.0, "flag": True}
    img.close()
    assert not path.exists()


def _fork_child(img: ProcessImage) -> None:
    try:
        img.inputs.write(a=9.0)
    except ImageError:
        img.outputs.write(rejected=True)
    img.outputs.write(total=img.inputs.read()["a"] + 1)
    img.close()  # the inherited creator object must not unlink in the child


def test_fork_child_claims_anew_and_does_not_unlink() -> None:
    """Under fork the child drops the parent's claims and its close() does not unlink."""
    with ProcessImage(inputs={"a": float}, outputs={"total": float, "rejected": bool}) as img:
        img.inputs.write(a=2.0)
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore", "This process .* is multi-threaded", DeprecationWarning
            )
            child = multiprocessing.get_context("fork").Process(target=_fork_child, args=(img,))
            child.start()
        child.join(30)
        assert child.exitcode == 0
        assert img.outputs.read() == {"total": 3.0, "rejected": True}
        assert (SHM / img.name).exists()
        img.inputs.write(a=4.0)
        assert img.inputs.read() == {"a": 4.0}


def test_a_writer_dead_mid_write_blocks_no_reader(image: ProcessImage) -> None:
    """Counter odd and copy 0 half-written (a writer killed there): reads get the last write."""
    image.outputs.write(y=1.0, m=1, ok=True)
    side = image.outputs
    side._counter[0] += 1  # the dead writer's first step: readers go to copy 1
    side._copies[0][:] = side._pack(9.0, 9, False)[:8] + bytes(side._copies[0][8:])
    assert side.read() == {"y": 1.0, "m": 1, "ok": True}
    assert tuple(side.snapshot()) == (1.0, 1, True)
    side._counter[0] += 1  # died after its second step: copy 0 complete, copy 1 not
    side._copies[0][:] = side._pack(2.0, 2, False)
    side._copies[1][:] = side._pack(9.0, 9, True)[:8] + bytes(side._copies[1][8:])
    assert side.read() == {"y": 2.0, "m": 2, "ok": False}


def test_a_new_writer_repairs_what_a_dead_writer_left() -> None:
    """The next writer's claim copies the complete copy over the broken one."""
    with ProcessImage(outputs={"y": float, "m": int}) as img:
        handle = pickle.loads(pickle.dumps(img))
        handle.outputs.write(y=1.0, m=1)
        side = img.outputs
        side._counter[0] += 1  # the handle "dies" after its first step
        side._copies[0][:] = side._pack(9.0, 9)[:8] + bytes(side._copies[0][8:])
        handle.close()  # its claim goes, as the kernel drops it for a dead process
        img.outputs.write(m=2)  # claims: repairs from copy 1, then writes
        assert img.outputs.read() == {"y": 1.0, "m": 2}
        assert bytes(side._copies[0]) == bytes(side._copies[1])
        assert side._counter[0] % 2 == 0


# -- the hammer -------------------------------------------------------------------------------


def is_torn(snapshot: tuple[float | int | bool, ...]) -> bool:
    """True unless every field comes from the same write."""
    return tuple(hammer_values(hammer_counter(snapshot)).values()) != tuple(snapshot)


@pytest.mark.realtime
def test_hammer_no_torn_snapshot() -> None:
    """A writer process flat out on 16 fields, a 1 kHz scheduler task reading for 10 s: no tear.

    The control: the same payload unpacked without the seqlock does tear, so the
    check can see one.
    """
    with ProcessImage(inputs={"stop": bool}, outputs=HAMMER_FIELDS) as img:
        writer = SPAWN.Process(target=hammer_writer, args=(img,))
        writer.start()
        try:
            deadline = time.monotonic() + 30
            while img.outputs.read()["f1"] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            seen: set[int] = set()
            torn: list[tuple[object, ...]] = []
            out = img.outputs

            def read_some() -> None:
                for _ in range(5):
                    snaps = (out.snapshot(), tuple(out.read().values()))
                    for snap in snaps:
                        if is_torn(snap):
                            torn.append(snap)
                        seen.add(hammer_counter(snap))

            sched = gridtick.Scheduler(name="image-hammer", logger=NullLogger(), log_window=None)
            sched.add_cyclic(read_some, period=0.001, name="reader")
            asyncio.run(sched.run(duration=10.0))

            raw_torn, raw = 0, 0
            deadline = time.monotonic() + 2.0
            while raw_torn < 10 and time.monotonic() < deadline:
                raw += 1
                raw_torn += is_torn(out._unpack(out._copies[0]))  # no counter check
            img.inputs.write(stop=True)
            writer.join(30)
        finally:
            if writer.is_alive():
                writer.kill()
                writer.join()
        assert writer.exitcode == 0
        stats = sched.stats()["reader"]
        assert stats.cycles >= 1_000  # 10 000 slots; a loaded 2-core VM skips many
        assert torn == []
        assert len(seen) >= 1_000  # reads saw new writes all along
        assert raw_torn >= 1, f"{raw} unprotected reads, none torn: the check cannot see a tear"
        last = hammer_counter(out.snapshot())
        assert last >= max(seen)
