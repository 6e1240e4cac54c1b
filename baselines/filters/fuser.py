"""The ``ekf`` and ``ukf`` fusers and their streaming form (baselines/filters/__init__.py
describes the filter).

:class:`KalmanFuser` calibrates (:class:`baselines.common.CalibratedFuser`), prepares a
recording (:func:`baselines.common.prepare`), releases its magnetic samples at the camera frames
(:func:`baselines.measurement.frame_batches`) and runs one engine
(:class:`baselines.filters.engine._Engine`) over them; :class:`FilterStream` feeds the same
engine one measurement at a time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.errors import MethodError
from fusionlab.fuser import Estimate, Measurement, StreamingFuser
from fusionlab.geometry import Pose
from fusionlab.types import Recording, Trajectory, is_evo_map_origin

from ..calibration import clock_for
from ..calibration.types import Calibration, ClockModel
from ..common import (
    CalibratedFuser,
    Prepared,
    RepeatFilter,
    prepare,
    screened_frame,
    screened_mag,
)
from ..measurement import MagQueue, RawMag, frame_batches
from .config import FilterConfig
from .cores import FilterState, _Core, _EkfCore, _UkfCore
from .engine import _Engine

__all__ = ["KalmanFuser", "EKF", "UKF", "FilterStream"]

_I3 = np.eye(3)
_I6 = np.eye(6)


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

    def _engine(self, initial_pose: Pose | None, camera: str = "") -> _Engine:
        """The engine of one recording (or stream) from ``camera``."""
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
        batches = self._frame_batches(recording, prep)
        eng = self._engine(initial_pose, recording.meta.camera)
        max_var = self.config.max_valid_pos_sigma_m ** 2
        Rs, ps = np.tile(_I3, (n, 1, 1)), np.zeros((n, 3))
        covs = np.tile(_I6, (n, 1, 1))
        valid = np.zeros(n, dtype=bool)
        for i, mags in enumerate(batches):
            ok = bool(tracked[i])
            fs = eng.frame(float(t_f[i]), R_V[i] if ok else None, p_V[i] if ok else None, mags,
                           new_map=prep.evo.new_map(i))
            if fs is not None:
                Rs[i], ps[i], covs[i] = fs.R, fs.p, fs.P[:6, :6]
                # vouched for unless its position is that uncertain (no sensor for a while)
                valid[i] = float(np.linalg.eigvalsh(fs.P[3:6, 3:6])[-1]) <= max_var
        info = self._info(eng, prep.clock)
        info["skipped"] = skipped
        return _estimate_from(self.name, recording.name, t_f, Rs, ps, covs, valid, info)

    def _frame_batches(self, recording: Recording, prep: Prepared) -> list[list[RawMag]]:
        """The magnetic samples released at each camera frame (a raw-reading filter appends
        each sample's readings)."""
        return frame_batches(prep.mag, recording.frame_times)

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
        return FilterStream(self._engine(initial_pose, camera or ""), self.calibration,
                            camera=camera or "", clock=clock or ClockModel())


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
        self._queue = MagQueue()
        self._t_last: float | None = None
        self._lost = False  #: the last frame was untracked (a new map may follow)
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
        skipped, t, v = screened_frame(self._repeats, m, self._t_last)
        self.skipped += skipped
        if not math.isfinite(t):
            return None
        self._t_last = t
        R_VB = p_VB = None
        new_map = v is not None and self._lost and bool(is_evo_map_origin(v))
        self._lost = v is None
        if v is not None:
            R_VC = Rotation.from_quat(v[3:7]).as_matrix()
            R_VB = R_VC @ self._R_CB  # T_VB = T_VC(t / s) T_BC^-1
            p_VB = R_VC @ self._t_CB + v[:3] / self._scale
        fs = self._engine.frame(t, R_VB, p_VB, self._queue.release(t), new_map=new_map)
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
        self._queue.push((t_cam, p_W, m_W / math.sqrt(m_W @ m_W)))
