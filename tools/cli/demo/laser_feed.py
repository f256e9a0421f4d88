"""The plant-driven laser sensors: what the tool's four lasers read on the engine's skin.

    python -m cellgate.demo.laser_feed --config CFG [--yaw-error DEG] [--pitch-error DEG] [--offset MM MM MM]

It follows the gateway's status (the axes' actual counts), places the skin at the drilling point
(CellPlant.drilling_panel: it rides on the platform) for those axes, reads the simulated sensors of
laser.sim on it and publishes the readings on cell/<id>/laser/raw at RATE_HZ, stamped with the
status's actual_stamp (when the drives sampled the positions the readings show). `cellgate laser
serve` turns them into normals, the daemon's `align` turns the platform by them.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import numpy as np

from gateway.align import ToolFrame
from gateway.config import AXIS_NAMES, load_config
from gateway.messaging import KeySpace, MessageError, decode, encode, open_session
from gateway.messaging.gateway import GatewayStatus
from vision.laser.sensors import SimulatedSensors
from vision.laser.service import raw_message
from vision.laser.sim import surface_in_tool

from . import error_args, error_of
from .plant import CellPlant

RATE_HZ = 20.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="laser_feed", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    error_args(ap)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    plant = CellPlant(cfg, error_of(args))
    panel = plant.drilling_panel()
    tool = ToolFrame.from_config(cfg.laser)
    sensors = SimulatedSensors.from_config(cfg.laser)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    latest: list[GatewayStatus] = []
    fresh = threading.Event()

    def on_status(sample) -> None:
        try:
            latest[:] = [decode(GatewayStatus, sample.payload.to_bytes())]
        except MessageError:
            return
        fresh.set()

    keys = KeySpace(cfg.cell_id)
    session = open_session(cfg)
    sub = session.declare_subscriber(keys.gateway_status, on_status)
    pub = session.declare_publisher(keys.laser_raw)
    seq = 0
    try:
        while not stop.wait(1.0 / RATE_HZ):
            if not fresh.wait(0.5):
                continue
            fresh.clear()
            status = latest[0]
            if status.actual_stamp is None:
                continue
            q = plant.platform.joints.from_counts(
                np.array([status.axes[n].actual_counts for n in AXIS_NAMES])
            )
            skin = surface_in_tool(panel, plant.platform.forward(q), tool.rotation, tool.position)
            pub.put(encode(raw_message(sensors.read(skin), status.actual_stamp, seq)))
            seq += 1
    finally:
        pub.undeclare()
        sub.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
