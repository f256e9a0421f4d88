"""The gateway's status as the plant-driven sensor feeds (camera, lasers) follow it."""

from __future__ import annotations

import threading

import numpy as np

from gateway.config import AXIS_NAMES
from gateway.kinematics import JointSpace
from gateway.messaging import KeySpace, MessageError, decode
from gateway.messaging.gateway import GatewayStatus


class StatusFollower:
    """The newest status on cell/<id>/gateway/status, as the axes' actual positions and the time the
    drives sampled them (the status's actual_stamp: a sensor shows the axes where they were then)."""

    def __init__(self, session, cell_id: str, joints: JointSpace):
        self.joints = joints
        self._latest: GatewayStatus | None = None
        self._fresh = threading.Event()
        self._sub = session.declare_subscriber(KeySpace(cell_id).gateway_status, self._on_status)

    def _on_status(self, sample) -> None:
        try:
            self._latest = decode(GatewayStatus, sample.payload.to_bytes())
        except MessageError:
            return
        self._fresh.set()

    def next(self, timeout_s: float) -> tuple[np.ndarray, float] | None:
        """(axis values, actual_stamp) of a status newer than the last one returned, or None if none
        with sampled axes came within timeout_s."""
        if not self._fresh.wait(timeout_s):
            return None
        self._fresh.clear()
        status = self._latest
        if status is None or status.actual_stamp is None:
            return None
        counts = np.array([status.axes[n].actual_counts for n in AXIS_NAMES])
        return self.joints.from_counts(counts), status.actual_stamp

    def close(self) -> None:
        self._sub.undeclare()
