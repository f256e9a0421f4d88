"""Vision corrections of the running job: subscribe, validate, decide, replan, hand over at a cycle.

`cell/<id>/vision/pose` samples are decoded as VisionPose (a payload that fails validation is
counted and logged, never acted on) and kept newest-only. A worker thread (never the cycle) takes
the newest one while the job's path streams at full rate, asks gateway.correction.evaluate for a
bounded correction against the planned pose at the image's stamp (and the nacelle poses the job's
previous measurements implied: a measurement that disagrees is not applied), and, if accepted, has
gateway.trajectory.replan blend it into the rest of the plan from a sample a little ahead of the
loop (`lead_s`), which the loop swaps in when it gets there. Counters and the last reason go into
the gateway's status (`corrections`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.messaging import KeySpace, MessageError, decode
from gateway.messaging.replay import ReplayGuard

log = logging.getLogger(__name__)


class CorrectionWorker:
    def __init__(self, gateway, session, lead_s: float = 0.06):
        from gateway.messaging.vision import VisionPose

        self.gw = gateway
        self.model = VisionPose
        self.lead_s = lead_s
        self._latest = None
        self._previous: tuple[int, deque] = (-1, deque())
        """(job id, the nacelle poses N_true the job's last measurements implied, newest last)."""
        self._wake = threading.Condition()
        self._stop = False
        c = gateway.cfg.correction
        self._replay = ReplayGuard(forget_s=c.max_age_s + c.max_future_s)  # gateway.messaging.replay
        self._sub = session.declare_subscriber(KeySpace(gateway.cfg.cell_id).vision_pose, self._on_sample)
        self._thread = threading.Thread(target=self._run, name="corrections", daemon=True)
        self._thread.start()

    def _on_sample(self, sample) -> None:
        try:
            pose = decode(self.model, sample.payload.to_bytes())
        except MessageError as exc:
            self._count("invalid", str(exc))
            return
        if refusal := self._replay.check(ReplayGuard.source_of(sample), pose.seq, pose.stamp):
            self._count("replayed", refusal)
            return
        with self._wake:
            self._latest = pose
            self._wake.notify()

    def _count(self, kind: str, reason: str) -> None:
        c = self.gw.corrections
        c[kind] = c.get(kind, 0) + 1
        c["last_reason"] = reason
        if kind in ("invalid", "replayed"):
            log.warning("vision pose refused", extra={"fields": {"reason": reason}})

    def _run(self) -> None:
        from gateway.correction import Measurement, evaluate
        from gateway.trajectory import replan

        loop, cfg = self.gw.loop, self.gw.cfg
        while True:
            with self._wake:
                self._wake.wait_for(lambda: self._latest is not None or self._stop)
                if self._stop:
                    return
                pose, self._latest = self._latest, None
            with loop.lock:
                pb, job = loop.playback, loop.job
                streaming = (
                    loop.state == "RUNNING"
                    and job is not None
                    and job.phase == len(job.plans) - 1
                    and pb is not None
                    and not pb.ramping
                    and pb.rate == 1.0
                    and loop.pending is None
                )
                u = pb.u if pb is not None else 0.0
            if not streaming:
                self._count("skipped", "not streaming the job's path at full rate")
                continue
            plan, now = pb.plan, time.time()
            if self._previous[0] != job.id:
                self._previous = (job.id, deque(maxlen=cfg.correction.agree_count))
            previous = self._previous[1]
            try:
                decision = evaluate(
                    Measurement.from_message(pose.model_dump()),
                    plan,
                    now - u * plan.dt,
                    now,
                    cfg,
                    list(previous),
                )
            except ValueError as exc:
                self._count("rejected", str(exc))
                continue
            if decision.nacelle is not None:
                previous.append(decision.nacelle)
            if not decision.accepted:
                self._count("rejected", decision.reason)
                continue
            index = int(u + self.lead_s / plan.dt) + 1
            try:
                new_plan = replan(plan, min(index, len(plan) - 1), decision.correction)
            except ValueError as exc:
                self._count("rejected", f"replan: {exc}")
                continue
            T = new_plan.correction
            rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec(degrees=True)
            correction = [float(v) for v in np.concatenate([T[:3, 3], rotvec])]
            if loop.offer_replan(pb, new_plan, index, correction):
                self._count("applied", decision.reason)
                loop.event(
                    "correction",
                    reason=decision.reason,
                    index=index,
                    deviation_mm=decision.deviation_mm,
                    deviation_deg=decision.deviation_deg,
                )
            else:
                self._count("rejected", "the loop moved past the replanned sample")

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
