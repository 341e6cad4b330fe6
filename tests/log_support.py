"""Hand-made logs for the tests: a simulated log rewritten with other topic names, without some
streams, or with some messages changed (foreign bags, bad input)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from gvio.app.config import TopicsConfig
from gvio.app.logio.reader import open_log
from gvio.app.logio.writer import LogWriter
from gvio.estimator.types import CameraFrame, GnssFix, GroundTruthPose, ImuSample, Measurement, OdometrySample

KIND_OF = {
    ImuSample: "imu",
    GnssFix: "gnss",
    OdometrySample: "odom",
    GroundTruthPose: "ground_truth",
    CameraFrame: "image",
}


def rewrite_log(
    src: str | Path,
    dst: str | Path,
    topics: TopicsConfig | None = None,
    kinds: tuple[str, ...] = ("imu", "gnss", "odom", "ground_truth", "image"),
    camera_info: bool = True,
    tf_static: bool = True,
    metadata: bool = True,
    change: Callable[[Measurement], Measurement | None] | None = None,
) -> Path:
    """``src`` written again to ``dst``: only ``kinds``, on ``topics``, each measurement passed
    through ``change`` (None drops it); camera info, static transforms and the metadata record
    kept or left out."""
    r = open_log(src)
    cal = r.calibration
    t0 = int(r.metadata.get("start_time_ns", 0))
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(dst, topics=topics) as w:
        if metadata:
            w.add_metadata(r.metadata)
        w.set_imu_noise(1e-6, 1e-4)
        if tf_static:
            w.write_tf_static(t0, cal.T_body_camera if r.has("image") else None, cal.p_body_gnss_m)
        if camera_info and cal.camera is not None:
            w.write_camera_info(t0, cal.camera)
        for m in r.measurements(kinds):
            if change is not None:
                m = change(m)
                if m is None:
                    continue
            kind = KIND_OF[type(m)]
            if kind == "imu":
                w.write_imu(m)
            elif kind == "gnss":
                w.write_gnss(m)
            elif kind == "odom":
                w.write_odom(m)
            elif kind == "ground_truth":
                w.write_ground_truth(m)
            else:
                w.write_image(m)
    return dst
