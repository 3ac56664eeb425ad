"""Bodies of the child processes in test_image.py (spawn imports this small module)."""

from __future__ import annotations

import os
import signal

import gridtick

# 16 fields of every type, interleaved; each holds a function of one counter k,
# so a snapshot that mixes two writes is detectable (see hammer_values).
HAMMER_FIELDS: dict[str, type] = {
    f"f{i}": (float, int, float, int, bool, float, int, float)[i % 8] for i in range(16)
}


def hammer_values(k: int) -> dict[str, float | int | bool]:
    """The 16 values of write number ``k`` (k >= 1), in field order."""
    out: dict[str, float | int | bool] = {}
    for i, (name, kind) in enumerate(HAMMER_FIELDS.items()):
        out[name] = bool((k >> i) & 1) if kind is bool else kind(k * 16 + i)
    return out


def hammer_counter(snapshot: tuple[float | int | bool, ...]) -> int:
    """The k a snapshot claims to be from (its first int field, f1 = 16k + 1)."""
    return (int(snapshot[1]) - 1) // 16


def echo(image: gridtick.ProcessImage) -> None:
    """Read the inputs, fail to write them (the parent holds them), write the outputs."""
    snap = image.inputs.read()
    try:
        image.inputs.write(a=0.0)
    except gridtick.ImageError:
        rejected = True
    else:
        rejected = False
    image.outputs.write(total=snap["a"] + snap["b"], doubled=snap["b"] * 2, flag=not snap["flag"])
    image.outputs.write(rejected=rejected)
    image.close()  # a handle's close unmaps only


def write_then_die(image: gridtick.ProcessImage) -> None:
    """Claim the outputs with a write, then die by SIGKILL (no cleanup runs)."""
    image.outputs.write(total=42.0, flag=True)
    os.kill(os.getpid(), signal.SIGKILL)


def hammer_writer(image: gridtick.ProcessImage) -> None:
    """Write all 16 outputs as fast as possible until inputs.stop; k counts up from 1."""
    write = image.outputs.write
    stop = image.inputs.snapshot
    k = 0
    while True:
        k += 1
        write(hammer_values(k))
        if not k & 255 and stop().stop:
            return
