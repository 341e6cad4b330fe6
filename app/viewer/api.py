"""JSON API under /api: status, playback, gating parameters, outages, trajectories, logs.

Every route calls the same ``ReplaySession`` methods as the viewer's controls, so the GUI and
the API always show and change one state. Errors are 4xx JSON ``{"detail": ...}``.
"""

from __future__ import annotations

import math
from typing import Literal

from fastapi import APIRouter, File, HTTPException, Query, Request, UploadFile
from fastapi.responses import Response
from pydantic import BaseModel, Field, ValidationError

from gvio.app.viewer.exports import FORMATS, TRAJECTORIES, export_trajectory
from gvio.app.viewer.state import GatingParams
from gvio.estimator.types import NS_PER_S

SEEK_ANSWER_S = 1.0  # a seek request answers once done, or after this long with the seek in progress


def _clean(v):
    """NaN/inf -> None, recursively (JSON has no NaN)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


class Figures(BaseModel):
    global_error_now_m: float | None = Field(None, description="current global position error vs ground truth")
    global_rmse_m: float | None = Field(None, description="running RMSE of the global trajectory vs ground truth")
    local_error_now_m: float | None = Field(None, description="current local error after per-segment SE(3) alignment")
    local_rmse_m: float | None = Field(None, description="running RMSE of the local trajectory after alignment")
    gnss_available_rate: float | None = Field(None, description="accepted / received fixes (paper Table 2)")
    fixes_received: int
    fixes_accepted: int
    fixes_cut: int = Field(description="fixes dropped by GNSS outages")
    vio_collapses: int
    real_time_factor: float | None = Field(None, description="log seconds replayed per wall second")
    global_poses: int
    distance_m: float | None = None


class Status(BaseModel):
    log: str
    t_s: float = Field(description="log time, seconds since the start of the log")
    t_ns: int
    duration_s: float
    computed_s: float | None = Field(
        None, description="how far the run is computed (log seconds since the start), ahead of t_s"
    )
    playing: bool
    speed: float | None = Field(description="replay speed; null = as fast as possible")
    finished: bool
    generation: int = Field(description="run number; bumps on every re-run from the start")
    mode: Literal["INITIALIZING", "FUSED", "VIO_ONLY", "GNSS_ONLY"]
    mode_label: str
    last_reason: str
    gnss_cut: bool
    vio_status: str | None = None
    odometry: dict | None = Field(
        None,
        description="where the odometry comes from: source 'cache' (entry, and 'preview': the whole "
        "run's trajectory being computed / ready), 'vio-worker' (the VIO in its worker process: vio_s, "
        "how far it got; ahead_s, how far ahead of the playhead; worker: state starting / running / "
        "restarting / done / failed, pid, frames, restarts, message (a death and its restart), cache "
        "(what became of the cache entry)), 'vio-live' (the VIO in this process; rate_x: its rate "
        "against real time while playing; processed_s), or the log's; note: why there was no cache entry; "
        "decoded: {cached: the log's measurements came decoded from the cache, note: its folder's problem}",
    )
    refuse: dict | None = Field(
        None,
        description="the re-fuse: running, and progress {phase, run, runs, done, total} (measurements fed)",
    )
    seek: dict | None = Field(
        None,
        description="a seek beyond the computed run, while the run is computed up to it: target_s and "
        "computed_s (log seconds since the start); null when none is pending",
    )
    figures: Figures
    gnss_calibration: dict | None = Field(
        None,
        description="online GNSS time offset (s) and lever arm (m, body) "
        "with marginal std, trust flags and a note (null: not estimated)",
    )


class PlaybackRequest(BaseModel):
    action: Literal["play", "pause", "step", "seek", "speed", "restart"]
    t_s: float | None = Field(None, description="seek target, seconds since the start of the log")
    speed: float | Literal["max"] | None = Field(None, description="0.25 .. 64, or 'max'")


class ParamsResponse(BaseModel):
    params: GatingParams
    bounds: dict[str, tuple[float, float]]
    applies_from_t_s: float | None = None


class ParamsPatch(BaseModel):
    sigma_rms_threshold_m: float | None = None
    chi2_confidence: float | None = None
    chi2_window: int | None = None
    max_translation_jump_m: float | None = None
    max_vertical_jump_m: float | None = None
    max_rotation_jump_deg: float | None = None
    huber_k: float | None = None


class OutageModel(BaseModel):
    id: int
    start_s: float
    end_s: float | None
    source: str


class OutagesResponse(BaseModel):
    gnss_cut: bool
    outages: list[OutageModel]


class OutageRequest(BaseModel):
    start_s: float
    end_s: float


class ModeEntry(BaseModel):
    t_s: float
    mode: str
    phi: int
    psi: int
    reason: str


class RefuseResponse(BaseModel):
    params: dict
    new_rmse_m: float | None
    old_rmse_m: float | None
    n_poses: int
    wall_s: float
    outages: list[tuple[float, float | None]]


class TrajectoryInfo(BaseModel):
    name: str
    description: str
    formats: list[str]
    url: str


class LogEntry(BaseModel):
    name: str
    source: str
    size_bytes: int


class LogsResponse(BaseModel):
    current: str
    logs_dir: str | None
    max_upload_bytes: int
    logs: list[LogEntry]


class OpenLogRequest(BaseModel):
    name: str


def build_router(viewer) -> APIRouter:
    """Routes bound to one ``ViewerApp``."""
    r = APIRouter()

    def session():
        return viewer.session

    def status() -> Status:
        s = session().status()
        if math.isinf(s["speed"]):
            s["speed"] = None
        return Status.model_validate(_clean(s))

    def outages_response() -> OutagesResponse:
        sess = session()
        st = sess.state
        start = sess.data.info.start_ns
        with st.lock:
            items = [
                OutageModel(
                    id=o.id,
                    start_s=(o.start_ns - start) / NS_PER_S,
                    end_s=None if o.end_ns is None else (o.end_ns - start) / NS_PER_S,
                    source=o.source,
                )
                for o in st.outages
            ]
            cut = st.live_cut() is not None
        return OutagesResponse(gnss_cut=cut, outages=items)

    @r.get("/status", response_model=Status, summary="Replay time, mode and live figures")
    def get_status() -> Status:
        return status()

    @r.get("/modes", response_model=list[ModeEntry], summary="Mode timeline of the current run")
    def get_modes():
        return _clean(session().mode_timeline())

    @r.post("/playback", response_model=Status, summary="Play, pause, step, seek, change speed, restart")
    def playback(req: PlaybackRequest) -> Status:
        s = session()
        if req.action == "play":
            s.play()
        elif req.action == "pause":
            s.pause()
        elif req.action == "step":
            s.step()
        elif req.action == "restart":
            s.restart()
        elif req.action == "seek":
            if req.t_s is None:
                raise HTTPException(422, "seek needs t_s (seconds since the start of the log)")
            s.seek(req.t_s, wait=False)  # never blocks the server: a seek beyond the computed run
            s.wait_for_seek(SEEK_ANSWER_S)  # goes on; the status says how far ("seek")
        elif req.action == "speed":
            if req.speed is None:
                raise HTTPException(422, "speed needs speed (0.25 .. 64 or 'max')")
            s.set_speed(math.inf if req.speed == "max" else float(req.speed))
        return status()

    @r.get("/params", response_model=ParamsResponse, summary="Current gating thresholds and their ranges")
    def get_params() -> ParamsResponse:
        st = session().state
        with st.lock:
            p = st.params
            sched = st.param_schedule[-1][0] if st.param_schedule else None
        start = session().data.info.start_ns
        return ParamsResponse(
            params=p,
            bounds=GatingParams.bounds(),
            applies_from_t_s=None if sched is None else (sched - start) / NS_PER_S,
        )

    @r.put("/params", response_model=ParamsResponse, summary="Set all gating thresholds (live, from now)")
    def put_params(p: GatingParams) -> ParamsResponse:
        session().set_params(p)
        return get_params()

    @r.patch("/params", response_model=ParamsResponse, summary="Change some gating thresholds (live, from now)")
    def patch_params(p: ParamsPatch) -> ParamsResponse:
        changes = {k: v for k, v in p.model_dump().items() if v is not None}
        try:
            session().update_params(**changes)
        except ValidationError as e:  # out of range
            raise HTTPException(422, str(e)) from None
        return get_params()

    @r.get("/outages", response_model=OutagesResponse, summary="GNSS outages (cut-now and intervals)")
    def get_outages() -> OutagesResponse:
        return outages_response()

    @r.post("/outages", response_model=OutagesResponse, summary="Add an outage interval (seconds since start)")
    def post_outage(req: OutageRequest) -> OutagesResponse:
        session().add_outage(req.start_s, req.end_s)
        return outages_response()

    @r.delete("/outages/{outage_id}", response_model=OutagesResponse, summary="Remove an outage interval")
    def delete_outage(outage_id: int) -> OutagesResponse:
        if not session().remove_outage(outage_id):
            raise HTTPException(404, f"no outage with id {outage_id}")
        return outages_response()

    @r.post("/gnss/cut", response_model=OutagesResponse, summary="Cut GNSS now (until restored)")
    def gnss_cut() -> OutagesResponse:
        session().cut_gnss()
        return outages_response()

    @r.post("/gnss/restore", response_model=OutagesResponse, summary="Restore GNSS after a cut")
    def gnss_restore() -> OutagesResponse:
        session().restore_gnss()
        return outages_response()

    @r.post("/refuse", response_model=RefuseResponse, summary="Re-fuse the whole log with the current thresholds")
    def refuse() -> RefuseResponse:
        rep = session().refuse()
        return RefuseResponse.model_validate(_clean(rep.__dict__))

    @r.get("/trajectories", response_model=list[TrajectoryInfo], summary="Trajectories that can be exported")
    def list_trajectories() -> list[TrajectoryInfo]:
        return [
            TrajectoryInfo(name=n, description=d, formats=list(FORMATS), url=f"/api/trajectories/{n}?format=tum")
            for n, d in TRAJECTORIES.items()
        ]

    @r.get(
        "/trajectories/{name}",
        summary="Export a trajectory (tum, csv, geojson, kml)",
        responses={200: {"content": {"text/plain": {}}}, 404: {}, 400: {}, 409: {}},
    )
    def get_trajectory(name: str, format: str = Query("tum", description="tum, csv, geojson or kml")) -> Response:
        fname, data, media = export_trajectory(session(), name, format)
        return Response(data, media_type=media, headers={"Content-Disposition": f'attachment; filename="{fname}"'})

    @r.get("/logs", response_model=LogsResponse, summary="Logs that can be opened")
    def get_logs() -> LogsResponse:
        return LogsResponse(
            current=session().data.info.name,
            logs_dir=str(viewer.logs_dir) if viewer.logs_dir else None,
            max_upload_bytes=viewer.max_upload_bytes,
            logs=[LogEntry(name=e["name"], source=e["source"], size_bytes=e["size_bytes"]) for e in viewer.list_logs()],
        )

    @r.post("/logs/open", response_model=Status, summary="Open a listed log by name")
    def open_log(req: OpenLogRequest) -> Status:
        try:
            viewer.open_log_by_name(req.name)
        except FileNotFoundError:
            raise HTTPException(404, f"no log named {req.name!r} (see GET /api/logs)") from None
        return status()

    @r.post("/logs/upload", response_model=Status, summary="Upload an MCAP log and open it")
    def upload_log(request: Request, file: UploadFile = File(...)) -> Status:  # noqa: B008 - FastAPI's idiom
        declared = file.size
        viewer.store_upload(file.filename or "upload.mcap", file.file.read, declared_size=declared)
        return status()

    return r
