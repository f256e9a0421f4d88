"""The demo cell: `cellgate demo` in real time (cell.py) and in simulated time (simtime.py).

One run is: the gateway daemon with the simulated drives on python-can's virtual bus (in this
process), and, for the corrected run, the camera simulator fed by the cell plant (cellgate.demo.plant)
and the vision service, each a separate process talking Zenoh on loopback. The nacelle is off its
calibration by a known error; the run's final error is measured against the true nacelle.

The calibration-error options are here, light to import: every `cellgate` command builds the demo's
parser.
"""

from __future__ import annotations

import argparse
import math

# plant.CalibrationError's defaults (the closed-loop case), repeated here so that
# building the parser imports nothing heavy; error_of builds the real object.
_YAW, _PITCH, _OFFSET = 0.3, 0.2, (0.0, 3.0 / math.sqrt(2.0), 3.0 / math.sqrt(2.0))


def error_args(parser: argparse.ArgumentParser) -> None:
    """The calibration-error options shared by the camera feed and `cellgate demo`."""
    parser.add_argument("--yaw-error", type=float, default=_YAW, metavar="DEG", help="nacelle yaw error, deg")
    parser.add_argument(
        "--pitch-error", type=float, default=_PITCH, metavar="DEG", help="nacelle pitch error, deg"
    )
    parser.add_argument(
        "--offset", type=float, nargs=3, default=list(_OFFSET), metavar=("DX", "DY", "DZ"),
        help="nacelle position error in frame B, mm",
    )  # fmt: skip


def error_of(args: argparse.Namespace):
    from .plant import CalibrationError

    return CalibrationError(args.yaw_error, args.pitch_error, tuple(args.offset))
