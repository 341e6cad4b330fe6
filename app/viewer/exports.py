"""The trajectories the viewer can export, by name, in TUM, CSV, GeoJSON or KML.

Both the GUI's download button and ``GET /api/trajectories/{name}?format=...`` call
``export_trajectory``; names and formats are checked here (unknown ones raise ``ExportError``).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gvio.app.errors import UserError
from gvio.app.viewer import export_formats as F
from gvio.app.viewer.state import MODE_CODES

#: name -> description (the API lists these)
TRAJECTORIES: dict[str, str] = {
    "global": "causal global trajectory (ENU), as published while replaying, with its mode",
    "global_smoothed": "global trajectory re-smoothed over everything so far (ENU)",
    "local": "local odometry/VIO trajectory in its own frame (geodetic formats: through each segment's alignment)",
    "ground_truth": "ground truth of the log (ENU)",
    "gnss": "GNSS fixes as received (ENU), with the gate's decision, and each later revision of one as its own row",
    "refused": "global trajectory of the last 're-fuse from start' (ENU)",
}
FORMATS = tuple(F.FORMATS)


class ExportError(UserError):
    """Unknown trajectory or format, or nothing to export yet."""

    def __init__(self, message: str, status: int = 404) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class TrajectoryArrays:
    t_ns: np.ndarray
    p_enu_m: np.ndarray  # or odom-frame positions for "local" in TUM/CSV
    wxyz: np.ndarray | None
    extra: dict[str, np.ndarray]
    points: bool = False  # export as points (GNSS) rather than a line


def _wxyz_of(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) quaternions w, x, y, z (vectorised)."""
    if len(R) == 0:
        return np.zeros((0, 4))
    q = Rotation.from_matrix(R).as_quat()
    return q[:, [3, 0, 1, 2]]


def _R_of(wxyz: np.ndarray) -> np.ndarray:
    if len(wxyz) == 0:
        return np.zeros((0, 3, 3))
    return Rotation.from_quat(np.asarray(wxyz)[:, [1, 2, 3, 0]]).as_matrix()


def trajectory_arrays(session, name: str, geodetic: bool = False) -> TrajectoryArrays:
    """Copy of the named trajectory's arrays from the session (thread-safe)."""
    st = session.state
    if name not in TRAJECTORIES:
        raise ExportError(f"unknown trajectory {name!r}; one of: {', '.join(TRAJECTORIES)}")
    if name == "global":
        with st.lock:
            t, p, q, tag = st.results.global_poses.view()
        return TrajectoryArrays(t, p, q, {"mode": np.array([MODE_CODES[i].value for i in tag])})
    if name == "local":
        with st.lock:
            t, p, q, seg = st.results.local_poses.view()
            aligns = dict(st.results.seg_T_enu_odom)
        if geodetic:
            p = p.copy()
            q = q.copy()
            keep = np.zeros(len(t), dtype=bool)
            for s, T in aligns.items():
                sel = seg == s
                keep |= sel
                p[sel] = (T[:3, :3] @ p[sel].T).T + T[:3, 3]
                q[sel] = _wxyz_of(T[:3, :3] @ _R_of(q[sel]))
            t, p, q, seg = t[keep], p[keep], q[keep], seg[keep]
        return TrajectoryArrays(t, p, q, {"segment_id": seg})
    if name == "ground_truth":
        gt = session.data.ground_truth
        return TrajectoryArrays(gt.t_ns.copy(), gt.p_enu_m.copy(), gt.wxyz.copy(), {})
    if name == "gnss":
        with st.lock:
            recs = list(st.results.gnss)
        t = np.array([r.t_ns for r in recs], dtype=np.int64)
        p = np.array([r.p_enu_m for r in recs]).reshape(-1, 3)
        extra = {
            "accepted": np.array([r.accepted for r in recs], dtype=bool),
            "cut": np.array([r.cut for r in recs], dtype=bool),
            "sigma_e_m": np.array([np.sqrt(max(r.cov_enu_m2[0, 0], 0.0)) for r in recs]),
            "sigma_n_m": np.array([np.sqrt(max(r.cov_enu_m2[1, 1], 0.0)) for r in recs]),
            "sigma_u_m": np.array([np.sqrt(max(r.cov_enu_m2[2, 2], 0.0)) for r in recs]),
            "sigma_rms_m": np.array([r.sigma_rms_m for r in recs]),
            "chi2_stat": np.array([r.chi2_stat for r in recs]),
            "chi2_threshold": np.array([r.chi2_threshold for r in recs]),
            "reason": np.array([r.reason for r in recs], dtype=object),
            # a row that revises an earlier fix's decision names that fix's stamp (-1: a decision)
            "revises_t_ns": np.array([-1 if r.revises_t_ns is None else r.revises_t_ns for r in recs], dtype=np.int64),
        }
        return TrajectoryArrays(t, p, None, extra, points=True)
    if name == "global_smoothed":
        poses = session.engine.smoothed_trajectory()
    else:  # refused
        poses = list(session.refused_trajectory)
    t = np.array([x[0] for x in poses], dtype=np.int64)
    T = np.array([x[1] for x in poses]).reshape(-1, 4, 4)
    return TrajectoryArrays(t, T[:, :3, 3].copy(), _wxyz_of(T[:, :3, :3]), {})


_CACHE: OrderedDict[tuple, tuple[str, bytes, str]] = OrderedDict()
_CACHE_LOCK = threading.Lock()
_CACHE_SIZE = 16


def _version(session, name: str) -> tuple:
    """What an export of ``name`` depends on; equal versions give equal files."""
    st = session.state
    with st.lock:
        res = st.results
        if name == "ground_truth":
            return ()
        if name == "global":
            return (res.generation, res.global_poses.n)
        if name == "local":
            return (res.generation, res.local_poses.n, len(res.seg_T_enu_odom))
        if name == "gnss":
            return (res.generation, len(res.gnss))
        if name == "refused":
            return (st.refuse_serial,)
        return (res.generation, res.processed_t_ns)  # global_smoothed changes with every measurement


def export_trajectory(session, name: str, fmt: str) -> tuple[str, bytes, str]:
    """(file name, content, media type) of trajectory ``name`` in format ``fmt`` (cached while
    the trajectory has not changed)."""
    fmt = (fmt or "").lower()
    if fmt not in F.FORMATS:
        raise ExportError(f"unknown format {fmt!r}; one of: {', '.join(F.FORMATS)}", status=400)
    if name not in TRAJECTORIES:
        raise ExportError(f"unknown trajectory {name!r}; one of: {', '.join(TRAJECTORIES)}")
    key = (session.data.serial, name, fmt) + _version(session, name)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    out = _export(session, name, fmt)
    with _CACHE_LOCK:
        _CACHE[key] = out
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return out


def _export(session, name: str, fmt: str) -> tuple[str, bytes, str]:
    geodetic = fmt in ("geojson", "kml")
    arr = trajectory_arrays(session, name, geodetic=geodetic)
    if len(arr.t_ns) == 0:
        raise ExportError(f"trajectory {name!r} is empty so far (play the replay first)", status=409)
    origin = session.data.enu_origin_lla
    if geodetic and origin is None:
        raise ExportError(f"{fmt}: the log has no ENU origin (no GNSS and no origin metadata)", status=409)
    log_stem = session.data.info.name.rsplit(".", 1)[0]
    ext, media = F.FORMATS[fmt]
    fname = f"{log_stem}_{name}.{ext}"
    title = f"{log_stem} {name}"
    if fmt == "tum":
        text = F.to_tum(arr.t_ns, arr.p_enu_m, arr.wxyz)
    elif fmt == "csv":
        text = F.to_csv(arr.t_ns, arr.p_enu_m, arr.wxyz, origin if name != "local" else None, arr.extra)
    elif fmt == "geojson":
        text = F.to_geojson(title, arr.t_ns, arr.p_enu_m, origin, points=arr.points, extra=arr.extra)
    else:
        text = F.to_kml(title, arr.t_ns, arr.p_enu_m, origin, points=arr.points, extra=arr.extra)
    return fname, text.encode(), media
