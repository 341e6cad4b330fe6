"""The simulator's orchestrator: scenario -> drive -> sensors -> one time-ordered MCAP log.

``simulate(...)`` is what ``gvio simulate`` runs. Steps:

1. the scenario and the effective ``SimConfig`` (defaults < scenario < YAML < ``--set``);
2. the drive: route along the street grid, speed profile, smooth trajectory, route events
   (manoeuvres, zone passes), resolved faults;
3. the sensors: IMU, GNSS, synthetic odometry, ground truth, camera poses (each with its own
   random stream from ``SeedSequence(seed)``, so e.g. ``--no-images`` leaves every other byte of
   the sensor data unchanged);
4. streaming: the metadata record, ``/tf_static`` and camera info, then every message in time
   order (images rendered one at a time as their turn comes).

No wall clock anywhere: same arguments, same file, byte for byte.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.random import PCG64, Generator, SeedSequence
from tqdm import tqdm

from gvio.app.errors import UserError
from gvio.app.logio.writer import LogWriter
from gvio.app.sim.config import SimConfig, make_sim_config
from gvio.app.sim.faults import Fault, FaultSpec, config_faults, faults_json, intervals, resolve_faults
from gvio.app.sim.route import RoadSurface, Route, build_route
from gvio.app.sim.scenarios import Scenario, get_scenario
from gvio.app.sim.sensors import (
    GnssData,
    ImuData,
    OdomData,
    T_body_camera,
    camera_intrinsics,
    sample_times_ns,
    simulate_gnss,
    simulate_imu,
    simulate_odometry,
)
from gvio.app.sim.trajectory import DrivingStyle, SpeedProfile, Stop, Trajectory, plan_speed
from gvio.estimator.types import CameraFrame, GroundTruthPose, ImuSample

log = logging.getLogger(__name__)
NS = 1_000_000_000

# independent random streams (SeedSequence(seed).spawn order: never reorder, only append)
_STREAMS = ("route", "faults", "imu", "gnss", "odom", "camera", "config_faults")


def _rngs(seed: int) -> dict[str, SeedSequence]:
    return dict(zip(_STREAMS, SeedSequence(int(seed)).spawn(len(_STREAMS))))


@dataclass
class Drive:
    """The true motion and everything scripted about it."""

    scenario: Scenario
    config: SimConfig
    route: Route
    profile: SpeedProfile
    trajectory: Trajectory
    duration_s: float
    laps: int
    events: dict[str, tuple[float, float]]
    faults: list[Fault]


def _style(cfg: SimConfig) -> DrivingStyle:
    v = cfg.vehicle
    return DrivingStyle(
        v_cruise_mps=v.v_cruise_mps,
        speed_variation=v.speed_variation,
        a_accel_mps2=v.a_accel_mps2,
        a_brake_mps2=v.a_brake_mps2,
        a_lat_max_mps2=v.a_lat_max_mps2,
        v_max_mps=v.v_max_mps,
        stationary_start_s=v.stationary_start_s,
        stationary_end_s=v.stationary_end_s,
        smoothing_s=v.speed_smoothing_s,
        imu_height_m=v.imu_height_m,
        roll_per_lat_accel_rad=v.roll_per_lat_accel_rad,
    )


def _stops(scn: Scenario, laps: int) -> tuple[Stop, ...]:
    n = len(scn.nodes)
    out = list(scn.stops)
    if scn.closed:
        for lap in range(laps):
            out += [dataclasses.replace(s, leg=lap * n + s.leg) for s in scn.stops_per_lap]
    else:
        out += list(scn.stops_per_lap)
    return tuple(out)


def build_drive(
    scn: Scenario, cfg: SimConfig, seed: int, duration_s: float | None = None, with_faults: bool = True
) -> Drive:
    """Route, speed profile and trajectory long enough for ``duration_s`` (or the scenario's own
    length), the route events and the resolved faults."""
    streams = _rngs(seed)
    style = _style(cfg)
    target = duration_s if duration_s is not None else scn.duration_s
    surface = RoadSurface(amplitude_m=cfg.vehicle.road_undulation_m)
    laps = scn.laps if scn.laps is not None else 1
    while True:
        try:
            route = build_route(
                scn.layout,
                list(scn.nodes),
                closed=scn.closed,
                laps=laps,
                turn_length_m=cfg.vehicle.turn_length_m,
                start_offset_m=scn.start_offset_m,
                manoeuvres=scn.manoeuvres,
                surface=surface,
            )
        except ValueError as e:
            raise UserError(
                f"scenario {scn.name}: cannot build the route: {e} "
                f"(vehicle.turn_length_m = {cfg.vehicle.turn_length_m} m)"
            ) from None
        profile = plan_speed(route, style, _stops(scn, laps), Generator(PCG64(streams["route"])))
        if target is None or profile.duration_s >= target or not scn.closed:
            break
        per_lap = profile.duration_s / laps
        laps += max(1, math.ceil((target - profile.duration_s) / per_lap))
    duration = profile.duration_s if target is None else min(float(target), profile.duration_s)
    if target is not None and target > duration + 1e-9:
        log.warning(
            "scenario %s: the open route lasts only %.1f s; the drive is shorter than the %.1f s asked for",
            scn.name,
            duration,
            target,
        )
    traj = Trajectory.from_profile(route, profile, style, cfg.gravity_mps2)
    events = _route_events(scn, route, profile, duration)
    specs: list[FaultSpec] = list(scn.faults) if with_faults else []
    for name, (t0, t1) in events.items():
        kind, _, rest = name.partition(":")
        if kind == "manoeuvre":
            m = route.manoeuvres[int(rest)][2]
            sm = traj.state(np.linspace(t0, t1, 200))
            a_body = np.einsum("nji,nj->ni", sm.R_world_body, sm.a_world_mps2)
            specs.append(
                FaultSpec(
                    "aggressive_manoeuvre",
                    t0,
                    t1 - t0,
                    round(float(np.abs(a_body[:, 1]).max()), 3),
                    params={
                        "offset_m": m.offset_m,
                        "brake_mps2": m.brake_mps2,
                        "peak_yaw_rate_radps": round(float(np.abs(sm.omega_body_radps[:, 2]).max()), 4),
                    },
                )
            )
        elif kind == "zone" and rest.count(":") == 1:  # one fault per pass (``zone:<i>`` aliases pass 0)
            zi, npass = (int(x) for x in rest.split(":"))
            z = scn.layout.zones[zi]
            specs.append(
                FaultSpec(
                    "textureless" if z.kind == "blank" else "underpass", t0, t1 - t0, params={"zone": zi, "pass": npass}
                )
            )
    faults = resolve_faults(tuple(specs), events, duration, Generator(PCG64(streams["faults"])))
    if with_faults:
        faults += config_faults(cfg, duration, Generator(PCG64(streams["config_faults"])))
        faults.sort(key=lambda f: (f.t_start_s, f.kind))
    return Drive(scn, cfg, route, profile, traj, duration, laps, events, faults)


def _route_events(
    scn: Scenario, route: Route, profile: SpeedProfile, duration_s: float
) -> dict[str, tuple[float, float]]:
    """Named intervals: ``manoeuvre:<i>`` and ``zone:<i>`` (first pass) / ``zone:<i>:<pass>``."""
    ev: dict[str, tuple[float, float]] = {}
    for i, (s0, s1, _m) in enumerate(route.manoeuvres):
        t0, t1 = profile.time_at_s(s0), profile.time_at_s(s1)
        if t0 < duration_s:
            ev[f"manoeuvre:{i}"] = (t0, min(t1, duration_s))
    if scn.layout.zones:
        step = 10
        t = np.arange(0, len(profile.s_m), step) * profile.dt_s
        xy = route.position_xy(profile.s_m[::step])
        inside_t = t <= duration_s
        for zi, z in enumerate(scn.layout.zones):
            inside = np.array([z.contains(x, y) for x, y in xy]) & inside_t
            edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
            for p, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
                span = (float(t[a]), float(min(t[b - 1] + step * profile.dt_s, duration_s)))
                ev[f"zone:{zi}:{p}"] = span
                if p == 0:
                    ev[f"zone:{zi}"] = span
    return ev


# ----------------------------------------------------------------------------------- metadata
def _j(x) -> str:
    return json.dumps(x, separators=(",", ":"))


_ODOM_COVARIANCE_NOTE = {
    "per-step": "per-step: covariance of each pose's error relative to the previous /odom pose",
    "absolute": "absolute: covariance of the pose in the odometry frame (ROS), growing from the segment start",
    "zero": "zero: no covariance (all zeros)",
}


def build_metadata(
    drive: Drive,
    seed: int,
    noise: bool,
    images: bool,
    with_faults: bool,
    imu: ImuData,
    gnss: GnssData,
    odom: OdomData,
    variant: str | None = None,
) -> dict[str, object]:
    """The ``gvio`` metadata record (keys documented in docs/simulator.md)."""
    cfg = drive.config
    t0 = cfg.start_time_ns
    written_lever = (np.asarray(cfg.gnss.p_body_gnss_m) + np.asarray(cfg.gnss.lever_arm_error_m)).tolist()

    def iv(kinds: tuple[str, ...]) -> str:
        return _j([[t0 + round(a * NS), t0 + round(b * NS)] for a, b in intervals(drive.faults, kinds)])

    st = drive.trajectory.state(np.arange(0.0, drive.duration_s, 0.1))
    length = float(np.sum(np.linalg.norm(np.diff(st.p_world_m, axis=0), axis=1)))
    meta: dict[str, object] = {
        "format_version": 1,
        "generator": "gvio simulate",
        "enu_origin_lat_deg": float(cfg.enu_origin_lat_deg),
        "enu_origin_lon_deg": float(cfg.enu_origin_lon_deg),
        "enu_origin_alt_m": float(cfg.enu_origin_alt_m),
        "enu_frame": "world frame of the simulated town = ENU at the origin (x east, y north, z up)",
        "scenario": drive.scenario.name,
        "variant": variant or "",
        "seed": int(seed),
        "start_time_ns": int(t0),
        "duration_s": float(drive.duration_s),
        "trajectory_length_m": round(length, 3),
        "laps": int(drive.laps),
        "gravity_mps2": float(cfg.gravity_mps2),
        "noise": _j(bool(noise)),
        "faults_enabled": _j(bool(with_faults)),
        "images": _j(bool(images)),
        "imu_rate_hz": float(cfg.imu.rate_hz),
        "camera_rate_hz": float(cfg.camera.rate_hz),
        "gnss_rate_hz": float(cfg.gnss.rate_hz),
        "odom_rate_hz": float(cfg.odom.rate_hz),
        "imu_gyro_noise_sigma_radps": float(cfg.imu.gyro_noise_sigma_radps),
        "imu_accel_noise_sigma_mps2": float(cfg.imu.accel_noise_sigma_mps2),
        "gyro_noise_density_radps_rthz": float(cfg.imu.gyro_noise_sigma_radps / math.sqrt(cfg.imu.rate_hz)),
        "accel_noise_density_mps2_rthz": float(cfg.imu.accel_noise_sigma_mps2 / math.sqrt(cfg.imu.rate_hz)),
        "gyro_random_walk_radps2_rthz": float(cfg.imu.gyro_random_walk_radps2_rthz),
        "accel_random_walk_mps3_rthz": float(cfg.imu.accel_random_walk_mps3_rthz),
        "imu_gyro_bias_init_radps": _j([float(x) for x in imu.gyro_bias_radps[0]]),
        "imu_accel_bias_init_mps2": _j([float(x) for x in imu.accel_bias_mps2[0]]),
        "gnss_sigma_enu_m": _j(list(cfg.gnss.sigma_enu_m)),
        "gnss_time_offset_s": float(cfg.gnss.latency_s),
        "gnss_time_offset_drift_s_per_s": float(cfg.gnss.latency_drift_s_per_s),
        "gnss_time_offset_sin_amplitude_s": float(cfg.gnss.latency_sin_amplitude_s),
        "gnss_time_offset_sin_period_s": float(cfg.gnss.latency_sin_period_s),
        "gnss_time_offset_model": "stamp = t_true + t_d(t_true), "
        "t_d(t) = offset + drift*t + amplitude*sin(2*pi*t/period), t in s since start_time_ns",
        "p_body_gnss_true_m": _j(list(cfg.gnss.p_body_gnss_m)),
        "p_body_gnss_written_m": _j(written_lever),
        "lever_arm_error_m": _j(list(cfg.gnss.lever_arm_error_m)),
        "T_body_camera": _j(T_body_camera(cfg.camera).tolist()),
        "faults": faults_json(drive.faults, t0),
        "gnss_corrupted_intervals": iv(("gnss_multipath",)),
        "gnss_degraded_intervals": iv(("gnss_degraded",)),
        "gnss_outage_intervals": iv(("gnss_outage",)),
        "gnss_no_fix_intervals": iv(("gnss_no_fix", "gnss_no_fix_nan")),
        "gnss_corrupted_fixes": int(np.sum(gnss.corrupted)),
        "gnss_epochs": int(gnss.n_epochs),
        "vio_collapse_times_ns": _j(
            [
                t0 + round(f.t_start_s * NS)
                for f in drive.faults
                if f.kind in ("odom_jump", "odom_reset", "odom_origin_reset")
            ]
        ),
        "odom_source": "synthetic",
        "odom_segments": _j(odom.segments),
        "route": _j(
            {
                "nodes": [list(n) for n in drive.scenario.nodes],
                "closed": drive.scenario.closed,
                "laps": drive.laps,
                "length_m": round(drive.route.length_m, 3),
            }
        ),
        "town_layout": _j(dataclasses.asdict(drive.scenario.layout)),
        "sim_config": drive.config.model_dump_json(),
    }
    if cfg.odom.covariance_in_metadata:
        meta["odom_covariance"] = _ODOM_COVARIANCE_NOTE[cfg.odom.covariance]
    return meta


# ---------------------------------------------------------------------------------- simulate
@dataclass
class SimulationResult:
    """What ``simulate`` wrote: the file, the drive length, message counts per stream, the metadata."""

    path: Path
    duration_s: float
    counts: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, object] = field(default_factory=dict)


_KIND_ORDER = {"imu": 0, "gt": 1, "gnss": 2, "odom": 3, "image": 4}


def simulate(
    scenario: str,
    seed: int,
    out: str | Path,
    duration_s: float | None = None,
    noise: bool = True,
    images: bool = True,
    with_faults: bool = True,
    colour: bool | None = None,
    jpeg_quality: int | None = None,
    config_path: str | None = None,
    sets: list[str] | None = None,
    progress: bool = True,
    variant: str | None = None,
) -> SimulationResult:
    """Simulate scenario ``scenario`` with ``seed`` and write the log to ``out`` (see module doc);
    ``variant`` names a preset of config overrides (``sim.config.VARIANTS``)."""
    scn = get_scenario(scenario)
    cfg = make_sim_config(scn.config, config_path, sets, variant)
    upd: dict[str, object] = {}
    if colour is not None:
        upd["colour"] = bool(colour)
    if jpeg_quality is not None:
        if not 1 <= int(jpeg_quality) <= 100:
            raise UserError(f"--jpeg-quality {jpeg_quality}: must be between 1 and 100")
        upd["jpeg_quality"] = int(jpeg_quality)
    if upd:
        cfg = cfg.model_copy(update={"camera": cfg.camera.model_copy(update=upd)})
    if duration_s is not None and not duration_s > 0:
        raise UserError(f"--duration {duration_s}: must be positive")
    drive = build_drive(scn, cfg, seed, duration_s, with_faults)
    streams = _rngs(seed)
    imu = simulate_imu(drive.trajectory, cfg.imu, drive.duration_s, Generator(PCG64(streams["imu"])), noise)
    origin = (cfg.enu_origin_lat_deg, cfg.enu_origin_lon_deg, cfg.enu_origin_alt_m)
    gnss = simulate_gnss(
        drive.trajectory, cfg.gnss, drive.faults, drive.duration_s, origin, Generator(PCG64(streams["gnss"])), noise
    )
    odom = simulate_odometry(
        drive.trajectory, cfg.odom, drive.faults, drive.duration_s, Generator(PCG64(streams["odom"])), noise
    )
    renderer = _make_renderer(drive, seed) if images else None
    meta = build_metadata(drive, seed, noise, images, with_faults, imu, gnss, odom, variant)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise UserError(f"{out}: directory {out.parent} does not exist")
    counts = _write(out, drive, imu, gnss, odom, renderer, meta, Generator(PCG64(streams["camera"])), progress)
    return SimulationResult(out, drive.duration_s, counts, meta)


def _make_renderer(drive: Drive, seed: int):
    try:
        from gvio.app.sim.render import Renderer
        from gvio.app.sim.world import World
    except ImportError as e:
        raise UserError(f"the renderer is not available ({e}); run with --no-images") from None
    world = World.build(drive.scenario.layout, int(seed))
    return Renderer(world, camera_intrinsics(drive.config.camera), colour=drive.config.camera.colour)


def _write(
    out: Path,
    drive: Drive,
    imu: ImuData,
    gnss: GnssData,
    odom: OdomData,
    renderer,
    meta: dict,
    cam_rng: Generator,
    progress: bool,
) -> dict[str, int]:
    cfg = drive.config
    t0 = int(cfg.start_time_ns)
    intr = camera_intrinsics(cfg.camera)
    T_bc = T_body_camera(cfg.camera)
    lever_written = np.asarray(cfg.gnss.p_body_gnss_m) + np.asarray(cfg.gnss.lever_arm_error_m)
    gt = drive.trajectory.state(imu.t_ns / NS)
    T_gt = gt.T_world_body()
    cam_t = sample_times_ns(cfg.camera.rate_hz, drive.duration_s) if renderer is not None else np.zeros(0, np.int64)
    blackout = [f for f in drive.faults if f.kind == "camera_blackout"]
    cam_T = drive.trajectory.state(cam_t / NS).T_world_body() @ T_bc if len(cam_t) else np.zeros((0, 4, 4))
    # merged event list: (t_ns, kind order, index)
    parts = [
        (imu.t_ns, 0),
        (imu.t_ns, 1),
        (np.array([f.t_ns for f in gnss.fixes], dtype=np.int64), 2),
        (np.array([o.t_ns for o in odom.samples], dtype=np.int64), 3),
        (cam_t, 4),
    ]
    ts = np.concatenate([p[0] for p in parts])
    kinds = np.concatenate([np.full(len(p[0]), p[1], dtype=np.int8) for p in parts])
    idx = np.concatenate([np.arange(len(p[0])) for p in parts])
    order = np.lexsort((idx, kinds, ts))
    counts = {"imu": 0, "ground_truth": 0, "gnss": 0, "odom": 0, "image": 0}
    names = ("imu", "ground_truth", "gnss", "odom", "image")
    var_g = cfg.imu.gyro_noise_sigma_radps**2
    var_a = cfg.imu.accel_noise_sigma_mps2**2
    bar = tqdm(
        total=round(drive.duration_s, 1),
        unit="s",
        desc=f"simulate {drive.scenario.name}",
        disable=not progress,
        file=sys.stderr,
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]",
    )
    shown = 0.0
    with LogWriter(out) as w:
        w.add_metadata(meta)
        w.set_imu_noise(var_g, var_a)
        w.write_tf_static(t0, T_bc, lever_written)
        w.write_camera_info(t0, intr)
        for j in order:
            k = kinds[j]
            i = int(idx[j])
            t_ns = t0 + int(ts[j])
            if k == 0:
                w.write_imu(ImuSample(t_ns, imu.gyro_radps[i], imu.accel_mps2[i]))
            elif k == 1:
                w.write_ground_truth(GroundTruthPose(t_ns, T_gt[i], gt.v_world_mps[i], gt.omega_body_radps[i]))
            elif k == 2:
                f = gnss.fixes[i]
                w.write_gnss(dataclasses.replace(f, t_ns=t_ns))
            elif k == 3:
                o = odom.samples[i]
                w.write_odom(dataclasses.replace(o, t_ns=t_ns), frame_id=cfg.odom.frame_id)
            else:
                t_s = cam_t[i] / NS
                img = _frame(renderer, cam_T[i], t_s, blackout, cfg, cam_rng)
                w.write_image(CameraFrame(t_ns, img), jpeg_quality=cfg.camera.jpeg_quality)
            counts[names[k]] += 1
            now = ts[j] / NS
            if now - shown >= 0.5:
                bar.update(round(now - shown, 1))
                shown = round(shown + round(now - shown, 1), 1)
    bar.update(max(round(drive.duration_s - shown, 1), 0.0))
    bar.close()
    return counts


def _frame(
    renderer, T_world_camera: np.ndarray, t_s: float, blackout: list[Fault], cfg: SimConfig, rng: Generator
) -> np.ndarray:
    cam = cfg.camera
    shape = (cam.height_px, cam.width_px, 3) if cam.colour else (cam.height_px, cam.width_px)
    if any(f.t_start_s <= t_s < f.t_end_s for f in blackout):
        img = cam.blackout_level + cam.blackout_noise * rng.standard_normal(shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)
    img = renderer.render(T_world_camera)
    if cam.image_noise_sigma > 0:
        img = np.clip(np.rint(img + cam.image_noise_sigma * rng.standard_normal(img.shape)), 0, 255).astype(np.uint8)
    return img
