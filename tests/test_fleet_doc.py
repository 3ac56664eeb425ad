"""docs/howto/fleet.md's install steps work when followed, in a temporary root."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FLEET = ROOT / "docs" / "howto" / "fleet.md"
DEPLOY = ROOT / "examples" / "deploy"
NOT_RUN = ("useradd", "pip install", "systemctl")
"""What a test cannot do: add a system user, install from an index, start units."""


def install_commands() -> list[str]:
    """The `$` lines of the fleet how-to's console block that installs the nodes."""
    blocks = re.findall(r"```console\n(.*?)```", FLEET.read_text(encoding="utf-8"), re.S)
    (block,) = [b for b in blocks if "systemd-analyze verify" in b]
    return [line[2:] for line in block.splitlines() if line.startswith("$ ")]


def env_values(path: Path) -> dict[str, str]:
    """An environment file's variables (comments out)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    pairs = (line.split("=", 1) for line in lines if line and not line.startswith("#"))
    return {key: value for key, value in pairs}


def in_root(command: str, root: Path) -> str:
    """``command`` without sudo, its /etc, /opt and /var paths moved under ``root``."""
    command = re.sub(r"\bsudo ", "", command)
    return re.sub(r"(?<=[\s'\"])/(etc|opt|var)/", f"{root}/\\1/", command)


def test_install_steps_make_what_the_unit_needs(tmp_path: Path) -> None:
    """Following the steps: env files as the scrape config expects, venv, app, a unit that
    `systemd-analyze verify` accepts silently."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:  # .ci/run installs it (the systemd package)
        pytest.fail("systemd-analyze is not installed; apt-get install systemd")
    commands = install_commands()
    skipped = [c for c in commands if any(word in c for word in NOT_RUN)]
    assert len(skipped) == len(NOT_RUN), skipped  # one of each: a new step must be handled
    root = tmp_path / "root"
    unit = root / "etc/systemd/system/gridtick@.service"
    verified = False
    for command in commands:
        if command in skipped:
            continue
        shell = in_root(command, root)
        if "systemd-analyze verify" in command:
            # What the unit names must exist where the steps put it ...
            exec_start = re.search(r"^ExecStart=(\S+) (\S+)", unit.read_text(), re.M)
            assert exec_start is not None
            for path in exec_start.groups():
                assert (root / path.lstrip("/")).exists(), path
            # ... and is then seen as from the root, as a chroot would see it.
            unit.write_text(unit.read_text().replace("/opt/", f"{root}/opt/"))
            verified = True
        result = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", shell],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert result.returncode == 0, f"{command}\n{result.stdout}{result.stderr}"
        if "systemd-analyze verify" in command:
            assert result.stdout + result.stderr == ""
    assert verified

    env0, env1 = (env_values(root / f"etc/gridtick/fleet-{i}.env") for i in (0, 1))
    assert env0 == env_values(DEPLOY / "fleet-0.env")
    assert env1 == {
        **env0,
        "GRIDTICK_INSTANCE": "1",
        "GRIDTICK_CPUS": "1",
        "GRIDTICK_METRICS_PORT": "9401",
        "GRIDTICK_LOG": "/var/log/gridtick/node-1.jsonl",
    }
    assert env1["GRIDTICK_PRIORITY"] == env0["GRIDTICK_PRIORITY"] == "50"
    scraped = re.search(r"targets: \[(.*?)\]", FLEET.read_text(encoding="utf-8"))
    assert scraped is not None
    ports = {target.rsplit(":", 1)[1] for target in scraped[1].split(", ")}
    assert ports == {env0["GRIDTICK_METRICS_PORT"], env1["GRIDTICK_METRICS_PORT"]}

    venv_python = root / "opt/gridtick/venv/bin/python"
    prefix = subprocess.run(
        [str(venv_python), "-c", "import sys; print(sys.prefix)"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert prefix.stdout.strip() == str(root / "opt/gridtick/venv")
    assert (root / "opt/gridtick/venv/bin/pip").exists()  # the step the test does not run
    app = root / "opt/gridtick/fleet_node.py"
    assert app.read_bytes() == (DEPLOY / "fleet_node.py").read_bytes()


def listening(port: int) -> set[str]:
    """The local IPv4 addresses a TCP socket listens on at ``port`` (from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:
            found.add(".".join(str(int(addr[i : i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.mark.parametrize(
    "extra, expected", [([], "127.0.0.1"), (["--metrics-addr", "0.0.0.0"], "0.0.0.0")]
)
def test_node_serves_metrics_on_loopback_unless_told(
    tmp_path: Path, extra: list[str], expected: str
) -> None:
    """fleet_node.py's metrics listen on 127.0.0.1 by default; --metrics-addr changes it."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GRIDTICK_")}
    cmd = [sys.executable, str(DEPLOY / "fleet_node.py"), "0", "--duration", "30"]
    cmd += ["--metrics-port", str(port), "--log", str(tmp_path / "node.jsonl"), *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 25
        while not listening(port) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert listening(port) == {expected}
        # the metrics listen before gridtick.run installs its SIGTERM handler: wait for the
        # scheduler to start, so the SIGTERM below is the clean stop it tests
        log = tmp_path / "node.jsonl"
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and "scheduler_started" in log.read_text():
                break
            time.sleep(0.1)
    finally:
        proc.terminate()  # SIGTERM: gridtick.run stops cleanly
        assert proc.wait(timeout=30) == 0
