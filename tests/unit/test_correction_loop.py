"""The correction math and replan in a closed loop without a cell: a miscalibrated nacelle (the brief's
0.3 deg yaw, 0.2 deg pitch, 3 mm), noisy delayed vision at 10 Hz, corrections applied while moving.
The end of the path must land on the true nacelle axis (brief section 11: 0.5 mm, 0.05 deg)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.correction import Measurement, evaluate
from gateway.trajectory import plan_path, replan
from gateway.trajectory.path import homogeneous, nacelle_transform, pose_transforms


def test_closed_loop_lands_on_the_true_axis(cfg):
    rng = np.random.default_rng(7)
    error = homogeneous(Rotation.from_euler("ZY", [0.3, 0.2], degrees=True), [0.0, 3.0, 0.0])
    N_true = nacelle_transform(cfg) @ error
    plan, plan_start = plan_path(cfg), 0.0
    k, now = 0, 0.0
    applied = rejected = 0
    before = deque(maxlen=cfg.correction.agree_count)  # as gateway.daemon.corrections keeps them
    period, latency, ahead = 50, 0.05, 15  # a frame every 0.1 s, results 50 ms late, switch 30 ms ahead
    while True:
        k += period
        if k >= len(plan):
            break
        stamp = plan_start + plan.t[k]
        B = np.linalg.inv(N_true) @ pose_transforms(plan.pose[k])
        d = B[:3, 0]
        m = Measurement(
            stamp=stamp,
            position_mm=tuple(B[:3, 3] + rng.normal(0.0, 0.02, 3)),
            pitch_deg=math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))) + rng.normal(0.0, 0.005),
            yaw_deg=math.degrees(math.atan2(d[1], d[0])) + rng.normal(0.0, 0.005),
        )
        now = stamp + latency
        decision = evaluate(m, plan, plan_start, now, cfg, list(before))
        if decision.nacelle is not None:
            before.append(decision.nacelle)
        if not decision.accepted:
            rejected += 1
            continue
        switch = min(plan.index_at(now - plan_start) + ahead, len(plan) - 1)
        new = replan(plan, switch, decision.correction)
        plan_start += plan.t[switch]
        plan, k = new, 0
        applied += 1
    end = np.linalg.inv(N_true) @ pose_transforms(plan.pose[-1])
    position_error = np.linalg.norm(end[:3, 3] - [3000.0, 0.0, 0.0])
    angle_error = math.degrees(math.acos(min(1.0, end[0, 0])))
    assert 1 <= applied <= 6 and rejected > 100
    assert position_error < 0.5 and angle_error < 0.05, (position_error, angle_error, applied)
