"""Small promises of the examples that need no timer: messages, and where logs go."""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def robot_cell(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """examples/robot_cell.py as a module (it imports its controller from examples/)."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    spec = importlib.util.spec_from_file_location("robot_cell_example", EXAMPLES / "robot_cell.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_robot_cell_empty_body_says_which_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    """``{}`` is a JSON object: the answer asks for setpoint and/or mode instead; a body that
    is not an object is told so; either key alone is enough."""
    cell = robot_cell(monkeypatch)
    with pytest.raises(cell.BadRequest) as empty:
        cell.parse_setpoint({})
    assert str(empty.value) == (
        'give `setpoint` (rad) and/or `mode` ("track" or "off"), like {"setpoint": 1.0} '
        "(got an empty object)"
    )
    with pytest.raises(cell.BadRequest) as listed:
        cell.parse_setpoint([1.0])
    assert str(listed.value) == (
        "the body must be a JSON object with `setpoint` and/or `mode`, like "
        '{"setpoint": 1.0} (got [1.0])'
    )
    assert cell.parse_setpoint({"mode": "off"}) == {"mode": cell.MODE_OFF}
    assert cell.parse_setpoint({"setpoint": 0.5}) == {"setpoint": 0.5}


def test_logs_at_the_root_of_a_checkout_are_ignored() -> None:
    """``*.jsonl`` at the root (``--log robot.jsonl`` run from there) is ignored; elsewhere
    it is not."""

    def ignored(path: str) -> bool:
        rc = subprocess.run(
            ["git", "-C", str(ROOT), "check-ignore", "--no-index", "-q", path],
            capture_output=True,
            timeout=30,
            check=False,
        ).returncode
        assert rc in (0, 1), f"git check-ignore failed for {path}"
        return rc == 0

    assert ignored("robot.jsonl") and ignored("gateway.jsonl")
    assert not ignored("docs/robot.jsonl")
