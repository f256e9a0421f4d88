"""Supervision of the drives, checked every cycle: what makes the gateway stop all axes.

Causes (`Fault.kind`):
- heartbeat: a drive's heartbeat older than gateway.heartbeat_timeout_ms, or the drive left
  OPERATIONAL (it rebooted, or was stopped by someone else).
- emcy: an emergency message from a drive (code and its CiA 301/402 meaning).
- drive_fault: a drive's statusword shows FAULT while it should be enabled.
- following_error: |commanded - actual| beyond the axis's following_error_window (the gateway's own
  window, independent of the drive's 0x6065) for longer than gateway.following_error_time_ms.
- feedback: no TPDO position from a drive for gateway.feedback_loss_cycles cycles (not checked
  on a stepped clock, where the loop waits for the TPDOs).
- overrun: gateway.overrun_limit consecutive cycles whose work ran past the deadline.
- stall: a gap between two SYNCs longer than a cycle plus gateway.stall_limit_ms (the loop checks it).
- limit: a target that is, or within gateway.limit_margin_cycles would be, beyond an axis limit
  (checked by the loop's IK/limit step, reported through the same Fault).

Heartbeat age is wall time (time.monotonic_ns) even when the loop runs on a stepped clock, and it
counts only the time the gateway was listening (Master.read: a stall of the PC is no silent drive); the
drives produce heartbeats in real time. Checks allocate nothing unless they find a fault.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from gateway.cia import NMT_OPERATIONAL, NMT_STATES, SW_FAULT
from gateway.config import AXIS_NAMES, CellConfig
from gateway.master import AxisLink

FAULT_KINDS = ("heartbeat", "emcy", "drive_fault", "following_error", "feedback", "overrun", "stall", "limit")


@dataclass(frozen=True)
class Fault:
    kind: str
    axis: str | None
    message: str

    def as_dict(self) -> dict:
        return {"kind": self.kind, "axis": self.axis, "message": self.message}


class Supervisor:
    """Per-cycle checks against the config's windows and timeouts."""

    def __init__(self, cfg: CellConfig):
        g = cfg.gateway
        self.heartbeat_timeout_ns = int(g.heartbeat_timeout_ms * 1e6)
        self.heartbeat_timeout_ms = g.heartbeat_timeout_ms
        self.window = [cfg.axes[n].following_error_window for n in AXIS_NAMES]
        self.following_error_time_ms = g.following_error_time_ms
        self._beyond_cycles = int(g.following_error_time_ms // cfg.cycle_ms)
        """Cycles beyond the window that are still no fault (a fault from the next one on)."""
        self.beyond = [0] * len(AXIS_NAMES)
        """Consecutive cycles each axis's following error has been beyond its window."""
        self.overrun_limit = g.overrun_limit
        self.feedback_loss_cycles = g.feedback_loss_cycles

    def check(
        self,
        links: list[AxisLink],
        enabled: list[bool],
        following_error: list[float],
        sync_count: int,
        consecutive_overruns: int,
        check_feedback: bool,
    ) -> Fault | None:
        """The first fault found this cycle, or None."""
        now = time.monotonic_ns()
        for link in links:
            age = now - link.heartbeat_ns
            if age > self.heartbeat_timeout_ns:
                return Fault(
                    "heartbeat",
                    link.axis,
                    f"heartbeat lost from {link.label}: none for {age / 1e6:.0f} ms "
                    f"(timeout {self.heartbeat_timeout_ms:g} ms)",
                )
            if link.nmt_state != NMT_OPERATIONAL:
                state = NMT_STATES.get(link.nmt_state, str(link.nmt_state))
                return Fault(
                    "heartbeat", link.axis, f"{link.label} left OPERATIONAL (heartbeat says {state})"
                )
        for link in links:
            if link.emergencies:
                emcy = link.emergencies.popleft()
                return Fault("emcy", link.axis, f"{link.label}: {emcy}")
        for i, link in enumerate(links):
            if enabled[i] and link.statusword & SW_FAULT:
                return Fault(
                    "drive_fault",
                    link.axis,
                    f"{link.label} is in {link.state} (statusword 0x{link.statusword:04X})",
                )
        beyond = self.beyond
        for i, link in enumerate(links):
            beyond[i] = beyond[i] + 1 if enabled[i] and abs(following_error[i]) > self.window[i] else 0
            if beyond[i] > self._beyond_cycles:
                return Fault(
                    "following_error",
                    link.axis,
                    f"following error of {link.axis} {following_error[i]:+.4f} beyond its window "
                    f"{self.window[i]:g} for {beyond[i]} cycles "
                    f"(following_error_time_ms {self.following_error_time_ms:g}; {link.label})",
                )
        if check_feedback:
            for link in links:
                if sync_count - link.feedback_at > self.feedback_loss_cycles:
                    return Fault(
                        "feedback",
                        link.axis,
                        f"no position feedback from {link.label} for {sync_count - link.feedback_at} cycles",
                    )
        if consecutive_overruns >= self.overrun_limit:
            return Fault("overrun", None, f"{consecutive_overruns} consecutive cycles overran their deadline")
        return None
