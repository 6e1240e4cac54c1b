"""``ekf-selfcal``: the error-state EKF that estimates its own calibration, online.

The calibration is state, not input (docs/conventions.md, "Self-calibration"): beside the body
pose the error state holds the hand-eye transform, EVO's scale, the array pose, the magnet's
lever arm and axis and the magnetic clock offset, each started at the design value with the
spread the simulator draws it from as its prior (:class:`SelfCalConfig`). No ground truth enters
and there is no calibration step: :meth:`EKFSelfCal.fit` only measures the sensors' noise levels
from the training streams (:func:`baselines.calibration.noise_from_streams`, which refuses a
recording with ground truth).

Error state (25; order :data:`STATE_SLICES`)::

    [dtheta_B (3), dp_W (3),  theta_X (3), t_X (3), f (1),  theta_W (3), t_W (3),
     p_BM (3), u_m (2), delta (1)]

- **Reference.** Every recording is prepared (:func:`baselines.common.prepare`) under a
  reference calibration, the prior mean (the design: identity hand-eye, unit scale, identity
  array pose, raw clock), so the EVO front-end and the magnetic samples are those of the
  uncalibrated filter: body poses ``B0`` in V, samples in ``W0`` on the reference clock. The
  state holds the corrections from there.
- **Hand-eye and scale.** ``X = T_B B0 = (R_X, t_X)`` (``R_X Exp(theta_X)``, right
  perturbation) and ``f = s0 / s``. A front-end increment ``(dR0, dp0)`` of ``B0`` is the body
  increment ``dR = R_X dR0 R_X^T``, ``dp = R_X dp0s + (I - dR) t_X`` with the rescaled
  ``dp0s = f dp0 + (1 - f)(I - dR0) t_B0C``. Hence (Jacobians of the motion,
  :meth:`_SelfCalCore.predict`; ``e_*`` the errors of ``t_X`` and ``f``)
  ``dtheta' = dR^T dtheta + (dR^T - I) R_X theta_X`` and ``dp' = dp - R [dp]x dtheta +
  R (J_X theta_X + (I - dR) e_t + R_X dp0c e_f)`` with ``J_X = dR [t_X]x (dR^T - I) R_X -
  R_X [dp0s]x`` and ``dp0c = dp0 - (I - dR0) t_B0C``: the hand-eye lever enters only through
  rotation, the scale only through translation, the hand-eye rotation through either
  (observability: docs/conventions.md). The compensation of a sample within its frame also
  depends on the hand-eye and scale; that sub-frame term is left out of ``H``.
- **Array pose.** ``W0 -> W``: ``(W, w)`` (``W Exp(theta_W)``); a sample measured in W0 is
  predicted as ``W^T (p + R l - w)`` and its axis as ``W^T R b``.
- **Lever arm and axis.** ``p_BM`` additive; ``m_B = n / |n|``, ``n = m_B0 + B0^T u_m`` in the
  fixed tangent basis ``B0`` of the design axis (no basis switching as the estimate moves).
- **Clock.** ``delta = t_cam0 - t_cam``: how far the reference clock places a sample after its
  true camera time. Samples are released at the first frame at or after ``t_cam0 - delta``
  (the current estimate) and compensated from there; the innovation's sensitivity to the rest
  of the offset is minus the magnet's rate of change at the sample (position: ``R R_D (v +
  omega x p_BM)``; axis: ``R R_D (omega x m_B)``, the frame's body twist). The drift is not a
  state: over a 40 s test part 50 ppm move the offset by 2 ms, far below what the data resolve
  (the drift stays the reference's, reported as such).

Updates are the plain EKF's (filterpy, Joseph form: :func:`baselines._filterpy_adapter.kf_update`)
through the same engine (:class:`baselines.filters.engine._Engine`: gating, recovery, replays,
bridges, delayed samples), the reset after each update re-linearizing the three rotation errors
(``G = I - [d/2]x`` above 1e-3 rad). With every calibration prior at zero and the reference the
true calibration, the filter is the plain ``ekf`` with that calibration (the tests check it to
1e-9). The estimated calibration and its covariance at every frame are in the estimate's
``info["selfcal"]`` (:func:`selfcal_history`), for the convergence figures and the
calibration check of the report.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Estimate, Fuser
from fusionlab.geometry import Pose
from fusionlab.lie import hat, so3_exp, sphere_chart_jacobian, tangent_basis
from fusionlab.types import Recording

from .._filterpy_adapter import GaussianStep, ensure_pd, kf_predict, kf_update
from ..calibration.types import Calibration, ClockModel, NoiseModel
from ..common import prepare
from ..measurement import MagQueue, MagSample, RawMag, mag_arrays
from .config import FilterConfig
from .cores import FilterState, _Core
from .engine import _Engine
from .fuser import FilterStream, KalmanFuser, _check_camera, _estimate_from
from .motion import EvoSpan, Motion, MotionKind

__all__ = ["SelfCalConfig", "CalState", "CalPriorState", "EKFSelfCal", "SelfCalRun",
           "SelfCalStream", "N_STATES", "STATE_SLICES", "OFFSET_PRIOR_S", "selfcal_calibration",
           "reference_history"]

_I3 = np.eye(3)
_Z3 = np.zeros(3)

#: The error state's blocks (see the module docstring).
STATE_SLICES: dict[str, slice] = {
    "pose_rot": slice(0, 3), "pose_pos": slice(3, 6),
    "T_BC_rot": slice(6, 9), "T_BC_trans": slice(9, 12), "scale": slice(12, 13),
    "T_WS_rot": slice(13, 16), "T_WS_trans": slice(16, 19),
    "p_BM": slice(19, 22), "m_B": slice(22, 24), "clock_offset": slice(24, 25),
}
N_STATES = 25
_XR, _XT, _F = slice(6, 9), slice(9, 12), 12
_WR, _WT = slice(13, 16), slice(16, 19)
_PBM, _MB, _OFF = slice(19, 22), slice(22, 24), 24
_POSE_DIAG = (np.arange(6), np.arange(6))
_CAL_DIAG = (np.arange(6, N_STATES), np.arange(6, N_STATES))

#: The clock offset's prior (s): the rms of the simulator's draw, |t0| uniform in [20, 120] ms
#: with either sign (``fusionlab.sim.clock.ClockParams``): ``sqrt((a^2 + a b + b^2) / 3)``.
OFFSET_PRIOR_S = math.sqrt((0.020 ** 2 + 0.020 * 0.120 + 0.120 ** 2) / 3.0)

#: Below this rotation correction (rad) the reset Jacobian is skipped (as the plain filter's).
_RESET_MIN_RAD = 1e-3


@dataclass(frozen=True)
class SelfCalConfig(FilterConfig):
    """Options of ``ekf-selfcal``: the filter's (:class:`FilterConfig`) and the calibration
    priors, 1-sigma per axis, around the reference (the design values by default).

    The priors are the spread the simulator draws the as-built set-up from
    (``fusionlab.sim.simulate.MountParams``: hand-eye 3 deg and 1 mm, array 1.5 deg and 3 mm,
    lever arm 0.8 mm, axis tilt 2 deg; the clock offset's draw of ``ClockParams``,
    :data:`OFFSET_PRIOR_S`); the simulator does not draw EVO's scale, its cameras have fixed
    scales 0.94-1.09 (``fusionlab.sim.evo.CAMERAS``), whose rms deviation of ``1/s`` from 1 is
    0.066: ``prior_scale`` 0.07. A prior of 0 clamps its state at the reference.
    ``noise_from_streams``: :meth:`EKFSelfCal.fit` measures the noise levels from the training
    streams; otherwise the given (or the reference's) :class:`NoiseModel` is used.
    ``history_every``: the calibration is recorded every this many frames.

    The noise multipliers differ from the plain filter's (1, 3, 2.5): the stream-measured EVO
    noise is its white part (the increments' roughness), while EVO also drifts (a bias walking
    with the path), which a self-calibrating filter would otherwise read as hand-eye and scale;
    and the magnetic samples' time-correlated errors would be read as array pose and lever arm
    (the axis's most: about 2 deg per mm of position error). ``calibration_walk_per_s``: the
    calibration states walk, their variance growing by this fraction of each one's prior
    variance per second, up to the prior's (a state the motion does not excite stays at its
    prior), so that those correlated errors do not make the filter overconfident in its
    constants (docs/conventions.md, "Self-calibration": the NEES); it costs translation
    accuracy, so it is off by default. The four were chosen on held-out 1000-frame windows of
    development seed 1's training parts (``tools/tune-selfcal --method ekf-selfcal``, its long
    window: 54 grid points; the procedure and the neighbours of the choice in
    docs/conventions.md).
    """

    evo_noise_scale: float = 3.0
    mag_pos_noise_scale: float = 4.0
    mag_axis_noise_scale: float = 7.0
    prior_hand_eye_rot_rad: float = float(np.deg2rad(3.0))
    prior_hand_eye_trans_m: float = 1.0e-3
    prior_scale: float = 0.07
    prior_array_rot_rad: float = float(np.deg2rad(1.5))
    prior_array_trans_m: float = 3.0e-3
    prior_lever_m: float = 0.8e-3
    prior_axis_rad: float = float(np.deg2rad(2.0))
    prior_offset_s: float = OFFSET_PRIOR_S
    calibration_walk_per_s: float = 0.0
    noise_from_streams: bool = True
    history_every: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in self._PRIORS:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"SelfCalConfig.{name} must be finite and >= 0, got {v!r}")
        if self.history_every < 1:
            raise ConfigError("SelfCalConfig.history_every must be >= 1")
        w = self.calibration_walk_per_s
        if not (math.isfinite(w) and w >= 0):
            raise ConfigError(f"SelfCalConfig.calibration_walk_per_s must be finite and >= 0, "
                              f"got {w!r}")

    _PRIORS = ("prior_hand_eye_rot_rad", "prior_hand_eye_trans_m", "prior_scale",
               "prior_array_rot_rad", "prior_array_trans_m", "prior_lever_m", "prior_axis_rad",
               "prior_offset_s")

    def prior_variances(self) -> np.ndarray:
        """The calibration block's prior variances (19, order of :data:`STATE_SLICES`)."""
        s = [self.prior_hand_eye_rot_rad] * 3 + [self.prior_hand_eye_trans_m] * 3 \
            + [self.prior_scale] + [self.prior_array_rot_rad] * 3 \
            + [self.prior_array_trans_m] * 3 + [self.prior_lever_m] * 3 \
            + [self.prior_axis_rad] * 2 + [self.prior_offset_s]
        return np.square(np.array(s))

    @classmethod
    def from_any(cls, config: Any) -> SelfCalConfig:  # noqa: D102
        from fusionlab.options import config_from

        return config_from(cls, config, "SelfCalConfig")


# --- the calibration state ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True, eq=False)
class CalState:
    """The nominal calibration: corrections of the reference (module docstring)."""

    R_X: np.ndarray
    t_X: np.ndarray
    f: float
    W: np.ndarray
    w: np.ndarray
    p_BM: np.ndarray
    u_m: np.ndarray
    m_B: np.ndarray
    J_m: np.ndarray  #: d m_B / d u_m (3, 2)
    offset: float  #: delta (s)

    @staticmethod
    def axis(m0: np.ndarray, B0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``m = n / |n|``, ``n = m0 + B0^T u``, and ``d m / d u = (I - m m^T) B0^T / |n|``."""
        n = m0 + B0.T @ u
        r = math.sqrt(float(n @ n))
        m = n / r
        return m, (B0.T - np.outer(m, m @ B0.T)) / r

    @classmethod
    def reference(cls, p_BM: np.ndarray, m_B: np.ndarray) -> CalState:
        return cls(_I3.copy(), _Z3.copy(), 1.0, _I3.copy(), _Z3.copy(),
                   np.array(p_BM, dtype=np.float64), np.zeros(2),
                   np.array(m_B, dtype=np.float64), tangent_basis(m_B).T.copy(), 0.0)

    def moved(self, dx: np.ndarray, m0: np.ndarray, B0: np.ndarray) -> CalState:
        """This state corrected by the calibration part of an error-state mean ``dx``."""
        u = self.u_m + dx[_MB]
        m, J = self.axis(m0, B0, u) if dx[_MB].any() else (self.m_B, self.J_m)
        return CalState(_rotated(self.R_X, dx[_XR]), self.t_X + dx[_XT], self.f + float(dx[_F]),
                        _rotated(self.W, dx[_WR]), self.w + dx[_WT], self.p_BM + dx[_PBM], u, m,
                        J, self.offset + float(dx[_OFF]))


@dataclass(frozen=True, eq=False)
class CalPriorState:
    """Where the calibration starts and how sure it is: the ``state`` (corrections of the
    reference) and the covariance ``cov`` (19, 19; the error state's order from ``T_BC_rot``) of
    its error. Default (None where taken): the reference with the design priors of
    :class:`SelfCalConfig`; ``graph-batch-selfcal`` passes what the lab's streams gave."""

    state: CalState
    cov: np.ndarray


def _rotated(R: np.ndarray, d: np.ndarray) -> np.ndarray:
    return R @ so3_exp(d) if d.any() else R


def _reset(P: np.ndarray, d: np.ndarray, block: slice) -> None:
    """In place: ``P <- G P G^T`` for the rotation error ``block`` re-linearized after a
    correction ``d`` (``G = I - [d/2]x`` on the block; skipped below 1e-3 rad)."""
    x, y, z = d.tolist()
    if x * x + y * y + z * z < _RESET_MIN_RAD ** 2:
        return
    G = _I3 - 0.5 * hat(d)
    P[block, :] = G @ P[block, :]
    P[:, block] = P[:, block] @ G.T


# --- the core ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, eq=False)
class _BodyMotion:
    """A front-end motion mapped through the calibration: the body increment ``(dR, dp, phi)``,
    the rescaled ``dp0s`` and the camera part ``dp0c`` of the front-end increment."""

    dR: np.ndarray
    dp: np.ndarray
    phi: np.ndarray
    dp0s: np.ndarray
    dp0c: np.ndarray

    def back(self, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`baselines.filters.motion.Motion.back`, for the body increment."""
        return so3_exp(-beta * self.phi), (-beta) * (self.dp @ self.dR)


class _SelfCalCore(_Core):
    """The augmented EKF: motion and measurement Jacobians in the calibration too.

    ``t_B0C``: the reference hand-eye's translation (the front-end's increments are of B0);
    ``m0``: the reference magnet axis (the chart of ``u_m``)."""

    def __init__(self, cfg: FilterConfig, t_B0C: np.ndarray, m0: np.ndarray) -> None:
        super().__init__(cfg)
        self.t0 = np.array(t_B0C, dtype=np.float64)
        self._has_t0 = bool(np.any(self.t0))
        self.m0 = np.array(m0, dtype=np.float64)
        self.B0 = tangent_basis(self.m0)
        self._I = np.eye(N_STATES)
        self._Q = np.zeros((N_STATES, N_STATES))
        self._memo: tuple[Any, Any, _BodyMotion] | None = None
        #: the calibration's random walk, variance per second (zero: constants), and the
        #: variances it stops at (the prior's: an unexcited state stays at its prior)
        self.walk = np.zeros(N_STATES - 6)
        self.walk_cap = np.zeros(N_STATES - 6)
        #: the time of the step being filtered and of the last prediction (set by the engine)
        self.t_now: float | None = None
        self.t_last: float | None = None

    def convert(self, c: CalState, dR0: np.ndarray, dp0: np.ndarray, phi0: np.ndarray
                ) -> _BodyMotion:
        """A front-end increment of B0 as the body's under the calibration ``c``."""
        f = c.f
        if self._has_t0:
            lever = (_I3 - dR0) @ self.t0
            dp0c = dp0 - lever
            dp0s = f * dp0 + (1.0 - f) * lever
        else:
            dp0c, dp0s = dp0, f * dp0
        RX = c.R_X
        dR = RX @ dR0 @ RX.T
        dp = RX @ dp0s + c.t_X - dR @ c.t_X
        return _BodyMotion(dR, dp, RX @ phi0, dp0s, dp0c)

    def motion(self, c: CalState, m: Motion) -> _BodyMotion:
        """:meth:`convert` of a frame's motion (kept for the samples of the same frame)."""
        memo = self._memo
        if memo is not None and memo[0] is m and memo[1] is c:
            return memo[2]
        bm = self.convert(c, m.dR, m.dp, m.phi)
        self._memo = (m, c, bm)
        return bm

    def body_motion(self, fs: FilterState, dR: np.ndarray, dp: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        from fusionlab.lie import so3_log

        bm = self.convert(fs.cal, dR, dp, so3_log(dR))
        return bm.dR, bm.dp

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        c = fs.cal
        bm = self.motion(c, m)
        R, dR, dp = fs.R, bm.dR, bm.dp
        Rdp = R @ dp
        F = self._I.copy()
        F[:3, :3] = dR.T
        F[3:6, :3] = -(hat(Rdp) @ R)
        A = (dR.T - _I3) @ c.R_X  # the body increment's rotation error per theta_X
        F[:3, _XR] = A
        F[3:6, _XR] = R @ (dR @ hat(c.t_X) @ A - c.R_X @ hat(bm.dp0s))
        F[3:6, _XT] = R - R @ dR
        F[3:6, _F] = R @ (c.R_X @ bm.dp0c)
        Q = self._Q.copy()
        Q[_POSE_DIAG] = m.q
        t_now, t_last = self.t_now, self.t_last
        if t_now is not None and t_last is not None and t_now > t_last and self.walk.any():
            room = np.maximum(self.walk_cap - np.diagonal(fs.P)[6:], 0.0)
            Q[_CAL_DIAG] = np.minimum(self.walk * (t_now - t_last), room)
        self.t_last = t_now
        P = kf_predict(fs.P, F, Q)
        return FilterState(R @ dR, fs.p + Rdp, P, fs.n_rejected, fs.rejected, c)

    def linearize(self, fs: FilterState, samples: Sequence[MagSample]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Residual ``y = z - h`` (in W0) and Jacobian ``H`` (dof k, 25) of stacked samples."""
        c = fs.cal
        R, p = fs.R, fs.p
        Wt = c.W.T
        WtR = Wt @ R
        m = self.model.dof
        H = np.zeros((m * len(samples), N_STATES))
        y = np.empty(m * len(samples))
        for j, s in enumerate(samples):
            o = j * m
            R_D = _I3 if s.R_D is None else s.R_D
            Rl = R @ s.lever
            hp = Wt @ (p + Rl - c.w)
            y[o:o + 3] = s.z_p - hp
            H[o:o + 3, :3] = -(hat(Wt @ Rl) @ WtR)
            H[o:o + 3, 3:6] = Wt
            H[o:o + 3, _WR] = hat(hp)
            H[o:o + 3, _WT] = -Wt
            WtRD = WtR @ R_D
            H[o:o + 3, _PBM] = WtRD
            if s.rate_p is not None:
                H[o:o + 3, _OFF] = -(WtR @ s.rate_p)
            if m == 5:
                a = WtR @ s.axis
                c0, c1, Jt = sphere_chart_jacobian(s.z_m, a)
                J = np.array(Jt)
                y[o + 3] = -c0
                y[o + 4] = -c1
                Ja = J @ hat(a)
                H[o + 3:o + 5, :3] = -(Ja @ WtR)
                H[o + 3:o + 5, _WR] = Ja
                H[o + 3:o + 5, _MB] = J @ (WtRD @ c.J_m)
                if s.rate_a is not None:
                    H[o + 3:o + 5, _OFF] = -(J @ (WtR @ s.rate_a))
        return y, H

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        y, H = self.linearize(fs, samples)
        return kf_update(fs.P, y, H, r)

    def inject(self, fs: FilterState, dx: np.ndarray, P: np.ndarray) -> FilterState:
        dth = dx[:3]
        R = fs.R
        if dth.any():
            R = R @ so3_exp(dth)
            _reset(P, dth, slice(0, 3))
        c = fs.cal
        if dx[6:].any():
            _reset(P, dx[_XR], _XR)
            _reset(P, dx[_WR], _WR)
            c = c.moved(dx, self.m0, self.B0)
        return FilterState(R, fs.p + dx[3:6], 0.5 * (P + P.T), fs.n_rejected, fs.rejected, c)


# --- the engine ----------------------------------------------------------------------------------
class _SelfCalEngine(_Engine):
    """The filter engine with the augmented state: initial covariance, samples compensated
    through the estimated calibration, the positive-definiteness check on the states that have
    a prior."""

    core: _SelfCalCore

    def __init__(self, core: _SelfCalCore, cfg: SelfCalConfig, reference: Calibration,
                 initial_pose: Pose | None, start: CalPriorState | None = None) -> None:
        super().__init__(core, cfg, reference, initial_pose)
        if start is None:
            self.cal0 = CalState.reference(reference.p_BM_m, reference.m_B)
            self.prior_cov = np.diag(cfg.prior_variances())
        else:
            self.cal0, self.prior_cov = start.state, np.array(start.cov, dtype=np.float64)
            if self.prior_cov.shape != (N_STATES - 6, N_STATES - 6):
                raise ConfigError(f"a start prior's covariance is {N_STATES - 6} x "
                                  f"{N_STATES - 6}, got {self.prior_cov.shape}")
        self.prior = np.diag(self.prior_cov).copy()
        core.walk = cfg.calibration_walk_per_s * self.prior
        core.walk_cap = self.prior
        active = np.r_[np.ones(6, bool), self.prior > 0]
        self._pd_ix = None if active.all() else np.ix_(np.flatnonzero(active),
                                                       np.flatnonzero(active))

    # the core's random walk integrates over the time between predictions: the engine's
    # current time is the core's, and a replay predicts again from its reference frame
    @property
    def _t_now(self) -> float | None:
        return self.core.t_now

    @_t_now.setter
    def _t_now(self, t: float | None) -> None:
        self.core.t_now = t

    def _replay(self, span: EvoSpan, t: float, mags: Sequence[RawMag],
                late: Sequence[RawMag] = ()) -> FilterState:
        self.core.t_last = span.t_ref
        return super()._replay(span, t, mags, late)

    @property
    def offset(self) -> float:
        """The current clock-offset estimate ``delta`` (s)."""
        return self.cal0.offset if self.fs is None else self.fs.cal.offset

    def _augment(self, fs: FilterState) -> FilterState:
        self.core.t_last = self.core.t_now
        P = np.zeros((N_STATES, N_STATES))
        P[:6, :6] = fs.P
        P[6:, 6:] = self.prior_cov
        return FilterState(fs.R, fs.p, P, cal=self.cal0)

    def _init_pose(self, pose: Pose) -> FilterState:
        return self._augment(super()._init_pose(pose))

    def _init_mag(self, s: MagSample) -> FilterState:
        return self._augment(super()._init_mag(s))

    def _ensure_pd(self, fs: FilterState) -> FilterState:
        ix = self._pd_ix
        if ix is None:
            return super()._ensure_pd(fs)
        sub, repaired = ensure_pd(fs.P[ix])
        if not repaired:
            return fs
        self.counters.pd_repairs += 1
        P = fs.P.copy()
        P[ix] = sub
        return FilterState(fs.R, fs.p, P, fs.n_rejected, fs.rejected, fs.cal)

    def _samples(self, motion: Motion, t: float, dt: float, mags: Sequence[RawMag],
                 bridge: tuple[float, float] | None = None,
                 fs: FilterState | None = None) -> list[MagSample]:
        c = self.cal0 if fs is None else fs.cal
        moving = motion.kind is not MotionKind.NONE
        bm = self.core.motion(c, motion) if moving else None
        rates = bm is not None and dt > 0
        if rates:
            assert bm is not None
            omega, vel = bm.phi / dt, bm.dp / dt
            Om = hat(omega)
            rate_p0 = vel + Om @ c.p_BM
            rate_a0 = Om @ c.m_B
        out: list[MagSample] = []
        for (t_s, z_p, z_m), beta in self._timely(t, dt, mags):
            if beta == 0.0 or bm is None:
                R_D, lever, axis = _I3, c.p_BM, c.m_B
            else:
                R_D, t_D = bm.back(beta)
                lever, axis = t_D + R_D @ c.p_BM, R_D @ c.m_B
            rp = R_D @ rate_p0 if rates else None
            ra = R_D @ rate_a0 if rates else None
            out.append(MagSample(z_p, z_m, lever, axis,
                                 self._extra_var(motion, t_s, beta, dt, bridge), R_D, rp, ra))
        return out

    def _delayed_sample(self, fs: FilterState, item: RawMag, R_D: np.ndarray,
                        t_D: np.ndarray, extra: tuple[float, float]) -> MagSample:
        # the front-end's chain (of B0) through the calibration; no rate: a delayed sample's
        # time is the guard's, not the offset state's
        c = fs.cal
        bm = self.core.convert(c, R_D, t_D, _Z3)
        return MagSample(item[1], item[2], bm.dp + bm.dR @ c.p_BM, bm.dR @ c.m_B, extra, bm.dR)


# --- the fuser -----------------------------------------------------------------------------------
class EKFSelfCal(KalmanFuser):
    """``ekf-selfcal``: the error-state EKF with the calibration in its state (module docstring).

    ``EKFSelfCal().fit(train).estimate(rec.stripped(), initial_pose=T0)``; ``reference=``
    replaces the design values as the prior mean (e.g. the truth, with zero priors, in tests),
    ``noise=`` the noise levels (then ``fit`` needs no data).
    """

    name = "ekf-selfcal"
    _core_cls = _SelfCalCore

    def __init__(self, config: SelfCalConfig | Mapping[str, Any] | None = None, *,
                 reference: Calibration | None = None, noise: NoiseModel | None = None) -> None:
        Fuser.__init__(self, SelfCalConfig.from_any(config))
        self.calibrated = False
        #: no calibration is fitted: the estimates carry their own (``info["selfcal"]``)
        self.calibration = None
        self._injected = False
        self.reference = Calibration.nominal() if reference is None else reference
        self.noise = noise
        if noise is not None or not self.config.noise_from_streams:
            self.noise = noise or self.reference.noise
            self._fitted = True

    def _fit(self, train: list[Recording]) -> None:
        if self.noise is not None and (self._fitted or not self.config.noise_from_streams):
            return
        from ..calibration import noise_from_streams

        self.noise = noise_from_streams([r.stripped() for r in train])

    def _reference_for(self, recording: Recording) -> Calibration:
        """The prior mean for one recording, with the fitted noise levels."""
        assert self.noise is not None
        return self.reference.with_(noise=self.noise, estimate_unseen_clock=False)

    def _selfcal_engine(self, ref: Calibration, camera: str, initial_pose: Pose | None,
                        start: CalPriorState | None = None) -> _SelfCalEngine:
        t0 = np.asarray(ref.hand_eye(camera).translation, dtype=np.float64)
        core = _SelfCalCore(self.config, t0, ref.m_B)
        return _SelfCalEngine(core, self.config, ref, initial_pose, start)

    def run(self, recording: Recording, initial_pose: Pose | None,
            start: CalPriorState | None = None) -> SelfCalRun:
        """The filter over one recording (``gt``-free): poses, covariances, validity, the
        calibration's history and the final state (what :meth:`estimate` reports, and where
        ``graph-batch-selfcal`` starts from). ``start``: the calibration's initial estimate and
        covariance (default: the reference and the design priors)."""
        if not self._fitted or self.noise is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first",
                              recording=recording.name)
        n = len(recording.evo)
        if n == 0:
            raise MethodError("recording has no camera frames", recording=recording.name)
        ref = self._reference_for(recording)
        cam = recording.meta.camera
        prep = prepare(recording, ref)
        t_f = recording.frame_times
        R_V = prep.evo.poses_V.rotation.as_matrix()
        p_V = np.asarray(prep.evo.poses_V.translation)
        tracked = prep.evo.frame_valid
        t_m, p_m, m_m = mag_arrays(prep.mag)
        eng = self._selfcal_engine(ref, cam, initial_pose, start)
        hist = _History(n, self.config.history_every)
        max_var = self.config.max_valid_pos_sigma_m ** 2
        Rs, ps = np.tile(_I3, (n, 1, 1)), np.zeros((n, 3))
        covs = np.tile(np.eye(6), (n, 1, 1))
        valid = np.zeros(n, dtype=bool)
        j = 0
        for i in range(n):
            off = eng.offset  # release at the current clock estimate: t_cam0 - delta <= t_i
            k = max(int(np.searchsorted(t_m, t_f[i] + off, side="right")), j)
            mags = [(float(t_m[q]) - off, p_m[q], m_m[q]) for q in range(j, k)]
            j = k
            ok = bool(tracked[i])
            fs = eng.frame(float(t_f[i]), R_V[i] if ok else None, p_V[i] if ok else None, mags)
            if fs is not None:
                Rs[i], ps[i], covs[i] = fs.R, fs.p, fs.P[:6, :6]
                valid[i] = float(np.linalg.eigvalsh(fs.P[3:6, 3:6])[-1]) <= max_var
                hist.add(i, float(t_f[i]), fs)
        skipped = int((recording.evo.valid & ~prep.evo.frame_valid).sum()
                      + (recording.mag.valid & ~prep.mag.valid).sum())
        return SelfCalRun(Rs, ps, covs, valid, eng, ref, cam, prep.clock, skipped,
                          hist.to_dict(ref, cam, prep.clock, eng))

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        r = self.run(recording, initial_pose)
        info = self._selfcal_info(r.engine, r.clock, r.reference, r.camera)
        info["skipped"] = r.skipped
        info["selfcal"] = r.history
        return _estimate_from(self.name, recording.name, recording.frame_times, r.R, r.p,
                              r.covariances, r.valid, info)

    def _selfcal_info(self, eng: _SelfCalEngine, clock: ClockModel, ref: Calibration,
                      camera: str) -> dict[str, Any]:
        cal = selfcal_calibration(eng.fs, ref, camera, clock)
        return {"calibrated": False, "self_calibrated": True,
                "clock_offset_s": cal.clocks["_"].offset_s if cal else clock.offset_s,
                "clock_drift": clock.drift, "covariance_order": "dtheta_body, dp_world",
                "noise": self.noise.to_dict() if self.noise else None,
                **eng.counters.to_dict(), **eng.guard.counters, "config": self.config.to_dict()}

    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None, clock: ClockModel | None = None) -> SelfCalStream:
        """The streaming form: push ``evo`` and ``mag`` measurements in time order (the
        camera, for the reference hand-eye, from ``recording`` or given; the reference clock
        is the reference calibration's for ``recording``, else ``clock``, else raw)."""
        if not self._fitted or self.noise is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first")
        ref = self.reference.with_(noise=self.noise, estimate_unseen_clock=False)
        if recording is not None:
            camera = recording.meta.camera if camera is None else camera
            if clock is None:
                clock = ref.clocks.get(recording.name, ClockModel())
        _check_camera(ref, camera or "", None)
        eng = self._selfcal_engine(ref, camera or "", initial_pose)
        return SelfCalStream(eng, ref, camera=camera or "", clock=clock or ClockModel())


@dataclass(frozen=True, eq=False)
class SelfCalRun:
    """:meth:`EKFSelfCal.run` over one recording: per frame ``R``, ``p``, the pose
    ``covariances`` and ``valid``; the ``engine`` (its final state ``engine.fs``, the
    calibration in ``engine.fs.cal``), the ``reference`` calibration, ``camera`` and reference
    ``clock``, the ``skipped`` samples and the calibration's ``history``."""

    R: np.ndarray
    p: np.ndarray
    covariances: np.ndarray
    valid: np.ndarray
    engine: _SelfCalEngine
    reference: Calibration
    camera: str
    clock: ClockModel
    skipped: int
    history: dict[str, Any]


class _OffsetQueue(MagQueue):
    """:class:`MagQueue` releasing at the engine's current clock-offset estimate: the samples
    with ``t_cam0 - delta <= t``, their times moved by ``-delta``."""

    def __init__(self, engine: _SelfCalEngine) -> None:
        super().__init__()
        self._engine = engine

    def release(self, t: float) -> list[RawMag]:
        off = self._engine.offset
        ready = [(s[0] - off, s[1], s[2]) for s in self._pending if s[0] <= t + off]
        self._pending = [s for s in self._pending if s[0] > t + off]
        return ready


class SelfCalStream(FilterStream):
    """``ekf-selfcal`` one measurement at a time (:class:`FilterStream` under the reference
    calibration, the magnetic samples released at the current clock-offset estimate)."""

    def __init__(self, engine: _SelfCalEngine, reference: Calibration, *, camera: str,
                 clock: ClockModel) -> None:
        super().__init__(engine, reference, camera=camera, clock=clock)
        self._queue = _OffsetQueue(engine)
        self._reference, self._camera, self._clock = reference, camera, clock

    @property
    def calibration(self) -> Calibration | None:
        """The current estimate of the calibration (None before the filter starts)."""
        eng = self._engine
        assert isinstance(eng, _SelfCalEngine)
        return selfcal_calibration(eng.fs, self._reference, self._camera, self._clock)


# --- what the filter estimated -------------------------------------------------------------------
def selfcal_calibration(fs: FilterState | None, reference: Calibration, camera: str,
                        clock: ClockModel) -> Calibration | None:
    """The calibration a self-calibrating state holds, as a :class:`Calibration` (camera
    ``camera``; its clock under the key ``"_"``, the recording's); None before the start."""
    if fs is None or fs.cal is None:
        return None
    c: CalState = fs.cal
    T0 = reference.hand_eye(camera)
    R0 = T0.rotation.as_matrix()
    T_BC = _pose(c.R_X @ R0, c.R_X @ np.asarray(T0.translation) + c.t_X)
    S0 = reference.T_WS
    T_WS = _pose(c.W @ S0.rotation.as_matrix(), c.W @ np.asarray(S0.translation) + c.w)
    scale = reference.scale(camera) / c.f
    off = clock.offset_s + (1.0 + clock.drift) * c.offset
    return Calibration(T_WS=T_WS, T_BC={camera: T_BC}, evo_scale={camera: scale},
                       p_BM_m=c.p_BM, m_B=c.m_B, clocks={"_": ClockModel(off, clock.drift)},
                       estimate_unseen_clock=False, noise=reference.noise, calibrated=True)


def _pose(R: np.ndarray, t: np.ndarray) -> Pose:
    from scipy.spatial.transform import Rotation

    return Pose(np.array(t, dtype=np.float64), Rotation.from_matrix(R))


class _History:
    """The calibration estimate and its 1-sigma at the recorded frames."""

    def __init__(self, n: int, every: int) -> None:
        self.every = every
        self.t: list[float] = []
        self.cal: list[CalState] = []
        self.sigma: list[np.ndarray] = []
        self.n = n

    def add(self, i: int, t: float, fs: FilterState) -> None:
        if i % self.every and i != self.n - 1:
            return
        self.t.append(t)
        self.cal.append(fs.cal)
        self.sigma.append(np.sqrt(np.maximum(np.diag(fs.P)[6:], 0.0)))

    def to_dict(self, ref: Calibration, camera: str, clock: ClockModel,
                eng: _SelfCalEngine) -> dict[str, Any]:
        """Plain arrays: per recorded frame the estimated ``T_BC`` (rotation vector, rad;
        translation, m), ``scale``, ``T_WS`` (rotation vector, translation), ``p_BM``,
        ``m_B``, the clock ``offset_s`` (the recording's ``t0``), and ``sigma`` (the 1-sigma
        of each calibration error state, order :data:`STATE_SLICES` from ``T_BC_rot``, the
        scale's that of ``f = s0 / s``); the reference's values (``reference``, one row) and
        the prior's sigmas beside them."""
        from scipy.spatial.transform import Rotation

        T0 = ref.hand_eye(camera)
        R0 = T0.rotation.as_matrix()
        t0 = np.asarray(T0.translation)
        S0 = ref.T_WS
        RS0, tS0 = S0.rotation.as_matrix(), np.asarray(S0.translation)
        cs = self.cal
        if not cs:
            return {"t": np.zeros(0)}
        RX = np.array([c.R_X for c in cs])
        W = np.array([c.W for c in cs])
        out = {
            "camera": camera,
            "t": np.array(self.t),
            "T_BC_rotvec": Rotation.from_matrix(RX @ R0).as_rotvec(),
            "T_BC_t": np.einsum("nij,j->ni", RX, t0) + np.array([c.t_X for c in cs]),
            "scale": ref.scale(camera) / np.array([c.f for c in cs]),
            "T_WS_rotvec": Rotation.from_matrix(W @ RS0).as_rotvec(),
            "T_WS_t": np.einsum("nij,j->ni", W, tS0) + np.array([c.w for c in cs]),
            "p_BM": np.array([c.p_BM for c in cs]),
            "m_B": np.array([c.m_B for c in cs]),
            "offset_s": clock.offset_s + (1.0 + clock.drift) * np.array([c.offset for c in cs]),
            "drift": clock.drift,
            "sigma": np.array(self.sigma),
            **reference_history(ref, camera, clock, np.sqrt(eng.prior)),
        }
        return out


def reference_history(ref: Calibration, camera: str, clock: ClockModel,
                      prior_sigma: np.ndarray) -> dict[str, Any]:
    """The parts of a self-calibration history that are not estimates: the ``reference`` (the
    design values the corrections start from, one row each, in the history's form), the
    prior's 1-sigma and the ``state_slices`` of the calibration block."""
    T0 = ref.hand_eye(camera)
    S0 = ref.T_WS
    return {
        "prior_sigma": prior_sigma,
        "reference": {
            "T_BC_rotvec": T0.rotation.as_rotvec()[None],
            "T_BC_t": np.asarray(T0.translation)[None], "scale": np.array([ref.scale(camera)]),
            "T_WS_rotvec": S0.rotation.as_rotvec()[None],
            "T_WS_t": np.asarray(S0.translation)[None], "p_BM": ref.p_BM_m[None],
            "m_B": ref.m_B[None], "offset_s": np.array([clock.offset_s])},
        "state_slices": {k: [v.start - 6, v.stop - 6] for k, v in STATE_SLICES.items()
                         if v.start >= 6},
    }
