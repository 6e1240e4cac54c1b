"""``ekf-tight``: the error-state EKF updating on the 64 raw Hall readings.

The filter is ``ekf``'s (:mod:`baselines.filters`: the EVO front-end and motion, the engine's
gating with recovery, replays and bridges across tracking losses, delayed samples, Joseph-form
updates through filterpy); only the magnetic update differs. A sample is the 64 readings
(``hall``) with their 5-DoF solution (``mag``, the same instant): the solution feeds what screens
the sample (:class:`baselines.common.MagGuard`: a stuck output, a clock jump) and the start
without an initial pose; the update is on the readings, through the raw-reading model
(:mod:`baselines.tight.model`). A sample is used when both its readings and its solution are
valid.

The update of one sample at the nominal pose (error state ``[dtheta_B, dp_W]``):

1. ``h``, ``H`` of the readings at the compensated lever arm and axis (as ``ekf``'s samples).
2. **Bad sensors**: a reading that is not finite or beyond ``max_abs_reading_T`` (saturated,
   garbage) is dropped; so is one farther from its prediction than ``sensor_gate_sigma`` times
   its predicted sigma (``sqrt(R_kk + (H P H^T)_kk)``: a dead, stuck or spiking sensor), unless
   more than ``max_bad_sensor_fraction`` of them are (then the filter, not the sensors, is off
   and the sample is judged whole by its NIS gate and the recovery); and so is the reading of a
   sensor that has repeated it bit for bit ``stuck_sensor_run`` samples running (dead or stuck,
   whatever its prediction: :func:`stuck_sensors`). A sample left with fewer than
   ``min_sensors`` readings is not used (counted).
3. **Whitening**: ``L^-1`` of the used sensors' noise ``R_z`` (white per sensor plus the
   nuisance subspace, :class:`~baselines.tight.model.ArrayCalibration`, times
   ``hall_noise_scale^2``) plus the sample's extra pose variance of its compensation mapped
   through the field (``vp G_p G_p^T + va G_u G_u^T``).
4. **Compression**: the sample's information ``A = H^T W H``, ``b = H^T W y`` (``W`` the
   inverse of that noise, :meth:`~baselines.tight.model.HallModel.information`) is carried by
   the 6 numbers ``y6`` (9 with the background's states) with ``H6`` and unit noise, ``A =
   H6^T H6``, ``b = H6^T y6`` (from ``A``'s Cholesky factor or eigendecomposition,
   :func:`_compress`; the rest of the readings is orthogonal to every state direction);
   the Kalman step is filterpy's Joseph update on them
   (:func:`baselines._filterpy_adapter.kf_update`), and the NIS is that of all the used readings,
   ``y6^T S6^-1 y6 + |L^-1 y|^2 - |y6|^2``, gated at ``chi2.ppf(gate_probability, used)``.
5. **Recovery**: a rejected sample's evidence is the pose error it implies alone
   (``R6 dx = y6``), as the magnet's position and axis moved (the 5-DoF innovation's layout), so
   the engine's agreement test and inflation are the plain filter's.

The samples of one frame are linearized together (their information in stacked products) and
applied jointly when each surely passes its gate (``|L^-1 y|^2`` bounds its NIS): their
information, which adds at one state, compressed once. Else one by one (as ``ekf``'s).

**EVO's drift** (``evo_drift``): three more error states after the pose, ``beta`` (body
frame, nominal in ``FilterState.cal``), the tight graph's model of EVO's translation drift
(:mod:`baselines.tight.drift`): an accepted increment ``(dR, dp)`` moves the body by
``dp - l beta``, ``l`` its image travel (``|dp| + depth |phi|``), and ``beta`` walks by
``l walk^2``; its prior and walk are the camera's fit on the training part. No reading sees it
(zero columns of the update), the reset leaves it alone; only the odometry's agreement with
the readings over time does.

**The background** (``background_unknown``): the recording's uniform field ``B`` (W) as three
more states after the pose (and the drift), a random constant with ``background_sd_T`` per
component its prior, as the tight graph estimates it: the readings are ``h + V B`` (``V`` the
sensors' sensitivity vectors), and the array's nuisance loses the three patterns of ``B``
(:meth:`~baselines.tight.model.ArrayCalibration.without_background`: its shared nuisance, the
coil residual whole), which otherwise project the pose information along them out of every
sample. The compression decomposes the seen states' information scaled by their sizes.

**The clock test** (``clock_from_misfit``): where the magnetic timestamps step (a dropout, or
the clock jumping, :class:`~baselines.common.GuardConfig`), the guard weighs the two
hypotheses by the readings themselves (:meth:`_TightEngine.judge`): each sample's likelihood
with the body at its time under each (:meth:`_TightCore.misfits`), from the filter's state,
until it decides; a verdict so made is not monitored after (the state has then taken the
samples at the decided times). Where it cannot tell (the filter not started, or EVO not
carrying the body between the two times) the guard's own test weighs the sample.

Modes: calibrated (``calibrate`` on the training part, then :func:`baselines.tight.fit.fit_array`
with its clocks; the lever arm and axis are the raw-reading fit's) and uncalibrated (the design
array at the nominal ``T_WS``, no nuisance, ``nominal_sigma_T`` per reading, raw clocks).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Measurement, sample_time
from fusionlab.geometry import Pose
from fusionlab.lie import hat, so3_exp, tangent_basis
from fusionlab.options import config_from
from fusionlab.types import Recording

from .._filterpy_adapter import GaussianStep, kf_predict, kf_update
from ..calibration.evo_steps import DriftWalk, EvoDrift, EvoStepNoise, fit_evo_models
from ..calibration.types import Calibration, ClockModel
from ..common import Prepared
from ..filters.config import FilterConfig
from ..filters.cores import FilterState, _EkfCore, _inject
from ..filters.engine import _Engine
from ..filters.fuser import EKF, FilterStream
from ..filters.motion import Motion, MotionKind, StepNoiseFn
from ..measurement import RawMag, frame_batches
from .field import RingModel
from .fit import ArrayFitConfig, fit_array, fit_clocks
from .model import NOMINAL_HALL_SIGMA_T, ArrayCalibration, HallModel

__all__ = ["TightConfig", "HallSample", "EKFTight", "TightStream", "hall_usable",
           "tight_measurements"]


@dataclass(frozen=True)
class TightConfig(FilterConfig):
    """Options of ``ekf-tight``: the filter's (:class:`FilterConfig`) and the raw update's.

    ``hall_noise_scale``: multiplier on the array calibration's reading noise (the plain
    filter's ``mag_*_noise_scale`` are for the 5-DoF solution and serve here only the start, the
    recovery's agreement test and the bridge check). 1.5: the benchmark's *validation* parts,
    calibration fitted on the training parts, T RMSE pooled over the 20 parts 1.428 / 1.429 /
    1.395 / 1.402 mm at 1 / 1.25 / 1.5 / 2 with the background in the nuisance (before it:
    1.417 / 1.418 / 1.383 / 1.389; one part, lost by EVO and the guard's clock test for 2 s,
    is 6 mm for every fuser); re-checked in session 18 against the causal bound on the
    validation parts of seeds 0 / 1 / 2, 1.5 has the lowest summed T ratio (docs/conventions.md,
    "Choices"); ``graph-batch-tight`` chooses its own
    (:class:`~baselines.tight.graph.GraphTightConfig`); ``sensor_gate_sigma``
    4, 5 and 8 gave the same (no bad sensor in clean data). ``sensor_gate_sigma``,
    ``max_bad_sensor_fraction``, ``min_sensors``, ``max_abs_reading_T``: the bad-sensor screen
    (module docstring). ``nominal_sigma_T``: the uncalibrated mode's noise per reading.
    ``array_fit``: options of the array calibration (:class:`ArrayFitConfig`). ``octupole``: the
    ring's octupole in the model (False: the solver's pure dipole)."""

    hall_noise_scale: float = 1.5
    sensor_gate_sigma: float = 5.0
    max_bad_sensor_fraction: float = 0.25
    min_sensors: int = 16
    max_abs_reading_T: float = 0.02
    nominal_sigma_T: float = NOMINAL_HALL_SIGMA_T
    array_fit: Any = None
    octupole: bool = True
    #: the recording's uniform background field as three more states, a random constant
    #: shared by every sample (``background_sd_T`` per component its prior), the readings'
    #: patterns of it (``v_k . B``) out of the nuisance (``ArrayCalibration
    #: .without_background``): the tight graph's ``background_unknown``, in a filter. Chosen
    #: on the validation parts of seeds 0 / 1 / 2 (session 18, ``tools/tight-val --method
    #: ekf-tight --filtering 100``), T against the causal bound 1.253 / 1.385 / 1.589x
    #: projected, 1.208 / 1.263 / 1.376x as states (``background_sd_T`` 3 uT: the same to
    #: 0.003x); R and D lower on every seed too
    background_unknown: bool = True
    background_sd_T: float = 1.0e-5
    #: each training recording's clock offset re-fitted on its raw readings, then the array
    #: again with those clocks (:func:`~baselines.tight.fit.fit_clocks`)
    clock_from_readings: bool = True
    #: a sensor whose reading repeats bit for bit this many samples running (its 1 uT noise
    #: makes that impossible for a live one) is dead or stuck: from the repeat that completes
    #: the run on, its readings are masked for the bad-sensor screen (:func:`stuck_sensors`;
    #: 0: not looked for). The screen's gate alone passes a dead sensor (stuck at 0 T) far
    #: enough from the magnet that its true reading is within 5 sigma of 0, as a bias on every
    #: sample: 3 such sensors took ``ekf-tight`` on a smoke test part from 0.127 to 0.435 mm,
    #: and to 0.133 mm with the run test
    stuck_sensor_run: int = 5
    #: each accepted EVO increment's process noise from its own step, per camera (sigma =
    #: floor + frac |step|, :mod:`baselines.calibration.evo_steps`, fitted on the training
    #: part; a k-frame increment k times a frame's variance at its mean step), the
    #: translation's times ``evo_step_scale``, in place of the calibration's one pooled sigma
    #: per frame (the relocalization bridges keep it). The scale above 1 stood for what the
    #: filter did not model before ``evo_drift``, EVO's translation drift; with the drift
    #: states 1 / 1.25 / 1.5 gave T 1.924 / 1.916 / 1.917x, 2.273 / 2.307 / 2.337x, 2.478 /
    #: 2.447 / 2.432x (seeds 0 / 1 / 2, trained bound): the same, 1.5 kept. On the
    #: benchmark's validation parts (the array fitted on the training parts), T / R against
    #: the trained bound on seeds 0 / 1 / 2: pooled 2.254 / 2.838 / 3.681x and 1.895 / 1.642 /
    #: 3.295x; per step 2.036 / 2.401 / 2.819x and 1.852 / 1.561 / 3.254x; the translation's
    #: times 1.5, 1.939 / 2.346 / 2.559x and 1.846 / 1.560 / 3.247x (times 2: 1.933 / 2.368 /
    #: 2.488x, R the same; both times 1.5: R 1.862 / 1.688 / 3.271x). See also
    #: docs/conventions.md, "The tight graph's EVO noise". A calibration injected without
    #: ``evo_noise=`` keeps the pooled sigma until ``fit`` fits it
    evo_step_noise: bool = True
    evo_step_scale: float = 1.5
    #: EVO's translation drift as three more states (module docstring, "EVO's drift"): the
    #: bias per metre of image travel of the tight graph's model
    #: (:mod:`baselines.tight.drift`, its spread and walk per camera fitted on the training
    #: part, :func:`~baselines.calibration.evo_steps.fit_evo_drift`), each accepted
    #: increment's translation less its travel times the bias; needs ``evo_step_noise``. On
    #: the benchmark's validation parts (as ``evo_step_noise``'s), T against the trained
    #: bound on seeds 0 / 1 / 2 1.939 / 2.346 / 2.559x without, 1.917 / 2.337 / 2.432x with;
    #: against the causal bound (every 100th frame) 1.248 / 3.817 / 1.819x and 1.261 / 3.872 /
    #: 1.589x (seed 1's is one part's clock test, ``clock_from_misfit``)
    evo_drift: bool = True
    #: the guard's clock test (a step in the magnetic timestamps: a dropout, or the clock
    #: jumping) judged by the raw readings' misfit under both times, in place of the 5-DoF
    #: solutions' distances to EVO's path (:class:`~baselines.common.GuardConfig`). Those
    #: distances carry EVO's scale and drift errors: on the benchmark's validation part
    #: ``s1-cam3`` (development seed 1) a 0.26 s dropout was taken for a jump, the samples
    #: placed 0.24 s early, 3.3 mm of error at the part's end (0.89 mm over the part; 0.14 mm
    #: judged by the readings). Validation parts with the drift states, T against the trained
    #: bound seeds 0 / 1 1.917 / 2.337x by the distances, 1.916 / 1.617x by the readings;
    #: against the causal bound 1.261 / 3.872x and 1.254 / 1.385x (seed 2 has no step in
    #: its validation parts' timestamps)
    clock_from_misfit: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "array_fit", ArrayFitConfig.from_any(self.array_fit))
        for name in ("hall_noise_scale", "sensor_gate_sigma", "max_abs_reading_T",
                     "nominal_sigma_T", "evo_step_scale", "background_sd_T"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"TightConfig.{name} must be finite and > 0, got {v!r}")
        if self.stuck_sensor_run < 0 or self.stuck_sensor_run == 1:
            raise ConfigError("TightConfig.stuck_sensor_run must be 0 (off) or >= 2, got "
                              f"{self.stuck_sensor_run!r}")
        if not 0.0 <= self.max_bad_sensor_fraction < 1.0 or self.min_sensors < 7:
            raise ConfigError("TightConfig: max_bad_sensor_fraction in [0, 1), min_sensors >= 7")

    @classmethod
    def from_any(cls, config: Any) -> TightConfig:  # noqa: D102
        return config_from(cls, config, "TightConfig")

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["array_fit"] = self.array_fit.to_dict()
        return d


@dataclass(frozen=True, slots=True, eq=False)
class HallSample:
    """A sample ready for the raw update: its 5-DoF solution ``z_p``, ``z_m`` (W; the guard's
    and the start's), the compensated lever arm and axis, the extra variances (position, axis)
    of the compensation, and the 64 readings ``z`` (T)."""

    z_p: np.ndarray
    z_m: np.ndarray
    lever: np.ndarray
    axis: np.ndarray
    extra_var: tuple[float, float]
    z: np.ndarray


@dataclass(frozen=True, eq=False)
class _Info:
    """One sample's information at a state (:meth:`HallModel.information`): ``A = H^T W H``,
    ``b = H^T W y``, ``c = y^T W y`` (its whitened residual's square, an upper bound of its NIS),
    how many readings were used and dropped."""

    A: np.ndarray
    b: np.ndarray
    c: float
    used: int
    dropped: int

    @property
    def bound(self) -> float:
        """``|L^-1 y|^2``: an upper bound of the sample's NIS."""
        return self.c


@dataclass(frozen=True, eq=False)
class _Block:
    """The compressed update of one or more samples' information: ``y6``, ``H6`` (unit noise)
    and the whitened residual's square outside the state's directions."""

    y6: np.ndarray
    H6: np.ndarray
    perp: float


@dataclass(frozen=True, eq=False)
class _HallStep(GaussianStep):
    """A raw update's step: the readings used (its chi-square dof) and its samples'
    information (one per sample, in order) and compressed block."""

    dof: int = 0
    infos: tuple[_Info, ...] = ()
    block: _Block | None = None


def _compress(A: np.ndarray, b: np.ndarray, c: float, scale: np.ndarray | None = None
              ) -> _Block:
    """The measurement ``(y6, H6)`` with unit noise, one row per state the readings see (the
    pose's 6, and the background's 3 when it is a state), that carries the information
    ``(A = H^T W H, b = H^T W y)`` of the readings, ``H6^T H6 = A``, ``H6^T y6 = b`` (the Kalman
    step, its NIS and the least squares of the evidence are the same for any such factor):
    ``H6 = L^T``, ``y6 = L^-1 b`` from the Cholesky factor where every direction is seen
    (its smallest diagonal entry above 1e-6 of its largest), else ``A = V
    diag(w) V^T``, ``H6 = diag(sqrt w) V^T``, ``y6 = diag(1 / sqrt w) V^T b`` (directions with
    no information, such as the roll about a pure dipole's axis, get a zero row);
    ``|y|_W^2 - |y6|^2`` is what lies outside.
    ``scale``: each state's typical size (the decomposition is of ``D A D``, ``D = diag(scale)``,
    so that states in other units, a field in tesla beside a pose in metres and radians, do
    not set which directions count as informative)."""
    if scale is not None:
        A = scale[:, None] * A * scale[None, :]
        b = scale * b
    A = 0.5 * (A + A.T)
    try:  # well conditioned (every direction seen): the Cholesky factor, A = L L^T
        L = np.linalg.cholesky(A)
        d = np.diagonal(L)
        seen = bool(d.min() > 1e-6 * d.max())
    except np.linalg.LinAlgError:
        seen = False
    if seen:
        H6 = np.ascontiguousarray(L.T)
        y6 = np.linalg.solve(L, b)
    else:
        w, V = np.linalg.eigh(A)
        keep = w > 1e-12 * max(float(w[-1]), 1e-300)
        sw = np.sqrt(np.where(keep, w, 0.0))
        H6 = sw[:, None] * V.T
        y6 = np.where(keep, (V.T @ b) / np.where(keep, sw, 1.0), 0.0)
    if scale is not None:
        H6 = H6 / scale[None, :]
    return _Block(y6, H6, max(c - float(y6 @ y6), 0.0))


class _TightCore(_EkfCore):
    """``ekf``'s core (its predict) with the raw-reading update."""

    def __init__(self, cfg: TightConfig, model: HallModel,
                 drift: tuple[DriftWalk, float] | None = None,
                 background: np.ndarray | None = None) -> None:
        super().__init__(cfg)
        self.tcfg = cfg
        self.hall = model
        self.k = model.array.n_sensors
        self._last: tuple[FilterState, Any, _HallStep] | None = None
        #: EVO's drift (its walk, the depth that turns a turn into image travel); None: the
        #: 6 pose states alone
        self.drift = drift
        #: (K, 3) the readings' patterns of a uniform field when the background is a state
        #: (after the pose and the drift); None: it is not
        self.bg = None if background is None else np.ascontiguousarray(background)
        #: the states the readings see (the pose's, then the background's), and where the
        #: background's nominal lies in ``FilterState.cal``
        self.i_bg = 3 if drift is not None else 0
        self.seen = np.r_[0:6, 6 + self.i_bg:9 + self.i_bg] if self.bg is not None \
            else np.arange(6)
        self.n_states = 6 + (3 if drift is not None else 0) + (3 if self.bg is not None else 0)
        #: the seen states' typical sizes for the compression (the background's its prior sd)
        self.scale = None if self.bg is None else np.r_[np.ones(6),
                                                         np.full(3, cfg.background_sd_T)]

    def background(self, fs: FilterState) -> np.ndarray | None:
        """The state's background field (T, W), None when it is not a state."""
        return None if self.bg is None else fs.cal[self.i_bg:self.i_bg + 3]

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        """``ekf``'s predict; with EVO's drift (the 3 states after the pose, nominal
        ``fs.cal``, in the body frame), an accepted increment moves the body by its
        translation less ``l beta`` (``l`` its image travel), the bias walks by
        ``l walk^2``: ``dp' = dp - [R dp_c]x R dtheta - l R dbeta``."""
        if self.n_states == 6:
            return super().predict(fs, m)
        R = fs.R
        dp = m.dp
        F = np.eye(self.n_states)
        q = np.zeros(self.n_states)
        q[:6] = m.q
        if self.drift is not None:
            walk, depth = self.drift
            beta = fs.cal[:3]
            l = 0.0
            if m.kind is MotionKind.EVO:
                l = math.sqrt(float(m.dp @ m.dp)) + depth * math.sqrt(float(m.phi @ m.phi))
            dp = m.dp - l * beta
            F[3:6, 6:9] = -l * R
            q[6:9] = l * walk.walk ** 2
        F[:3, :3] = m.dR.T
        F[3:6, :3] = -hat(R @ dp) @ R
        P = kf_predict(fs.P, F, np.diag(q))  # the background: a constant
        return FilterState(R @ m.dR, fs.p + R @ dp, P, fs.n_rejected, fs.rejected, fs.cal)

    def inject(self, fs: FilterState, dx: np.ndarray, P: np.ndarray) -> FilterState:
        out = _inject(fs, dx, P)
        if self.n_states == 6:
            return out
        return FilterState(out.R, out.p, out.P, out.n_rejected, out.rejected,
                           fs.cal + dx[6:])

    def infos(self, fs: FilterState, samples: Sequence[HallSample]) -> list[_Info | None]:
        """Each sample's information at ``fs`` (None: too few usable readings); the samples
        that keep every reading in one stacked evaluation."""
        cfg = self.tcfg
        H, G, Y, ok, pred = self._residuals(fs, samples)
        far = ok & (Y * Y > cfg.sensor_gate_sigma ** 2 * pred)
        screened = far.sum(axis=1) <= cfg.max_bad_sensor_fraction * self.k
        used = np.where(screened[:, None], ok & ~far, ok)
        n_used = used.sum(axis=1)
        vp = np.array([s.extra_var[0] for s in samples])
        va = np.array([s.extra_var[1] for s in samples])
        out: list[_Info | None] = [None] * len(samples)
        full = np.flatnonzero(n_used == self.k)
        if len(full):
            A, b, c = self.hall.information_batch(Y[full], self._seen_H(H[full]), G[full],
                                                  vp[full], va[full])
            for i, j in enumerate(full):
                out[j] = _Info(A[i], b[i], float(c[i]), self.k, 0)
        for j in np.flatnonzero((n_used < self.k) & (n_used >= cfg.min_sensors)):
            u = used[j]
            A, b, c = self.hall.information(np.where(u, Y[j], 0.0),
                                            np.where(u[:, None], self._seen_H(H[j]), 0.0),
                                            G[j], ~u, vp[j], va[j])
            out[j] = _Info(A, b, c, int(n_used[j]), self.k - int(n_used[j]))
        return out

    def _residuals(self, fs: FilterState, samples: Sequence[HallSample]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The samples' readings at ``fs``: ``H`` (the pose's columns; the background's, when
        it is a state, are :attr:`bg` for every sample, appended by :meth:`_seen_H`), ``G``
        (:meth:`HallModel.linearize`), the residuals ``Y`` (0 where a reading is unusable),
        which are usable (finite, within ``max_abs_reading_T``) and each reading's predicted
        variance ``R_kk + (H P H^T)_kk`` over the states it sees."""
        levers = np.array([s.lever for s in samples])
        axes = np.array([s.axis for s in samples])
        h, H, G = self.hall.linearize(fs.R, fs.p, levers, axes)
        Z = np.array([s.z for s in samples])
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(Z) & (np.abs(Z) <= self.tcfg.max_abs_reading_T)
        P = fs.P
        if self.bg is None:
            pred = self.hall.sd ** 2 + np.einsum("nkj,jl,nkl->nk", H, P[:6, :6], H)
        else:  # [H, Bg] P_seen [H, Bg]^T's diagonal, Bg's share once for every sample
            Bg, j = self.bg, 6 + self.i_bg
            h += Bg @ self.background(fs)
            Pg = P[j:j + 3, j:j + 3]
            T = H @ P[:6, :6] + 2.0 * (Bg @ P[j:j + 3, :6])
            pred = (self.hall.sd ** 2 + ((Bg @ Pg) * Bg).sum(axis=1)) + (T * H).sum(axis=2)
        Y = np.where(ok, Z - h, 0.0)
        return H, G, Y, ok, pred

    def _seen_H(self, H: np.ndarray) -> np.ndarray:
        """One sample's (K, 6) or n samples' (n, K, 6) pose columns with the background's."""
        if self.bg is None:
            return H
        return np.concatenate([H, np.broadcast_to(self.bg, (*H.shape[:-1], 3))], axis=-1)

    def _seen_P(self, fs: FilterState) -> np.ndarray:
        """The covariance of the states the readings see."""
        if self.bg is None:
            return fs.P[:6, :6]
        return fs.P[np.ix_(self.seen, self.seen)]

    def misfits(self, fs: FilterState, samples: Sequence[HallSample]) -> list[float]:
        """What the clock test weighs (:meth:`_TightEngine.judge`): the same readings placed
        at each of ``samples``' poses, each's ``-2 log`` likelihood up to one constant,
        ``y^T S^-1 y + log det S`` with ``S = H P H^T + R'``, ``R' = R_z + G V G^T`` (the
        state's uncertainty discounts a pose error, which moves every reading at once; ``V``
        the sample's extra pose variance, the motion's noise between its time and the state's),
        ``log det S = log det R_z + log det(I + V G^T R_z^-1 G) + log det(I + P H^T R'^-1 H)``
        less the first, common to all, on the readings usable at all of them (a reading more
        than ``sensor_gate_sigma`` predicted sigma off at every pose is a bad sensor's,
        whatever the time)."""
        H, G, Y, ok, pred = self._residuals(fs, samples)
        far = Y * Y > self.tcfg.sensor_gate_sigma ** 2 * pred
        use = ok.all(axis=0) & ~(ok & far).all(axis=0)
        P = self._seen_P(fs)
        out = []
        for j, s in enumerate(samples):
            y, Gj = np.where(use, Y[j], 0.0), np.where(use[:, None], G[j], 0.0)
            A, b, c = self.hall.information(y, np.where(use[:, None], self._seen_H(H[j]), 0.0),
                                            G[j], ~use, *s.extra_var)
            M = np.eye(len(P)) + P @ A
            nis = c - float(b @ np.linalg.solve(M, P @ b))
            GWG = self.hall.information(y, Gj, None, ~use)[0]
            V = np.repeat(np.asarray(s.extra_var, dtype=np.float64), 3)
            out.append(nis + float(np.linalg.slogdet(M)[1])
                       + float(np.linalg.slogdet(np.eye(6) + V[:, None] * GWG)[1]))
        return out

    def step(self, fs: FilterState, infos: Sequence[_Info]) -> _HallStep:
        """The joint Joseph update of ``fs`` by the samples' summed information (independent
        readings at one state add), compressed to one block of the states they see."""
        if len(infos) == 1:
            A, b, c = infos[0].A, infos[0].b, infos[0].c
        else:
            A = sum(i.A for i in infos)
            b = sum(i.b for i in infos)
            c = sum(i.c for i in infos)
        blk = _compress(A, b, c, self.scale)
        H = blk.H6
        if len(fs.P) > len(self.seen):  # the drift states: no reading sees them
            H = np.zeros((len(blk.y6), len(fs.P)))
            H[:, self.seen] = blk.H6
        st = kf_update(fs.P, blk.y6, H, np.ones(len(blk.y6)))
        return _HallStep(st.dx, st.P, st.y, st.S, st.nis + blk.perp,
                         sum(i.used for i in infos), tuple(infos), blk)

    def propose(self, fs: FilterState, samples: Sequence[Any], r: np.ndarray) -> GaussianStep:
        """The joint step (``r`` unused: the noise is the array's); the last single-sample
        step is kept, since the engine's gate asks for it again at the same state."""
        if len(samples) == 1 and self._last is not None and self._last[0] is fs \
                and self._last[1] is samples[0]:
            return self._last[2]
        infos = self.infos(fs, samples)
        if any(i is None for i in infos):
            step = _HallStep(np.zeros(len(fs.P)), fs.P, np.zeros(0), None, math.inf, 0, ())
        else:
            step = self.step(fs, infos)  # type: ignore[arg-type]
        if len(samples) == 1:
            self._last = (fs, samples[0], step)
        return step


class _TightEngine(_Engine):
    """The plain engine with raw-reading samples (:class:`HallSample`) and their update."""

    core: _TightCore

    def __init__(self, core: _TightCore, cfg: TightConfig, calib: Calibration,
                 initial_pose: Pose | None) -> None:
        super().__init__(core, cfg, calib, initial_pose)
        self._gates: dict[int, float] = {}
        #: readings dropped by the bad-sensor screen; samples with too few usable readings
        self.hall_counters = {"hall_sensors_dropped": 0, "hall_unusable": 0}
        #: the time of the last frame whose motion was not an accepted EVO increment
        self._t_blind = -math.inf
        if cfg.clock_from_misfit:
            self.guard.judge = self.judge

    def frame(self, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None,
              mags: Sequence[RawMag], *, new_map: bool = False) -> FilterState | None:
        fs = super().frame(t, R_VB, p_VB, mags, new_map=new_map)
        if self.ms.t_last_evo != t:
            self._t_blind = t
        return fs

    def judge(self, item: RawMag, t_dropout: float, t_jump: float
              ) -> tuple[float, float] | None:
        """The guard's clock test on the raw readings (:attr:`baselines.common.MagGuard
        .judge`): the sample's misfit (:meth:`_TightCore.misfit`) at the body's pose at each
        time, seen from the current state as a delayed sample's (the dead-reckoned chain
        between past frames; after the last frame, the last accepted twist carried on). None
        (the guard's own test then) before the filter starts, before its oldest frame kept,
        and where EVO did not carry the body over any frame since the earlier time: there the
        motion between the two times is the velocity model's guess, and the hypothesis whose
        pose lies before the guess began wins by its sharper prior, whatever the readings
        (the benchmark's validation part ``s3-cam4``, seed 0: a dropout within a tracking
        loss taken for a jump, 3.1 mm after the loss)."""
        fs = self.fs
        if fs is None or not self.past or self._t_blind > min(t_dropout, t_jump):
            return None
        samples = []
        for t_s in (t_dropout, t_jump):
            dt = t_s - self.past[-1][0]
            if dt > 0.0:  # after the last frame: the twist carried on
                R_D, t_D, extra = so3_exp(self.ms.omega * dt), self.ms.vel * dt, (0.0, 0.0)
            else:
                since = self._since(t_s)
                if since is None:
                    return None
                R_D, t_D, dq = since
                extra = (float(dq[3]), float(dq[0]))
            samples.append(self._delayed_sample(fs, item, R_D, t_D, extra))
        a, b = self.core.misfits(fs, samples)
        return a, b

    def _augment(self, fs: FilterState) -> FilterState:
        """A start with the states a core appends: EVO's drift (zero, the fitted spread as its
        prior), the background (zero, ``background_sd_T``)."""
        core = self.core
        n = core.n_states
        if n == 6:
            return fs
        P = np.zeros((n, n))
        P[:6, :6] = fs.P
        if core.drift is not None:
            P[6:9, 6:9] = core.drift[0].prior ** 2 * np.eye(3)
        if core.bg is not None:
            j = 6 + core.i_bg
            P[j:j + 3, j:j + 3] = core.tcfg.background_sd_T ** 2 * np.eye(3)
        return FilterState(fs.R, fs.p, P, cal=np.zeros(n - 6))

    def _init_pose(self, pose: Pose) -> FilterState:
        return self._augment(super()._init_pose(pose))

    def _init_mag(self, s: Any) -> FilterState:
        return self._augment(super()._init_mag(s))

    def _make_sample(self, item: RawMag, lever: np.ndarray, axis: np.ndarray,
                     extra: tuple[float, float]) -> HallSample:
        return HallSample(item[1], item[2], lever, axis, extra, item[3])

    def _flipped(self, fs: FilterState, s: Any) -> bool:
        return False  # the readings are judged by their own NIS, whatever the solver said

    def _gate(self, step: GaussianStep) -> float:
        return self._gate_dof(getattr(step, "dof", 0))

    def _gate_dof(self, dof: int) -> float:
        """``chi2.ppf(gate_probability, dof)`` (inf without gating)."""
        if self.cfg.gate_probability is None:
            return math.inf
        if dof not in self._gates:
            self._gates[dof] = float(chi2.ppf(self.cfg.gate_probability, max(dof, 1)))
        return self._gates[dof]

    def _noise(self, s: Any) -> list[float]:
        """The 5-DoF noise the recovery's agreement test reads the evidence against."""
        vp, va = self.var_pos + s.extra_var[0], self.var_axis + s.extra_var[1]
        return [vp, vp, vp, va, va]

    def _evidence(self, fs: FilterState, s: Any, step: GaussianStep) -> np.ndarray:
        """The pose error the sample implies alone (``R6 dx = y6``), as the magnet's position
        and its axis in the chart of the predicted axis moved."""
        b = getattr(step, "block", None)
        if b is None:
            return np.full(5, np.inf)
        # minimum norm: no roll; the background (a state) held at its nominal
        dx = np.linalg.lstsq(b.H6[:, :6], b.y6, rcond=1e-9)[0]
        R = fs.R
        th = R @ dx[:3]
        a = R @ s.axis
        out = np.empty(5)
        out[:3] = dx[3:] + np.cross(th, R @ s.lever)
        out[3:] = tangent_basis(a) @ np.cross(th, a)
        return out

    def _measure(self, fs: FilterState, s: Any) -> FilterState:
        step = self.core.propose(fs, (s,), np.zeros(0))
        if not getattr(step, "infos", ()):
            self.hall_counters["hall_unusable"] += 1
            return fs
        self.hall_counters["hall_sensors_dropped"] += sum(i.dropped for i in step.infos)
        return super()._measure(fs, s)  # the gate and recovery, on the same (kept) step

    def _update(self, fs: FilterState, samples: list[Any]) -> FilterState:
        if len(samples) == 1:
            return self._measure(fs, samples[0])
        infos = self.core.infos(fs, samples)
        if all(i is not None and i.bound <= self._gate_dof(i.used) for i in infos):
            step = self.core.step(fs, infos)  # type: ignore[arg-type]
            if math.isfinite(step.nis + float(step.dx.sum()) + float(step.P.sum())):
                c = self.counters
                c.mag_accepted += len(samples)
                c.nis_sum += step.nis
                self.hall_counters["hall_sensors_dropped"] += sum(i.dropped for i in step.infos)
                self._rej_t0 = None
                return self.core.inject(FilterState(fs.R, fs.p, fs.P, cal=fs.cal), step.dx,
                                        step.P)
        for s in samples:
            fs = self._measure(fs, s)
        return fs


# --- the readings as data ------------------------------------------------------------------
def stuck_sensors(values: np.ndarray, run: int, hindsight: bool = False) -> np.ndarray:
    """(n, K) which readings of consecutive rows ``values`` (n, K) belong to a run of at least
    ``run`` bit-identical readings of their sensor, from the reading that completes the run on
    (causal: a reading is judged by itself and the rows before it), or with ``hindsight``
    the whole run, its first ``run - 1`` readings too (a smoother's: the sensor was stuck
    from the run's first reading); ``run`` 0: none."""
    v = np.asarray(values)
    n = len(v)
    out = np.zeros(v.shape, dtype=bool)
    if run <= 0 or n < run:
        return out
    same = np.zeros(v.shape, dtype=bool)
    same[1:] = v[1:] == v[:-1]  # NaN is never equal: no run
    rows = np.arange(n)[:, None]
    # the first row of the run of identical readings each row is in
    start = np.maximum.accumulate(np.where(~same, rows, 0), axis=0)
    if not hindsight:
        return rows - start + 1 >= run
    # and its last row: where the next row starts another run
    ends = np.ones(v.shape, dtype=bool)
    ends[:-1] = ~same[1:]
    end = np.minimum.accumulate(np.where(ends, rows, n - 1)[::-1], axis=0)[::-1]
    return end - start + 1 >= run


def stuck_row(last: np.ndarray | None, count: np.ndarray | None, z: np.ndarray, run: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`stuck_sensors` one row at a time (a stream's): from each sensor's last reading
    and the length of its run (None before the first row), ``(z, the runs, stuck)``."""
    if last is None or count is None:
        count = np.ones(len(z), dtype=np.int64)
    else:
        count = np.where(z == last, count + 1, 1)
    stuck = count >= run if run > 0 else np.zeros(len(z), dtype=bool)
    return z.copy(), count, stuck


def hall_usable(recording: Recording, stuck_run: int = 0, hindsight: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(values, usable)`` of a recording's ``hall`` stream aligned with its ``mag`` samples:
    usable where the reading row is valid, finite and not a bit-identical repeat of the row
    before it (a frozen output); in ``values`` (a copy) the readings of a stuck sensor
    (:func:`stuck_sensors` with ``stuck_run`` and ``hindsight``, over the valid rows) are NaN,
    for the bad-sensor screen. A :class:`MethodError` without the stream, or when its clock is
    not ``mag``'s (docs/conventions.md, "Streams of a recording")."""
    hall = recording.streams.get("hall")
    if hall is None:
        raise MethodError("the tightly coupled fusers need the raw Hall readings ('hall')",
                          recording=recording.name, stream="hall")
    mag = recording.mag
    if len(hall) != len(mag) or not np.array_equal(hall.t, mag.t):
        raise MethodError("the 'hall' timestamps are not the 'mag' stream's",
                          recording=recording.name, stream="hall")
    v = np.array(hall.values, dtype=np.float64)
    valid = np.asarray(hall.valid, dtype=bool)
    ok = valid & np.isfinite(v).all(axis=1)
    if len(v) > 1:
        ok[1:] &= ~np.all(v[1:] == v[:-1], axis=1)
    rows = np.flatnonzero(valid)
    stuck = stuck_sensors(v[rows], stuck_run, hindsight)
    v[rows] = np.where(stuck, np.nan, v[rows])
    return v, ok


def tight_measurements(recording: Recording, clock: ClockModel | None = None
                       ) -> list[Measurement]:
    """The recording replayed as measurements (``baselines.common.recording_measurements``)
    with each ``hall`` reading row right after the ``mag`` sample of its instant."""
    from ..common import recording_measurements

    hall = recording.streams.get("hall")
    out: list[Measurement] = []
    by_t = {} if hall is None else {float(t): i for i, t in enumerate(hall.t)}
    for m in recording_measurements(recording, clock):
        out.append(m)
        if m.stream == "mag" and hall is not None:
            i = by_t.get(float(m.t))
            if i is not None:
                out.append(Measurement("hall", float(hall.t[i]), hall.values[i],
                                       bool(hall.valid[i])))
    return out


# --- the fuser -----------------------------------------------------------------------------
class EKFTight(EKF):
    """``ekf-tight`` (module docstring): ``EKFTight(config, calibrated=True).fit(train)
    .estimate(rec.stripped(), initial_pose=T0)``; ``calibration=`` and ``array=`` inject both
    calibrations (no fitting)."""

    name = "ekf-tight"
    raw_streams = ("hall",)

    def __init__(self, config: TightConfig | Mapping[str, Any] | None = None, *,
                 calibrated: bool = True, calibration: Calibration | None = None,
                 array: ArrayCalibration | None = None,
                 evo_noise: EvoStepNoise | None = None,
                 evo_drift: EvoDrift | None = None) -> None:
        super().__init__(TightConfig.from_any(config), calibrated=calibrated,
                         calibration=calibration)
        self.array = array
        #: EVO's per-step noise (fitted on the training part when calibrated and
        #: ``evo_step_noise``); None: the calibration's pooled sigma
        self.evo_noise = evo_noise
        #: whether ``fit`` fits :attr:`evo_noise` when it was not given (``graph-batch-tight``
        #: fits EVO's models for both)
        self.fits_evo = evo_noise is None
        #: EVO's drift (fitted with :attr:`evo_noise` when ``evo_drift``); None: not modelled
        self.evo_drift = evo_drift
        if array is None and self.calibration is not None and not self.calibrated:
            self.array = _nominal_array(self.config, self.calibration)
        if self._injected and array is None:
            raise ConfigError("an injected calibration needs its array calibration (array=)")

    def _fit(self, train: list[Recording]) -> None:
        super()._fit(train)
        cfg = self.config
        if not self._injected and self.calibrated:
            assert self.calibration is not None
            self.array = fit_array(train, self.calibration, cfg.array_fit, _magnet(cfg))
            if cfg.clock_from_readings:
                clocks, report = fit_clocks(train, self.calibration, self.array)
                calib = self.calibration
                self.calibration = calib.with_(clocks={**calib.clocks, **clocks},
                                               report={**calib.report,
                                                       "clocks_from_readings": report})
                self.array = fit_array(train, self.calibration, cfg.array_fit, _magnet(cfg))
        # EVO's per-step noise, also under injected calibrations (through their hand-eye)
        if self.fits_evo and cfg.evo_step_noise and self.calibrated \
                and self.calibration is not None:
            calib = self.calibration
            self.evo_noise, drift = fit_evo_models(train, calib.T_BC, calib.evo_scale,
                                                   drift=cfg.evo_drift)
            if cfg.evo_drift:
                self.evo_drift = drift

    def _engine(self, initial_pose: Pose | None, camera: str = "") -> _TightEngine:
        assert self.calibration is not None and self.array is not None
        cfg = self.config
        array = self.array.without_background() if cfg.background_unknown else self.array
        model = HallModel(array.with_(magnet=_magnet(cfg)), cfg.hall_noise_scale)
        calib = self.calibration.with_(p_BM_m=self.array.p_BM_m, m_B=self.array.m_B)
        steps = cfg.evo_step_noise and self.evo_noise is not None
        drift = None
        if steps and cfg.evo_drift and self.evo_drift is not None:
            drift = (self.evo_drift.of(camera), self.evo_drift.depth_m)
        eng = _TightEngine(_TightCore(cfg, model, drift,
                                      array.vectors_W if cfg.background_unknown else None),
                           cfg, calib, initial_pose)
        if steps:
            assert self.evo_noise is not None
            eng.step_q = _step_noise(self.evo_noise, camera, cfg.evo_noise_scale,
                                     cfg.evo_noise_scale * cfg.evo_step_scale)
        return eng

    def _info(self, eng: _Engine, clock: ClockModel) -> dict[str, Any]:
        info = super()._info(eng, clock)
        info.update(getattr(eng, "hall_counters", {}))
        info["evo_step_noise"] = (self.evo_noise.to_dict() if self.evo_noise is not None
                                  and self.config.evo_step_noise else None)
        core = eng.core
        info["evo_drift"] = None
        info["background_T"] = None
        if isinstance(core, _TightCore) and core.bg is not None and eng.fs is not None:
            info["background_T"] = [float(v) for v in core.background(eng.fs)]
        if isinstance(core, _TightCore) and core.drift is not None:
            beta = eng.fs.cal[:3] if eng.fs is not None else None
            info["evo_drift"] = {**core.drift[0].to_dict(), "depth_m": core.drift[1],
                                 "final_bias": None if beta is None
                                 else [float(v) for v in beta]}
        return info

    def _frame_batches(self, recording: Recording, prep: Prepared) -> list[list[RawMag]]:
        values, usable = hall_usable(recording, self.config.stuck_sensor_run)
        mm = dataclasses.replace(prep.mag, valid=prep.mag.valid & usable)
        return frame_batches(mm, recording.frame_times, values)


    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None, clock: ClockModel | None = None) -> TightStream:
        s = super().stream(initial_pose=initial_pose, recording=recording, camera=camera,
                           clock=clock)
        assert self.calibration is not None
        return TightStream(s._engine, self.calibration, camera=camera or (
            recording.meta.camera if recording is not None else ""), clock=s.clock)


def _step_noise(noise: EvoStepNoise, camera: str, scale_rot: float, scale_trans: float
                ) -> StepNoiseFn:
    """An accepted EVO increment's variances from its step (:class:`EvoStepNoise` of
    ``camera``; its rotation's sigma times ``scale_rot``, its translation's times
    ``scale_trans``): over ``k`` frames, ``k`` times a frame's at the mean step."""
    sr2, st2 = scale_rot * scale_rot, scale_trans * scale_trans

    def q(phi: np.ndarray, dp: np.ndarray, k: int) -> np.ndarray:
        kk = max(int(k), 1)
        r, t = noise.sigmas(camera, phi[None] / kk, dp[None] / kk)
        vr, vt = kk * sr2 * float(r[0]) ** 2, kk * st2 * float(t[0]) ** 2
        return np.array([vr, vr, vr, vt, vt, vt])

    return q


def _magnet(cfg: TightConfig) -> RingModel:
    m = RingModel.design()
    return m if cfg.octupole else m.dipole()


def _nominal_array(cfg: TightConfig, calib: Calibration) -> ArrayCalibration:
    return ArrayCalibration.nominal(calib.T_WS, calib.p_BM_m, calib.m_B,
                                    sigma_T=cfg.nominal_sigma_T)


class TightStream(FilterStream):
    """``ekf-tight`` one measurement at a time: ``evo`` frames, ``mag`` solutions and ``hall``
    reading rows (64 values, the magnetic clock); a sample is queued once both of its instant
    have arrived, in either order (:func:`tight_measurements` replays a recording so). A valid
    row may hold non-finite readings (a sensor's failed reads): the update masks them as the
    bad-sensor screen masks a saturated one, unless more than ``max_bad_sensor_fraction`` of
    the row is non-finite (then the row is skipped, counted)."""

    def __init__(self, engine: _Engine, calib: Calibration, *, camera: str,
                 clock: ClockModel) -> None:
        super().__init__(engine, calib, camera=camera, clock=clock)
        self._pending: dict[float, list[Any]] = {}  # t_mag -> [mag (p_W, m_W) | None, z | None]
        self._last_z: np.ndarray | None = None
        self._run_z: np.ndarray | None = None  # each sensor's last reading and its run
        self._run_n: np.ndarray | None = None

    def push(self, m: Measurement) -> Pose | None:
        if m.stream == "hall":
            self._push_hall(m)
            return None
        return super().push(m)

    def _push_mag(self, m: Measurement) -> None:
        from ..common import screened_mag

        skipped, t_mag, v = screened_mag(self._repeats, m)
        self.skipped += skipped
        if v is None:
            return
        p_W = self._R_WS @ v[:3] + self._t_WS
        m_W = self._R_WS @ v[3:6]
        self._pair(t_mag, 0, (p_W, m_W / math.sqrt(float(m_W @ m_W))))

    def _push_hall(self, m: Measurement) -> None:
        t_mag = sample_time(m)
        if not m.valid:
            return
        try:
            z = np.array(m.values, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            z = np.zeros(0)
        repeat = self._last_z is not None and np.array_equal(z, self._last_z)
        self._last_z = z
        k = self._engine.core.k
        stuck = self._stuck(z) if len(z) == k else None
        # a non-finite reading in a valid row (a sensor's failed read: only a stream can hold
        # one) is masked by the update's bad-sensor screen; a row with more of them than the
        # screen may drop is skipped whole
        bad = int(len(z) - np.isfinite(z).sum())
        if (not math.isfinite(t_mag) or repeat or len(z) != k
                or bad > self._engine.core.tcfg.max_bad_sensor_fraction * k):
            self.skipped += 1
            return
        assert stuck is not None
        self._pair(t_mag, 1, np.where(stuck, np.nan, z))

    def _stuck(self, z: np.ndarray) -> np.ndarray:
        """The readings of this valid row whose sensor has repeated them bit for bit
        ``stuck_sensor_run`` rows running (:func:`stuck_row`)."""
        self._run_z, self._run_n, stuck = stuck_row(self._run_z, self._run_n, z,
                                                    self._engine.core.tcfg.stuck_sensor_run)
        return stuck

    def _pair(self, t_mag: float, slot: int, value: Any) -> None:
        entry = self._pending.setdefault(t_mag, [None, None])
        entry[slot] = value
        if entry[0] is not None and entry[1] is not None:
            del self._pending[t_mag]
            (p_W, m_W), z = entry
            self._queue.push((float(self.clock.mag_to_cam(t_mag)), p_W, m_W, z))
        # a half that never finds its other half (its sample invalid) is forgotten after 1 s
        for t in [t for t in self._pending if t < t_mag - 1.0]:
            del self._pending[t]
