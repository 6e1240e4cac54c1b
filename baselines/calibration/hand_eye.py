"""Hand-eye ``T_BC`` and EVO scale per camera, and the EVO noise levels they leave.

Relative motions over pose pairs inside one tracking segment: body motion
``A = T_WB(i)^-1 T_WB(j)`` (ground truth), camera motion ``B = T_VC(i)^-1 T_VC(j)`` (EVO,
translation ``s`` times too long). They satisfy ``A X = X B`` with ``X = T_BC``
(docs/conventions.md, "Frames"). ``cv2.calibrateHandEye`` gives the rotation (scale-free) from
chunks of each tracking segment; a linear solve gives translation and scale,
``(R_A - I) t_X - R_X t_B / s = -t_A``; a robust least-squares refinement of all seven
parameters finishes. :func:`evo_noise_levels` turns the per-frame EVO residuals through the
result into noise levels.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusionlab.geometry import Pose
from fusionlab.types import Recording

from ..evo_body import evo_body_increments
from .config import CalibrationConfig, CalibrationError
from .robust import _MAD_TO_SIGMA, _rms, _robust_sigma
from .streams import _segments

__all__ = ["MotionPairs", "motion_pairs", "HandEyeResult", "calibrate_hand_eye",
           "evo_noise_levels", "increment_errors"]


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


def increment_errors(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                     scale: Mapping[str, float]) -> Iterator[tuple[str, Pose, Pose]]:
    """Per recording with a tracked step: its camera, the per-frame errors
    ``dT_gt^-1 dT_evo`` of EVO's body increments through ``T_BC`` and ``scale``, and those
    measured increments (one row per tracked step)."""
    for rec in recordings:
        cam = rec.meta.camera
        inc = evo_body_increments(rec.evo, T_BC[cam], scale[cam])
        gt = rec.gt.poses
        ok = inc.inc_valid
        if not ok.any():
            continue
        d_gt = gt[:-1].inv() @ gt[1:]
        idx = np.flatnonzero(ok[1:])
        meas = inc.inc[idx + 1]
        yield cam, d_gt[idx].inv() @ meas, meas


def evo_noise_levels(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                     scale: Mapping[str, float]) -> dict[str, float]:
    """Per-frame EVO increment noise: residual of ``dT_gt^-1 dT_evo`` per axis (robust sigma)."""
    e_t, e_r = [], []
    for _, err, _ in increment_errors(recordings, T_BC, scale):
        e_t.append(err.translation)
        e_r.append(err.rotation.as_rotvec())
    if not e_t:
        return {"evo_trans_m": float("nan"), "evo_rot_rad": float("nan"),
                "evo_trans_rms_m": float("nan"), "evo_rot_rms_rad": float("nan")}
    et, er = np.concatenate(e_t), np.concatenate(e_r)
    return {"evo_trans_m": _robust_sigma(et), "evo_rot_rad": _robust_sigma(er),
            "evo_trans_rms_m": _rms(et), "evo_rot_rms_rad": _rms(er)}
