"""Which local odometry a run fuses, and the config it runs with.

``resolve_odom_source`` picks the log's /odom or our VIO; ``effective_config`` is the config a run
uses (and saves) for that source and the log's metadata, resolved once before the run. The
odometry estimators themselves live in ``gvio.estimator`` (``estimator.odometry``,
``estimator.vio``).
"""

from __future__ import annotations

from gvio.app.config import GvioConfig
from gvio.estimator.pipeline import effective_config as effective_estimator_config


def resolve_odom_source(
    requested: str, *, has_odom: bool, has_images: bool, has_imu: bool, vio_ready: bool = True
) -> str:
    """The local odometry to fuse: ``log`` (the log's /odom) or ``vio`` (our VIO on IMU + images).

    ``auto`` (the default of ``gvio run`` / ``gvio serve``) takes the VIO whenever the log has
    camera images and IMU and the VIO has its calibration (``vio_ready``: camera intrinsics and
    extrinsics), otherwise the log's /odom (or none: GNSS only); ``log`` / ``vio`` are returned as
    asked (the caller checks that the log has what they need).
    """
    if requested != "auto":
        return requested
    return "vio" if has_images and has_imu and vio_ready else "log"


def odom_covariance_from_metadata(setting: str, metadata: dict) -> str:
    """The ``odom_covariance`` setting to use: with ``auto``, what the log's metadata says its
    odometry covariance means (``per-step`` or ``absolute``); otherwise ``setting`` itself."""
    if setting != "auto":
        return setting
    note = str(metadata.get("odom_covariance", "")).lower()
    if note.startswith("per-step"):
        return "per-step"
    if "odometry frame" in note or "absolute" in note:
        return "absolute"
    return setting


def gravity_aligned_from_metadata(setting: str, metadata: dict) -> str:
    """The ``odom_gravity_aligned`` setting to use: with ``auto``, what the log's metadata
    ``odom_gravity_aligned`` says (true / yes / 1 -> ``yes``, false / no / 0 -> ``no``); otherwise
    ``setting`` itself (``auto`` when the metadata is silent or says something else)."""
    if setting != "auto":
        return setting
    note = str(metadata.get("odom_gravity_aligned", "")).strip().lower()
    if note in ("true", "yes", "1"):
        return "yes"
    if note in ("false", "no", "0"):
        return "no"
    return setting


def effective_config(config: GvioConfig, odom_source: str, metadata: dict | None = None) -> GvioConfig:
    """The config a run uses with ``odom_source`` on a log with ``metadata``: the metadata's
    covariance convention and whether its frame is gravity-aligned (for the log's own /odom only:
    they describe that, not our VIO), then the settings for the source
    (``estimator.pipeline.effective_config``). ``config`` is not changed."""
    if odom_source == "log" and metadata:
        gf = config.global_fusion
        update = {}
        cov = odom_covariance_from_metadata(gf.odom_covariance, metadata)
        if cov != gf.odom_covariance:
            update["odom_covariance"] = cov
        up = gravity_aligned_from_metadata(gf.odom_gravity_aligned, metadata)
        if up != gf.odom_gravity_aligned:
            update["odom_gravity_aligned"] = up
        if update:
            config = config.model_copy(update={"global_fusion": gf.model_copy(update=update)})
    return effective_estimator_config(config, odom_source)
