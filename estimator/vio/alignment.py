"""Visual-inertial alignment (paper section 3.2.2, Eqs. 15-16; VINS-Mono's initial alignment).

Input: an up-to-scale visual reconstruction of a window of keyframes (camera rotations
``R_c0_cam`` and camera centres ``p_c0_cam`` in the frame ``c0`` of the reconstruction) and the
IMU preintegrated between consecutive keyframes. Output: the metric scale, the body
velocities, gravity in ``c0``, the refined biases, and every keyframe state in the VIO world
frame ``{W}`` (z up, against gravity; yaw and origin of the first keyframe body set to zero).

Steps, each solved in closed form:

1. **Gyroscope bias**: minimise ``sum_k || Log(dR_k(b_g)^T R_bi^T R_bj) ||^2`` by Gauss-Newton,
   each iteration re-integrating the measurements with the current bias and taking the Jacobian
   of the preintegrated rotation with respect to ``b_g`` from gtsam's first-order bias
   correction (``predict`` with a perturbed bias; the Python API does not expose the
   preintegration Jacobians themselves). Seeded with the stage-1 (static) bias; a weak prior pulls
   toward it when the rotation is poorly excited.
2. **Linear alignment** (Eq. 16): unknowns ``[v_b0^b0 .. v_bn^bn, g^c0, s, (delta b_a)]``
   (Eq. 15). For consecutive keyframes i, j with ``dt``, body rotations ``R_i = R_c0_bi``::

       R_i^T (s pbar_j - s pbar_i) - v_i dt - 1/2 R_i^T g dt^2 - J_p delta_ba
           = dP_ij + R_i^T R_j p_bc - p_bc
       R_i^T R_j v_j - v_i - R_i^T g dt - J_v delta_ba = dV_ij

   with ``pbar`` the up-to-scale camera centres and ``p_bc`` the camera position in the body.
   ``g`` is the gravity acceleration (pointing down). Fails when ``| |g| - G | > 1`` or
   ``s < 0`` (VINS-Mono's test).
3. **Gravity refinement**: ``g = G * g0/|g0| + B w`` with ``B`` a basis of the tangent plane
   of the sphere at ``g0``; the 2-D ``w`` replaces the 3-D gravity, iterated 4 times.
4. **Rotation into {W}**: ``R_w_c0`` turns ``g^c0`` onto ``-z``; the yaw is chosen so that the
   first keyframe's body has zero yaw, the origin is the first keyframe's body.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import gtsam
import numpy as np

from gvio.estimator.vio.preintegration import PreintegratedImu, make_bias

log = logging.getLogger(__name__)

__all__ = ["AlignmentResult", "align_visual_inertial", "refine_gyro_bias", "rotation_to_gravity"]


@dataclass
class AlignmentResult:
    """Outcome of :func:`align_visual_inertial`.

    On success the per-keyframe arrays are in the world frame {W}: ``R_w_body`` (n,3,3),
    ``p_w_body_m`` (n,3), ``v_w_mps`` (n,3). ``R_w_c0`` / ``p_w_c0_m`` map the reconstruction
    frame into {W} after scaling by ``scale``: ``p_w = R_w_c0 @ (scale * p_c0) + p_w_c0_m``.
    """

    success: bool
    reason: str
    scale: float = float("nan")
    g_c0_mps2: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    g_norm_linear_mps2: float = float("nan")
    bias_gyro_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias_accel_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_body_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    R_w_c0: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_w_c0_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_w_body: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    p_w_body_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    v_w_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    preintegrations: list[PreintegratedImu] = field(default_factory=list)
    residual_rms: float = float("nan")
    scale_sigma_rel: float = float("nan")
    time_ms: float = 0.0


def _log_so3(R: np.ndarray) -> np.ndarray:
    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R)), dtype=float)


def _with_bias(p: PreintegratedImu, ba: np.ndarray, bg: np.ndarray) -> PreintegratedImu:
    return p.reintegrated(make_bias(ba, bg))


def refine_gyro_bias(
    R_c0_body: np.ndarray | Sequence[np.ndarray],
    preints: Sequence[PreintegratedImu],
    bias_gyro0_radps: np.ndarray,
    bias_accel_mps2: np.ndarray,
    prior_sigma_radps: float = 0.05,
    iterations: int = 2,
    eps_radps: float = 1e-4,
) -> tuple[np.ndarray, float]:
    """Gyroscope bias from the visual rotations vs the preintegrated ones (Gauss-Newton).

    Returns (bias, rms rotation residual in rad after the last iteration).
    """
    bg = np.asarray(bias_gyro0_radps, float).copy()
    bg0 = bg.copy()
    ba = np.asarray(bias_accel_mps2, float)
    rms = float("nan")
    nav_identity = gtsam.NavState()
    for _ in range(iterations):
        H = np.zeros((3, 3))
        b = np.zeros(3)
        sq = 0.0
        for k, p in enumerate(preints):
            R_ij = R_c0_body[k].T @ R_c0_body[k + 1]
            base = _with_bias(p, ba, bg)
            dR0 = base.pim.deltaRij().matrix()
            r = _log_so3(dR0.T @ R_ij)
            # The Jacobian from gtsam's first-order bias correction about the re-integrated
            # measurements (``predict``): exact to first order, no re-integration per column.
            dR0_lin = base.predict(nav_identity, make_bias(ba, bg)).attitude().matrix()
            J = np.zeros((3, 3))
            for a in range(3):
                d = np.zeros(3)
                d[a] = eps_radps
                dRa = base.predict(nav_identity, make_bias(ba, bg + d)).attitude().matrix()
                # dR(bg + d) = dR0 Exp(J d) -> J[:, a] = Log(dR0^T dRa) / eps
                J[:, a] = _log_so3(dR0_lin.T @ dRa) / eps_radps
            H += J.T @ J
            b += J.T @ r
            sq += float(r @ r)
        # Prior toward the seed (stage 1's bias and sigma, or a weak one), weighed against
        # rotation residuals of ~1e-3 rad per interval (the residuals are not whitened).
        w_prior = (1e-3 / prior_sigma_radps) ** 2
        H += w_prior * np.eye(3)
        b += w_prior * (bg0 - bg)
        bg = bg + np.linalg.solve(H, b)
        rms = np.sqrt(sq / max(3 * len(preints), 1))
    return bg, rms


def _tangent_basis(g0: np.ndarray) -> np.ndarray:
    a = g0 / np.linalg.norm(g0)
    tmp = np.array([0.0, 0.0, 1.0])
    if abs(a @ tmp) > 0.9:
        tmp = np.array([1.0, 0.0, 0.0])
    b = tmp - a * (a @ tmp)
    b /= np.linalg.norm(b)
    c = np.cross(a, b)
    return np.stack([b, c], axis=1)


def rotation_to_gravity(g_c0: np.ndarray, R_c0_body0: np.ndarray) -> np.ndarray:
    """R_w_c0 turning ``g_c0`` onto -z of {W}, with zero yaw of the first body frame."""
    down = g_c0 / np.linalg.norm(g_c0)
    target = np.array([0.0, 0.0, -1.0])
    v = np.cross(down, target)
    s = np.linalg.norm(v)
    c = float(down @ target)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = gtsam.SO3.Hat(v)
        R = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
    R_w_b0 = R @ R_c0_body0
    yaw = np.arctan2(R_w_b0[1, 0], R_w_b0[0, 0])
    cy, sy = np.cos(-yaw), np.sin(-yaw)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R


def _accel_jacobians(p: PreintegratedImu, ba: np.ndarray, bg: np.ndarray, base, eps: float = 1e-2):
    Jp = np.zeros((3, 3))
    Jv = np.zeros((3, 3))
    p0 = np.asarray(base.pim.deltaPij(), float)
    v0 = np.asarray(base.pim.deltaVij(), float)
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        q = _with_bias(p, ba + d, bg)
        Jp[:, a] = (np.asarray(q.pim.deltaPij(), float) - p0) / eps
        Jv[:, a] = (np.asarray(q.pim.deltaVij(), float) - v0) / eps
    return Jp, Jv


class _LinearSolution(NamedTuple):
    """The solution of Eq. 16 with the layout of its unknowns."""

    x: np.ndarray  # velocities (3n), gravity (3 or 2), scale (1), accelerometer bias (3 or 0)
    residual_rms: float  # of the whitened rows
    i_gravity: int
    i_scale: int
    i_accel_bias: int
    scale_sigma: float  # standard deviation of the scale, in SfM units


def _solve(
    R_b: np.ndarray,
    pbar: np.ndarray,
    preints: Sequence[PreintegratedImu],
    p_bc: np.ndarray,
    g_fixed: np.ndarray | None,
    basis: np.ndarray | None,
    jac: list[tuple[np.ndarray, np.ndarray]] | None,
    accel_prior_weight: float,
    dP: list[np.ndarray],
    dV: list[np.ndarray],
    w_pos: float = 1.0,
    w_vel: float = 1.0,
    g_prior: np.ndarray | None = None,
    w_g: float = 0.0,
) -> _LinearSolution:
    """Stack and solve Eq. 16. Gravity is 3-D (g_fixed None) or g_fixed + basis @ w (2-D).

    Rows are weighted by ``w_pos`` / ``w_vel`` (1/sigma); ``g_prior`` adds ``w_g (g - g_prior)``.
    """
    n = R_b.shape[0]
    ng = 3 if basis is None else 2
    nb = 3 if jac is not None else 0
    nx = 3 * n + ng + 1 + nb
    ig, is_, ib = 3 * n, 3 * n + ng, 3 * n + ng + 1
    rows, rhs = [], []
    for k, p in enumerate(preints):
        i, j = k, k + 1
        dt = p.dt_s
        Ri, Rj = R_b[i], R_b[j]
        Ap = np.zeros((3, nx))
        Av = np.zeros((3, nx))
        Ap[:, 3 * i : 3 * i + 3] = -dt * np.eye(3)
        Ap[:, is_] = Ri.T @ (pbar[j] - pbar[i])
        bp = dP[k] + Ri.T @ Rj @ p_bc - p_bc
        Av[:, 3 * i : 3 * i + 3] = -np.eye(3)
        Av[:, 3 * j : 3 * j + 3] = Ri.T @ Rj
        bv = dV[k].copy()
        Gp = -0.5 * dt * dt * Ri.T
        Gv = -dt * Ri.T
        if basis is None:
            Ap[:, ig : ig + 3] = Gp
            Av[:, ig : ig + 3] = Gv
        else:
            Ap[:, ig : ig + 2] = Gp @ basis
            Av[:, ig : ig + 2] = Gv @ basis
            bp = bp - Gp @ g_fixed
            bv = bv - Gv @ g_fixed
        if jac is not None:
            Jp, Jv = jac[k]
            Ap[:, ib : ib + 3] = -Jp
            Av[:, ib : ib + 3] = -Jv
        rows += [w_pos * Ap, w_vel * Av]
        rhs += [w_pos * bp, w_vel * bv]
    if g_prior is not None and w_g > 0:
        Ag = np.zeros((3, nx))
        if basis is None:
            Ag[:, ig : ig + 3] = w_g * np.eye(3)
            rows.append(Ag)
            rhs.append(w_g * g_prior)
        else:
            Ag[:, ig : ig + 2] = w_g * basis
            rows.append(Ag)
            rhs.append(w_g * (g_prior - g_fixed))
    if jac is not None:
        Ab = np.zeros((3, nx))
        Ab[:, ib : ib + 3] = accel_prior_weight * np.eye(3) * max(w_pos, w_vel)
        rows.append(Ab)
        rhs.append(np.zeros(3))
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    # Column scaling for conditioning (the scale column is in arbitrary SfM units).
    cn = np.linalg.norm(A, axis=0)
    cn[cn < 1e-12] = 1.0
    An = A / cn
    y, *_ = np.linalg.lstsq(An, b, rcond=None)
    x = y / cn
    res = A @ x - b
    # Standard deviation of the scale (rows are whitened; inflated by the residual chi2/dof).
    dof = max(A.shape[0] - A.shape[1], 1)
    chi2_dof = max(float(res @ res) / dof, 1.0)
    try:
        cov_ss = float(np.linalg.pinv(An.T @ An)[is_, is_]) / cn[is_] ** 2 * chi2_dof
    except np.linalg.LinAlgError:
        cov_ss = float("inf")
    return _LinearSolution(
        x, float(np.sqrt(np.mean(res**2))), ig, is_, ib, scale_sigma=float(np.sqrt(max(cov_ss, 0.0)))
    )


def align_visual_inertial(
    R_c0_cam: Sequence[np.ndarray],
    p_c0_cam: Sequence[np.ndarray],
    preints: Sequence[PreintegratedImu],
    T_body_camera: np.ndarray,
    gravity_mps2: float,
    bias_gyro0_radps: np.ndarray | None = None,
    bias_accel0_mps2: np.ndarray | None = None,
    estimate_accel_bias: bool = False,
    accel_bias_prior_weight: float = 1.0,
    gyro_bias_prior_sigma_radps: float = 0.05,
    max_gravity_error_mps2: float = 1.0,
    gravity_prior_c0_mps2: np.ndarray | None = None,
    gravity_prior_sigma_mps2: float = 0.1,
    position_sigma_m: float = 0.02,
    velocity_sigma_mps: float = 0.02,
    max_scale_sigma_rel: float = float("inf"),
) -> AlignmentResult:
    """Align an up-to-scale reconstruction with the preintegrated IMU (see module docstring).

    ``preints[k]`` integrates from keyframe k to k+1 (len = number of keyframes - 1).
    ``bias_*0`` are the stage-1 (static) seeds (zeros when None). The accelerometer bias is
    kept at its seed unless ``estimate_accel_bias`` (then solved with a prior of weight
    ``accel_bias_prior_weight`` toward the seed, relative to the equations' weights).

    ``gravity_prior_c0_mps2`` (optional): gravity in ``c0`` known from elsewhere (stage 1 at
    standstill, or the attitude of the previous segment) with per-axis sigma
    ``gravity_prior_sigma_mps2``. Without it, a drive in a straight line at constant
    acceleration is degenerate: the scale trades against the gravity component along the
    motion (only |g| = G separates them, to second order). Rows are weighted with
    ``position_sigma_m`` / ``velocity_sigma_mps``; the scale's standard deviation follows
    from the normal equations (inflated by the residual chi-square per degree of freedom), and
    the alignment fails when it exceeds ``max_scale_sigma_rel`` of the scale (e.g. driving at
    constant velocity, where the scale is unobservable).
    """
    t0 = time.perf_counter()
    n = len(R_c0_cam)
    if n < 3 or len(p_c0_cam) != n or len(preints) != n - 1:
        return AlignmentResult(False, f"need >= 3 keyframes and n-1 preintegrations (got {n}, {len(preints)})")
    if not all(p.ok for p in preints):
        return AlignmentResult(False, "preintegration not ok: " + ",".join(p.status for p in preints if not p.ok))
    R_bc = np.asarray(T_body_camera, float)[:3, :3]
    p_bc = np.asarray(T_body_camera, float)[:3, 3]
    R_b = np.array([np.asarray(R, float) @ R_bc.T for R in R_c0_cam])
    pbar = np.array([np.asarray(p, float) for p in p_c0_cam])
    span = float(np.max(np.linalg.norm(pbar - pbar[0], axis=1)))
    if not np.isfinite(span) or span <= 0:
        return AlignmentResult(False, "degenerate reconstruction (no baseline)")
    pbar = pbar / span  # conditioning: unit extent; the scale is rescaled at the end

    ba0 = np.zeros(3) if bias_accel0_mps2 is None else np.asarray(bias_accel0_mps2, float)
    bg0 = np.zeros(3) if bias_gyro0_radps is None else np.asarray(bias_gyro0_radps, float)

    # 1. Gyroscope bias.
    bg, _ = refine_gyro_bias(R_b, preints, bg0, ba0, prior_sigma_radps=gyro_bias_prior_sigma_radps)
    base = [_with_bias(p, ba0, bg) for p in preints]
    dP = [np.asarray(p.pim.deltaPij(), float) for p in base]
    dV = [np.asarray(p.pim.deltaVij(), float) for p in base]
    jac = [_accel_jacobians(p, ba0, bg, q) for p, q in zip(preints, base)] if estimate_accel_bias else None

    # 2. Linear alignment with a free 3-D gravity.
    w_pos = 1.0 / position_sigma_m
    w_vel = 1.0 / velocity_sigma_mps
    w_g = 0.0 if gravity_prior_c0_mps2 is None else 1.0 / gravity_prior_sigma_mps2

    def solve(g_fixed: np.ndarray | None, basis: np.ndarray | None) -> _LinearSolution:
        return _solve(
            R_b,
            pbar,
            base,
            p_bc,
            g_fixed,
            basis,
            jac,
            accel_bias_prior_weight,
            dP,
            dV,
            w_pos=w_pos,
            w_vel=w_vel,
            g_prior=gravity_prior_c0_mps2,
            w_g=w_g,
        )

    sol = solve(None, None)
    x, ig, is_ = sol.x, sol.i_gravity, sol.i_scale
    g = x[ig : ig + 3]
    s = float(x[is_])
    gnorm = float(np.linalg.norm(g))
    result = AlignmentResult(False, "", scale=s / span, g_c0_mps2=g, g_norm_linear_mps2=gnorm, bias_gyro_radps=bg)
    if not np.isfinite(gnorm) or abs(gnorm - gravity_mps2) > max_gravity_error_mps2:
        result.reason = f"gravity norm {gnorm:.3f} m/s^2 off by more than {max_gravity_error_mps2}"
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result
    if s <= 0:
        result.reason = f"negative scale {s / span:.4g}"
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result

    # 3. Gravity refinement on the tangent plane (|g| fixed to G).
    g0 = g / gnorm * gravity_mps2
    for _ in range(4):
        B = _tangent_basis(g0)
        sol = solve(g0, B)
        x, ig, is_ = sol.x, sol.i_gravity, sol.i_scale
        g0 = g0 + B @ x[ig : ig + 2]
        g0 = g0 / np.linalg.norm(g0) * gravity_mps2
    s = float(x[is_])
    scale_sigma_rel = sol.scale_sigma / abs(s) if s != 0 else float("inf")
    if s <= 0:
        result.reason = f"negative scale after gravity refinement {s / span:.4g}"
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result
    if not scale_sigma_rel <= max_scale_sigma_rel:
        result.reason = (
            f"scale not observable enough (sigma {100 * scale_sigma_rel:.1f} % > {100 * max_scale_sigma_rel:.1f} %)"
        )
        result.scale_sigma_rel = scale_sigma_rel
        result.time_ms = (time.perf_counter() - t0) * 1e3
        return result
    ib = sol.i_accel_bias
    ba = ba0 + (x[ib : ib + 3] if jac is not None else 0.0)
    v_b = x[: 3 * n].reshape(n, 3)
    scale = s / span  # metric metres per SfM unit

    # 4. Into {W}.
    R_w_c0 = rotation_to_gravity(g0, R_b[0])
    R_w_b = np.einsum("ij,njk->nik", R_w_c0, R_b)
    p_c0_b = np.array([scale * np.asarray(p, float) - Rb @ p_bc for p, Rb in zip(p_c0_cam, R_b)])
    p_w_b = (R_w_c0 @ p_c0_b.T).T
    p_w_c0 = -p_w_b[0]
    p_w_b = p_w_b + p_w_c0
    v_w = np.einsum("nij,nj->ni", R_w_b, v_b)
    final = [_with_bias(p, ba, bg) for p in preints]
    return AlignmentResult(
        success=True,
        reason="ok",
        scale=scale,
        g_c0_mps2=g0,
        g_norm_linear_mps2=gnorm,
        bias_gyro_radps=bg,
        bias_accel_mps2=np.asarray(ba, float),
        v_body_mps=v_b,
        R_w_c0=R_w_c0,
        p_w_c0_m=p_w_c0,
        R_w_body=R_w_b,
        p_w_body_m=p_w_b,
        v_w_mps=v_w,
        preintegrations=final,
        residual_rms=sol.residual_rms,
        scale_sigma_rel=scale_sigma_rel,
        time_ms=(time.perf_counter() - t0) * 1e3,
    )
