"""A robot-style multi-rate loop: 1 kHz control, 100 Hz estimation, 10 Hz planning.

A simulated cart on a rail (mass plus viscous friction) follows a smooth
back-and-forth trajectory:

* ``planner`` (10 Hz, group "planning") samples the trajectory and publishes a
  constant-acceleration segment for the controller to follow until the next plan.
  It is ``async`` and awaits a slow (simulated) map query each cycle; being in
  its own barrier group, it never holds up the control loop.
* ``estimator`` (100 Hz, group "estimation") runs an alpha-beta filter (a
  fixed-gain Kalman filter) on noisy position measurements.
* ``control`` (1 kHz, group "control") applies a PD law with feed-forward to the
  latest estimate, then integrates the plant over the real elapsed time taken
  from the ``gridtick.Cycle`` (so a late or skipped slot is simulated honestly).

``control`` and ``estimator`` are plain ``def`` functions: pure computation runs
inline in the dispatch pass, with no asyncio task per run.

(To see why the groups matter, put the planner in group "control": the
control task then waits at the planner's barrier and skips ~30 % of its slots.)

The scheduler logs to a JSON-lines file through a structlog logger built here
and passed as ``logger=`` (gridtick never configures structlog globally): a
``cycle_window`` summary per task every second, plus one ``cycle`` event per run
with ``--cycles``. At the end the example prints the tracking error and the
per-task statistics, then audits the log with ``gridtick audit`` (when this
gridtick build has it) and exits with the audit's status.

Run::

    python examples/robot_loop.py                       # 5 s, log in a new temporary directory
    python examples/robot_loop.py --duration 20 --cycles --log /tmp/robot.jsonl
    python examples/robot_loop.py --lead auto           # precision wake: control on the point

With ``--lead auto`` (or a duration such as ``--lead 200us``) the master timer is
armed ahead of each grid point and the wake spins to the point itself
(``Scheduler(lead=...)``); the example then also prints what that cost.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import math
import random
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import structlog

import gridtick

CONTROL_PERIOD_S = 0.001
ESTIMATOR_PERIOD_S = 0.010
PLANNER_PERIOD_S = 0.100
MAX_STEP_S = 0.001  # the plant is integrated in sub-steps no longer than this


@dataclass
class Cart:
    """The simulated plant: a cart of ``mass`` kg with viscous ``friction`` N·s/m."""

    mass: float = 2.0
    friction: float = 1.0
    x: float = 0.0  # m
    v: float = 0.0  # m/s

    def step(self, force: float, dt: float) -> None:
        """Advance ``dt`` seconds with ``force`` held constant (semi-implicit Euler)."""
        n = max(1, math.ceil(dt / MAX_STEP_S))
        h = dt / n
        for _ in range(n):
            self.v += (force - self.friction * self.v) / self.mass * h
            self.x += self.v * h


def trajectory(t: float, amplitude: float = 0.2, freq: float = 0.5) -> tuple[float, float, float]:
    """Reference position, velocity and acceleration at ``t``: 0 → 0.4 m → 0 every 2 s."""
    w = 2 * math.pi * freq
    return (
        amplitude * (1 - math.cos(w * t)),
        amplitude * w * math.sin(w * t),
        amplitude * w * w * math.cos(w * t),
    )


@dataclass
class Segment:
    """A constant-acceleration piece of the trajectory, starting at ``t``."""

    t: float
    x: float
    v: float
    a: float

    def at(self, t: float) -> tuple[float, float, float]:
        h = t - self.t
        return self.x + self.v * h + 0.5 * self.a * h * h, self.v + self.a * h, self.a


@dataclass
class Estimate:
    """Position and velocity estimated at time ``t``."""

    t: float = 0.0
    x: float = 0.0
    v: float = 0.0

    def at(self, t: float) -> tuple[float, float]:
        return self.x + self.v * (t - self.t), self.v


class Robot:
    """The three tasks and the state they share (one event loop: no locks needed)."""

    def __init__(self, *, noise_m: float = 0.002, seed: int = 1) -> None:
        self.cart = Cart()
        self.plan = Segment(0.0, *trajectory(0.0))
        self.estimate = Estimate()
        # Gains for a ~3 Hz closed loop with damping 0.7 (m = 2 kg).
        wn = 2 * math.pi * 3.0
        self.kp = self.cart.mass * wn * wn
        self.kd = 2 * 0.7 * wn * self.cart.mass
        self.alpha, self.beta = 0.7, 0.3
        self.noise_m = noise_m
        self._rng = random.Random(seed)
        self._t0_ns: int | None = None
        self._last_control_ns: int | None = None
        self._last_estimate_ns: int | None = None
        self.error_sq_sum = 0.0
        self.error_max = 0.0
        self.error_count = 0

    def seconds(self, cycle: gridtick.Cycle) -> float:
        """The run's start, in seconds since the first run of any task."""
        if self._t0_ns is None:
            self._t0_ns = cycle.start_ns
        return (cycle.start_ns - self._t0_ns) / 1e9

    def control(self, cycle: gridtick.Cycle) -> None:
        """1 kHz: PD + feed-forward on the estimate, then the plant over the real dt."""
        t = self.seconds(cycle)
        x_sp, v_sp, a_sp = self.plan.at(t)
        x_hat, v_hat = self.estimate.at(t)
        cart = self.cart
        force = (
            cart.mass * a_sp
            + cart.friction * v_sp
            + self.kp * (x_sp - x_hat)
            + self.kd * (v_sp - v_hat)
        )
        if self._last_control_ns is not None:  # real time since the previous run
            cart.step(force, (cycle.start_ns - self._last_control_ns) / 1e9)
        self._last_control_ns = cycle.start_ns
        error = abs(cart.x - x_sp)
        self.error_sq_sum += error * error
        self.error_max = max(self.error_max, error)
        self.error_count += 1

    def estimator(self, cycle: gridtick.Cycle) -> None:
        """100 Hz: alpha-beta filter on a noisy position measurement."""
        t = self.seconds(cycle)
        measured = self.cart.x + self._rng.gauss(0.0, self.noise_m)
        est = self.estimate
        if self._last_estimate_ns is not None:
            dt = (cycle.start_ns - self._last_estimate_ns) / 1e9
            x_pred = est.x + est.v * dt
            residual = measured - x_pred
            est.x = x_pred + self.alpha * residual
            est.v += self.beta * residual / dt
        else:
            est.x = measured
        est.t = t
        self._last_estimate_ns = cycle.start_ns

    async def planner(self, cycle: gridtick.Cycle) -> None:
        """10 Hz: await a slow map query, then publish the next trajectory segment."""
        await asyncio.sleep(0.03)  # stands in for real I/O; the control group keeps ticking
        t = self.seconds(cycle)
        self.plan = Segment(t, *trajectory(t))

    @property
    def tracking_error_rms(self) -> float:
        return math.sqrt(self.error_sq_sum / self.error_count) if self.error_count else 0.0


def json_logger(file: TextIO) -> Any:
    """A structlog logger writing one JSON object per line to ``file`` (no global config)."""
    return structlog.wrap_logger(
        structlog.WriteLogger(file),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    )


def audit(log: Path) -> int:
    """Run ``gridtick audit LOG`` if this gridtick build has it; its exit status, else 0."""
    if importlib.util.find_spec("gridtick._cli.audit") is None:
        print("note: this gridtick build has no `gridtick audit` command yet; audit skipped")
        return 0
    print(f"\n$ gridtick audit {log}", flush=True)
    return subprocess.run([sys.executable, "-m", "gridtick", "audit", str(log)]).returncode


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="seconds (default 5)")
    parser.add_argument(
        "--log",
        type=Path,
        default=None,
        help="JSON-lines log (default: in a new temporary directory)",
    )
    parser.add_argument("--cycles", action="store_true", help="also log every run")
    parser.add_argument("--loop", choices=["auto", "asyncio", "uvloop"], default="auto")
    parser.add_argument(
        "--lead",
        default=None,
        help='precision wake: "auto" or a duration like 200us (default off)',
    )
    args = parser.parse_args()

    made = None
    if args.log is None:  # not the current directory: a checkout's root stays clean
        made = Path(tempfile.mkdtemp(prefix="gridtick-robot-"))
        args.log = made / "robot.jsonl"
        print(f"writing the log to {args.log} (--log PATH to choose)", flush=True)
    robot = Robot()
    with args.log.open("w") as log_file:
        try:
            sched = gridtick.Scheduler(
                name="robot",
                logger=json_logger(log_file),
                log_window=1.0,
                log_cycles=args.cycles,
                lead=args.lead,
            )
        except gridtick.ConfigurationError as exc:
            if made is not None:
                shutil.rmtree(made)  # nothing was logged: leave nothing behind
            parser.error(str(exc))
        sched.add_cyclic(robot.control, period=CONTROL_PERIOD_S, name="control", group="control")
        sched.add_cyclic(
            robot.estimator, period=ESTIMATOR_PERIOD_S, name="estimator", group="estimation"
        )
        sched.add_cyclic(robot.planner, period=PLANNER_PERIOD_S, name="planner", group="planning")
        stats = gridtick.run(sched, duration=args.duration, loop=args.loop)

    print(
        f"tracking error: rms {robot.tracking_error_rms * 1e3:.2f} mm, "
        f"max {robot.error_max * 1e3:.2f} mm over {robot.error_count} control cycles"
    )
    print(gridtick.format_stats(stats))
    if args.lead is not None:
        wake = sched.wake_stats()
        spin = wake.spin or gridtick.Summary.empty()
        lead_us, spin_us = (wake.lead_ns or 0) / 1e3, spin.mean_ns / 1e3
        print(
            f"precision wake: lead {lead_us:.0f} µs, spin {spin_us:.0f} µs per wake "
            f"({spin_us / 10:.0f} % of a core at 1 kHz), "
            f"{wake.preempted_spins} preempted spins, {wake.early_starts} early starts"
        )
    print(f"log: {args.log}")
    return audit(args.log)


if __name__ == "__main__":
    raise SystemExit(main())
