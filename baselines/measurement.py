"""The 5-DoF magnetic measurement model of the filters: association, compensation, h(x), H.

A magnetic sample (already in W and on the camera clock: ``(t_cam, p_W, m_W)``, a *raw* sample
here) is processed at the first camera frame ``i`` with ``t_i >= t_cam`` (:func:`frame_batches`
for a whole recording, :class:`MagQueue` for a stream). The body motion between the sample and
the frame is compensated in the body frame (:func:`compensate`): with the frame's motion
``(dR, dp)``, ``phi = Log dR`` and ``beta = (t_i - t_s) / dt``, the body pose at the sample is
``T_WB(i) D``, ``D = (Exp(-beta phi), -beta dR^T dp)`` (a constant body twist), so the sample
sees the effective lever arm ``l = t_D + R_D p_BM`` and axis ``b = R_D m_B`` (a
:class:`MagSample`).

The model (:class:`MagModel`) of a sample at the nominal pose ``T_WB = (R, p)`` with the error
state ``dx = [dtheta, dp]`` (``R Exp(dtheta)``, ``p + dp``) is

    h(dx) = [p + dp + R Exp(dtheta) l,  chart_{z_m}(R Exp(dtheta) b)]

a 3-D position and, with the axis, a 2-D coordinate in the chart of S2 at the measured axis
``z_m`` (:func:`fusionlab.lie.sphere_chart`; the measured axis is the chart's origin, so its own
coordinate is 0). The EKF core consumes its residual and Jacobian (:meth:`MagModel.linearize`),
the UKF core its value on sigma points (:meth:`MagModel.unscented`), as filterpy's filters
consume ``Hx`` and ``HJacobian``. The whole filter is described in baselines/filters/__init__.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fusionlab.lie import rotate_many, sphere_chart, sphere_chart_jacobian, tangent_basis

from .common import MagMeasurements

__all__ = [
    "RawMag",
    "MagSample",
    "mag_arrays",
    "frame_batches",
    "MagQueue",
    "BodyMotion",
    "compensate",
    "axis_residual",
    "MagModel",
]

#: a magnetic sample in W on the camera clock: (t_cam, p_WM (3,), unit m_W (3,))
RawMag = tuple[float, np.ndarray, np.ndarray]

_I3 = np.eye(3)
_ZERO2 = np.zeros(2)


@dataclass(frozen=True, slots=True, eq=False)
class MagSample:
    """A magnetic sample ready for the update: measured ``z_p`` (W), unit ``z_m`` (W), the
    compensated body lever arm ``lever`` and axis ``axis``, and extra variances (pos, axis).

    A self-calibrating filter (:mod:`baselines.filters.selfcal`) also keeps ``R_D`` (the
    rotation of the compensation, sample body frame to frame body frame: the lever arm's and
    axis' Jacobians) and ``rate_p``, ``rate_a`` (the rates of the magnet's position and axis at
    the sample in the frame's body axes: the clock offset's Jacobian); None elsewhere."""

    z_p: np.ndarray
    z_m: np.ndarray
    lever: np.ndarray
    axis: np.ndarray
    extra_var: tuple[float, float] = (0.0, 0.0)
    R_D: np.ndarray | None = None
    rate_p: np.ndarray | None = None
    rate_a: np.ndarray | None = None


# --- association of samples to frames ---------------------------------------------------------
def _mag_order(mm: MagMeasurements) -> np.ndarray:
    """Indices of the valid, finite magnetic samples of ``prepare``, in time order."""
    keep = mm.valid & np.isfinite(mm.p_WM).all(axis=1) & np.isfinite(mm.m_W).all(axis=1)
    idx = np.flatnonzero(keep)
    return idx[np.argsort(mm.t_cam[idx], kind="stable")]


def mag_arrays(mm: MagMeasurements) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid magnetic samples (W, camera clock) of ``prepare``, time-sorted: (t, p_WM, m_W)."""
    o = _mag_order(mm)
    return mm.t_cam[o], mm.p_WM[o], mm.m_W[o]


def frame_batches(mm: MagMeasurements, t_frames: np.ndarray,
                  extra: np.ndarray | None = None) -> list[list[RawMag]]:
    """The valid samples released at each frame, in time order: frame i gets those with
    ``t_{i-1} < t_cam <= t_i`` (the first frame every sample up to it). ``extra`` (M, ...):
    each sample's row of it is appended to its tuple (the raw readings of
    :mod:`baselines.tight`)."""
    o = _mag_order(mm)
    t_m, p_m, m_m = mm.t_cam[o], mm.p_WM[o], mm.m_W[o]
    x_m = None if extra is None else extra[o]
    release = np.searchsorted(t_m, t_frames, side="right")  # samples t_cam <= t_i
    out: list[list[RawMag]] = []
    j = 0
    for k in release.tolist():
        if x_m is None:
            out.append([(float(t_m[q]), p_m[q], m_m[q]) for q in range(j, k)])
        else:
            out.append([(float(t_m[q]), p_m[q], m_m[q], x_m[q]) for q in range(j, k)])
        j = k
    return out


class MagQueue:
    """The streaming form of :func:`frame_batches`: samples wait, time-sorted, until the first
    frame at or after them."""

    def __init__(self) -> None:
        self._pending: list[RawMag] = []

    def push(self, sample: RawMag) -> None:
        self._pending.append(sample)
        self._pending.sort(key=lambda s: s[0])

    def release(self, t: float) -> list[RawMag]:
        """The samples with ``t_cam <= t``, in time order; the later ones stay."""
        ready = [s for s in self._pending if s[0] <= t]
        self._pending = [s for s in self._pending if s[0] > t]
        return ready


# --- motion compensation ----------------------------------------------------------------------
class BodyMotion(Protocol):
    """A frame's body motion (``baselines.filters.motion.Motion``)."""

    def back(self, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """``D = (R_D, t_D)``: the motion from ``beta`` intervals before the frame to the
        frame, inverted."""
        ...


def compensate(motion: BodyMotion | None, beta: float, p_BM: np.ndarray, m_B: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Effective lever arm and axis of a sample ``beta`` frame-intervals before the frame:
    ``D = motion.back(beta)``, ``l = t_D + R_D p_BM``, ``b = R_D m_B`` (``motion`` None: the
    frame has no motion, as has ``beta = 0``)."""
    if beta == 0.0 or motion is None:
        return p_BM, m_B
    R_D, t_D = motion.back(beta)
    return t_D + R_D @ p_BM, R_D @ m_B


# --- h(x) and its Jacobian --------------------------------------------------------------------
def axis_residual(z: np.ndarray, a: np.ndarray) -> tuple[float, float, list[list[float]]]:
    """EKF axis residual in plain floats: ``y = -chart_z(a)`` (2) and the rows of ``-J [a]x``,
    so that ``H_axis = rows @ R`` (``d a / d dtheta = -[a]x R``; row j of ``-J [a]x`` is
    ``a x J_j``), J the chart's Jacobian (:func:`fusionlab.lie.sphere_chart_jacobian`)."""
    c0, c1, J = sphere_chart_jacobian(z, a)
    ax, ay, az = a.tolist()
    rows = [[ay * jz - az * jy, az * jx - ax * jz, ax * jy - ay * jx] for jx, jy, jz in J]
    return -c0, -c1, rows


class MagModel:
    """h(x) of k stacked magnetic samples (``dof`` 5: position and axis; 3: position only) at
    the nominal pose ``(R, p)``, error state ``[dtheta_B, dp_W]``."""

    def __init__(self, dof: int) -> None:
        self.dof = dof
        self._templates: dict[int, np.ndarray] = {}

    def linearize(self, R: np.ndarray, p: np.ndarray, samples: Sequence[MagSample]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Residual ``y = z - h(0)`` (dof k) and Jacobian ``H = d h / d dx`` at ``dx = 0``
        (dof k, 6): ``d(R Exp(dth) l)/d dth = -R [l]x = -[R l]x R``, ``d p_WM / d dp = I``,
        the axis rows from :func:`axis_residual`."""
        m = self.dof
        H = self._template(len(samples))
        y = np.empty(m * len(samples))
        rows: list[list[float]] = []  # d h / d dtheta before the common right factor R
        for j, s in enumerate(samples):
            o = j * m
            Rl = R @ s.lever
            y[o:o + 3] = s.z_p - p - Rl  # p_WM = p + R l
            lx, ly, lz = Rl.tolist()
            rows += [[0.0, lz, -ly], [-lz, 0.0, lx], [ly, -lx, 0.0]]
            if m == 5:
                y0, y1, axis_rows = axis_residual(s.z_m, R @ s.axis)  # m_W = R b, z = 0
                y[o + 3] = y0
                y[o + 4] = y1
                rows += axis_rows
        H[:, :3] = np.array(rows) @ R
        return y, H

    def _template(self, k: int) -> np.ndarray:
        """H for k samples with the constant part (d p_WM / d dp = I) filled in."""
        t = self._templates.get(k)
        if t is None:
            m = self.dof
            t = np.zeros((m * k, 6))
            for j in range(k):
                t[j * m:j * m + 3, 3:] = _I3
            self._templates[k] = t
        return t.copy()

    def unscented(self, R: np.ndarray, p: np.ndarray, samples: Sequence[MagSample]
                  ) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
        """``(hx, z)``: h on sigma points of the error state (n, 6) -> (n, dof k), and the
        measurement z in the same coordinates (the chart coordinate of the measured axis is 0).
        """
        m = self.dof
        k = len(samples)
        if m == 5:
            V = np.array([v for s in samples for v in (s.lever, s.axis)])  # (2k, 3)
            Z = np.array([s.z_m for s in samples])
            B = np.array([tangent_basis(z) for z in Z])  # (k, 2, 3)
        else:
            V = np.array([s.lever for s in samples])

        def hx(sig: np.ndarray) -> np.ndarray:
            # per sample: p + dp + R Exp(th) l, and chart_{z_m}(R Exp(th) b)
            rot = rotate_many(sig[:, :3], V) @ R.T  # (n_sigma, 2k or k, 3)
            if m == 3:
                return (p + sig[:, None, 3:] + rot).reshape(len(sig), 3 * k)
            out = np.empty((len(sig), k, 5))
            out[:, :, :3] = p + sig[:, None, 3:] + rot[:, 0::2]
            out[:, :, 3:] = sphere_chart(rot[:, 1::2], B, Z)
            return out.reshape(len(sig), 5 * k)

        z = np.concatenate([np.concatenate([s.z_p, _ZERO2]) if m == 5 else s.z_p
                            for s in samples])
        return hx, z
