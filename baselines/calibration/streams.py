"""A recording as the calibration fits read it: tracking segments, valid magnetic samples, and
the ground truth at any camera time."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from fusionlab.types import Recording


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges [a, b) of the runs of True in ``valid``."""
    d = np.diff(np.concatenate([[0], np.asarray(valid, dtype=np.int8), [0]]))
    return [(int(a), int(b)) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1),
                                             strict=True)]


def _mag_valid(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, positions and axes of the valid magnetic samples (writable copies)."""
    m = rec.mag
    v = m.valid
    return np.array(m.t[v]), np.array(m.values[v, :3]), np.array(m.values[v, 3:6])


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

