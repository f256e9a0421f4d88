"""The laser service over a real Zenoh session on loopback: raw in, stamped normals out."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from gateway.config import load_config
from gateway.messaging import KeySpace, decode, encode, open_session
from gateway.messaging.laser import LaserNormal
from vision.laser.normal import NormalEstimator
from vision.laser.sensors import SimulatedSensors
from vision.laser.service import LaserService, SimulatedSource, raw_message
from vision.laser.surfaces import Surface, facing_pose


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zcfg():
    return load_config(overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{_free_port()}"}})


def _collect(session, key, n, timeout=10.0):
    got, done = [], threading.Event()

    def on(sample):
        got.append(sample.payload.to_bytes())
        if len(got) >= n:
            done.set()

    sub = session.declare_subscriber(key, on)
    return got, done, sub


def test_service_turns_raw_into_stamped_normals(zcfg):
    keys = KeySpace(zcfg.cell_id)
    sim = SimulatedSensors.from_config(zcfg.laser, seed=2)
    rot, t = facing_pose(85.0, 3.0, 40.0)
    plate = Surface.plate(rotation=rot, translation=t)
    service = LaserService(zcfg, NormalEstimator.from_config(zcfg.laser, sim.truth))
    stop = threading.Event()
    with open_session(zcfg, hub=True) as hub:
        got, done, _sub = _collect(hub, keys.laser_normal, 3)
        worker = threading.Thread(target=service.serve, args=(stop,), daemon=True)
        worker.start()
        try:
            pub = hub.declare_publisher(keys.laser_raw)
            deadline = time.time() + 10.0
            seq = 0
            # Publish until the service (connecting in its thread) answers: three valid, one missing reading.
            while not done.is_set() and time.time() < deadline:
                readings = sim.read(plate)
                if seq == 1:
                    readings[3] = np.nan
                pub.put(encode(raw_message(readings, 1000.0 + seq, seq)))
                pub.put(b'{"stamp": 1, "seq": 0, "readings_mm": [1, 2]}')  # invalid: counted, never used
                seq += 1
                done.wait(0.2)
        finally:
            stop.set()
            worker.join(5.0)
    assert done.is_set(), "no normals came back over Zenoh"
    msgs = [decode(LaserNormal, p) for p in got]
    assert service.rejected >= 1
    by_raw = {m.raw_seq: m for m in msgs}
    for m in msgs:
        assert m.stamp == pytest.approx(1000.0 + m.raw_seq)  # the readings' stamp, not the sending time
        if m.valid:
            assert m.tilt_deg == pytest.approx(3.0, abs=0.05) and m.normal[2] < 0
    if 1 in by_raw:
        assert not by_raw[1].valid and by_raw[1].reason.startswith("sensor 4: no reading")


def test_service_polls_a_driver_and_publishes_both(zcfg):
    keys = KeySpace(zcfg.cell_id)
    sim = SimulatedSensors.from_config(zcfg.laser, seed=2)
    rot, t = facing_pose(90.0)
    source = SimulatedSource(sim, Surface.plate(rotation=rot, translation=t))
    service = LaserService(zcfg, NormalEstimator.from_config(zcfg.laser, sim.truth))
    stop = threading.Event()
    with open_session(zcfg, hub=True) as hub:
        normals, done, _s1 = _collect(hub, keys.laser_normal, 2)
        raws, _, _s2 = _collect(hub, keys.laser_raw, 1)
        worker = threading.Thread(target=service.serve, args=(stop, source, 50.0), daemon=True)
        worker.start()
        try:
            done.wait(10.0)
        finally:
            stop.set()
            worker.join(5.0)
    assert done.is_set() and raws
    m = decode(LaserNormal, normals[-1])
    assert m.valid and m.tilt_deg < 0.05


def test_cli_simulator_publishes_raw_readings(zcfg, tmp_path):
    import yaml

    from cellgate.main import main
    from gateway.config import DEFAULT_CONFIG

    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["zenoh"]["endpoint"] = zcfg.zenoh.endpoint
    data["trajectory"]["path"] = str(DEFAULT_CONFIG.parent / data["trajectory"]["path"])
    cfg_file = tmp_path / "cell.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    keys = KeySpace(zcfg.cell_id)
    with open_session(zcfg, hub=True) as hub:
        got, done, _sub = _collect(hub, keys.laser_raw, 3)
        argv = [
            "laser",
            "simulate",
            "--config",
            str(cfg_file),
            "--surface",
            "sphere",
            "--radius",
            "800",
            "--tilt-deg",
            "2",
            "--publish",
            "--rate",
            "50",
            "--count",
            "40",
        ]
        assert main(argv) == 0
        done.wait(5.0)
    assert len(got) >= 3
    from gateway.messaging.laser import LaserRaw

    raws = [decode(LaserRaw, p) for p in got]
    assert all(all(v is not None and 80 < v < 160 for v in r.readings_mm) for r in raws)
    assert [r.seq for r in raws] == sorted(r.seq for r in raws)


def test_the_service_process_serves_raw_readings_with_the_config_given_before_serve(zcfg, tmp_path):
    """`cellgate laser --config CFG serve` as its own process, as the demo runs it: the options given
    before the subcommand hold, and readings published on laser/raw come back as normals."""
    import subprocess
    import sys

    import yaml

    from gateway.config import DEFAULT_CONFIG

    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["zenoh"]["endpoint"] = zcfg.zenoh.endpoint
    for section, key in (("trajectory", "path"), ("laser", "calibration")):
        data[section][key] = str(DEFAULT_CONFIG.parent / data[section][key])
    cfg_file = tmp_path / "cell.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    keys = KeySpace(zcfg.cell_id)
    sim = SimulatedSensors.from_config(zcfg.laser)
    rot, t = facing_pose(zcfg.laser.standoff_mm, 1.5, 30.0)
    plate = Surface.plate(rotation=rot, translation=t)
    argv = [sys.executable, "-m", "cellgate.main", "laser", "--config", str(cfg_file), "serve"]
    argv += ["--duration", "30"]
    with open_session(zcfg, hub=True) as hub:
        got, done, _sub = _collect(hub, keys.laser_normal, 2)
        proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
        try:
            pub = hub.declare_publisher(keys.laser_raw)
            deadline, seq = time.time() + 25.0, 0
            while not done.is_set() and time.time() < deadline and proc.poll() is None:
                pub.put(encode(raw_message(sim.read(plate), 2000.0 + seq, seq)))
                seq += 1
                done.wait(0.1)
        finally:
            proc.terminate()
            _out, err = proc.communicate(10.0)
    assert done.is_set(), f"no normals from the service process: {err}"
    m = decode(LaserNormal, got[-1])
    assert m.valid and m.tilt_deg == pytest.approx(1.5, abs=0.05) and m.stamp >= 2000.0
