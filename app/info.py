"""``gvio info LOG``: what a log holds and what is wrong with it.

Topics, message types, counts, rates, duration, the largest time gaps per topic (GNSS outages,
camera blackouts), the ``gvio`` metadata record, the calibration the reader finds (extrinsics,
lever arm, intrinsics, IMU noise) and every problem found (damaged chunks, truncation,
undecodable messages, NaN/inf values, duplicate or backwards stamps, wrong types, missing
calibration).

Exit codes: 0 the log is readable and no problem was found; 1 the log is readable but problems
were found (each is printed with its count); 2 the log cannot be used at all (not an MCAP,
empty, none of the expected topics, no readable message) or bad usage.

Images are not decoded unless ``--check-images`` is given: their header stamps are read straight
from the CDR bytes, so a 300 s log with images is inspected in seconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import struct
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gvio.app.config import GvioConfig, load_config
from gvio.app.errors import UserError
from gvio.app.logio import schema as S
from gvio.app.logio.reader import LogReader, ReaderSettings, open_log
from gvio.app.odometry_sources import gravity_aligned_from_metadata, odom_covariance_from_metadata
from gvio.estimator.types import Calibration, GnssFix, GroundTruthPose, ImuSample, OdometrySample

HELP = "show topics, rates, gaps, metadata, calibration and problems of a log (exit 0 ok, 1 problems, 2 unreadable)"

#: message types whose CDR payload starts with a std_msgs/Header (stamp readable without decoding)
_HEADER_TYPES = {S.IMU, S.COMPRESSED_IMAGE, S.IMAGE, S.CAMERA_INFO, S.NAV_SAT_FIX, S.ODOMETRY}
#: reader kinds that ``measurements()`` validates field by field (decoded); images only on request
_DECODED_KINDS = ("imu", "gnss", "odom", "ground_truth")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", help="MCAP file or ROS 2 bag directory (default: the bundled sample)")
    p.add_argument("--config", help="YAML config (topic names)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, e.g. topics.gnss=/fix"
    )
    p.add_argument("--gaps", type=int, default=3, metavar="N", help="largest gaps to list per topic (default 3)")
    p.add_argument(
        "--check-images", action="store_true", help="also decode every image (slow) and count undecodable ones"
    )
    p.add_argument("--json", action="store_true", help="print one JSON document instead of text")


@dataclass
class TopicStats:
    """Timing of one topic (header stamps where the type has a header, else log time)."""

    topic: str
    msgtype: str
    count: int
    stamps: str  # "header" or "log time"
    first_s: float | None = None
    last_s: float | None = None
    rate_hz: float | None = None  # 1 / median interval
    median_dt_s: float | None = None
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (start s from log start, length s)
    n_gaps: int = 0  # intervals longer than 3x the median

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_s is None or self.last_s is None else self.last_s - self.first_s


@dataclass
class LogInfo:
    """Everything ``gvio info`` reports about one log."""

    path: Path
    indexed: bool
    start_s: float | None
    end_s: float | None
    topics: list[TopicStats]
    metadata: dict[str, dict[str, str]]
    calibration: Calibration
    calibration_sources: dict[str, str]
    static_transforms: list[tuple[str, str]]
    problems: list[tuple[str, int]]  # (first example or reason, count)
    readable_messages: int
    topic_notes: list[str] = field(default_factory=list)  # topics found by type, or ambiguous
    vio_missing: list[str] = field(default_factory=list)  # what our VIO needs and the log lacks
    odom_covariance: str = ""  # what the log's odometry covariance looks like, and how it is used
    odom_gravity_aligned: str = ""  # whether the /odom frame is taken as gravity-aligned

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_s is None or self.end_s is None else self.end_s - self.start_s


def _cdr_stamp_ns(data: bytes) -> int | None:
    """Header stamp of a CDR-encoded message that starts with std_msgs/Header, without decoding."""
    if len(data) < 12:
        return None
    little = data[1] & 1  # encapsulation 0x0001 = CDR_LE, 0x0000 = CDR_BE
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", data, 4)
    if nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec


def _odom_covariance_form(reader: LogReader, covs: list[np.ndarray | None], segments: list[int]) -> str:
    """What the log says its odometry covariance means, and what the first poses' covariances look
    like: all zero, growing along a segment (the ROS meaning) or not growing (per-step)."""
    note = reader.metadata.get("odom_covariance")
    said = f"metadata: {note!r}" if note else "metadata: silent"
    if not covs:
        return f"no odometry ({said})"
    setting = odom_covariance_from_metadata("auto", reader.metadata)
    have = [(c, s) for c, s in zip(covs, segments) if c is not None]
    if not have:
        used = "configured odom_sigma_* scaled online from the GNSS innovations"
        return f"zero in all of the first {len(covs)} poses ({said}); used: {used}" + _unusable_covariances(reader)
    seg0 = have[0][1]
    tr = np.array([float(np.trace(c[:3, :3])) for c, s in have if s == seg0])
    if tr.size >= 10 and tr[-1] > 2.0 * max(tr[0], 1e-12) and np.mean(np.diff(tr) >= 0) > 0.9:
        form, seen = "growing along the segment (absolute, the ROS meaning)", "absolute"
    else:
        form, seen = "not growing (per-step or a bounded absolute)", "per-step"
    used = f"as {setting} (metadata)" if setting != "auto" else f"as {seen} (auto: judged factor by factor)"
    return f"{form} in the first {len(covs)} poses ({said}); used: {used}" + _unusable_covariances(reader)


def _unusable_covariances(reader: LogReader) -> str:
    """How many /odom poses carry a covariance a run cannot use (the reader's problems), and what
    a run does with them."""
    n = sum(k for (topic, why), k in reader.problems.items() if topic == reader.topics.odom and "covariance" in why)
    if not n:
        return ""
    return (
        f"; {n} poses with a NaN, negative or not positive semi-definite covariance: a run gives their "
        "steps the configured sigmas (counted in metrics.json 'skipped')"
    )


def _gravity_aligned(reader: LogReader) -> str:
    """Whether the log's /odom frame is taken as gravity-aligned, and why."""
    setting = gravity_aligned_from_metadata("auto", reader.metadata)
    if setting == "auto":
        return "yes (assumed, metadata silent; --set global_fusion.odom_gravity_aligned=no if it is not)"
    return f"{setting} (metadata: {reader.metadata.get('odom_gravity_aligned')!r})"


def _timing(topic: str, msgtype: str, t_ns: list[int], stamps: str, count: int, n_gaps: int) -> TopicStats:
    st = TopicStats(topic, msgtype, count, stamps)
    if not t_ns:
        return st
    t = np.asarray(t_ns, dtype=np.int64)
    st.first_s, st.last_s = float(t.min()) * 1e-9, float(t.max()) * 1e-9
    if t.size >= 2:
        ts = np.sort(t)
        dt = np.diff(ts)
        pos = dt[dt > 0]
        if pos.size:
            med = float(np.median(pos))
            st.median_dt_s = med * 1e-9
            st.rate_hz = 1e9 / med
            big = np.flatnonzero(dt > 3 * med)
            st.n_gaps = int(big.size)
            order = big[np.argsort(dt[big])[::-1][:n_gaps]]
            st.gaps = [(float(ts[i]) * 1e-9, float(dt[i]) * 1e-9) for i in order]
    return st


def _static_transforms(reader: LogReader) -> list[tuple[str, str]]:
    """(parent, child) frame pairs in the static-transform topic."""
    pairs: list[tuple[str, str]] = []
    if not reader.has("tf_static"):
        return pairs
    topic = reader.topics.tf_static
    for raw in reader.iter_raw([topic]):
        for tr in getattr(raw.msg, "transforms", []):
            pair = (tr.header.frame_id, tr.child_frame_id)
            if pair not in pairs:
                pairs.append(pair)
    return pairs


def _calibration_sources(reader: LogReader, cal: Calibration, tfs: list[tuple[str, str]]) -> dict[str, str]:
    """Where each calibration item came from: the log, the metadata record or a config default."""
    fr = reader.settings.frames
    md = reader.metadata
    tf_topic = reader.topics.tf_static
    src = {
        "T_body_camera": tf_topic if (fr.body, fr.camera) in tfs else "not in the log (identity)",
        "p_body_gnss_m": tf_topic if (fr.body, fr.gnss) in tfs else "not in the log (config default)",
        "camera": reader.topics.camera_info if cal.camera is not None else "none",
    }

    def in_md(name: str) -> bool:  # the reader takes ``imu_<name>`` or ``<name>``
        return ("imu_" + name) in md or name in md

    if in_md("gyro_noise_density_radps_rthz") and in_md("accel_noise_density_mps2_rthz"):
        src["imu_noise"] = "metadata"
    else:
        cfg = reader.settings.calibration_defaults
        n = cal.imu_noise
        if (
            n.gyro_noise_density_radps_rthz == cfg.gyro_noise_density_radps_rthz
            and n.accel_noise_density_mps2_rthz == cfg.accel_noise_density_mps2_rthz
        ):
            src["imu_noise"] = "config default"
        else:
            src["imu_noise"] = "Imu covariance"
    src["imu_random_walk"] = (
        "metadata"
        if in_md("gyro_random_walk_radps2_rthz") and in_md("accel_random_walk_mps3_rthz")
        else "config default"
    )
    src["gravity_mps2"] = "metadata" if "gravity_mps2" in md else "config default"
    return src


def inspect_log(
    path: str | Path,
    config: GvioConfig | None = None,
    n_gaps: int = 3,
    check_images: bool = False,
    progress: bool = False,
) -> LogInfo:
    """Reads a log once (images undecoded unless ``check_images``) and gathers what info reports.

    Raises ``LogError`` (a ``UserError``) when the log cannot be used at all.
    """
    if config is None:
        reader = open_log(path)
    else:
        reader = open_log(path, config.topics, ReaderSettings.from_config(config))
    summary = reader.summary()
    types = {t.topic: t.msgtype for t in summary.topics}
    counts = {t.topic: t.count for t in summary.topics}
    usable = reader.usable_topics
    # timing and validation of the small topics from decoded measurements; images are timed from
    # their CDR header bytes (below) and decoded only with check_images, for validation
    decoded_topics = {usable[k]: k for k in _DECODED_KINDS if k in usable}
    image_topics = [usable[k] for k in ("image", "image_raw") if k in usable]

    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(counts.values()) + (sum(counts.get(t, 0) for t in image_topics) if check_images else 0)
        bar = tqdm(total=total or None, unit="msg", desc=f"info {Path(path).name}", file=sys.stderr, leave=False)

    stamps: dict[str, list[int]] = {t: [] for t in types}
    seen: Counter[str] = Counter()
    readable = 0
    topic_of_type = {
        ImuSample: usable.get("imu"),
        GnssFix: usable.get("gnss"),
        OdometrySample: usable.get("odom"),
        GroundTruthPose: usable.get("ground_truth"),
    }
    odom_covs: list[np.ndarray | None] = []
    odom_segments: list[int] = []
    # 1) validated measurements (NaN/inf, duplicate/backwards stamps counted by the reader)
    if decoded_topics:
        for m in reader.measurements(kinds=list(decoded_topics.values())):
            stamps[topic_of_type[type(m)]].append(m.t_ns)
            if isinstance(m, OdometrySample) and len(odom_covs) < 400:
                odom_covs.append(m.cov_pose)
                odom_segments.append(m.segment_id)
            readable += 1
            if bar is not None:
                bar.update(1)
    if check_images and image_topics:
        for _frame in reader.measurements(kinds=("image",)):  # undecodable images are counted by the reader
            if bar is not None:
                bar.update(1)
    # 2) everything else, undecoded: header stamps from the CDR bytes where the type has one
    own_problems: Counter[tuple[str, str]] = Counter()
    own_examples: dict[tuple[str, str], str] = {}
    rest = [t for t in types if t not in decoded_topics]
    last: dict[str, int] = {}
    header_topics: set[str] = set()
    if rest:
        for topic, msgtype, i, log_t, data in reader.iter_raw_undecoded(rest):
            readable += 1
            seen[topic] += 1
            if bar is not None:
                bar.update(1)
            t = _cdr_stamp_ns(bytes(data[:12])) if msgtype in _HEADER_TYPES else None
            if t is None:
                stamps[topic].append(log_t)
                continue
            header_topics.add(topic)
            prev = last.get(topic)
            if check_images and topic in image_topics:  # the reader has judged these stamps already
                stamps[topic].append(t)
                continue
            if prev is not None and t <= prev:
                what = "duplicate" if t == prev else "backwards"
                key = (topic, f"{what} header stamp")
                if key not in own_problems:
                    own_examples[key] = f"{reader.path}: {topic} message {i}: {what} header stamp"
                own_problems[key] += 1
                continue
            last[topic] = t
            stamps[topic].append(t)
    if bar is not None:
        bar.close()
    cal = reader.calibration  # reads /tf_static, camera info and the first IMU messages
    tfs = _static_transforms(reader)
    topics = []
    for topic in sorted(types):
        kind = decoded_topics.get(topic)
        n = counts.get(topic, 0) or seen.get(topic, 0) or len(stamps[topic])
        how = "header" if (kind is not None or topic in header_topics) else "log time"
        topics.append(_timing(topic, types[topic], stamps[topic], how, n, n_gaps))
    firsts = [s.first_s for s in topics if s.first_s is not None]
    lasts = [s.last_s for s in topics if s.last_s is not None]
    problems: list[tuple[str, int]] = []
    for (topic, reason), n in reader.problems.items():
        example = next((e for e in reader.problem_examples if reason in e and topic in e), None)
        problems.append((example or f"{reader.path}: {topic}: {reason}", n))
    for key, n in own_problems.items():
        problems.append((own_examples[key], n))
    return LogInfo(
        path=Path(path),
        indexed=reader.indexed,
        start_s=min(firsts) if firsts else None,
        end_s=max(lasts) if lasts else None,
        topics=topics,
        metadata=dict(reader.metadata_records),
        calibration=cal,
        calibration_sources=_calibration_sources(reader, cal, tfs),
        static_transforms=tfs,
        problems=problems,
        readable_messages=readable,
        topic_notes=list(reader.topic_notes),
        vio_missing=reader.missing_for_vio(),
        odom_covariance=_odom_covariance_form(reader, odom_covs, odom_segments) if reader.has("odom") else "",
        odom_gravity_aligned=_gravity_aligned(reader) if reader.has("odom") else "",
    )


# ---------------------------------------------------------------------------------- printing
def _fmt(x: float | None, spec: str = ".3f", none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _rpy_deg(R: np.ndarray) -> tuple[float, float, float]:
    from scipy.spatial.transform import Rotation

    return tuple(float(v) for v in Rotation.from_matrix(R).as_euler("xyz", degrees=True))  # type: ignore[return-value]


MAX_VALUE_CHARS = 400  # longer metadata values are cut in the text report (--json has them whole)


def _pretty_value(v: str) -> str:
    s = v.strip()
    if s[:1] in "[{":
        try:
            s = json.dumps(json.loads(s), separators=(", ", ": "))
        except ValueError:
            pass
    if len(s) > MAX_VALUE_CHARS:
        s = s[:MAX_VALUE_CHARS] + f" ... ({len(s)} chars, see --json)"
    return s


def format_info(info: LogInfo) -> str:
    """Human-readable report."""
    out: list[str] = []
    out.append(f"log:       {info.path}")
    out.append(f"index:     {'yes' if info.indexed else 'NO (read sequentially)'}")
    out.append(f"duration:  {_fmt(info.duration_s, '.3f')} s  (stamps {_fmt(info.start_s)} .. {_fmt(info.end_s)} s)")
    out.append(f"messages:  {info.readable_messages} readable")
    out.append("")
    w = max([len(t.topic) for t in info.topics] + [5])
    wt = max([len(t.msgtype) for t in info.topics] + [4])
    out.append(f"{'topic':<{w}}  {'type':<{wt}}  {'count':>7}  {'rate Hz':>8}  {'first s':>12}  {'span s':>9}  gaps")
    for t in info.topics:
        gaps = "-"
        if t.gaps:
            gaps = f"{t.n_gaps}: " + ", ".join(f"{g:.2f} s at {s - (info.start_s or 0):.2f}" for s, g in t.gaps)
        elif t.median_dt_s is not None:
            gaps = "none"
        out.append(
            f"{t.topic:<{w}}  {t.msgtype:<{wt}}  {t.count:>7}  {_fmt(t.rate_hz, '.2f'):>8}  "
            f"{_fmt(t.first_s, '.3f'):>12}  {_fmt(t.duration_s, '.2f'):>9}  {gaps}"
        )
    out.append(
        "(gaps: intervals > 3x the median interval: how many, then the longest with their start relative to the "
        "log start; stamps are header stamps, or log time for types without a header)"
    )
    out.append("")
    if not info.metadata:
        out.append("metadata:  none (no 'gvio' record: no ENU origin, scenario or noise settings)")
    for name, rec in sorted(info.metadata.items(), key=lambda kv: (kv[0] != "gvio", kv[0])):
        out.append(f"metadata record '{name}':")
        kw = max([len(k) for k in rec] + [1])
        for k in sorted(rec):
            out.append(f"  {k:<{kw}}  {_pretty_value(rec[k])}")
    out.append("")
    cal, src = info.calibration, info.calibration_sources
    out.append("calibration:")
    if info.static_transforms:
        out.append("  static transforms: " + ", ".join(f"{a} -> {b}" for a, b in info.static_transforms))
    T = cal.T_body_camera
    r, p, y = _rpy_deg(T[:3, :3])
    out.append(
        f"  T_body_camera [{src['T_body_camera']}]: t = ({T[0, 3]:.4f}, {T[1, 3]:.4f}, {T[2, 3]:.4f}) m, "
        f"rpy = ({r:.2f}, {p:.2f}, {y:.2f}) deg"
    )
    g = cal.p_body_gnss_m
    out.append(f"  p_body_gnss_m (lever arm) [{src['p_body_gnss_m']}]: ({g[0]:.4f}, {g[1]:.4f}, {g[2]:.4f}) m")
    if cal.camera is not None:
        c = cal.camera
        out.append(
            f"  camera [{src['camera']}]: {c.width_px}x{c.height_px}, fx {c.fx_px:.3f}, fy {c.fy_px:.3f}, "
            f"cx {c.cx_px:.3f}, cy {c.cy_px:.3f}, {c.distortion_model} {tuple(round(d, 6) for d in c.distortion)}"
        )
    else:
        out.append("  camera: none")
    n = cal.imu_noise
    out.append(f"  imu rate: {_fmt(cal.imu_rate_hz, '.2f')} Hz")
    out.append(
        f"  imu noise [{src['imu_noise']}]: gyro {n.gyro_noise_density_radps_rthz:.3g} rad/s/rtHz, "
        f"accel {n.accel_noise_density_mps2_rthz:.3g} m/s^2/rtHz"
    )
    out.append(
        f"  imu random walk [{src['imu_random_walk']}]: gyro {n.gyro_random_walk_radps2_rthz:.3g} rad/s^2/rtHz, "
        f"accel {n.accel_random_walk_mps3_rthz:.3g} m/s^3/rtHz"
    )
    out.append(f"  gravity [{src['gravity_mps2']}]: {cal.gravity_mps2:.5f} m/s^2")
    out.append("")
    if info.topic_notes:
        out.append("topics found by message type:")
        out.extend(f"  {n}" for n in info.topic_notes)
    if info.odom_covariance:
        out.append(f"odometry covariance: {info.odom_covariance}")
    if info.odom_gravity_aligned:
        out.append(f"odometry frame gravity-aligned: {info.odom_gravity_aligned}")
    if info.vio_missing:
        out.append("VIO: cannot run, missing " + "; ".join(info.vio_missing))
    else:
        out.append("VIO: has what it needs (images, IMU, camera intrinsics and extrinsics)")
    out.append("")
    if info.problems:
        out.append(f"problems ({sum(n for _, n in info.problems)} in {len(info.problems)} kinds):")
        for text, n in info.problems:
            out.append(f"  {n:>6} x  {text}")
    else:
        out.append("problems:  none")
    return "\n".join(out)


def info_to_json(info: LogInfo) -> dict[str, Any]:
    """JSON-ready dict of the report (same content as the text)."""
    cal = info.calibration
    n = cal.imu_noise
    return {
        "path": str(info.path),
        "indexed": info.indexed,
        "duration_s": info.duration_s,
        "start_s": info.start_s,
        "end_s": info.end_s,
        "readable_messages": info.readable_messages,
        "topics": [
            {
                "topic": t.topic,
                "type": t.msgtype,
                "count": t.count,
                "rate_hz": t.rate_hz,
                "first_s": t.first_s,
                "duration_s": t.duration_s,
                "stamps": t.stamps,
                "n_gaps": t.n_gaps,
                "gaps": [{"start_s": s, "length_s": g} for s, g in t.gaps],
            }
            for t in info.topics
        ],
        "metadata": info.metadata,
        "calibration": {
            "T_body_camera": np.asarray(cal.T_body_camera).tolist(),
            "p_body_gnss_m": np.asarray(cal.p_body_gnss_m).tolist(),
            "camera": None
            if cal.camera is None
            else {
                "width_px": cal.camera.width_px,
                "height_px": cal.camera.height_px,
                "fx_px": cal.camera.fx_px,
                "fy_px": cal.camera.fy_px,
                "cx_px": cal.camera.cx_px,
                "cy_px": cal.camera.cy_px,
                "distortion_model": cal.camera.distortion_model,
                "distortion": list(cal.camera.distortion),
            },
            "imu_rate_hz": cal.imu_rate_hz,
            "imu_noise": {
                "gyro_noise_density_radps_rthz": n.gyro_noise_density_radps_rthz,
                "accel_noise_density_mps2_rthz": n.accel_noise_density_mps2_rthz,
                "gyro_random_walk_radps2_rthz": n.gyro_random_walk_radps2_rthz,
                "accel_random_walk_mps3_rthz": n.accel_random_walk_mps3_rthz,
            },
            "gravity_mps2": cal.gravity_mps2,
            "sources": info.calibration_sources,
            "static_transforms": [list(p) for p in info.static_transforms],
        },
        "problems": [{"message": text, "count": c} for text, c in info.problems],
        "topic_notes": info.topic_notes,
        "vio_missing": info.vio_missing,
        "odom_covariance": info.odom_covariance,
        "odom_gravity_aligned": info.odom_gravity_aligned,
    }


def main(args: argparse.Namespace) -> int:
    from gvio.app import SAMPLE_LOG

    path = Path(args.log) if args.log else SAMPLE_LOG
    if args.gaps < 0:
        raise UserError("--gaps must be >= 0")
    config = load_config(args.config, args.set) if (args.config or args.set) else None
    reader_log = logging.getLogger("gvio.app.logio.reader")
    level = reader_log.level
    if not getattr(args, "verbose", False):
        reader_log.setLevel(logging.ERROR)  # every problem is printed once in the report below
    try:
        info = inspect_log(
            path,
            config=config,
            n_gaps=args.gaps,
            check_images=args.check_images,
            progress=not args.json and sys.stderr.isatty(),
        )
    finally:
        reader_log.setLevel(level)
    if args.json:
        print(json.dumps(info_to_json(info), indent=2))
    else:
        print(format_info(info))
    if info.readable_messages == 0:
        print(f"gvio info: error: {path}: no message could be read", file=sys.stderr)
        return 2
    return 1 if info.problems else 0
