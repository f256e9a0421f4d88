"""Normal alignment: turn the panel on the platform until the drilling tool's axis lies on the normal.

The cell: the drilling tool and its lasers are fixed in the platform frame A (the tool frame pose,
config `laser.tool_in_A`); the panel rides on the platform, whose pose (x, y, z mm, pitch, yaw deg)
is that of the target frame in A (gateway.kinematics.PosePlatform). The laser service reports the
surface normal n (tool frame, toward the tool) and the drilling point P (tool axis on the surface).

One step: express n in the target frame (m = R0^T R_tool n, fixed to the panel), find the pitch and
yaw whose rotation R1 = RotY(theta) RotZ(psi) turns m onto the tool's -Z axis in A (two equations, two
unknowns, solved in closed form; the platform has no roll and needs none to align an axis), and keep
the drilling point where it is: x1 = P_A - R1 R0^T (P_A - x0). Then move, measure again, and repeat
until the tilt is within tolerance. Measurement or kinematics errors of one step are corrected by the
next, because every step starts from a fresh measurement.

The daemon provides a Motion (its normal real-time path, with limits checked every cycle) and a
NormalSource (ZenohNormals: the first normal measured after the call began); `align` needs nothing
else. The daemon's `align` command:

    normals = ZenohNormals(session, KeySpace(cfg.cell_id))
    result = align(motion, normals, PosePlatform.from_config(cfg), ToolFrame.from_config(cfg.laser),
                   cfg.laser.align.tolerance_deg, cfg.laser.align.max_steps, report=publish_step,
                   max_step_deg=cfg.laser.align.max_step_deg, timeout_s=cfg.laser.align.timeout_s)
    reply(result.to_json())
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.config.laser import LaserConfig
from gateway.errors import CellgateError
from gateway.kinematics import KinematicsError, PosePlatform
from gateway.messaging import KeySpace, MessageError, decode
from gateway.messaging.laser import LaserNormal

log = logging.getLogger(__name__)


class AlignError(CellgateError, ValueError):
    """The alignment cannot be done (unreachable orientation, implausible step); one line, why."""


class Motion(Protocol):
    """The platform, as the gateway drives it."""

    def current_pose(self) -> np.ndarray:
        """Pose (5,) of the target frame in A now: x, y, z mm, pitch, yaw deg."""
        ...

    def move_to(self, pose: np.ndarray, timeout_s: float) -> None:
        """Move to `pose` through the normal real-time path and return when there (raise on failure)."""
        ...


class NormalSource(Protocol):
    """The laser normal service, as the gateway sees it."""

    def measure(self, timeout_s: float) -> LaserNormal:
        """A normal measured after this call began (raise TimeoutError if none within timeout_s)."""
        ...


@dataclass(frozen=True)
class ToolFrame:
    """Pose of the tool frame in A: x_A = rotation * x_tool + position."""

    rotation: Rotation
    position: np.ndarray

    @classmethod
    def from_config(cls, laser: LaserConfig) -> ToolFrame:
        t = laser.tool_in_A
        return cls(Rotation.from_euler("xyz", t.rpy_deg, degrees=True), np.asarray(t.position_mm, float))

    def point_to_A(self, p) -> np.ndarray:
        return self.rotation.apply(np.asarray(p, float)) + self.position


@dataclass(frozen=True)
class AlignStep:
    """One measurement: tilt (deg) and residual (mm) measured at `pose`, and the pose commanded next."""

    step: int
    tilt_deg: float
    residual_mm: float | None
    pose: np.ndarray
    command: np.ndarray | None

    def to_json(self) -> dict:
        vec = lambda v: None if v is None else [float(c) for c in v]  # noqa: E731
        return {
            "step": self.step,
            "tilt_deg": self.tilt_deg,
            "residual_mm": self.residual_mm,
            "pose": vec(self.pose),
            "command": vec(self.command),
        }


@dataclass
class AlignResult:
    """Outcome: converged, the last measured tilt (deg), the final pose, every step, and why it stopped."""

    converged: bool
    tilt_deg: float | None
    pose: np.ndarray
    reason: str
    steps: list[AlignStep] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "converged": self.converged,
            "tilt_deg": self.tilt_deg,
            "pose": [float(c) for c in self.pose],
            "reason": self.reason,
            "steps": [s.to_json() for s in self.steps],
        }


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def pitch_yaw_aligning(m, v, pitch0: float, yaw0: float) -> tuple[float, float]:
    """Pitch and yaw (deg) with RotY(pitch) RotZ(yaw) m = v (unit vectors), nearest to (pitch0, yaw0).

    RotZ keeps m_z, so the z row of RotY(-pitch) v must equal m_z: v_x sin + v_z cos = m_z, two roots;
    yaw then turns m's XY part onto RotY(-pitch) v's.
    """
    m = np.asarray(m, float) / np.linalg.norm(m)
    v = np.asarray(v, float) / np.linalg.norm(v)
    rho = math.hypot(v[0], v[2])
    if abs(m[2]) > rho + 1e-12:
        raise AlignError("the normal cannot be reached by pitch and yaw alone (it would need roll)")
    phi = math.degrees(math.atan2(v[0], v[2]))
    half = math.degrees(math.acos(float(np.clip(m[2] / rho, -1.0, 1.0)))) if rho else 0.0
    best = None
    for pitch in (phi + half, phi - half):
        pitch = pitch0 + _wrap_deg(pitch - pitch0)
        w = Rotation.from_euler("y", -pitch, degrees=True).apply(v)
        if math.hypot(m[0], m[1]) < 1e-12:
            yaw = yaw0
        else:
            yaw = math.degrees(math.atan2(w[1], w[0]) - math.atan2(m[1], m[0]))
            yaw = yaw0 + _wrap_deg(yaw - yaw0)
        cost = abs(pitch - pitch0) + abs(yaw - yaw0)
        if best is None or cost < best[0]:
            best = (cost, pitch, yaw)
    return best[1], best[2]


def aligned_pose(pose, normal_tool, point_tool, tool: ToolFrame, max_step_deg: float = 12.0) -> np.ndarray:
    """The platform pose putting the tool axis on the normal, turning the panel about the drilling point."""
    pose = np.asarray(pose, float)
    r0 = PosePlatform.rotation(pose)
    n_a = tool.rotation.apply(np.asarray(normal_tool, float))
    m = r0.inv().apply(n_a)
    v = tool.rotation.apply([0.0, 0.0, -1.0])
    pitch, yaw = pitch_yaw_aligning(m, v, float(pose[3]), float(pose[4]))
    r1 = PosePlatform.rotation(np.array([0.0, 0.0, 0.0, pitch, yaw]))
    turn = math.degrees((r1 * r0.inv()).magnitude())
    if turn > max_step_deg:
        raise AlignError(
            f"one step would turn the panel by {turn:.2f} deg > {max_step_deg:g} deg; check the normal"
        )
    p_a = tool.point_to_A(point_tool)
    x1 = p_a - r1.apply(r0.inv().apply(p_a - pose[:3]))
    return np.array([*x1, pitch, yaw])


def align(
    motion: Motion,
    normals: NormalSource,
    platform: PosePlatform,
    tool_in_A: ToolFrame,
    tolerance_deg: float = 0.05,
    max_steps: int = 8,
    report: Callable[[AlignStep], None] | None = None,
    max_step_deg: float = 12.0,
    timeout_s: float = 10.0,
    cancelled: Callable[[], bool] = lambda: False,
) -> AlignResult:
    """Measure, turn the panel about the drilling point, repeat until the tilt is within tolerance.

    Returns an AlignResult (never raises for an invalid measurement, an unreachable pose or a motion
    failure: those end the loop with converged False and the reason). `report` gets every step;
    `cancelled` is asked before every measurement and move (the daemon's abort).
    """
    steps: list[AlignStep] = []
    pose = np.asarray(motion.current_pose(), float)

    def stop(converged: bool, tilt: float | None, reason: str) -> AlignResult:
        return AlignResult(converged, tilt, np.asarray(motion.current_pose(), float), reason, steps)

    for k in range(max_steps + 1):
        if cancelled():
            return stop(False, None, f"step {k}: cancelled by abort")
        try:
            msg = normals.measure(timeout_s)
        except TimeoutError as exc:
            return stop(False, None, f"step {k}: no normal measurement: {exc}")
        pose = np.asarray(motion.current_pose(), float)
        if not msg.valid:
            return stop(False, msg.tilt_deg, f"step {k}: invalid normal: {msg.reason}")
        if msg.tilt_deg <= tolerance_deg:
            steps.append(AlignStep(k, msg.tilt_deg, msg.residual_mm, pose, None))
            if report:
                report(steps[-1])
            return stop(True, msg.tilt_deg, f"within {tolerance_deg:g} deg after {k} move(s)")
        if k == max_steps:
            steps.append(AlignStep(k, msg.tilt_deg, msg.residual_mm, pose, None))
            if report:
                report(steps[-1])
            return stop(False, msg.tilt_deg, f"not within {tolerance_deg:g} deg after {max_steps} moves")
        try:
            target = aligned_pose(pose, msg.normal, msg.point_mm, tool_in_A, max_step_deg)
            platform.inverse(target)  # limits and workspace, before anything moves
        except (AlignError, KinematicsError) as exc:
            steps.append(AlignStep(k, msg.tilt_deg, msg.residual_mm, pose, None))
            return stop(False, msg.tilt_deg, f"step {k}: {exc}")
        steps.append(AlignStep(k, msg.tilt_deg, msg.residual_mm, pose, target))
        if report:
            report(steps[-1])
        if cancelled():
            return stop(False, msg.tilt_deg, f"step {k}: cancelled by abort")
        try:
            motion.move_to(target, timeout_s)
        except (TimeoutError, RuntimeError, ValueError) as exc:
            return stop(False, msg.tilt_deg, f"step {k}: move failed: {exc}")
    raise AssertionError("unreachable")


class ZenohNormals:
    """NormalSource over Zenoh: the laser service's `cell/<id>/laser/normal`, validated on receipt.

    measure() returns the first message measured (stamp) after the call began, valid or not (the
    loop reports an invalid one); payloads that fail validation are counted and never returned.
    """

    def __init__(self, session, keys: KeySpace):
        self._cond = threading.Condition()
        self._latest: LaserNormal | None = None
        self.rejected = 0
        self._sub = session.declare_subscriber(keys.laser_normal, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            msg = decode(LaserNormal, sample.payload.to_bytes())
        except MessageError as exc:
            self.rejected += 1
            log.warning("rejected laser normal (%d so far): %s", self.rejected, exc)
            return
        with self._cond:
            self._latest = msg
            self._cond.notify_all()

    def measure(self, timeout_s: float) -> LaserNormal:
        start = time.time()
        with self._cond:
            fresh = lambda: self._latest is not None and self._latest.stamp >= start  # noqa: E731
            if not self._cond.wait_for(fresh, timeout_s):
                raise TimeoutError(f"no laser normal measured within {timeout_s:g} s")
            return self._latest

    def close(self) -> None:
        self._sub.undeclare()


class SimulatedMotion:
    """A platform for the closed-loop simulation: moves at once, ideally or with errors.

    gain: share of each commanded change actually made (1 = ideal); noise_mm / noise_deg: random
    error of each move (1 sigma). `pose` is what the gateway believes (the command);
    `actual_pose` is where the panel really is (what the simulated lasers see).
    """

    def __init__(
        self,
        platform: PosePlatform,
        pose,
        gain: float = 1.0,
        noise_mm: float = 0.0,
        noise_deg: float = 0.0,
        rng: np.random.Generator | None = None,
    ):
        self.platform = platform
        self.pose = np.asarray(pose, float)
        self.actual_pose = self.pose.copy()
        self.gain = gain
        self.noise = np.array([noise_mm] * 3 + [noise_deg] * 2)
        self.rng = rng or np.random.default_rng(0)
        self.moves = 0

    def current_pose(self) -> np.ndarray:
        return self.pose.copy()

    def move_to(self, pose, timeout_s: float = 10.0) -> None:
        pose = np.asarray(pose, float)
        self.platform.inverse(pose)
        delta = self.gain * (pose - self.pose) + self.rng.normal(0.0, 1.0, 5) * self.noise
        self.actual_pose = self.actual_pose + delta
        self.pose = pose
        self.moves += 1
