"""The figure tables of the README and the docs, generated from committed benchmark JSON.

Every table of measured figures that has its runs committed under ``docs/img/`` is written
here, between a pair of marker comments in the Markdown::

    <!-- generated: NAME (python benchmarks/tables.py) -->
    ...
    <!-- end generated: NAME -->

Run ``python benchmarks/tables.py`` after committing new runs to rewrite every marked
block; ``--check`` only compares (exit 1 and the names of the stale blocks) and is what
``tests/test_tables.py`` does. The sources:

- ``docs/img/bench.json``: ``gridtick bench --json`` (the A/B of GRID, LEGACY and a bare
  timerfd). Rows are medians over the rounds, ratios the median of each round's own ratio
  to the raw run on the same loop, as ``gridtick bench`` prints them.
- ``docs/img/service_load.json``, ``docs/img/service_load_rerun.json``:
  ``benchmarks/service_load.py --json`` (a 1 kHz task beside a loaded aiohttp service).

The command line shown is read from the runs (``bench_command``, ``service_load_command``);
what a file's JSON cannot say, the date and the machine of the run, is in ``SOURCES``
below: change it with the file.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
IMG = ROOT / "docs" / "img"

SOURCES: dict[str, dict[str, str]] = {
    "bench.json": {  # the command is read from the runs (bench_command)
        "date": "2026-12-13",
        "machine": "the reference VM (2-core x86-64 KVM, Linux 6.18)",
    },
    "service_load.json": {
        "date": "2026-12-16",
        "machine": "the reference VM, shared with other jobs (load average 0.5 to 3)",
    },
    "service_load_rerun.json": {
        "date": "2026-12-23",
        "machine": "the reference VM at a quiet moment",
    },
}

DOCS = (
    "README.md",
    "docs/index.md",
    "docs/concepts.md",
    "docs/benchmarks.md",
    "docs/howto/under-load.md",
)
"""The Markdown files that hold generated blocks (paths from the repository's root)."""

_BLOCK = re.compile(
    r"(?P<open><!-- generated: (?P<name>[a-z0-9-]+) \(python benchmarks/tables\.py\) -->\n)"
    r"(?P<body>.*?)"
    r"(?P<close><!-- end generated: (?P=name) -->)",
    re.S,
)


# --- formatting ----------------------------------------------------------------------------


def us(ns: float, digits: int = 0) -> str:
    """``ns`` in µs below a millisecond, else in ms (one decimal), with its unit."""
    if abs(ns) >= 999_500:
        return f"{ns / 1e6:,.1f} ms"
    return f"{ns / 1e3:,.{digits}f} µs"


def count(value: float) -> str:
    """A whole count with a space between thousands, as the docs write them (4 010)."""
    return f"{value:,.0f}".replace(",", " ")


def drift(ns_per_cycle: float) -> str:
    """A drift per cycle: ``≈ 0`` under 10 ns, else in ns or µs with its sign."""
    if abs(ns_per_cycle) < 10:
        return "≈ 0"
    if abs(ns_per_cycle) >= 1000:
        return f"{ns_per_cycle / 1e3:+,.0f} µs per cycle"
    return f"{ns_per_cycle:+,.0f} ns per cycle"


# --- gridtick bench ------------------------------------------------------------------------


def load(name: str) -> dict[str, Any]:
    """A committed JSON file of ``docs/img``."""
    data: dict[str, Any] = json.loads((IMG / name).read_text(encoding="utf-8"))
    return data


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


@dataclass(frozen=True)
class BenchRow:
    """One (mode, loop) of a ``gridtick bench`` run: medians over its rounds."""

    mode: str
    loop: str
    rounds: int
    cycles: float
    p50: float
    p99: float
    p999: float
    max: float
    drift: float
    final: float
    skipped: float
    cpu: float
    p50_ratio: float | None
    p99_ratio: float | None


def bench_rows(data: dict[str, Any]) -> list[BenchRow]:
    """The rows ``gridtick bench`` prints for these runs, in run order (same summary rule)."""
    runs = data["runs"]
    raw = {(r.get("round", 1), r["loop"]): r for r in runs if r["mode"] == "raw"}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["mode"], r["loop"]), []).append(r)
    rows = []
    for (mode, loop), members in groups.items():
        ratios: dict[str, float | None] = {}
        for q in ("p50", "p99"):
            each = [
                r["lateness_ns"][q] / raw[(r.get("round", 1), loop)]["lateness_ns"][q]
                for r in members
                if (r.get("round", 1), loop) in raw
            ]
            ratios[q] = _median(each) if each else None
        rows.append(
            BenchRow(
                mode=mode,
                loop=loop,
                rounds=len(members),
                cycles=_median([r["cycles"] for r in members]),
                p50=_median([r["lateness_ns"]["p50"] for r in members]),
                p99=_median([r["lateness_ns"]["p99"] for r in members]),
                p999=_median([r["lateness_ns"]["p999"] for r in members]),
                max=_median([r["lateness_ns"]["max"] for r in members]),
                drift=_median([r["drift_ns_per_cycle"] for r in members]),
                final=_median([r["final_lateness_ns"] for r in members]),
                skipped=_median([r["skipped_slots"] for r in members]),
                cpu=_median([r["cpu_ns_per_cycle"] for r in members]),
                p50_ratio=ratios["p50"],
                p99_ratio=ratios["p99"],
            )
        )
    return rows


def _row(rows: list[BenchRow], mode: str, loop: str) -> BenchRow:
    for row in rows:
        if (row.mode, row.loop) == (mode, loop):
            return row
    raise KeyError(f"no {mode}/{loop} run in the bench JSON")


_BENCH_DEFAULTS = {"modes": "grid,grid+lead,legacy,raw", "loops": "asyncio,uvloop"}


def bench_command(data: dict[str, Any]) -> str:
    """The ``gridtick bench`` command line that makes runs like these (non-defaults only)."""
    runs = data["runs"]
    first = runs[0]
    args = ["gridtick bench"]
    if first["period_ns"] != 1_000_000:
        args.append(f"--period {first['period_ns'] // 1000}us")
    args.append(f"--duration {first['duration_ns'] / 1e9:g}s")
    args.append(f"--rounds {max(r.get('round', 1) for r in runs)}")
    modes = ",".join(dict.fromkeys(r["mode"] for r in runs))
    loops = ",".join(dict.fromkeys(r["loop"] for r in runs))
    if modes != _BENCH_DEFAULTS["modes"]:
        args.append(f"--mode {modes}")
    if loops != _BENCH_DEFAULTS["loops"]:
        args.append(f"--loop {loops}")
    tasks = max(r["tasks"] for r in runs)
    if tasks != 1:
        args.append(f"--tasks {tasks}")
    return " ".join([*args, "--json docs/img/bench.json"])


def _bench_run(data: dict[str, Any]) -> str:
    """What the bench JSON is: period, run length, rounds, Python, date and machine."""
    runs = data["runs"]
    rounds = max(r.get("round", 1) for r in runs)
    first = runs[0]
    source = SOURCES["bench.json"]
    what = (
        f"period {first['period_ns'] / 1e6:g} ms, {first['duration_ns'] / 1e9:g} s per run "
        f"({count(first['duration_ns'] // first['period_ns'])} slots), "
        + ("one round" if rounds == 1 else f"median of {rounds} interleaved rounds")
    )
    return (
        f"`{bench_command(data)}` ({what}; Python {first['python']}, {source['date']}, "
        f"{source['machine']}; the runs are in `docs/img/bench.json`)"
    )


def _unbounded(row: BenchRow, seconds: float) -> str:
    return f"— (grows: {us(row.final)} after {seconds:g} s)"


def why_table(data: dict[str, Any]) -> str:
    """The README's and the home page's table: the ways to write a 1 ms loop, asyncio."""
    rows = bench_rows(data)
    legacy, raw, grid = (_row(rows, m, "asyncio") for m in ("legacy", "raw", "grid"))
    seconds = data["runs"][0]["duration_ns"] / 1e9
    times = "\u00d7"  # the multiplication sign
    lines = [
        f"Measured with {_bench_run(data)}, on asyncio:",
        "",
        "| way | p50 | p99 | drift |",
        "| --- | --- | --- | --- |",
        "| `loop.call_at(loop.time() + period)` re-armed after each run (gridtick LEGACY) "
        f"| {_unbounded(legacy, seconds)} | — | **{drift(legacy.drift)}**, unbounded |",
        "| bare timerfd (`TFD_TIMER_ABSTIME`) read from `loop.add_reader` "
        f"| {us(raw.p50)} | {us(raw.p99)} | {drift(raw.drift)} |",
        "| **gridtick GRID** (timerfd, barrier, telemetry) "
        f"| **{us(grid.p50)}** | **{us(grid.p99)}** | **{drift(grid.drift)}** |",
    ]
    loops = sorted({r.loop for r in rows} - {"asyncio"})
    ratio = [
        f"GRID costs {grid.p50_ratio:.2f}{times} the bare loop's p50 on asyncio"
        f" and {(grid.cpu - raw.cpu) / 1e3:.0f} µs of CPU per cycle more"
    ]
    for loop in loops:
        g, r = _row(rows, "grid", loop), _row(rows, "raw", loop)
        lines += [
            "",
            f"On {loop}: bare timerfd {us(r.p50)} / {us(r.p99)}, GRID {us(g.p50)} / "
            f"{us(g.p99)} (p50 / p99).",
        ]
        ratio.append(f"{g.p50_ratio:.2f}{times} and {(g.cpu - r.cpu) / 1e3:.0f} µs on {loop}")
    lines += ["", "; ".join(ratio) + "."]
    return "\n".join(lines)


def legacy_cost(data: dict[str, Any]) -> str:
    """The concepts page's sentence on what LEGACY's relative re-arming costs."""
    legacy = _row(bench_rows(data), "legacy", "asyncio")
    period_ns = data["runs"][0]["period_ns"]
    behind_s = legacy.drift * 60e9 / period_ns / 1e9
    return (
        f"Measured with {_bench_run(data)}: {drift(legacy.drift)} at a "
        f'{period_ns / 1e6:g} ms period on asyncio, so a "{period_ns / 1e6:g} ms" loop is '
        f"about {behind_s:.1f} s behind after a minute."
    )


def bench_table(data: dict[str, Any]) -> str:
    """The full table of Benchmarks, as ``gridtick bench --wide`` shows it."""
    rows = bench_rows(data)
    lines = [
        f"Measured with {_bench_run(data)}:",
        "",
        "| mode | loop | p50 µs | p99 µs | p99.9 µs | max µs | drift ns/cycle | final µs "
        "| skipped | CPU µs/cycle | p50 x raw | p99 x raw |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def ratio(value: float | None) -> str:
        return "—" if value is None else f"{value:.2f}x"

    for r in rows:
        lines.append(
            f"| {r.mode} | {r.loop} | {r.p50 / 1e3:,.1f} | {r.p99 / 1e3:,.1f} "
            f"| {r.p999 / 1e3:,.1f} | {r.max / 1e3:,.1f} | {r.drift:+,.1f} "
            f"| {r.final / 1e3:,.1f} | {r.skipped:g} | {r.cpu / 1e3:,.1f} "
            f"| {ratio(r.p50_ratio)} | {ratio(r.p99_ratio)} |"
        )
    return "\n".join(lines)


# --- benchmarks/service_load.py ------------------------------------------------------------


def _load_cell(values: list[float], fmt: Callable[[float], str]) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return fmt(med)
    return f"{fmt(med)} [{fmt(min(values))}, {fmt(max(values))}]"


_LOAD_DEFAULTS: dict[str, Any] = {
    "rounds": 3,
    "clients": "1,4,16",
    "setups": "shared,thread,process",
    "priority": None,
    "fifo_only": False,
    "burn_us": 300,
    "loop": "asyncio",
}


def service_load_command(name: str, options: dict[str, Any]) -> str:
    """The ``benchmarks/service_load.py`` command line of a run, from its saved options."""
    args = ["python benchmarks/service_load.py", f"--duration {options['duration']:g}"]
    for key, default in _LOAD_DEFAULTS.items():
        value = options.get(key, default)
        flag = "--" + key.replace("_", "-")
        if value == default:
            continue
        args.append(flag if value is True else f"{flag} {value}")
    return " ".join([*args, f"--json docs/img/{name}"])


def service_load_table(name: str) -> str:
    """``benchmarks/service_load.py --table FILE`` of a committed run, with its source."""
    data = load(name)
    runs = data["runs"]
    keys: list[tuple[int, str, int | None]] = []
    for r in runs:
        key = (r["clients"], r["setup"], r["priority"])
        if key not in keys:
            keys.append(key)
    source = SOURCES[name]
    command = service_load_command(name, data["options"])
    lines = [
        f"`{command}`, {source['date']}, {source['machine']}; median [min, max] over the rounds:",
        "",
        "| clients | set-up | p50 | p99 | p99.9 | skipped of slots | req/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for clients, setup, prio in keys:
        label = setup + (f" + FIFO {prio}" if prio else "")
        ok = [
            r
            for r in runs
            if (r["clients"], r["setup"], r["priority"]) == (clients, setup, prio)
            and r["status"] == "ok"
        ]
        if not ok:
            lines.append(f"| {clients} | {label} | n/a | n/a | n/a | n/a | n/a |")
            continue

        def col(field: str, fmt: Callable[[float], str], runs: list[dict[str, Any]] = ok) -> str:
            return _load_cell([r[field] for r in runs], fmt)

        skipped = col("skipped", lambda v: f"{v:.0f}")
        slots = statistics.median(r["slots"] for r in ok)
        pct = 100.0 * statistics.median(r["skipped"] for r in ok) / slots
        rate = col("req_per_s", lambda v: f"{v:.0f}") if clients else "—"
        lines.append(
            f"| {clients} | {label} | {col('p50_ns', us)} | {col('p99_ns', us)} | "
            f"{col('p999_ns', us)} | {skipped} of {slots:.0f} ({pct:.1f} %) | {rate} |"
        )
    return "\n".join(lines)


def _load_medians(name: str, clients: int, setup: str, prio: int | None) -> dict[str, float]:
    ok = [
        r
        for r in load(name)["runs"]
        if (r["clients"], r["setup"], r["priority"]) == (clients, setup, prio)
        and r["status"] == "ok"
    ]
    if not ok:
        raise KeyError(f"no ok run of {setup} (priority {prio}, {clients} clients) in {name}")
    fields = ("p50_ns", "p99_ns", "skipped", "slots", "req_per_s")
    return {f: float(statistics.median(r[f] for r in ok)) for f in fields}


def load_summary(name: str) -> str:
    """The README's sentence on the three set-ups under 16 clients, from one committed run."""
    source = SOURCES[name]
    parts = []
    for setup, prio, label in (
        ("shared", None, "shared loop"),
        ("thread", 50, "own thread + FIFO 50"),
        ("process", 50, "`Worker` + FIFO 50"),
    ):
        m = _load_medians(name, 16, setup, prio)
        pct = 100.0 * m["skipped"] / m["slots"]
        parts.append(
            f"{label} {count(m['skipped'])} of {count(m['slots'])} slots skipped "
            f"({pct:.1f} %), p99 {us(m['p99_ns'])}, {count(m['req_per_s'])} req/s"
        )
    idle = _load_medians(name, 0, "shared", None)
    return (
        f"Beside an aiohttp server with 16 clients and 300 µs of CPU per request (medians of "
        f"`{service_load_command(name, load(name)['options'])}`, {source['date']}, "
        f"{source['machine']}; the runs are in "
        f"`docs/img/{name}`): " + "; ".join(parts) + f". The idle shared loop's p99 was "
        f"{us(idle['p99_ns'])}."
    )


# --- the blocks ----------------------------------------------------------------------------

TABLES: dict[str, Callable[[], str]] = {
    "why": lambda: why_table(load("bench.json")),
    "bench": lambda: bench_table(load("bench.json")),
    "legacy-cost": lambda: legacy_cost(load("bench.json")),
    "service-load": lambda: service_load_table("service_load.json"),
    "service-load-rerun": lambda: service_load_table("service_load_rerun.json"),
    "load-summary": lambda: load_summary("service_load_rerun.json"),
}


def update(text: str, tables: dict[str, str] | None = None) -> str:
    """``text`` with every generated block rewritten from its JSON (unknown names raise)."""
    rendered = tables if tables is not None else {}

    def body(match: re.Match[str]) -> str:
        name = match["name"]
        if name not in TABLES:
            raise KeyError(f"unknown generated block {name!r} (known: {', '.join(TABLES)})")
        if name not in rendered:
            rendered[name] = TABLES[name]()
        return f"{match['open']}\n{rendered[name]}\n\n{match['close']}"

    return _BLOCK.sub(body, text)


def blocks(text: str) -> list[str]:
    """The names of the generated blocks in ``text``, in order."""
    return [m["name"] for m in _BLOCK.finditer(text)]


def stale(root: Path = ROOT) -> list[str]:
    """``file: block`` for every generated block that differs from its JSON."""
    out = []
    tables: dict[str, str] = {}
    for rel in DOCS:
        text = (root / rel).read_text(encoding="utf-8")
        fresh = update(text, tables)
        if fresh != text:
            old = {m["name"]: m["body"] for m in _BLOCK.finditer(text)}
            new = {m["name"]: m["body"] for m in _BLOCK.finditer(fresh)}
            out += [f"{rel}: {name}" for name in old if old[name] != new[name]]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 if stale")
    args = parser.parse_args(argv)
    if args.check:
        out = stale()
        for line in out:
            print(f"stale: {line} (run python benchmarks/tables.py)", file=sys.stderr)
        return 1 if out else 0
    tables: dict[str, str] = {}
    for rel in DOCS:
        path = ROOT / rel
        text = path.read_text(encoding="utf-8")
        fresh = update(text, tables)
        if fresh != text:
            path.write_text(fresh, encoding="utf-8")
            print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
