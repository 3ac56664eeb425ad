"""A flag's value that starts with ``-`` reaches the flag's own check (bench and audit)."""

from __future__ import annotations

from pathlib import Path

import pytest

from auditlogs import grid_log
from gridtick._cli import main


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--period", "-1ms"], "`--period` must be positive (got '-1ms')"),
        (["--per", "-1ms"], "`--period` must be positive (got '-1ms')"),  # an abbreviation
        (["--duration", "-1s"], "`--duration` must be positive (got '-1s')"),
        (["--duration", "-.5"], "`--duration` must be positive (got '-.5')"),
        (["--lead", "-5us"], "`--lead` must be positive (got '-5us')"),
        (["--slack", "-1us"], "`--slack` must be positive (got '-1us')"),
        (["--tasks", "-3"], "`--tasks` must be >= 1 (got '-3')"),
        (["--rounds", "-1x"], "`--rounds` must be an integer (got '-1x')"),
        (["--cpu", "-1"], "`--cpu` must be >= 0 (got '-1')"),
        (["--cpu-latency", "-5us"], "`--cpu-latency` must be an integer (got '-5us')"),
        (["--fifo", "-5"], "`--fifo` must be in [1, 99] (got '-5')"),
        (["--mode", "-grid"], "`--mode` must be a comma-separated list of"),
        (["--loop", "-asyncio"], "`--loop` must be a comma-separated list of"),
    ],
)
def test_bench_negative_values_get_our_error(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--period -1ms`` and the like: exit 2, one line naming the flag, value and rule."""
    mode = [] if "--mode" in argv else ["--mode", "raw"]
    assert main(["bench", *mode, *argv]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"gridtick bench: error: {message}"), line


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--max-p99", "-1ms"], "`--max-p99` must be positive (got '-1ms')"),
        (["--max-drift", "-1e3"], "`--max-drift` must be a finite number of ns/cycle >= 0"),
        (["--max-drift", "-5"], "`--max-drift` must be a finite number of ns/cycle >= 0"),
        (["--max-skipped", "-1"], "`--max-skipped` must be >= 0 (got '-1')"),
        (["--max-faults", "-2x"], "`--max-faults` must be an integer (got '-2x')"),
        (["--max-overruns", "-1"], "`--max-overruns` must be >= 0 (got '-1')"),
        (["--jobs", "-2"], "`--jobs` must be >= 1 (got '-2')"),
        (["--task", "-x"], "`--task` '-x' matches no task in the logs"),
    ],
)
def test_audit_negative_values_get_our_error(
    tmp_path: Path, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--max-p99 -1ms`` and the like: exit 2, one line naming the flag, value and rule."""
    log = grid_log(tmp_path / "g.log")
    assert main(["audit", str(log), *argv]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"gridtick audit: error: {message}"), line


def test_a_missing_value_is_still_missing(capsys: pytest.CaptureFixture[str]) -> None:
    """A flag followed by another flag did not get a value: argparse's error, not a value
    named ``--duration``."""
    assert main(["bench", "--period", "--duration", "1s"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "argument --period: expected one argument" in line


@pytest.mark.parametrize("command", ["bench", "audit"])
def test_an_unknown_flag_names_its_subcommand(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``gridtick audit --bogus`` is refused as the audit's error, pointing at its --help."""
    logs = [str(grid_log(tmp_path / "g.log"))] if command == "audit" else []
    assert main([command, *logs, "--bogus"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (
        f"gridtick {command}: error: unrecognized arguments: --bogus"
        f" (see gridtick {command} --help)"
    ), line


def test_an_unknown_flag_before_the_subcommand_is_the_main_parsers(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``gridtick --bogus`` is refused by ``gridtick`` itself."""
    assert main(["--bogus"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == "gridtick: error: unrecognized arguments: --bogus (see gridtick --help)"
