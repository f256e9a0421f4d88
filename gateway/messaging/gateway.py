"""Gateway daemon messages: status out (cell/<id>/gateway/status), commands in (cell/<id>/gateway/cmd/<verb>).

GatewayStatus (published at gateway.status_hz):
  stamp, seq; state: DISABLED | ENABLING | IDLE | RUNNING | MOVING | PAUSING | PAUSED | STOPPING |
  FAULT | DISABLING;
  fault: {kind, axis, message} or null; axes: {X: AxisStatus, ...};
  actual_stamp: when the axes' actual positions were sampled (the SYNC their TPDOs answered; null
  before the first feedback): a camera that pairs a frame with them stamps it with this;
  job: JobStatus or null;
  pose: planned target pose in A [x, y, z mm, pitch, yaw deg] (null entries before any plan);
  correction: active correction [dx, dy, dz mm, rx, ry, rz rotation vector deg];
  corrections: {applied, rejected, invalid, replayed, skipped, fused, last_reason, by_reason,
  estimate, final, last_pose_at (when the newest pose came, epoch s), silent (none for
  correction.silence_s while a job runs)}; cycle: {period_ms, count, jitter_us {p50, p99, max},
  busy_us, late, missed, overruns, cpu_share}.

Command requests (query payload, JSON; an empty payload means `{}` for verbs without arguments),
served only on their exact key (a wildcard or an unknown verb is refused, nothing runs):
  start: {path?: CSV file of a path in frame B (default: trajectory.path); only inside
    trajectory.jobs_dir or the config's directory, see gateway.daemon.jobs}
  move:  {pose: [x, y, z mm, pitch, yaw deg]} (target centre in frame A)
  pause, resume, abort, reset, status, align: {} (align: {timeout_s?})
  Unknown keys, wrong types and non-finite numbers are refused. stamp and seq are optional here.
  request_id (optional, 1-64 of A-Z a-z 0-9 _ . : -): a request is run once per id; a repeat of it
  (a retry after a lost answer) gets the first answer; an id reused for another request is refused.
  The cellgate client sends a fresh id with every command.

CommandReply (the answer; an error is sent as a zenoh error reply with the same JSON):
  stamp, seq; verb; ok; result (object) or error (one line naming what is wrong).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from .schema import Message

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
VERBS = ("start", "pause", "resume", "abort", "reset", "status", "move", "align")


class AxisStatus(BaseModel):
    """One axis: positions in its unit (mm or deg) and counts, drive state, NMT state."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    node_id: int
    actual: FiniteFloat
    target: FiniteFloat
    actual_counts: int
    target_counts: int
    following_error: FiniteFloat
    drive_state: str
    statusword: int
    nmt: int
    enabled: bool


class FaultInfo(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: str
    axis: str | None
    message: str


class JobStatus(BaseModel):
    """The current or last job; state: running, pausing, paused, stopping, settling, completed,
    aborted, faulted. index/samples/progress refer to the playing phase (approach, then path)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: int
    name: str
    state: str
    phase: int
    phases: int
    paused_at: dict[str, Any] | None = None
    started: float
    ended: float | None = None
    index: float | None = None
    samples: int | None = None
    progress: float | None = None


class GatewayStatus(Message):
    """The daemon's status (see the module docstring)."""

    cell_id: str
    state: str
    fault: FaultInfo | None
    axes: dict[str, AxisStatus]
    actual_stamp: FiniteFloat | None = None
    job: JobStatus | None
    pose: list[FiniteFloat | None]
    correction: list[FiniteFloat]
    corrections: dict[str, Any]
    cycle: dict[str, Any]


class CommandRequest(BaseModel):
    """Base of the command payloads: strict keys, optional stamp/seq."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stamp: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    seq: Annotated[int, Field(ge=0)] | None = None
    request_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")] | None = None


class StartRequest(CommandRequest):
    path: Annotated[str, Field(min_length=1)] | None = None


class MoveRequest(CommandRequest):
    pose: Annotated[list[FiniteFloat], Field(min_length=5, max_length=5)]


class AlignRequest(CommandRequest):
    timeout_s: Annotated[float, Field(gt=0, le=600, allow_inf_nan=False)] | None = None


REQUESTS: dict[str, type[CommandRequest]] = {
    "start": StartRequest,
    "move": MoveRequest,
    "align": AlignRequest,
    **{v: CommandRequest for v in ("pause", "resume", "abort", "reset", "status")},
}


class CommandReply(Message):
    verb: str
    ok: bool
    result: dict[str, Any] | None = None
    error: str | None = None
