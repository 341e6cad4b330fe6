"""The odometry cache: the VIO's output for a log, computed once and kept as an MCAP log.

The VIO's output depends on the log, the VIO's configuration and the code, never on a gating
threshold, an outage or a fusion setting. So ``gvio run`` records it on a cold run and replays
it on the next ones: the global estimator is fed the same odometry at the same place in the
measurement sequence (after the same IMU samples and fixes), and gives the same bytes.

An entry is ``<cache>/odometry/<key>.mcap``, itself a valid gvio log:

- the source log's non-image topics (IMU, GNSS, ground truth, tf, camera info), copied byte for
  byte, and its metadata; ``/odom`` is the VIO (``nav_msgs/Odometry``, segment id in
  ``header.frame_id`` as ``odom_<id>``, covariance convention in the ``gvio`` metadata key
  ``odom_covariance``), so ``gvio run entry.mcap --odom-source log`` fuses it;
- ``/vio/status`` (``diagnostic_msgs/DiagnosticArray``, one per frame: status, segment, track
  statistics), ``/vio/events`` (the same type: failures and new segments) and ``/vio/tracks``
  (``visualization_msgs/ImageMarker`` points in pixels, coloured by track age): Foxglove opens them;
- the attachment ``vio_replay.npz``: every camera frame's VIO output in full float64 (a quaternion
  in a ROS message does not give back the rotation matrix bit for bit) with its memory layout and
  its position in the measurement stream, and the decoded IMU, GNSS and ground-truth
  measurements (a warm run decodes no message); the metadata record ``gvio_odom_cache`` holds
  the key and the attachment's SHA-256.

The key hashes the log's content (BLAKE2b of the file bytes, memoised per file by device, inode,
size, mtime and ctime: a rewrite changes ctime, which no user tool can set back), the effective
configuration without ``global_fusion`` (the VIO, calibration defaults, topics, frames) and the
code: the sources the VIO's output depends on, ``gvio.__version__``, the numpy, OpenCV and
gtsam versions and ``FORMAT``. docs/odometry-cache.md has the details and figures.

An entry is written to a temporary name and renamed when complete (two writers: the last rename
wins, both entries are whole); on reading, the MCAP summary, the key and the payload's SHA-256
are checked and anything wrong means recompute. A read-only or full cache folder costs the cache
and a one-line warning, never the result. The folder has a size bound (least recently used
entries evicted; a hit refreshes an entry's mtime).
"""

from __future__ import annotations

import argparse
import errno
import hashlib
import io
import json
import logging
import os
import tempfile
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gvio.estimator.types import CameraFrame, GnssFix, GroundTruthPose, ImuSample, OdometrySample

if TYPE_CHECKING:
    from gvio.estimator.vio.records import VioOutput

log = logging.getLogger(__name__)

FORMAT = 2
DECODED_FORMAT = 1
DECODED_DIR = "decoded"
ENV_DIR = "GVIO_CACHE_DIR"
ENV_MAX_MB = "GVIO_CACHE_MAX_MB"
DEFAULT_MAX_MB = 4096
META_NAME = "gvio_odom_cache"
REPLAY_NAME = "vio_replay.npz"
ODOM_COVARIANCE_NOTE = (
    "absolute in the odometry frame: the VIO's marginal covariance of its newest keyframe pose "
    "(ROS order x, y, z, rot_x, rot_y, rot_z), neither per-step nor growing with distance"
)
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
IMAGE_MARKER = "visualization_msgs/msg/ImageMarker"
STATUS_TOPIC, EVENTS_TOPIC, TRACKS_TOPIC = "/vio/status", "/vio/events", "/vio/tracks"

#: the sources whose behaviour the VIO's output depends on (relative to the gvio namespace
#: folders): the VIO, the types, geometry and config it reads, the pipeline's output rule and the
#: log reader that decodes its input. The entry's layout is versioned by ``FORMAT``.
_CODE_GLOBS = (
    ("estimator", "vio/*.py"),
    ("estimator", "types.py"),
    ("estimator", "geometry.py"),
    ("estimator", "config.py"),
    ("estimator", "pipeline.py"),
    ("app", "logio/reader.py"),
    ("app", "logio/schema.py"),
    ("app", "config.py"),
)

#: the measurement kinds of a ``gvio run`` with the VIO: what an entry replays
CACHED_KINDS = ("imu", "gnss", "ground_truth", "image")
_KIND_CODE = {ImuSample: 1, GnssFix: 2, GroundTruthPose: 3, OdometrySample: 4}


class CacheEntryInvalid(Exception):
    """A cache entry that cannot be used (truncated, corrupt, another key or format)."""


# ---------------------------------------------------------------------------------- the folder
def add_arguments(p: argparse.ArgumentParser, worker: bool = True) -> None:
    """``--no-cache`` and ``--cache-dir`` (``gvio run`` and ``gvio serve``); ``--vio-worker`` (``gvio run``)."""
    p.add_argument("--no-cache", action="store_true", help="do not read or write the odometry cache")
    if worker:
        p.add_argument(
            "--vio-worker",
            action="store_true",
            help="run the VIO in a worker process, pipelined with the global fusion (gvio run, cold cache)",
        )
    p.add_argument(
        "--cache-dir",
        default=None,
        help=f"odometry cache folder (default: ${ENV_DIR}, else $XDG_CACHE_HOME/gvio or ~/.cache/gvio)",
    )


def cache_root(override: str | Path | None = None) -> Path:
    """The cache folder: ``override``, else ``$GVIO_CACHE_DIR``, else the user's cache dir + ``gvio``."""
    if override:
        return Path(override).expanduser()
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "gvio"


def max_bytes() -> int:
    try:
        return int(float(os.environ.get(ENV_MAX_MB, DEFAULT_MAX_MB)) * 1024 * 1024)
    except ValueError:
        log.warning("%s=%r is not a number: using %d MB", ENV_MAX_MB, os.environ[ENV_MAX_MB], DEFAULT_MAX_MB)
        return DEFAULT_MAX_MB * 1024 * 1024


@dataclass
class EntryInfo:
    path: Path
    size_bytes: int
    used: float  # last use, epoch seconds (the file's mtime)
    meta: dict[str, str] | None  # None: unreadable / incomplete


class OdomCache:
    """The cache folder: look up, store (atomically), list, evict, clear."""

    def __init__(self, root: str | Path | None = None, limit_bytes: int | None = None) -> None:
        self.root = cache_root(root)
        self.dir = self.root / "odometry"
        self.decoded_dir = self.root / DECODED_DIR  # decoded logs (``decoded_log``), under the same bound
        self.limit_bytes = max_bytes() if limit_bytes is None else int(limit_bytes)
        self._warned = False
        self.warning: str | None = None  # the line ``warn_once`` logged, for a viewer to show

    def entry_path(self, key: str) -> Path:
        return self.dir / f"{key}.mcap"

    def warn_once(self, what: str, e: OSError | None = None) -> None:
        """The single line a user sees when the cache cannot be written."""
        if self._warned:
            return
        self._warned = True
        reason = f" ({e.strerror or e})" if e is not None else ""
        self.warning = f"odometry cache {self.dir}: {what}{reason}; the result is computed but not cached"
        log.warning("%s", self.warning)

    def entries(self) -> list[EntryInfo]:
        if not self.dir.is_dir():
            return []
        out = []
        for p in sorted(self.dir.glob("*.mcap")):
            try:
                st = p.stat()
            except OSError:
                continue
            try:
                meta = read_entry_meta(p)
            except CacheEntryInvalid:
                meta = None
            out.append(EntryInfo(p, st.st_size, st.st_mtime, meta))
        return out

    def clear(self) -> tuple[int, int]:
        """Delete every entry, the viewer's stored runs and leftover temporary files:
        (files removed, bytes freed)."""
        n = freed = 0
        folders = (self.dir, self.decoded_dir, self.root / "viewer-runs")
        files = [p for d in folders if d.is_dir() for p in d.iterdir()]
        for p in files:
            if p.suffix in (".mcap", ".tmp", ".npz") or p.name.startswith("."):
                try:
                    size = p.stat().st_size
                    p.unlink()
                except OSError as e:
                    log.warning("cannot remove %s: %s", p, e.strerror or e)
                    continue
                n += 1
                freed += size
        return n, freed

    def evict(self, keep: Path | None = None) -> list[Path]:
        """Remove the least recently used entries (odometry entries and decoded logs together)
        until the folder is within ``limit_bytes``."""
        items = []
        for p in [*self.dir.glob("*.mcap"), *self.decoded_dir.glob("*.npz")]:
            try:
                st = p.stat()
            except OSError:
                continue
            items.append((st.st_mtime, p, st.st_size))
        total = sum(s for _, _, s in items)
        removed = []
        for _, p, size in sorted(items):
            if total <= self.limit_bytes:
                break
            if keep is not None and p == keep and len(items) > 1:
                continue
            try:
                p.unlink()
            except OSError:
                continue
            removed.append(p)
            total -= size
        for p in removed:
            log.info("odometry cache: evicted %s (least recently used; bound %d MB)", p.name, self.limit_bytes >> 20)
        return removed

    def touch(self, path: Path) -> None:
        """Mark an entry as used now (LRU order); a read-only folder just keeps the old order."""
        try:
            os.utime(path)
        except OSError:
            pass

    def store(self, key: str, write) -> Path | None:
        """``write(stream)`` into a temporary file, then rename to the entry's name (atomic).

        Returns the entry path, or None (with one warning) when the folder cannot take it.
        """
        return self.store_at(self.entry_path(key), write)

    def store_at(self, final: Path, write) -> Path | None:
        """``store`` to the file ``final`` in one of the cache's folders."""
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=".tmp", dir=final.parent)
        except OSError as e:
            self.warn_once("cannot be written", e)
            return None
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            size = os.path.getsize(tmp)
            if size > self.limit_bytes:
                os.unlink(tmp)
                self.warn_once(f"the entry ({size >> 20} MB) is larger than the bound ({self.limit_bytes >> 20} MB)")
                return None
            os.chmod(tmp, 0o644)  # mkstemp makes it 0600
            os.replace(tmp, final)
        except OSError as e:
            _unlink_quietly(tmp)
            what = "is full" if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) else "cannot be written"
            self.warn_once(what, e)
            return None
        except BaseException:
            _unlink_quietly(tmp)
            raise
        self.evict(keep=final)
        return final


def _unlink_quietly(p) -> None:
    try:
        os.unlink(p)
    except OSError:
        pass


# ---------------------------------------------------------------------------------- the key
def _hash_files(files: list[Path]) -> str:
    h = hashlib.blake2b(digest_size=20)
    for f in files:
        h.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            while block := fh.read(8 << 20):
                h.update(block)
    return h.hexdigest()


def _stat_token(files: list[Path]) -> list[list[int]]:
    out = []
    for f in files:
        st = f.stat()
        out.append([st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns])
    return out


def content_hash(files: list[Path], cache: OdomCache | None = None) -> str:
    """BLAKE2b of the log's files, memoised in the cache folder by their stat (see module doc)."""
    files = [Path(f) for f in files]
    name = str(Path(files[0]).resolve()) if len(files) == 1 else str(Path(files[0]).resolve().parent)
    token = _stat_token(files)
    memo_path = cache.root / "content-hashes.json" if cache is not None else None
    memo: dict = {}
    hit = None
    if memo_path is not None:
        try:
            memo = json.loads(memo_path.read_text())
        except (OSError, ValueError):
            memo = {}
        hit = memo.get(name)
        if isinstance(hit, dict) and hit.get("stat") == token and isinstance(hit.get("hash"), str):
            return hit["hash"]
    digest = _hash_files(files)
    if isinstance(hit, dict) and isinstance(hit.get("hash"), str) and hit["hash"] != digest:
        _REPLACED_HASHES[name] = hit["hash"]  # the path's content before (a changed log, see _memoised_hash)
    if memo_path is not None:
        memo = {k: v for k, v in memo.items() if _still_there(k)}
        memo[name] = {"stat": token, "hash": digest}
        try:
            memo_path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".hashes.", suffix=".tmp", dir=memo_path.parent)
            with os.fdopen(fd, "w") as f:
                json.dump(memo, f)
            os.replace(tmp, memo_path)
        except OSError:
            pass  # read-only: hash again next time
    return digest


#: path -> the content hash it had before this process hashed it again and found other content
_REPLACED_HASHES: dict[str, str] = {}


def _still_there(name: str) -> bool:
    return os.path.exists(name)


def code_version() -> str:
    """Hash of the sources the VIO's output depends on and of the library versions."""
    import gvio

    h = hashlib.blake2b(digest_size=16)
    h.update(f"format {FORMAT}; gvio {gvio.__version__}".encode())
    here = Path(__file__).resolve().parent  # app/
    roots = {"app": here, "estimator": Path(__import__("gvio.estimator").estimator.__file__).resolve().parent}
    for root, pattern in _CODE_GLOBS:
        for f in sorted(roots[root].glob(pattern)):
            h.update(f"{root}/{f.relative_to(roots[root])}\0".encode())
            h.update(f.read_bytes())
    for dist in ("numpy", "opencv-python", "opencv-python-headless", "gtsam"):
        h.update(f"{dist}={_dist_version(dist)};".encode())
    return h.hexdigest()


def _dist_version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "-"


def vio_config_section(cfg) -> dict:
    """The effective configuration the VIO's output depends on: everything but ``global_fusion``."""
    return cfg.model_dump(mode="json", exclude={"global_fusion"})


def entry_key(content: str, cfg, code: str) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(content.encode() + b"\0")
    h.update(json.dumps(vio_config_section(cfg), sort_keys=True).encode() + b"\0")
    h.update(code.encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------- one frame's VIO output
# A replayed frame is a ``VioOutput`` (gvio.estimator.vio.records) rebuilt from the entry's arrays,
# imported where it is built: a run on a log's own odometry does not load the VIO.


class _Frames:
    """Column store of the per-frame VIO outputs (what goes into ``vio_replay.npz``)."""

    SCALARS = (
        "t_ns",
        "pos",
        "segment_id",
        "failed",
        "is_keyframe",
        "has_cov",
        "n_landmarks",
        "T_fortran",
        "cov_fortran",
    )
    TEXTS = ("status", "detail", "frontend_status")

    def __init__(self) -> None:
        self.cols: dict[str, list] = {k: [] for k in self.SCALARS + self.TEXTS}
        self.T: list[np.ndarray] = []
        self.v: list[np.ndarray] = []
        self.bg: list[np.ndarray] = []
        self.ba: list[np.ndarray] = []
        self.cov: list[np.ndarray] = []
        self.ids: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.ages: list[np.ndarray] = []

    def add(self, pos: int, t_ns: int, res: Any) -> None:
        c = self.cols
        c["t_ns"].append(int(t_ns))
        c["pos"].append(int(pos))
        if res is None:  # a VIO that returned nothing for this frame
            from gvio.estimator.vio.records import VioOutput

            z3, no_ids = np.zeros(3), np.zeros(0, np.int64)
            res = VioOutput(
                int(t_ns), "", -1, np.eye(4), z3, z3, z3, None, False, False, "", "", no_ids, np.zeros((0, 2)), no_ids
            )
            c["status"].append("\0none")
        else:
            c["status"].append(str(getattr(res.status, "value", res.status)))
        c["segment_id"].append(int(res.segment_id))
        c["failed"].append(bool(res.failed))
        c["is_keyframe"].append(bool(getattr(res, "is_keyframe", False)))
        c["n_landmarks"].append(int(getattr(res, "n_tracked_landmarks", 0) or 0))
        c["detail"].append(str(getattr(res, "detail", "") or ""))
        c["frontend_status"].append(str(getattr(res, "frontend_status", "") or ""))
        cov = res.cov_pose
        c["has_cov"].append(cov is not None)
        c["T_fortran"].append(_fortran(res.T_odom_body))
        c["cov_fortran"].append(_fortran(cov))
        self.T.append(np.asarray(res.T_odom_body, dtype=np.float64).reshape(4, 4))
        self.v.append(_vec3(res.v_odom_mps))
        self.bg.append(_vec3(getattr(res, "bias_gyro_radps", None)))
        self.ba.append(_vec3(getattr(res, "bias_accel_mps2", None)))
        self.cov.append(np.zeros((6, 6)) if cov is None else np.asarray(cov, dtype=np.float64).reshape(6, 6))
        ids = np.asarray(getattr(res, "track_ids", np.zeros(0)), dtype=np.int64).reshape(-1)
        self.ids.append(ids)
        self.uv.append(np.asarray(getattr(res, "track_uv_px", np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2))
        self.ages.append(np.asarray(getattr(res, "track_ages", np.zeros(0)), dtype=np.int64).reshape(-1))

    def __len__(self) -> int:
        return len(self.cols["t_ns"])

    def to_arrays(self) -> dict[str, np.ndarray]:
        c = self.cols
        n_tracks = [len(x) for x in self.ids]
        a = {
            "t_ns": np.asarray(c["t_ns"], np.int64),
            "pos": np.asarray(c["pos"], np.int64),
            "segment_id": np.asarray(c["segment_id"], np.int64),
            "failed": np.asarray(c["failed"], bool),
            "is_keyframe": np.asarray(c["is_keyframe"], bool),
            "has_cov": np.asarray(c["has_cov"], bool),
            "n_landmarks": np.asarray(c["n_landmarks"], np.int64),
            "T_fortran": np.asarray(c["T_fortran"], bool),
            "cov_fortran": np.asarray(c["cov_fortran"], bool),
            "T_odom_body": np.asarray(self.T, np.float64).reshape(-1, 4, 4),
            "v_odom_mps": np.asarray(self.v, np.float64).reshape(-1, 3),
            "bias_gyro_radps": np.asarray(self.bg, np.float64).reshape(-1, 3),
            "bias_accel_mps2": np.asarray(self.ba, np.float64).reshape(-1, 3),
            "cov_pose": np.asarray(self.cov, np.float64).reshape(-1, 6, 6),
            "track_offsets": np.concatenate([[0], np.cumsum(n_tracks)]).astype(np.int64),
            "track_ids": np.concatenate(self.ids) if self.ids else np.zeros(0, np.int64),
            "track_uv_px": np.concatenate(self.uv) if self.uv else np.zeros((0, 2)),
            "track_ages": np.concatenate(self.ages) if self.ages else np.zeros(0, np.int64),
        }
        for k in self.TEXTS:
            a[k] = np.asarray(c[k], dtype=str) if c[k] else np.zeros(0, dtype="<U1")
        return a


def _fortran(a) -> bool:
    """Whether ``a`` is laid out column-major (gtsam's matrices are): a replay gives the same layout,
    because numpy's products of a column-major operand round differently in the last bit."""
    return isinstance(a, np.ndarray) and a.ndim == 2 and a.flags.f_contiguous and not a.flags.c_contiguous


def _layout(a: np.ndarray, fortran: bool) -> np.ndarray:
    return np.asfortranarray(a) if fortran else a.copy()


def _vec3(v) -> np.ndarray:
    return np.zeros(3) if v is None else np.asarray(v, dtype=np.float64).reshape(3)


def _outputs_from_arrays(a: dict[str, np.ndarray]) -> list[VioOutput | None]:
    from gvio.estimator.vio.records import VioOutput

    n = len(a["t_ns"])
    per_frame = _Frames.SCALARS + _Frames.TEXTS + ("T_odom_body", "v_odom_mps", "bias_gyro_radps")
    per_frame += ("bias_accel_mps2", "cov_pose")
    for k in per_frame:
        if k not in a or len(a[k]) != n:
            raise CacheEntryInvalid(f"replay array {k!r} missing or not {n} rows")
    off = a["track_offsets"]
    if len(off) != n + 1 or off[-1] != len(a["track_ids"]) or len(a["track_uv_px"]) != off[-1]:
        raise CacheEntryInvalid("replay track arrays are inconsistent")
    out: list[VioOutput | None] = []
    for i in range(n):
        status = str(a["status"][i])
        if status == "\0none":
            out.append(None)
            continue
        s, e = int(off[i]), int(off[i + 1])
        out.append(
            VioOutput(
                int(a["t_ns"][i]),
                status,
                int(a["segment_id"][i]),
                _layout(a["T_odom_body"][i], bool(a["T_fortran"][i])),
                a["v_odom_mps"][i].copy(),
                a["bias_gyro_radps"][i].copy(),
                a["bias_accel_mps2"][i].copy(),
                _layout(a["cov_pose"][i], bool(a["cov_fortran"][i])) if a["has_cov"][i] else None,
                bool(a["failed"][i]),
                bool(a["is_keyframe"][i]),
                str(a["detail"][i]),
                str(a["frontend_status"][i]),
                a["track_ids"][s:e].copy(),
                a["track_uv_px"][s:e].copy(),
                a["track_ages"][s:e].copy(),
                int(a["n_landmarks"][i]),
            )
        )
    return out


def _fingerprint(codes: Iterable[int], stamps: Iterable[int]) -> str:
    """Hash of the non-image measurement sequence (kind and stamp of each, in order)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(list(codes), np.int64).tobytes())
    h.update(np.asarray(list(stamps), np.int64).tobytes())
    return h.hexdigest()


class _Stream:
    """The non-image measurements as the reader gave them (IMU, GNSS, ground truth), as arrays.

    A warm run rebuilds them from the entry instead of decoding the log again (the entry's key
    holds the log's content hash, so they are the log's measurements).
    """

    def __init__(self) -> None:
        self.kind: list[int] = []
        self.imu: list[ImuSample] = []
        self.gnss: list[GnssFix] = []
        self.gt: list[GroundTruthPose] = []
        self.unsupported: str | None = None

    def add(self, m) -> None:
        if isinstance(m, ImuSample):
            self.imu.append(m)
        elif isinstance(m, GnssFix):
            self.gnss.append(m)
        elif isinstance(m, GroundTruthPose):
            self.gt.append(m)
        else:
            self.unsupported = type(m).__name__
            return
        self.kind.append(_KIND_CODE[type(m)])

    def to_arrays(self) -> dict[str, np.ndarray]:
        f64 = np.float64
        gt_v = [g.v_enu_mps for g in self.gt]
        gt_w = [g.omega_body_radps for g in self.gt]
        return {
            "m_kind": np.asarray(self.kind, np.int8),
            "imu_t_ns": np.asarray([m.t_ns for m in self.imu], np.int64),
            "imu_gyro_radps": np.asarray([m.gyro_radps for m in self.imu], f64).reshape(-1, 3),
            "imu_accel_mps2": np.asarray([m.accel_mps2 for m in self.imu], f64).reshape(-1, 3),
            "gnss_t_ns": np.asarray([m.t_ns for m in self.gnss], np.int64),
            "gnss_lla": np.asarray([(m.lat_deg, m.lon_deg, m.alt_m) for m in self.gnss], f64).reshape(-1, 3),
            "gnss_cov_enu_m2": np.asarray([m.cov_enu_m2 for m in self.gnss], f64).reshape(-1, 3, 3),
            "gnss_status": np.asarray([int(m.status) for m in self.gnss], np.int64),
            "gnss_covariance_type": np.asarray([int(m.covariance_type) for m in self.gnss], np.int64),
            "gt_t_ns": np.asarray([m.t_ns for m in self.gt], np.int64),
            "gt_T_enu_body": np.asarray([m.T_enu_body for m in self.gt], f64).reshape(-1, 4, 4),
            "gt_has_v": np.asarray([v is not None for v in gt_v], bool),
            "gt_v_enu_mps": np.asarray([np.zeros(3) if v is None else v for v in gt_v], f64).reshape(-1, 3),
            "gt_has_w": np.asarray([w is not None for w in gt_w], bool),
            "gt_omega_body_radps": np.asarray([np.zeros(3) if w is None else w for w in gt_w], f64).reshape(-1, 3),
        }


def _stream_from_arrays(a: dict[str, np.ndarray]) -> list:
    """The measurement sequence ``_Stream.to_arrays`` stored, rebuilt in its order."""
    try:
        imu = [
            ImuSample(int(t), g.copy(), ac.copy())
            for t, g, ac in zip(a["imu_t_ns"], a["imu_gyro_radps"], a["imu_accel_mps2"], strict=True)
        ]
        gnss = [
            GnssFix(int(t), float(lla[0]), float(lla[1]), float(lla[2]), cov.copy(), int(st), int(ct))
            for t, lla, cov, st, ct in zip(
                a["gnss_t_ns"],
                a["gnss_lla"],
                a["gnss_cov_enu_m2"],
                a["gnss_status"],
                a["gnss_covariance_type"],
                strict=True,
            )
        ]
        gt = [
            GroundTruthPose(int(t), T.copy(), v.copy() if hv else None, w.copy() if hw else None)
            for t, T, hv, v, hw, w in zip(
                a["gt_t_ns"],
                a["gt_T_enu_body"],
                a["gt_has_v"],
                a["gt_v_enu_mps"],
                a["gt_has_w"],
                a["gt_omega_body_radps"],
                strict=True,
            )
        ]
    except (KeyError, ValueError) as e:
        raise CacheEntryInvalid(f"measurement arrays inconsistent ({e})") from None
    odom = _odometry_from_arrays(a) if "odom_t_ns" in a else []
    by_kind = {1: iter(imu), 2: iter(gnss), 3: iter(gt), 4: iter(odom)}
    kinds = a["m_kind"]
    if [int(np.sum(kinds == k)) for k in (1, 2, 3, 4)] != [len(imu), len(gnss), len(gt), len(odom)]:
        raise CacheEntryInvalid("measurement kinds and arrays disagree")
    return [next(by_kind[int(k)]) for k in kinds]


def _odometry_arrays(odom: list[OdometrySample]) -> dict[str, np.ndarray]:
    f64 = np.float64
    return {
        "odom_t_ns": np.asarray([m.t_ns for m in odom], np.int64),
        "odom_T_odom_body": np.asarray([m.T_odom_body for m in odom], f64).reshape(-1, 4, 4),
        "odom_segment_id": np.asarray([m.segment_id for m in odom], np.int64),
        "odom_has_cov": np.asarray([m.cov_pose is not None for m in odom], bool),
        "odom_cov_pose": np.asarray(
            [np.zeros((6, 6)) if m.cov_pose is None else m.cov_pose for m in odom], f64
        ).reshape(-1, 6, 6),
        "odom_has_v": np.asarray([m.v_odom_mps is not None for m in odom], bool),
        "odom_v_odom_mps": np.asarray(
            [np.zeros(3) if m.v_odom_mps is None else m.v_odom_mps for m in odom], f64
        ).reshape(-1, 3),
        "odom_failed": np.asarray([m.failed for m in odom], bool),
    }


def _odometry_from_arrays(a: dict[str, np.ndarray]) -> list[OdometrySample]:
    try:
        return [
            OdometrySample(int(t), T.copy(), int(seg), cov.copy() if hc else None, v.copy() if hv else None, bool(f))
            for t, T, seg, hc, cov, hv, v, f in zip(
                a["odom_t_ns"],
                a["odom_T_odom_body"],
                a["odom_segment_id"],
                a["odom_has_cov"],
                a["odom_cov_pose"],
                a["odom_has_v"],
                a["odom_v_odom_mps"],
                a["odom_failed"],
                strict=True,
            )
        ]
    except (KeyError, ValueError) as e:
        raise CacheEntryInvalid(f"odometry arrays inconsistent ({e})") from None


# ---------------------------------------------------------------------------------- reading an entry
def read_entry_meta(path: Path) -> dict[str, str]:
    """The ``gvio_odom_cache`` record of a complete entry (raises CacheEntryInvalid)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise CacheEntryInvalid("no MCAP summary (incomplete file)")
            for rec in reader.iter_metadata():
                if rec.name == META_NAME:
                    return dict(rec.metadata)
    except CacheEntryInvalid:
        raise
    except Exception as e:  # noqa: BLE001 - any parse failure means the entry is unusable
        raise CacheEntryInvalid(f"not a readable MCAP file ({type(e).__name__}: {str(e)[:100]})") from None
    raise CacheEntryInvalid(f"no {META_NAME} metadata record")


def load_entry(path: Path, key: str) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """Metadata and replay arrays of the entry ``path`` for ``key``; CacheEntryInvalid if unusable."""
    from mcap.reader import make_reader

    meta = read_entry_meta(path)
    if meta.get("key") != key or meta.get("format") != str(FORMAT):
        raise CacheEntryInvalid(f"entry is for key {meta.get('key')} format {meta.get('format')}")
    payload = None
    try:
        with open(path, "rb") as f:
            for att in make_reader(f).iter_attachments():
                if att.name == REPLAY_NAME:
                    payload = bytes(att.data)
    except Exception as e:  # noqa: BLE001
        raise CacheEntryInvalid(f"attachment unreadable ({type(e).__name__}: {str(e)[:100]})") from None
    if payload is None:
        raise CacheEntryInvalid(f"no {REPLAY_NAME} attachment")
    if hashlib.sha256(payload).hexdigest() != meta.get("replay_sha256"):
        raise CacheEntryInvalid(f"{REPLAY_NAME}: SHA-256 mismatch (corrupt data)")
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        raise CacheEntryInvalid(f"{REPLAY_NAME}: {type(e).__name__}: {str(e)[:100]}") from None
    return meta, arrays


# ---------------------------------------------------------------------------------- writing an entry
def _status_msg(t_ns: int, frame_id: str, level: int, message: str, values: dict[str, object]) -> dict:
    from gvio.app.logio import schema as S

    return {
        "header": S.header(t_ns, frame_id),
        "status": [
            {
                "level": int(level),
                "name": "gvio/vio",
                "message": message,
                "hardware_id": "",
                "values": [{"key": k, "value": str(v)} for k, v in values.items()],
            }
        ],
    }


def _age_colour(age: int) -> dict:
    x = min(1.0, float(age) / 20.0)  # young tracks red, old ones green
    return {"r": 1.0 - x, "g": x, "b": 0.2, "a": 1.0}


def _tracks_msg(t_ns: int, frame_id: str, uv: np.ndarray, ages: np.ndarray) -> dict:
    from gvio.app.logio import schema as S

    return {
        "header": S.header(t_ns, frame_id),
        "ns": "vio_tracks",
        "id": 0,
        "type": 8,  # POINTS
        "action": 0,
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "scale": 4.0,
        "outline_color": {"r": 0.0, "g": 1.0, "b": 0.0, "a": 1.0},
        "filled": 0,
        "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0},
        "lifetime": {"sec": 0, "nanosec": 0},
        "points": [{"x": float(u), "y": float(v), "z": 0.0} for u, v in uv],
        "outline_colors": [_age_colour(int(a)) for a in ages],
    }


def _source_schemas(files: list[Path]) -> dict[str, tuple[str, str]]:
    """topic -> (schema name, schema text) from the source files' summaries (when indexed)."""
    from mcap.reader import make_reader

    out: dict[str, tuple[str, str]] = {}
    for f in files:
        try:
            with open(f, "rb") as fh:
                s = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - unindexed or damaged: fall back to the standard definitions
            continue
        if s is None:
            continue
        for ch in s.channels.values():
            sch = s.schemas.get(ch.schema_id)
            if sch is not None and ch.topic not in out:
                try:
                    out[ch.topic] = (sch.name, sch.data.decode())
                except UnicodeDecodeError:
                    continue
    return out


def write_entry(stream, reader, cfg, frames: _Frames, meta: dict[str, str], measurements: _Stream) -> None:
    """The whole entry: copied source topics, the VIO as ROS messages, the replay attachment."""
    import heapq

    from gvio.app.logio import schema as S
    from gvio.app.logio.writer import LogWriter

    arrays = frames.to_arrays()
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays, **measurements.to_arrays())
    payload = buf.getvalue()
    topics = cfg.topics
    skip = {topics.image_compressed, topics.image_raw, topics.odom, STATUS_TOPIC, EVENTS_TOPIC, TRACKS_TOPIC}
    copy_topics = [t.topic for t in reader.summary().topics if t.topic not in skip]
    schemas = _source_schemas(list(reader.files))

    w = LogWriter(stream, topics=topics, frames=cfg.frames)
    records = dict(reader.metadata_records)
    gvio_meta = dict(records.pop("gvio", {}))
    gvio_meta["odom_covariance"] = ODOM_COVARIANCE_NOTE
    gvio_meta["odom_source"] = "vio (gvio odometry cache)"
    w.add_metadata(gvio_meta)
    for name, rec in records.items():
        if name != META_NAME:
            w.add_metadata(dict(rec), name=name)

    def copied() -> Iterator[tuple[int, int, Any]]:
        for topic, msgtype, _i, t_ns, data in reader.iter_raw_undecoded(copy_topics):
            yield t_ns, 0, (topic, msgtype, data)

    def vio() -> Iterator[tuple[int, int, Any]]:
        for i, out in enumerate(_outputs_from_arrays(arrays)):
            if out is not None:
                yield int(arrays["t_ns"][i]), 1, out

    prev_seg = None
    for t_ns, kind, item in heapq.merge(copied(), vio(), key=lambda x: (x[0], x[1])):
        if kind == 0:
            topic, msgtype, data = item
            name, text = schemas.get(topic) or (msgtype, None)
            if text is None:
                try:
                    text = S.msgdef(msgtype)
                except Exception:  # noqa: BLE001 - a type rosbags does not know: not copied
                    continue
            w.write_raw(topic, name, text, data, t_ns)
            continue
        out: VioOutput = item
        valid = out.status in ("tracking", "failed") or out.failed
        if valid:
            w.write_odom(
                OdometrySample(t_ns, out.T_odom_body, out.segment_id, out.cov_pose, out.v_odom_mps, out.failed)
            )
        ages = out.track_ages
        stats = {
            "segment_id": out.segment_id,
            "failed": out.failed,
            "keyframe": out.is_keyframe,
            "tracks": len(out.track_ids),
            "tracks_mean_age": f"{float(np.mean(ages)):.2f}" if len(ages) else "0",
            "tracks_new": int(np.sum(ages <= 1)) if len(ages) else 0,
            "landmarks": out.n_tracked_landmarks,
            "frontend_status": out.frontend_status,
            "detail": out.detail,
        }
        level = 2 if out.failed else 0 if out.status == "tracking" else 1
        w.write_message(
            STATUS_TOPIC, DIAGNOSTIC_ARRAY, _status_msg(t_ns, cfg.frames.body, level, out.status, stats), t_ns
        )
        if out.failed or (valid and out.segment_id != prev_seg):
            what = "failure" if out.failed else "new segment"
            w.write_message(
                EVENTS_TOPIC,
                DIAGNOSTIC_ARRAY,
                _status_msg(
                    t_ns,
                    cfg.frames.body,
                    2 if out.failed else 0,
                    what,
                    {"segment_id": out.segment_id, "detail": out.detail},
                ),
                t_ns,
            )
        if valid:
            prev_seg = out.segment_id
        w.write_message(TRACKS_TOPIC, IMAGE_MARKER, _tracks_msg(t_ns, cfg.frames.camera, out.track_uv_px, ages), t_ns)
    w.add_attachment(REPLAY_NAME, payload, "application/x-npz")
    w.add_metadata({**meta, "replay_sha256": hashlib.sha256(payload).hexdigest()}, name=META_NAME)
    w.close()


# ---------------------------------------------------------------------------------- sessions
class _RecordingVio:
    """Wraps the VIO: passes everything through and records each camera frame's output."""

    def __init__(self, vio, session: Recording) -> None:
        self._vio = vio
        self._session = session

    def feed_imu(self, m):
        return self._vio.feed_imu(m)

    def feed_camera(self, frame):
        res = self._vio.feed_camera(frame)
        self._session.frames.add(self._session.n_other, frame.t_ns, res)
        return res

    def __getattr__(self, name):
        return getattr(self._vio, name)


class _ReplayVio:
    """Stands in for the VIO: returns the recorded output of each camera frame, in order."""

    def __init__(self, outputs: list, t_ns: np.ndarray) -> None:
        self._outputs = outputs
        self._t_ns = t_ns
        self._i = 0

    def feed_imu(self, m):
        return None

    def feed_camera(self, frame):
        i = self._i
        if i >= len(self._outputs) or int(self._t_ns[i]) != frame.t_ns:
            raise RuntimeError(f"odometry cache replay out of step at the frame t_ns={frame.t_ns}")
        self._i += 1
        return self._outputs[i]


class Recording:
    """A cold run: the VIO runs; its outputs and the measurements are recorded, stored on ``close()``."""

    hit = False

    def __init__(self, cache: OdomCache, key: str, reader, cfg, pipe, meta: dict[str, str]) -> None:
        self.cache, self.key, self.reader, self.cfg, self.meta = cache, key, reader, cfg, meta
        self.frames = _Frames()
        self.stream = _Stream()
        self.n_other = 0  # non-image measurements yielded so far
        self._stamps: list[int] = []
        self._problems_before: Counter = Counter()
        self._complete = False
        pipe.vio = _RecordingVio(pipe.vio, self)

    def measurements(self, kinds: Iterable[str]) -> Iterator:
        kinds = list(kinds)
        if set(kinds) != set(CACHED_KINDS):
            self.stream.unsupported = f"{sorted(kinds)}"
        self._problems_before = Counter(self.reader.problems)
        for m in self.reader.measurements(kinds):
            if not isinstance(m, CameraFrame):
                self.stream.add(m)
                self._stamps.append(m.t_ns)
                self.n_other += 1
            yield m
        self._complete = True

    def close(self) -> Path | None:
        """Store the entry (never raises on a cache problem; the run's result is already made)."""
        if not self._complete:
            return None
        if self.stream.unsupported:
            log.info("odometry cache: %s measurements are not cached: no entry written", self.stream.unsupported)
            return None
        delta = Counter(self.reader.problems)
        delta.subtract(self._problems_before)
        problems = [[t, r, int(n)] for (t, r), n in sorted(delta.items()) if n > 0]
        meta = {
            **self.meta,
            "frames": str(len(self.frames)),
            "non_image_measurements": str(self.n_other),
            "non_image_fingerprint": _fingerprint(self.stream.kind, self._stamps),
            "measurement_problems": json.dumps(problems),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        t0 = time.perf_counter()
        try:
            path = self.cache.store(
                self.key, lambda f: write_entry(f, self.reader, self.cfg, self.frames, meta, self.stream)
            )
        except Exception as e:  # noqa: BLE001 - a bug in writing the cache must not cost the run's result
            log.warning("odometry cache: entry not written (%s: %s)", type(e).__name__, e)
            return None
        if path is not None:
            log.info("odometry cache: stored %s (%.1f s)", path, time.perf_counter() - t0)
        return path


class Replay:
    """A warm run: the recorded VIO outputs stand in for the VIO; the log's measurements are
    rebuilt from the entry (no image, IMU or GNSS message is decoded again).

    The rebuilt sequence is checked against the fingerprint recorded with it; anything wrong
    drops the entry and the run falls back to a cold recording.
    """

    hit = True

    def __init__(self, cache: OdomCache, path: Path, meta, arrays, reader, cfg, pipe, cold_meta) -> None:
        self.cache, self.path, self.meta, self.reader, self.cfg = cache, path, meta, reader, cfg
        self.arrays = arrays
        self.t_ns = arrays["t_ns"]
        self.pos = arrays["pos"]
        self.outputs = _outputs_from_arrays(arrays)
        self._pipe = pipe
        self._cold_meta = cold_meta
        self._fallback: Recording | None = None

    def _rebuild(self) -> list:
        others = _stream_from_arrays(self.arrays)
        fp = _fingerprint((_KIND_CODE[type(m)] for m in others), (m.t_ns for m in others))
        if len(others) != int(self.meta.get("non_image_measurements", -1)) or fp != self.meta.get(
            "non_image_fingerprint"
        ):
            raise CacheEntryInvalid("the stored measurements do not match their fingerprint")
        if len(self.pos) and (np.any(np.diff(self.pos) < 0) or self.pos[-1] > len(others)):
            raise CacheEntryInvalid("frame positions out of range")
        return others

    def measurements(self, kinds: Iterable[str]) -> Iterator:
        kinds = list(kinds)
        try:
            if set(kinds) != set(CACHED_KINDS):
                raise CacheEntryInvalid(f"measurement kinds {sorted(kinds)} are not those the cache holds")
            others = self._rebuild()
        except CacheEntryInvalid as e:
            log.warning("odometry cache: %s is unusable (%s): recomputing", self.path.name, e)
            _unlink_quietly(self.path)
            cold_meta, key = self._cold_meta, self._cold_meta["key"]
            self._fallback = Recording(self.cache, key, self.reader, self.cfg, self._pipe, cold_meta)
            yield from self._fallback.measurements(kinds)
            return
        self.cache.touch(self.path)
        self._pipe.vio = _ReplayVio(self.outputs, self.t_ns)
        for t, r, n in json.loads(self.meta.get("measurement_problems", "[]")):
            self.reader.problems[(t, r)] += int(n)
        empty = np.zeros((0, 0), np.uint8)
        pos, t_ns = self.pos, self.t_ns
        j, n_frames = 0, len(pos)
        for i, m in enumerate(others):
            while j < n_frames and pos[j] == i:
                yield CameraFrame(int(t_ns[j]), empty)
                j += 1
            yield m
        while j < n_frames:
            yield CameraFrame(int(t_ns[j]), empty)
            j += 1

    def close(self) -> Path | None:
        return self._fallback.close() if self._fallback is not None else None


def session_for_run(args, cfg, reader, pipe, worker_session=None) -> Recording | Replay | None:
    """The cache session of a ``gvio run`` with the VIO (None: no cache for this run).

    A hit replaces ``pipe.vio`` by the recorded outputs; a miss wraps it to record them.
    ``worker_session``: with ``--vio-worker``, the class that runs the VIO in a worker process
    on a miss (``app.vio_worker.WorkerSession``; passed in, as that module builds on this one).
    """
    if getattr(pipe, "vio", None) is None:
        return None
    worker = worker_session if getattr(args, "vio_worker", False) else None
    if getattr(args, "no_cache", False):
        return worker(Path(reader.path), cfg, reader, pipe, None, None, {}) if worker else None
    cache = OdomCache(getattr(args, "cache_dir", None))
    t0 = time.perf_counter()
    try:
        content = content_hash(list(reader.files), cache)
    except OSError as e:
        log.warning("odometry cache: cannot read %s to hash it (%s): not cached", reader.path, e.strerror or e)
        return None
    key = entry_key(content, cfg, code_version())
    path = cache.entry_path(key)
    meta = {
        "format": str(FORMAT),
        "key": key,
        "source": str(Path(reader.path).resolve()),
        "source_content_blake2b": content,
        "code_version": code_version(),
        "vio_config": json.dumps(vio_config_section(cfg), sort_keys=True),
    }
    if path.exists():
        try:
            entry_meta, arrays = load_entry(path, key)
            replay = Replay(cache, path, entry_meta, arrays, reader, cfg, pipe, meta)
        except CacheEntryInvalid as e:
            log.warning("odometry cache: %s is unusable (%s): recomputing", path.name, e)
            _unlink_quietly(path)
        else:
            log.info("odometry cache: hit %s (%.2f s to open)", path, time.perf_counter() - t0)
            return replay
    log.info("odometry cache: miss for %s (key %s): running the VIO", reader.path, key[:12])
    if worker:
        return worker(Path(reader.path), cfg, reader, pipe, str(cache.root), key, meta)
    return Recording(cache, key, reader, cfg, pipe, meta)


# ---------------------------------------------------------------------------------- the viewer
_viewer_settings: dict[str, Any] = {"no_cache": False, "cache_dir": None, "vio_worker": True}


def configure_viewer(no_cache: bool, cache_dir: str | None, vio_worker: bool = True) -> None:
    """``gvio serve``'s ``--no-cache`` / ``--cache-dir`` / ``--no-vio-worker`` for its replays."""
    _viewer_settings.update(no_cache=bool(no_cache), cache_dir=cache_dir, vio_worker=bool(vio_worker))


def viewer_uses_worker() -> bool:
    return bool(_viewer_settings["vio_worker"])


@dataclass
class ViewerLookup:
    """What the viewer's look-up found for a log: an entry's arrays (a hit), or on a miss the key
    and metadata its VIO worker writes the entry under (``key`` None: not cached), and a note
    for the user (why it missed, when that can be told)."""

    path: Path | None = None
    arrays: dict[str, np.ndarray] | None = None
    cache_dir: str | None = None
    key: str | None = None
    meta: dict[str, str] = field(default_factory=dict)
    note: str = ""


def _memoised_hash(cache: OdomCache, files: list[Path]) -> str | None:
    """The content hash last memoised for this path, whatever its file's stat is now (or the one it
    had before, when this process has hashed it again already and found it changed)."""
    files = [Path(f) for f in files]
    name = str(files[0].resolve()) if len(files) == 1 else str(files[0].resolve().parent)
    if name in _REPLACED_HASHES:
        return _REPLACED_HASHES[name]
    try:
        hit = json.loads((cache.root / "content-hashes.json").read_text()).get(name)
    except (OSError, ValueError, AttributeError):
        return None
    return hit.get("hash") if isinstance(hit, dict) else None


def _stale_entries(cache: OdomCache, source: str, content: str, before: str | None) -> list[Path]:
    """Entries for the file at ``source`` when it had other content (the log changed since): made
    from that path, or from the content this path had when it was last hashed."""
    out = []
    for e in cache.entries():
        m = e.meta or {}
        had = m.get("source_content_blake2b")
        if had in (None, content):
            continue
        if m.get("source") == source or (before is not None and had == before):
            out.append(e.path)
    return out


def lookup_for_viewer(cfg, reader) -> ViewerLookup:
    """The viewer's look-up of a log in the cache: never raises on a cache problem."""
    if _viewer_settings["no_cache"]:
        return ViewerLookup(note="odometry cache off (--no-cache)")
    cache = OdomCache(_viewer_settings["cache_dir"])
    before = _memoised_hash(cache, list(reader.files))
    try:
        content = content_hash(list(reader.files), cache)
    except OSError as e:
        return ViewerLookup(note=f"cannot read {reader.path} to hash it ({e.strerror or e}): not cached")
    key = entry_key(content, cfg, code_version())
    path = cache.entry_path(key)
    source = str(Path(reader.path).resolve())
    meta = {
        "format": str(FORMAT),
        "key": key,
        "source": source,
        "source_content_blake2b": content,
        "code_version": code_version(),
        "vio_config": json.dumps(vio_config_section(cfg), sort_keys=True),
    }
    miss = ViewerLookup(cache_dir=str(cache.root), key=key, meta=meta)
    if path.exists():
        try:
            _, arrays = load_entry(path, key)
        except CacheEntryInvalid as e:
            log.warning("odometry cache: %s is unusable (%s): recomputing", path.name, e)
            _unlink_quietly(path)
            miss.note = f"entry {path.name} was unusable ({e}): recomputed"
            return miss
        except OSError as e:
            miss.note = f"entry {path.name} cannot be read ({e.strerror or e}): recomputed"
            return miss
        cache.touch(path)
        log.info("odometry cache: the viewer replays %s", path)
        return ViewerLookup(path=path, arrays=arrays, cache_dir=str(cache.root), key=key, meta=meta)
    stale = _stale_entries(cache, source, content, before)
    if stale:
        miss.note = (
            f"{Path(reader.path).name} changed since it was cached (entry {stale[0].name} is for its old content)"
        )
        log.warning("odometry cache: %s: running the VIO again", miss.note)
    return miss


class LiveReplay:
    """The viewer's replay with a cached entry: the log is read as usual (images included, for
    the camera panel) and the recorded VIO outputs stand in for the VIO, frame by frame."""

    hit = True

    def __init__(self, path: Path, arrays: dict[str, np.ndarray], reader, pipe) -> None:
        self.path, self.reader, self.arrays = path, reader, arrays
        pipe.vio = _ReplayVio(_outputs_from_arrays(arrays), arrays["t_ns"])

    def measurements(self, kinds: Iterable[str]) -> Iterator:
        return self.reader.measurements(kinds)

    def close(self) -> None:
        return None


def session_for_viewer(cfg, reader, pipe) -> LiveReplay | None:
    """A replay of the cached VIO outputs for the viewer, or None (no entry)."""
    if getattr(pipe, "vio", None) is None:
        return None
    found = lookup_for_viewer(cfg, reader)
    if found.arrays is None:
        return None
    return LiveReplay(found.path, found.arrays, reader, pipe)


# ---------------------------------------------------------------------------------- decoded logs
# A log's non-image measurements and calibration as the reader decodes them, kept beside the
# odometry entries (``<cache>/decoded/<key>.npz``) so that an open of the log in the viewer does
# not decode its MCAP again (2.1 s for the 69,000 messages of a 300 s drive; 0.2 s from here).

#: every measurement kind but the images (the viewer decodes those when it shows them)
DECODED_KINDS = ("imu", "gnss", "odom", "ground_truth")
#: what the decoded measurements depend on: the reader and the types it builds
_DECODED_CODE_GLOBS = (
    ("app", "logio/*.py"),
    ("estimator", "types.py"),
    ("estimator", "geometry.py"),
    ("app", "config.py"),
)
_DECODED_META = "decoded_meta_json"


class DecodedInvalid(CacheEntryInvalid):
    """A decoded log that cannot be used (truncated, corrupt, another key or format)."""


@dataclass
class DecodedLog:
    """A log's non-image measurements (in the reader's log-time order), calibration and the
    reader's counted problems; ``path`` is its file in the cache (None: not kept), ``hit`` whether
    it was read from there, ``note`` the cache's problem for the user ("" when none)."""

    measurements: list
    calibration: Any
    problems: Counter
    path: Path | None = None
    hit: bool = False
    note: str = ""


def decoded_code_version() -> str:
    """Hash of the sources and libraries the decoded measurements depend on."""
    import gvio

    h = hashlib.blake2b(digest_size=16)
    h.update(f"decoded format {DECODED_FORMAT}; gvio {gvio.__version__}".encode())
    here = Path(__file__).resolve().parent
    roots = {"app": here, "estimator": Path(__import__("gvio.estimator").estimator.__file__).resolve().parent}
    for root, pattern in _DECODED_CODE_GLOBS:
        for f in sorted(roots[root].glob(pattern)):
            h.update(f"{root}/{f.relative_to(roots[root])}\0".encode())
            h.update(f.read_bytes())
    for dist in ("numpy", "mcap", "mcap-ros2-support", "rosbags"):
        h.update(f"{dist}={_dist_version(dist)};".encode())
    return h.hexdigest()


def _settings_json(x) -> Any:
    if hasattr(x, "model_dump"):
        return x.model_dump(mode="json")
    return {k: _settings_json(v) for k, v in vars(x).items()} if hasattr(x, "__dict__") else x


def decoded_key(content: str, reader) -> str:
    """BLAKE2b(log content, the reader's topics and settings, the reader's code)."""
    st = reader.settings
    settings = {
        "topics": _settings_json(reader.configured_topics),
        "frames": _settings_json(st.frames),
        "calibration_defaults": _settings_json(st.calibration_defaults),
        "find_topics_by_type": bool(st.find_topics_by_type),
    }
    h = hashlib.blake2b(digest_size=16)
    h.update(content.encode() + b"\0")
    h.update(json.dumps(settings, sort_keys=True).encode() + b"\0")
    h.update(decoded_code_version().encode())
    return h.hexdigest()


def _calibration_to_json(c) -> dict:
    cam = c.camera
    return {
        "T_body_camera": np.asarray(c.T_body_camera, float).tolist(),
        "p_body_gnss_m": np.asarray(c.p_body_gnss_m, float).tolist(),
        "camera": None
        if cam is None
        else {
            "width_px": int(cam.width_px),
            "height_px": int(cam.height_px),
            "fx_px": float(cam.fx_px),
            "fy_px": float(cam.fy_px),
            "cx_px": float(cam.cx_px),
            "cy_px": float(cam.cy_px),
            "distortion_model": cam.distortion_model,
            "distortion": [float(x) for x in cam.distortion],
        },
        "imu_noise": {k: float(getattr(c.imu_noise, k)) for k in c.imu_noise.__dataclass_fields__},
        "imu_rate_hz": None if c.imu_rate_hz is None else float(c.imu_rate_hz),
        "gravity_mps2": float(c.gravity_mps2),
    }


def _calibration_from_json(d: dict):
    from gvio.estimator.types import Calibration, CameraIntrinsics, ImuNoise

    cam = d["camera"]
    return Calibration(
        T_body_camera=np.array(d["T_body_camera"], float),
        p_body_gnss_m=np.array(d["p_body_gnss_m"], float),
        camera=None if cam is None else CameraIntrinsics(**{**cam, "distortion": tuple(cam["distortion"])}),
        imu_noise=ImuNoise(**d["imu_noise"]),
        imu_rate_hz=d["imu_rate_hz"],
        gravity_mps2=d["gravity_mps2"],
    )


def _decoded_arrays(measurements: list, calibration, problems: Counter, meta: dict) -> dict[str, np.ndarray]:
    stream = _Stream()
    odom: list[OdometrySample] = []
    kind: list[int] = []
    for m in measurements:
        if isinstance(m, OdometrySample):
            odom.append(m)
            kind.append(_KIND_CODE[OdometrySample])
            continue
        stream.add(m)
        if stream.unsupported is not None:
            raise ValueError(f"a decoded log holds no {stream.unsupported}")
        kind.append(stream.kind[-1])
    arrays = {**stream.to_arrays(), **_odometry_arrays(odom)}
    arrays["m_kind"] = np.asarray(kind, np.int8)
    text = {
        **meta,
        "measurements": len(measurements),
        "calibration": _calibration_to_json(calibration),
        "problems": [[topic, reason, n] for (topic, reason), n in problems.items()],
    }
    arrays[_DECODED_META] = np.array(json.dumps(text, sort_keys=True))
    return arrays


def load_decoded(path: Path, key: str) -> DecodedLog:
    """The decoded log at ``path`` for ``key``; DecodedInvalid when it cannot be used (the
    archive's CRC-32s catch a changed byte, a missing end a truncated file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop(_DECODED_META)))
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise DecodedInvalid(f"unreadable ({type(e).__name__}: {str(e)[:100]})") from None
    except Exception as e:  # noqa: BLE001 - zipfile.BadZipFile and friends: a damaged file
        raise DecodedInvalid(f"unreadable ({type(e).__name__}: {str(e)[:100]})") from None
    if meta.get("key") != key or meta.get("format") != DECODED_FORMAT:
        raise DecodedInvalid(f"it is for key {meta.get('key')} format {meta.get('format')}")
    try:
        measurements = _stream_from_arrays(arrays)
        calibration = _calibration_from_json(meta["calibration"])
        problems = Counter({(str(t), str(r)): int(n) for t, r, n in meta["problems"]})
    except CacheEntryInvalid as e:
        raise DecodedInvalid(str(e)) from None
    except (KeyError, TypeError, ValueError) as e:
        raise DecodedInvalid(f"inconsistent ({type(e).__name__}: {str(e)[:100]})") from None
    if len(measurements) != meta.get("measurements"):
        raise DecodedInvalid(f"{len(measurements)} measurements, its record says {meta.get('measurements')}")
    return DecodedLog(measurements, calibration, problems, path, hit=True)


def decoded_log(reader, cache_dir: str | Path | None = None, no_cache: bool | None = None) -> DecodedLog:
    """The log's non-image measurements and calibration: from the cache when it holds them for
    this log's content, the reader's settings and code, else decoded (and kept there). A cache
    problem (unreadable, read-only or full folder, a damaged file) costs the speed-up, never the
    result. By default ``gvio serve``'s cache settings."""
    if no_cache if no_cache is not None else _viewer_settings["no_cache"]:
        return _decode(reader)
    cache = OdomCache(cache_dir if cache_dir is not None else _viewer_settings["cache_dir"])
    try:
        content = content_hash(list(reader.files), cache)
    except OSError as e:
        out = _decode(reader)
        out.note = f"cannot read {reader.path} to hash it ({e.strerror or e}): decoded log not kept"
        return out
    key = decoded_key(content, reader)
    path = cache.decoded_dir / f"{key}.npz"
    note = ""
    if path.exists():
        try:
            hit = load_decoded(path, key)
        except DecodedInvalid as e:
            log.warning("odometry cache: decoded log %s is unusable (%s): decoding the log again", path.name, e)
            _unlink_quietly(path)
            note = f"decoded log {path.name} was unusable ({e}): decoded again"
        else:
            cache.touch(path)
            return hit
    out = _decode(reader)
    meta = {"format": DECODED_FORMAT, "key": key, "source": str(Path(reader.path).resolve()), "content": content}
    arrays = _decoded_arrays(out.measurements, out.calibration, out.problems, meta)
    out.path = cache.store_at(path, lambda f: np.savez(f, **arrays))
    out.note = note or (cache.warning or "").replace("the result is computed but not cached", "decoded log not kept")
    return out


def _decode(reader) -> DecodedLog:
    calibration = reader.calibration
    measurements = list(reader.measurements(kinds=DECODED_KINDS))
    return DecodedLog(measurements, calibration, Counter(reader.problems))
