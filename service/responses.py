"""Response bodies of the REST API, field by field, so `/openapi.json` documents what each route
returns.

A route filters what it returns through its model: a field left out here is left out of the
response. Fields that only some objects carry default to None and are marked "absent"; the routes
returning them serialize with `response_model_exclude_unset`, so such a field stays absent on
the wire rather than turning into null.
"""

from __future__ import annotations

from pydantic import BaseModel, Field

from service.schemas import SessionState


class Health(BaseModel):
    status: str = Field(description='"ok" while the process serves requests')


class Readiness(BaseModel):
    ready: bool = Field(description="false: the reasons say why (HTTP 503)")
    reasons: list[str]
    model_loaded: bool
    model_backend: str = Field(description="the backend's name (thread, process, ray)")
    scenes: list[str] = Field(description="scene ids")
    accepting_sessions: bool
    sessions: int
    degraded_sessions: int = Field(description="informational: they do not make it unready")


class ModelInfo(BaseModel):
    name: str = Field(description="the checkpoint's file name, or untrained:CONFIG")
    sha256: str
    untrained: bool = Field(description="random weights: the poses mean nothing")
    config: str
    window: int = Field(description="frames per model window")
    stride: int = Field(description="the config's frames published per window")
    steps: int = Field(description="the config's respaced diffusion steps")
    uses_scene: bool


class WorkerCounters(BaseModel):
    forward_passes: int = Field(description="batched model calls")
    windows: int = Field(description="session windows run (a pass can batch several)")
    busy_s: float


class ServiceStatus(BaseModel):
    version: str
    model: ModelInfo = Field(description="the default model")
    untrained: bool
    sessions: int
    worker: WorkerCounters
    process_cpu_s: float
    monotonic_ns: int = Field(description="the server's monotonic clock (frame timestamps')")


# --- sessions -----------------------------------------------------------------------------------


class SourceStatus(BaseModel):
    url: str
    connected: bool
    samples: int = Field(description="tracker samples received")
    rate_hz: float = Field(description="samples received over the last second")
    errors: dict[str, int] = Field(description="source faults by kind")
    reconnects: int
    last_error: str | None
    connections: int | None = Field(
        default=None, description="ingest sources: WebSockets open (absent for others)"
    )
    rate_dropped: int | None = Field(
        default=None,
        description="ingest sources: messages dropped over ingest_max_rate_hz (absent for others)",
    )


class SamplerStatus(BaseModel):
    steps: int | None = Field(description="respaced steps; null: the model config's")
    stride: int = Field(description="frames published per window, as requested")
    stride_effective: int = Field(description="frames per window now (raised under load)")
    max_adaptive_stride: int
    latency_budget_ms: float = Field(description="t_capture → publish budget of the stride")
    stride_raises: int
    stride_falls: int
    guidance: bool


class FrameCounters(BaseModel):
    assembled: int
    invalid: int = Field(description="assembled while tracking was lost")
    published: int
    last_seq: int | None = Field(description="null until the first frame")
    model_windows: int
    batched_windows: int
    dropped_backlog: int = Field(description="frames dropped behind the model's backlog cap")
    dropped_model: int = Field(description="frames dropped while the model backend was away")
    dropped_subscribers: int = Field(description="frames dropped for slow subscribers")
    resets: int = Field(description="stream restarts (gaps, calibration)")
    assembler_dropped: int = Field(description="duplicate, out-of-order or non-finite samples")
    assembler_skipped: int
    held: dict[str, int] = Field(description="frames a tracker's last pose was held, by role")
    lost: dict[str, int] = Field(description="times a tracker was lost, by role")
    clock_reanchors: int
    window_fill: float = Field(
        description="frames the model's window holds over its length: 1 once a window's worth "
        "streamed, from 0 again after a stream restart"
    )


class SubscriberStats(BaseModel):
    sent: int
    dropped: int = Field(description="frames dropped from its full queue")
    rate_skipped: int = Field(description="frames thinned out by its max_rate")
    queued: int
    max_queued: int
    capacity: int


class CalibrationOffset(BaseModel):
    rotation: list[float] = Field(description="quaternion x, y, z, w")
    translation: list[float] = Field(description="metres")


class CalibrationInfo(BaseModel):
    """A calibration, as `calibration` of a create or calibration request takes it back."""

    pose: str = Field(description="tpose, apose or identity")
    user_height_m: float
    floor_y: float = Field(description="the floor's height in tracking space")
    scene_rotation: list[float] = Field(description="tracking → scene quaternion x, y, z, w")
    scene_translation: list[float] = Field(description="tracking → scene, metres")
    offsets: dict[str, CalibrationOffset] = Field(description="per tracker role")


class BodyInfo(BaseModel):
    scale: float = Field(description="the user's stature over the model body's")
    source: str = Field(description="create, calibration, estimated, estimating or none")


class RecordingStatus(BaseModel):
    name: str
    state: str = Field(description="recording, closed or failed")
    messages: int
    error: str | None
    bytes: int


class OutputStatus(BaseModel):
    kind: str = Field(description="vmc or vrchat")
    host: str
    port: int
    rate_hz: float
    enabled: bool
    points: list[str] | None = Field(default=None, description="vrchat only (absent for vmc)")
    state: str = Field(description="waiting, sending, failing or off")
    frames_sent: int
    frames_skipped_rate: int
    send_errors: int
    last_error: str | None


class SessionStatus(BaseModel):
    """The session object (`POST`/`GET /v1/sessions`, docs/protocol.md §3)."""

    id: str
    name: str
    state: SessionState
    reason: str | None = Field(description="why it is in its state (null when live)")
    source: SourceStatus
    scene: str | None = Field(description="scene id")
    model: ModelInfo
    untrained: bool
    sampler: SamplerStatus
    frames: FrameCounters
    subscribers: int
    subscriber_stats: list[SubscriberStats]
    finished_subscribers: list[SubscriberStats] = Field(description="the last ones gone")
    calibration: CalibrationInfo | None
    body: BodyInfo
    recording: RecordingStatus | None = Field(description="the recording being written")
    outputs: list[OutputStatus]


class RecordingEntry(BaseModel):
    name: str
    bytes: int
    session: str | None = Field(default=None, description="its session (absent once forgotten)")
    state: str | None = Field(default=None, description="as `session`")
    messages: int | None = Field(default=None, description="as `session`")
    error: str | None = Field(default=None, description="as `session`")


# --- scenes, devices, dashboard views -----------------------------------------------------------


class SceneInfo(BaseModel):
    id: str
    name: str
    source: str = Field(description='"builtin", or the uploaded or server file')
    up_axis: str
    unit_scale: float
    points: int = Field(description="stored surface points")
    has_mesh: bool
    floor_height: float
    bounds: list[list[float]] = Field(description="[[min x, y, z], [max x, y, z]]")
    sha256: str = Field(description="content hash (recordings name it)")


class DeviceInfo(BaseModel):
    kind: str = Field(description="hid, serial or usb")
    vid: int | None
    pid: int | None
    name: str
    location: str = Field(description="hidraw path, serial port, or bus/address")
    serial: str
    profile: str | None = Field(description="the matching device profile")
    url: str = Field(description="a source URL that opens it")


class DeviceList(BaseModel):
    devices: list[DeviceInfo]
    errors: dict[str, str] = Field(description="transport → why it could not be listed")


class ScenePoints(BaseModel):
    scene: str | None
    points: list[list[float]] = Field(description="x, y, z of a subsample")
    floor_height: float
    total: int = Field(description="points the scene has")


class TrackerPose(BaseModel):
    role: str
    position: list[float]
    orientation: list[float] = Field(description="quaternion x, y, z, w")
    t_host_ns: int


class TrackerView(BaseModel):
    session: str
    connected: bool
    trackers: list[TrackerPose] = Field(description="the newest calibrated pose of each")


# --- /v1/stats ----------------------------------------------------------------------------------


class LatencySummary(BaseModel):
    p50: float | None = Field(description="ms; null without samples")
    p99: float | None
    n: int


class StageLatency(BaseModel):
    capture_to_assembled: LatencySummary
    assembled_to_model_start: LatencySummary
    model_start_to_model_end: LatencySummary
    model_end_to_publish: LatencySummary
    end_to_end: LatencySummary


class SessionStatsRow(BaseModel):
    id: str
    name: str
    source: str = Field(description="source URL")
    state: SessionState
    reason: str | None
    fps: float = Field(description="frames published per second, last few seconds")
    published: int
    stride: int
    stride_requested: int
    drops: dict[str, int] = Field(description="frames or samples dropped, by reason")
    subscribers: int
    connected: bool
    samples: int
    errors: dict[str, int] = Field(description="source faults by kind")
    reconnects: int
    last_error: str | None
    window_fill: float = Field(description="as frames.window_fill of the session")
    scene: str | None
    untrained: bool


class WorkerStats(WorkerCounters):
    window_ms: float = Field(description="moving average of one window's model time")
    load: float = Field(description="busy share of the model workers, 0 to 1")


class StatsView(BaseModel):
    monotonic_ns: int
    window_s: float = Field(description="the span the latencies cover")
    latency_ms: StageLatency
    sessions: list[SessionStatsRow]
    worker: WorkerStats
