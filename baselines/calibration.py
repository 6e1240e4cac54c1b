"""Calibration of the classical methods from training recordings with ground truth.

What a lab would do with a motion-capture system, in four steps (docs/conventions.md, "Frames"):

1. **Hand-eye and EVO scale, per camera.** Relative motions over pose pairs inside one tracking
   segment: body motion ``A = T_WB(i)^-1 T_WB(j)`` (ground truth), camera motion
   ``B = T_VC(i)^-1 T_VC(j)`` (EVO, translation ``s`` times too long). They satisfy
   ``A X = X B`` with ``X = T_BC``. ``cv2.calibrateHandEye`` gives the rotation (scale-free) from
   chunks of each tracking segment; a linear solve gives translation and scale,
   ``(R_A - I) t_X - R_X t_B / s = -t_A``; a robust least-squares refinement of all seven
   parameters finishes.
2. **Magnetic clocks, per recording (coarse).** Cross-correlation of motion profiles resampled
   on a common 100 Hz grid (``scipy.signal.correlate``, masked and normalized so gaps and
   tracking losses drop out; parabolic peak interpolation). The default profile is the magnet's
   position and axis after a rigid pre-alignment; speed and axis rate (frame-invariant) and
   velocities are options (:class:`ProfileKind`).
3. **Array pose, lever arm, magnet axis and clocks (fine).** Robust least squares of
   ``T_WS p_S = p_WB + R_WB p_BM`` and ``R_WS m_S = R_WB m_B`` with the ground truth interpolated
   at the mapped times ``t_cam = (t_mag - t0) / (1 + d)``, alternating between the spatial
   parameters (shared by all recordings) and each recording's clock (analytic Jacobian, IRLS,
   Gaussian prior on the drift; the drift is held at 0 by default, see
   :attr:`CalibrationConfig.fit_clock_drift`).
4. **Noise levels** from the residuals: EVO per-frame increments, magnetic position and axis.

For a recording without ground truth (a test recording never seen in training),
:func:`estimate_clock_online` finds the clock by the same cross-correlation, between the magnet
as EVO sees it (through the calibrated hand-eye and scale) and the magnetic samples, refined by
least squares with one rigid ``T_SV`` per window (variable projection).

How well a clock can be known is set by the data: the simulator's magnetic errors vary in time
(0.05-1 Hz), which a time shift partly mimics. :func:`clock_oracle_error` measures that limit
(the fit with the true spatial calibration); on the benchmark our errors match it.

``python -m baselines.calibration`` prints the calibration errors on the benchmark's training
split against the simulator's truth.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

import cv2
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import least_squares
from scipy.signal import correlate, correlation_lags
from scipy.spatial.transform import Rotation, Slerp

from fusionlab.errors import MethodError
from fusionlab.geometry import Pose, align_kabsch, angle_between
from fusionlab.types import Recording, Truth

from .calibration_types import Calibration, ClockModel, NoiseModel
from .evo_body import evo_body_increments, evo_body_poses_V

__all__ = [
    "CalibrationError",
    "HandEyeMethod",
    "RobustLoss",
    "CalibrationConfig",
    "ClockSearchConfig",
    "ProfileKind",
    "HandEyeResult",
    "MagneticResult",
    "ClockEstimate",
    "MotionPairs",
    "motion_pairs",
    "calibrate",
    "clock_for",
    "calibrate_hand_eye",
    "calibrate_magnetic",
    "estimate_clock_xcorr",
    "estimate_clock_online",
    "estimate_clock_online_detailed",
    "evo_noise_levels",
    "CalibrationReport",
    "calibration_report",
    "clock_oracle_error",
    "benchmark_calibration",
]


class CalibrationError(MethodError):
    """Training data that cannot be calibrated from (no ground truth, too little motion, ...)."""


class HandEyeMethod(Enum):
    """The solver of ``cv2.calibrateHandEye`` used for the initial hand-eye rotation."""

    TSAI = "tsai"
    PARK = "park"
    HORAUD = "horaud"
    ANDREFF = "andreff"
    DANIILIDIS = "daniilidis"

    @property
    def cv2_flag(self) -> int:
        return int(getattr(cv2, f"CALIB_HAND_EYE_{self.name}"))


class RobustLoss(Enum):
    """The loss of ``scipy.optimize.least_squares`` on residuals normalized by their sigma."""

    LINEAR = "linear"
    HUBER = "huber"
    SOFT_L1 = "soft_l1"
    CAUCHY = "cauchy"


class ProfileKind(Enum):
    """What motion profile the clock cross-correlation compares."""

    POSITION = "position"  #: magnet position and axis components, after a rigid pre-alignment
    VELOCITY = "velocity"  #: their time derivatives, after the same pre-alignment
    SPEED = "speed"  #: speed and axis rate: frame-invariant, no alignment (noisiest)


@dataclass(frozen=True)
class ClockSearchConfig:
    """How motion profiles are built and cross-correlated, and how the offset is refined."""

    profile: ProfileKind = ProfileKind.POSITION
    grid_s: float = 0.01  #: common resampling grid (100 Hz: finer than both sensors)
    smoothing_s: float = 0.05  #: Gaussian kernel sigma (derivative profiles use >= 0.3 s)
    max_offset_s: float = 0.5  #: lags searched: |t0| <= this (DESIGN: tens of ms)
    max_gap_s: float = 0.25  #: a gap in the magnetic stream longer than this cuts the profile
    min_overlap_s: float = 5.0  #: lags whose valid overlap is shorter are not considered
    refine: bool = True  #: online: least-squares refinement after the cross-correlation
    window_s: float = 20.0  #: online refinement: one rigid T_SV per window this long
    fit_drift_online: bool = False  #: online: fit the drift too (with the prior below)
    drift_prior: float = 50e-6  #: 1-sigma prior on the drift (DESIGN: tens of ppm)

    def __post_init__(self) -> None:
        for name in ("grid_s", "smoothing_s", "max_offset_s", "max_gap_s", "window_s",
                     "drift_prior"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ClockSearchConfig.{name} must be > 0, got {v}")


@dataclass(frozen=True)
class CalibrationConfig:
    """Options of :func:`calibrate` (every default is what the benchmark figures used)."""

    #: pose-pair spans (s) for the hand-eye motions; several spans mix short (little drift) and
    #: long (more rotation, better conditioned) motions
    pair_spans_s: tuple[float, ...] = (0.5, 1.0, 2.0)
    pair_stride_s: float = 0.2  #: spacing of the pairs' first frames
    min_pair_rotation_deg: float = 2.0  #: pairs rotating less say little about R_BC
    hand_eye_method: HandEyeMethod = HandEyeMethod.PARK
    cv2_chunk_s: float = 10.0  #: calibrateHandEye runs on chunks of one segment this long
    cv2_stride_s: float = 0.5  #: ... with poses this far apart
    robust_loss: RobustLoss = RobustLoss.HUBER
    robust_scale: float = 2.0  #: loss threshold in sigmas of the normalized residuals
    mag_alternations: int = 3  #: spatial / clock alternations of the magnetic fit
    mag_decimation: int = 4  #: every n-th sample in the spatial fits before the final one
    #: fit each training recording's drift too (with the prior ``clock.drift_prior``). Off by
    #: default: on the benchmark 60-70 s of magnetic data cannot see tens of ppm (the fitted
    #: drifts came out at hundreds of ppm and doubled the clock error on the later test frames)
    fit_clock_drift: bool = False
    clock: ClockSearchConfig = field(default_factory=ClockSearchConfig)

    def __post_init__(self) -> None:
        if not self.pair_spans_s or min(self.pair_spans_s) <= 0:
            raise ValueError(f"pair_spans_s must be positive spans, got {self.pair_spans_s}")
        if not self.pair_stride_s > 0 or not self.cv2_chunk_s > 0 or not self.cv2_stride_s > 0:
            raise ValueError("pair_stride_s, cv2_chunk_s and cv2_stride_s must be > 0")
        if self.mag_decimation < 1:
            raise ValueError(f"mag_decimation must be >= 1, got {self.mag_decimation}")
        if self.mag_alternations < 1:
            raise ValueError(f"mag_alternations must be >= 1, got {self.mag_alternations}")
        if not self.robust_scale > 0:
            raise ValueError(f"robust_scale must be > 0, got {self.robust_scale}")

    def to_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def _plain(x: Any) -> Any:
    """Enums to their values, tuples to lists (JSON-ready)."""
    if isinstance(x, Enum):
        return x.value
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
_MAD_TO_SIGMA = 1.4826  # sigma = 1.4826 MAD for a Gaussian
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))  # median of a 2-D Gaussian norm / sigma


def _robust_sigma(x: np.ndarray, floor: float = 1e-12) -> float:
    """sigma = 1.4826 median|x - median x| over all entries."""
    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return floor
    return max(_MAD_TO_SIGMA * float(np.median(np.abs(x - np.median(x)))), floor)


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges [a, b) of the runs of True in ``valid``."""
    d = np.diff(np.concatenate([[0], np.asarray(valid, dtype=np.int8), [0]]))
    return [(int(a), int(b)) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1),
                                             strict=True)]


def _tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit vector ``u`` to a right-handed frame."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def _check_training(train: Sequence[Recording]) -> None:
    if not train:
        raise CalibrationError("no training recordings to calibrate from")
    for r in train:
        if r.gt is None:
            raise CalibrationError("training recording has no ground truth (gt): calibration "
                                   "needs the motion-capture trajectory", recording=r.name)
        if len(r.gt) != len(r.evo) or not np.allclose(r.gt.t, r.evo.t, rtol=0, atol=1e-9):
            raise CalibrationError("ground truth is not given at the camera frames",
                                   recording=r.name, stream="gt")
        if r.evo.n_valid < 10:
            raise CalibrationError("fewer than 10 valid EVO frames", recording=r.name,
                                   stream="evo")
        if r.mag.n_valid < 10:
            raise CalibrationError("fewer than 10 valid magnetic samples", recording=r.name,
                                   stream="mag")


class _GtInterp:
    """Ground truth at any camera time: cubic spline in position, slerp in rotation."""

    def __init__(self, rec: Recording) -> None:
        gt = rec.gt
        assert gt is not None
        self.t0, self.t1 = float(gt.t[0]), float(gt.t[-1])
        self._t = np.array(gt.t)
        self._p = CubicSpline(gt.t, gt.positions_m, axis=0)
        R = gt.rotations
        self._r = Slerp(gt.t, R)
        # slerp turns at a constant world-frame rate on each interval: w = Log(R_i+1 R_i^-1) / dt
        self._w = (R[1:] * R[:-1].inv()).as_rotvec() / np.diff(self._t)[:, None]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, Rotation]:
        tc = np.clip(t, self.t0, self.t1)
        return self._p(tc), self._r(tc)

    def rates(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velocity and world-frame angular velocity at ``t`` (zero outside the span)."""
        inside = ((t > self.t0) & (t < self.t1))[:, None]
        tc = np.clip(t, self.t0, self.t1)
        k = np.clip(np.searchsorted(self._t, tc, side="right") - 1, 0, len(self._w) - 1)
        return np.where(inside, self._p(tc, 1), 0.0), np.where(inside, self._w[k], 0.0)


# ---------------------------------------------------------------------------------------------
# 1. hand-eye and scale
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MotionPairs:
    """Relative motions of pose pairs (i, j) inside one EVO tracking segment."""

    A: Pose  #: body motions T_B(i)B(j) from ground truth
    B: Pose  #: camera motions T_C(i)C(j) from EVO (translation at EVO scale)
    span: np.ndarray  #: (K,) index of the span (config.pair_spans_s) of each pair
    recording: np.ndarray  #: (K,) index into the recordings list

    def __len__(self) -> int:
        return len(self.span)


def motion_pairs(recordings: Sequence[Recording], spans_s: Sequence[float], stride_s: float,
                 min_rotation_rad: float = 0.0) -> MotionPairs:
    """Pairs ``j = i + span`` within one tracking segment (no pair spans a loss)."""
    A_t, A_q, B_t, B_q, span_id, rec_id = [], [], [], [], [], []
    for r_idx, rec in enumerate(recordings):
        t = rec.frame_times
        evo = rec.evo.poses()
        gt = rec.gt.poses
        for a, b in _segments(rec.evo.valid):
            for s_idx, span in enumerate(spans_s):
                ts = t[a:b]
                starts = np.arange(ts[0], ts[-1] - span + 1e-9, stride_s)
                if starts.size == 0:
                    continue
                i = a + np.searchsorted(ts, starts)
                j = a + np.searchsorted(ts, t[i] + span - 1e-9)
                ok = j < b
                i, j = i[ok], j[ok]
                if i.size == 0:
                    continue
                A = gt[i].inv() @ gt[j]
                B = evo[i].inv() @ evo[j]
                keep = A.rotation.magnitude() >= min_rotation_rad
                A_t.append(A.translation[keep])
                A_q.append(A.rotation.as_quat()[keep])
                B_t.append(B.translation[keep])
                B_q.append(B.rotation.as_quat()[keep])
                span_id.append(np.full(int(keep.sum()), s_idx))
                rec_id.append(np.full(int(keep.sum()), r_idx))
    if not span_id or sum(len(s) for s in span_id) == 0:
        return MotionPairs(Pose.identity(0), Pose.identity(0), np.zeros(0, int), np.zeros(0, int))
    return MotionPairs(
        Pose(np.concatenate(A_t), Rotation.from_quat(np.concatenate(A_q))),
        Pose(np.concatenate(B_t), Rotation.from_quat(np.concatenate(B_q))),
        np.concatenate(span_id), np.concatenate(rec_id))


def _cv2_rotations(recordings: Sequence[Recording], cfg: CalibrationConfig,
                   ) -> tuple[list[Rotation], list[float]]:
    """``cv2.calibrateHandEye`` on chunks of each tracking segment: rotation estimates, weights.

    Within a chunk, ``T_WB(i) T_BC T_VC(i)^-1 = T_WV`` is constant (V is the fixed 'target');
    chunks never cross a tracking loss, whose relocalization jump would break that.
    """
    rots, weights = [], []
    for rec in recordings:
        t = rec.frame_times
        evo, gt = rec.evo.poses(), rec.gt.poses
        for a, b in _segments(rec.evo.valid):
            t_chunks = np.arange(t[a], t[b - 1], cfg.cv2_chunk_s)
            for c0 in t_chunks:
                grid = np.arange(c0, min(c0 + cfg.cv2_chunk_s, t[b - 1] + 1e-9), cfg.cv2_stride_s)
                idx = np.unique(a + np.searchsorted(t[a:b], grid))
                idx = idx[idx < b]
                if idx.size < 4:
                    continue
                g = gt[idx]
                if (g[0].inv() @ g).rotation.magnitude().max() < math.radians(5.0):
                    continue  # too little rotation: the hand-eye rotation is unobservable
                c = evo[idx].inv()  # T_CV(i): the target (V) in the camera
                R_g2b = list(g.rotation.as_matrix())
                t_g2b = list(np.asarray(g.translation)[:, :, None])
                R_t2c = list(c.rotation.as_matrix())
                t_t2c = list(np.asarray(c.translation)[:, :, None])
                try:
                    R, _t = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c,
                                                 method=cfg.hand_eye_method.cv2_flag)
                except cv2.error:
                    continue
                if R is None or not np.isfinite(R).all():
                    continue
                U, _, Vt = np.linalg.svd(R)  # project onto SO(3) (cv2 output is close)
                R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
                rots.append(Rotation.from_matrix(R))
                weights.append(float(idx.size))
    return rots, weights


def _robust_rotation_mean(rots: list[Rotation], weights: list[float]) -> Rotation:
    """Weighted chordal mean, then again without estimates > 3 robust sigmas away."""
    R = Rotation.concatenate(rots)
    w = np.asarray(weights)
    mean = R.mean(weights=w)
    for _ in range(2):
        dev = (mean.inv() * R).magnitude()
        thr = max(3.0 * _MAD_TO_SIGMA * float(np.median(dev)), math.radians(0.5))
        keep = dev <= max(thr, float(np.median(dev)))
        mean = R[keep].mean(weights=w[keep])
    return mean


def _he_residuals(x: np.ndarray, R0: Rotation, pairs: MotionPairs, sig_r: np.ndarray,
                  sig_t: np.ndarray) -> np.ndarray:
    """AX = XB residuals: rotation Log((X B)^-1 A X) / sigma_r, translation / sigma_t."""
    R_X = Rotation.from_rotvec(x[:3]) * R0
    t_X = x[3:6]
    s = math.exp(x[6])
    A, B = pairs.A, pairs.B
    e_r = ((R_X * B.rotation).inv() * A.rotation * R_X).as_rotvec()
    # R_A t_X + t_A - R_X t_B / s - t_X  (np.array: scipy's apply wants writable input)
    e_t = (A.rotation.apply(t_X) + A.translation - R_X.apply(np.array(B.translation)) / s - t_X)
    return np.concatenate([(e_r / sig_r[:, None]).ravel(), (e_t / sig_t[:, None]).ravel()])


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    """``T_BC`` and the EVO scale of one camera, with the fit's diagnostics."""

    camera: str
    T_BC: Pose
    scale: float
    n_pairs: int
    report: dict[str, Any]


def calibrate_hand_eye(recordings: Sequence[Recording], config: CalibrationConfig | None = None,
                       camera: str | None = None) -> HandEyeResult:
    """``T_BC`` and the EVO scale of the camera of ``recordings`` (all from one camera)."""
    cfg = config or CalibrationConfig()
    cam = camera if camera is not None else recordings[0].meta.camera
    where = recordings[0].name
    pairs = motion_pairs(recordings, cfg.pair_spans_s, cfg.pair_stride_s,
                         math.radians(cfg.min_pair_rotation_deg))
    if len(pairs) < 10:
        raise CalibrationError(f"camera '{cam}': only {len(pairs)} usable motion pairs (need 10; "
                               "the body must rotate more)", recording=where)
    rots, weights = _cv2_rotations(recordings, cfg)
    if not rots:
        raise CalibrationError(f"camera '{cam}': cv2.calibrateHandEye found no chunk with enough "
                               "rotation", recording=where)
    R0 = _robust_rotation_mean(rots, weights)
    cv2_spread = float(np.degrees(np.median(
        (R0.inv() * Rotation.concatenate(rots)).magnitude())))

    # linear translation and 1/s: (R_A - I) t_X - R_X t_B u = -t_A  (u = 1/s)
    RA = pairs.A.rotation.as_matrix()
    tB = R0.apply(np.array(pairs.B.translation))
    M = np.concatenate([RA - np.eye(3), -tB[:, :, None]], axis=2)
    sol, *_ = np.linalg.lstsq(M.reshape(-1, 4), -pairs.A.translation.ravel(), rcond=None)
    t0, u0 = sol[:3], sol[3]
    if not u0 > 0:
        raise CalibrationError(f"camera '{cam}': the EVO scale came out non-positive "
                               f"(1/s = {u0:.3g}): EVO and ground truth do not match",
                               recording=where)
    x0 = np.concatenate([np.zeros(3), t0, [math.log(1.0 / u0)]])

    # per-span residual sigmas, then a robust refinement (twice: sigmas from the first fit)
    n_spans = len(cfg.pair_spans_s)
    x = x0
    for _ in range(2):
        raw = _he_residuals(x, R0, pairs, np.ones(len(pairs)), np.ones(len(pairs)))
        e_r = raw[: 3 * len(pairs)].reshape(-1, 3)
        e_t = raw[3 * len(pairs):].reshape(-1, 3)
        sr = np.array([_robust_sigma(e_r[pairs.span == k], 1e-6) for k in range(n_spans)])
        st = np.array([_robust_sigma(e_t[pairs.span == k], 1e-7) for k in range(n_spans)])
        sig_r, sig_t = sr[pairs.span], st[pairs.span]
        res = least_squares(_he_residuals, x, args=(R0, pairs, sig_r, sig_t),
                            loss=cfg.robust_loss.value, f_scale=cfg.robust_scale,
                            x_scale=np.array([1e-3] * 3 + [1e-3] * 3 + [1e-3]), method="trf")
        x = res.x
    R_X = Rotation.from_rotvec(x[:3]) * R0
    T_BC = Pose(x[3:6].copy(), R_X)
    scale = math.exp(x[6])
    raw = _he_residuals(x, R0, pairs, np.ones(len(pairs)), np.ones(len(pairs)))
    e_r = raw[: 3 * len(pairs)].reshape(-1, 3)
    e_t = raw[3 * len(pairs):].reshape(-1, 3)
    report = {
        "n_pairs": len(pairs), "n_cv2_chunks": len(rots),
        "cv2_method": cfg.hand_eye_method.value,
        "cv2_rotation_spread_deg": cv2_spread,
        "refinement_rotation_change_deg": float(np.degrees(np.linalg.norm(x[:3]))),
        "linear_translation_m": t0.tolist(), "linear_scale": float(1.0 / u0),
        "residual_rot_deg_rms": float(np.degrees(_rms(np.linalg.norm(e_r, axis=1)))),
        "residual_trans_mm_rms": float(1e3 * _rms(np.linalg.norm(e_t, axis=1))),
        "residual_rot_deg_sigma": float(np.degrees(_robust_sigma(e_r))),
        "residual_trans_mm_sigma": float(1e3 * _robust_sigma(e_t)),
        "T_BC": {"t": T_BC.translation.tolist(), "q_xyzw": T_BC.quat_xyzw().tolist()},
        "scale": scale,
    }
    return HandEyeResult(cam, T_BC, scale, len(pairs), report)


def evo_noise_levels(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                     scale: Mapping[str, float]) -> dict[str, float]:
    """Per-frame EVO increment noise: residual of ``dT_gt^-1 dT_evo`` per axis (robust sigma)."""
    e_t, e_r = [], []
    for rec in recordings:
        cam = rec.meta.camera
        inc = evo_body_increments(rec.evo, T_BC[cam], scale[cam])
        gt = rec.gt.poses
        ok = inc.inc_valid
        if not ok.any():
            continue
        d_gt = gt[:-1].inv() @ gt[1:]
        idx = np.flatnonzero(ok[1:])
        err = d_gt[idx].inv() @ inc.inc[idx + 1]
        e_t.append(err.translation)
        e_r.append(err.rotation.as_rotvec())
    if not e_t:
        return {"evo_trans_m": float("nan"), "evo_rot_rad": float("nan"),
                "evo_trans_rms_m": float("nan"), "evo_rot_rms_rad": float("nan")}
    et, er = np.concatenate(e_t), np.concatenate(e_r)
    return {"evo_trans_m": _robust_sigma(et), "evo_rot_rad": _robust_sigma(er),
            "evo_trans_rms_m": _rms(et), "evo_rot_rms_rad": _rms(er)}


# ---------------------------------------------------------------------------------------------
# 2. clock by cross-correlation of motion profiles, refined by least squares
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClockEstimate:
    """A clock and how it was found."""

    clock: ClockModel
    coarse_offset_s: float  #: the cross-correlation peak (effective offset over the overlap)
    peak_ncc: float  #: height of the normalized cross-correlation peak (1 = identical shapes)
    n_windows: int = 0  #: rigid-alignment windows of the least-squares refinement (0: none)
    residual_pos_m: float = float("nan")  #: robust sigma of the refinement's position residual

    def to_dict(self) -> dict[str, float]:
        return {"offset_s": self.clock.offset_s, "drift": self.clock.drift,
                "coarse_offset_s": self.coarse_offset_s, "peak_ncc": self.peak_ncc,
                "n_windows": self.n_windows, "residual_pos_m": self.residual_pos_m}


@dataclass(eq=False)
class _Track:
    """The magnet's position and axis on the camera clock, in tracking segments [a, b)."""

    t: np.ndarray
    P: np.ndarray
    M: np.ndarray
    segments: list[tuple[int, int]]

    def __post_init__(self) -> None:
        self.segments = [(a, b) for a, b in self.segments if b - a >= 4]
        self._splines = [(CubicSpline(self.t[a:b], self.P[a:b], axis=0),
                          CubicSpline(self.t[a:b], self.M[a:b], axis=0))
                         for a, b in self.segments]
        self.t0 = np.array([self.t[a] for a, _ in self.segments])
        self.t1 = np.array([self.t[b - 1] for _, b in self.segments])

    def segment_of(self, tq: np.ndarray, margin_s: float = 0.0) -> np.ndarray:
        """Index of the segment holding each time (-1: in a gap or within ``margin_s`` of one)."""
        k = np.searchsorted(self.t0, tq, side="right") - 1
        kk = np.clip(k, 0, max(len(self.t0) - 1, 0))
        ok = (k >= 0) & (tq >= self.t0[kk] + margin_s) & (tq <= self.t1[kk] - margin_s)
        return np.where(ok, k, -1)

    def at(self, tq: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and unit axis at ``tq`` from segment ``seg`` (clamped into it)."""
        P = np.zeros((len(tq), 3))
        M = np.zeros((len(tq), 3))
        for k in np.unique(seg[seg >= 0]):
            sel = seg == k
            tc = np.clip(tq[sel], self.t0[k], self.t1[k])
            sp, sm = self._splines[k]
            P[sel] = sp(tc)
            M[sel] = sm(tc)
        n = np.linalg.norm(M, axis=1, keepdims=True)
        return P, M / np.where(n > 0, n, 1.0)


def _wahba(P: np.ndarray, M: np.ndarray, p: np.ndarray, m: np.ndarray, w_p: float,
           w_m: float) -> Pose:
    """Rigid T minimising w_p sum|T P - p|^2 + w_m sum|R M - m|^2 (centred Kabsch + axes)."""
    mu_P, mu_p = P.mean(axis=0), p.mean(axis=0)
    a = np.concatenate([p - mu_p, m])
    b = np.concatenate([P - mu_P, M])
    w = np.concatenate([np.full(len(p), w_p), np.full(len(m), w_m)])
    R, _ = Rotation.align_vectors(a, b, weights=w)
    return Pose(mu_p - R.apply(mu_P), R)


def _profile(t: np.ndarray, F: np.ndarray, seg: list[tuple[int, int]], k0: int, n: int,
             sigma_s: float, order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Features ``F`` on the grid ``(k0 + k) dt``, Gaussian-smoothed (``order`` 1: derivative).

    Each segment is interpolated linearly onto the grid on its own; the mask drops grid points
    within 3 sigma of a segment end (a relocalization jump or a gap never enters a profile).
    """
    g = (k0 + np.arange(n)) * dt
    out = np.zeros((n, F.shape[1]))
    mask = np.zeros(n, dtype=bool)
    sig = sigma_s / dt
    r = int(math.ceil(3.0 * sig))
    for a, b in seg:
        if b - a < 2:
            continue
        lo = max(int(np.searchsorted(g, t[a], side="left")), 0)
        hi = min(int(np.searchsorted(g, t[b - 1], side="right")), n)
        if hi - lo <= 2 * r + 2:
            continue
        gg = g[lo:hi]
        X = np.column_stack([np.interp(gg, t[a:b], F[a:b, c]) for c in range(F.shape[1])])
        X = gaussian_filter1d(X, sig, axis=0, order=order, mode="nearest")
        out[lo:hi] = X / dt**order
        m = np.ones(hi - lo, dtype=bool)
        m[:r] = False
        m[len(m) - r:] = False
        mask[lo:hi] |= m
    return out, mask


def _gap_segments(t: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) of samples with no gap longer than ``max_gap_s``."""
    if t.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    bounds = np.concatenate([[0], cuts, [t.size]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _masked_ncc(y: np.ndarray, my: np.ndarray, x: np.ndarray, mx: np.ndarray,
                min_overlap: int) -> tuple[np.ndarray, np.ndarray]:
    """Masked normalized cross-correlation ``c(L)`` of ``y[n]`` against ``x[n - L]``.

    Over the overlap of both masks at each lag (Padfield 2012): c = cov(y, x) / (std y std x),
    from six ``scipy.signal.correlate`` products. Returns (lags, c); c = -1 where the overlap is
    shorter than ``min_overlap`` samples.
    """
    fy, fx = my.astype(float), mx.astype(float)

    def corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return correlate(a, b, mode="full", method="fft")

    lags = correlation_lags(len(y), len(x), mode="full")
    N = np.round(corr(fy, fx))
    Sy, Sx = corr(y * fy, fx), corr(fy, x * fx)
    Syy, Sxx = corr(y * y * fy, fx), corr(fy, x * x * fx)
    Sxy = corr(y * fy, x * fx)
    with np.errstate(divide="ignore", invalid="ignore"):
        Nn = np.maximum(N, 1.0)
        cov = Sxy - Sx * Sy / Nn
        var = np.maximum(Syy - Sy**2 / Nn, 0.0) * np.maximum(Sxx - Sx**2 / Nn, 0.0)
        c = cov / np.sqrt(var)
    c[(N < min_overlap) | ~np.isfinite(c)] = -1.0
    return lags, c


def _xcorr_lag(y: np.ndarray, my: np.ndarray, x: np.ndarray, mx: np.ndarray, max_lag: int,
               min_overlap: int) -> tuple[float, float]:
    """Lag in grid steps (parabola through the peak: sub-sample) of the mean feature NCC."""
    total = np.zeros(0)
    lags = np.zeros(0, dtype=int)
    for f in range(y.shape[1]):
        lags, c = _masked_ncc(y[:, f], my, x[:, f], mx, min_overlap)
        total = c if f == 0 else total + c
    total = total / y.shape[1]
    sel = np.abs(lags) <= max_lag
    if not sel.any() or total[sel].max() <= -1.0 + 1e-9:
        return float("nan"), -1.0
    idx = np.flatnonzero(sel)
    k = idx[int(np.argmax(total[idx]))]
    frac = 0.0
    if 0 < k < len(total) - 1 and sel[k - 1] and sel[k + 1]:
        c_m, c_0, c_p = total[k - 1], total[k], total[k + 1]
        den = c_m - 2.0 * c_0 + c_p  # vertex of the parabola: 0.5 (c_- - c_+) / (c_- - 2c + c_+)
        if den < 0 and min(c_m, c_p) > -1.0:
            frac = float(np.clip(0.5 * (c_m - c_p) / den, -0.5, 0.5))
    return float(lags[k] + frac), float(total[k])


def _coarse_lag(track: _Track, t_mag: np.ndarray, p_mag: np.ndarray, m_mag: np.ndarray,
                cfg: ClockSearchConfig, offset_s: float, n_min: int) -> tuple[float, float]:
    """One cross-correlation pass; the magnetic samples pre-aligned at ``offset_s``."""
    kind = cfg.profile
    if kind is ProfileKind.SPEED:
        p, m = p_mag, m_mag
    else:  # rigid pre-alignment of the magnetic samples onto the track at the current offset
        seg = track.segment_of(t_mag - offset_s)
        ok = seg >= 0
        if ok.sum() < n_min:
            return float("nan"), -1.0
        P, M = track.at(t_mag[ok] - offset_s, seg[ok])
        T = _wahba(p_mag[ok], m_mag[ok], P, M, 1.0 / 1e-3**2, 1.0 / 0.05**2)
        p, m = T.apply(p_mag), T.rotation.apply(m_mag)
    dt = cfg.grid_s
    pad = cfg.max_offset_s + 1.0
    k0 = math.floor((min(track.t[0], t_mag[0]) - pad) / dt)
    n = math.ceil((max(track.t[-1], t_mag[-1]) + pad) / dt) - k0 + 1
    order = 0 if kind is ProfileKind.POSITION else 1
    sig = cfg.smoothing_s if kind is ProfileKind.POSITION else max(cfg.smoothing_s, 0.3)
    # axes weighted like 20 mm of position: both kinds of feature count (NCC normalizes anyway)
    x, mx = _profile(track.t, np.c_[track.P, track.M], track.segments, k0, n, sig, order, dt)
    y, my = _profile(t_mag, np.c_[p, m], _gap_segments(t_mag, cfg.max_gap_s), k0, n, sig,
                     order, dt)
    if kind is ProfileKind.SPEED:
        x = np.c_[np.linalg.norm(x[:, :3], axis=1), np.linalg.norm(x[:, 3:], axis=1)]
        y = np.c_[np.linalg.norm(y[:, :3], axis=1), np.linalg.norm(y[:, 3:], axis=1)]
    min_ov = max(min(int(cfg.min_overlap_s / dt), int(mx.sum()) // 2), 10)
    lag, peak = _xcorr_lag(y, my, x, mx, int(math.ceil(cfg.max_offset_s / dt)), min_ov)
    return lag * dt, peak


def estimate_clock_xcorr(t_cam: np.ndarray, p_cam: np.ndarray, m_cam: np.ndarray,
                         seg_cam: list[tuple[int, int]], t_mag: np.ndarray, p_mag: np.ndarray,
                         m_mag: np.ndarray, config: ClockSearchConfig | None = None,
                         ) -> ClockEstimate:
    """Coarse clock offset of the magnetic stream by cross-correlation of motion profiles.

    ``(t_cam, p_cam, m_cam)``: the magnet's position and axis on the camera clock (ground truth
    or EVO), in tracking segments ``seg_cam``; ``(t_mag, p_mag, m_mag)``: valid magnetic samples
    in another frame. With ``y(tau)`` the magnetic profile and ``x(t)`` the camera one,
    ``y(tau) = x(tau - t0)``: the NCC peak is at lag ``t0`` (the offset averaged over the
    overlap; drift is left to the refinement). Profiles (``config.profile``): positions and axes
    after a rigid pre-alignment (Wahba; redone once at the found lag), their velocities, or the
    frame-invariant speed and axis rate.
    """
    cfg = config or ClockSearchConfig()
    track = _Track(np.asarray(t_cam, float), np.asarray(p_cam, float), np.asarray(m_cam, float),
                   list(seg_cam))
    if not track.segments:
        return ClockEstimate(ClockModel(), float("nan"), -1.0)
    return _coarse(track, t_mag, p_mag, m_mag, cfg)


def _coarse(track: _Track, t_mag: np.ndarray, p_mag: np.ndarray, m_mag: np.ndarray,
            cfg: ClockSearchConfig) -> ClockEstimate:
    offset, peak = 0.0, -1.0
    passes = 1 if cfg.profile is ProfileKind.SPEED else 2
    for _ in range(passes):
        lag, pk = _coarse_lag(track, t_mag, p_mag, m_mag, cfg, offset, 10)
        if not math.isfinite(lag):
            break
        offset, peak = lag, pk
    if peak <= -1.0:
        return ClockEstimate(ClockModel(), float("nan"), -1.0)
    return ClockEstimate(ClockModel(offset, 0.0), offset, peak)


def _windows(track: _Track, window_s: float) -> list[tuple[int, float, float]]:
    """Pieces (segment, t_start, t_end) of each tracking segment, at most ``window_s`` long."""
    out = []
    for k in range(len(track.segments)):
        t0, t1 = float(track.t0[k]), float(track.t1[k])
        n = max(int(math.ceil((t1 - t0) / window_s - 1e-9)), 1)
        edges = np.linspace(t0, t1, n + 1)
        out += [(k, float(edges[i]), float(edges[i + 1])) for i in range(n)]
    return out


def _irls_weights(r: np.ndarray, loss: RobustLoss, k: float) -> np.ndarray:
    """IRLS weights rho'(z) of a robust loss at normalized residuals r (z = (r / k)^2)."""
    z = (np.asarray(r) / k) ** 2
    if loss is RobustLoss.HUBER:
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss is RobustLoss.SOFT_L1:
        return 1.0 / np.sqrt(1.0 + z)
    if loss is RobustLoss.CAUCHY:
        return 1.0 / (1.0 + z)
    return np.ones_like(z)


ClockResidual = Callable[[float, float], tuple[np.ndarray, np.ndarray | None]]


def _fit_clock(data_fun: ClockResidual, offset0: float, drift0: float, fit_drift: bool,
               drift_prior: float, loss: RobustLoss, k: float, n_iter: int = 2,
               ) -> tuple[float, float]:
    """(t0, d) minimising sum w_i r_i(t0, d)^2 + (d / drift_prior)^2 by IRLS.

    ``data_fun(t0, d)`` returns the normalized residuals and, optionally, their Jacobian
    ``(n, 2)`` with respect to ``(t0, d)`` (else finite differences). The robust weights ``w``
    come from the previous iterate, so the Gaussian prior on the drift stays quadratic (a robust
    loss on it would let poorly observed drifts run off to 1e-3).
    """
    x = np.array([offset0, drift0 * 1e6]) if fit_drift else np.array([offset0])
    to_x = np.array([1.0, 1e-6])[: len(x)]  # d(t0, d) / d(x): drift is fitted in ppm

    def unpack(x: np.ndarray) -> tuple[float, float]:
        return float(x[0]), (float(x[1]) * 1e-6 if fit_drift else 0.0)

    for _ in range(n_iter):
        r0, J0 = data_fun(*unpack(x))
        sw = np.sqrt(_irls_weights(r0, loss, k))
        cache: dict[str, Any] = {}

        def fun(x: np.ndarray, sw: np.ndarray = sw, cache: dict[str, Any] = cache) -> np.ndarray:
            o, d = unpack(x)
            r, J = data_fun(o, d)
            cache["x"], cache["J"] = x.copy(), J
            r = sw * r
            return np.append(r, d / drift_prior) if fit_drift else r

        def jac(x: np.ndarray, sw: np.ndarray = sw, cache: dict[str, Any] = cache) -> np.ndarray:
            if "x" not in cache or not np.array_equal(cache["x"], x):
                fun(x)
            Jx = sw[:, None] * cache["J"][:, : len(x)] * to_x
            if fit_drift:
                Jx = np.vstack([Jx, [0.0, 1e-6 / drift_prior]])
            return Jx

        use_jac = J0 is not None
        x = least_squares(fun, x, jac=jac if use_jac else "2-point",
                          x_scale=np.array([1e-3, 10.0])[: len(x)],
                          diff_step=None if use_jac else np.array([1e-4, 1e-3])[: len(x)]).x
    return unpack(x)


def _refine_clock(track: _Track, t_mag: np.ndarray, p_mag: np.ndarray, m_mag: np.ndarray,
                  coarse: ClockEstimate, cfg: ClockSearchConfig, loss: RobustLoss,
                  f_scale: float) -> ClockEstimate:
    """Least squares over (t0, d): per window a rigid T (closed form: variable projection),
    residuals ``T p_track(t_cam) - p_mag`` and ``R m_track(t_cam) - m_mag``; a Gaussian prior
    ``d ~ N(0, drift_prior)`` keeps the drift where short recordings cannot see it."""
    o0 = coarse.clock.offset_s
    wins = _windows(track, cfg.window_s)
    tc0 = t_mag - o0
    seg = track.segment_of(tc0, margin_s=0.1)
    win_id = np.full(len(t_mag), -1)
    for w, (k, a, b) in enumerate(wins):
        win_id[(seg == k) & (tc0 >= a) & (tc0 < b)] = w
    groups = [np.flatnonzero(win_id == w) for w in range(len(wins))]
    groups = [(wins[w][0], g) for w, g in enumerate(groups) if g.size >= 20]
    if not groups:
        return coarse
    sig = [1e-3, 0.05]  # position (m) and axis sigmas; re-estimated below

    def fun(o: float, d: float) -> tuple[np.ndarray, None]:
        tc = (t_mag - o) / (1.0 + d)
        out = []
        for k, g in groups:
            P, M = track.at(tc[g], np.full(g.size, k))
            T = _wahba(P, M, p_mag[g], m_mag[g], 1.0 / sig[0] ** 2, 1.0 / sig[1] ** 2)
            out.append(((T.apply(P) - p_mag[g]) / sig[0]).ravel())
            out.append(((T.rotation.apply(M) - m_mag[g]) / sig[1]).ravel())
        return np.concatenate(out), None

    o, d = o0, 0.0
    for _ in range(2):
        sp, sm = _split_residual(fun(o, d)[0], groups)
        sig = [_robust_sigma(sp * sig[0], 1e-6), _robust_sigma(sm * sig[1], 1e-5)]
        o, d = _fit_clock(fun, o, d, cfg.fit_drift_online, cfg.drift_prior, loss, f_scale)
    return ClockEstimate(ClockModel(o, d), coarse.coarse_offset_s, coarse.peak_ncc, len(groups),
                         sig[0])


def _split_residual(r: np.ndarray, groups: list[tuple[int, np.ndarray]],
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Position and axis parts of a :func:`_refine_clock` residual vector."""
    sp, sm, i = [], [], 0
    for _, g in groups:
        sp.append(r[i:i + 3 * g.size])
        i += 3 * g.size
        sm.append(r[i:i + 3 * g.size])
        i += 3 * g.size
    return np.concatenate(sp), np.concatenate(sm)


def _mag_valid(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = rec.mag
    v = m.valid
    return np.array(m.t[v]), np.array(m.values[v, :3]), np.array(m.values[v, 3:6])


def clock_for(calib: Calibration, recording: Recording) -> ClockModel:
    """The clock of a recording: fitted on it, estimated online from its own streams (a
    calibrated calibration with ``estimate_unseen_clock``), or the raw clock."""
    if recording.name in calib.clocks:
        return calib.clocks[recording.name]
    if calib.calibrated and calib.estimate_unseen_clock:
        return estimate_clock_online(recording, calib)
    return ClockModel()


def estimate_clock_online(recording: Recording, calib: Calibration,
                          config: ClockSearchConfig | None = None) -> ClockModel:
    """The clock of a recording without ground truth, from its own streams.

    The magnet as EVO sees it, ``p_VM = p_VB + R_VB p_BM`` and ``m_V = R_VB m_B`` with
    ``T_VB = T_VC(t / s) T_BC^-1`` (calibrated hand-eye and scale), against the magnetic samples:
    cross-correlation of motion profiles for the coarse offset, then least squares over offset
    and drift with one rigid ``T_SV`` per window of each tracking segment (EVO drifts slowly and
    relocalizes with a jump, so V is only locally a rigid frame).
    """
    return estimate_clock_online_detailed(recording, calib, config).clock


def estimate_clock_online_detailed(recording: Recording, calib: Calibration,
                                   config: ClockSearchConfig | None = None,
                                   loss: RobustLoss = RobustLoss.HUBER,
                                   f_scale: float = 2.0) -> ClockEstimate:
    """:func:`estimate_clock_online` with its diagnostics (:class:`ClockEstimate`).

    Every classical method asks for the clock of an unseen recording: results are kept in memory
    by a content hash of the streams, the calibration parts used and the options.
    """
    cfg = config or ClockSearchConfig()
    cam = recording.meta.camera
    h = hashlib.blake2b(digest_size=16)
    T = calib.hand_eye(cam)
    h.update(json.dumps([_plain(asdict(cfg)), loss.value, f_scale, cam, calib.scale(cam),
                         T.translation.tolist(), T.quat_xyzw().tolist(), calib.p_BM_m.tolist(),
                         calib.m_B.tolist()]).encode())
    for a in (recording.evo.t, recording.evo.values, recording.evo.valid, recording.mag.t,
              recording.mag.values, recording.mag.valid):
        h.update(np.ascontiguousarray(a).tobytes())
    key = h.hexdigest()
    if key not in _ONLINE_CACHE:
        _ONLINE_CACHE[key] = _estimate_clock_online(recording, calib, cfg, loss, f_scale)
        while len(_ONLINE_CACHE) > 64:
            _ONLINE_CACHE.popitem(last=False)
    return _ONLINE_CACHE[key]


_ONLINE_CACHE: OrderedDict[str, ClockEstimate] = OrderedDict()


def _estimate_clock_online(recording: Recording, calib: Calibration, cfg: ClockSearchConfig,
                           loss: RobustLoss, f_scale: float) -> ClockEstimate:
    cam = recording.meta.camera
    T_VB, valid = evo_body_poses_V(recording.evo, calib.hand_eye(cam), calib.scale(cam))
    n = len(recording.evo)
    p_VM = np.asarray(T_VB.apply(np.tile(calib.p_BM_m, (n, 1))))  # p_VB + R_VB p_BM
    m_V = T_VB.rotation.apply(np.tile(calib.m_B, (n, 1)))
    t_mag, p_S, m_S = _mag_valid(recording)
    track = _Track(np.array(recording.frame_times), p_VM, m_V, _segments(valid))
    if not track.segments or t_mag.size < 20:
        raise CalibrationError("too few valid EVO frames or magnetic samples to estimate the "
                               "clock", recording=recording.name)
    coarse = _coarse(track, t_mag, p_S, m_S, cfg)
    if not math.isfinite(coarse.coarse_offset_s):
        raise CalibrationError("EVO and magnetic streams do not overlap enough to estimate the "
                               "clock", recording=recording.name)
    if not cfg.refine:
        return coarse
    return _refine_clock(track, t_mag, p_S, m_S, coarse, cfg, loss, f_scale)


# ---------------------------------------------------------------------------------------------
# 3. magnetic: T_WS, p_BM, m_B and the clocks
# ---------------------------------------------------------------------------------------------
@dataclass(eq=False)
class _MagRec:
    name: str
    t_mag: np.ndarray
    p_S: np.ndarray
    m_S: np.ndarray
    gt: _GtInterp
    offset: float = 0.0
    drift: float = 0.0
    P: np.ndarray | None = None  # gt positions at the mapped times
    R: Rotation | None = None  # gt rotations at the mapped times

    def t_cam(self, offset: float, drift: float) -> np.ndarray:
        return (self.t_mag - offset) / (1.0 + drift)

    def update_gt(self) -> None:
        self.P, self.R = self.gt(self.t_cam(self.offset, self.drift))


def _unpack_spatial(x: np.ndarray, R0: Rotation, m0: np.ndarray, e1: np.ndarray,
                    e2: np.ndarray) -> tuple[Rotation, np.ndarray, np.ndarray, np.ndarray]:
    R_WS = Rotation.from_rotvec(x[:3]) * R0
    m_B = m0 + x[9] * e1 + x[10] * e2
    return R_WS, x[3:6], x[6:9], m_B / np.linalg.norm(m_B)


def _mag_residual(R_WS: Rotation, t_WS: np.ndarray, p_BM: np.ndarray, m_B: np.ndarray,
                  p_S: np.ndarray, m_S: np.ndarray, P: np.ndarray, R: Rotation,
                  sig_p: float, sig_m: float) -> np.ndarray:
    """(T_WS p_S - p_WB - R_WB p_BM) / sigma_p and (R_WS m_S - R_WB m_B) / sigma_m."""
    r_p = R_WS.apply(p_S) + t_WS - P - R.apply(p_BM)
    r_m = R_WS.apply(m_S) - R.apply(m_B)
    return np.concatenate([(r_p / sig_p).ravel(), (r_m / sig_m).ravel()])


def _clock_residual(r: _MagRec, R_WS: Rotation, t_WS: np.ndarray, p_BM: np.ndarray,
                    m_B: np.ndarray, sig_p: float, sig_m: float) -> ClockResidual:
    """Residuals of one recording as a function of its clock, with their analytic Jacobian.

    ``t = (t_mag - t0) / (1 + d)``; ``dr_p/dt = -(v + w x R p_BM)``, ``dr_m/dt = -w x R m_B``.
    """
    ones = np.ones((len(r.t_mag), 1))

    def fun(o: float, d: float) -> tuple[np.ndarray, np.ndarray]:
        tc = r.t_cam(o, d)
        P, R = r.gt(tc)
        v, w = r.gt.rates(tc)
        Rp, Rm = R.apply(ones * p_BM), R.apply(ones * m_B)
        res = np.concatenate([((R_WS.apply(r.p_S) + t_WS - P - Rp) / sig_p).ravel(),
                              ((R_WS.apply(r.m_S) - Rm) / sig_m).ravel()])
        dr_dt = np.concatenate([(-(v + np.cross(w, Rp)) / sig_p).ravel(),
                                (-np.cross(w, Rm) / sig_m).ravel()])
        dt_do = -1.0 / (1.0 + d)
        dt_dd = np.tile(-tc / (1.0 + d), (3, 1)).T.ravel()  # per sample, repeated over xyz
        dt_dd = np.concatenate([dt_dd, dt_dd])
        return res, np.column_stack([dr_dt * dt_do, dr_dt * dt_dd])

    return fun


@dataclass(frozen=True, eq=False)
class MagneticResult:
    """``T_WS``, lever arm, magnet axis, the training clocks, and magnetic noise levels."""

    T_WS: Pose
    p_BM_m: np.ndarray
    m_B: np.ndarray
    clocks: dict[str, ClockModel]
    mag_pos_m: float
    mag_axis_rad: float
    report: dict[str, Any]


def calibrate_magnetic(recordings: Sequence[Recording], config: CalibrationConfig | None = None,
                       ) -> MagneticResult:
    """``T_WS``, ``p_BM``, ``m_B`` (shared) and each recording's clock, from magnetic vs gt."""
    cfg = config or CalibrationConfig()
    loss, fs = cfg.robust_loss.value, cfg.robust_scale
    recs: list[_MagRec] = []
    clock_info: dict[str, dict[str, Any]] = {}
    for rec in recordings:
        t_mag, p_S, m_S = _mag_valid(rec)
        gi = _GtInterp(rec)
        # coarse clock: motion-profile cross-correlation against the body (p_BM, m_B unknown)
        gt = rec.gt
        m_nom = gt.rotations.apply(np.tile([0.0, 0.0, 1.0], (len(gt), 1)))
        est = estimate_clock_xcorr(gt.t, gt.positions_m, m_nom, [(0, len(gt))], t_mag, p_S, m_S,
                                   cfg.clock)
        off = est.clock.offset_s if math.isfinite(est.clock.offset_s) else 0.0
        clock_info[rec.name] = {"coarse_offset_s": off, "peak_ncc": est.peak_ncc}
        # keep samples whose camera time stays inside the ground truth even if the clock moves
        tc = (t_mag - off)
        keep = (tc >= gi.t0 + 0.05) & (tc <= gi.t1 - 0.05)
        if keep.sum() < 10:
            raise CalibrationError("fewer than 10 magnetic samples inside the ground truth's "
                                   "time span", recording=rec.name, stream="mag")
        mr = _MagRec(rec.name, t_mag[keep], p_S[keep], m_S[keep], gi, off, 0.0)
        mr.update_gt()
        recs.append(mr)

    # initial T_WS: Kabsch of magnet positions onto body positions (lever arm is a few mm)
    p_S_all = np.concatenate([r.p_S for r in recs])
    P_all = np.concatenate([r.P for r in recs])
    T0 = align_kabsch(p_S_all, P_all)
    R0 = T0.rotation
    m0 = np.array([0.0, 0.0, 1.0])
    e1, e2 = _tangent_basis(m0)
    x = np.concatenate([np.zeros(3), T0.translation, np.zeros(3), np.zeros(2)])
    sig_p, sig_m = 1e-3, 0.05

    def spatial_fun(x: np.ndarray, p_S: np.ndarray, m_S: np.ndarray, P: np.ndarray,
                    R: Rotation) -> np.ndarray:
        R_WS, t_WS, p_BM, m_B = _unpack_spatial(x, R0, m0, e1, e2)
        return _mag_residual(R_WS, t_WS, p_BM, m_B, p_S, m_S, P, R, sig_p, sig_m)

    history = []
    for it in range(cfg.mag_alternations):
        P_all = np.concatenate([r.P for r in recs])
        R_all = Rotation.concatenate([r.R for r in recs])
        m_S_all = np.concatenate([r.m_S for r in recs])
        # sigmas from the current residuals
        raw = spatial_fun(x, p_S_all, m_S_all, P_all, R_all)
        n = len(p_S_all)
        sig_p = _robust_sigma(raw[: 3 * n] * sig_p, 1e-6)
        sig_m = _robust_sigma(raw[3 * n:] * sig_m, 1e-5)
        k = slice(None, None, cfg.mag_decimation)  # a subset while the clocks still move
        res = least_squares(spatial_fun, x, args=(p_S_all[k], m_S_all[k], P_all[k], R_all[k]),
                            loss=loss, f_scale=fs,
                            x_scale=np.array([1e-2] * 3 + [1e-3] * 6 + [1e-2] * 2))
        x = res.x
        R_WS, t_WS, p_BM, m_B = _unpack_spatial(x, R0, m0, e1, e2)
        # each recording's clock with the spatial parameters fixed
        for r in recs:
            r.offset, r.drift = _fit_clock(
                _clock_residual(r, R_WS, t_WS, p_BM, m_B, sig_p, sig_m), r.offset, r.drift,
                cfg.fit_clock_drift, cfg.clock.drift_prior, cfg.robust_loss, cfg.robust_scale)
            r.update_gt()
        history.append({"iteration": it, "cost": float(res.cost), "sigma_pos_mm": 1e3 * sig_p,
                        "sigma_axis_deg": math.degrees(sig_m)})

    # final spatial fit at the final clocks, then residual statistics
    P_all = np.concatenate([r.P for r in recs])
    R_all = Rotation.concatenate([r.R for r in recs])
    m_S_all = np.concatenate([r.m_S for r in recs])
    res = least_squares(spatial_fun, x, args=(p_S_all, m_S_all, P_all, R_all), loss=loss,
                        f_scale=fs, x_scale=np.array([1e-2] * 3 + [1e-3] * 6 + [1e-2] * 2))
    x = res.x
    R_WS, t_WS, p_BM, m_B = _unpack_spatial(x, R0, m0, e1, e2)
    r_p = R_WS.apply(p_S_all) + t_WS - P_all - R_all.apply(p_BM)
    m_W = R_WS.apply(m_S_all)
    ang = angle_between(m_W, R_all.apply(m_B))
    mag_pos = _robust_sigma(r_p)
    mag_axis = float(np.median(ang) / _RAYLEIGH_MEDIAN)
    clocks = {r.name: ClockModel(r.offset, r.drift) for r in recs}
    for r in recs:
        clock_info[r.name].update({"offset_s": r.offset, "drift_ppm": r.drift * 1e6,
                                   "n_samples": len(r.t_mag)})
    T_WS = Pose(np.asarray(t_WS).copy(), R_WS)
    report = {
        "n_samples": len(p_S_all),
        "T_WS": {"t": T_WS.translation.tolist(), "q_xyzw": T_WS.quat_xyzw().tolist()},
        "p_BM_m": p_BM.tolist(), "m_B": m_B.tolist(),
        "residual_pos_mm_rms": 1e3 * _rms(np.linalg.norm(r_p, axis=1)),
        "residual_pos_mm_sigma": 1e3 * mag_pos,
        "residual_axis_deg_rms": math.degrees(_rms(ang)),
        "residual_axis_deg_median": math.degrees(float(np.median(ang))),
        "alternations": history, "clocks": clock_info,
    }
    return MagneticResult(T_WS, p_BM.copy(), m_B.copy(), clocks, mag_pos, mag_axis, report)


# ---------------------------------------------------------------------------------------------
# everything together
# ---------------------------------------------------------------------------------------------
_CACHE: OrderedDict[str, Calibration] = OrderedDict()
_CACHE_SIZE = 4


def _data_key(train: Sequence[Recording], cfg: CalibrationConfig) -> str:
    """A content hash of what calibration reads (streams, gt, camera names) and the config."""
    h = hashlib.blake2b(digest_size=16)
    h.update(json.dumps(cfg.to_dict(), sort_keys=True).encode())
    for r in train:
        h.update(f"{r.name}|{r.meta.camera}|".encode())
        arrays = [r.evo.t, r.evo.values, r.evo.valid, r.mag.t, r.mag.values, r.mag.valid]
        if r.gt is not None:
            arrays += [r.gt.t, r.gt.positions_m, r.gt.quats_xyzw]
        for a in arrays:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def calibrate(train: Sequence[Recording], config: CalibrationConfig | None = None, *,
              use_cache: bool = True) -> Calibration:
    """Fit a :class:`Calibration` on training recordings that carry ground truth.

    ``T_BC`` and scale per camera (``recording.meta.camera``), ``T_WS``, ``p_BM`` and ``m_B``
    shared, a clock per recording, and noise levels from the residuals; ``Calibration.report``
    holds the estimates and residuals. Raises :class:`CalibrationError` (a ``FusionlabError``)
    naming the recording when one cannot be used.

    Calibration is deterministic, and every calibrated method fits one: the last few results are
    kept in memory by a content hash of the data and the config (``use_cache=False`` refits).
    """
    cfg = config or CalibrationConfig()
    train = list(train)
    _check_training(train)
    key = _data_key(train, cfg)
    if use_cache and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key].with_()
    calib = _calibrate(train, cfg)
    _CACHE[key] = calib
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return calib.with_()


def _calibrate(train: list[Recording], cfg: CalibrationConfig) -> Calibration:
    by_cam: dict[str, list[Recording]] = {}
    for r in train:
        by_cam.setdefault(r.meta.camera, []).append(r)
    hand_eye: dict[str, HandEyeResult] = {}
    for cam, recs in by_cam.items():
        hand_eye[cam] = calibrate_hand_eye(recs, cfg, cam)
    T_BC = {c: h.T_BC for c, h in hand_eye.items()}
    scale = {c: h.scale for c, h in hand_eye.items()}
    mag = calibrate_magnetic(train, cfg)
    evo_noise = evo_noise_levels(train, T_BC, scale)
    noise = NoiseModel(evo_trans_m=evo_noise["evo_trans_m"], evo_rot_rad=evo_noise["evo_rot_rad"],
                       mag_pos_m=mag.mag_pos_m, mag_axis_rad=mag.mag_axis_rad)
    report = {
        "recordings": [r.name for r in train],
        "hand_eye": {c: h.report for c, h in hand_eye.items()},
        "magnetic": mag.report,
        "noise": {**noise.to_dict(), **evo_noise},
        "config": cfg.to_dict(),
    }
    return Calibration(T_WS=mag.T_WS, T_BC=T_BC, evo_scale=scale, p_BM_m=mag.p_BM_m, m_B=mag.m_B,
                       clocks=mag.clocks, estimate_unseen_clock=True, noise=noise,
                       calibrated=True, report=report)


# ---------------------------------------------------------------------------------------------
# report against the truth
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationReport:
    """Estimated values, and their errors against the simulator's truth where it is known."""

    estimates: dict[str, Any]
    errors: dict[str, Any]  #: empty without truth

    def to_dict(self) -> dict[str, Any]:
        return {"estimates": self.estimates, "errors": self.errors}

    def worst(self) -> dict[str, float]:
        """The largest error of each kind (deg, mm, ms, ppm, %), over cameras / recordings."""
        e = self.errors
        out: dict[str, float] = {}
        if not e:
            return out
        he = e.get("hand_eye", {})
        if he:
            out["hand_eye_rot_deg"] = max(v["rot_deg"] for v in he.values())
            out["hand_eye_trans_mm"] = max(v["trans_mm"] for v in he.values())
            out["evo_scale_pct"] = max(abs(v["scale_pct"]) for v in he.values())
        if "T_WS" in e:
            out["T_WS_rot_deg"] = e["T_WS"]["rot_deg"]
            out["T_WS_trans_mm"] = e["T_WS"]["trans_mm"]
        if "p_BM_mm" in e:
            out["p_BM_mm"] = e["p_BM_mm"]
            out["m_B_deg"] = e["m_B_deg"]
        ck = e.get("clocks", {})
        if ck:
            out["clock_offset_ms"] = max(abs(v["offset_ms"]) for v in ck.values())
            out["clock_map_ms"] = max(v["max_map_ms"] for v in ck.values())
            out["clock_drift_ppm"] = max(abs(v["drift_ppm"]) for v in ck.values())
        return out

    def to_text(self) -> str:
        lines = ["calibration"]
        est = self.estimates
        for cam, v in est.get("hand_eye", {}).items():
            err = self.errors.get("hand_eye", {}).get(cam)
            s = (f"  T_BC[{cam}]: t = {np.round(np.array(v['t_mm']), 3).tolist()} mm, "
                 f"scale = {v['scale']:.4f}")
            if err:
                s += (f"   error: {err['rot_deg']:.3f} deg, {err['trans_mm']:.3f} mm, "
                      f"scale {err['scale_pct']:+.3f} %")
            lines.append(s)
        if "T_WS" in est:
            s = f"  T_WS: t = {np.round(np.array(est['T_WS']['t_mm']), 3).tolist()} mm"
            if "T_WS" in self.errors:
                s += (f"   error: {self.errors['T_WS']['rot_deg']:.3f} deg, "
                      f"{self.errors['T_WS']['trans_mm']:.3f} mm")
            lines.append(s)
            s = (f"  p_BM = {np.round(np.array(est['p_BM_mm']), 3).tolist()} mm, "
                 f"m_B = {np.round(np.array(est['m_B']), 4).tolist()}")
            if "p_BM_mm" in self.errors:
                s += (f"   error: {self.errors['p_BM_mm']:.3f} mm, "
                      f"{self.errors['m_B_deg']:.3f} deg")
            lines.append(s)
        for name, v in est.get("clocks", {}).items():
            s = f"  clock[{name}]: t0 = {v['offset_ms']:.2f} ms, drift = {v['drift_ppm']:.1f} ppm"
            err = self.errors.get("clocks", {}).get(name)
            if err:
                s += (f"   error: t0 {err['offset_ms']:+.2f} ms, drift {err['drift_ppm']:+.1f} "
                      f"ppm, max map {err['max_map_ms']:.2f} ms")
            lines.append(s)
        if "noise" in est:
            n = est["noise"]
            lines.append(f"  noise: EVO {1e3 * n['evo_trans_m']:.4f} mm, "
                         f"{math.degrees(n['evo_rot_rad']):.4f} deg per frame; magnetic "
                         f"{1e3 * n['mag_pos_m']:.3f} mm, {math.degrees(n['mag_axis_rad']):.3f} "
                         "deg")
        w = self.worst()
        if w:
            lines.append("  worst: " + ", ".join(f"{k} {v:.3f}" for k, v in w.items()))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_text()


def _truths(truth: Iterable[Recording] | Mapping[str, Recording] | None,
            ) -> dict[str, tuple[str, Truth, tuple[float, float]]]:
    if truth is None:
        return {}
    recs = truth.values() if isinstance(truth, Mapping) else truth
    out = {}
    for r in recs:
        if r.truth is None:
            raise CalibrationError("recording has no truth to compare with", recording=r.name)
        t = r.frame_times
        out[r.name] = (r.meta.camera, r.truth, (float(t[0]), float(t[-1])))
    return out


def calibration_report(calib: Calibration,
                       truth: Iterable[Recording] | Mapping[str, Recording] | None = None,
                       ) -> CalibrationReport:
    """Estimated values of ``calib``; with recordings carrying ``truth``, their errors too.

    Errors: hand-eye rotation angle of ``R_est^T R_true`` (deg) and ``|t_est - t_true|`` (mm);
    scale (%); the same for ``T_WS``; ``|p_BM|`` error (mm), ``m_B`` angle (deg); per recording
    the clock offset (ms) and drift (ppm) errors, and the largest error of the mapped time
    ``t_cam`` over the recording's frames (ms).
    """
    est: dict[str, Any] = {
        "hand_eye": {c: {"t_mm": (1e3 * T.translation).tolist(),
                         "rotvec_deg": np.degrees(T.rotation.as_rotvec()).tolist(),
                         "scale": calib.scale(c)} for c, T in calib.T_BC.items()},
        "T_WS": {"t_mm": (1e3 * calib.T_WS.translation).tolist(),
                 "rotvec_deg": np.degrees(calib.T_WS.rotation.as_rotvec()).tolist()},
        "p_BM_mm": (1e3 * calib.p_BM_m).tolist(), "m_B": calib.m_B.tolist(),
        "clocks": {k: {"offset_ms": 1e3 * c.offset_s, "drift_ppm": 1e6 * c.drift}
                   for k, c in calib.clocks.items()},
        "noise": calib.noise.to_dict(),
    }
    truths = _truths(truth)
    errors: dict[str, Any] = {}
    if truths:
        he: dict[str, Any] = {}
        for _name, (cam, tr, _span) in truths.items():
            if cam in calib.T_BC and cam not in he:
                T = calib.T_BC[cam]
                he[cam] = {
                    "rot_deg": float(np.degrees((tr.T_BC.rotation.inv() * T.rotation).magnitude())),
                    "trans_mm": float(1e3 * np.linalg.norm(T.translation - tr.T_BC.translation)),
                    "scale_pct": float(100.0 * (calib.scale(cam) / tr.evo_scale - 1.0)),
                }
        errors["hand_eye"] = he
        tr0 = next(iter(truths.values()))[1]
        errors["T_WS"] = {
            "rot_deg": float(np.degrees((tr0.T_WS.rotation.inv()
                                         * calib.T_WS.rotation).magnitude())),
            "trans_mm": float(1e3 * np.linalg.norm(calib.T_WS.translation
                                                   - tr0.T_WS.translation)),
        }
        errors["p_BM_mm"] = float(1e3 * np.linalg.norm(calib.p_BM_m - tr0.p_BM_m))
        errors["m_B_deg"] = float(np.degrees(angle_between(calib.m_B, tr0.m_B)))
        ck: dict[str, Any] = {}
        for name, (_cam, tr, (t0, t1)) in truths.items():
            if name not in calib.clocks:
                continue
            c = calib.clocks[name]
            tt = np.linspace(t0, t1, 50)
            true_map = (tr.clock_offset_s + (1 + tr.clock_drift) * tt)
            ck[name] = {
                "offset_ms": 1e3 * (c.offset_s - tr.clock_offset_s),
                "drift_ppm": 1e6 * (c.drift - tr.clock_drift),
                "max_map_ms": float(1e3 * np.max(np.abs(c.cam_to_mag(tt) - true_map))),
            }
        errors["clocks"] = ck
    return CalibrationReport(est, errors)


def clock_oracle_error(recording: Recording, config: CalibrationConfig | None = None,
                       ) -> tuple[float, float]:
    """What the data allow: the clock fit with the *true* ``T_WS``, ``p_BM`` and ``m_B``.

    Returns its errors against the true clock (offset in s, largest mapping error over the
    recording's frames in s). Magnetic errors that vary with time (the actuation-coil residual of
    the simulator, 0.05-1 Hz) shift the best-fitting offset as much as a clock error would, so no
    method fitting motion to magnetic data gets closer than this on that recording.
    """
    cfg = config or CalibrationConfig()
    tr = recording.truth
    if tr is None or recording.gt is None:
        raise CalibrationError("clock_oracle_error needs gt and truth", recording=recording.name)
    t_mag, p_S, m_S = _mag_valid(recording)
    gi = _GtInterp(recording)
    tc = tr.mag_to_cam(t_mag)
    keep = (tc >= gi.t0 + 0.05) & (tc <= gi.t1 - 0.05)
    r = _MagRec(recording.name, t_mag[keep], p_S[keep], m_S[keep], gi)
    R_WS, t_WS = tr.T_WS.rotation, np.array(tr.T_WS.translation)
    fun = _clock_residual(r, R_WS, t_WS, np.array(tr.p_BM_m), np.array(tr.m_B), 1.0, 1.0)
    res0, _ = fun(tr.clock_offset_s, tr.clock_drift)
    n = 3 * len(r.t_mag)
    sig_p, sig_m = _robust_sigma(res0[:n], 1e-6), _robust_sigma(res0[n:], 1e-5)
    fun = _clock_residual(r, R_WS, t_WS, np.array(tr.p_BM_m), np.array(tr.m_B), sig_p, sig_m)
    o, d = _fit_clock(fun, tr.clock_offset_s, 0.0, cfg.fit_clock_drift, cfg.clock.drift_prior,
                      cfg.robust_loss, cfg.robust_scale)
    tt = np.asarray(recording.frame_times)
    err = np.abs((o + (1 + d) * tt) - (tr.clock_offset_s + (1 + tr.clock_drift) * tt))
    return o - tr.clock_offset_s, float(err.max())


def benchmark_calibration(split: str = "paper", seed: int = 0, preset: str = "benchmark",
                          config: CalibrationConfig | None = None,
                          ) -> tuple[CalibrationReport, dict[str, dict[str, Any]]]:
    """Calibrate on a preset's training split and compare with the simulator's truth.

    Returns the report and, per training recording, its trajectory kind, clock error, the
    oracle's clock error (:func:`clock_oracle_error`) and the position error the clock error
    causes (rms speed times the mapping error, mm).
    """
    from fusionlab.sim.presets import simulate_preset

    ds = simulate_preset(preset, seed=seed)
    train = ds.parts(split, "train")
    calib = calibrate(train, config)
    rep = calibration_report(calib, train)
    clocks: dict[str, dict[str, Any]] = {}
    for r in train:
        e = rep.errors["clocks"][r.name]
        o_err, _ = clock_oracle_error(r, config)
        v = np.linalg.norm(np.diff(r.gt.positions_m, axis=0), axis=1) / np.diff(r.gt.t)
        clocks[r.name] = {"kind": r.meta.trajectory_kind, "offset_ms": e["offset_ms"],
                          "oracle_offset_ms": 1e3 * o_err,
                          "position_mm": float(np.sqrt(np.mean(v**2)) * e["max_map_ms"])}
    return rep, clocks


if __name__ == "__main__":  # pragma: no cover - a thin script
    import sys
    import time

    t_start = time.perf_counter()
    rep, clocks = benchmark_calibration(*(sys.argv[1:2] or ["paper"]))
    print(rep.to_text())
    print("clock errors (ms) against the truth and what the data allow (oracle), by kind:")
    for name, c in clocks.items():
        print(f"  {name}: {c['kind']:5s} offset {c['offset_ms']:+7.2f} ms, oracle "
              f"{c['oracle_offset_ms']:+7.2f} ms, as position {c['position_mm']:.3f} mm")
    off = np.array([abs(c["offset_ms"]) for c in clocks.values()])
    ora = np.array([abs(c["oracle_offset_ms"]) for c in clocks.values()])
    print(f"  |offset| median {np.median(off):.1f} ms (oracle {np.median(ora):.1f} ms), "
          f"within 5 ms: {int((off <= 5).sum())}/{len(off)} (oracle {int((ora <= 5).sum())})")
    print(f"({time.perf_counter() - t_start:.1f} s)")
