"""Trajectory and GNSS writers: TUM, CSV (ENU and WGS84). Deterministic text (fixed precision).

``T`` arguments are 4x4 ``T_enu_body``; times are ``t_ns`` written as seconds of log time.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pymap3d

from gvio.estimator.geometry import quat_xyzw_from_R
from gvio.estimator.types import GlobalPose, GnssDecision, ModeChange


def _t(t_ns: int) -> str:
    return f"{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def tum_lines(poses: Iterable[tuple[int, np.ndarray]]) -> list[str]:
    """TUM rows ``t x y z qx qy qz qw``."""
    out = []
    for t_ns, T in poses:
        q = quat_xyzw_from_R(T[:3, :3])
        x, y, z = T[:3, 3]
        out.append(f"{_t(t_ns)} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    return out


def write_tum(path: str | Path, poses: Iterable[tuple[int, np.ndarray]]) -> None:
    """Write a TUM trajectory file."""
    lines = tum_lines(poses)
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def position_cov_enu(pose: GlobalPose) -> np.ndarray | None:
    """3x3 ENU position covariance (m^2) from a GlobalPose's tangent covariance (rot, trans; body)."""
    if pose.cov_tangent is None:
        return None
    R = pose.T_enu_body[:3, :3]
    return R @ np.asarray(pose.cov_tangent)[3:, 3:] @ R.T


LLA_HEADER = "t,lat_deg,lon_deg,alt_m,cov_ee_m2,cov_en_m2,cov_eu_m2,cov_nn_m2,cov_nu_m2,cov_uu_m2"


def lla_lines(
    poses: Sequence[tuple[int, np.ndarray]],
    covs: Sequence[np.ndarray | None] | None,
    origin_lla: tuple[float, float, float],
) -> list[str]:
    """WGS84 rows with the ENU position covariance (empty fields when unknown)."""
    if not poses:
        return [LLA_HEADER]
    P = np.array([T[:3, 3] for _, T in poses])
    lat, lon, alt = pymap3d.enu2geodetic(P[:, 0], P[:, 1], P[:, 2], *origin_lla)
    lat, lon, alt = np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)
    rows = [LLA_HEADER]
    for i, (t_ns, _) in enumerate(poses):
        c = covs[i] if covs is not None else None
        cs = (
            ",".join(f"{c[a, b]:.6g}" for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
            if c is not None
            else ",,,,,"
        )
        rows.append(f"{_t(t_ns)},{lat[i]:.9f},{lon[i]:.9f},{alt[i]:.4f},{cs}")
    return rows


def write_lla_csv(
    path: str | Path,
    poses: Sequence[tuple[int, np.ndarray]],
    covs: Sequence[np.ndarray | None] | None,
    origin_lla: tuple[float, float, float],
) -> None:
    """Write ``t,lat_deg,lon_deg,alt_m`` plus the position covariance."""
    Path(path).write_text("\n".join(lla_lines(poses, covs, origin_lla)) + "\n")


GNSS_HEADER = "t,e_m,n_m,u_m,sigma_rms_m,chi2_stat,chi2_threshold,accepted,reason,revises_t"


def write_gnss_csv(path: str | Path, decisions: Iterable[GnssDecision]) -> None:
    """The decision history: a row per fix (ENU position, sigma_RMS, chi-square statistic,
    decision, reason) and a row per later revision of one, in the order they were made.

    A revision's row has ``t`` = when it was made and ``revises_t`` = the stamp of the fix it
    revises (empty on a fix's own row). The ``accepted`` column sums to the fixes finally fused.
    """
    rows = [GNSS_HEADER]
    for d in decisions:
        e, n, u = (f"{v:.4f}" if np.isfinite(v) else "" for v in d.p_enu_m)
        f = lambda v: f"{v:.4f}" if np.isfinite(v) else ""  # noqa: E731
        reason = d.reason.replace('"', "'")
        revises = _t(d.revises_t_ns) if d.revises_t_ns is not None else ""
        rows.append(
            f"{_t(d.t_ns)},{e},{n},{u},{f(d.sigma_rms_m)},{f(d.chi2_stat)},{f(d.chi2_threshold)},{int(d.accepted)},"
            f'"{reason}",{revises}'
        )
    Path(path).write_text("\n".join(rows) + "\n")


def write_modes_csv(path: str | Path, changes: Iterable[ModeChange]) -> None:
    """``t,mode,phi,psi,reason`` at each mode change."""
    rows = ["t,mode,phi,psi,reason"]
    for c in changes:
        reason = c.reason.replace('"', "'")
        rows.append(f'{_t(c.t_ns)},{c.mode.value},{c.phi},{c.psi},"{reason}"')
    Path(path).write_text("\n".join(rows) + "\n")


# --------------------------------------------------------------------------------------------
# GeoJSON and KML (added by the viewer; positions in ENU metres at ``origin_lla``, via pymap3d)
# --------------------------------------------------------------------------------------------
def enu_to_lla(p_enu_m: np.ndarray, origin_lla: tuple[float, float, float]) -> np.ndarray:
    """(N, 3) ENU metres -> (N, 3) latitude deg, longitude deg, altitude m (WGS84)."""
    p = np.asarray(p_enu_m, dtype=float).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros((0, 3))
    lat, lon, alt = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], *origin_lla)
    return np.column_stack([np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)])


def _json_scalar(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    return str(v)


def geojson_text(
    name: str,
    t_ns: Sequence[int],
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    properties: dict[str, Sequence] | None = None,
) -> str:
    """GeoJSON FeatureCollection (RFC 7946 order: lon, lat, alt).

    A trajectory is one ``LineString`` whose properties hold the times (``t``, seconds of log
    time) and any per-pose ``properties``; with ``points`` (GNSS fixes) each pose is a ``Point``
    feature with its own time and properties.
    """
    import json

    lla = enu_to_lla(p_enu_m, origin_lla)
    t = [int(x) for x in t_ns]
    coords = [[round(float(lo), 9), round(float(la), 9), round(float(al), 4)] for la, lo, al in lla]
    props = {k: list(v) for k, v in (properties or {}).items()}
    if points:
        feats = [
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": c},
                "properties": {"t": _t(t[i]), "t_ns": t[i], **{k: _json_scalar(v[i]) for k, v in props.items()}},
            }
            for i, c in enumerate(coords)
        ]
    else:
        line_props = {
            "name": name,
            "t": [_t(x) for x in t],
            **{k: [_json_scalar(x) for x in v] for k, v in props.items()},
        }
        feats = [
            {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": line_props}
        ]
    return json.dumps({"type": "FeatureCollection", "name": name, "features": feats}, separators=(",", ":"))


def kml_text(
    name: str,
    t_ns: Sequence[int],
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    properties: dict[str, Sequence] | None = None,
) -> str:
    """KML 2.2 document: one absolute-altitude ``LineString`` placemark, or (``points``) one
    ``Point`` placemark per pose named by its log time, with ``properties`` as ExtendedData."""
    from xml.sax.saxutils import escape

    lla = enu_to_lla(p_enu_m, origin_lla)
    t = [int(x) for x in t_ns]
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<kml xmlns="http://www.opengis.net/kml/2.2">',
        f"<Document><name>{escape(name)}</name>",
    ]
    if points:
        cols = {k: list(v) for k, v in (properties or {}).items()}
        for i, (la, lo, al) in enumerate(lla):
            data = "".join(
                f'<Data name="{escape(k)}"><value>{escape(str(_json_scalar(v[i])))}</value></Data>'
                for k, v in cols.items()
            )
            out.append(
                f"<Placemark><name>{_t(t[i])}</name><ExtendedData>{data}</ExtendedData><Point>"
                f"<altitudeMode>absolute</altitudeMode><coordinates>{lo:.9f},{la:.9f},{al:.4f}</coordinates>"
                "</Point></Placemark>"
            )
    else:
        span = f"log time {_t(t[0])} .. {_t(t[-1])} s" if t else "empty"
        coords = " ".join(f"{lo:.9f},{la:.9f},{al:.4f}" for la, lo, al in lla)
        out.append(
            f"<Placemark><name>{escape(name)}</name><description>{span}</description><LineString>"
            f"<altitudeMode>absolute</altitudeMode><coordinates>{coords}</coordinates></LineString></Placemark>"
        )
    out.append("</Document></kml>")
    return "\n".join(out) + "\n"


def write_geojson(
    path: str | Path,
    name: str,
    t_ns: Sequence[int],
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    properties: dict[str, Sequence] | None = None,
) -> None:
    """Write ``geojson_text`` to ``path``."""
    Path(path).write_text(geojson_text(name, t_ns, p_enu_m, origin_lla, points, properties))


def write_kml(
    path: str | Path,
    name: str,
    t_ns: Sequence[int],
    p_enu_m: np.ndarray,
    origin_lla: tuple[float, float, float],
    points: bool = False,
    properties: dict[str, Sequence] | None = None,
) -> None:
    """Write ``kml_text`` to ``path``."""
    Path(path).write_text(kml_text(name, t_ns, p_enu_m, origin_lla, points, properties))


def tum_lines_arrays(t_ns: Sequence[int], p_m: np.ndarray, q_xyzw: np.ndarray) -> list[str]:
    """``tum_lines`` for pose arrays (vectorised; same format, quaternions with w >= 0).

    For the viewer's exports: a 300 s ground truth at 100 Hz is 30,000 poses.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    p = np.asarray(p_m, dtype=float).reshape(-1, 3)
    q = np.asarray(q_xyzw, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    sec, nsec = np.divmod(t, 1_000_000_000)
    fmt = "%d.%09d %.6f %.6f %.6f %.9f %.9f %.9f %.9f"
    return [fmt % row for row in zip(sec.tolist(), nsec.tolist(), *p.T.tolist(), *q.T.tolist())]
