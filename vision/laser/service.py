"""The laser normal service: raw readings in, stamped normals out, over Zenoh.

Readings come from `cell/<id>/laser/raw` (the simulator, or a sensor driver publishing LaserRaw) or
straight from a local `ReadingSource` (a driver object polled at a rate, whose readings are also
published on the raw key). Every result goes to `cell/<id>/laser/normal` with the readings' stamp
(the time of measurement). A raw payload that fails validation is counted, logged and never used.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

import numpy as np

from gateway.config import CellConfig
from gateway.messaging import KeySpace, MessageError, decode, encode, open_session
from gateway.messaging.laser import LaserNormal, LaserRaw

from .normal import NormalEstimate, NormalEstimator
from .sensors import SimulatedSensors
from .surfaces import Surface

log = logging.getLogger(__name__)


class ReadingSource(Protocol):
    """A sensor driver: one reading per sensor (mm, NaN for none) and the time it was taken."""

    def read(self) -> tuple[np.ndarray, float]: ...


class SimulatedSource:
    """A ReadingSource from simulated sensors looking at a fixed surface."""

    def __init__(self, sim: SimulatedSensors, surface: Surface):
        self.sim = sim
        self.surface = surface

    def read(self) -> tuple[np.ndarray, float]:
        return self.sim.read(self.surface), time.time()


def raw_message(readings, stamp: float, seq: int) -> LaserRaw:
    return LaserRaw(
        stamp=stamp, seq=seq, readings_mm=[float(v) if np.isfinite(v) else None for v in readings]
    )


def normal_message(est: NormalEstimate, stamp: float, seq: int, raw_seq: int | None = None) -> LaserNormal:
    j = est.to_json()
    return LaserNormal(
        stamp=stamp,
        seq=seq,
        raw_seq=raw_seq,
        normal=j["normal"],
        tilt_deg=j["tilt_deg"],
        residual_mm=j["residual_mm"],
        valid=j["valid"],
        reason=j["reason"],
        method=j["method"],
        model_residual_mm=j["model_residual_mm"],
        point_mm=j["point_mm"],
    )


class LaserService:
    """Computes a LaserNormal for every LaserRaw and publishes it; counts what it had to reject."""

    def __init__(self, cfg: CellConfig, estimator: NormalEstimator):
        self.cfg = cfg
        self.keys = KeySpace(cfg.cell_id)
        self.estimator = estimator
        self.seq = 0
        self.received = 0
        self.rejected = 0
        self._lock = threading.Lock()

    def handle(self, raw: LaserRaw) -> LaserNormal:
        """The normal for one raw message, stamped with the raw message's stamp."""
        readings = np.array([np.nan if v is None else v for v in raw.readings_mm])
        with self._lock:
            msg = normal_message(self.estimator.estimate(readings), raw.stamp, self.seq, raw.seq)
            self.seq += 1
        return msg

    def handle_payload(self, payload: bytes) -> LaserNormal | None:
        """Decode, validate and handle one raw payload; None (counted, logged) if it is not valid."""
        self.received += 1
        try:
            raw = decode(LaserRaw, payload)
        except MessageError as exc:
            self.rejected += 1
            log.warning("rejected raw laser message (%d so far): %s", self.rejected, exc)
            return None
        return self.handle(raw)

    def serve(
        self, stop: threading.Event, source: ReadingSource | None = None, rate_hz: float = 50.0
    ) -> None:
        """Run until `stop` is set: subscribe to the raw key, or poll `source` and publish both."""
        with open_session(self.cfg) as session:
            pub = session.declare_publisher(self.keys.laser_normal)

            def on_raw(sample) -> None:
                msg = self.handle_payload(sample.payload.to_bytes())
                if msg is not None:
                    pub.put(encode(msg))

            if source is None:
                # held until the end: a dropped zenoh subscriber is undeclared
                sub = session.declare_subscriber(self.keys.laser_raw, on_raw)
                stop.wait()
                sub.undeclare()
                return
            raw_pub = session.declare_publisher(self.keys.laser_raw)
            seq = 0
            while not stop.is_set():
                readings, stamp = source.read()
                raw = raw_message(readings, stamp, seq)
                seq += 1
                raw_pub.put(encode(raw))
                pub.put(encode(self.handle(raw)))
                stop.wait(1.0 / rate_hz)
