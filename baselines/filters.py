"""Error-state EKF and manifold-aware UKF on SE(3), on filterpy (docs/architecture.md, section 4).

``ekf`` and ``ukf`` fuse EVO increments (motion) with 5-DoF magnetic samples (updates), in the
calibrated mode (:func:`baselines.calibration.calibrate` on the training recordings) or the
uncalibrated one (:meth:`Calibration.nominal`).

State. A nominal body pose ``(R, p) = T_WB`` plus a 6-D error state ``dx = [dtheta, dp]`` with
covariance ``P``: ``R_true = R Exp(dtheta)`` (rotation error in the body frame),
``p_true = p + dp`` (position error in W). No Euler angles anywhere. After every step the error
mean is injected into the nominal and reset to zero (``P <- G P G^T``,
``G = blockdiag(I - [dtheta/2]x, I)``, Sola 2017 eq. 287; skipped below 1e-3 rad, where
``G - I < 5e-4``). Velocities are *not* filter states:
EVO increments are the motion input (odometry as control), so a 6-D state suffices and the UKF
needs 13 sigma points instead of 25. A smoothed body twist from the accepted increments is kept
beside the filter (:class:`MotionState`) for the velocity model used across tracking losses.

Motion (per camera frame, from the EVO body poses in V of :func:`baselines.common.prepare`):
``R <- R dR``, ``p <- p + R dp`` with ``dT = (dR, dp) = T_VB(ref)^-1 T_VB(i)``; EKF Jacobian
``F = [[dR^T, 0], [-R [dp]x, I]]``, ``Q = diag(s_rot^2 I, s_trans^2 I)`` from the NoiseModel.
Where EVO gives no usable increment (tracking loss, the first frame after it, or an increment
that deviates from the last accepted rate by more than the outlier thresholds: a wrong match),
the velocity model predicts ``dT = Exp(omega dt), v dt`` with the twist decaying to zero and the
inflated noise ``Q = diag(q_rot^2 dt I, q_trans^2 dt I)``. When EVO's increment from the last
accepted frame becomes usable again (after skipped outlier frames, or across a tracking loss:
EVO relocalizes in its own frame V, with an error), the frames since that frame are re-filtered
from its saved state with the increment split at the frame times (a constant body twist), the
relocalization error added to ``Q`` and the magnetic samples of the gap given the extra noise of
a Brownian bridge. The poses already reported stay as they were (causal); the state goes on with
EVO's roll, which no magnetic sample observes. A bridge is refused when the pose it predicts
contradicts the filter's in tilt and position (a wrong relocalization).

Magnetic update (5-DoF): a sample at camera time ``t_s`` (the calibrated clock) is processed at
the first frame ``i`` with ``t_i >= t_s`` (causal: before that frame's pose is reported), with
the EVO motion between ``t_s`` and ``t_i`` compensated in the body frame:
``T_WB(t_s) = T_WB(i) D``, ``D = (Exp(-beta phi), -beta dR^T dp)``, ``beta = (t_i - t_s) / dt``,
so ``p_WM = p + R l``, ``m_W = R b`` with the effective lever arm ``l = t_D + R_D p_BM`` and axis
``b = R_D m_B``. The position residual is 3-D; the axis residual is 2-D, in the chart of the
measured axis ``z_m`` (``chart(a) = theta / sin(theta) B^T a``, ``B`` an orthonormal basis of
the plane normal to ``z_m``, ``theta`` the angle between ``a`` and ``z_m``), noise ``R =
diag(s_pos^2 I3, s_axis^2 I2)``.

The samples released at one frame are applied as one stacked update (filterpy's update on the
5k-vector; the same posterior as one after the other in the linear case) when each surely
passes its gate (``y_j^T R_j^-1 y_j <= gate``, an upper bound of its NIS); otherwise one by one.

Robustness (docs/architecture.md, section 4): chi-square gating of every sample (NIS against
``scipy.stats.chi2.ppf(gate_probability, dof)``); when ``recovery_count`` consecutive samples are
rejected *and agree with each other* (each within the gate of their mean under ``R``), the
filter, not the sensor, is wrong: ``P`` is inflated by the size of the mean innovation and the
sample is applied ungated, so the filter never locks out (e.g. after a long EVO gap or a wrong
initial pose); the inflation is in position and tilt, never in roll. EKF covariance updates are
Joseph form (filterpy); the UKF's is filterpy's ``P - K S K^T``; every posterior is symmetrized,
and once per frame ``P`` is checked positive-definite (Cholesky) and repaired if not; a
non-finite step is discarded; invalid or non-finite samples are skipped, so a valid frame never
holds NaN.

Sensor faults (``fusionlab faults``): samples are sanity-checked first (non-finite, non-unit,
absurdly far or wrongly sized samples and bit-identical repeats of the previous sample are
skipped and counted: ``info['skipped']``, :attr:`FilterStream.skipped`); magnetic samples pass
:class:`baselines.common.MagGuard` (a stuck output against EVO's motion is dropped; a magnetic
clock jump is re-locked online, the samples after it then being *delayed* measurements, applied
through the filter's own past pose at their time); a sample whose axis is more than
``max_axis_residual_rad`` from the predicted one (a flipped axis) is rejected and never counts
toward a recovery, and a recovery needs the rejected run to last ``recovery_min_s`` (a burst
of a solver locked on a wrong solution does not re-open the gate).

Initialisation: ``initial_pose`` (the protocol grants the ground-truth body pose at the first
test frame) with a small covariance; without it, from the first valid magnetic sample (axis
aligned by the minimal rotation, position through the lever arm) with a large roll variance
about ``m_B``; frames before that are reported invalid.

One engine (:class:`_Engine`) processes frames for both :meth:`KalmanFuser.estimate` (inputs
vectorized by ``prepare``) and :class:`FilterStream` (inputs converted sample by sample); the
tests check that both give the same trajectory.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Estimate, Measurement, StreamingFuser, sample_time
from fusionlab.geometry import Pose
from fusionlab.options import config_from
from fusionlab.types import Recording, Trajectory

from ._filterpy_adapter import GaussianStep, TangentUKF, ensure_pd, kf_predict, kf_update
from .calibration import clock_for
from .calibration.types import Calibration, ClockModel, NoiseModel
from .common import (
    CalibratedFuser,
    GuardConfig,
    MagGuard,
    MagMeasurements,
    RepeatFilter,
    clean_sample,
    prepare,
    recording_measurements,
    screened_mag,
)

__all__ = [
    "FilterConfig",
    "MotionKind",
    "Motion",
    "EvoSpan",
    "MotionState",
    "MagSample",
    "FilterState",
    "advance_motion",
    "compensate",
    "KalmanFuser",
    "EKF",
    "UKF",
    "FilterStream",
    "recording_measurements",
    "so3_exp",
    "so3_log",
]

_I3 = np.eye(3)
_I6 = np.eye(6)


# --- configuration ----------------------------------------------------------------------------
@dataclass(frozen=True)
class FilterConfig:
    """Options of the ``ekf`` and ``ukf`` fusers (sigmas of the sensors come from the
    calibration's :class:`NoiseModel`; these are the filter's own choices).

    Attributes
    ----------
    gate_probability:
        Chi-square gate on each magnetic sample: rejected if ``NIS > chi2.ppf(p, dof)``
        (dof 5, or 3 without the axis). ``None`` disables gating.
    recovery_count:
        After this many consecutive rejected samples that agree with each other, ``P`` is
        inflated and the sample applied (the filter must not lock out).
    evo_noise_scale, mag_pos_noise_scale, mag_axis_noise_scale:
        Multipliers on the NoiseModel's sigmas (EVO per frame; magnetic position, axis). The
        magnetic defaults (3, 2.5) discount the samples' information: their errors are
        systematic and time-correlated (autocorrelation ~0.9 five samples apart at 50 Hz), so
        treating them as white with the fitted sigma over-trusts them. Chosen on the benchmark's
        *training* split (EKF translational RMSE 1.40 mm at (3, 2.5), 2.09 at (3, 1), 1.86 at
        (2, 2.5), 3.26 at (1, 1)).
    use_mag_axis:
        Use the 2-D axis residual (5-DoF update); False gives a position-only 3-DoF update.
    loss_rot_sigma_rad_sqrt_s, loss_trans_sigma_m_sqrt_s:
        Process noise densities of the velocity model (tracking loss, EVO outlier frames):
        ``Q = diag(q_rot^2 dt, q_trans^2 dt)`` per axis.
    velocity_smoothing_s:
        Time constant of the exponential average of EVO twists (the velocity model's input).
    velocity_decay_s:
        Across a tracking loss the extrapolated twist decays as ``exp(-t_loss / decay)``.
    evo_outlier_rot_rad, evo_outlier_trans_m, evo_outlier_frac:
        An EVO increment deviating from the last accepted increment's rate by more than these
        (per frame spanned) plus ``frac`` times the predicted motion is an outlier frame:
        skipped, the velocity model used instead. ``inf`` disables it.
    evo_max_outlier_run:
        After this many consecutive outlier frames the EVO segment is restarted at the current
        frame (a jump EVO keeps is not an outlier but an unmarked relocalization).
    bridge_losses:
        After a tracking loss, use EVO's increment across it (EVO relocalizes in its own frame
        V, with an error) when consistent with the filter: the loss is re-filtered with it.
    reloc_rot_sigma_rad, reloc_trans_sigma_m:
        EVO's relocalization error after a loss (per axis; the simulator's cameras: 0.8-2 deg,
        0.6-1.2 mm).
    max_bridge_s:
        Longest span re-filtered (a loss, or skipped outlier frames).
    bridge_gate_probability:
        A bridging increment is rejected (a wrong relocalization) when the pose it predicts
        differs from the filter's in position and tilt by more than ``chi2.ppf(p, 5)`` (roll is
        not checked: only EVO observes it). Loose on purpose: the filter's pose after a loss
        follows the magnetic samples and their systematic errors.
    init_rot_sigma_rad, init_pos_sigma_m:
        Initial covariance at a given ``initial_pose``.
    init_roll_sigma_rad:
        Roll variance about ``m_B`` when initialising from a magnetic sample (unobservable).
    max_mag_lag_s:
        Samples older than this at the frame where they are processed are delayed
        measurements: applied through the filter's own past pose at their time (the motion
        since then compensated as a lever arm), up to ``max_delay_s`` (2 s: a magnetic clock
        test holds samples back for at most 1 s, after a 0.5 s jump); older ones are dropped.
    recovery_min_s:
        The recovery also needs the rejected run to last this long (1 s: longer than a burst of
        a solver locked on a wrong solution; the filter, while EVO tracks, cannot become wrong
        by many sigma within a second).
    max_axis_residual_rad:
        A sample whose axis is farther than this (90 deg) from the predicted one is rejected
        outright (a flipped axis: no motion flips the capsule between samples) and never counts
        toward a recovery.
    mag_guard:
        Screen the magnetic samples with :class:`baselines.common.MagGuard` (stuck output
        against EVO's motion, magnetic clock jumps re-locked online).
    max_valid_pos_sigma_m:
        A frame whose position standard deviation (largest axis) exceeds this (10 mm) is
        reported invalid: the filter has had neither sensor for seconds and does not vouch
        for it (never while a sensor works: with magnetic samples it stays near their noise).
    stuck_takeback_s:
        When the guard finds the output stuck, the state goes back to the last frame before
        the run began (at most this long ago) and on by the motion since: the stuck samples
        used before the detection are taken back.
    ukf_alpha, ukf_beta, ukf_kappa:
        Merwe scaled sigma points; the default (1, 2, 0) puts the 12 outer points at
        ``sqrt(6) sigma`` with non-negative covariance weights.
    """

    gate_probability: float | None = 0.999
    recovery_count: int = 10
    evo_noise_scale: float = 1.0
    mag_pos_noise_scale: float = 3.0
    mag_axis_noise_scale: float = 2.5
    use_mag_axis: bool = True
    loss_rot_sigma_rad_sqrt_s: float = 0.2
    loss_trans_sigma_m_sqrt_s: float = 5.0e-3
    velocity_smoothing_s: float = 0.2
    velocity_decay_s: float = 0.5
    evo_outlier_rot_rad: float = float(np.deg2rad(1.5))
    evo_outlier_trans_m: float = 1.5e-3
    evo_outlier_frac: float = 0.3
    evo_max_outlier_run: int = 3
    bridge_losses: bool = True
    reloc_rot_sigma_rad: float = float(np.deg2rad(2.0))
    reloc_trans_sigma_m: float = 1.5e-3
    max_bridge_s: float = 10.0
    bridge_gate_probability: float = 1.0 - 1e-6
    init_rot_sigma_rad: float = float(np.deg2rad(0.1))
    init_pos_sigma_m: float = 1.0e-4
    init_roll_sigma_rad: float = 1.0
    max_mag_lag_s: float = 0.1
    recovery_min_s: float = 1.0
    max_axis_residual_rad: float = float(np.deg2rad(90.0))
    mag_guard: bool = True
    max_valid_pos_sigma_m: float = 0.01
    max_delay_s: float = 2.0
    stuck_takeback_s: float = 5.0
    ukf_alpha: float = 1.0
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0

    def __post_init__(self) -> None:
        p = self.gate_probability
        if p is not None and not 0.0 < p < 1.0:
            raise ConfigError(f"gate_probability must be in (0, 1) or None, got {p!r}")
        if self.recovery_count < 2:
            raise ConfigError(f"recovery_count must be >= 2, got {self.recovery_count}")
        for name in ("evo_noise_scale", "mag_pos_noise_scale", "mag_axis_noise_scale",
                     "velocity_smoothing_s", "velocity_decay_s", "init_rot_sigma_rad",
                     "init_pos_sigma_m", "init_roll_sigma_rad", "ukf_alpha"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"FilterConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("loss_rot_sigma_rad_sqrt_s", "loss_trans_sigma_m_sqrt_s", "max_mag_lag_s",
                     "recovery_min_s", "max_axis_residual_rad", "max_delay_s",
                     "stuck_takeback_s", "max_valid_pos_sigma_m",
                     "evo_outlier_rot_rad", "evo_outlier_trans_m", "reloc_rot_sigma_rad",
                     "reloc_trans_sigma_m", "max_bridge_s"):
            v = getattr(self, name)
            if not v >= 0:
                raise ConfigError(f"FilterConfig.{name} must be >= 0, got {v!r}")
        if self.evo_max_outlier_run < 0:
            raise ConfigError("FilterConfig.evo_max_outlier_run must be >= 0")

    @property
    def mag_dof(self) -> int:
        return 5 if self.use_mag_axis else 3

    def gate_threshold(self) -> float:
        """``chi2.ppf(gate_probability, dof)``; inf when gating is off."""
        if self.gate_probability is None:
            return math.inf
        return float(chi2.ppf(self.gate_probability, self.mag_dof))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_any(cls, config: FilterConfig | Mapping[str, Any] | None) -> FilterConfig:
        """A FilterConfig from None (defaults), a FilterConfig, or a mapping of its fields."""
        return config_from(cls, config, "FilterConfig")


# --- SO(3) kernels ----------------------------------------------------------------------------
def _hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix ``[v]x`` with ``[v]x u = v x u``."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: ``Exp(phi) = I + sin(t)/t [phi]x + (1 - cos t)/t^2 [phi]x^2``, t = |phi|."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    t2 = x * x + y * y + z * z
    if t2 < 1e-12:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    # [phi]x^2 = phi phi^T - t^2 I
    return np.array([
        [1.0 + b * (x * x - t2), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 + b * (y * y - t2), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - t2)],
    ])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix: ``theta = atan2(|v|/2, (tr R - 1)/2)``,
    ``phi = theta / (2 sin theta) v`` with ``v = vee(R - R^T)``; near pi from the symmetric part.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    theta = math.atan2(s, c)
    if theta < 1e-6:
        f = 0.5 * (1.0 + theta * theta / 6.0)
    elif theta < 3.0:
        f = 0.5 * theta / s
    else:  # near pi: axis from (R + R^T)/2 = cos(t) I + (1 - cos t) n n^T
        S = 0.5 * (R + R.T) - c * _I3
        k = int(np.argmax(np.diag(S)))
        n = S[:, k] / math.sqrt(max(S[:, k] @ S[:, k], 1e-300))
        if n @ np.array([vx, vy, vz]) < 0:
            n = -n
        return theta * n
    return np.array([f * vx, f * vy, f * vz])


def _exp_batch(phi: np.ndarray) -> np.ndarray:
    """``Exp`` of rotation vectors (k, 3) -> (k, 3, 3)."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < 1e-12
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    R = np.empty((len(phi), 3, 3))
    R[:, 0, 0] = 1.0 + b * (x * x - t2)
    R[:, 0, 1] = b * x * y - a * z
    R[:, 0, 2] = b * x * z + a * y
    R[:, 1, 0] = b * x * y + a * z
    R[:, 1, 1] = 1.0 + b * (y * y - t2)
    R[:, 1, 2] = b * y * z - a * x
    R[:, 2, 0] = b * x * z - a * y
    R[:, 2, 1] = b * y * z + a * x
    R[:, 2, 2] = 1.0 + b * (z * z - t2)
    return R


def _log_batch(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (k, 3) of rotation matrices (k, 3, 3) (scipy for angles near pi)."""
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
                 axis=1)
    s = 0.5 * np.sqrt(np.einsum("ij,ij->i", v, v))
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    small = theta < 1e-6
    f = np.where(small, 0.5 * (1.0 + theta * theta / 6.0), 0.5 * theta / np.where(small, 1, s))
    out = f[:, None] * v
    far = theta >= 3.0
    if far.any():
        out[far] = Rotation.from_matrix(R[far]).as_rotvec()
    return out


def _rotate_batch(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Exp(phi_k) v`` for rotation vectors (k, 3) and one vector v (3,) (Rodrigues)."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < 1e-12
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    pxv = _cross_rows(phi, v)
    return v + a[:, None] * pxv + b[:, None] * _cross_rows(phi, pxv)


def _rotate_many(phi: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``Exp(phi_k) v_j`` for rotation vectors (k, 3) and vectors (m, 3): (k, m, 3)."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < 1e-12
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)[:, None, None]
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))[:, None,
                                                                                          None]
    P = phi[:, None, :]
    pxv = _cross_b(P, V[None, :, :])
    return V[None, :, :] + a * pxv + b * _cross_b(P, pxv)


def _cross_b(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Broadcasting cross product over the last axis (np.cross is slow on small arrays)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def _cross_rows(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) with (k, 3) or (3,) (np.cross is slow on small arrays)."""
    out = np.empty(u.shape if u.ndim == 2 else v.shape)
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    out[:, 0] = u1 * v2 - u2 * v1
    out[:, 1] = u2 * v0 - u0 * v2
    out[:, 2] = u0 * v1 - u1 * v0
    return out


# --- the magnetic axis chart ------------------------------------------------------------------
def _basis(z: np.ndarray) -> np.ndarray:
    """(2, 3): rows b1, b2, an orthonormal basis of the plane normal to the unit vector z
    (``b1 = z x e / |z x e|`` with e the coordinate axis least aligned with z, ``b2 = z x b1``)."""
    zx, zy, zz = z.tolist()
    ax, ay, az = abs(zx), abs(zy), abs(zz)
    if ax <= ay and ax <= az:  # e = x: z x e = (0, zz, -zy)
        b1 = (0.0, zz, -zy)
    elif ay <= az:  # e = y: (-zz, 0, zx)
        b1 = (-zz, 0.0, zx)
    else:  # e = z: (zy, -zx, 0)
        b1 = (zy, -zx, 0.0)
    n = math.sqrt(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2])
    ux, uy, uz = b1[0] / n, b1[1] / n, b1[2] / n
    return np.array([[ux, uy, uz], [zy * uz - zz * uy, zz * ux - zx * uz, zx * uy - zy * ux]])


def _chart(Bt: np.ndarray, z: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Chart of S^2 at z: ``theta / sin(theta) B^T a`` (the log map), for a (k, 3)."""
    w = a @ Bt.T
    s = np.sqrt(np.sum(w * w, axis=-1))
    theta = np.arctan2(s, a @ z)
    ok = s > 1e-12
    return w * np.where(ok, theta / np.where(ok, s, 1.0), 1.0)[..., None]


def _axis_residual(z: np.ndarray, a: np.ndarray) -> tuple[float, float, list[list[float]]]:
    """EKF axis residual in plain floats: ``y = -chart_z(a)`` (2) and the rows of ``-J [a]x``,
    so that ``H_axis = rows @ R`` (``d a / d dtheta = -[a]x R``; row j of ``-J [a]x`` is
    ``a x J_j``). With ``w = B^T a``, ``s = |w|``, ``c = z.a``, ``theta = atan2(s, c)``:
    ``chart = (theta/s) w`` and ``J = d chart / d a = (theta/s) B^T
    + w [((s c - theta)/s^3) w^T B^T - z^T]``."""
    zx, zy, zz = z.tolist()
    ax, ay, az = a.tolist()
    if abs(zx) <= abs(zy) and abs(zx) <= abs(zz):  # b1 = z x e / |z x e| (as in _basis)
        b = (0.0, zz, -zy)
    elif abs(zy) <= abs(zz):
        b = (-zz, 0.0, zx)
    else:
        b = (zy, -zx, 0.0)
    nb = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    ux, uy, uz = b[0] / nb, b[1] / nb, b[2] / nb
    vx, vy, vz = zy * uz - zz * uy, zz * ux - zx * uz, zx * uy - zy * ux  # b2 = z x b1
    w0 = ux * ax + uy * ay + uz * az
    w1 = vx * ax + vy * ay + vz * az
    c = zx * ax + zy * ay + zz * az
    s = math.hypot(w0, w1)
    theta = math.atan2(s, c)
    if s < 1e-8:
        r = 1.0
        J = ((ux, uy, uz), (vx, vy, vz))
    else:
        r = theta / s
        k = (s * c - theta) / (s * s * s)
        dx_ = k * (w0 * ux + w1 * vx) - zx
        dy_ = k * (w0 * uy + w1 * vy) - zy
        dz_ = k * (w0 * uz + w1 * vz) - zz
        J = ((r * ux + w0 * dx_, r * uy + w0 * dy_, r * uz + w0 * dz_),
             (r * vx + w1 * dx_, r * vy + w1 * dy_, r * vz + w1 * dz_))
    rows = [[ay * jz - az * jy, az * jx - ax * jz, ax * jy - ay * jx] for jx, jy, jz in J]
    return -r * w0, -r * w1, rows


# --- data of one step -------------------------------------------------------------------------
class MotionKind(Enum):
    """Where a frame's motion came from."""

    NONE = "none"  #: first frame: no motion
    EVO = "evo"  #: an accepted EVO increment
    VELOCITY = "velocity"  #: the velocity model (tracking loss, segment start, outlier frame)


@dataclass(frozen=True, slots=True, eq=False)
class EvoSpan:
    """An EVO increment ``(dR, dp) = T_VB(ref)^-1 T_VB(i)`` over more than one frame, from the
    last accepted EVO frame (time ``t_ref``): across skipped outlier frames, or across a
    tracking loss (``bridge``: it then also carries EVO's relocalization error)."""

    dR: np.ndarray
    dp: np.ndarray
    phi: np.ndarray
    t_ref: float
    frames: int
    bridge: bool


@dataclass(frozen=True, slots=True, eq=False)
class Motion:
    """Body motion from the previous frame to this one: ``T <- T (dR, dp)``; ``phi = Log dR``;
    ``q`` the process-noise variances (6,) of ``[dtheta, dp]``; ``span`` the EVO increment from
    the last accepted frame when it covers more than this frame (see :class:`EvoSpan`)."""

    dR: np.ndarray
    dp: np.ndarray
    phi: np.ndarray
    q: np.ndarray
    kind: MotionKind
    outlier: bool = False
    span: EvoSpan | None = None

    def back(self, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """The motion from ``beta`` intervals before the frame to the frame, inverted:
        ``D = (Exp(-beta phi), -beta dR^T dp)`` (constant body twist over the interval)."""
        return so3_exp(-beta * self.phi), (-beta) * (self.dp @ self.dR)


@dataclass(frozen=True, slots=True, eq=False)
class MotionState:
    """The EVO front-end: last frame time and index; the last accepted EVO frame (body pose in
    V, kept across tracking losses) and whether EVO has tracked without a break since it; the
    motion the velocity model applied since it; the smoothed and the last accepted twist."""

    t: float | None = None
    i: int = 0
    ref_R: np.ndarray | None = None
    ref_p: np.ndarray | None = None
    ref_t: float = 0.0
    ref_i: int = 0
    tracking: bool = False  #: EVO tracked every frame since the reference
    acc_R: np.ndarray | None = None  #: None: nothing applied since the reference
    acc_p: np.ndarray | None = None
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: body rate (rad/s)
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: body velocity (m/s)
    twist_known: bool = False
    t_last_evo: float = 0.0
    outlier_run: int = 0
    last_omega: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: last accepted rate
    last_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True, slots=True, eq=False)
class MagSample:
    """A magnetic sample ready for the update: measured ``z_p`` (W), unit ``z_m`` (W), the
    compensated body lever arm ``lever`` and axis ``axis``, and extra variances (pos, axis)."""

    z_p: np.ndarray
    z_m: np.ndarray
    lever: np.ndarray
    axis: np.ndarray
    extra_var: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class FilterState:
    """Nominal pose ``T_WB = (R, p)``, error covariance ``P`` (order ``[dtheta_B, dp_W]``) and
    the gating memory (consecutive rejected innovations)."""

    R: np.ndarray
    p: np.ndarray
    P: np.ndarray
    n_rejected: int = 0
    rejected: tuple[np.ndarray, ...] = ()


# --- EVO front-end ----------------------------------------------------------------------------
def _velocity_motion(ms: MotionState, t: float, dt: float, cfg: FilterConfig) -> Motion:
    """Velocity model over dt: ``dT = (Exp(omega k dt), v k dt)``, k = exp(-t_loss / decay)."""
    k = math.exp(-(t - ms.t_last_evo) / cfg.velocity_decay_s) if ms.twist_known else 0.0
    phi = ms.omega * (k * dt)
    qr, qt = cfg.loss_rot_sigma_rad_sqrt_s ** 2 * dt, cfg.loss_trans_sigma_m_sqrt_s ** 2 * dt
    return Motion(so3_exp(phi), ms.vel * (k * dt), phi, np.array([qr, qr, qr, qt, qt, qt]),
                  MotionKind.VELOCITY)


def advance_motion(ms: MotionState, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None,
                   cfg: FilterConfig, q_evo: np.ndarray) -> tuple[MotionState, Motion]:
    """One camera frame through the EVO front-end: (new front-end state, motion to apply).

    ``R_VB, p_VB`` is the frame's body pose in V (None when EVO lost track); ``q_evo`` the
    per-frame EVO process-noise variances (6,).
    """
    i = ms.i
    tracked = R_VB is not None
    if ms.t is None:  # first frame
        zero = np.zeros(3)
        new = MotionState(t, i + 1, R_VB, p_VB, t, i, tracked)
        return new, Motion(_I3, zero, zero, np.zeros(6), MotionKind.NONE)
    dt = t - ms.t
    if not tracked:  # tracking loss: velocity model, the reference is kept for a bridge
        return replace(ms, t=t, i=i + 1, tracking=False, outlier_run=0), \
            _velocity_motion(ms, t, dt, cfg)
    if ms.ref_R is None:  # EVO tracks for the first time: a segment starts here
        return replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i, tracking=True,
                       acc_R=None, acc_p=None), _velocity_motion(ms, t, dt, cfg)
    # candidate increment from the reference frame: dT = T_VB(ref)^-1 T_VB(i)
    dR = ms.ref_R.T @ R_VB
    dp = (p_VB - ms.ref_p) @ ms.ref_R
    span, k = t - ms.ref_t, i - ms.ref_i
    phi = so3_log(dR)
    if not ms.tracking:  # first frame after a loss: a new segment; the increment may bridge it
        m = _velocity_motion(ms, t, dt, cfg)
        bridge = EvoSpan(dR, dp, phi, ms.ref_t, k, True)
        new = replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i, tracking=True,
                      acc_R=None, acc_p=None)
        return new, Motion(m.dR, m.dp, m.phi, m.q, m.kind, False, bridge)
    outlier = False
    if ms.twist_known:
        # against the last accepted increment's rates (constant velocity over one frame)
        pr, pt = ms.last_omega * span, ms.last_vel * span
        dev_r, dev_t = phi - pr, dp - pt
        f = cfg.evo_outlier_frac
        outlier = (math.sqrt(dev_r @ dev_r) > cfg.evo_outlier_rot_rad * k + f * math.sqrt(pr @ pr)
                   or math.sqrt(dev_t @ dev_t) > cfg.evo_outlier_trans_m * k
                   + f * math.sqrt(pt @ pt))
    if outlier:
        m = _velocity_motion(ms, t, dt, cfg)
        m = Motion(m.dR, m.dp, m.phi, m.q, m.kind, True)
        if ms.outlier_run < cfg.evo_max_outlier_run:  # skip this frame, keep the reference
            if ms.acc_R is None:
                acc_R, acc_p = m.dR, m.dp
            else:
                acc_R, acc_p = ms.acc_R @ m.dR, ms.acc_p + ms.acc_R @ m.dp
            return replace(ms, t=t, i=i + 1, acc_R=acc_R, acc_p=acc_p,
                           outlier_run=ms.outlier_run + 1), m
        # EVO keeps the jump: restart the segment here; the increment may still bridge the
        # skipped frames (fast motion) unless the filter finds it inconsistent (a real jump)
        m = Motion(m.dR, m.dp, m.phi, m.q, m.kind, True, EvoSpan(dR, dp, phi, ms.ref_t, k, True))
        return replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i,
                       acc_R=None, acc_p=None, outlier_run=0), m
    # accepted: twist by exponential average of the increment's rates
    a = 1.0 - math.exp(-span / cfg.velocity_smoothing_s) if ms.twist_known else 1.0
    rate_w, rate_v = phi / span, dp / span
    omega = ms.omega + a * (rate_w - ms.omega)
    vel = ms.vel + a * (rate_v - ms.vel)
    new = MotionState(t, i + 1, R_VB, p_VB, t, i, True, None, None, omega, vel, True, t, 0,
                      rate_w, rate_v)
    if ms.acc_R is None:
        return new, Motion(dR, dp, phi, q_evo * k, MotionKind.EVO)
    # after skipped frames: from the current state, acc^-1 dT (acc: what the velocity model did)
    mR = ms.acc_R.T @ dR
    mp = ms.acc_R.T @ (dp - ms.acc_p)
    return new, Motion(mR, mp, so3_log(mR), q_evo * k, MotionKind.EVO, False,
                       EvoSpan(dR, dp, phi, ms.ref_t, k, False))


def compensate(motion: Motion, beta: float, p_BM: np.ndarray, m_B: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Effective lever arm and axis of a sample ``beta`` frame-intervals before the frame:
    ``D = (Exp(-beta phi), -beta dR^T dp)``, ``l = t_D + R_D p_BM``, ``b = R_D m_B``."""
    if beta == 0.0 or motion.kind is MotionKind.NONE:
        return p_BM, m_B
    R_D, t_D = motion.back(beta)
    return t_D + R_D @ p_BM, R_D @ m_B


# --- the two cores ----------------------------------------------------------------------------
class _Core:
    """What differs between EKF and UKF: the covariance prediction and the update proposal."""

    def __init__(self, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.m = cfg.mag_dof

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        raise NotImplementedError

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        """The joint update of ``fs`` by ``samples`` (stacked, diagonal noise ``r``), not
        applied; ``nis`` is the joint ``y^T S^-1 y``."""
        raise NotImplementedError


class _EkfCore(_Core):
    """Error-state EKF: analytic Jacobians, filterpy's linear predict and Joseph update."""

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        R = fs.R
        F = _I6.copy()
        F[:3, :3] = m.dR.T  # dtheta' = dR^T dtheta
        F[3:, :3] = _hat(R @ m.dp) @ R  # dp' = dp - R [dp]x dtheta = dp - [R dp]x R dtheta
        F[3:, :3] *= -1.0
        P = kf_predict(fs.P, F, np.diag(m.q))
        return FilterState(R @ m.dR, fs.p + R @ m.dp, P, fs.n_rejected, fs.rejected)

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        R, p, m = fs.R, fs.p, self.m
        k = len(samples)
        H = self._template(k)
        y = np.empty(m * k)
        rows: list[list[float]] = []  # d h / d dtheta before the common right factor R
        for j, s in enumerate(samples):
            o = j * m
            Rl = R @ s.lever
            y[o:o + 3] = s.z_p - p - Rl  # p_WM = p + R l
            lx, ly, lz = Rl.tolist()
            # d(R Exp(dth) l)/d dth = -R [l]x = -[R l]x R
            rows += [[0.0, lz, -ly], [-lz, 0.0, lx], [ly, -lx, 0.0]]
            if m == 5:
                y0, y1, axis_rows = _axis_residual(s.z_m, R @ s.axis)  # m_W = R b, z = 0
                y[o + 3] = y0
                y[o + 4] = y1
                rows += axis_rows
        H[:, :3] = np.array(rows) @ R
        return kf_update(fs.P, y, H, r)

    def _template(self, k: int) -> np.ndarray:
        """H for k samples with the constant part (d p_WM / d dp = I) filled in."""
        t = self._templates.get(k)
        if t is None:
            m = self.m
            t = np.zeros((m * k, 6))
            for j in range(k):
                t[j * m:j * m + 3, 3:] = _I3
            self._templates[k] = t
        return t.copy()

    _templates: dict[int, np.ndarray]

    def __init__(self, cfg: FilterConfig) -> None:
        super().__init__(cfg)
        self._templates = {}


def _x_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    """Weighted mean on SO(3) x R^3 in the chart at the nominal: rotations by two Gauss-Newton
    steps of the Frechet mean ``mu <- mu Exp(sum_i W_i Log(Exp(mu)^T Exp(th_i)))``."""
    out = np.empty(sigmas.shape[1])
    out[3:] = Wm @ sigmas[:, 3:]
    th = sigmas[:, :3]
    mu = Wm @ th
    n = (len(th) - 1) // 2
    if not np.any(th[0]) and not np.any(th[1:n + 1] + th[n + 1:]):
        # pairs Exp(u), Exp(-u) of equal weight around the identity: by symmetry the Frechet
        # mean is the identity (each pair's Log terms cancel at mu = 0)
        out[:3] = 0.0
        return out
    Rs = _exp_batch(th)
    for _ in range(2):
        E = so3_exp(mu)
        d = Wm @ _log_batch(np.einsum("ji,kjl->kil", E, Rs))
        mu = so3_log(E @ so3_exp(d))
    out[:3] = mu
    return out


def _residual_x(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` on SO(3) x R^3 (both in the chart at the nominal): ``Log(Exp(b)^T Exp(a))``
    for the rotation, difference for the position; broadcasts over rows of a."""
    a2 = np.atleast_2d(a)
    b = np.asarray(b)
    out = np.empty_like(a2)
    out[:, 3:] = a2[:, 3:] - b[..., 3:]
    b_th = b[..., :3].reshape(-1, 3)[0]
    if not np.any(b_th):  # the chart origin: Log(Exp(a)) = a
        out[:, :3] = a2[:, :3]
    else:
        out[:, :3] = _log_batch(np.einsum("ji,kjl->kil", so3_exp(b_th), _exp_batch(a2[:, :3])))
    return out if a.ndim == 2 else out[0]


def _z_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    """Measurement mean: position and axis-chart coordinates are Euclidean (the chart is fixed
    at the measured axis), so the weighted average."""
    return Wm @ sigmas


def _residual_z(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Measurement residual in the same fixed chart: a difference."""
    return a - b


class _UkfCore(_Core):
    """Manifold-aware UKF: sigma points on the tangent space at the nominal, through filterpy."""

    def __init__(self, cfg: FilterConfig) -> None:
        super().__init__(cfg)
        self.ukf = TangentUKF(6, alpha=cfg.ukf_alpha, beta=cfg.ukf_beta, kappa=cfg.ukf_kappa,
                              x_mean_fn=_x_mean, residual_x=_residual_x,
                              z_mean_fn=_z_mean, residual_z=_residual_z)

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        R, dR, dp = fs.R, m.dR, m.dp
        Rdp = R @ dp

        def fx(sig: np.ndarray) -> np.ndarray:
            # sigma pose (R Exp(th), p + dpos) moved by (dR, dp), in the chart at (R dR, p + R dp):
            # th' = dR^T th,  dpos' = dpos + R Exp(th) dp - R dp
            out = np.empty_like(sig)
            out[:, :3] = sig[:, :3] @ dR
            out[:, 3:] = sig[:, 3:] + _rotate_batch(sig[:, :3], dp) @ R.T - Rdp
            return out

        xm, P = self.ukf.predict(fs.P, fx, np.diag(m.q))
        pred = FilterState(R @ dR, fs.p + Rdp, P, fs.n_rejected, fs.rejected)
        return _inject(pred, xm, P)

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        R, p, m = fs.R, fs.p, self.m
        k = len(samples)
        if m == 5:
            V = np.array([v for s in samples for v in (s.lever, s.axis)])  # (2k, 3)
            Z = np.array([s.z_m for s in samples])
            Bt = np.array([_basis(z) for z in Z])  # (k, 2, 3)
        else:
            V = np.array([s.lever for s in samples])

        def hx(sig: np.ndarray) -> np.ndarray:
            # per sample: p + dp + R Exp(th) l, and chart_{z_m}(R Exp(th) b)
            rot = _rotate_many(sig[:, :3], V) @ R.T  # (n_sigma, 2k or k, 3)
            if m == 3:
                return (p + sig[:, None, 3:] + rot).reshape(len(sig), 3 * k)
            out = np.empty((len(sig), k, 5))
            out[:, :, :3] = p + sig[:, None, 3:] + rot[:, 0::2]
            a = rot[:, 1::2]  # (n_sigma, k, 3)
            w = np.einsum("skd,kjd->skj", a, Bt)
            s_ = np.sqrt(np.einsum("skj,skj->sk", w, w))
            theta = np.arctan2(s_, np.einsum("skd,kd->sk", a, Z))
            ok = s_ > 1e-12
            out[:, :, 3:] = w * np.where(ok, theta / np.where(ok, s_, 1.0), 1.0)[:, :, None]
            return out.reshape(len(sig), 5 * k)

        z = np.concatenate([np.concatenate([s.z_p, _ZERO2]) if m == 5 else s.z_p
                            for s in samples])
        return self.ukf.update(fs.P, z, np.diag(r), hx)


_ZERO2 = np.zeros(2)

#: Below this rotation correction (rad) the reset Jacobian differs from I by < 5e-4: skipped.
_RESET_JACOBIAN_MIN_RAD = 1e-3


def _inject(fs: FilterState, dx: np.ndarray, P: np.ndarray) -> FilterState:
    """Reset: ``R <- R Exp(dth)``, ``p <- p + dp``, ``P <- G P G^T`` with
    ``G = blockdiag(I - [dth/2]x, I)`` (for |dth| >= 1e-3 rad); P symmetrized."""
    dth = dx[:3]
    t2 = float(dth @ dth)
    R = fs.R
    if t2 > 0.0:
        R = R @ so3_exp(dth)
        if t2 >= _RESET_JACOBIAN_MIN_RAD ** 2:
            G = _I6.copy()
            G[:3, :3] -= 0.5 * _hat(dth)
            P = G @ P @ G.T
    return FilterState(R, fs.p + dx[3:], 0.5 * (P + P.T), fs.n_rejected, fs.rejected)


# --- one filter, frame by frame ---------------------------------------------------------------
@dataclass
class _Counters:
    mag_accepted: int = 0
    mag_rejected: int = 0
    mag_recoveries: int = 0
    mag_dropped_late: int = 0
    mag_numerical: int = 0
    pd_repairs: int = 0
    evo_frames: int = 0
    velocity_frames: int = 0
    evo_outliers: int = 0
    replays: int = 0
    bridges: int = 0
    bridges_rejected: int = 0
    mag_axis_flips: int = 0
    mag_delayed: int = 0
    mag_taken_back: int = 0
    nis_sum: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        n = d.pop("nis_sum")
        d["mean_nis_accepted"] = n / self.mag_accepted if self.mag_accepted else math.nan
        return d


def _finite(step: GaussianStep) -> bool:
    return math.isfinite(step.nis + float(step.dx.sum()) + float(step.P.sum()))


class _Engine:
    """Processes camera frames with the magnetic samples released at them; holds the current
    (front-end, filter) state, each step a pure function of the previous one.

    The samples of one frame are applied as one stacked update (the same posterior as applying
    them one after the other, in the linear case) when each passes its own gate; otherwise they
    are applied one by one, each gated against the state the previous one left.
    """

    def __init__(self, core: _Core, cfg: FilterConfig, calib: Calibration,
                 initial_pose: Pose | None) -> None:
        self.core, self.cfg = core, cfg
        self.p_BM = np.asarray(calib.p_BM_m, dtype=np.float64)
        self.m_B = np.asarray(calib.m_B, dtype=np.float64)
        nm: NoiseModel = calib.noise
        se = cfg.evo_noise_scale
        qr, qt = (se * nm.evo_rot_rad) ** 2, (se * nm.evo_trans_m) ** 2
        self.q_evo = np.array([qr, qr, qr, qt, qt, qt])
        self.var_pos = (cfg.mag_pos_noise_scale * nm.mag_pos_m) ** 2
        self.var_axis = (cfg.mag_axis_noise_scale * nm.mag_axis_rad) ** 2
        self.gate = cfg.gate_threshold()
        self._tilt = _I3 - np.outer(self.m_B, self.m_B)  #: projector normal to m_B (body)
        self.ms = MotionState()
        self.fs: FilterState | None = None
        rr, rt = cfg.reloc_rot_sigma_rad ** 2, cfg.reloc_trans_sigma_m ** 2
        self.reloc = np.array([rr, rr, rr, rt, rt, rt])
        self.gate_bridge = float(chi2.ppf(cfg.bridge_gate_probability, 5))
        self._bridge_T = np.zeros((5, 6))  # error [dtheta, dp] -> [tilt (2), dp]
        self._bridge_T[:2, :3] = _basis(self.m_B)
        self._bridge_T[2:, 3:] = _I3
        self._bridge_noise = np.diag([self.var_axis] * 3 + [self.var_pos] * 3)
        self.snap: FilterState | None = None  #: state at the last accepted EVO frame
        self.snap_t = 0.0
        self.hist: list[tuple[float, list[tuple[float, np.ndarray, np.ndarray]]]] = []
        self.initial_pose = initial_pose
        self.counters = _Counters()
        self.guard = MagGuard(self.p_BM, nm.mag_pos_m, GuardConfig(enabled=cfg.mag_guard))
        #: (t, dead-reckoned R, p, accumulated process noise) per frame, for delayed samples:
        #: the motions applied, composed (no updates), so that relative motions between two
        #: frames do not change when later samples correct the state
        self.past: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray, FilterState]] = \
            deque()
        self._dr_R, self._dr_p = _I3.copy(), np.zeros(3)
        self._snap_dr = (_I3.copy(), np.zeros(3))
        self._qsum = np.zeros(6)
        self._t_now = 0.0
        self._rej_t0: float | None = None
        self._cos_axis = math.cos(cfg.max_axis_residual_rad)

    # -- public step -------------------------------------------------------------------------
    def frame(self, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None,
              mags: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> FilterState | None:
        """One frame at camera time t: EVO motion, predict, then the samples ``(t_cam, p_W,
        m_W)`` with ``t_cam <= t`` in time order. Returns the filter state (None: not started).

        When EVO's increment spans more than this frame (skipped outlier frames, or a tracking
        loss bridged by the increment across it), the frames since the last accepted EVO frame
        are re-filtered from its saved state with that increment: the poses already reported
        stay as they were (causal), the state from now on has EVO's rotation (roll) back.
        """
        t_prev = self.ms.t
        self._t_now = t
        self.guard.frame(t, R_VB, p_VB)
        mags = self.guard.samples(mags)
        if self.guard.new_stuck is not None:
            self._take_back(self.guard.new_stuck)
            self.guard.new_stuck = None
        delayed = [m for m in mags if t - m[0] > self.cfg.max_mag_lag_s]
        if delayed:
            mags = [m for m in mags if t - m[0] <= self.cfg.max_mag_lag_s]
        self.ms, motion = advance_motion(self.ms, t, R_VB, p_VB, self.cfg, self.q_evo)
        if motion.kind is not MotionKind.NONE:  # the dead-reckoned chain of the motions
            self._dr_p = self._dr_p + self._dr_R @ motion.dp
            self._dr_R = self._dr_R @ motion.dR
        c = self.counters
        if motion.kind is MotionKind.EVO:
            c.evo_frames += 1
        elif motion.kind is MotionKind.VELOCITY:
            c.velocity_frames += 1
            c.evo_outliers += motion.outlier
        span = motion.span
        replay = (span is not None and self.snap is not None and self.fs is not None
                  and (not span.bridge or self.cfg.bridge_losses)
                  and t - self.snap_t <= self.cfg.max_bridge_s
                  and abs(span.t_ref - self.snap_t) < 1e-12)
        if replay and not span.bridge:
            fs = self._replay(span, t, mags)
            c.replays += 1
        else:
            fs = self._causal(motion, t, t_prev, mags)
            if replay and span.bridge:
                if self._bridge_consistent(fs, span):
                    fs = self._replay(span, t, mags)
                    c.bridges += 1
                    sR, sp = self._snap_dr  # the motion since the snapshot is EVO's span now
                    self._dr_R, self._dr_p = sR @ span.dR, sp + sR @ span.dp
                else:
                    c.bridges_rejected += 1
        if fs is not None and delayed:
            fs = self._delayed(fs, t, delayed)
        elif delayed:
            c.mag_dropped_late += len(delayed)
        if fs is not None:  # once per frame: P symmetric positive-definite, repaired if not
            P, repaired = ensure_pd(fs.P)
            if repaired:
                c.pd_repairs += 1
                fs = FilterState(fs.R, fs.p, P, fs.n_rejected, fs.rejected)
        # the state at the last accepted EVO frame, and what came after it, for a replay
        if fs is not None and self.ms.ref_i == self.ms.i - 1:
            self.snap, self.snap_t, self.hist = fs, t, []
            self._snap_dr = (self._dr_R, self._dr_p)
        elif self.snap is not None:
            self.hist.append((t, list(mags)))
            if t - self.snap_t > self.cfg.max_bridge_s:
                self.snap, self.hist = None, []
        self.fs = fs
        self._qsum = self._qsum + motion.q
        if fs is not None:
            self.past.append((t, self._dr_R, self._dr_p, self._qsum, fs))
            keep = max(self.cfg.max_delay_s, self.cfg.stuck_takeback_s) + 0.1
            while self.past and self.past[0][0] < t - keep:
                self.past.popleft()
        return fs

    def _take_back(self, t_on: float) -> None:
        """The magnetic output was stuck since ``t_on`` (found now): go back to the state of the
        last frame before it (within ``stuck_takeback_s``) and move it by the motion applied
        since (the dead-reckoned chain), its covariance grown by the process noise since; the
        poses already reported stay (causal)."""
        past = self.past
        k = next((j for j in range(len(past) - 1, -1, -1) if past[j][0] < t_on), None)
        if k is None or self.fs is None or len(past) - 1 == k:
            return
        _, Rk, pk, qk, fk = past[k]
        D_R = Rk.T @ self._dr_R
        D_p = Rk.T @ (self._dr_p - pk)
        P = fk.P + np.diag(np.maximum(self._qsum - qk, 0.0))
        self.fs = FilterState(fk.R @ D_R, fk.p + fk.R @ D_p, 0.5 * (P + P.T))
        if self.snap is not None and self.snap_t >= t_on:
            self.snap, self.hist = None, []  # the saved state used stuck samples
        else:  # a replay (bridge) from the saved state goes on without the stuck samples
            self.hist = [(tj, [m for m in ms if m[0] < t_on]) for tj, ms in self.hist]
        self.counters.mag_taken_back += 1

    def _delayed(self, fs: FilterState, t: float,
                 mags: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> FilterState:
        """Samples older than ``max_mag_lag_s``: the pose at the sample's time is ``T_s =
        T_now Dinv``, ``Dinv`` the inverse of the motion the filter applied since then (its
        dead-reckoned chain, interpolated between two past frames; no updates in it, so a
        correction of the current state moves the prediction of every later sample too):
        lever ``t_Dinv + R_Dinv p_BM``, axis ``R_Dinv m_B``, and the process noise accumulated
        since then added to the sample's noise."""
        past = self.past
        for t_s, z_p, z_m in mags:
            if t - t_s > self.cfg.max_delay_s or not past or t_s < past[0][0]:
                self.counters.mag_dropped_late += 1
                continue
            k = next((j for j in range(len(past) - 1, -1, -1) if past[j][0] <= t_s), 0)
            ta, Ra, pa, qa, _ = past[k]
            if k + 1 < len(past):
                tb, Rb, pb, qb, _ = past[k + 1]
                a = (t_s - ta) / (tb - ta) if tb > ta else 0.0
                R_s = Ra @ so3_exp(a * so3_log(Ra.T @ Rb))
                p_s, q_s = pa + a * (pb - pa), qa + a * (qb - qa)
            else:
                R_s, p_s, q_s = Ra, pa, qa
            R_D = self._dr_R.T @ R_s
            lever = self._dr_R.T @ (p_s - self._dr_p) + R_D @ self.p_BM
            dq = np.maximum(self._qsum - q_s, 0.0)
            s = MagSample(z_p, z_m, lever, R_D @ self.m_B, (float(dq[3]), float(dq[0])))
            self.counters.mag_delayed += 1
            fs = self._measure(fs, s)
        return fs

    def _causal(self, motion: Motion, t: float, t_prev: float | None,
                mags: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> FilterState | None:
        """The ordinary step: predict with the frame's motion, update with its samples."""
        fs = self.fs
        if fs is None and self.initial_pose is not None:
            fs = self._init_pose(self.initial_pose)
        elif fs is not None and motion.kind is not MotionKind.NONE:
            fs = self.core.predict(fs, motion)
        dt = 0.0 if t_prev is None else t - t_prev
        samples = self._samples(motion, t, dt, mags)
        if fs is None and samples:  # no initial pose: start from the newest sample
            return self._init_mag(samples[-1])
        return self._update(fs, samples) if samples else fs

    def _samples(self, motion: Motion, t: float, dt: float,
                 mags: Sequence[tuple[float, np.ndarray, np.ndarray]],
                 bridge: tuple[float, float] | None = None) -> list[MagSample]:
        """Compensated samples of one frame (late ones dropped). ``bridge = (t_a, t_b)``: the
        samples lie on an interpolated path across a tracking loss, whose uncertainty (a
        Brownian bridge, ``var = q (t - t_a)(t_b - t) / (t_b - t_a)``) is added to their noise.
        """
        out: list[MagSample] = []
        for t_s, z_p, z_m in mags:
            lag = t - t_s
            if lag > self.cfg.max_mag_lag_s:
                self.counters.mag_dropped_late += 1
                continue
            beta = lag / dt if dt > 0 else 0.0
            lever, axis = compensate(motion, beta, self.p_BM, self.m_B)
            vp, va = (beta * float(motion.q[3]), beta * float(motion.q[0])) if dt > 0 else (0, 0)
            if bridge is not None:
                t_a, t_b = bridge
                u = min(max(t_s - t_a, 0.0), t_b - t_a)
                v = u * (t_b - t_a - u) / (t_b - t_a)
                vp += self.cfg.loss_trans_sigma_m_sqrt_s ** 2 * v
                va += self.cfg.loss_rot_sigma_rad_sqrt_s ** 2 * v
            out.append(MagSample(z_p, z_m, lever, axis, (vp, va)))
        return out

    def _replay(self, span: EvoSpan, t: float,
                mags: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> FilterState:
        """Re-filter from the saved state at ``span.t_ref`` to t, the motion being ``span``
        split at the frame times with a constant body twist (the pieces compose to it exactly:
        piece j = ``(Exp(dtau phi), Exp(-tau_prev phi) dtau dp)``)."""
        assert self.snap is not None
        fs = self.snap
        t_a, T = span.t_ref, t - span.t_ref
        reloc = self.reloc if span.bridge else 0.0
        bridge = (t_a, t) if span.bridge else None
        saved, self.counters = self.counters, _Counters()  # replayed samples are not recounted
        try:
            tau_prev, t_prev = 0.0, t_a
            for t_j, mags_j in [*self.hist, (t, mags)]:
                self._t_now = t_j
                tau = (t_j - t_a) / T
                dtau = tau - tau_prev
                dp = so3_exp(-tau_prev * span.phi) @ (dtau * span.dp)
                piece = Motion(so3_exp(dtau * span.phi), dp, dtau * span.phi,
                               self.q_evo + reloc * dtau, MotionKind.EVO)
                fs = self.core.predict(fs, piece)
                samples = self._samples(piece, t_j, t_j - t_prev, mags_j, bridge)
                if samples:
                    fs = self._update(fs, samples)
                tau_prev, t_prev = tau, t_j
        finally:
            self.counters = saved
        return fs

    def _bridge_consistent(self, fs: FilterState | None, span: EvoSpan) -> bool:
        """Is EVO's increment across the loss consistent with the filter? The pose it predicts
        from the saved state, ``T_ref dT``, against the current one: NIS of the tilt and
        position error with ``Sigma = P_now + P_ref + reloc + R_mag`` (both poses, the
        relocalization error, one magnetic sample's noise) against the bridge gate."""
        assert self.snap is not None
        if fs is None:
            return False
        R_pred = self.snap.R @ span.dR
        p_pred = self.snap.p + self.snap.R @ span.dp
        T = self._bridge_T
        e = T @ np.concatenate([so3_log(fs.R.T @ R_pred), p_pred - fs.p])
        S = T @ (fs.P + self.snap.P + np.diag(self.reloc) + self._bridge_noise) @ T.T
        try:
            nis = float(e @ np.linalg.solve(S, e))
        except np.linalg.LinAlgError:
            return False
        return nis <= self.gate_bridge

    # -- initialisation ----------------------------------------------------------------------
    def _init_pose(self, pose: Pose) -> FilterState:
        P = np.diag([self.cfg.init_rot_sigma_rad ** 2] * 3 + [self.cfg.init_pos_sigma_m ** 2] * 3)
        return FilterState(pose.rotation.as_matrix(), np.array(pose.translation, float), P)

    def _init_mag(self, s: MagSample) -> FilterState:
        """R: the minimal rotation taking b onto z_m; p = z_p - R l; roll variance about m_B."""
        rot, _ = Rotation.align_vectors(s.z_m[None, :], s.axis[None, :])
        R = rot.as_matrix()
        m = self.m_B
        tilt, roll = self.var_axis, self.cfg.init_roll_sigma_rad ** 2
        P = np.zeros((6, 6))
        P[:3, :3] = tilt * (_I3 - np.outer(m, m)) + roll * np.outer(m, m)
        P[3:, 3:] = self.var_pos * _I3
        return FilterState(R, s.z_p - R @ s.lever, P)

    # -- gated updates with recovery ---------------------------------------------------------
    def _noise(self, s: MagSample) -> list[float]:
        """Diagonal of one sample's measurement noise R (5 or 3 values)."""
        vp, va = self.var_pos + s.extra_var[0], self.var_axis + s.extra_var[1]
        return [vp, vp, vp, va, va] if self.cfg.use_mag_axis else [vp, vp, vp]

    def _update(self, fs: FilterState, samples: list[MagSample]) -> FilterState:
        """The frame's samples: jointly when each surely passes its gate, else one by one.

        "Surely": ``y_j^T R_j^-1 y_j <= gate`` bounds the sample's NIS from above
        (``S_jj = H_j P H_j^T + R_j >= R_j``), so no sample the one-by-one path would reject is
        ever accepted jointly; a sample near the gate takes the exact one-by-one path.
        """
        if len(samples) == 1:
            return self._measure(fs, samples[0])
        r = np.array([v for s in samples for v in self._noise(s)])
        step = self.core.propose(fs, samples, r)
        bound = (step.y * step.y / r).reshape(len(samples), -1).sum(axis=1)
        if _finite(step) and bool(np.all(bound <= self.gate)):
            c = self.counters
            c.mag_accepted += len(samples)
            c.nis_sum += step.nis
            return _inject(FilterState(fs.R, fs.p, fs.P), step.dx, step.P)
        for s in samples:
            fs = self._measure(fs, s)
        return fs

    def _measure(self, fs: FilterState, s: MagSample) -> FilterState:
        """One sample, chi-square gated; recovery after agreeing consecutive rejections."""
        c = self.counters
        if self.cfg.use_mag_axis and float(s.z_m @ (fs.R @ s.axis)) < self._cos_axis:
            c.mag_axis_flips += 1  # a flipped axis: rejected, and no evidence for a recovery
            c.mag_rejected += 1
            return fs
        r = np.array(self._noise(s))
        step = self.core.propose(fs, (s,), r)
        if not _finite(step):
            c.mag_numerical += 1
            return fs
        if step.nis <= self.gate:
            c.mag_accepted += 1
            c.nis_sum += step.nis
            self._rej_t0 = None
            return _inject(FilterState(fs.R, fs.p, fs.P), step.dx, step.P)
        c.mag_rejected += 1
        K = self.cfg.recovery_count
        rejected = (fs.rejected + (step.y,))[-K:]
        n_rej = fs.n_rejected + 1
        if fs.n_rejected == 0 or self._rej_t0 is None:
            self._rej_t0 = self._t_now
        if (n_rej >= K and self._t_now - self._rej_t0 >= self.cfg.recovery_min_s
                and self._agree(rejected, r)):
            # the filter is wrong, not the sensor: inflate P by the mean innovation (position;
            # tilt only, as the axis says nothing about roll about m_B), then apply the sample
            y_mean = np.mean(rejected, axis=0)
            P = fs.P.copy()
            P[3:, 3:] += float(y_mean[:3] @ y_mean[:3]) * _I3
            if self.cfg.use_mag_axis:
                P[:3, :3] += float(y_mean[3:] @ y_mean[3:]) * self._tilt
            inflated = FilterState(fs.R, fs.p, P)
            step = self.core.propose(inflated, (s,), r)
            if _finite(step):
                c.mag_recoveries += 1
                self._rej_t0 = None
                return _inject(inflated, step.dx, step.P)
            c.mag_numerical += 1
        return FilterState(fs.R, fs.p, fs.P, n_rej, rejected)

    def _agree(self, ys: tuple[np.ndarray, ...], r: np.ndarray) -> bool:
        """Consecutive rejected innovations agree: each within the gate of their mean under R."""
        Y = np.asarray(ys)
        d = Y - Y.mean(axis=0)
        return bool(np.all(np.sum(d * d / r, axis=1) <= self.gate))


# --- Fuser classes ----------------------------------------------------------------------------
def _mag_arrays(mm: MagMeasurements) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid magnetic samples (W, camera clock) of ``prepare``, time-sorted: (t, p_WM, m_W)."""
    keep = mm.valid & np.isfinite(mm.p_WM).all(axis=1) & np.isfinite(mm.m_W).all(axis=1)
    order = np.argsort(mm.t_cam[keep], kind="stable")
    return mm.t_cam[keep][order], mm.p_WM[keep][order], mm.m_W[keep][order]


class KalmanFuser(CalibratedFuser):
    """Shared parts of :class:`EKF` and :class:`UKF`: configuration, calibration, the loop.

    ``EKF(config, calibrated=True).fit(train).estimate(rec.stripped(), initial_pose=T0)``;
    ``calibration=`` injects a :class:`Calibration` (no fitting needed); ``calibrated=False``
    uses :meth:`Calibration.nominal`.
    """

    causal = True
    _core_cls: type[_Core] = _Core

    def __init__(self, config: FilterConfig | Mapping[str, Any] | None = None, *,
                 calibrated: bool = True, calibration: Calibration | None = None) -> None:
        super().__init__(FilterConfig.from_any(config), calibrated=calibrated,
                         calibration=calibration)

    @property
    def filter_config(self) -> FilterConfig:
        return self.config

    def _engine(self, initial_pose: Pose | None) -> _Engine:
        assert self.calibration is not None
        return _Engine(self._core_cls(self.config), self.config, self.calibration, initial_pose)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first",
                              recording=recording.name)
        n = len(recording.evo)
        if n == 0:
            raise MethodError("recording has no camera frames", recording=recording.name)
        calib = self.calibration
        _check_camera(calib, recording.meta.camera, recording.name)
        prep = prepare(recording, calib)
        skipped = int((recording.evo.valid & ~prep.evo.frame_valid).sum()
                      + (recording.mag.valid & ~prep.mag.valid).sum())
        t_f = recording.frame_times
        R_V = prep.evo.poses_V.rotation.as_matrix()
        p_V = np.asarray(prep.evo.poses_V.translation)
        tracked = prep.evo.frame_valid
        t_m, p_m, m_m = _mag_arrays(prep.mag)
        release = np.searchsorted(t_m, t_f, side="right")  # samples t_cam <= t_i
        eng = self._engine(initial_pose)
        max_var = self.config.max_valid_pos_sigma_m ** 2
        Rs, ps = np.tile(_I3, (n, 1, 1)), np.zeros((n, 3))
        covs = np.tile(_I6, (n, 1, 1))
        valid = np.zeros(n, dtype=bool)
        j = 0
        for i in range(n):
            k = int(release[i])
            mags = [(float(t_m[q]), p_m[q], m_m[q]) for q in range(j, k)]
            j = k
            ok = bool(tracked[i])
            fs = eng.frame(float(t_f[i]), R_V[i] if ok else None, p_V[i] if ok else None, mags)
            if fs is not None:
                Rs[i], ps[i], covs[i] = fs.R, fs.p, fs.P
                # vouched for unless its position is that uncertain (no sensor for a while)
                valid[i] = float(np.linalg.eigvalsh(fs.P[3:, 3:])[-1]) <= max_var
        info = self._info(eng, prep.clock)
        info["skipped"] = skipped
        return _estimate_from(self.name, recording.name, t_f, Rs, ps, covs, valid, info)

    def _info(self, eng: _Engine, clock: ClockModel) -> dict[str, Any]:
        assert self.calibration is not None
        return {"calibrated": self.calibration.calibrated, "clock_offset_s": clock.offset_s,
                "clock_drift": clock.drift, "covariance_order": "dtheta_body, dp_world",
                **eng.counters.to_dict(), **eng.guard.counters,
                "config": self.config.to_dict()}

    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None, clock: ClockModel | None = None) -> FilterStream:
        """A streaming form: push ``evo`` and ``mag`` measurements in time order.

        The camera (hand-eye, EVO scale) and the magnetic clock come from ``recording`` (its
        ``meta.camera`` and ``baselines.calibration.clock_for``) or are given; without either,
        the camera is unknown (identity hand-eye) and the clock raw.
        """
        if not self._fitted or self.calibration is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first")
        if recording is not None:
            camera = recording.meta.camera if camera is None else camera
            clock = clock_for(self.calibration, recording) if clock is None else clock
        _check_camera(self.calibration, camera or "", None)
        return FilterStream(self._engine(initial_pose), self.calibration, camera=camera or "",
                            clock=clock or ClockModel())


def _check_camera(calib: Calibration, camera: str, recording: str | None) -> None:
    """A calibrated filter needs the camera's hand-eye and scale: refuse an unknown camera."""
    if calib.calibrated and calib.T_BC and camera not in calib.T_BC:
        raise MethodError(f"camera '{camera}' has no hand-eye calibration (known: "
                          f"{', '.join(sorted(calib.T_BC))}); pass the recording or its camera",
                          recording=recording)


def _estimate_from(method: str, recording: str, t: np.ndarray, Rs: np.ndarray, ps: np.ndarray,
                   covs: np.ndarray, valid: np.ndarray, info: dict[str, Any]) -> Estimate:
    q = Rotation.from_matrix(Rs).as_quat()
    traj = Trajectory(t, ps, q, covariances=covs, name=method, recording=recording)
    return Estimate(method, recording, traj, valid, 0.0, 6, info=info)


class EKF(KalmanFuser):
    """``ekf``: error-state extended Kalman filter on SE(3) (filterpy predict / Joseph update)."""

    name = "ekf"
    _core_cls = _EkfCore


class UKF(KalmanFuser):
    """``ukf``: unscented Kalman filter on SE(3), sigma points on the tangent space at the
    nominal pose, manifold mean and residual (filterpy ``UnscentedKalmanFilter``)."""

    name = "ukf"
    _core_cls = _UkfCore


class FilterStream(StreamingFuser):
    """EKF/UKF one measurement at a time (the streaming form of :class:`KalmanFuser`).

    ``evo`` samples (pose of C in V, 7 values) make frames; ``mag`` samples (p_S, m_S: 6 values,
    magnetic clock) are mapped into W and onto the camera clock and held until the first frame
    at or after them (a sample arriving after its frame was processed goes to the next frame,
    its compensation extrapolated; older than ``max_mag_lag_s`` it is dropped). Other streams
    are ignored. :meth:`push` returns the pose after each frame (None before the filter starts
    and for non-frame samples); :attr:`state` is the current :class:`FilterState`.
    """

    def __init__(self, engine: _Engine, calib: Calibration, *, camera: str,
                 clock: ClockModel) -> None:
        self._engine = engine
        self.clock = clock
        T_CB = calib.hand_eye(camera).inv()
        self._R_CB = T_CB.rotation.as_matrix()
        self._t_CB = np.array(T_CB.translation, dtype=np.float64)
        self._scale = calib.scale(camera)
        self._R_WS = calib.T_WS.rotation.as_matrix()
        self._t_WS = np.array(calib.T_WS.translation, dtype=np.float64)
        self._pending: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._t_last: float | None = None
        self._repeats = RepeatFilter()
        #: samples flagged valid that could not be used (bad values, repeats, bad timestamps):
        #: skipped, never raised, never fed to the filter
        self.skipped = 0

    @property
    def state(self) -> FilterState | None:
        return self._engine.fs

    @property
    def counters(self) -> dict[str, Any]:
        return {**self._engine.counters.to_dict(), **self._engine.guard.counters,
                "skipped": self.skipped}

    def push(self, m: Measurement) -> Pose | None:
        if m.stream == "mag":
            self._push_mag(m)
            return None
        if m.stream != "evo":
            return None
        t = sample_time(m)
        if not math.isfinite(t):
            self.skipped += 1  # a frame without a usable time: nothing to report it at
            return None
        if self._t_last is not None and not t > self._t_last:
            raise MethodError(f"evo sample at t = {m.t!r} s is not after the previous frame",
                              stream="evo")
        self._t_last = t
        repeated = self._repeats.repeats("evo", m.values)
        v = clean_sample("evo", m.values) if m.valid else None
        if m.valid and (v is None or repeated):
            self.skipped += 1  # a bad or frozen sample: this frame is untracked
            v = None
        R_VB = p_VB = None
        if v is not None:
            R_VC = Rotation.from_quat(v[3:7]).as_matrix()
            R_VB = R_VC @ self._R_CB  # T_VB = T_VC(t / s) T_BC^-1
            p_VB = R_VC @ self._t_CB + v[:3] / self._scale
        ready = [s for s in self._pending if s[0] <= t]
        self._pending = [s for s in self._pending if s[0] > t]
        fs = self._engine.frame(t, R_VB, p_VB, ready)
        if fs is None:
            return None
        return Pose(fs.p.copy(), Rotation.from_matrix(fs.R))

    def _push_mag(self, m: Measurement) -> None:
        skipped, t_mag, v = screened_mag(self._repeats, m)
        self.skipped += skipped
        if v is None:
            return
        t_cam = float(self.clock.mag_to_cam(t_mag))
        p_W = self._R_WS @ v[:3] + self._t_WS
        m_W = self._R_WS @ v[3:6]
        self._pending.append((t_cam, p_W, m_W / math.sqrt(m_W @ m_W)))
        self._pending.sort(key=lambda s: s[0])


