"""Scoring of estimates for the comparison harness: per recording, then pooled per method.

Everything here is a pure function of estimates, ground truth and the magnet axis (scoring may use
the simulator's truth; estimation may not). The frame-by-frame errors come from
:mod:`evaluation.metrics`; this module adds two things the report needs:

- the **roll error** of a 6-DoF estimate: the twist about the magnet axis ``m_B`` of the body-frame
  error ``E = R_gt^T R_est`` (swing-twist decomposition), i.e. the one rotational degree of freedom
  the 5-DoF magnetic stream cannot observe (claim C5);
- **pooling** over the test recordings of a split: summaries over all scored test frames together
  (RMSE over 20 000 frames, not a mean of per-recording RMSEs) and the error against trajectory
  length pooled over every sub-trajectory of every recording.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.fuser import Estimate
from fusionlab.jsonable import json_clean, json_float
from fusionlab.types import Trajectory

from .metrics import (
    ErrorSummary,
    EstimateMetrics,
    LengthErrors,
    axes_from_rotations,
    direction_errors_rad,
    errors_vs_length,
    evaluate_estimate,
    rotational_errors_rad,
    summarize,
    translational_errors_m,
)

__all__ = [
    "COMPARE_LENGTHS_M",
    "NOMINAL_M_B",
    "ScoringOptions",
    "FrameErrors",
    "RecordingScore",
    "PooledLengthErrors",
    "PooledScore",
    "roll_errors_rad",
    "frame_errors",
    "score_recording",
    "pool_scores",
    "json_float",
    "json_clean",
]

#: Sub-trajectory lengths (m) of the error-against-length curves (the paper's Fig. 7).
COMPARE_LENGTHS_M: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
#: The capsule's design axis: used for direction errors when no simulator truth is known.
NOMINAL_M_B = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ScoringOptions:
    """How estimates are scored: sub-trajectory lengths (m) and start stride (frames)."""

    lengths_m: tuple[float, ...] = COMPARE_LENGTHS_M
    length_step: int = 10

    def to_dict(self) -> dict[str, Any]:
        return {"lengths_m": list(self.lengths_m), "length_step": self.length_step}


def roll_errors_rad(est_rot: Rotation, gt_rot: Rotation, m_B: np.ndarray) -> np.ndarray:
    """|twist| (rad) about ``m_B`` of ``E = R_gt^T R_est``, (N,), in [0, pi].

    Swing-twist: with E's quaternion (v, w) and unit axis a, the twist is the rotation
    (a (v . a), w) normalised, of angle 2 atan2(|v . a|, |w|) (sign of w folded: q = -q).
    """
    a = np.asarray(m_B, dtype=np.float64)
    a = a / np.linalg.norm(a)
    q = (gt_rot.inv() * est_rot).as_quat()  # body-frame error, [x, y, z, w]
    proj = q[:, :3] @ a
    return 2.0 * np.arctan2(np.abs(proj), np.abs(q[:, 3]))


@dataclass(frozen=True, eq=False)
class FrameErrors:
    """Per-frame errors of one estimate (NaN where the estimate marks the frame invalid).

    ``rotation_deg`` and ``roll_deg`` are None for 5-DoF estimates (roll unobservable).
    """

    t: np.ndarray
    valid: np.ndarray
    translation_mm: np.ndarray
    rotation_deg: np.ndarray | None
    direction_deg: np.ndarray
    roll_deg: np.ndarray | None


def frame_errors(est: Estimate, gt: Trajectory, m_B: np.ndarray) -> FrameErrors:
    """Translational (mm), rotational, direction and roll (deg) errors at every camera frame."""
    traj = est.trajectory
    valid = np.asarray(est.valid, dtype=bool)

    def masked(x: np.ndarray) -> np.ndarray:
        return np.where(valid, x, np.nan)

    trans = masked(translational_errors_m(traj, gt) * 1e3)
    axes_gt = axes_from_rotations(gt.rotations, m_B)
    if est.dof == 6:
        rot = masked(np.degrees(rotational_errors_rad(traj, gt)))
        roll = masked(np.degrees(roll_errors_rad(traj.rotations, gt.rotations, m_B)))
        axes_est = axes_from_rotations(traj.rotations, m_B)
    else:
        rot = roll = None
        assert est.axes_W is not None
        axes_est = np.where(valid[:, None], est.axes_W, axes_gt)  # invalid rows may be NaN
    direction = masked(np.degrees(direction_errors_rad(axes_est, axes_gt)))
    return FrameErrors(traj.t, valid, trans, rot, direction, roll)


@dataclass(frozen=True, eq=False)
class RecordingScore:
    """One method on one test recording: the metrics module's summary plus roll and length."""

    metrics: EstimateMetrics
    roll_deg: ErrorSummary | None
    lengths: LengthErrors
    errors: FrameErrors

    def to_dict(self) -> dict[str, Any]:
        d = self.metrics.to_dict()
        d["roll_deg"] = None if self.roll_deg is None else self.roll_deg.to_dict()
        d["errors_vs_length"] = self.lengths.to_dict()
        return d


def score_recording(est: Estimate, gt: Trajectory, m_B: np.ndarray,
                    options: ScoringOptions = ScoringOptions()) -> RecordingScore:
    """Score one estimate against its ground truth (same camera frames, no alignment)."""
    metrics = evaluate_estimate(est, gt, m_B)
    errors = frame_errors(est, gt, m_B)
    roll = None if errors.roll_deg is None else summarize(errors.roll_deg)
    lengths = errors_vs_length(est, gt, options.lengths_m, options.length_step)
    return RecordingScore(metrics, roll, lengths, errors)


@dataclass(frozen=True)
class PooledLengthErrors:
    """Error against length pooled over the sub-trajectories of every test recording."""

    lengths_m: tuple[float, ...]
    count: tuple[int, ...]
    translation_mm_mean: tuple[float, ...]
    translation_mm_std: tuple[float, ...]
    rotation_deg_mean: tuple[float, ...] | None
    rotation_deg_std: tuple[float, ...] | None

    def to_dict(self) -> dict[str, Any]:
        def fl(xs: Sequence[float] | None) -> list[float | None] | None:
            return None if xs is None else [json_float(x) for x in xs]

        return {"lengths_m": list(self.lengths_m), "count": list(self.count),
                "translation_mm_mean": fl(self.translation_mm_mean),
                "translation_mm_std": fl(self.translation_mm_std),
                "rotation_deg_mean": fl(self.rotation_deg_mean),
                "rotation_deg_std": fl(self.rotation_deg_std)}


@dataclass(frozen=True)
class PooledScore:
    """A method's scores over all test frames of a split (failed recordings count as uncovered).

    ``coverage`` = valid frames / all test frames of the split; ``frames_per_s`` = estimated
    frames / estimation time (fit time excluded); ``ms_per_frame`` its inverse in ms.
    """

    dof: int
    n_frames: int
    n_valid: int
    coverage: float
    translation_mm: ErrorSummary
    rotation_deg: ErrorSummary | None
    direction_deg: ErrorSummary
    roll_deg: ErrorSummary | None
    runtime_s: float
    frames_per_s: float
    ms_per_frame: float
    lengths: PooledLengthErrors

    def to_dict(self) -> dict[str, Any]:
        return {
            "dof": self.dof, "n_frames": self.n_frames, "n_valid": self.n_valid,
            "coverage": json_float(self.coverage),
            "translation_mm": self.translation_mm.to_dict(),
            "rotation_deg": None if self.rotation_deg is None else self.rotation_deg.to_dict(),
            "direction_deg": self.direction_deg.to_dict(),
            "roll_deg": None if self.roll_deg is None else self.roll_deg.to_dict(),
            "runtime_s": json_float(self.runtime_s),
            "frames_per_s": json_float(self.frames_per_s),
            "ms_per_frame": json_float(self.ms_per_frame),
            "errors_vs_length": self.lengths.to_dict(),
        }


def _pool_lengths(scores: Sequence[RecordingScore], lengths_m: Sequence[float],
                  with_rotation: bool) -> PooledLengthErrors:
    count, t_mean, t_std, r_mean, r_std = [], [], [], [], []
    for j in range(len(lengths_m)):
        t = np.concatenate([s.lengths.translation_rmse_mm[j] for s in scores] or [np.zeros(0)])
        count.append(int(t.size))
        t_mean.append(float(np.mean(t)) if t.size else math.nan)
        t_std.append(float(np.std(t)) if t.size else math.nan)
        if with_rotation:
            r = np.concatenate([s.lengths.rotation_rmse_deg[j] for s in scores  # type: ignore[index]
                                if s.lengths.rotation_rmse_deg is not None] or [np.zeros(0)])
            r_mean.append(float(np.mean(r)) if r.size else math.nan)
            r_std.append(float(np.std(r)) if r.size else math.nan)
    return PooledLengthErrors(
        tuple(float(x) for x in lengths_m), tuple(count), tuple(t_mean), tuple(t_std),
        tuple(r_mean) if with_rotation else None, tuple(r_std) if with_rotation else None)


def pool_scores(scores: Sequence[RecordingScore], runtimes_s: Sequence[float],
                n_frames_total: int, lengths_m: Sequence[float]) -> PooledScore:
    """Pool recording scores: summaries over every scored frame, lengths over every segment.

    ``n_frames_total`` is the number of test frames of the split (recordings a method failed on
    included), so coverage says how much of the test set a method covered.
    """
    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0)

    six = [s for s in scores if s.errors.rotation_deg is not None]
    dof = 6 if six and len(six) == len(scores) else (5 if scores else 0)
    with_rot = bool(six)
    n_est = sum(len(s.errors.t) for s in scores)
    runtime = float(sum(runtimes_s))
    n_valid = sum(int(s.errors.valid.sum()) for s in scores)
    return PooledScore(
        dof=dof,
        n_frames=int(n_frames_total),
        n_valid=n_valid,
        coverage=n_valid / n_frames_total if n_frames_total else math.nan,
        translation_mm=summarize(cat([s.errors.translation_mm for s in scores])),
        rotation_deg=summarize(cat([s.errors.rotation_deg for s in six])) if with_rot else None,
        direction_deg=summarize(cat([s.errors.direction_deg for s in scores])),
        roll_deg=summarize(cat([s.errors.roll_deg for s in six])) if with_rot else None,
        runtime_s=runtime,
        frames_per_s=n_est / runtime if runtime > 0 else math.nan,
        ms_per_frame=1e3 * runtime / n_est if n_est else math.nan,
        lengths=_pool_lengths(scores, lengths_m, with_rot),
    )
