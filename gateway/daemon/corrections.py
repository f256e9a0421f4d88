"""Vision corrections of the running job: fuse every pose into a nacelle estimate, steer the plan onto
it until the path's end, then align once at rest.

`Corrector` is the policy, driven by two calls that a caller makes on its own clock: `handle(pose,
now)` for each vision pose and `tick(now)` a few times a second. The daemon's `CorrectionWorker`
calls them from one worker thread (never the cycle) on the wall clock, fed by the
`cell/<id>/vision/pose` subscriber; simulated time calls them from the stepped loop's thread, so a
seeded run is deterministic.

- Every valid pose becomes an observation of the nacelle (gateway.correction.observation), with
  the target pose the axes really had at the image's stamp (from the drives' feedback: the image
  shows the axes where they were, a following lag behind their targets), and is fused by the
  job's gateway.estimator.NacelleEstimator; an outlier is refused by its chi-square test and
  counted.
- While the job's path streams at full rate and the estimate is trusted, a correction goes out
  whenever the estimate would move the path's end by more than the thresholds: replan from a sample
  `lead_s` ahead of the loop; a newer correction supersedes one still waiting or blending in.
- After the path (correction.final_align): dwell, let the poses at rest refine the estimate, move
  to the corrected goal with a small jerk-limited move, repeat until within final_mm / final_deg
  or final_max_moves moves. Its outcome is in the status (`corrections.final`) and the run record.

Counters, the estimate and the last reason go into the gateway's status (`corrections`); every
pose, its decision and every estimate are events of the run record.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.correction import (
    Measurement,
    insignificance,
    next_correction,
    observation,
    refusal,
    target_correction,
)
from gateway.estimator import DOF, NacelleEstimator, predict, residual
from gateway.messaging import KeySpace, MessageError, decode
from gateway.messaging.replay import ReplayGuard
from gateway.rt.clock import compute_thread
from gateway.states import LoopState as S
from gateway.trajectory import TrajectoryError, plan_move, replan
from gateway.trajectory.path import nacelle_transform, pose_transforms

RATE_WINDOW_S = 0.01
"""The feedback interval over which a pose's rate of change is taken (a few cycles: smooth, local)."""

log = logging.getLogger(__name__)


def _pose5(T: np.ndarray) -> list[float]:
    """[x, y, z mm, pitch, yaw deg] of a target frame (4x4) for the platform's IK."""
    d = T[:3, 0]
    return [
        *T[:3, 3],
        math.degrees(-math.asin(max(-1.0, min(1.0, d[2])))),
        math.degrees(math.atan2(d[1], d[0])),
    ]


class Corrector:
    """See the module docstring. `gateway` is the daemon's Gateway (its loop, platform and move())."""

    def __init__(self, gateway, lead_s: float = 0.06):
        self.gw = gateway
        self.loop = gateway.loop
        self.cfg = gateway.cfg
        self.lead_s = lead_s
        self.A_T_B = nacelle_transform(self.cfg)
        self.counts: Counter = Counter()
        self.reasons: Counter = Counter()
        """Refusals by the reason's first word (invalid, stale, outlier, implausible, ...)."""
        self.last_reason: str | None = None
        self.estimator: NacelleEstimator | None = None
        self.final: dict | None = None
        self._lock = threading.Lock()
        self._job_id: int | None = None
        self._job_seen = 0.0
        """`now` when the job was first seen."""
        self._plans: list[tuple[object, float]] = []
        """(plan, time its sample 0 was commanded) of the job, oldest first."""
        self._rest: tuple[np.ndarray, float] | None = None
        """(commanded target pose at rest, since when) while the loop holds."""
        self._path_plan = None
        """The newest plan of the job's path (its last phase), with the corrections it carries."""
        self.last_pose_at: float | None = None
        """`now` of the newest pose handed to handle(), valid or not (the caller's clock)."""
        self.silent = False
        """No pose for correction.silence_s while a job runs (logged and recorded once)."""

    # -- entry points -----------------------------------------------------------------------------
    def handle(self, message: dict, now: float) -> None:
        """One vision pose (a decoded `cell/<id>/vision/pose` payload as a dict) at time `now`."""
        with self._lock:
            self._track(now)
            self.last_pose_at = now
            if self.silent:
                self.silent = False
                log.info("vision poses again")
                self.loop.event("vision_back")
            try:
                m = Measurement.from_message(message)
            except ValueError as exc:
                return self._count("invalid", str(exc))
            why = refusal(m, now, self.cfg)
            if why is not None:
                return self._count("invalid" if why.startswith("invalid") else "rejected", why)
            if self.estimator is None:
                return self._count("skipped", "no job")
            A_p, C = self._seen_at(m.stamp)
            if A_p is None:
                return self._count("skipped", "no axis feedback known at the image's stamp")
            why = self._implausible(m, A_p, C)
            if why is not None:
                return self._count("rejected", why)
            obs = observation(m, A_p, self.cfg, self._rate_at(m.stamp, A_p))
            why = self.estimator.add(obs)
            self.loop.event(
                "vision_pose", stamp=m.stamp, z=obs.z.tolist(), sigma=obs.sigma.tolist(), refused=why
            )
            if why is not None:
                return self._count("rejected", why)
            self.counts["fused"] += 1
            est = self.estimator
            self.loop.event(
                "estimate",
                stamp=m.stamp,
                x=est.x.tolist(),
                sigma=est.sigma.tolist(),
                poses=len(est.observations),
            )
            self._steer(now)

    def tick(self, now: float) -> None:
        """Job tracking and the final alignment's steps (call a few times a second, or every cycle)."""
        with self._lock:
            self._track(now)
            self._watch_silence(now)
            self._final_step(now)

    def status(self) -> dict:
        with self._lock:
            kinds = ("applied", "rejected", "invalid", "replayed", "skipped", "fused")
            out = {k: self.counts.get(k, 0) for k in kinds}
            out["last_reason"] = self.last_reason
            out["by_reason"] = dict(self.reasons)
            est = self.estimator
            if est is not None:
                out["estimate"] = {
                    "x": [float(v) for v in est.x],
                    "sigma": [float(v) for v in est.sigma],
                    "poses": len(est.observations),
                    "trusted": est.trusted,
                }
            out["final"] = dict(self.final) if self.final else None
            out["last_pose_at"] = self.last_pose_at
            out["silent"] = self.silent
            return out

    def refuse(self, kind: str, reason: str) -> None:
        """Count a pose refused before it reached `handle` (undecodable, replayed)."""
        with self._lock:
            self._count(kind, reason)

    # -- bookkeeping ------------------------------------------------------------------------------
    def _count(self, kind: str, reason: str) -> None:
        self.counts[kind] += 1
        self.reasons[reason.split(":")[0]] += 1
        self.last_reason = reason
        if kind in ("invalid", "replayed"):
            log.warning("vision pose refused", extra={"fields": {"reason": reason}})

    def _track(self, now: float) -> None:
        """Follow the loop: a new job resets the estimate; note each plan's start and rest phases."""
        snap = self.loop.snapshot_now
        job = snap.job
        if job is not None and job.id != self._job_id:
            self._job_id, self._job_seen, self.silent = job.id, now, False
            self.estimator = NacelleEstimator.for_config(self.A_T_B, self.cfg.correction)
            self._plans, self._rest, self.final, self._path_plan = [], None, None, None
        pb = snap.playback
        if pb is not None:
            self._rest = None
            if not self._plans or self._plans[-1][0] is not pb.plan:
                self._plans.append((pb.plan, now - snap.u * pb.plan.dt))
                del self._plans[:-8]
                on_path = job is not None and job.phase == len(job.plans) - 1 and snap.state == S.RUNNING
                if on_path and not snap.rejoining:
                    self._path_plan = pb.plan
        elif snap.state == S.IDLE and self._rest is None:
            q = [c / p for c, p in zip(snap.cmd, self.loop.cpu)]
            self._rest = (pose_transforms(self.gw.platform.forward(np.array(q))), now)

    def _watch_silence(self, now: float) -> None:
        """A vision service that dies or hangs mid-job stops the poses, not the job: say so once."""
        job = self.loop.snapshot_now.job
        if self.silent or job is None or job.id != self._job_id or job.state not in ("running", "settling"):
            return
        since = self._job_seen if self.last_pose_at is None else max(self.last_pose_at, self._job_seen)
        if now - since > self.cfg.correction.silence_s:
            self.silent = True
            age = None if self.last_pose_at is None else round(now - self.last_pose_at, 3)
            fields = {"last_pose_s_ago": age, "job": job.id, "corrections": self.counts["applied"]}
            log.warning("no vision pose: the job goes on, on the estimate it has", extra={"fields": fields})
            self.loop.event("vision_silent", **fields)

    def _seen_at(self, stamp: float) -> tuple[np.ndarray | None, np.ndarray]:
        """(the target pose the axes really had at `stamp` (4x4, A), the correction the plan then
        carried). The image shows where the axes were, not where they were told to be: from the
        drives' feedback around the stamp (RtLoop.actual_at), so a following lag is no error."""
        q = self.loop.actual_at(stamp)
        if q is None:
            return None, np.eye(4)
        A_p = pose_transforms(self.gw.platform.forward(np.array(q)))
        path_C = self._path_plan.correction if self._path_plan is not None else np.eye(4)
        for plan, start in reversed(self._plans):
            if stamp >= start:
                # moves (the approach, the final alignment's) carry no correction of their own
                return A_p, path_C if math.isinf(plan.corridor_limit_mm) else plan.correction
        return A_p, path_C

    def _rate_at(self, stamp: float, A_p: np.ndarray) -> np.ndarray | None:
        """How fast the measured quantities [x, y, z, pitch, yaw] in B changed at `stamp` (per s),
        from the axes' feedback RATE_WINDOW_S before it: what a stamp error costs."""
        earlier = self.loop.actual_at(stamp - RATE_WINDOW_S)
        if earlier is None:
            return None
        A_q = pose_transforms(self.gw.platform.forward(np.array(earlier)))
        B_inv = np.linalg.inv(self.A_T_B)
        now_z, then_z = predict(np.zeros(DOF), B_inv @ np.stack([A_p, A_q]))
        return residual(then_z, now_z) / RATE_WINDOW_S

    def _implausible(self, m: Measurement, A_p: np.ndarray, C: np.ndarray) -> str | None:
        """A pose far from where the plan believed the target (a wrong detection)."""
        c = self.cfg.correction
        B_p = np.linalg.inv(C @ self.A_T_B) @ A_p
        d = m.axis()
        dev_mm = float(np.linalg.norm(np.asarray(m.position_mm) - B_p[:3, 3]))
        dev_deg = math.degrees(math.acos(max(-1.0, min(1.0, float(B_p[:3, 0] @ d)))))
        if dev_mm > c.max_jump_mm or dev_deg > c.max_jump_deg:
            return (
                f"implausible: deviation {dev_mm:.3f} mm / {dev_deg:.4f} deg is beyond "
                f"max_jump_mm = {c.max_jump_mm:g} / max_jump_deg = {c.max_jump_deg:g}"
            )
        return None

    # -- steering the running path ----------------------------------------------------------------
    def _steer(self, now: float) -> None:
        snap, est = self.loop.snapshot_now, self.estimator
        job, pb = snap.job, snap.playback
        streaming = (
            snap.state == S.RUNNING
            and job is not None
            and job.phase == len(job.plans) - 1
            and pb is not None
            and not pb.ramping
            and pb.rate == 1.0
            and not snap.rejoining
        )
        if not est.trusted or not streaming:
            return
        plan = pb.plan
        why = insignificance(est.x, est.sigma, plan.correction, self.cfg)
        if why is not None:
            self.last_reason = why
            return
        index = min(int(snap.u + self.lead_s / plan.dt) + 1, len(plan) - 1)
        nT, why = next_correction(target_correction(est.transform(), self.cfg), plan, index, self.cfg)
        if nT is None:
            self.last_reason = why
            return
        try:
            new_plan = replan(plan, index, nT)
        except TrajectoryError as exc:
            return self._count("rejected", f"replan: {exc}")
        T = new_plan.correction
        rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec(degrees=True)
        correction = [float(v) for v in np.concatenate([T[:3, 3], rotvec])]
        try:
            offered = self.loop.offer_replan(pb, new_plan, index, correction)
        except TimeoutError as exc:
            return self._count("skipped", f"replan not taken: {exc}")
        if offered:
            self.counts["applied"] += 1
            self.last_reason = why
            self.loop.event("correction", reason=why, index=index, correction=correction)
        else:
            self._count("skipped", "the loop moved past the replanned sample")

    # -- the final alignment at rest -------------------------------------------------------------
    def _final_step(self, now: float) -> None:
        c, snap, est = self.cfg.correction, self.loop.snapshot_now, self.estimator
        if not c.final_align or est is None or not est.trusted or self._path_plan is None:
            return
        final = self.final
        if final is None:
            job = snap.job
            if job is None or job.id != self._job_id or job.state != "completed" or self._rest is None:
                return
            final = self.final = {"state": "dwell", "moves": 0, "started": now, "seconds": 0.0}
        if final["state"] in ("done", "failed"):
            return
        final["seconds"] = now - final["started"]
        if snap.state == S.FAULT:
            return self._final_end("failed", f"fault: {snap.fault.message if snap.fault else ''}")
        if final["state"] == "moving":
            if snap.state == S.IDLE and self._rest is not None:
                final["state"] = "dwell"
            return
        if snap.state != S.IDLE or self._rest is None or now - self._rest[1] < c.final_dwell_s:
            return
        goal = self._final_goal()
        rest = self._rest[0]
        err_mm = float(np.linalg.norm(goal[:3, 3] - rest[:3, 3]))
        err_deg = math.degrees(math.acos(max(-1.0, min(1.0, float(goal[:3, 0] @ rest[:3, 0])))))
        final.update(error_mm=err_mm, error_deg=err_deg)
        if err_mm <= c.final_mm and err_deg <= c.final_deg:
            return self._final_end("done", "within final_mm / final_deg")
        if final["moves"] >= c.final_max_moves:
            return self._final_end("done", f"final_max_moves = {c.final_max_moves} reached")
        try:
            q_now = np.array([a / p for a, p in zip(snap.actual, self.loop.cpu)])
            self.loop.move(
                plan_move(self.gw.platform, q_now, _pose5(goal), self.cfg.cycle_s), name="final alignment"
            )
        except (ValueError, RuntimeError, TimeoutError) as exc:  # a limit, the workspace, a refused move
            return self._final_end("failed", f"move: {exc}")
        final["moves"] += 1
        final["state"] = "moving"
        self._rest = None
        self.loop.event("final_alignment", step=final["moves"], error_mm=err_mm, error_deg=err_deg)

    def _final_goal(self) -> np.ndarray:
        """The path's last target, carried from the path plan's correction onto the estimate."""
        path = self._path_plan
        end = pose_transforms(path.pose[-1])
        C = target_correction(self.estimator.transform(), self.cfg)
        return C @ np.linalg.inv(path.correction) @ end

    def _final_end(self, state: str, reason: str) -> None:
        self.final.update(state=state, reason=reason)
        self.loop.event("final_alignment", **self.final)


class CorrectionWorker:
    """The daemon's side: vision poses from Zenoh, newest only, into a Corrector on a worker thread."""

    def __init__(self, corrector: Corrector, session, tick_s: float = 0.05):
        from gateway.messaging.vision import VisionPose

        self.corrector = corrector
        self.model = VisionPose
        self.tick_s = tick_s
        self._latest = None
        c = corrector.cfg.correction
        self._replay = ReplayGuard(forget_s=c.max_age_s + c.max_future_s)  # gateway.messaging.replay
        self._wake = threading.Condition()
        self._stop = False
        keys = KeySpace(corrector.cfg.cell_id)
        self._sub = session.declare_subscriber(keys.vision_pose, self._on_sample)
        self._thread = compute_thread(self._run, "corrections")  # the estimator's fits and replans
        self._thread.start()

    def _on_sample(self, sample) -> None:
        try:
            pose = decode(self.model, sample.payload.to_bytes())
        except MessageError as exc:
            self.corrector.refuse("invalid", str(exc))
            return
        if refusal := self._replay.check(ReplayGuard.source_of(sample), pose.seq, pose.stamp):
            self.corrector.refuse("replayed", refusal)
            return
        with self._wake:
            self._latest = pose
            self._wake.notify()

    def _run(self) -> None:
        while True:
            with self._wake:
                self._wake.wait_for(lambda: self._latest is not None or self._stop, self.tick_s)
                if self._stop:
                    return
                pose, self._latest = self._latest, None
            try:
                if pose is not None:
                    self.corrector.handle(pose.model_dump(), time.time())
                self.corrector.tick(time.time())
            except Exception as exc:  # one bad step must not end the corrections for good
                log.exception("correction step failed", extra={"fields": {"error": str(exc)}})
                self.corrector.refuse("rejected", f"internal: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
