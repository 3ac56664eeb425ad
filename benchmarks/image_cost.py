"""Cost of reading and writing a ``gridtick.ProcessImage`` side, beside alternatives.

Run: ``python benchmarks/image_cost.py [--rounds 21] [--calls 20000]``. A side of
16 fields (6 float, 6 int, 4 bool, interleaved) in one image. Every case runs
``--calls`` times per round; the rounds interleave the cases (so a noisy
neighbour hits all of them alike) and the table shows the median ns per call
over the rounds, with the 25th-75th percentile spread and the fastest round;
the loop's own overhead (an empty call) is not subtracted.

Reads come in two cases, through a second handle attached to the segment (as
a child process reads): *unchanged* (the side was not written since the last
read: ``read()`` copies the dict it built then) and *after a write*: before
each read the writer's counter is moved on by one write's worth (``bump``, its
own row, to subtract), so every read unpacks and builds anew, as beside a
writer that writes at least as often as it is read.

The "alt:" rows are the designs measured against the shipped one, built on the
same segment from the side's private views, every one read after a bump: a
snapshot as ``dict(zip())`` and as a key template copied and updated, instead
of the dict display compiled for the layout; a copy unpacked with
``unpack_from`` at an offset into the whole mapping instead of from its own
view; a reader under a ``multiprocessing.Lock`` instead of the counter; and a
write stripped of the bool check (the same path, to compare like with like)
into two copies (as shipped), into one copy (a plain seqlock) and with
``pack_into`` straight into each copy instead of packing once locally and
copying.
"""

from __future__ import annotations

import argparse
import gc
import multiprocessing
import pickle
import platform
import statistics
import struct
import time
from collections.abc import Callable

import gridtick
from gridtick._isolation._image_segment import CODES, side_offsets

FIELDS: dict[str, type] = {}
for i in range(16):
    FIELDS[f"f{i}"] = (float, int, float, int, bool, float, int, float)[i % 8]


def values(k: int) -> dict[str, float | int | bool]:
    """All 16 fields derived from ``k``."""
    out: dict[str, float | int | bool] = {}
    for name, kind in FIELDS.items():
        i = int(name[1:])
        out[name] = kind(k + i) if kind is not bool else bool((k >> i) & 1)
    return out


def cases(
    image: gridtick.ProcessImage, handle: gridtick.ProcessImage
) -> dict[str, Callable[[], object]]:
    """Name -> a zero-argument call that does one operation."""
    side = image.outputs
    reader = handle.outputs
    full = values(7)
    four = {n: full[n] for n in ("f0", "f1", "f3", "f4")}
    one = {"f0": 1.5}
    names, copies, counter = side._names, side._copies, side._counter
    unpack = side._unpack
    template = dict.fromkeys(names, 0)
    base = image._segment.base
    start = side_offsets(image._spec)[0][1] + 16  # copy 0 of the outputs in the mapping
    stride = -(-len(copies[0]) // 8) * 8  # copy 1 follows, 8-byte aligned
    fmt = struct.Struct("@" + "".join(CODES[k] for k in FIELDS.values()))
    lock = multiprocessing.get_context("spawn").Lock()

    def bump() -> None:
        """Move the counter on as one write does (the copies keep their values)."""
        seq = side._seq + 2
        counter[0] = seq
        side._seq = seq

    def alt_dict_zip() -> dict[str, object]:
        bump()
        seq = counter[0]
        v = unpack(copies[seq & 1])
        if counter[0] != seq:
            seq, v = side._retry()
        return dict(zip(names, v, strict=True))

    def alt_template() -> dict[str, object]:
        bump()
        seq = counter[0]
        v = unpack(copies[seq & 1])
        if counter[0] != seq:
            seq, v = side._retry()
        snap = template.copy()
        snap.update(zip(names, v, strict=True))
        return snap

    build = side._build

    def alt_unpack_from() -> dict[str, object]:
        bump()
        seq = counter[0]
        v = fmt.unpack_from(base, start + (seq & 1) * stride)
        if counter[0] != seq:
            seq, v = side._retry()
        return build(v)

    def alt_locked_read() -> dict[str, object]:
        bump()
        with lock:
            v = unpack(copies[0])
        return build(v)

    side.write(**full)  # claims the side
    read, snapshot = reader.read, reader.snapshot

    def read_after_write() -> object:
        bump()
        return read()

    def snapshot_after_write() -> object:
        bump()
        return snapshot()

    def alt_write(one_copy: bool, pack_into: bool, fields: dict[str, float | int | bool]) -> None:
        """write() without the bool check, as a one-copy seqlock and/or packing in place."""
        new = {**side._current, **fields}
        if len(new) != len(names):
            side._check(fields)
        data = None if pack_into else fmt.pack(*new.values())
        seq = side._seq
        counter[0] = seq + 1
        for copy in copies[:1] if one_copy else copies:
            if data is None:
                fmt.pack_into(copy, 0, *new.values())
            else:
                copy[:] = data
            if not one_copy and copy is copies[0]:
                counter[0] = seq + 2
        if one_copy:
            counter[0] = seq + 2
        side._seq = seq + 2
        side._current = new

    def empty(**fields: object) -> None:
        pass

    w = side.write
    return {
        "empty call (loop overhead)": empty,
        "empty call, 16 kwargs": lambda: empty(**full),
        "bump (one write's counter move)": bump,
        "read() 16 fields, unchanged": read,
        "read() 16 fields, after a write": read_after_write,
        "snapshot() 16 fields, unchanged": snapshot,
        "snapshot() 16, after a write": snapshot_after_write,
        "alt: read as dict(zip())": alt_dict_zip,
        "alt: read as template update": alt_template,
        "alt: read via unpack_from(offset)": alt_unpack_from,
        "alt: read under multiprocessing.Lock": alt_locked_read,
        "write() 1 field": lambda: w(**one),
        "write() 4 fields": lambda: w(**four),
        "write() 16 fields": lambda: w(**full),
        "write(mapping) 1 field": lambda: w(one),
        "write(mapping) 16 fields": lambda: w(full),
        "alt: write(mapping) 16, two copies": lambda: alt_write(False, False, full),
        "alt: write(mapping) 16, one copy": lambda: alt_write(True, False, full),
        "alt: write(mapping) 16, pack_into": lambda: alt_write(False, True, full),
    }


def per_call_ns(fn: Callable[[], object], calls: int) -> float:
    """ns per call of ``fn`` over ``calls`` calls, gc off."""
    gc.disable()
    try:
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        return (time.perf_counter_ns() - t0) / calls
    finally:
        gc.enable()


def main() -> None:
    """Measure interleaved rounds and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=21)
    parser.add_argument("--calls", type=int, default=20_000)
    args = parser.parse_args()
    with gridtick.ProcessImage(inputs={"stop": bool}, outputs=FIELDS) as image:
        handle = pickle.loads(pickle.dumps(image))  # attached, as in a child process
        table = cases(image, handle)
        samples: dict[str, list[float]] = {name: [] for name in table}
        for _ in range(args.rounds):
            for name, fn in table.items():
                samples[name].append(per_call_ns(fn, args.calls))
        handle.close()
    print(
        f"Python {platform.python_version()} on {platform.machine()}, "
        f"{args.rounds} interleaved rounds of {args.calls} calls; ns per call"
    )
    print(f"{'case':40s} {'median':>8s} {'p25':>8s} {'p75':>8s} {'min':>8s}")
    for name, xs in samples.items():
        q = statistics.quantiles(xs, n=4)
        print(f"{name:40s} {statistics.median(xs):8.0f} {q[0]:8.0f} {q[2]:8.0f} {min(xs):8.0f}")


if __name__ == "__main__":
    main()
