"""`gateway:` section: boot, bus budget, real-time loop, supervision and recording of the daemon."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .base import NodeId, PositiveFloat, Section


class GatewayConfig(Section):
    """Daemon settings (times in s or ms as named, shares in 0..1)."""

    boot_timeout_s: PositiveFloat = Field(
        5.0, description="How long to wait for every configured node's boot-up or heartbeat, s."
    )
    sdo_timeout_s: PositiveFloat = Field(
        0.5, description="Timeout of one SDO transfer during configuration, s."
    )
    enable_timeout_s: PositiveFloat = Field(
        0.5, description="Timeout of one CiA 402 state transition while enabling or resetting a drive, s."
    )
    heartbeat_ms: PositiveFloat = Field(
        100.0, description="Heartbeat producer period written to each drive (0x1017), ms."
    )
    heartbeat_timeout_ms: PositiveFloat = Field(
        300.0, description="Consumer timeout for each drive's heartbeat (gateway side), ms."
    )
    node_id: NodeId = Field(
        127,
        description="The gateway's own node id: it produces a heartbeat that the drives consume (0x1016).",
    )
    max_bus_load: Annotated[float, Field(gt=0, le=1.0)] = Field(
        0.8, description="Refuse a configuration whose worst-case bus load exceeds this share (0..1)."
    )
    pdo_layout: Literal["standard", "lean"] = Field(
        "standard",
        description='"standard" (controlword + target / statusword + position) or "lean" (4-byte target, '
        "the controlword only when it changes, 4-byte position, the statusword event-driven).",
    )
    sync_source: Literal["auto", "kernel", "loop"] = Field(
        "auto",
        description='"auto" (kernel-timed on socketcan, else produced by the loop), "kernel" (socketcan\'s '
        'broadcast manager sends SYNC every cycle, the loop follows it) or "loop" (the loop sends SYNC '
        "at its absolute deadlines).",
    )
    setpoint_extrapolation_ms: Annotated[float, Field(ge=0, le=1000)] = Field(
        0.0,
        description="A drive that gets no set-point for a SYNC (the loop, the process or the machine late) "
        "goes on at its last set-point velocity for up to this long, then holds; the plan keeps to the "
        "SYNCs, so the axis never stops and restarts. Needs the SYNC counter and the set-point counter "
        "0x2001:1 in the RPDO (both added while this is on); 0 = the drives hold the last set-point and "
        "the plan waits for them (gateway.rt.loop), ms.",
    )
    rt_priority: Annotated[int, Field(ge=0, le=99)] = Field(
        0, description="SCHED_FIFO priority of the loop thread (1..99), 0 = normal scheduling."
    )
    spin_us: Annotated[float, Field(ge=0, le=5000)] = Field(
        200.0, description="The loop sleeps to this long before each deadline, then spins on the clock, us."
    )
    read_us: Annotated[float, Field(ge=0, le=100000)] = Field(
        0.0,
        description="The loop reads the bus this long before each SYNC (the previous SYNC's TPDOs, "
        "heartbeats, EMCY, SDO replies), us; 0 = half the cycle. Above spin_us and below the cycle; "
        "a TPDO that arrives later is read a cycle later.",
    )
    # Sized for a general-purpose PC, whose scheduler stalls a thread for tens of ms now and then
    # (seen here: up to 33 ms on a 2-core VM); a late cycle is safe, only a long gap stops the cell.
    overrun_limit: Annotated[int, Field(ge=1)] = Field(
        25, description="This many consecutive overrun cycles is a fault (a loop that cannot keep its cycle)."
    )
    following_error_time_ms: Annotated[float, Field(ge=0, le=1000)] = Field(
        20.0,
        description="A following error beyond the axis's window is a fault when it lasts longer than this, "
        "ms (the gateway's 0x6066); 0 = at once. A drive's TPDO that comes a few SYNCs late reads as the "
        "answer to the newest SYNC, a following error of those cycles' motion until the next one.",
    )
    feedback_loss_cycles: Annotated[int, Field(ge=1)] = Field(
        50, description="This many cycles without a drive's position TPDO is a fault."
    )
    stall_limit_ms: Annotated[float, Field(gt=0, le=10000)] = Field(
        250.0,
        description="A gap between two SYNCs this much longer than the cycle is a fault (a controlled stop); "
        "shorter stalls are safe (gateway.rt.loop: the plan waits) and only recorded, ms.",
    )
    stop_time_s: Annotated[float, Field(ge=0, le=30)] = Field(
        0.0,
        description="Duration of a controlled stop (pause, fault) along the path, s; 0 = derived from each "
        "axis's vmax / amax.",
    )
    limit_margin_cycles: Annotated[int, Field(ge=0, le=1000)] = Field(
        5,
        description="A target that would cross an axis limit within this many cycles at the current "
        "velocity is a fault before it reaches the drive.",
    )
    status_hz: Annotated[float, Field(ge=1, le=200)] = Field(
        20.0, description="Rate of the status publication on cell/<id>/gateway/status, Hz."
    )
    record_dir: str = Field(
        "../runs", description="Directory of the run records (relative to the config file)."
    )
    record_flush_s: PositiveFloat = Field(
        0.2, description="The run record is flushed to disk at least this often, s."
    )
    end_tolerance: Annotated[float, Field(gt=0, le=1.0)] = Field(
        0.5,
        description="A job completes when every axis is within this share of its following-error window "
        "of the plan's last sample.",
    )
