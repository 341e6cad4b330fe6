"""Whole runs the viewer computed, kept next to the odometry cache so the next open of the same log
with the same configuration shows any time at once (a seek is a prefix of the stored run).

A stored run is a ``ComputedRun`` (every result with the measurement it came after, and the change
logs of the results' values), the local
odometry (for a re-fuse) and the smoothed trajectory (for its export), in an ``.npz`` file without
pickled objects (numbers as arrays, text as JSON), written to a temporary file and renamed.
The key is ``BLAKE2b(log content, effective configuration, code)``: the log's content hash (the
odometry cache's memoised one), the whole effective configuration (global fusion included) and
the sources the results depend on. Only a run with the open's thresholds and no outage is stored;
a change re-runs the estimator as usual. The folder keeps the ``MAX_RUNS`` most recently used.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from gvio.app import odom_cache
from gvio.app.viewer.state import ComputedRun, GnssRecord, PoseBuffer, RunResults
from gvio.estimator.types import FusionMode, ModeChange, OdometrySample

log = logging.getLogger(__name__)

FORMAT = 2
MAX_RUNS = 20
_MODES = list(FusionMode)


def runs_dir(cache_dir: str | Path | None = None, no_cache: bool | None = None) -> Path | None:
    """The folder of stored runs (None with ``--no-cache``); by default ``gvio serve``'s settings."""
    settings = odom_cache._viewer_settings
    if settings["no_cache"] if no_cache is None else no_cache:
        return None
    return odom_cache.cache_root(cache_dir if cache_dir is not None else settings["cache_dir"]) / "viewer-runs"


def code_version() -> str:
    """The sources a viewer run depends on (the estimator, the log reader, the replay) and the VIO's."""
    import gvio

    root = Path(gvio.__file__).resolve().parent
    h = hashlib.blake2b(digest_size=16)
    h.update(odom_cache.code_version().encode())
    files = sorted((root / "estimator").rglob("*.py")) + sorted((root / "logio").glob("*.py"))
    files += [root / "viewer" / n for n in ("replay.py", "state.py", "runstore.py", "run_entry.py")]
    files += [root / n for n in ("odom_cache.py", "vio_worker.py", "config.py", "odometry_sources.py")]
    for f in files:
        if f.exists():
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    h.update(str(FORMAT).encode())
    return h.hexdigest()


def run_key(files: list[Path], config_json: str, cache_dir: str | Path | None = None) -> str | None:
    """The stored run's key for a log and an effective configuration (None: the log cannot be hashed)."""
    cache = odom_cache.OdomCache(cache_dir if cache_dir is not None else odom_cache._viewer_settings["cache_dir"])
    try:
        content = odom_cache.content_hash(list(files), cache)
    except OSError:
        return None
    h = hashlib.blake2b(digest_size=16)
    for part in (content, config_json, code_version()):
        h.update(part.encode() + b"\0")
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------- save
def _poses(prefix: str, b: PoseBuffer, out: dict) -> None:
    out[f"{prefix}_t_ns"], out[f"{prefix}_p"], out[f"{prefix}_wxyz"], out[f"{prefix}_tag"] = b.view()


def _ragged(arrays: list[np.ndarray], width: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(a) for a in arrays]).astype(np.int64)
    flat = np.concatenate(arrays) if arrays else np.zeros((0, *width))
    return np.asarray(flat, float).reshape(-1, *width), offsets


def _unragged(flat: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    return [flat[offsets[i] : offsets[i + 1]].copy() for i in range(len(offsets) - 1)]


def _save_changes(comp: ComputedRun, a: dict, text: dict) -> None:
    """The change logs of ``comp``: when each changed (``chk_<name>``) and the values as arrays or JSON."""
    ch = comp.changes
    for name, c in ch.items():
        a[f"chk_{name}"] = np.array(c.k, np.int64)
    a["ch_mode"] = np.array([_MODES.index(FusionMode(v)) for v in ch["mode"].values], np.int64)
    a["ch_vio_collapses"] = np.array(ch["vio_collapses"].values, np.int64)
    a["ch_image_t_ns"] = np.array([t for t, _ in ch["image"].values], np.int64)  # images are decoded when shown
    text["ch_last_reason"] = list(ch["last_reason"].values)
    text["ch_vio_status"] = list(ch["vio_status"].values)
    text["ch_gnss_calibration"] = list(ch["gnss_calibration"].values)
    a["ch_tracks"], a["ch_tracks_off"] = _ragged(
        [np.asarray(v, float).reshape(-1, 2) for v in ch["tracks_px"].values], (2,)
    )
    segs = ch["seg_T_enu_odom"].values
    a["ch_seg_ids"] = np.array([i for d in segs for i in d], np.int64)
    a["ch_seg_T"], a["ch_seg_off"] = _ragged(
        [np.array(list(d.values()), float).reshape(-1, 4, 4) for d in segs], (4, 4)
    )


def _load_changes(comp: ComputedRun, a: dict, text: dict) -> None:
    values = {
        "mode": [_MODES[int(m)] for m in a["ch_mode"]],
        "vio_collapses": [int(x) for x in a["ch_vio_collapses"]],
        "image": [(int(t), None) for t in a["ch_image_t_ns"]],
        "last_reason": text["ch_last_reason"],
        "vio_status": text["ch_vio_status"],
        "gnss_calibration": text["ch_gnss_calibration"],
        "tracks_px": _unragged(a["ch_tracks"], a["ch_tracks_off"]),
        "seg_T_enu_odom": [
            dict(zip((int(i) for i in ids), Ts))
            for ids, Ts in zip(_unragged(a["ch_seg_ids"], a["ch_seg_off"]), _unragged(a["ch_seg_T"], a["ch_seg_off"]))
        ],
    }
    for name, c in comp.changes.items():
        c.k = [int(k) for k in a[f"chk_{name}"]]
        c.values = values[name]
        if len(c.k) != len(c.values):
            raise ValueError(f"change log {name}: {len(c.k)} stamps, {len(c.values)} values")


def save(path: Path, comp: ComputedRun, local: list[OdometrySample], smoothed: list) -> None:
    """Write ``comp`` (finished), the local odometry and the smoothed trajectory to ``path``."""
    r = comp.results
    a: dict[str, np.ndarray] = {}
    _poses("global", r.global_poses, a)
    _poses("local", r.local_poses, a)
    g = r.gnss
    a["gnss_t_ns"] = np.array([x.t_ns for x in g], np.int64)
    a["gnss_p"] = np.array([x.p_enu_m for x in g], float).reshape(-1, 3)
    a["gnss_cov"] = np.array([x.cov_enu_m2 for x in g], float).reshape(-1, 3, 3)
    a["gnss_flags"] = np.array([[x.accepted, x.cut, x.revises_t_ns is not None] for x in g], bool).reshape(-1, 3)
    a["gnss_stats"] = np.array([[x.sigma_rms_m, x.chi2_stat, x.chi2_threshold] for x in g], float).reshape(-1, 3)
    a["gnss_revises"] = np.array([x.revises_t_ns or 0 for x in g], np.int64)
    a["gnss_counts"] = np.array(comp.gnss_counts, np.int64).reshape(-1, 3)
    a["modes"] = np.array([[m.t_ns, _MODES.index(FusionMode(m.mode)), m.phi, m.psi] for m in r.mode_changes], np.int64)
    a["err_t_ns"] = np.array(r.err_t_ns, np.int64)
    a["err_global_m"] = np.array(r.err_global_m, float)
    a["err_dist_m"] = np.array(r.err_dist_m, float)
    a["sq_err_cum"] = np.array(comp.sq_err_cum, float)
    a["t_ns"] = comp.t_ns.copy()
    for name in KS:
        a[name] = np.array(getattr(comp, name), np.int64)
    text: dict = {
        "format": FORMAT,
        "gnss_reasons": [x.reason for x in g],
        "mode_reasons": [m.reason for m in r.mode_changes],
    }
    _save_changes(comp, a, text)
    a["local_t_ns"] = np.array([o.t_ns for o in local], np.int64)
    a["local_T"] = np.array([o.T_odom_body for o in local], float).reshape(-1, 4, 4)
    a["local_fortran"] = np.array([odom_cache._fortran(np.asarray(o.T_odom_body)) for o in local], bool)
    a["local_seg"] = np.array([o.segment_id for o in local], np.int64)
    a["local_failed"] = np.array([o.failed for o in local], bool)
    has_cov = [o.cov_pose is not None for o in local]
    a["local_cov_fortran"] = np.array([odom_cache._fortran(o.cov_pose) for o in local], bool)
    a["local_cov"] = np.array([o.cov_pose if o.cov_pose is not None else np.zeros((6, 6)) for o in local], float)
    a["local_cov"] = a["local_cov"].reshape(-1, 6, 6)
    a["local_has_cov"] = np.array(has_cov, bool)
    has_v = [o.v_odom_mps is not None for o in local]
    a["local_v"] = np.array([o.v_odom_mps if o.v_odom_mps is not None else np.zeros(3) for o in local], float)
    a["local_v"] = a["local_v"].reshape(-1, 3)
    a["local_has_v"] = np.array(has_v, bool)
    a["smoothed_t_ns"] = np.array([t for t, _ in smoothed], np.int64)
    a["smoothed_T"] = np.array([T for _, T in smoothed], float).reshape(-1, 4, 4)
    plain = json.dumps(text, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    a["text"] = np.frombuffer(plain.encode(), np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **a)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        odom_cache._unlink_quietly(tmp)
        raise
    _evict(path.parent, keep=path)


#: the per-result measurement counts of a ``ComputedRun``
KS = ("k_global", "k_local", "k_gnss", "k_modes", "k_err")


def _evict(folder: Path, keep: Path) -> None:
    runs = sorted(folder.glob("*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
    for p in runs[MAX_RUNS:]:
        if p != keep:
            odom_cache._unlink_quietly(p)


# ---------------------------------------------------------------------------------------------- load
def _buffer(a, prefix: str) -> PoseBuffer:
    return PoseBuffer.from_arrays(a[f"{prefix}_t_ns"], a[f"{prefix}_p"], a[f"{prefix}_wxyz"], a[f"{prefix}_tag"])


def load(path: Path, comp: ComputedRun) -> tuple[list[OdometrySample], list]:
    """Fill the empty ``comp`` from ``path``; returns (local odometry, smoothed trajectory).
    Raises ``ValueError`` / ``OSError`` / ``KeyError`` on a file that is not a whole stored run."""
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    text = json.loads(a["text"].tobytes().decode())
    if text.get("format") != FORMAT:
        raise ValueError(f"format {text.get('format')} (expected {FORMAT})")
    r = RunResults(generation=0)
    r.global_poses, r.local_poses = _buffer(a, "global"), _buffer(a, "local")
    flags, stats = a["gnss_flags"], a["gnss_stats"]
    r.gnss = [
        GnssRecord(
            int(a["gnss_t_ns"][i]),
            a["gnss_p"][i].copy(),
            a["gnss_cov"][i].copy(),
            bool(flags[i, 0]),
            bool(flags[i, 1]),
            float(stats[i, 0]),
            float(stats[i, 1]),
            float(stats[i, 2]),
            text["gnss_reasons"][i],
            revises_t_ns=int(a["gnss_revises"][i]) if flags[i, 2] else None,
        )
        for i in range(len(a["gnss_t_ns"]))
    ]
    r.mode_changes = [
        ModeChange(int(t), _MODES[int(m)], int(phi), int(psi), text["mode_reasons"][i])
        for i, (t, m, phi, psi) in enumerate(a["modes"])
    ]
    r.err_t_ns = a["err_t_ns"].tolist()
    r.err_global_m = a["err_global_m"].tolist()
    r.err_dist_m = a["err_dist_m"].tolist()
    t = a["t_ns"]
    comp._t, comp.n = t.copy(), len(t)
    for name in KS:
        setattr(comp, name, a[name].tolist())
    comp.gnss_counts = [tuple(c) for c in a["gnss_counts"].tolist()]
    comp.sq_err_cum = a["sq_err_cum"].tolist()
    sizes = {"k_global": r.global_poses.n, "k_local": r.local_poses.n, "k_gnss": len(r.gnss)}
    sizes.update(k_modes=len(r.mode_changes), k_err=len(r.err_t_ns))
    for name, n in sizes.items():
        if len(getattr(comp, name)) != n:
            raise ValueError(f"{name}: {len(getattr(comp, name))} counts for {n} results")
    if len(comp.gnss_counts) != len(r.gnss) or len(comp.sq_err_cum) != len(r.err_t_ns):
        raise ValueError("counters and results differ in number")
    _load_changes(comp, a, text)
    comp.results = r
    comp.errors_done = r.global_poses.n
    comp.finished = True
    if comp.n:  # the results' own values: those after the last measurement
        last = comp.prefix(comp.n, 0, int(t[0]))
        for name in ("sq_err_sum", "sq_err_n", "fixes_received", "fixes_accepted", "fixes_cut", "vio_collapses"):
            setattr(r, name, getattr(last, name))
        r.mode, r.last_reason, r.processed_t_ns = last.mode, last.last_reason, last.processed_t_ns
        r.seg_T_enu_odom, r.gnss_calibration, r.vio_status = last.seg_T_enu_odom, last.gnss_calibration, last.vio_status
        r.image_t_ns, r.tracks_px = last.image_t_ns, last.tracks_px
    local = [
        OdometrySample(
            int(a["local_t_ns"][i]),
            odom_cache._layout(a["local_T"][i].copy(), bool(a["local_fortran"][i])),
            int(a["local_seg"][i]),
            odom_cache._layout(a["local_cov"][i], bool(a["local_cov_fortran"][i])) if a["local_has_cov"][i] else None,
            a["local_v"][i].copy() if a["local_has_v"][i] else None,
            bool(a["local_failed"][i]),
        )
        for i in range(len(a["local_t_ns"]))
    ]
    smoothed = [(int(t), T.copy()) for t, T in zip(a["smoothed_t_ns"], a["smoothed_T"])]
    return local, smoothed
