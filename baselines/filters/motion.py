"""The EVO front-end of the filters: a camera frame's body motion and what it came from.

Per camera frame, :func:`advance_motion` turns EVO's body pose in V into the motion to apply,
``T <- T (dR, dp)`` with ``dT = T_VB(ref)^-1 T_VB(i)``, or, where EVO gives no usable increment
(tracking loss, a segment start, an outlier frame), the velocity model's; an increment spanning
more than one frame (:class:`EvoSpan`) lets the engine re-filter the frames since the last
accepted one (baselines/filters/__init__.py describes the filter).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from fusionlab.lie import so3_exp, so3_log

from ..common import gap_continuous
from .config import FilterConfig

__all__ = ["MotionKind", "EvoSpan", "Motion", "MotionState", "StepNoiseFn", "advance_motion"]

#: An EVO increment's process-noise variances (6,) from its rotation vector (3,), translation
#: (3,) and the frames it spans
StepNoiseFn = Callable[[np.ndarray, np.ndarray, int], np.ndarray]

_I3 = np.eye(3)


class MotionKind(Enum):
    """Where a frame's motion came from."""

    NONE = "none"  #: first frame: no motion
    EVO = "evo"  #: an accepted EVO increment
    VELOCITY = "velocity"  #: the velocity model (tracking loss, segment start, outlier frame)


@dataclass(frozen=True, slots=True, eq=False)
class EvoSpan:
    """An EVO increment ``(dR, dp) = T_VB(ref)^-1 T_VB(i)`` over more than one frame, from the
    last accepted EVO frame (time ``t_ref``): across skipped outlier frames, or across a
    tracking loss (``bridge``: it then also carries EVO's relocalization error)."""

    dR: np.ndarray
    dp: np.ndarray
    phi: np.ndarray
    t_ref: float
    frames: int
    bridge: bool


@dataclass(frozen=True, slots=True, eq=False)
class Motion:
    """Body motion from the previous frame to this one: ``T <- T (dR, dp)``; ``phi = Log dR``;
    ``q`` the process-noise variances (6,) of ``[dtheta, dp]``; ``span`` the EVO increment from
    the last accepted frame when it covers more than this frame (see :class:`EvoSpan`)."""

    dR: np.ndarray
    dp: np.ndarray
    phi: np.ndarray
    q: np.ndarray
    kind: MotionKind
    outlier: bool = False
    span: EvoSpan | None = None

    def back(self, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """The motion from ``beta`` intervals before the frame to the frame, inverted:
        ``D = (Exp(-beta phi), -beta dR^T dp)`` (constant body twist over the interval)."""
        return so3_exp(-beta * self.phi), (-beta) * (self.dp @ self.dR)


@dataclass(frozen=True, slots=True, eq=False)
class MotionState:
    """The EVO front-end: last frame time and index; the last accepted EVO frame (body pose in
    V, kept across tracking losses) and whether EVO has tracked without a break since it; the
    motion the velocity model applied since it; the smoothed and the last accepted twist."""

    t: float | None = None
    i: int = 0
    ref_R: np.ndarray | None = None
    ref_p: np.ndarray | None = None
    ref_t: float = 0.0
    ref_i: int = 0
    tracking: bool = False  #: EVO tracked every frame since the reference
    acc_R: np.ndarray | None = None  #: None: nothing applied since the reference
    acc_p: np.ndarray | None = None
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: body rate (rad/s)
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: body velocity (m/s)
    twist_known: bool = False
    t_last_evo: float = 0.0
    outlier_run: int = 0
    last_omega: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: last accepted rate
    last_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))



# --- the EVO front-end ------------------------------------------------------------------------
def _velocity_motion(ms: MotionState, t: float, dt: float, cfg: FilterConfig) -> Motion:
    """Velocity model over dt: ``dT = (Exp(omega k dt), v k dt)``, k = exp(-t_loss / decay)."""
    k = math.exp(-(t - ms.t_last_evo) / cfg.velocity_decay_s) if ms.twist_known else 0.0
    phi = ms.omega * (k * dt)
    qr, qt = cfg.loss_rot_sigma_rad_sqrt_s ** 2 * dt, cfg.loss_trans_sigma_m_sqrt_s ** 2 * dt
    return Motion(so3_exp(phi), ms.vel * (k * dt), phi, np.array([qr, qr, qr, qt, qt, qt]),
                  MotionKind.VELOCITY)


def advance_motion(ms: MotionState, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None,
                   cfg: FilterConfig, q_evo: np.ndarray, *,
                   new_map: bool = False, step_q: StepNoiseFn | None = None
                   ) -> tuple[MotionState, Motion]:
    """One camera frame through the EVO front-end: (new front-end state, motion to apply).

    ``R_VB, p_VB`` is the frame's body pose in V (None when EVO lost track); ``q_evo`` the
    per-frame EVO process-noise variances (6,); ``new_map``: EVO starts a new map at this frame
    (after a loss; docs/conventions.md, "EVO maps"): a new segment with no bridge into it;
    ``step_q``: an accepted increment's variances from the increment itself (its rotation
    vector, translation and the frames it spans), in place of ``q_evo`` per frame.
    """
    i = ms.i
    tracked = R_VB is not None
    if ms.t is None:  # first frame
        zero = np.zeros(3)
        new = MotionState(t, i + 1, R_VB, p_VB, t, i, tracked)
        return new, Motion(_I3, zero, zero, np.zeros(6), MotionKind.NONE)
    dt = t - ms.t
    if not tracked:  # tracking loss: velocity model, the reference is kept for a bridge
        return replace(ms, t=t, i=i + 1, tracking=False, outlier_run=0), \
            _velocity_motion(ms, t, dt, cfg)
    if ms.ref_R is None:  # EVO tracks for the first time: a segment starts here
        return replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i, tracking=True,
                       acc_R=None, acc_p=None), _velocity_motion(ms, t, dt, cfg)
    # candidate increment from the reference frame: dT = T_VB(ref)^-1 T_VB(i)
    dR = ms.ref_R.T @ R_VB
    dp = (p_VB - ms.ref_p) @ ms.ref_R
    span, k = t - ms.ref_t, i - ms.ref_i
    phi = so3_log(dR)
    if not ms.tracking and new_map:  # a new map: its V is not the old one, nothing bridges
        return replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i, tracking=True,
                       acc_R=None, acc_p=None), _velocity_motion(ms, t, dt, cfg)
    if not ms.tracking:  # first frame after a loss: a new segment; the increment may bridge it
        m = _velocity_motion(ms, t, dt, cfg)
        # a gap of a few frames whose increment continues the last accepted twist is a dropout,
        # not a relocalization: replayed like skipped outlier frames (no relocalization error)
        dropout = (ms.twist_known and ms.t_last_evo == ms.ref_t
                   and gap_continuous(ms.last_omega, ms.last_vel, dR, dp, span, k - 1))
        bridge = EvoSpan(dR, dp, phi, ms.ref_t, k, not dropout)
        new = replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i, tracking=True,
                      acc_R=None, acc_p=None)
        if dropout:
            new = replace(new, last_omega=phi / span, last_vel=dp / span, t_last_evo=t)
        return new, Motion(m.dR, m.dp, m.phi, m.q, m.kind, False, bridge)
    outlier = False
    if ms.twist_known:
        # against the last accepted increment's rates (constant velocity over one frame)
        pr, pt = ms.last_omega * span, ms.last_vel * span
        dev_r, dev_t = phi - pr, dp - pt
        f = cfg.evo_outlier_frac
        outlier = (math.sqrt(dev_r @ dev_r) > cfg.evo_outlier_rot_rad * k + f * math.sqrt(pr @ pr)
                   or math.sqrt(dev_t @ dev_t) > cfg.evo_outlier_trans_m * k
                   + f * math.sqrt(pt @ pt))
    if outlier:
        m = _velocity_motion(ms, t, dt, cfg)
        m = Motion(m.dR, m.dp, m.phi, m.q, m.kind, True)
        if ms.outlier_run < cfg.evo_max_outlier_run:  # skip this frame, keep the reference
            if ms.acc_R is None:
                acc_R, acc_p = m.dR, m.dp
            else:
                acc_R, acc_p = ms.acc_R @ m.dR, ms.acc_p + ms.acc_R @ m.dp
            return replace(ms, t=t, i=i + 1, acc_R=acc_R, acc_p=acc_p,
                           outlier_run=ms.outlier_run + 1), m
        # EVO keeps the jump: restart the segment here; the increment may still bridge the
        # skipped frames (fast motion) unless the filter finds it inconsistent (a real jump)
        m = Motion(m.dR, m.dp, m.phi, m.q, m.kind, True, EvoSpan(dR, dp, phi, ms.ref_t, k, True))
        return replace(ms, t=t, i=i + 1, ref_R=R_VB, ref_p=p_VB, ref_t=t, ref_i=i,
                       acc_R=None, acc_p=None, outlier_run=0), m
    # accepted: twist by exponential average of the increment's rates
    a = 1.0 - math.exp(-span / cfg.velocity_smoothing_s) if ms.twist_known else 1.0
    rate_w, rate_v = phi / span, dp / span
    omega = ms.omega + a * (rate_w - ms.omega)
    vel = ms.vel + a * (rate_v - ms.vel)
    new = MotionState(t, i + 1, R_VB, p_VB, t, i, True, None, None, omega, vel, True, t, 0,
                      rate_w, rate_v)
    q = q_evo * k if step_q is None else step_q(phi, dp, k)
    if ms.acc_R is None:
        return new, Motion(dR, dp, phi, q, MotionKind.EVO)
    # after skipped frames: from the current state, acc^-1 dT (acc: what the velocity model did)
    mR = ms.acc_R.T @ dR
    mp = ms.acc_R.T @ (dp - ms.acc_p)
    return new, Motion(mR, mp, so3_log(mR), q, MotionKind.EVO, False,
                       EvoSpan(dR, dp, phi, ms.ref_t, k, False))
