"""Handover of a ``placement="one"`` task between ``Local`` replicas, in slots.

    python benchmarks/replica_handover.py [ROUNDS] [PERIOD_MS]

Starts two processes (``tests/replica_children.py``: one scheduler each with
``Local`` on a temporary directory, ``align=True``, one "one" task that writes
every start to a shared file); each round alternates a SIGKILL of the current owner
and a SIGTERM (clean stop) and starts a replacement, then reads the handover: the
slots between the old owner's last start and the next start anywhere. Prints one line
per round and the median and maximum per kind; also checks that no slot started
twice. Default: 10 rounds at 20 ms.
"""

from __future__ import annotations

import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHILD = ROOT / "tests" / "replica_children.py"


def spawn(path: Path, out: Path, period_ms: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), str(path), str(out), str(period_ms), "1"],
        stdout=subprocess.PIPE,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # "running <member>"
    assert line.startswith(b"running"), line
    return proc


def rows(out: Path) -> list[tuple[int, int, int]]:
    result = []
    for line in out.read_text().splitlines():
        _, slot, fence, pid = line.split()
        result.append((int(slot), int(fence), int(pid)))
    return result


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    period_ms = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    gaps: dict[str, list[int]] = {"SIGKILL": [], "SIGTERM": []}
    with tempfile.TemporaryDirectory() as tmp:
        path, out = Path(tmp) / "set", Path(tmp) / "starts.txt"
        procs = [spawn(path, out, period_ms), spawn(path, out, period_ms)]
        try:
            for k in range(rounds):
                time.sleep(0.5)
                owner = rows(out)[-1][2]
                victim = next(p for p in procs if p.pid == owner)
                kind = "SIGKILL" if k % 2 == 0 else "SIGTERM"
                victim.send_signal(signal.SIGKILL if kind == "SIGKILL" else signal.SIGTERM)
                victim.wait()
                deadline = time.monotonic() + 10
                while rows(out)[-1][2] == owner and time.monotonic() < deadline:
                    time.sleep(0.01)
                data = rows(out)
                last = max(slot for slot, _, pid in data if pid == owner)
                first = min(slot for slot, _, pid in data if pid != owner and slot > last)
                gaps[kind].append(first - last - 1)
                print(f"round {k}: {kind:7} handover {first - last - 1} slot(s)", flush=True)
                procs.remove(victim)
                assert victim.stdout is not None
                victim.stdout.close()
                procs.append(spawn(path, out, period_ms))
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
                assert proc.stdout is not None
                proc.stdout.close()
        doubles = [key for key, n in Counter(slot for slot, _, _ in rows(out)).items() if n > 1]
    for kind, values in gaps.items():
        if values:
            print(
                f"{kind}: median {statistics.median(values)} slot(s), max {max(values)} "
                f"over {len(values)} rounds at {period_ms} ms"
            )
    print(f"slots started twice: {len(doubles)}")


if __name__ == "__main__":
    main()
