"""Trajectory text for the viewer's exports, from pose arrays.

TUM, GeoJSON and KML come from the project's writers in ``app.export``; the viewer's CSV
(ENU, quaternion, WGS84 and per-pose columns such as the fusion mode) is written here.
A trajectory is ``t_ns`` (N,), ``p_enu_m`` (N, 3) and optionally ``wxyz`` (N, 4).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gvio.app import export as E

FORMATS = {
    "tum": ("txt", "text/plain"),
    "csv": ("csv", "text/csv"),
    "geojson": ("geojson", "application/geo+json"),
    "kml": ("kml", "application/vnd.google-earth.kml+xml"),
}


def _wxyz_or_identity(wxyz: np.ndarray | None, n: int) -> np.ndarray:
    if wxyz is None:
        q = np.zeros((n, 4))
        q[:, 0] = 1.0
        return q
    return np.asarray(wxyz, dtype=float).reshape(-1, 4)


def poses_from_arrays(t_ns: np.ndarray, p: np.ndarray, wxyz: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
    """[(t_ns, T)] from arrays (orientation identity when ``wxyz`` is None)."""
    q = _wxyz_or_identity(wxyz, len(t_ns))
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix() if len(q) else np.zeros((0, 3, 3))
    T = np.zeros((len(t_ns), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(p, float).reshape(-1, 3)
    T[:, 3, 3] = 1.0
    return [(int(t), T[i]) for i, t in enumerate(t_ns)]


def to_tum(t_ns: np.ndarray, p_enu_m: np.ndarray, wxyz: np.ndarray | None = None) -> str:
    """TUM ``t x y z qx qy qz qw`` (``app.export.tum_lines_arrays``: exact nanosecond times)."""
    q = _wxyz_or_identity(wxyz, len(t_ns))
    lines = E.tum_lines_arrays(t_ns, p_enu_m, q[:, [1, 2, 3, 0]])
    return "\n".join(lines) + ("\n" if lines else "")


def to_csv(
    t_ns: np.ndarray,
    p_enu_m: np.ndarray,
    wxyz: np.ndarray | None = None,
    origin_lla: tuple[float, float, float] | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> str:
    """CSV with a header: t_ns, t (s), east/north/up (m), qw..qz, lat/lon/alt, then extra columns."""
    t = np.asarray(t_ns, dtype=np.int64)
    p = np.asarray(p_enu_m, float).reshape(-1, 3)
    q = _wxyz_or_identity(wxyz, len(t))
    cols = ["t_ns", "t", "east_m", "north_m", "up_m", "qw", "qx", "qy", "qz"]
    sec, nsec = np.divmod(t, 1_000_000_000)
    columns = [t.tolist(), sec.tolist(), nsec.tolist(), *p.T.tolist(), *q.T.tolist()]
    fmt = "%d,%d.%09d,%.6f,%.6f,%.6f,%.9f,%.9f,%.9f,%.9f"
    if origin_lla is not None:
        cols += ["lat_deg", "lon_deg", "alt_m"]
        columns += E.enu_to_lla(p, origin_lla).T.tolist()
        fmt += ",%.9f,%.9f,%.4f"
    for name, v in (extra or {}).items():
        cols.append(name)
        columns.append([_cell(x) for x in np.asarray(v).tolist()])
        fmt += ",%s"
    lines = [",".join(cols)] + [fmt % row for row in zip(*columns)]
    return "\n".join(lines) + "\n"


def _cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{float(v):.6g}"
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if ("," in s or '"' in s or "\n" in s) else s


def to_geojson(
    name: str,
    t_ns: np.ndarray,
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    extra: dict[str, np.ndarray] | None = None,
) -> str:
    return E.geojson_text(name, t_ns, p_enu_m, origin_lla, points=points, properties=extra)


def to_kml(
    name: str,
    t_ns: np.ndarray,
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    extra: dict[str, np.ndarray] | None = None,
) -> str:
    return E.kml_text(name, t_ns, p_enu_m, origin_lla, points=points, properties=extra)
