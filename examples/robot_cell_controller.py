"""The 1 kHz controller of ``robot_cell.py``, built inside a ``gridtick.Worker``'s process.

``build(image)`` is the worker's target (``"robot_cell_controller:build"``): the
child process imports this module (the parent's ``sys.path`` comes along with
``spawn``, and ``examples/`` is on it when ``robot_cell.py`` runs), calls
``build`` with its handle to the process image and runs the scheduler it
returns. Nothing here imports the web service: the child stays small.

The plant is one robot joint: a rotor of inertia ``J`` with viscous friction
``b``, driven by a torque limited to ``±max_torque``. The controller is a PD law
on the position error; it runs each millisecond, integrates the plant over the
slots actually elapsed since its previous run (a skipped slot is simulated
honestly, not hidden), and publishes the state in the image's outputs.
"""

from __future__ import annotations

import math
from typing import Any

import gridtick

PERIOD_NS = 1_000_000  # 1 kHz
MAX_STEP_S = 0.001  # the plant is integrated in sub-steps no longer than this

INPUTS: dict[str, type] = {"setpoint": float, "mode": int}
"""Written by the service: the joint's target angle (rad) and the mode (0 off, 1 track)."""

OUTPUTS: dict[str, type] = {
    "position": float,  # rad, the measurement
    "velocity": float,  # rad/s
    "effort": float,  # N·m, the control torque applied
    "error": float,  # rad, setpoint - position
    "saturated": bool,  # the torque hit its limit this cycle
    "cycles": int,  # controller runs so far
    "slot": int,  # grid slot of the latest run
    "skipped": int,  # slots skipped so far
}
"""Written by the controller every cycle, read by the service."""

MODE_OFF = 0
MODE_TRACK = 1


class Joint:
    """One rotary joint: ``J·dω/dt = τ - b·ω``, ``dθ/dt = ω``."""

    def __init__(self, inertia: float = 0.01, friction: float = 0.05) -> None:
        self.inertia = inertia  # kg·m²
        self.friction = friction  # N·m·s/rad
        self.position = 0.0  # rad
        self.velocity = 0.0  # rad/s

    def step(self, torque: float, dt: float) -> None:
        """Advance ``dt`` seconds under a constant ``torque`` (semi-implicit Euler sub-steps)."""
        steps = max(1, math.ceil(dt / MAX_STEP_S))
        h = dt / steps
        for _ in range(steps):
            self.velocity += h * (torque - self.friction * self.velocity) / self.inertia
            self.position += h * self.velocity


class Controller:
    """PD position control of a ``Joint``, exchanging its data through a process image."""

    def __init__(
        self, image: Any, *, kp: float = 20.0, kd: float = 1.0, max_torque: float = 2.0
    ) -> None:
        self.image = image
        self.kp = kp  # N·m/rad
        self.kd = kd  # N·m·s/rad
        self.max_torque = max_torque  # N·m
        self.joint = Joint()
        self._last_slot: int | None = None
        self._skipped = 0
        self._out: dict[str, float | int | bool] = dict.fromkeys(OUTPUTS, 0)

    def control(self, cycle: gridtick.Cycle) -> None:
        """One cycle: read the inputs, advance the plant over the elapsed slots, act, publish."""
        inputs = self.image.inputs.read()
        joint = self.joint
        if self._last_slot is not None:  # the plant ran on while we were away
            joint.step(self._out["effort"], (cycle.slot - self._last_slot) * PERIOD_NS / 1e9)
        self._last_slot = cycle.slot
        self._skipped += cycle.skipped
        error = inputs["setpoint"] - joint.position
        torque = 0.0
        if inputs["mode"] == MODE_TRACK:
            torque = self.kp * error - self.kd * joint.velocity
        limited = max(-self.max_torque, min(self.max_torque, torque))
        out = self._out
        out["position"] = joint.position
        out["velocity"] = joint.velocity
        out["effort"] = limited
        out["error"] = error
        out["saturated"] = limited != torque
        out["cycles"] = cycle.index + 1
        out["slot"] = cycle.slot
        out["skipped"] = self._skipped
        self.image.outputs.write(out)


def build(image: Any, *, kp: float = 20.0, kd: float = 1.0) -> gridtick.Scheduler:
    """The worker's target: a scheduler running the controller at 1 kHz on ``image``."""
    controller = Controller(image, kp=kp, kd=kd)
    sched = gridtick.Scheduler(name="robot_cell", log_window=1.0)
    sched.add_cyclic(controller.control, period_ns=PERIOD_NS, name="controller")
    return sched
