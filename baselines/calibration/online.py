"""The clock of a recording without ground truth (a test recording never seen in training).

The magnet as EVO sees it (through the calibrated hand-eye and scale) against the magnetic
samples: the cross-correlation of ``clock`` for the coarse offset, then least squares over offset
and drift with one rigid ``T_SV`` per window (variable projection). :func:`clock_for` is what
every classical method asks: the fitted clock of a training recording, this estimate for an
unseen one, or the raw clock when uncalibrated.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict
from dataclasses import asdict

import numpy as np

from fusionlab.types import Recording

from ..evo_body import evo_body_poses_V
from .clock import ClockEstimate, _coarse, _fit_clock, _Track, _wahba
from .config import CalibrationError, ClockSearchConfig, RobustLoss, _plain
from .robust import _robust_sigma
from .streams import _mag_valid, _segments
from .types import Calibration, ClockModel

__all__ = ["clock_for", "estimate_clock_online", "estimate_clock_online_detailed"]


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


def _windows(track: _Track, window_s: float) -> list[tuple[int, float, float]]:
    """Pieces (segment, t_start, t_end) of each tracking segment, at most ``window_s`` long."""
    out = []
    for k in range(len(track.segments)):
        t0, t1 = float(track.t0[k]), float(track.t1[k])
        n = max(int(math.ceil((t1 - t0) / window_s - 1e-9)), 1)
        edges = np.linspace(t0, t1, n + 1)
        out += [(k, float(edges[i]), float(edges[i + 1])) for i in range(n)]
    return out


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

