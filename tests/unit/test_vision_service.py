"""The camera pose service over a real Zenoh session on loopback, and its message schemas."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest

from gateway.config import load_config
from gateway.messaging import MessageError, decode, encode, open_session
from gateway.messaging.keys import KeySpace
from gateway.messaging.vision import CameraFrame, VisionPose, decode_frame, encode_frame
from vision.render import Effects
from vision.service import VisionService, directory_frames
from vision.sim_camera import CameraSimulator, render_frame


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("encoding", ["mono8", "png"])
def test_frame_round_trip(encoding):
    img = (np.arange(12 * 20) % 251).astype(np.uint8).reshape(12, 20)
    payload, att = encode_frame(img, 12.5, 3, encoding)
    meta, back = decode_frame(payload, att)
    assert (meta.stamp, meta.seq, meta.width, meta.height, meta.encoding) == (12.5, 3, 20, 12, encoding)
    assert np.array_equal(back, img)


def test_bad_frames_are_refused_with_one_line():
    img = np.zeros((10, 10), np.uint8)
    payload, att = encode_frame(img, 1.0, 0)
    with pytest.raises(MessageError, match="payload has 99 bytes"):
        decode_frame(payload[:99], att)
    with pytest.raises(MessageError, match="no metadata"):
        decode_frame(payload, None)
    with pytest.raises(MessageError, match="width"):
        decode_frame(payload, json.dumps({"stamp": 1.0, "seq": 0, "height": 10}).encode())
    with pytest.raises(ValueError, match="uint8"):
        encode_frame(np.zeros((4, 4)), 0.0, 0)


def test_pose_schema():
    ok = VisionPose(
        stamp=1.0, seq=2, position_mm=[1, 2, 3], rpy_deg=[None, 0.1, 0.2], valid=True, stage="track"
    )
    assert decode(VisionPose, encode(ok)) == ok
    bad = {"stamp": 1.0, "seq": 2, "position_mm": [1, 2, 3], "valid": True, "stage": "track"}
    with pytest.raises(MessageError, match="roll"):
        decode(VisionPose, json.dumps(bad | {"rpy_deg": [5.0, 0.1, 0.2]}))
    with pytest.raises(MessageError, match="needs position_mm"):
        decode(VisionPose, json.dumps(bad | {"position_mm": None, "rpy_deg": None}))
    with pytest.raises(MessageError):
        decode(VisionPose, json.dumps(bad | {"rpy_deg": [None, float("nan"), 0]}).replace("NaN", "1e999"))


def test_service_publishes_poses_with_the_frame_stamp_and_seq():
    cfg = load_config(overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{free_port()}"}})
    keys = KeySpace(cfg.cell_id)
    pose = [2000.0, 4.0, -2.0, 0.0, 1.0, -0.5]
    got: list[VisionPose] = []
    stop = threading.Event()
    with open_session(cfg, hub=True) as hub:
        hub.declare_subscriber(
            keys.vision_pose, lambda s: got.append(decode(VisionPose, s.payload.to_bytes()))
        )
        service = VisionService(cfg)
        worker = threading.Thread(target=service.serve, args=(stop,), daemon=True)
        worker.start()
        sim = CameraSimulator(cfg, Effects(noise=2.0, blur=1.0))
        sent: dict[int, float] = {}
        try:
            deadline = time.monotonic() + 20.0
            while len(got) < 3 and time.monotonic() < deadline:
                stamp = 1000.0 + sim.seq  # a capture stamp unlike the wall clock
                sent[sim.publish(pose, stamp=stamp)] = stamp
                time.sleep(0.3)
        finally:
            sim.close()
            stop.set()
            worker.join(5.0)
    assert len(got) >= 3, f"only {len(got)} pose message(s) received"
    for msg in got:
        assert msg.seq in sent and msg.stamp == sent[msg.seq]
        assert msg.valid and msg.rpy_deg[0] is None
        assert np.allclose(msg.position_mm, pose[:3], atol=0.5)
        # a sanity bound, not the accuracy (tools/bench/vision.py measures that): the tracking stage
        # starts from the previous frame's pose and was seen 0.13 deg off at 2 m in one CI run
        tol = 0.1 if msg.stage == "lowrank" else 0.25
        assert abs(msg.rpy_deg[1] - pose[4]) < tol and abs(msg.rpy_deg[2] - pose[5]) < tol, msg
    assert got[0].stage == "lowrank" and any(m.stage == "track" for m in got[1:])


def test_service_says_when_it_falls_behind():
    """Frames arriving faster than they are measured: only the newest is kept, the skipped ones are
    counted and the next pose says behind."""
    cfg = load_config(overrides={"zenoh": {"endpoint": f"tcp/127.0.0.1:{free_port()}"}})
    keys = KeySpace(cfg.cell_id)
    got: list[VisionPose] = []
    stop = threading.Event()
    with open_session(cfg, hub=True) as hub:
        hub.declare_subscriber(
            keys.vision_pose, lambda s: got.append(decode(VisionPose, s.payload.to_bytes()))
        )
        service = VisionService(cfg)
        worker = threading.Thread(target=service.serve, args=(stop,), daemon=True)
        worker.start()
        sim = CameraSimulator(cfg)
        try:
            deadline = time.monotonic() + 20.0
            img = render_frame(cfg, [2000.0, 0.0, 0.0, 0.0, 0.5, 0.5], np.random.default_rng(0))
            while not any(m.behind for m in got) and time.monotonic() < deadline:
                for _ in range(4):  # a burst: much faster than a full solve
                    sim.publish_image(img)
                time.sleep(0.5)
        finally:
            sim.close()
            stop.set()
            worker.join(5.0)
    late = [m for m in got if m.behind]
    assert late, "no pose message reported falling behind"
    assert late[0].dropped >= 1 and service.dropped >= late[0].dropped
    seqs = [m.seq for m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_directory_source_stamps_and_skips_unreadable(cfg, tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), render_frame(cfg, [2000.0, 0, 0, 0, 0, 0], np.random.default_rng(0)))
    (tmp_path / "b.png").write_bytes(b"not a png")
    frames = list(directory_frames(tmp_path))
    assert [f[0] is not None for f in frames] == [True, False]
    meta = frames[0][0]
    assert isinstance(meta, CameraFrame) and meta.seq == 0 and meta.width == cfg.camera.width
    assert "cannot read image" in frames[1][2]
