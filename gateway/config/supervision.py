"""`gateway:` section: boot, bus budget, real-time loop, supervision and recording of the daemon."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .base import NodeId, PositiveFloat, Section


class GatewayConfig(Section):
    """Daemon settings (times in s or ms as named, shares in 0..1).

    boot_timeout_s: how long to wait for every configured node's boot-up or heartbeat.
    sdo_timeout_s: timeout of one SDO transfer during configuration.
    enable_timeout_s: timeout of one CiA 402 state transition while enabling or resetting a drive.
    heartbeat_ms: heartbeat producer period written to each drive (0x1017), ms.
    heartbeat_timeout_ms: consumer timeout for each drive's heartbeat (gateway side), ms.
    node_id: the gateway's own node id: it produces a heartbeat that the drives consume (0x1016).
    max_bus_load: refuse a configuration whose worst-case bus load exceeds this share (0..1).
    pdo_layout: "standard" (controlword + target / statusword + position) or "lean"
      (docs/rt-loop.md, bus budget).
    sync_source: "auto" (kernel-timed on socketcan, else produced by the loop), "kernel" (socketcan's
      broadcast manager sends SYNC every cycle, the loop follows it) or "loop" (the loop sends SYNC
      at its absolute deadlines).
    rt_priority: SCHED_FIFO priority of the loop thread (1..99), 0 = normal scheduling.
    spin_us: the loop sleeps to this long before each deadline, then spins on the clock, us.
    read_us: the loop reads the bus this long before each SYNC (the previous SYNC's TPDOs,
      heartbeats, EMCY, SDO replies), us; 0 = half the cycle. Above spin_us and below the cycle;
      a TPDO that arrives later is read a cycle later.
    overrun_limit: this many consecutive overrun cycles is a fault.
    feedback_loss_cycles: this many cycles without a drive's position TPDO is a fault.
    stop_time_s: duration of a controlled stop (pause, fault) along the path, s; 0 = derived from
      each axis's vmax / amax.
    limit_margin_cycles: a target that would cross an axis limit within this many cycles at the
      current velocity is a fault before it reaches the drive.
    status_hz: rate of the status publication on cell/<id>/gateway/status, Hz.
    record_dir: directory of the run records (relative to the config file).
    record_flush_s: the run record is flushed to disk at least this often, s.
    end_tolerance: a job completes when every axis is within this share of its following-error
      window of the plan's last sample.
    """

    boot_timeout_s: PositiveFloat = 5.0
    sdo_timeout_s: PositiveFloat = 0.5
    enable_timeout_s: PositiveFloat = 0.5
    heartbeat_ms: PositiveFloat = 100.0
    heartbeat_timeout_ms: PositiveFloat = 300.0
    node_id: NodeId = 127
    max_bus_load: Annotated[float, Field(gt=0, le=1.0)] = 0.8
    pdo_layout: Literal["standard", "lean"] = "standard"
    sync_source: Literal["auto", "kernel", "loop"] = "auto"
    rt_priority: Annotated[int, Field(ge=0, le=99)] = 0
    spin_us: Annotated[float, Field(ge=0, le=5000)] = 200.0
    read_us: Annotated[float, Field(ge=0, le=100000)] = 0.0
    overrun_limit: Annotated[int, Field(ge=1)] = 5
    feedback_loss_cycles: Annotated[int, Field(ge=1)] = 10
    stop_time_s: Annotated[float, Field(ge=0, le=30)] = 0.0
    limit_margin_cycles: Annotated[int, Field(ge=0, le=1000)] = 5
    status_hz: Annotated[float, Field(ge=1, le=200)] = 20.0
    record_dir: str = "../runs"
    record_flush_s: PositiveFloat = 0.2
    end_tolerance: Annotated[float, Field(gt=0, le=1.0)] = 0.5
