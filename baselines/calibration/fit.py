"""Everything together: :func:`calibrate` fits a :class:`~baselines.calibration.types.Calibration`
on training recordings that carry ground truth, and keeps the last few in memory.

Hand-eye and EVO scale per camera (``hand_eye``), then array pose, lever arm, axis and the
training clocks (``magnetic``), then the noise levels from the residuals: EVO per-frame
increments, magnetic position and axis.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from fusionlab.types import Recording

from .config import CalibrationConfig, CalibrationError
from .hand_eye import HandEyeResult, calibrate_hand_eye, evo_noise_levels
from .magnetic import calibrate_magnetic
from .types import Calibration, NoiseModel

__all__ = ["calibrate"]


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
