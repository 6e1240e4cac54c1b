"""Noise levels from residuals against ground truth: an oracle for tests, benchmarks and
diagnostics, never used by a registered method."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fusionlab.errors import MethodError
from fusionlab.geometry import angle_between, interpolate_poses
from fusionlab.types import Recording

from ..calibration.types import Calibration, NoiseModel
from ..common import prepare


def oracle_noise(recordings: Sequence[Recording], calibration: Calibration) -> NoiseModel:
    """Robust noise levels from residuals against ground truth (tests, benchmarks, diagnostics).

    The sigmas are 1.4826 * median |r| (inlier levels, as a robust fitter reports them; the
    graph's Huber kernel handles the outliers): EVO per-frame increment residual
    ``Log(dT_gt^-1 dT_evo)`` per axis, magnetic position residual ``p_WM - (p_WB + R_WB p_BM)``
    per axis and axis angle ``angle(m_W, R_WB m_B) / sqrt(2)`` per tangent axis, the ground truth
    interpolated at the samples' camera times. Registered methods use the noise of their own
    calibration (:func:`baselines.calibration.calibrate`), never this.
    """
    rot, trans, pos, ang = [], [], [], []
    for r in recordings:
        if r.gt is None:
            raise MethodError("oracle noise needs ground truth", recording=r.name)
        prep = prepare(r, calibration)
        ev, gt = prep.evo, r.gt.poses
        ok = ev.inc_valid[1:]
        if ok.any():
            d = (gt[:-1].inv() @ gt[1:])[ok].inv() @ ev.inc[1:][ok]
            rot.append(d.rotation.as_rotvec().ravel())
            trans.append(np.asarray(d.translation).ravel())
        mg = prep.mag
        v = mg.valid & (mg.t_cam >= r.gt.t[0]) & (mg.t_cam <= r.gt.t[-1])
        if v.any():
            T = interpolate_poses(r.gt.t, gt, mg.t_cam[v])
            pos.append((mg.p_WM[v] - T.apply(calibration.p_BM_m)).ravel())
            ang.append(angle_between(mg.m_W[v], T.rotation.apply(calibration.m_B)) / math.sqrt(2))

    def sigma(parts: list[np.ndarray], default: float) -> float:
        if not parts:
            return default
        return float(1.4826 * np.median(np.abs(np.concatenate(parts))))

    d = NoiseModel()
    return NoiseModel(sigma(trans, d.evo_trans_m), sigma(rot, d.evo_rot_rad),
                      sigma(pos, d.mag_pos_m), sigma(ang, d.mag_axis_rad))
