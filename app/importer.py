"""``gvio import``: convert recordings into the gvio log format (docs/log-format.md).

* ``--format rosbag`` (default for ``.bag`` files and ROS 2 bag directories): a ROS 1 or ROS 2
  bag read with ``rosbags`` (no ROS needed). Imu, NavSatFix, Odometry, Image, CompressedImage,
  CameraInfo and TF messages are converted; topic names are mapped with ``--map SRC=DST``.
* ``--format comma2k19``: a comma2k19 segment directory (``app.datasets.comma2k19``).
* ``--format kitti``: a KITTI odometry/raw clip (``app.datasets.kitti``).

The body frame of the output is the IMU (contract: ``base_link`` = body = IMU, x forward, y left,
z up). A bag's IMU is often mounted rotated; its mounting comes from the bag's ``/tf_static`` /
``/tf`` or from ``--imu-tf`` (``static_transform_publisher`` arguments), and the IMU data, the
odometry and the sensor extrinsics are re-expressed in that body frame. Output is deterministic:
the metadata record holds the source and the command, never a wall-clock time.
"""

from __future__ import annotations

import argparse
import heapq
import logging
import shlex
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gvio.app.config import TopicsConfig
from gvio.app.datasets.report import ImportReport, file_digest
from gvio.app.errors import UserError
from gvio.app.logio import schema as S
from gvio.app.logio.writer import LogWriter
from gvio.estimator.geometry import R_from_quat_xyzw, skew
from gvio.estimator.types import CameraIntrinsics, GnssFix, ImuSample, OdometrySample

log = logging.getLogger(__name__)

HELP = "convert a ROS 1/ROS 2 bag, a comma2k19 segment or a KITTI clip into a gvio log (MCAP)"

#: topic mapping used when no --map is given (the robot_localization test bags' names)
DEFAULT_MAP = {
    "/imu/data": "/imu",
    "/fix": "/gnss/fix",
    "/husky_velocity_controller/odom": "/odom",
}
#: bag message type (ROS 1 or ROS 2 spelling, normalised to ROS 2) -> kind
_KIND_OF_TYPE = {
    S.IMU: "imu",
    S.NAV_SAT_FIX: "gnss",
    S.ODOMETRY: "odom",
    S.IMAGE: "image_raw",
    S.COMPRESSED_IMAGE: "image",
    S.CAMERA_INFO: "camera_info",
    S.TF_MESSAGE: "tf",
}
REORDER_WINDOW_NS = 2_000_000_000  # bags are in receive order; header stamps may lag by this much


# ------------------------------------------------------------------------------------ CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", help="ROS 1 .bag, ROS 2 bag directory, comma2k19 segment or KITTI clip directory")
    p.add_argument("out", help="output .mcap")
    p.add_argument(
        "--format",
        choices=("auto", "rosbag", "comma2k19", "kitti"),
        default="auto",
        help="input format (default: detected from the source)",
    )
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="SRC=DST",
        help="topic mapping, repeatable; SRC=gt marks an Odometry topic as ground truth "
        "(default: " + ", ".join(f"{a}={b}" for a, b in DEFAULT_MAP.items()) + ")",
    )
    p.add_argument(
        "--imu-tf",
        metavar="'X Y Z YAW PITCH ROLL' | 'X Y Z QX QY QZ QW'",
        help="base frame -> IMU frame, as static_transform_publisher takes it (when the bag has no TF for it)",
    )
    p.add_argument("--lever-arm", metavar="X,Y,Z", help="GNSS antenna position in the base frame (m), overrides TF")
    p.add_argument(
        "--camera-tf",
        metavar="'X Y Z YAW PITCH ROLL' | 'X Y Z QX QY QZ QW'",
        help="base frame -> camera optical frame, overrides TF",
    )
    p.add_argument("--base-frame", default="base_link", help="the bag's vehicle frame (default base_link)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality for images that are (re)encoded")
    p.add_argument("--raw-images", action="store_true", help="keep raw images raw (sensor_msgs/Image) instead of JPEG")
    # dataset options
    p.add_argument("--seed", type=int, default=0, help="seed of the noise added to simulated GNSS (kitti)")
    p.add_argument(
        "--gnss-sigma-m",
        type=float,
        default=None,
        help="kitti: horizontal sigma of the noise added to the OXTS position (default 1.0 m)",
    )
    p.add_argument(
        "--gnss-outage",
        action="append",
        default=[],
        metavar="START:END",
        help="kitti: leave out the fixes in this interval (s after the first stamp), repeatable",
    )
    p.add_argument(
        "--odom-covariance",
        choices=("per-step", "absolute", "none"),
        default=None,
        help="comma2k19: the /odom covariance written: per-step (default), absolute (ROS meaning) or none (zeros)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_tf(text: str, what: str) -> np.ndarray:
    """``x y z yaw pitch roll`` or ``x y z qx qy qz qw`` (tf's static_transform_publisher) -> 4x4."""
    try:
        v = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise UserError(f"{what} {text!r}: expected 6 or 7 numbers") from None
    T = np.eye(4)
    if len(v) == 6:
        from scipy.spatial.transform import Rotation

        T[:3, :3] = Rotation.from_euler("ZYX", v[3:6]).as_matrix()  # yaw about z, then pitch, then roll
    elif len(v) == 7:
        try:
            T[:3, :3] = R_from_quat_xyzw(v[3:7])
        except ValueError as e:
            raise UserError(f"{what} {text!r}: {e}") from None
    else:
        raise UserError(f"{what} {text!r}: expected 6 or 7 numbers, got {len(v)}")
    if not np.all(np.isfinite(T)):
        raise UserError(f"{what} {text!r}: not finite")
    T[:3, 3] = v[:3]
    return T


def parse_vec3(text: str, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()], dtype=float)
    except ValueError:
        raise UserError(f"{what} {text!r}: expected three numbers x,y,z") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise UserError(f"{what} {text!r}: expected three finite numbers x,y,z")
    return v


def parse_map(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise UserError(f"--map {it!r}: expected SRC=DST, e.g. /fix=/gnss/fix")
        a, b = (s.strip() for s in it.split("=", 1))
        if not a or not b:
            raise UserError(f"--map {it!r}: empty topic name")
        out[a] = b
    return out


def parse_interval(text: str, what: str) -> tuple[float, float]:
    """``START:END`` in seconds."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise UserError(f"{what} {text!r}: expected START:END in seconds, e.g. 1.5:3") from None
    if not (np.isfinite(a) and np.isfinite(b) and b > a):
        raise UserError(f"{what} {text!r}: END must be after START")
    return a, b


def detect_format(src: Path) -> str:
    if src.is_file() and src.suffix == ".bag":
        return "rosbag"
    if src.is_dir():
        if (src / "metadata.yaml").exists() or list(src.glob("*.db3")) or list(src.glob("*.mcap")):
            return "rosbag"
        if (src / "processed_log").is_dir() and (src / "global_pose").is_dir():
            return "comma2k19"
        if (src / "oxts").is_dir() and (src / "image_0").is_dir():
            return "kitti"
    if src.is_file():
        return "rosbag"
    raise UserError(
        f"{src}: cannot tell the format (not a .bag, ROS 2 bag, comma2k19 segment or KITTI clip): use --format"
    )


def command_line(args: argparse.Namespace) -> str:
    """The import command, rebuilt from the parsed arguments (for the metadata record).

    Built from ``args`` rather than ``sys.argv`` so that it is the same however the command is
    invoked (console script, ``app.cli.main([...])``, tests).
    """
    parts = ["gvio", "import", str(args.source), str(args.out)]
    for key, value in sorted(vars(args).items()):
        if key in ("source", "out", "command", "verbose", "no_progress") or key.startswith("_"):
            continue
        if value is None or value is False or value == []:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            parts.append(flag)
        elif isinstance(value, list):
            parts += [x for v in value for x in (flag, str(v))]
        else:
            parts += [flag, str(value)]
    return " ".join(shlex.quote(p) for p in parts)


def main(args: argparse.Namespace) -> int:
    src = Path(args.source)
    out = Path(args.out)
    if not src.exists():
        raise UserError(f"{src}: no such file or directory")
    if out.resolve() == src.resolve():
        raise UserError(f"{out}: output would overwrite the input")
    if not out.parent.exists():
        raise UserError(f"{out.parent}: output directory does not exist")
    fmt = detect_format(src) if args.format == "auto" else args.format
    cmd = command_line(args)
    progress = not args.no_progress
    if fmt == "rosbag":
        report = import_rosbag(
            src,
            out,
            topic_map=parse_map(args.map) if args.map else None,
            T_base_imu=parse_tf(args.imu_tf, "--imu-tf") if args.imu_tf else None,
            p_base_gnss_m=parse_vec3(args.lever_arm, "--lever-arm") if args.lever_arm else None,
            T_base_camera=parse_tf(args.camera_tf, "--camera-tf") if args.camera_tf else None,
            base_frame=args.base_frame,
            jpeg_quality=args.jpeg_quality,
            raw_images=args.raw_images,
            command=cmd,
            progress=progress,
        )
    elif fmt == "comma2k19":
        from gvio.app.datasets import comma2k19

        report = comma2k19.convert(src, out, command=cmd, progress=progress, odom_covariance=args.odom_covariance)
    else:
        from gvio.app.datasets import kitti

        report = kitti.convert(
            src,
            out,
            seed=args.seed,
            gnss_sigma_m=args.gnss_sigma_m,
            gnss_outages_s=[parse_interval(x, "--gnss-outage") for x in args.gnss_outage],
            jpeg_quality=args.jpeg_quality,
            raw_images=args.raw_images,
            command=cmd,
            progress=progress,
        )
    print(report.text())
    return 0


# ------------------------------------------------------------------------------------ TF tree
class TfTree:
    """Static transforms ``parent -> child`` collected from /tf_static and /tf (first value wins)."""

    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, np.ndarray]] = {}

    @staticmethod
    def norm(frame: str) -> str:
        return frame.lstrip("/")

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        c = self.norm(child)
        if c not in self.parent and np.all(np.isfinite(T_parent_child)):
            self.parent[c] = (self.norm(parent), T_parent_child)

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        """[(frame, T_root_frame)] walking up from ``frame``."""
        seen = {frame}
        f = frame
        ups: list[tuple[str, np.ndarray]] = []
        while f in self.parent:
            p, T = self.parent[f]
            if p in seen:
                break
            ups.append((p, T))
            seen.add(p)
            f = p
        # T_anc_frame for each ancestor
        out = [(frame, np.eye(4))]
        acc = np.eye(4)
        for p, T in ups:
            acc = T @ acc
            out.append((p, acc.copy()))
        return out

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source, or None when the frames are not connected."""
        target, source = self.norm(target), self.norm(source)
        if target == source:
            return np.eye(4)
        up_s = dict(self._to_root(source))  # ancestor -> T_anc_source
        for anc, T_anc_target in self._to_root(target):
            if anc in up_s:
                return np.linalg.inv(T_anc_target) @ up_s[anc]
        return None


def _stamp_ns(st) -> int:
    sec = getattr(st, "sec", None)
    nsec = getattr(st, "nanosec", None)
    if sec is None:  # ROS 1 style
        sec, nsec = st.secs, st.nsecs
    return int(sec) * 1_000_000_000 + int(nsec)


def _normalise_type(msgtype: str) -> str:
    """``sensor_msgs/Imu`` (ROS 1) -> ``sensor_msgs/msg/Imu``."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype


# ------------------------------------------------------------------------------------ rosbag
def import_rosbag(
    src: Path,
    out: Path,
    *,
    topic_map: dict[str, str] | None = None,
    T_base_imu: np.ndarray | None = None,
    p_base_gnss_m: np.ndarray | None = None,
    T_base_camera: np.ndarray | None = None,
    base_frame: str = "base_link",
    jpeg_quality: int = 90,
    raw_images: bool = False,
    command: str = "",
    progress: bool = True,
) -> ImportReport:
    """Convert a ROS 1 ``.bag`` or a ROS 2 bag directory with ``rosbags``.

    The output body frame has the base frame's axes and the IMU's origin (so body = IMU, as the
    format requires): IMU vectors are rotated by R_base_imu, odometry poses are moved to the IMU
    origin (with the covariance propagated), camera and antenna extrinsics are re-expressed.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    report = ImportReport(src, out)
    topics_cfg = TopicsConfig()
    kind_dst = {
        "imu": topics_cfg.imu,
        "gnss": topics_cfg.gnss,
        "odom": topics_cfg.odom,
        "image": topics_cfg.image_compressed,
        "image_raw": topics_cfg.image_raw,
        "camera_info": topics_cfg.camera_info,
        "gt": topics_cfg.ground_truth,
    }
    try:
        reader = AnyReader([src], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises several types for unreadable bags
        raise UserError(f"{src}: cannot be read as a ROS bag ({type(e).__name__}: {e})") from None
    try:
        conns = list(reader.connections)
        by_topic: dict[str, list[Any]] = {}
        for c in conns:
            by_topic.setdefault(c.topic, []).append(c)
        explicit = topic_map is not None
        mapping = dict(topic_map) if explicit else {k: v for k, v in DEFAULT_MAP.items() if k in by_topic}
        for a in mapping:
            if a not in by_topic:
                raise UserError(
                    f"--map {a}={mapping[a]}: the bag has no topic {a}; it has: " + ", ".join(sorted(by_topic))
                )
        # which input topic feeds which output kind
        feed: dict[str, str] = {}  # input topic -> kind
        for topic, cs in by_topic.items():
            kind = _KIND_OF_TYPE.get(_normalise_type(cs[0].msgtype))
            if kind is None:
                report.skipped[f"{topic} ({cs[0].msgtype}): type not converted"] += sum(c.msgcount for c in cs)
                continue
            if kind == "tf":
                if topic.lstrip("/") in ("tf", "tf_static"):
                    feed[topic] = "tf"
                continue
            dst = mapping.get(topic)
            if dst == "gt" and kind == "odom":
                kind = "gt"
                dst = kind_dst["gt"]
            images = (kind_dst["image"], kind_dst["image_raw"])
            if dst is None:
                # unmapped: taken when it already has an output name
                if topic == kind_dst[kind] or (kind == "image_raw" and topic in images):
                    dst = topic
                else:
                    report.skipped[f"{topic} ({cs[0].msgtype}): not mapped (use --map {topic}=...)"] += sum(
                        c.msgcount for c in cs
                    )
                    continue
            if kind == "image_raw" and dst in images:  # raw images may be kept raw or JPEG-encoded
                raw_images = dst == kind_dst["image_raw"]
            elif dst != kind_dst[kind]:
                raise UserError(f"--map {topic}={dst}: a {cs[0].msgtype} topic must go to {kind_dst[kind]}")
            slot = "image" if kind in ("image", "image_raw") else kind
            clash = [t for t, k in feed.items() if (("image" if k in ("image", "image_raw") else k) == slot)]
            if clash:
                raise UserError(f"{src}: both {clash[0]} and {topic} map to {dst}: map only one")
            feed[topic] = kind
        if not any(k != "tf" for k in feed.values()):
            raise UserError(
                f"{src}: no convertible topic (Imu, NavSatFix, Odometry, Image, CompressedImage, CameraInfo); "
                "topics: " + ", ".join(f"{t} ({cs[0].msgtype})" for t, cs in sorted(by_topic.items()))
            )

        # ---- pass 1: static transforms and sensor frame names
        tf = TfTree()
        sensor_frame: dict[str, str] = {}
        first_pass = [c for c in conns if c.topic in feed]
        imu_acc: list[np.ndarray] = []
        imu_cov: tuple[float, float] | None = None
        for c, _t, raw in reader.messages(
            connections=[
                c for c in first_pass if feed[c.topic] in ("tf", "imu", "gnss", "image", "image_raw", "camera_info")
            ]
        ):
            kind = feed[c.topic]
            if kind == "tf":
                try:
                    m = reader.deserialize(raw, c.msgtype)
                except Exception:  # noqa: BLE001 - counted in pass 2
                    continue
                for tr in m.transforms:
                    try:
                        tf.add(tr.header.frame_id, tr.child_frame_id, S.T_from_transform(tr.transform))
                    except ValueError:
                        report.skipped[f"{c.topic}: transform with a zero quaternion"] += 1
                continue
            if kind in sensor_frame and not (kind == "imu" and len(imu_acc) < 100):
                continue
            try:
                m = reader.deserialize(raw, c.msgtype)
            except Exception:  # noqa: BLE001 - counted in pass 2
                continue
            sensor_frame.setdefault(kind, TfTree.norm(m.header.frame_id))
            if kind == "imu":
                a = np.array([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z])
                if np.all(np.isfinite(a)):
                    imu_acc.append(a)
                if imu_cov is None:
                    g = float(np.asarray(m.angular_velocity_covariance)[0])
                    ac = float(np.asarray(m.linear_acceleration_covariance)[0])
                    if np.isfinite(g) and np.isfinite(ac) and g > 0 and ac > 0:
                        imu_cov = (g, ac)
        base = TfTree.norm(base_frame)

        # ---- body frame: base axes, IMU origin
        T_base_body = np.eye(4)
        R_body_imu = np.eye(3)
        if "imu" in feed.values():
            imu_frame = sensor_frame.get("imu", "")
            T_bi = T_base_imu if T_base_imu is not None else (tf.lookup(base, imu_frame) if imu_frame else None)
            if T_bi is None:
                T_bi = np.eye(4)
                if imu_frame and imu_frame != base:
                    report.warn(
                        f"no transform {base} -> {imu_frame} (frame of the IMU) in the bag and no --imu-tf: "
                        "IMU written unrotated, body = IMU frame"
                    )
            T_base_body[:3, 3] = T_bi[:3, 3]
            R_body_imu = T_bi[:3, :3]
            if imu_acc:
                g_body = R_body_imu @ np.mean(imu_acc, axis=0)
                tilt = float(np.degrees(np.arccos(np.clip(g_body[2] / max(np.linalg.norm(g_body), 1e-9), -1, 1))))
                report.figures["imu_start_tilt_deg"] = tilt
                if tilt > 30:
                    report.warn(
                        f"the mean specific force of the first {len(imu_acc)} IMU samples in the body frame is "
                        f"({g_body[0]:.2f}, {g_body[1]:.2f}, {g_body[2]:.2f}) m/s^2, {tilt:.0f} deg from +z: "
                        "the IMU mounting is wrong or missing (--imu-tf)"
                    )
        T_body_base = np.linalg.inv(T_base_body)

        def extrinsic(kind: str, given: np.ndarray | None, what: str) -> np.ndarray | None:
            if given is not None:
                return T_body_base @ given
            fr = sensor_frame.get(kind)
            if fr is None:
                return None
            T = tf.lookup(base, fr)
            if T is None:
                if fr != base:
                    report.warn(f"no transform {base} -> {fr} (frame of the {what}) in the bag: identity assumed")
                T = np.eye(4)
            return T_body_base @ T

        T_body_cam = None
        if "image" in feed.values() or "image_raw" in feed.values():
            T_body_cam = extrinsic("image" if "image" in sensor_frame else "image_raw", T_base_camera, "camera")
        if p_base_gnss_m is not None:
            p_body_gnss = (T_body_base @ np.r_[p_base_gnss_m, 1.0])[:3]
            lever_src = "--lever-arm"
        else:
            fr = sensor_frame.get("gnss")
            found = fr is not None and tf.lookup(base, fr) is not None
            Tg = extrinsic("gnss", None, "GNSS antenna") if found else None
            p_body_gnss = Tg[:3, 3] if (Tg is not None and found) else np.zeros(3)
            lever_src = "tf" if found else "unknown: 0 (antenna assumed at the IMU)"

        # ---- pass 2: convert, in header-stamp order (small reorder window)
        md = {
            "source": f"rosbag {src.name}",
            "source_sha256": file_digest(src),
            "import_command": command,
            "importer": "gvio import (app/importer.py)",
            "body_frame": f"{base} axes with the origin at the IMU" if "imu" in feed.values() else base,
            "T_base_body_translation_m": ",".join(f"{v:.6g}" for v in T_base_body[:3, 3]),
            "lever_arm_source": lever_src,
            "odom_covariance": "as recorded by the source (ROS: covariance of the pose in the odometry frame), "
            "propagated to the IMU origin",
            "odom_synthetic": "false",
            "topic_map": ",".join(f"{a}={kind_dst[k] if k != 'tf' else '/tf_static'}" for a, k in sorted(feed.items())),
        }
        total = sum(c.msgcount for c in conns if c.topic in feed)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="msg", desc=f"import {src.name}", file=sys.stderr, leave=False)
        heap: list[tuple[int, int, str, Any]] = []
        seq = 0
        last: dict[str, int] = {}
        with LogWriter(out) as w:
            w.add_metadata(md)
            if imu_cov is not None:
                w.set_imu_noise(*imu_cov)
            t_first = None
            static_written = False

            def flush(upto: int | None) -> None:
                nonlocal static_written
                while heap and (upto is None or heap[0][0] <= upto):
                    t, _s, kind, item = heapq.heappop(heap)
                    if not static_written:
                        w.write_tf_static(t, T_body_cam, p_body_gnss)
                        report.written[topics_cfg.tf_static] += 1
                        static_written = True
                    _write(w, kind, t, item, report, kind_dst, last, raw_images, jpeg_quality)

            for c, _t, raw in reader.messages(connections=[c for c in conns if c.topic in feed]):
                if bar is not None:
                    bar.update(1)
                kind = feed[c.topic]
                if kind == "tf":
                    continue
                try:
                    m = reader.deserialize(raw, c.msgtype)
                except Exception as e:  # noqa: BLE001 - one bad message is a counted skip
                    report.skipped[f"{c.topic}: cannot be deserialised ({type(e).__name__})"] += 1
                    continue
                try:
                    t, item = _convert(kind, m, R_body_imu, T_base_body, jpeg_quality, raw_images, c.topic, report)
                except (ValueError, AttributeError, TypeError) as e:
                    report.skipped[f"{c.topic}: malformed {c.msgtype} ({e})"] += 1
                    continue
                if item is None:
                    continue
                if t_first is None:
                    t_first = t
                heapq.heappush(heap, (t, seq, kind, item))
                seq += 1
                flush(t - REORDER_WINDOW_NS)
            flush(None)
            if not static_written:
                w.write_tf_static(0, T_body_cam, p_body_gnss)
            if bar is not None:
                bar.close()
        if lever_src.startswith("unknown"):
            report.warn(
                "no GNSS antenna transform in the bag and no --lever-arm: lever arm unknown, written as 0 "
                "(antenna at the IMU); pass --lever-arm X,Y,Z (base frame) if you know it"
            )
    finally:
        reader.close()
    return report


def _convert(
    kind: str,
    m,
    R_body_imu: np.ndarray,
    T_base_body: np.ndarray,
    jpeg_quality: int,
    raw_images: bool,
    topic: str,
    report: ImportReport,
) -> tuple[int, Any]:
    t = _stamp_ns(m.header.stamp)
    if kind == "imu":
        w = np.array([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z], dtype=float)
        a = np.array([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z], dtype=float)
        return t, ImuSample(t, R_body_imu @ w, R_body_imu @ a)
    if kind == "gnss":
        cov = np.asarray(m.position_covariance, dtype=float).reshape(3, 3)
        return t, GnssFix(
            t,
            float(m.latitude),
            float(m.longitude),
            float(m.altitude),
            cov,
            int(m.status.status),
            int(m.position_covariance_type),
        )
    if kind in ("odom", "gt"):
        T = np.eye(4)
        q = m.pose.pose.orientation
        T[:3, :3] = R_from_quat_xyzw((q.x, q.y, q.z, q.w))
        T[:3, 3] = [m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
        T_odom_body = T @ T_base_body
        cov = np.asarray(m.pose.covariance, dtype=float).reshape(6, 6)
        d = T[:3, :3] @ T_base_body[:3, 3]  # offset base -> body in the odometry frame
        if np.any(d):
            # p_body = p_base + R d: a rotation error dtheta (odom frame) moves it by -[R d]x dtheta
            J = np.eye(6)
            J[:3, 3:] = -skew(d)
            cov = J @ cov @ J.T
        tw = m.twist.twist
        v_child = np.array([tw.linear.x, tw.linear.y, tw.linear.z], dtype=float)
        w_child = np.array([tw.angular.x, tw.angular.y, tw.angular.z], dtype=float)
        v_body = v_child + np.cross(w_child, T_base_body[:3, 3])  # rigid body: v at the IMU origin
        v_odom = T_odom_body[:3, :3] @ v_body
        if kind == "gt":
            from gvio.estimator.types import GroundTruthPose

            return t, GroundTruthPose(t, T_odom_body, v_odom, w_child)
        seg = 0
        return t, OdometrySample(t, T_odom_body, seg, cov if np.any(cov) else None, v_odom, False)
    if kind == "camera_info":
        k = [float(x) for x in m.k] if hasattr(m, "k") else [float(x) for x in m.K]
        d = tuple(float(x) for x in (m.d if hasattr(m, "d") else m.D))
        model = m.distortion_model or "plumb_bob"
        if model != "plumb_bob" and any(d):
            report.skipped[f"{topic}: distortion model {model!r} kept as plumb_bob coefficients"] += 1
        d = (d + (0.0,) * 5)[:5]
        return t, CameraIntrinsics(int(m.width), int(m.height), k[0], k[4], k[2], k[5], "plumb_bob", d)
    if kind == "image":
        fmt = (m.format or "").lower()
        data = bytes(np.asarray(m.data, dtype=np.uint8).tobytes())
        if "jpeg" in fmt or "jpg" in fmt:
            return t, ("jpeg", data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            report.skipped[f"{topic}: compressed image ({m.format!r}) cannot be decoded"] += 1
            return t, None
        return t, ("raw", img)
    if kind == "image_raw":
        enc = m.encoding.lower()
        ch = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc)
        if ch is None:
            report.skipped[f"{topic}: image encoding {m.encoding!r} not supported"] += 1
            return t, None
        data = np.asarray(m.data, dtype=np.uint8)
        h, wd, step = int(m.height), int(m.width), int(m.step)
        img = (
            data[: h * step].reshape(h, step)[:, : wd * ch].reshape(h, wd, ch)
            if ch > 1
            else data[: h * step].reshape(h, step)[:, :wd]
        )
        if enc in ("rgb8", "rgba8", "bgra8"):
            img = cv2.cvtColor(
                img, {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR, "bgra8": cv2.COLOR_BGRA2BGR}[enc]
            )
        return t, ("raw", np.ascontiguousarray(img))
    raise ValueError(f"unhandled kind {kind}")


def _write(
    w: LogWriter,
    kind: str,
    t: int,
    item: Any,
    report: ImportReport,
    kind_dst: dict[str, str],
    last: dict[str, int],
    raw_images: bool,
    jpeg_quality: int,
) -> None:
    dst = kind_dst["image"] if kind in ("image", "image_raw") else kind_dst[kind]
    if kind == "imu":
        w.write_imu(item)
    elif kind == "gnss":
        w.write_gnss(item)
    elif kind == "odom":
        w.write_odom(item)
    elif kind == "gt":
        w.write_ground_truth(item)
    elif kind == "camera_info":
        if kind in last:  # constant intrinsics: one message is enough
            return
        w.write_camera_info(t, item)
    elif kind in ("image", "image_raw"):
        how, data = item
        if how == "jpeg":
            w.write_image_jpeg(t, data)
        elif raw_images:
            w.write_image_raw(t, data)
            dst = kind_dst["image_raw"]
        else:
            ok, buf = cv2.imencode(".jpg", data, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                report.skipped[f"{dst}: JPEG encoding failed"] += 1
                return
            w.write_image_jpeg(t, buf.tobytes())
    last[kind] = t
    report.written[dst] += 1
