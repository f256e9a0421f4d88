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

from gateway.align import ToolFrame
from gateway.config import load_config
from gateway.messaging import KeySpace, encode, open_session
from vision.laser.sensors import SimulatedSensors
from vision.laser.service import raw_message
from vision.laser.sim import surface_in_tool

from . import error_args, error_of
from .follow import StatusFollower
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

    keys = KeySpace(cfg.cell_id)
    session = open_session(cfg)
    follower = StatusFollower(session, cfg.cell_id, plant.platform.joints)
    pub = session.declare_publisher(keys.laser_raw)
    seq = 0
    try:
        while not stop.wait(1.0 / RATE_HZ):
            seen = follower.next(0.5)
            if seen is None:
                continue
            q, stamp = seen
            skin = surface_in_tool(panel, plant.platform.forward(q), tool.rotation, tool.position)
            pub.put(encode(raw_message(sensors.read(skin), stamp, seq)))
            seq += 1
    finally:
        pub.undeclare()
        follower.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
