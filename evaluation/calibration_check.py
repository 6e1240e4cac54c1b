"""The calibration a classical method estimated, against the simulator's truth.

A fitted method that exposes a :class:`~baselines.calibration_types.Calibration` as its
``calibration`` attribute (the classical fusers do) is checked here: hand-eye ``T_BC`` and EVO
scale per camera, array pose ``T_WS``, magnet lever arm ``p_BM`` and axis ``m_B``, and the clock
of every test recording (``baselines.calibration.clock_for``: fitted on the training part of
the same recording, or estimated online from the recording's own streams).

Errors (all against :class:`~fusionlab.types.Truth`):

- rotation: angle of ``R_true^T R_est`` (deg); translation: ``|t_est - t_true|`` (mm);
- scale: ``100 (s_est / s_true - 1)`` (%); lever arm ``|p_est - p_true|`` (mm);
  axis: angle between ``m_est`` and ``m_true`` (deg);
- clock: offset ``t0_est - t0_true`` (ms), drift ``d_est - d_true`` (ppm), and the largest error
  of the mapped magnetic time ``t0 + (1 + d) t`` over the recording's frames (ms).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from baselines.calibration_types import Calibration, ClockModel
from fusionlab.geometry import Pose, angle_between
from fusionlab.types import Recording, Truth

__all__ = ["CalibrationCheck", "check_calibration", "check_learnt_extrinsics", "hand_eye_errors",
           "hand_eye_worst", "pose_errors"]


def pose_errors(est: Pose, true: Pose) -> dict[str, float]:
    """Rotation (deg) and translation (mm) error of one estimated rigid transform."""
    return {
        "rot_deg": float(np.degrees((true.rotation.inv() * est.rotation).magnitude())),
        "trans_mm": float(1e3 * np.linalg.norm(np.asarray(est.translation)
                                               - np.asarray(true.translation))),
    }


def hand_eye_errors(T_BC: Pose, scale: float, truth: Truth) -> dict[str, float]:
    """One camera's hand-eye rotation (deg) and translation (mm) errors and its EVO scale error
    (%) against the truth."""
    e = pose_errors(T_BC, truth.T_BC)
    e["scale_pct"] = float(100.0 * (float(scale) / truth.evo_scale - 1.0))
    return e


def hand_eye_worst(hand_eye: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """The largest of each :func:`hand_eye_errors` figure over cameras."""
    return {"T_BC_rot_deg": max(v["rot_deg"] for v in hand_eye.values()),
            "T_BC_trans_mm": max(v["trans_mm"] for v in hand_eye.values()),
            "evo_scale_pct": max(abs(v["scale_pct"]) for v in hand_eye.values())}


@dataclass(frozen=True)
class CalibrationCheck:
    """Errors of one calibration; ``worst`` gathers the largest of each kind."""

    hand_eye: Mapping[str, Mapping[str, float]]  #: camera -> rot_deg, trans_mm, scale_pct
    T_WS: Mapping[str, float]
    p_BM_mm: float
    m_B_deg: float
    clocks: Mapping[str, Mapping[str, float]]  #: test recording -> offset_ms, drift_ppm, ...

    @property
    def worst(self) -> dict[str, float]:
        out: dict[str, float] = {"T_WS_rot_deg": self.T_WS["rot_deg"],
                                 "T_WS_trans_mm": self.T_WS["trans_mm"],
                                 "p_BM_mm": self.p_BM_mm, "m_B_deg": self.m_B_deg}
        if self.hand_eye:
            out.update(hand_eye_worst(self.hand_eye))
        if self.clocks:
            out["clock_offset_ms"] = max(abs(v["offset_ms"]) for v in self.clocks.values())
            out["clock_map_ms"] = max(v["max_map_ms"] for v in self.clocks.values())
            out["clock_drift_ppm"] = max(abs(v["drift_ppm"]) for v in self.clocks.values())
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"hand_eye": {k: dict(v) for k, v in self.hand_eye.items()},
                "T_WS": dict(self.T_WS), "p_BM_mm": self.p_BM_mm, "m_B_deg": self.m_B_deg,
                "clocks": {k: dict(v) for k, v in self.clocks.items()}, "worst": self.worst}


def _clock_errors(clock: ClockModel, rec: Recording) -> dict[str, float]:
    assert rec.truth is not None
    tr = rec.truth
    t = rec.frame_times
    true_map = tr.clock_offset_s + (1.0 + tr.clock_drift) * t
    return {
        "offset_ms": 1e3 * (clock.offset_s - tr.clock_offset_s),
        "drift_ppm": 1e6 * (clock.drift - tr.clock_drift),
        "max_map_ms": float(1e3 * np.max(np.abs(clock.cam_to_mag(t) - true_map))) if len(t)
        else 0.0,
    }


def check_calibration(calibration: Calibration, test_recordings: Mapping[str, Recording],
                      test_clocks: Mapping[str, ClockModel] | None = None
                      ) -> CalibrationCheck | None:
    """Errors of ``calibration`` against the truth carried by ``test_recordings``.

    ``test_clocks`` are the clocks the method used on each test recording (from
    ``clock_for(calibration, recording.stripped())``); recordings without one are skipped. None when
    no recording carries truth (real data).
    """
    recs = [r for r in test_recordings.values() if r.truth is not None]
    if not recs:
        return None
    hand_eye: dict[str, dict[str, float]] = {}
    for r in recs:
        cam = r.meta.camera
        assert r.truth is not None
        if cam in calibration.T_BC and cam not in hand_eye:
            hand_eye[cam] = hand_eye_errors(calibration.T_BC[cam], calibration.scale(cam),
                                            r.truth)
    tr0 = recs[0].truth
    assert tr0 is not None
    clocks = {}
    for r in recs:
        if test_clocks is not None and r.name in test_clocks:
            clocks[r.name] = _clock_errors(test_clocks[r.name], r)
    return CalibrationCheck(
        hand_eye=hand_eye,
        T_WS=pose_errors(calibration.T_WS, tr0.T_WS),
        p_BM_mm=float(1e3 * np.linalg.norm(calibration.p_BM_m - tr0.p_BM_m)),
        m_B_deg=float(np.degrees(angle_between(calibration.m_B, tr0.m_B))),
        clocks=clocks,
    )


def check_learnt_extrinsics(extrinsics: Mapping[str, Mapping[str, Any]],
                            test_recordings: Mapping[str, Recording]) -> dict[str, Any] | None:
    """Errors of the hand-eye transforms and EVO scales a network learnt (``{camera: {"T_BC":
    Pose, "evo_scale": s}}``, :meth:`deep.fuser.EndoVMFuseNet.learnt_extrinsics`) against the
    truth of the test recordings' cameras, with the same errors for the identity the network
    starts from. None without truth or without a learnt camera among the test recordings."""
    cams: dict[str, dict[str, float]] = {}
    start: dict[str, dict[str, float]] = {}
    identity = Pose(np.zeros(3), Rotation.identity())
    for r in test_recordings.values():
        cam = r.meta.camera
        if r.truth is None or cam not in extrinsics or cam in cams:
            continue
        cams[cam] = hand_eye_errors(extrinsics[cam]["T_BC"], extrinsics[cam]["evo_scale"],
                                    r.truth)
        start[cam] = hand_eye_errors(identity, 1.0, r.truth)
    if not cams:
        return None
    return {"hand_eye": cams, "worst": hand_eye_worst(cams),
            "identity_worst": hand_eye_worst(start)}
