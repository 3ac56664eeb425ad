"""``gridtick bench`` and the CLI entry point (``gridtick._cli``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import pytest

import gridtick
from gridtick._cli import _bench_worker, bench, main

RUN_KEYS = {
    "mode",
    "loop",
    "period_ns",
    "cycles",
    "lateness_ns",
    "drift_ns_per_cycle",
    "drift_ci_ns_per_cycle",
    "final_lateness_ns",
    "skipped_slots",
    "cpu_ns_per_cycle",
}


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --- entry point -------------------------------------------------------------------------


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    """``--version`` prints gridtick.__version__ and exits 0."""
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gridtick {gridtick.__version__}"


def test_no_command_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    """No subcommand shows the usage and exits 2."""
    assert main([]) == 2
    assert "bench" in capsys.readouterr().err


def test_audit_is_wired(monkeypatch: pytest.MonkeyPatch) -> None:
    """``gridtick audit`` hands its flags to gridtick._cli.audit's add_arguments and run."""
    seen: dict[str, Any] = {}
    fake = types.ModuleType("gridtick._cli.audit")

    def add_arguments(parser: Any) -> None:
        parser.add_argument("log")

    def run(args: Any) -> int:
        seen["log"] = args.log
        return 1

    fake.add_arguments = add_arguments  # type: ignore[attr-defined]
    fake.run = run  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "gridtick._cli.audit", fake)
    assert main(["audit", "some.log"]) == 1
    assert seen == {"log": "some.log"}


def test_audit_missing_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without gridtick._cli.audit, ``audit`` fails in one line (exit 2); bench still works."""
    monkeypatch.setitem(sys.modules, "gridtick._cli.audit", None)
    assert main(["audit", "x.log"]) == 2
    assert "no `audit` command" in _one_error_line(capsys.readouterr().err)
    assert main(["bench", "--period", "0"]) == 2  # bench's parser still builds


# --- flag validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--period", "0"], "`--period` must be positive (got '0')"),
        (["--period=-1ms"], "`--period` must be positive (got '-1ms')"),
        (["--period", "nan"], "`--period` must be finite (got 'nan')"),
        (["--period", "fast"], "`--period` must be a number with an optional unit"),
        (["--duration", "1ks"], "`--duration` has an unknown unit 'ks'"),
        (["--duration", "100us"], "`--duration` must be at least one `--period`"),
        (
            ["--mode", "grid,turbo"],
            "`--mode` must be a comma-separated list of grid, grid+lead, legacy",
        ),
        (["--lead", "soon"], "`--lead` must be a number with an optional unit"),
        (["--lead=-5us"], "`--lead` must be positive (got '-5us')"),
        (["--lead", "1ms"], "`--lead` must be shorter than `--period` (got '1ms')"),
        (["--cpu-latency", "-1"], "`--cpu-latency` must be >= 0 (got '-1')"),
        (["--mode", "raw,raw"], "`--mode` must not repeat an entry"),
        (["--loop", "trio"], "`--loop` must be a comma-separated list of asyncio, uvloop"),
        (["--tasks", "0"], "`--tasks` must be >= 1 (got '0')"),
        (["--rounds", "0"], "`--rounds` must be >= 1 (got '0')"),
        (["--tasks", "many"], "`--tasks` must be an integer (got 'many')"),
        (["--cpu", "-1"], "`--cpu` must be >= 0 (got '-1')"),
        (["--cpu", "4096"], "`--cpu` must be one of the CPUs this process may use"),
        (["--fifo", "0"], "`--fifo` must be in [1, 99] (got '0')"),
        (["--plot", "out.jpg"], "`--plot` must end in one of .png, .svg, .pdf"),
        (["--json", "/nonexistent-dir/x.json"], "`--json` must be in an existing directory"),
    ],
)
def test_bad_flag_is_one_line_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A bad value exits 2 before any run, with one line naming the flag and the rule."""
    mode = [] if "--mode" in argv else ["--mode", "raw"]
    assert main(["bench", *mode, *argv]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"gridtick bench: error: {message}")


def test_unknown_flag_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    """An unknown flag is argparse's error, but on one line and with exit 2."""
    assert main(["bench", "--turbo"]) == 2
    assert "unrecognized arguments: --turbo" in _one_error_line(capsys.readouterr().err)


def test_bad_flag_via_python_m() -> None:
    """``python -m gridtick`` reports a bad flag in one line, exit 2, no traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", "gridtick", "bench", "--period", "0.5ns"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert _one_error_line(proc.stderr) == (
        "gridtick bench: error: `--period` must be a whole number of nanoseconds (got '0.5ns')"
    )
    assert proc.stdout == ""


def test_plot_without_matplotlib(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """``--plot`` without matplotlib says how to install it, exit 2, before any run."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert main(["bench", "--mode", "raw", "--plot", str(tmp_path / "p.png")]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line == (
        "gridtick bench: error: `--plot` needs matplotlib, which is not installed: "
        "pip install 'gridtick[plot]'"
    )


def test_explicit_uvloop_missing(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Asking for ``--loop uvloop`` without uvloop installed is an error (exit 2)."""
    monkeypatch.setitem(sys.modules, "uvloop", None)
    assert main(["bench", "--mode", "raw", "--loop", "uvloop"]) == 2
    assert "pip install 'gridtick[uvloop]'" in _one_error_line(capsys.readouterr().err)


# --- SCHED_FIFO without permission ---------------------------------------------------------


def _deny(*_args: object) -> None:
    raise PermissionError(1, "Operation not permitted")


def test_worker_fifo_permission_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The worker turns a SCHED_FIFO PermissionError into a JSON error and exit 2."""
    monkeypatch.setattr(os, "sched_setscheduler", _deny)
    argv = ["--mode", "raw", "--loop", "asyncio", "--period-ns", "1000000"]
    assert _bench_worker.main([*argv, "--duration-ns", "10000000", "--fifo", "10"]) == 2
    error = json.loads(capsys.readouterr().out)["error"]
    assert error.startswith("`--fifo` needs permission to use SCHED_FIFO (got 10)")


_DENYING_WORKER = """
import os, sys
def deny(*args):
    raise PermissionError(1, "Operation not permitted")
os.sched_setscheduler = deny
from gridtick._cli import _bench_worker
raise SystemExit(_bench_worker.main(sys.argv[1:]))
"""


def test_bench_fifo_permission_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``bench --fifo`` without permission: one clear line, exit 2, no traceback."""
    real = bench._worker_command

    def denying(config: _bench_worker.WorkerConfig) -> list[str]:
        return [sys.executable, "-c", _DENYING_WORKER, *real(config)[3:]]

    monkeypatch.setattr(bench, "_worker_command", denying)
    assert main(["bench", "--mode", "raw", "--loop", "asyncio", "--fifo", "10"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("gridtick bench: error: `--fifo` needs permission to use SCHED_FIFO")


# --- summary helpers -----------------------------------------------------------------------


def test_summarize_nearest_rank() -> None:
    """Percentiles are exact nearest-rank over the series; final is the last value."""
    series = list(range(1, 1001))  # 1..1000
    s = _bench_worker.summarize(series[::-1])
    assert s["cycles"] == 1000
    assert s["lateness_ns"] == {"p50": 500, "p99": 990, "p999": 999, "max": 1000}
    assert s["final_lateness_ns"] == 1
    assert s["drift_ns_per_cycle"] == pytest.approx(-1.0)
    assert s["drift_ci_ns_per_cycle"] == 0.0  # a straight line: no uncertainty


def test_summarize_empty() -> None:
    """No cycles gives nulls, not a crash."""
    s = _bench_worker.summarize([])
    assert s["cycles"] == 0
    assert s["lateness_ns"]["p50"] is None
    assert s["final_lateness_ns"] is None
    assert s["drift_ns_per_cycle"] is s["drift_ci_ns_per_cycle"] is None


def test_downsample_keeps_spikes() -> None:
    """Downsampling keeps at most N points and the extreme value of each bucket."""
    values = [10] * 20_000
    values[12_345] = 5_000_000
    values[777] = -3_000
    xs, ys = _bench_worker.downsample(values, 5000)
    assert len(xs) == len(ys) == 5000
    assert (12_345, 5_000_000) in zip(xs, ys, strict=True)
    assert (777, -3_000) in zip(xs, ys, strict=True)
    assert _bench_worker.downsample([1, 2, 3], 5000) == ([0, 1, 2], [1, 2, 3])


# --- real runs -----------------------------------------------------------------------------


@pytest.mark.realtime
def test_raw_json_schema(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--mode raw --json`` writes SPEC §7's schema with sane values on both loops."""
    out = tmp_path / "bench.json"
    argv = ["bench", "--mode", "raw", "--loop", "asyncio,uvloop", "--duration", "200ms"]
    assert main([*argv, "--rounds", "1", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "raw" in table
    assert "p99.9" in table
    runs = json.loads(out.read_text())["runs"]
    assert [(r["mode"], r["loop"]) for r in runs] == [("raw", "asyncio"), ("raw", "uvloop")]
    for r in runs:
        assert r.keys() >= RUN_KEYS
        assert "series" not in r
        assert r["period_ns"] == 1_000_000
        assert 100 <= r["cycles"] <= 200  # 200 slots; merged ticks make fewer wakes
        lat = r["lateness_ns"]
        assert set(lat) == {"p50", "p99", "p999", "max"}
        assert 0 <= lat["p50"] <= lat["p99"] <= lat["p999"] <= lat["max"]
        assert r["final_lateness_ns"] >= 0
        assert r["skipped_slots"] >= 0
        assert r["cycles"] + r["skipped_slots"] == 200  # every slot accounted for
        assert r["cpu_ns_per_cycle"] > 0
        # phase-locked, so no drift beyond noise: a stall can tilt the slope of 200 cycles
        # (6.3 µs/cycle seen on a loaded host), but its 95 % interval reaches back to 0
        ci = r["drift_ci_ns_per_cycle"]
        assert abs(r["drift_ns_per_cycle"]) - (ci or 0) < 5_000


@pytest.mark.realtime
def test_default_uvloop_missing_is_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """uvloop missing and --loop left at its default: uvloop runs are skipped, with a warning."""
    monkeypatch.setitem(sys.modules, "uvloop", None)
    out = tmp_path / "bench.json"
    argv = ["bench", "--mode", "raw", "--duration", "50ms", "--rounds", "1"]
    assert main([*argv, "--json", str(out)]) == 0
    assert "uvloop is not installed: skipping" in capsys.readouterr().err
    assert [r["loop"] for r in json.loads(out.read_text())["runs"]] == ["asyncio"]


def test_defaults_are_three_interleaved_rounds_of_one_second() -> None:
    """No flags: every mode (grid+lead included) on both loops, 3 rounds of 1 s, lead auto."""
    import argparse

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    plan = bench.plan_from_args(parser.parse_args([]))
    assert (plan.rounds, plan.duration_ns, plan.lead) == (3, 1_000_000_000, "auto")
    assert plan.modes == ("grid", "grid+lead", "legacy", "raw")
    configs = plan.configs()
    per_round = len(plan.loops) * len(plan.modes)
    assert len(configs) == 3 * per_round
    assert [c.mode for c in configs[:4]] == ["grid", "grid+lead", "legacy", "raw"]
    assert sum(c.duration_ns for c in configs) <= 24_000_000_000  # well under a minute


@pytest.mark.realtime
def test_grid_lead_reports_spin_and_early_starts(tmp_path: Path) -> None:
    """grid+lead runs carry the lead, spin per cycle, preempted spins and 0 early starts."""
    out = tmp_path / "bench.json"
    argv = ["bench", "--mode", "grid+lead,raw", "--loop", "asyncio", "--duration", "300ms"]
    assert main([*argv, "--rounds", "1", "--lead", "200us", "--json", str(out)]) == 0
    runs = {r["mode"]: r for r in json.loads(out.read_text())["runs"]}
    lead, raw = runs["grid+lead"], runs["raw"]
    assert lead.keys() >= RUN_KEYS
    assert lead["lead_ns"] == 200_000 and lead["early_starts"] == 0
    assert 0 < lead["spin_ns_per_cycle"] <= 200_000 + 50_000
    assert lead["preempted_spins"] >= 0 and lead["wake"]["spin"]["count"] > 0
    assert raw["lead_ns"] is None and raw["spin_ns_per_cycle"] is None


@pytest.mark.realtime
def test_plot_writes_png(tmp_path: Path) -> None:
    """``--plot`` writes a PNG image."""
    pytest.importorskip("matplotlib")
    png = tmp_path / "bench.png"
    argv = ["bench", "--mode", "raw", "--loop", "asyncio", "--duration", "100ms"]
    assert main([*argv, "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.realtime
def test_grid_vs_legacy(tmp_path: Path) -> None:
    """The A/B shows it: GRID does not drift, LEGACY does; both report scheduler stats."""
    out = tmp_path / "bench.json"
    # One round of 1 s, the length from which a LEGACY run's drift interval is promised to
    # lie beyond the limit (rounds of 300 ms: under a loaded CI host once ±320 µs/cycle).
    argv = ["bench", "--mode", "grid,legacy,raw", "--loop", "asyncio", "--duration", "1s"]
    argv += ["--rounds", "1"]
    assert main([*argv, "--tasks", "3", "--json", str(out)]) == 0
    runs = {r["mode"]: r for r in json.loads(out.read_text())["runs"]}
    grid, legacy = runs["grid"], runs["legacy"]
    for r in (grid, legacy):
        assert r.keys() >= RUN_KEYS
        assert r["tasks"] == 3
        assert r["stats"]["cycles"] == r["cycles"]
        assert r["stats"]["skipped_slots"] == r["skipped_slots"]
        assert r["lateness_ns"]["p50"] >= r["stats"]["lateness"]["p50_ns"] * 0.9  # same order
    assert abs(grid["drift_ns_per_cycle"]) < 5_000
    assert legacy["drift_ns_per_cycle"] > grid["drift_ns_per_cycle"] + 5_000
    # the interval: GRID's holds no drift beyond the audit's default, LEGACY's lies beyond it
    assert abs(grid["drift_ns_per_cycle"]) - grid["drift_ci_ns_per_cycle"] <= 1000
    assert legacy["drift_ns_per_cycle"] - legacy["drift_ci_ns_per_cycle"] > 1000
    assert "drift_ci_ns_per_cycle" in grid["stats"]
    split = grid["stats"]["lateness_split"]  # asyncio: the wakes are probed
    assert split["cycles"] == grid["cycles"]
    assert legacy["stats"]["lateness_split"] is None  # no master-timer ticks to split by


def test_grid_lateness_finds_the_served_points() -> None:
    """A stamp that crossed into the next slot is still measured against the slot served."""
    from gridtick._cli._bench_worker import grid_lateness

    stamps = [1_010, 2_010, 4_001, 4_020, 7_500, 8_010]  # run 3 stamped late; 5, 6 skipped
    assert list(grid_lateness(stamps, 0, 1000, follow_grid=True)) == [10, 10, 1001, 20, 500, 10]
    assert list(grid_lateness([1_010, 2_120], 0, 1000, follow_grid=False)) == [10, 120]


def _fake_run(
    round_: int, mode: str, loop: str, p50: int, p99: int, cpu: int
) -> dict[str, object]:
    return {
        "round": round_,
        "mode": mode,
        "loop": loop,
        "cycles": 1000,
        "lateness_ns": {"p50": p50, "p99": p99, "p999": p99, "max": p99},
        "drift_ns_per_cycle": 0.0,
        "final_lateness_ns": p50,
        "skipped_slots": 0,
        "cpu_ns_per_cycle": cpu,
    }


def test_rounds_summary_takes_medians_and_per_round_ratios() -> None:
    """Each figure is its median over the rounds; a ratio is the median of the rounds'
    ratios to the raw run of the same round, not a ratio of medians."""
    from gridtick._cli.bench import _summarize

    runs = [
        _fake_run(1, "grid", "asyncio", 30_000, 60_000, 40_000),
        _fake_run(1, "raw", "asyncio", 20_000, 40_000, 20_000),
        _fake_run(2, "grid", "asyncio", 50_000, 90_000, 44_000),
        _fake_run(2, "raw", "asyncio", 40_000, 60_000, 21_000),
        _fake_run(3, "grid", "asyncio", 33_000, 66_000, 41_000),
        _fake_run(3, "raw", "asyncio", 30_000, 60_000, 22_000),
    ]
    grid, raw = _summarize(runs)
    assert (grid["mode"], grid["rounds"], raw["mode"]) == ("grid", 3, "raw")
    assert (grid["p50"], grid["p99"], grid["cpu"]) == (33_000, 66_000, 41_000)
    assert grid["p50_ratio"] == pytest.approx(1.25)  # of 1.5, 1.25, 1.1
    assert grid["p99_ratio"] == pytest.approx(1.5)  # of 1.5, 1.5, 1.1
    assert raw["p50_ratio"] == raw["p99_ratio"] == 1.0
    assert grid["host_part"] is None  # no split in these runs (as raw, uvloop, LEGACY)


def test_rounds_summary_takes_the_split_parts_medians() -> None:
    """The host / loop / dispatch columns are the medians of the rounds' mean parts."""
    from gridtick._cli.bench import _summarize

    runs = []
    for round_, (host, loop) in enumerate([(10, 300), (30, 100), (20, 200)], 1):
        run = _fake_run(round_, "grid", "asyncio", 30_000, 60_000, 40_000)
        split = {"host_mean_ns": host, "loop_mean_ns": loop, "dispatch_mean_ns": 5}
        run["stats"] = {"lateness_split": split}
        runs.append(run)
    (grid,) = _summarize(runs)
    assert (grid["host_part"], grid["loop_part"], grid["dispatch_part"]) == (20, 200, 5)


@pytest.mark.realtime
def test_rounds_are_interleaved(tmp_path: Path) -> None:
    """--rounds N runs every (loop, mode) N times, round after round, each run tagged."""
    out = tmp_path / "bench.json"
    argv = ["bench", "--mode", "raw", "--loop", "asyncio,uvloop", "--duration", "50ms"]
    assert main([*argv, "--rounds", "2", "--json", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [(r["round"], r["loop"]) for r in runs] == [
        (1, "asyncio"),
        (1, "uvloop"),
        (2, "asyncio"),
        (2, "uvloop"),
    ]
