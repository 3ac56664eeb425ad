"""examples/deploy: the systemd template unit is well formed, and two fleet nodes tick in phase."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parent.parent / "examples" / "deploy"
UNIT = DEPLOY / "gridtick@.service"
NODE = DEPLOY / "fleet_node.py"
ANALYZE = shutil.which("systemd-analyze")


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """A unit file as section -> key -> values (keys may repeat), comments and blanks out."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if match := re.fullmatch(r"\[([A-Za-z]+)\]", line):
            current = sections.setdefault(match[1], {})
            continue
        key, sep, value = line.partition("=")
        assert sep and current is not None, f"line {number} is not key=value in a section: {raw}"
        assert re.fullmatch(r"[A-Za-z][A-Za-z0-9]*", key), f"line {number}: bad key {key!r}"
        current.setdefault(key, []).append(value)
    return sections


def test_unit_has_the_fleet_settings() -> None:
    """The template pins per instance, allows SCHED_FIFO, restarts on failure, reads its env."""
    unit = parse_unit(UNIT.read_text(encoding="utf-8"))
    assert set(unit) == {"Unit", "Service", "Install"}
    service = unit["Service"]
    assert service["CPUAffinity"] == ["%i"]
    assert service["LimitRTPRIO"] == ["60"]
    assert service["AmbientCapabilities"] == ["CAP_SYS_NICE"]
    assert service["Restart"] == ["on-failure"]
    assert service["EnvironmentFile"] == ["/etc/gridtick/fleet-%i.env"]
    assert service["ExecStart"][0].endswith("fleet_node.py %i")
    assert "time-sync.target" in unit["Unit"]["After"][0]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_env_file_sets_only_what_the_node_reads() -> None:
    """Every variable of the example env file is one fleet_node.py reads."""
    source = NODE.read_text(encoding="utf-8")
    names = [
        line.split("=", 1)[0]
        for line in (DEPLOY / "fleet-0.env").read_text(encoding="utf-8").splitlines()
        if line and not line.startswith("#")
    ]
    assert names and all(f'"{name}"' in source for name in names), names


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed"
)
def test_systemd_analyze_verifies_an_instance(tmp_path: Path) -> None:
    """`systemd-analyze verify gridtick@1.service` passes with no warning (paths made local)."""
    text = UNIT.read_text(encoding="utf-8")
    text = text.replace("/opt/gridtick/venv/bin/python", sys.executable)
    text = text.replace("/opt/gridtick/fleet_node.py", str(NODE))
    (tmp_path / "gridtick@.service").write_text(text, encoding="utf-8")
    result = subprocess.run(
        [str(ANALYZE), "verify", "--man=no", str(tmp_path / "gridtick@1.service")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout + result.stderr == ""


@pytest.mark.realtime
def test_two_nodes_tick_in_phase_and_audit_together(tmp_path: Path) -> None:
    """Two fleet nodes started 300 ms apart: same slots at nearly the same instants, one audit."""
    logs = [tmp_path / f"node-{i}.jsonl" for i in (0, 1)]
    procs = []
    for i, log in enumerate(logs):
        cmd = [sys.executable, str(NODE), str(i), "--duration", "1.5", "--log", str(log)]
        procs.append(subprocess.Popen([*cmd, "--log-cycles", "--loop", "asyncio"]))
        time.sleep(0.3)
    for proc in procs:
        assert proc.wait(timeout=30) == 0
    starts: list[dict[int, int]] = [{}, {}]
    for i, log in enumerate(logs):
        for line in log.read_text(encoding="utf-8").splitlines():
            event = json.loads(line)
            if event["event"] == "scheduler_started":
                assert (event["timebase"], event["epoch_ns"]) == ("realtime", 0)
            if event["event"] == "cycle" and event["task"] == "control":
                starts[i][event["nominal_ns"]] = event["start_ns"]
    assert all(n % 1_000_000 == 0 for runs in starts for n in runs)  # one realtime lattice
    common = starts[0].keys() & starts[1].keys()
    assert len(common) >= 20  # 1.2 s of overlap at 1 ms; a loaded host skips many
    gaps = sorted(abs(starts[0][k] - starts[1][k]) for k in common)
    assert gaps[len(gaps) // 2] < 5_000_000  # generous: about 100 µs here, not a bound
    merged = tmp_path / "fleet.jsonl"
    merged.write_text("".join(log.read_text(encoding="utf-8") for log in logs), encoding="utf-8")
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(merged), "--max-p99", "1s"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr
    assert "4 task(s) within thresholds" in audit.stdout
