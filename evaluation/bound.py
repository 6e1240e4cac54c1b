"""The physical limit of the fused problem: the Cramér-Rao bound of a whole recording.

What no method can beat on a simulated test part, whatever it does with the data: the inverse of
the Fisher information of **every raw Hall reading** (64 B_z per magnetic sample, the ``hall``
stream) and of **EVO's relative motion**, accumulated along the test part, at the simulator's
true trajectory and lab. The bound of frame ``i`` is the marginal covariance of its body pose
(right perturbation ``[omega, v]`` of ``T_WB``, in B) under the inverse of the total
information; its "RMSE equivalents" over a set of frames are the square roots of the mean traces
(position: ``tr Sigma_vv``; rotation: ``tr Sigma_ww``; direction of the magnet axis:
``tr (I - m m^T) Sigma_ww``; roll about it: ``m^T Sigma_ww m``), directly comparable with a
method's pooled RMSE on the same frames (``evaluation/scoring.py``).

How (a GTSAM factor graph at the truth, one Gaussian factor per measurement, linearised there:
with Gaussian noise that is exactly the Fisher information, and ``gtsam.Marginals`` gives the
marginals of its inverse):

- one pose variable ``x_i`` per camera frame of the test part; the first is **known** (the
  protocol's one piece of ground truth, docs/conventions.md, "The one piece of ground truth a
  method gets"; ``BoundOptions.anchored``);
- one factor per **magnetic sample** on its 64 readings: the analytic Jacobian of the dipole
  field (:func:`fusionlab.sim.magnetics.dipole_bz_jacobian`) through the array pose, each
  sensor's true position, sensitive axis and gain, the lever arm ``p_BM`` and the axis ``m_B``,
  white noise of the simulator's level (``HallArrayParams.noise_T``). The samples run on their
  own clock: a sample between two camera frames (its instant on the camera clock by the true
  clock map) **interpolates** them, its pose perturbation ``(1 - a)`` of the frame before's and
  ``a`` of the frame after's, ``a`` its place between them, each carried to the sample's pose
  (``BoundOptions.attach``); the uniform background field of the recording is one unknown
  shared by all samples, with the simulator's spread as its prior (``BoundOptions.background``);
- one factor per **EVO step** (``fusionlab.sim.evo.EvoStepModel``): the relative motion of the
  camera between consecutive tracked frames, its white noise per step (a share of the step plus a
  floor, times the stomach's texture), and its **drift**, the translation and rotation biases
  that multiply each step's image travel, as random-walk variables (one per step; their prior at
  the test part's first step is the simulator's initial spread and its walk over the recording up
  to there). After a **tracking loss** EVO relocalizes: one factor across the gap, whose error is
  the relocalization jump's spread. A frame whose EVO pose is an **outlier** (a wrong match, not
  propagated) gets a second pose variable, the pose as EVO saw it, tied to the true one by the
  outlier's spread. Which frames are lost or outliers is a random draw of the simulator, not in
  the data: EVO is simulated again from the recording's seed and the lab's truth, and the bound
  is refused unless that gives the recording's EVO stream back (to 1e-9 m).

Every approximation, stated (also in each report, :data:`APPROXIMATIONS`):

1. **The calibration is known** (array pose, each sensor's position, axis, gain and offset, the
   actuation-coil residual, lever arm, magnet axis and moment, hand-eye transform, EVO's scale,
   the clock): the bound of a lab that knows its set-up exactly. A fuser that calibrates from
   data, or estimates it online, can only do worse. Known terms of the readings (offsets, coil
   residual) carry neither information nor uncertainty. (With ``BoundOptions.calibration``
   ``"trained"`` the array calibration is a nuisance instead, and with ``coil_residual``
   ``"unknown"`` the coil residual: below, "The calibration as a nuisance".)
2. **The dipole's Jacobian stands for the ring magnet's**: the readings are simulated with
   magpylib's exact ring, whose field departs from the dipole's by about 1 % at 60 mm
   (:func:`fusionlab.sim.magnetics.ring_dipole_error`); the information is that of the dipole.
3. **First order**: the noise enters linearly at the truth (EVO's rotation noise is 1e-4 rad per
   step, the Hall noise 1e-2 of the signal), so the Fisher information is ``J^T Sigma^-1 J`` at the
   true values; the bound is that of unbiased estimators.
4. **Samples between frames**: the interpolation is first order in the motion over a frame
   (0.1 mm and a few tenths of a degree on the benchmark), and the true pose's departure from the
   frames' geodesic is taken from the ground truth. Attaching each sample whole to its nearest
   or to its previous frame instead, the motion from there taken as known, moves the benchmark's
   bound in translation from 0.0934 mm to 0.0977 and 0.0912 mm, in rotation by under 1.5 %
   (``BoundOptions.attach``). Inside a tracking loss that known motion would turn two samples'
   axes into a roll measurement that no estimator has: the roll of a frame no EVO measurement
   touches is therefore not bounded (:func:`roll_seen`).
5. **Time stamps**: a sample's camera-clock instant is its time stamp mapped by the true clock;
   the simulator's 0.3 ms stamping jitter is ignored (about 1 um at capsule speeds).
6. **Outliers** are known to be outliers (the re-simulation says which frames): an estimator has
   to find them, so this too can only lower the bound.
7. **Scope**: EVO's Gaussian white noise and random-walk drift, and the benchmark's magnetic
   model. A configuration whose EVO noise is heavy-tailed or time-correlated, whose scale walks or
   restarts with new maps, with in-vivo conditions (breathing, wall motion, texture stretches) or
   a soft-iron plane (the ``realistic`` preset) is refused: the Gaussian bound would not bound it.

**The calibration as a nuisance** (``BoundOptions(calibration="trained")``; ``fusionlab compare
--bound-calibration trained`` puts it beside the known one as ``bound.calibration_trained``,
with :data:`CALIBRATED_ON_TRAINING`): the bound of the protocol the tight fusers
(``baselines/tight/``) face, "calibrate the array on the training part, then fuse". The array
calibration, 459 numbers (the array pose ``T_WS``, 6; each sensor's position in S, 3, its
sensitivity vector ``g_k n_k`` in S, 3, its offset, 1; the lever arm ``p_BM``, 3, and the axis
``m_B``, 2; :func:`calibration_jacobian`, analytic), and the recording's background (3), are
unknowns shared by every sample of a test recording, whose prior information is what the lab
has when it calibrates: each training part's samples (of the same lab) at their true poses,
``sum_j H_c,j^T W H_c,j`` (:func:`calibration_information`; each training recording's own
background marginalised out), plus the build tolerance on each sensor's deviation
(``HallArrayParams``, the Gaussian prior of ``baselines/tight/fit.py``; none on the array pose,
lever arm and axis, as there). That is what ``baselines/tight/fit.py`` fits from data. Kept
known, as the tight fusers take them from the ground-truth fit too: the magnet's moment (a common
gain absorbs it), the hand-eye transform, EVO's scale and the clock (EVO's calibration). The
test part's own background is its own unknown with its prior, as in the known bound (it is one
field over the whole recording, so the recording's training part would know a little of it:
left out, so that the known bound is the limit of this one; on the benchmark it would lower the
translation's from 0.1132 to 0.1126 mm). With ``coil_residual="unknown"``
each sample's coil residual ``(G_true - G_model) I(t)`` is a free vector in the residual's
known column space (5 coils: 5 numbers per sample; the currents are not in the data), in the
training part as in the test part: the readings' information weight becomes ``(I - U U^T) /
sigma^2`` (:meth:`HallModel.reading_weight`), the tight fusers' nuisance ``U Sigma_c U^T`` in
the limit of its spread (tens of uT against 1 uT of noise). The subspace is taken as known (the
fit finds it from the training residuals, within principal cosines 0.9992), and the currents'
smoothness in time is not used (an estimator tracking the currents could do better).

Computation: the nuisance couples to every sample, so it is never a variable of the factor
graph; the Schur complement over it by Woodbury (:func:`nuisance_frame_covariances`):
``Sigma_xx = J_xx^-1 + Z S^-1 Z^T``, ``Z = J_xx^-1 J_xc``, ``S = J_prior + J_cc - J_xc^T Z``,
``J_xx`` the known bound's sparse problem (its frames' blocks of ``J_xx^-1`` GTSAM's marginals),
``Z`` from one sparse LU of it for the coupling's 462 columns, and only the frames' 6 x 6 blocks
of the correction formed.

Only defined for data the simulator made and can make again: a dataset whose attributes name a
preset whose configuration hashes to the dataset's ``config_hash``
(:func:`fusionlab.sim.simulate.dataset_layout`). Imported recordings (no truth of the lab), a
sweep's datasets and edited files get "not available" and the reason.

**Causal (filtering)** (``BoundOptions.filtering_stride``; ``fusionlab compare
--bound-filtering STRIDE`` puts it beside the others as ``bound.filtering``): the bound of frame
``k`` given only the measurements up to its instant, the limit of a causal estimator (a
filter), at every STRIDE-th frame: the same bound of the test part truncated at ``k``
(:func:`truncated_inputs`, :func:`filtering_covariances`). Never below the smoother's bound
above, equal to it at the part's last frame.

:func:`recording_bound` is one recording; :func:`comparison_bound` is what ``fusionlab compare``
puts beside the methods (``results.json`` ``bound``; the report's rows "bound"), with the
single-sample magnetic bound (5-DoF, one sample's readings alone; the precedent
:func:`fusionlab.sim.mag_solver.crb`) beside it for contrast.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fusionlab.errors import FusionlabError
from fusionlab.lie import axis_to_rotation, tangent_bases
from fusionlab.sim.magnetics import dipole_bz_jacobian
from fusionlab.types import Dataset, Recording

if TYPE_CHECKING:
    from fusionlab.sim.evo import CameraProfile, EvoSimResult
    from fusionlab.sim.simulate import LabSetup, SimConfig

__all__ = ["APPROXIMATIONS", "ATTACH_MODES", "BOUND_METRICS", "WEAK_PRIOR_STD", "UNBOUNDED_VAR",
           "CALIBRATION_MODES", "COIL_MODES", "CALIBRATED_ON_TRAINING", "CAL_SHARED",
           "CAL_SHARED_DIMS", "CAL_SENSOR",
           "BoundOptions", "BoundUnavailable", "HallModel", "SimulatorSource", "EvoFactors",
           "BoundInputs", "RecordingBound", "LinearProblem", "CalibrationPrior",
           "TrainingInformation", "reading_gradients", "pose_jacobian",
           "sample_pose5_jacobian", "calibration_jacobian", "calibration_information",
           "tolerance_information", "nuisance_dim", "nuisance_coupling", "evo_step_jacobians",
           "single_sample_covariance", "build_problem", "frame_covariances",
           "filtering_covariances", "truncated_inputs",
           "nuisance_frame_covariances", "roll_seen", "simulator_source", "simulated_inputs",
           "training_poses", "approximations", "recording_bound", "comparison_bound"]

#: The regularising prior on every pose (rad, m): far above any bound, it only keeps the system
#: solvable where the data leave a pose undetermined.
WEAK_PRIOR_STD = 1.0
#: A per-frame variance (rad^2 or m^2) above this is the weak prior's: the data do not bound it.
UNBOUNDED_VAR = 1e-2 * WEAK_PRIOR_STD**2

#: The stated approximations (module docstring), as the report lists them.
APPROXIMATIONS = (
    "calibration known (array pose, sensors' positions, axes, gains and offsets, coil residual, "
    "lever arm, magnet axis and moment, hand-eye, EVO scale, clock): a lower bound for any "
    "method that calibrates",
    "the dipole's Jacobian for the ring magnet's (about 1 % apart at 60 mm)",
    "first order at the truth (unbiased estimators)",
    "each magnetic sample interpolating its two camera frames (first order in a frame's "
    "motion)",
    "time stamps mapped by the true clock, the 0.3 ms jitter ignored",
    "EVO: white noise per step and its drift (random-walk biases), relocalization jumps across "
    "losses, outlier frames known as such",
)

#: The bound's per-frame quantities, by the metric names of ``evaluation/units.py`` (and two of
#: the single-sample bound's: the magnet centre's position and the axis).
BOUND_METRICS = ("translation_mm", "rotation_deg", "direction_deg", "roll_deg")
_SINGLE_METRICS = ("translation_mm", "direction_deg")
_SCALE = {"translation_mm": 1e3, "rotation_deg": math.degrees(1.0),
          "direction_deg": math.degrees(1.0), "roll_deg": math.degrees(1.0)}


#: :attr:`BoundOptions.attach`'s values.
ATTACH_MODES = ("interpolate", "nearest", "previous")
#: :attr:`BoundOptions.calibration`'s values: the array calibration known exactly, or unknown
#: and calibrated on the training part (its prior the training part's Fisher information).
CALIBRATION_MODES = ("known", "trained")
#: :attr:`BoundOptions.coil_residual`'s values: the actuation coils' subtraction residual a known
#: term of each reading, or unknown per sample in its known subspace.
COIL_MODES = ("known", "unknown")


class BoundUnavailable(FusionlabError):
    """The bound cannot be computed for these data (the message says why)."""


@dataclass(frozen=True)
class BoundOptions:
    """How the bound is set up (defaults: the comparison's protocol)."""

    #: the first frame's pose known (the protocol's initial pose); False: no anchor
    anchored: bool = True
    #: the recording's uniform background field as an unknown with the simulator's prior;
    #: False: known (zero)
    background: bool = True
    #: how a magnetic sample between two camera frames enters: ``"interpolate"`` (its pose
    #: perturbation the interpolation of the two frames' by its place between them), or all
    #: of it on the ``"nearest"`` or the ``"previous"`` frame, the motion from that frame to the
    #: sample taken as known
    attach: str = "interpolate"
    #: the array calibration (array pose, each sensor's position, sensitivity vector and
    #: offset, lever arm and axis): ``"known"`` exactly, or ``"trained"``: unknown, shared by
    #: every sample of the recording, with the information of the training part's samples at
    #: their true poses as its prior (:class:`CalibrationPrior`; module docstring)
    calibration: str = "known"
    #: the coil residual of each reading: ``"known"`` (a known term), or ``"unknown"``: free
    #: coefficients per sample in its known subspace (the currents are not in the data)
    coil_residual: str = "known"
    #: None: the smoother's bound (every frame given the whole recording); an integer s: the
    #: *filtering* bound, the limit of a causal estimator, at every s-th frame and the last
    #: (each frame given the measurements up to its own instant, :func:`filtering_covariances`;
    #: NaN at the other frames, so a comparison is on those frames)
    filtering_stride: int | None = None

    def __post_init__(self) -> None:
        for name, allowed in (("attach", ATTACH_MODES), ("calibration", CALIBRATION_MODES),
                              ("coil_residual", COIL_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got "
                                 f"{getattr(self, name)!r}")
        fs = self.filtering_stride
        if fs is not None and not (isinstance(fs, int) and fs >= 1):
            raise ValueError(f"filtering_stride must be None or an integer >= 1, got {fs!r}")

    @property
    def is_default_calibration(self) -> bool:
        """The calibration known and the coil residual with it: the bound of approximation 1."""
        return self.calibration == "known" and self.coil_residual == "known"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"anchored": self.anchored, "background": self.background,
                               "attach": self.attach}
        if not self.is_default_calibration:  # the known calibration's record as it always was
            out.update(calibration=self.calibration, coil_residual=self.coil_residual)
        if self.filtering_stride is not None:  # the smoother's record as it always was
            out["filtering_stride"] = self.filtering_stride
        return out


#: The bound of the protocol the tight fusers face (``fusionlab compare --bound-calibration
#: trained``): the array calibrated on the training part, the coil residual unknown per sample.
CALIBRATED_ON_TRAINING = BoundOptions(calibration="trained", coil_residual="unknown")


# ----------------------------------------------------------------------------------------------
# small SE(3) / SO(3) helpers on stacks of matrices
# ----------------------------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x of (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _adjoint_of_inverse(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 6, 6) adjoint of ``(R, t)^-1`` on the tangent ``[omega, v]`` (GTSAM's Pose3 order):
    ``T Exp(d) Delta = T Delta Exp(Ad_{Delta^-1} d)``."""
    Rt = np.swapaxes(R, -1, -2)
    ti = -np.einsum("...ij,...j->...i", Rt, t)
    out = np.zeros(R.shape[:-2] + (6, 6))
    out[..., :3, :3] = Rt
    out[..., 3:, 3:] = Rt
    out[..., 3:, :3] = _skew(ti) @ Rt
    return out


# ----------------------------------------------------------------------------------------------
# the raw readings: what the bound knows of the array, and their Jacobians
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class HallModel:
    """The readings as the bound models them: reading_k = g_k n_k . B(s_k) (+ known terms +
    g_k n_k . B_background) + white noise, B the field of a dipole of the true moment along the
    magnet axis, at the lever arm. Everything here is known (the calibration)."""

    sensors_S: np.ndarray  #: (K, 3) true positions of the sensing elements in S
    axes_S: np.ndarray  #: (K, 3) true unit sensitive axes
    gains: np.ndarray  #: (K,) true relative sensitivities
    moment_Am2: float
    noise_T: float  #: white noise per reading, rms
    background_std_T: float  #: prior spread of each component of the uniform background
    R_SW: np.ndarray  #: (3, 3) rotation W -> S (the true array pose, inverted)
    t_SW: np.ndarray  #: (3,)
    p_BM_m: np.ndarray  #: (3,) lever arm
    m_B: np.ndarray  #: (3,) unit magnet axis in B
    #: (K, n_coils) the coil residual per ampere, ``G_true - G_model``: only its column space
    #: enters (:attr:`BoundOptions.coil_residual`); None: no coils
    coil_residual: np.ndarray | None = None
    #: (7,) the array's build tolerance, the prior spread of each sensor's position (x, y, z in
    #: S, m), sensitivity vector (x, y: its tilt; z: its gain) and offset (T); None: no prior
    build_std: np.ndarray | None = None

    @property
    def n_sensors(self) -> int:
        return int(self.sensors_S.shape[0])

    @cached_property
    def coil_basis(self) -> np.ndarray:
        """(K, q) orthonormal basis of the coil residual's column space (q = 0 without coils)."""
        if self.coil_residual is None or not np.asarray(self.coil_residual).size:
            return np.zeros((self.n_sensors, 0))
        U, sv, _ = np.linalg.svd(np.asarray(self.coil_residual, dtype=np.float64),
                                 full_matrices=False)
        return U[:, sv > sv[0] * 1e-10]

    def reading_weight(self, coil_unknown: bool) -> np.ndarray:
        """(K, K) the readings' information weight ``W``: ``I / sigma^2``, or with the coil
        residual unknown per sample its marginal, ``(I - U U^T) / sigma^2`` (free coefficients
        in the span of ``U``, :attr:`coil_basis`)."""
        eye = np.eye(self.n_sensors)
        if coil_unknown:
            U = self.coil_basis
            eye = eye - U @ U.T
        return eye / self.noise_T**2

    def reading_whitener(self, coil_unknown: bool) -> np.ndarray | None:
        """(r, K) ``L`` with ``L^T L`` = :meth:`reading_weight`: None for ``I / sigma`` (the
        known coil residual), else the orthonormal complement of the coil basis over sigma."""
        if not coil_unknown:
            return None
        U = self.coil_basis
        Q, _ = np.linalg.qr(np.column_stack([U, np.eye(self.n_sensors)]))
        return Q[:, U.shape[1]:self.n_sensors].T / self.noise_T

    @cached_property
    def _to_z(self) -> np.ndarray:
        """(K, 3, 3) rotations Q_k taking each sensitive axis onto z (Q_k n_k = e_z)."""
        return axis_to_rotation(self.axes_S).inv().as_matrix()

    @classmethod
    def from_lab(cls, lab: LabSetup, config: SimConfig) -> HallModel:
        """The true array and capsule of a simulated lab, with the simulator's noise level."""
        T_SW = lab.T_WS.inv()
        ap = config.magnetic.array
        return cls(
            sensors_S=np.array(lab.array.true_positions_S), axes_S=np.array(lab.array.true_axes_S),
            gains=np.array(lab.array.gains), moment_Am2=float(lab.moment_Am2),
            noise_T=float(ap.noise_T),
            background_std_T=float(config.magnetic.background_std_T),
            R_SW=T_SW.rotation.as_matrix(), t_SW=np.array(T_SW.translation),
            p_BM_m=np.array(lab.p_BM_m), m_B=np.array(lab.m_B),
            coil_residual=(np.asarray(lab.array.coil_gain_true_T_per_A)
                           - np.asarray(lab.array.coil_gain_model_T_per_A)),
            build_std=np.r_[np.asarray(ap.placement_std_m, dtype=np.float64),
                            [ap.tilt_std_rad] * 2, [ap.gain_std, ap.offset_std_T]])

    def magnet_S(self, R_WB: np.ndarray, p_WB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Magnet centre (N, 3) and axis (N, 3) in S at body poses ``R_WB`` (N, 3, 3), ``p_WB``."""
        p_W = p_WB + np.einsum("nij,j->ni", R_WB, self.p_BM_m)
        m_W = np.einsum("nij,j->ni", R_WB, self.m_B)
        return p_W @ self.R_SW.T + self.t_SW, m_W @ self.R_SW.T

    def background_jacobian(self) -> np.ndarray:
        """(K, 3) d reading / d B_background (the uniform field, in S)."""
        return self.gains[:, None] * self.axes_S


def reading_gradients(model: HallModel, p_S: np.ndarray, u_S: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The readings (N, K) of dipoles at ``p_S`` (N, 3) along unit ``u_S`` and their gradients:
    d/dp_S (N, K, 3) and the tangent gradient d/du_S (N, K, 3) (perpendicular to u: the
    derivative along a tangent direction d is ``G_u . d``).

    Sensor k reads ``g_k n_k . B``: in the frame rotated by ``Q_k`` (``Q_k n_k = z``) that is the
    B_z of the dipole at ``Q_k (p - s_k)`` along ``Q_k u`` at a sensor in the origin, so one call of
    :func:`fusionlab.sim.magnetics.dipole_bz_jacobian` gives every sensor's value and gradient.
    """
    p_S = np.atleast_2d(np.asarray(p_S, dtype=np.float64))
    u_S = np.atleast_2d(np.asarray(u_S, dtype=np.float64))
    n, k = len(p_S), model.n_sensors
    Q = model._to_z
    P = (Q @ (p_S[:, None, :] - model.sensors_S[None, :, :])[..., None])[..., 0]
    U = (Q[None] @ u_S[:, None, :, None])[..., 0]
    bz, jac = dipole_bz_jacobian(P.reshape(-1, 3), U.reshape(-1, 3), model.moment_Am2,
                                 np.zeros((1, 3)))
    jac = jac[:, 0, :].reshape(n, k, 5)
    e1, e2 = (e.reshape(n, k, 3) for e in tangent_bases(U.reshape(-1, 3)))
    g = model.gains[None, :, None]
    Qt = np.swapaxes(Q, 1, 2)
    G_p = g * (Qt @ jac[..., :3, None])[..., 0]  # Q_k^T dBz/dP
    G_u = g * (Qt @ (jac[..., 3:4] * e1 + jac[..., 4:5] * e2)[..., None])[..., 0]
    return model.gains[None, :] * bz.reshape(n, k), G_p, G_u


def pose_jacobian(model: HallModel, R_WB: np.ndarray, p_WB: np.ndarray,
                  gradients: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N, K, 6) d readings / d body pose at ``R_WB`` (N, 3, 3), ``p_WB`` (N, 3), for the right
    perturbation ``[omega, v]`` (``R Exp(omega)``, ``p + R v``). ``gradients``: the
    :func:`reading_gradients` ``(G_p, G_u)`` at these poses, when already computed."""
    if gradients is None:
        _, G_p, G_u = reading_gradients(model, *model.magnet_S(R_WB, p_WB))
    else:
        G_p, G_u = gradients
    R_SB = model.R_SW @ R_WB
    dp_dw = -R_SB @ _skew(model.p_BM_m)  # d p_S / d omega
    du_dw = -R_SB @ _skew(model.m_B)  # d u_S / d omega
    return np.concatenate([G_p @ dp_dw + G_u @ du_dw, G_p @ R_SB], axis=2)


def sample_pose5_jacobian(model: HallModel, R_WB: np.ndarray, p_WB: np.ndarray) -> np.ndarray:
    """(N, 5, 6) d (magnet centre in S, axis in its tangent basis) / d body pose ``[omega, v]``:
    what one sample can determine (5-DoF), as a function of the pose."""
    _, u_S = model.magnet_S(R_WB, p_WB)
    R_SB = np.einsum("ij,njk->nik", model.R_SW, R_WB)
    out = np.zeros((len(R_WB), 5, 6))
    out[:, :3, :3] = -R_SB @ _skew(model.p_BM_m)
    out[:, :3, 3:] = R_SB
    e1, e2 = tangent_bases(u_S)
    du_dw = -R_SB @ _skew(model.m_B)
    out[:, 3, :3] = np.einsum("nc,ncj->nj", e1, du_dw)
    out[:, 4, :3] = np.einsum("nc,ncj->nj", e2, du_dw)
    return out


def single_sample_covariance(model: HallModel, p_S: np.ndarray, u_S: np.ndarray, *,
                             background: bool = True,
                             gradients: tuple[np.ndarray, np.ndarray] | None = None
                             ) -> np.ndarray:
    """(N, 5, 5) CRB of one sample's magnet pose (centre in S, axis in the tangent basis of
    :func:`fusionlab.lie.tangent_bases`) from its readings alone, with the background field as a
    nuisance with its prior when ``background``: the 5-DoF bound of
    :func:`fusionlab.sim.mag_solver.crb` for the true array. ``gradients`` as for
    :func:`pose_jacobian`."""
    if gradients is None:
        _, G_p, G_u = reading_gradients(model, p_S, u_S)
    else:
        G_p, G_u = gradients
    e1, e2 = tangent_bases(np.atleast_2d(u_S))
    H = np.concatenate([G_p, np.einsum("nkc,nc->nk", G_u, e1)[..., None],
                        np.einsum("nkc,nc->nk", G_u, e2)[..., None]], axis=2)
    if background:
        Hg = np.broadcast_to(model.background_jacobian(), (len(H), model.n_sensors, 3))
        H = np.concatenate([H, Hg], axis=2)
    info = np.einsum("nki,nkj->nij", H, H) / model.noise_T**2
    if background:
        info[:, 5:, 5:] += np.eye(3) / model.background_std_T**2
    return np.linalg.inv(info)[:, :5, :5]


# ----------------------------------------------------------------------------------------------
# the array calibration as a nuisance: its Jacobians and the information on it
# ----------------------------------------------------------------------------------------------
#: The shared columns of the calibration nuisance: the array pose (``R_WS Exp(theta)``, then
#: ``t_WS + dt`` in W), the lever arm ``p_BM`` (B), the axis ``m_B`` (its tangent coordinates in
#: the basis of :func:`fusionlab.lie.tangent_bases`: ``normalize(m_B + E d)``); with
#: ``BoundOptions.background`` the recording's uniform background (S) follows them; then per
#: sensor :data:`CAL_SENSOR`.
CAL_SHARED = ("array_rotation", "array_translation", "lever_arm", "axis")
CAL_SHARED_DIMS = (3, 3, 3, 2)
#: Each sensor's calibration columns: its position in S (3), sensitivity vector ``g_k n_k`` in S
#: (3: its x and y are the tilt, z the gain) and offset (1).
CAL_SENSOR = 7
_N_SHARED = sum(CAL_SHARED_DIMS)


def nuisance_dim(model: HallModel, background: bool) -> int:
    """Dimension of the calibration nuisance: :data:`CAL_SHARED`, the background (3) when
    ``background``, :data:`CAL_SENSOR` per sensor."""
    return _N_SHARED + 3 * bool(background) + CAL_SENSOR * model.n_sensors


def calibration_jacobian(model: HallModel, R_WB: np.ndarray, p_WB: np.ndarray, *,
                         background: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The readings' Jacobians w.r.t. the calibration at body poses ``R_WB`` (N, 3, 3),
    ``p_WB`` (N, 3): the shared columns (N, K, 11, + 3 with the ``background``; layout of
    :data:`CAL_SHARED`) and each reading's own sensor's (N, K, 7; :data:`CAL_SENSOR`).

    Reading ``k`` is ``v_k . B(s_k; p_S, u_S)`` with ``v_k = g_k n_k``, the magnet at
    ``p_S = R_SW (p_WB + R_WB p_BM - t_WS)``, ``u_S = R_SW R_WB m_B``, so with
    ``G_p = d/dp_S``, ``G_u`` the tangent gradient (:func:`reading_gradients`): array rotation
    ``G_p [p_S]x + G_u [u_S]x``; its translation ``-G_p R_SW``; lever arm ``G_p R_SB``; axis
    ``G_u R_SB E``; the sensor's position ``-G_p``, its vector ``B(s_k)`` (the dipole's full
    field there), its offset 1; the background ``v_k``."""
    from fusionlab.sim.magnetics import dipole_field

    p_S, u_S = model.magnet_S(R_WB, p_WB)
    _, G_p, G_u = reading_gradients(model, p_S, u_S)
    n, k = G_p.shape[:2]
    R_SB = np.einsum("ij,njk->nik", model.R_SW, R_WB)
    e1, e2 = tangent_bases(np.asarray(model.m_B)[None])
    E = np.column_stack([e1[0], e2[0]])  # (3, 2)
    shared = [G_p @ _skew(p_S) + G_u @ _skew(u_S), -G_p @ model.R_SW, G_p @ R_SB,
              G_u @ (R_SB @ E)]
    if background:
        shared.append(np.broadcast_to(model.background_jacobian(), (n, k, 3)))
    B = dipole_field(p_S, model.moment_Am2 * u_S, model.sensors_S)  # (N, K, 3)
    own = np.concatenate([-G_p, B, np.ones((n, k, 1))], axis=2)
    return np.concatenate(shared, axis=2), own


def _weighted(W: np.ndarray, L: np.ndarray) -> np.ndarray:
    """``W L`` for a stack ``L`` (N, K, m) and the readings' weight ``W`` (K, K)."""
    return np.tensordot(L, W, axes=([1], [1])).transpose(0, 2, 1)  # W symmetric


def _cross_information(WL: np.ndarray, shared: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(N, m, d) per sample ``L^T W H_c`` from ``W L`` (N, K, m) and the calibration Jacobian
    (``shared`` (N, K, s), ``own`` (N, K, 7)): the shared columns, then each sensor's 7."""
    n, k, m = WL.shape
    head = np.swapaxes(WL, 1, 2) @ shared  # (N, m, s)
    tail = (WL[:, :, :, None] * own[:, :, None, :]).transpose(0, 2, 1, 3).reshape(n, m, -1)
    return np.concatenate([head, tail], axis=2)


def calibration_information(model: HallModel, R_WB: np.ndarray, p_WB: np.ndarray,
                            W: np.ndarray, *, background: bool = False,
                            chunk: int = 2000) -> np.ndarray:
    """(d, d) ``sum_j H_c,j^T W H_c,j``: the information on the calibration nuisance
    (:func:`nuisance_dim`) of magnetic samples at known body poses (``R_WB``, ``p_WB``), ``W``
    the readings' weight (:meth:`HallModel.reading_weight`), one background shared by them all
    when ``background``. The sensors' blocks come from ``W[k, l] sum_j h_jk^T h_jl`` (``h_jk``
    reading k's own 7 columns): no dense (64 x d) Jacobian per sample."""
    k = model.n_sensors
    s = _N_SHARED + 3 * bool(background)
    d = s + CAL_SENSOR * k
    head = np.zeros((s, d))
    own_sum = np.zeros((CAL_SENSOR * k, CAL_SENSOR * k))
    for i0 in range(0, len(R_WB), chunk):
        shared, own = calibration_jacobian(model, R_WB[i0:i0 + chunk], p_WB[i0:i0 + chunk],
                                           background=background)
        WS = _weighted(W, shared)
        head[:, :s] += np.tensordot(WS, shared, axes=([0, 1], [0, 1]))
        # sum_j (W S_j)[k]^T h_jk, batched over the sensors
        head[:, s:] += np.matmul(WS.transpose(1, 2, 0), own.transpose(1, 0, 2)
                                 ).transpose(1, 0, 2).reshape(s, -1)
        flat = own.reshape(len(own), -1)
        own_sum += flat.T @ flat
    info = np.zeros((d, d))
    info[:s] = head
    info[s:, :s] = head[:, s:].T
    info[s:, s:] = own_sum * np.kron(W, np.ones((CAL_SENSOR, CAL_SENSOR)))
    return 0.5 * (info + info.T)


def tolerance_information(model: HallModel, background: bool) -> np.ndarray:
    """(d, d) the prior information a lab has before it calibrates: each sensor's build
    tolerance (:attr:`HallModel.build_std`, as ``baselines/tight/fit.py``'s Gaussian prior)
    and, with ``background``, the background's spread; none on the array pose, lever arm and
    axis (the fit has none: the training readings fix them)."""
    d = nuisance_dim(model, background)
    diag = np.zeros(d)
    s = _N_SHARED + 3 * bool(background)
    if background:
        diag[_N_SHARED:s] = 1.0 / model.background_std_T**2
    if model.build_std is not None:
        diag[s:] = np.tile(1.0 / np.asarray(model.build_std, dtype=np.float64) ** 2,
                           model.n_sensors)
    return np.diag(diag)


def _schur_background(info: np.ndarray, prior_g: np.ndarray) -> np.ndarray:
    """``info`` with its background block (rows 11:14) marginalised out, its prior ``prior_g``
    (3, 3) added first; the background rows and columns then zero."""
    g = slice(_N_SHARED, _N_SHARED + 3)
    rest = np.r_[0:_N_SHARED, _N_SHARED + 3:len(info)]
    out = np.zeros_like(info)
    B = info[rest, g]
    out[np.ix_(rest, rest)] = info[np.ix_(rest, rest)] - B @ np.linalg.solve(info[g, g] + prior_g,
                                                                             B.T)
    return 0.5 * (out + out.T)


@dataclass(frozen=True, eq=False)
class CalibrationPrior:
    """What a lab knows of its array calibration before the test part of one recording: the
    information (:func:`nuisance_dim` square, the layout of :func:`calibration_jacobian`) of
    its training part's magnetic samples at their true poses, the build tolerance and the
    background's prior (:meth:`TrainingInformation.prior`)."""

    information: np.ndarray
    samples: int  #: training samples that entered
    parts: tuple[str, ...]  #: the training parts' recordings


@dataclass(frozen=True, eq=False)
class TrainingInformation:
    """The training part of one lab, as information on its calibration: per recording
    (training part) the information of its magnetic samples at their true poses, joint with
    that recording's background (:func:`calibration_information`)."""

    model: HallModel
    options: BoundOptions
    parts: Mapping[str, np.ndarray]  #: recording -> (d, d)
    samples: Mapping[str, int]

    @classmethod
    def from_poses(cls, model: HallModel, poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
                   options: BoundOptions) -> TrainingInformation:
        """From each training part's body poses at its magnetic samples, ``(R_WB (N, 3, 3),
        p_WB (N, 3))`` by recording."""
        W = model.reading_weight(options.coil_residual == "unknown")
        return cls(model, options,
                   {name: calibration_information(model, R, p, W, background=options.background)
                    for name, (R, p) in poses.items()},
                   {name: len(R) for name, (R, _) in poses.items()})

    @cached_property
    def _marginal(self) -> dict[str, np.ndarray]:
        if not self.options.background:
            return dict(self.parts)
        prior_g = np.eye(3) / self.model.background_std_T**2
        return {name: _schur_background(info, prior_g) for name, info in self.parts.items()}

    @cached_property
    def _marginal_sum(self) -> np.ndarray:
        total = tolerance_information(self.model, self.options.background)
        for info in self._marginal.values():
            total = total + info
        return total

    def prior(self, scale: float = 1.0) -> CalibrationPrior:
        """The prior of a test part: every training part's information with its recording's
        background marginalised out, the build tolerance and the test part's background prior
        (:func:`tolerance_information`). The background is the test part's own, as in the
        known calibration's bound (one field over a whole recording, its training part would
        know a little of it: module docstring). ``scale`` multiplies the training parts'
        information (a limit check: large, the calibration known)."""
        tol = tolerance_information(self.model, self.options.background)
        info = scale * (self._marginal_sum - tol) + tol
        return CalibrationPrior(0.5 * (info + info.T), int(sum(self.samples.values())),
                                tuple(self.parts))


# ----------------------------------------------------------------------------------------------
# EVO
# ----------------------------------------------------------------------------------------------
def evo_step_jacobians(R_BC: np.ndarray, t_BC: np.ndarray, R_a: np.ndarray, p_a: np.ndarray,
                       R_b: np.ndarray, p_b: np.ndarray, scale: np.ndarray | float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(M, 6, 6) Jacobians of EVO's measured relative motion from body pose a to body pose b
    (``R_*`` (M, 3, 3), ``p_*`` (M, 3)) with respect to each pose's ``[omega, v]``.

    Rows: the rotation error ``psi`` in ``R_meas = R_rel Exp(psi)`` (rad, camera frame b), then
    the translation ``s dp`` in EVO's units (camera frame a), ``dp = R_Ca^T (p_Cb - p_Ca)``, ``s``
    the scale, the camera ``T_WC = T_WB T_BC``: the measurement of ``fusionlab/sim/evo.py``.
    """
    R_Ca, R_Cb = R_a @ R_BC, R_b @ R_BC
    p_Ca = p_a + R_a @ t_BC
    p_Cb = p_b + R_b @ t_BC
    R_rel = np.swapaxes(R_Ca, 1, 2) @ R_Cb
    dp = np.einsum("nji,nj->ni", R_Ca, p_Cb - p_Ca)
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (len(R_a),))[:, None, None]
    m = len(R_a)
    A_a = np.zeros((m, 6, 6))
    A_b = np.zeros((m, 6, 6))
    eye = np.eye(3)
    A_a[:, :3, :3] = -np.swapaxes(R_rel, 1, 2)
    A_a[:, 3:, :3] = s * _skew(dp)
    A_a[:, 3:, 3:] = -s * eye
    A_b[:, :3, :3] = eye
    A_b[:, 3:, 3:] = s * R_rel
    ad = _adjoint_of_inverse(R_BC, t_BC)  # body tangent -> camera tangent
    return A_a @ ad, A_b @ ad


# ----------------------------------------------------------------------------------------------
# the linear problem and its marginals (GTSAM)
# ----------------------------------------------------------------------------------------------
class LinearProblem:
    """Whitened linear Gaussian factors ``sum_j A_j x_{keys_j} ~ N(0, I)`` on vector variables:
    the Fisher information of the linearised measurements. Keys in ``known`` are not variables
    (their blocks are dropped: the quantity is known exactly)."""

    def __init__(self, known: Sequence[int] = ()) -> None:
        self.factors: list[tuple[tuple[int, ...], tuple[np.ndarray, ...]]] = []
        self.dims: dict[int, int] = {}
        self.known = set(int(k) for k in known)

    def add(self, keys: Sequence[int], blocks: Sequence[np.ndarray]) -> None:
        kept = [(int(k), b) for k, b in zip(keys, blocks, strict=True) if int(k) not in self.known]
        if not kept:
            return
        for k, b in kept:
            d = self.dims.setdefault(k, b.shape[1])
            if d != b.shape[1]:
                raise ValueError(f"key {k}: blocks of {d} and {b.shape[1]} columns")
        self.factors.append((tuple(k for k, _ in kept), tuple(b for _, b in kept)))

    def add_many(self, keys: Sequence[np.ndarray], blocks: Sequence[np.ndarray]) -> None:
        """One factor per row of the key arrays (M,) and block stacks (M, r, d)."""
        blocks = [np.asarray(b, dtype=np.float64) for b in blocks]
        for row in zip(*(np.asarray(k).tolist() for k in keys), *blocks, strict=True):
            half = len(keys)
            self.add(row[:half], row[half:])

    def gaussian_graph(self) -> Any:
        import gtsam

        g = gtsam.GaussianFactorGraph()
        for keys, blocks in self.factors:
            rows = blocks[0].shape[0]
            unit = gtsam.noiseModel.Unit.Create(rows)
            args: list[Any] = []
            for k, b in zip(keys, blocks, strict=True):
                args += [k, b]
            g.add(gtsam.JacobianFactor(*args, np.zeros(rows), unit))
        return g

    def marginal_covariances(self, keys: Sequence[int]) -> np.ndarray:
        """(len(keys), d, d) marginal covariances (``gtsam.Marginals`` on the Gaussian graph);
        a known key's is zero."""
        import gtsam

        values = gtsam.VectorValues()
        for k, d in self.dims.items():
            values.insert(k, np.zeros(d))
        marg = gtsam.Marginals(self.gaussian_graph(), values)
        d0 = max((self.dims.get(int(k), 0) for k in keys), default=0) or 6
        out = np.zeros((len(keys), d0, d0))
        for i, k in enumerate(keys):
            if int(k) in self.dims:
                out[i] = marg.marginalCovariance(int(k))
        return out


    def information(self) -> tuple[Any, dict[int, int]]:
        """The information matrix ``A^T A`` (scipy CSC) of the factors and each key's first
        column in it (keys in the order they first appeared)."""
        from scipy.sparse import coo_matrix

        offsets, total = {}, 0
        for k, d in self.dims.items():
            offsets[k] = total
            total += d
        rows, cols, vals = [], [], []
        for keys, blocks in self.factors:
            for ka, A in zip(keys, blocks, strict=True):
                oa = offsets[ka]
                for kb, B in zip(keys, blocks, strict=True):
                    ob = offsets[kb]
                    blk = A.T @ B
                    r, c = np.indices(blk.shape)
                    rows.append((r + oa).ravel())
                    cols.append((c + ob).ravel())
                    vals.append(blk.ravel())
        if not rows:
            return coo_matrix((total, total)).tocsc(), offsets
        J = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(total, total)).tocsc()
        return J, offsets


def _qr_r(M: np.ndarray) -> np.ndarray:
    """(N, d, d) R of the QR decomposition of each (N, r, d) stack, r >= d (R^T R = M^T M)."""
    return np.linalg.qr(M, mode="r")


# ----------------------------------------------------------------------------------------------
# the simulator's truth: which configuration, lab and random streams made a recording
# ----------------------------------------------------------------------------------------------
_NAME = re.compile(r"^s(?P<stomach>\d+)-(?P<camera>[^-]+)(?:-t(?P<take>\d+))?"
                   r"(?:-lab(?P<lab>\d+))?$")


def _unsupported(config: SimConfig) -> list[str]:
    """What of a configuration the Gaussian bound does not model (docstring, item 7)."""
    why = []
    if config.in_vivo.active:
        why.append("in-vivo conditions (breathing, wall motion, texture stretches)")
    for c in config.cameras:
        if c.noise_dof or c.noise_corr_s:
            why.append(f"EVO noise of {c.name} heavy-tailed or time-correlated")
        if c.scale_walk_per_sqrt_m or c.map_restart_prob or c.map_scale_log_std:
            why.append(f"EVO scale of {c.name} walking or restarting with new maps")
    if config.magnetic.iron_plane_coupling > 0:
        why.append("a soft-iron plane under the workspace")
    return list(dict.fromkeys(why))


@dataclass(frozen=True)
class _Origin:
    stomach: int  #: index into config.stomachs
    camera: int  #: index into config.cameras
    take: int
    lab: int


@dataclass(eq=False)
class SimulatorSource:
    """The simulator that made a dataset: its configuration and seed, and its labs."""

    config: SimConfig
    seed: int
    preset: str
    _labs: dict[int, LabSetup] = field(default_factory=dict)

    def lab(self, index: int) -> LabSetup:
        from fusionlab.sim.simulate import draw_lab

        if index not in self._labs:
            self._labs[index] = draw_lab(self.config, self.seed, index)
        return self._labs[index]

    def origin(self, rec: Recording) -> _Origin:
        m = _NAME.match(rec.name)
        if m is None:
            raise BoundUnavailable(f"recording name {rec.name!r} is not the simulator's")
        stomachs = [i for i, s in enumerate(self.config.stomachs)
                    if s.index == int(m["stomach"]) == rec.meta.stomach]
        cameras = [i for i, c in enumerate(self.config.cameras) if c.name == rec.meta.camera
                   and c.name.split("-")[0] == m["camera"]]
        if not stomachs or not cameras:
            raise BoundUnavailable(f"recording {rec.name}: stomach or camera not in the "
                                   "configuration")
        take = int(m["take"]) - 1 if m["take"] else 0
        return _Origin(stomachs[0], cameras[0], take, int(m["lab"] or 0))


def simulator_source(attrs: Mapping[str, Any]) -> SimulatorSource:
    """The simulator that made a dataset with these attributes, or :class:`BoundUnavailable`
    with the reason: the dataset must name a preset whose configuration (and layout) hashes to
    its ``config_hash``, from this simulator version, and that configuration must lie within the
    bound's model."""
    from fusionlab.provenance import config_hash
    from fusionlab.sim.presets import PRESETS
    from fusionlab.sim.simulate import SIM_VERSION, dataset_layout

    if attrs.get("generator") != "fusionlab.sim":
        raise BoundUnavailable("not simulated data (no ground truth of the lab)")
    if attrs.get("sim_version") != SIM_VERSION:
        raise BoundUnavailable(f"simulator version {attrs.get('sim_version')} is not this one "
                               f"({SIM_VERSION})")
    name = attrs.get("preset")
    if name not in PRESETS or "config_hash" not in attrs or "seed" not in attrs:
        raise BoundUnavailable("the dataset does not name the preset it was simulated from")
    p = PRESETS[str(name)]
    layout = dataset_layout(p.name, p.config, stomachs=p.stomachs, cameras=p.cameras,
                            n_frames=p.n_frames, test_fraction=p.test_fraction,
                            validation_fraction=p.validation_fraction,
                            unseen_test_stomachs=p.unseen_test_stomachs,
                            takes=int(attrs.get("takes", 1)),
                            unseen_lab=bool(attrs.get("unseen_lab", False)))
    if config_hash(layout) != attrs["config_hash"]:
        raise BoundUnavailable(f"the dataset's configuration is not preset {name}'s (its "
                               "config_hash differs: another configuration made it)")
    why = _unsupported(p.config)
    if why:
        raise BoundUnavailable("outside the bound's Gaussian model: " + "; ".join(why))
    return SimulatorSource(p.config, int(attrs["seed"]), str(name))


def _check_lab(lab: LabSetup, camera: int, rec: Recording) -> None:
    tr = rec.truth
    if tr is None:
        raise BoundUnavailable(f"recording {rec.name} has no truth")
    pairs = [(lab.T_WS.translation, tr.T_WS.translation),
             (lab.T_WS.rotation.as_matrix(), tr.T_WS.rotation.as_matrix()),
             (lab.T_BC[camera].translation, tr.T_BC.translation),
             (lab.T_BC[camera].rotation.as_matrix(), tr.T_BC.rotation.as_matrix()),
             (lab.p_BM_m, tr.p_BM_m), (lab.m_B, tr.m_B),
             (lab.moment_Am2, tr.magnet_moment_Am2)]
    if not all(np.allclose(a, b, rtol=0, atol=1e-12) for a, b in pairs):
        raise BoundUnavailable(f"recording {rec.name}: the lab drawn again is not its truth")


def _resimulate_evo(source: SimulatorSource, origin: _Origin, full: Recording
                    ) -> tuple[EvoSimResult, CameraProfile, float]:
    """EVO of the whole recording simulated again (its losses, outliers and scale), checked
    against the recording's own EVO stream."""
    from fusionlab.sim.evo import simulate_evo
    from fusionlab.sim.simulate import recording_rngs

    cfg = source.config
    st, cam = cfg.stomachs[origin.stomach], cfg.cameras[origin.camera]
    T_BC = source.lab(origin.lab).T_BC[origin.camera]
    gt = full.gt
    assert gt is not None
    R_WB = gt.rotations.as_matrix()
    p_WC = np.asarray(gt.positions_m) + R_WB @ np.asarray(T_BC.translation)
    R_WC = Rotation.from_matrix(R_WB @ T_BC.rotation.as_matrix())
    rng_evo = recording_rngs(source.seed, st.index, origin.camera, origin.take)[1]
    sim = simulate_evo(np.asarray(gt.t), p_WC, R_WC, cam, st.texture, rng_evo)
    evo = full.streams["evo"]
    same = (np.array_equal(sim.valid, np.asarray(evo.valid))
            and np.allclose(sim.positions_V, np.asarray(evo.values)[:, :3], rtol=0, atol=1e-9,
                            equal_nan=True))
    if not same:
        raise BoundUnavailable(f"recording {full.name}: EVO simulated again from its seed and "
                               "lab is not the recording's EVO")
    return sim, cam, float(st.texture)


# ----------------------------------------------------------------------------------------------
# one recording
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RecordingBound:
    """The bound on one test part: per camera frame, the marginal covariance of the body pose
    and, for contrast, the single-sample bound of the magnetic sample nearest in time."""

    name: str
    t: np.ndarray  #: (n,) camera frame times
    cov: np.ndarray  #: (n, 6, 6) marginal covariance of [omega, v] (rad, m; B frame)
    m_B: np.ndarray  #: (3,) the magnet axis in B (direction and roll)
    single_position_var: np.ndarray  #: (n,) m^2: one sample's magnet centre, tr of its CRB
    single_axis_var: np.ndarray  #: (n,) rad^2: its axis
    counts: Mapping[str, int]  #: frames, samples, EVO steps, relocalizations, outliers
    time_s: float
    #: (n,) frames whose roll a measurement sees (:func:`roll_seen`); None: every frame
    roll_seen: np.ndarray | None = None

    @property
    def variances(self) -> dict[str, np.ndarray]:
        """(n,) per-frame variance of each :data:`BOUND_METRICS` quantity (m^2 / rad^2); NaN
        where the data do not bound it (above :data:`UNBOUNDED_VAR`, or the roll of a frame no
        EVO measurement touches: :func:`roll_seen`). Where the roll is not bounded (inside a
        tracking loss), neither are the rotation and the position: turning about the magnet axis
        through the magnet moves the body by the lever arm's off-axis part, which no sample
        sees."""
        w = self.cov[:, :3, :3]
        m = self.m_B
        P = np.eye(3) - np.outer(m, m)
        out = {"translation_mm": np.einsum("nii->n", self.cov[:, 3:, 3:]),
               "rotation_deg": np.einsum("nii->n", w),
               "direction_deg": np.einsum("ij,nji->n", P, w),
               "roll_deg": np.einsum("i,nij,j->n", m, w, m)}
        roll_free = out["roll_deg"] > UNBOUNDED_VAR
        if self.roll_seen is not None:
            roll_free |= ~np.asarray(self.roll_seen, dtype=bool)
        return {k: np.where((v > UNBOUNDED_VAR) | (roll_free & (k != "direction_deg")), np.nan,
                            v) for k, v in out.items()}

    def unbounded(self) -> dict[str, int]:
        """Frames without a finite bound, per metric."""
        return {k: int(np.isnan(v).sum()) for k, v in self.variances.items()}

    @property
    def single_variances(self) -> dict[str, np.ndarray]:
        return {"translation_mm": self.single_position_var, "direction_deg": self.single_axis_var}

    def rms(self, mask: np.ndarray | None = None) -> dict[str, float]:
        """RMSE equivalents (mm, deg) over the frames in ``mask`` (default: all)."""
        keep = np.ones(len(self.t), dtype=bool) if mask is None else np.asarray(mask, bool)
        out = {}
        for k, v in self.variances.items():
            ok = keep & np.isfinite(v)
            out[k] = _SCALE[k] * math.sqrt(float(v[ok].sum()) / ok.sum()) if ok.any() else None
        return out


def _interpolated_poses(full: Recording, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth body poses (R (N, 3, 3), p (N, 3)) at camera times ``t``: linear in
    position, Slerp in rotation, held at the ends."""
    gt = full.gt
    assert gt is not None
    tg = np.asarray(gt.t)
    tc = np.clip(t, tg[0], tg[-1])
    p = np.column_stack([np.interp(tc, tg, np.asarray(gt.positions_m)[:, i]) for i in range(3)])
    R = Slerp(tg, gt.rotations)(tc).as_matrix()
    return R, p


@dataclass(frozen=True, eq=False)
class EvoFactors:
    """EVO's measurements on a stretch of frames (local indices), as the bound models them.

    Measurement ``j`` is the camera's relative motion from frame ``a[j]`` to ``b[j]`` with white
    noise ``rot_std``, ``trans_std`` per axis (rad; EVO's units), in EVO's ``scale``; a ``step``
    (consecutive tracked frames) also carries the drift ``travel[j] * bias_b`` with the bias of
    its step ``b[j]`` (rotation, translation); otherwise it is a relocalization across a loss.
    The biases of the steps into frames 1 .. n-1: prior ``bias_prior_std`` (rot, trans) at step 1,
    random walk ``bias_walk_std`` (n, 2) from step k - 1 to k (rows 2 .. n-1 used). An outlier
    frame's EVO pose is its pose moved by ``outlier_std`` (rot, trans; camera frame, EVO units).
    """

    a: np.ndarray
    b: np.ndarray
    step: np.ndarray  #: (M,) bool
    scale: np.ndarray
    rot_std: np.ndarray
    trans_std: np.ndarray
    travel: np.ndarray
    bias_prior_std: tuple[float, float] = (1.0, 1.0)
    bias_walk_std: np.ndarray | None = None
    outliers: tuple[int, ...] = ()
    outlier_std: tuple[float, float] = (0.0, 0.0)
    outlier_scale: np.ndarray | None = None  #: (n,) EVO's scale at each frame (outliers)


@dataclass(frozen=True, eq=False)
class BoundInputs:
    """Everything the bound of one stretch of frames is computed from (all at the truth)."""

    R: np.ndarray  #: (n, 3, 3) body rotations at the frames
    p: np.ndarray  #: (n, 3) body positions
    sample_R: np.ndarray  #: (N, 3, 3) body rotations at the magnetic samples
    sample_p: np.ndarray  #: (N, 3)
    sample_frame: np.ndarray  #: (N,) the frame each sample is attached to (the one before it)
    model: HallModel
    R_BC: np.ndarray
    t_BC: np.ndarray
    evo: EvoFactors | None
    options: BoundOptions
    #: (N,) where each sample lies between its frame and the next (0: on its frame, all of
    #: it there); None: all zero
    sample_alpha: np.ndarray | None = None


def _frame_key(i: int) -> int:
    import gtsam

    return int(gtsam.symbol("x", i))


def _sample_adjoints(inp: BoundInputs, frames: np.ndarray) -> np.ndarray:
    """(N, 6, 6) ``Ad_{Delta_j^-1}``, ``Delta_j = X_f^-1 T(tau_j)`` from frame ``frames[j]`` to
    sample j: a perturbation ``d`` of the frame is ``Ad d`` of the sample."""
    R_f, p_f = inp.R[frames], inp.p[frames]
    R_d = np.swapaxes(R_f, 1, 2) @ inp.sample_R
    t_d = np.einsum("nji,nj->ni", R_f, inp.sample_p - p_f)
    return _adjoint_of_inverse(R_d, t_d)


def build_problem(inp: BoundInputs) -> LinearProblem:
    """The whitened linear factors of :class:`BoundInputs`: the bound is the inverse of their
    information (:meth:`LinearProblem.marginal_covariances` of the frame keys)."""
    import gtsam

    opts, model = inp.options, inp.model
    n = len(inp.R)
    X = _frame_key
    G = int(gtsam.symbol("g", 0))
    known = [X(0)] if opts.anchored else []
    if opts.calibration == "trained":  # the background joins the calibration's nuisance
        known.append(G)
    prob = LinearProblem(known=known)

    # ---- magnetic samples: 64 readings each, reduced to their informative rows (QR) --------
    # the sample's pose perturbation: (1 - alpha) of its frame's and alpha of the next's, each
    # carried to the sample (T(tau) = X_f Delta: X_f Exp(d) Delta = T Exp(Ad_{Delta^-1} d))
    f = np.asarray(inp.sample_frame, dtype=np.int64)
    alpha = np.zeros(len(f)) if inp.sample_alpha is None else np.asarray(inp.sample_alpha)
    whiten = model.reading_whitener(opts.coil_residual == "unknown")
    if whiten is None:
        H = pose_jacobian(model, inp.sample_R, inp.sample_p) / model.noise_T
        Hg = model.background_jacobian() / model.noise_T
    else:  # the coil residual unknown: the rows orthogonal to its subspace
        H = whiten @ pose_jacobian(model, inp.sample_R, inp.sample_p)
        Hg = whiten @ model.background_jacobian()

    def carried(frames: np.ndarray) -> np.ndarray:
        return H @ _sample_adjoints(inp, frames)

    between = alpha > 0
    groups = [(~between, [f], [(1.0 - alpha)[:, None, None] * carried(f)])]
    if between.any():
        g = np.minimum(f + 1, n - 1)
        groups = [(~between, [f], [carried(f)]),
                  (between, [f, g], [(1.0 - alpha)[:, None, None] * carried(f),
                                     alpha[:, None, None] * carried(g)])]
    for rows, frames, blocks in groups:
        if not rows.any():
            continue
        keys = [np.array([X(i) for i in fr[rows]], dtype=np.int64) for fr in frames]
        stack = [b[rows] for b in blocks]
        if opts.background:
            keys.append(np.full(int(rows.sum()), G))
            stack.append(np.broadcast_to(Hg, (int(rows.sum()),) + Hg.shape))
        Rq = _qr_r(np.concatenate(stack, axis=2))
        cuts = np.cumsum([0] + [b.shape[2] for b in stack])
        prob.add_many(keys, [Rq[:, :, a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)])
    if opts.background:
        prob.add([G], [np.eye(3) / model.background_std_T])

    # ---- EVO ------------------------------------------------------------------------------
    evo = inp.evo
    if evo is not None and len(evo.a):
        out = set(evo.outliers)

        def pose_key(i: int) -> int:  # the pose EVO saw at frame i
            return int(gtsam.symbol("y", i)) if i in out else X(i)

        a, b = np.asarray(evo.a), np.asarray(evo.b)
        A_a, A_b = evo_step_jacobians(inp.R_BC, inp.t_BC, inp.R[a], inp.p[a], inp.R[b],
                                      inp.p[b], evo.scale)
        sig = np.column_stack([np.repeat(np.asarray(evo.rot_std)[:, None], 3, 1),
                               np.repeat(np.asarray(evo.trans_std)[:, None], 3, 1)])
        W = 1.0 / sig[:, :, None]
        ka = np.array([pose_key(i) for i in a])
        kb = np.array([pose_key(i) for i in b])
        st = np.asarray(evo.step, dtype=bool)
        if (~st).any():
            prob.add_many([ka[~st], kb[~st]], [(W * A_a)[~st], (W * A_b)[~st]])
        if st.any():  # the drift: travel * b, b = [b_r, b_t] of the step into frame b
            kbias = np.array([int(gtsam.symbol("b", i)) for i in b[st]])
            drift = np.asarray(evo.travel)[st, None, None] * np.eye(6)[None]
            prob.add_many([ka[st], kb[st], kbias], [(W * A_a)[st], (W * A_b)[st], W[st] * drift])
            r0, t0 = evo.bias_prior_std
            prob.add([int(gtsam.symbol("b", 1))], [np.diag(1.0 / np.r_[[r0] * 3, [t0] * 3])])
            if n > 2 and evo.bias_walk_std is not None:
                w = np.asarray(evo.bias_walk_std)[2:n]
                ww = np.column_stack([np.repeat(w[:, :1], 3, 1), np.repeat(w[:, 1:], 3, 1)])
                eye_w = np.eye(6)[None] / ww[:, :, None]
                ks = np.arange(2, n)
                prob.add_many([np.array([int(gtsam.symbol("b", k - 1)) for k in ks]),
                               np.array([int(gtsam.symbol("b", k)) for k in ks])],
                              [-eye_w, eye_w])
        # an outlier frame: the pose EVO saw is the true one moved by the outlier's spread
        # (camera frame: rotation on the right, translation in EVO's units, / scale in metres)
        ad_cb = np.linalg.inv(_adjoint_of_inverse(inp.R_BC, inp.t_BC))  # camera -> body tangent
        for i in sorted(out):
            s = 1.0 if evo.outlier_scale is None else float(evo.outlier_scale[i])
            r_out, t_out = evo.outlier_std
            cov_c = np.diag(np.r_[[r_out**2] * 3, [(t_out / s) ** 2] * 3])
            L_inv = np.linalg.inv(np.linalg.cholesky(ad_cb @ cov_c @ ad_cb.T))
            prob.add([X(i), int(gtsam.symbol("y", i))], [-L_inv, L_inv])

    # a pose the data do not determine (inside a tracking loss the roll about the magnet axis,
    # and with it the lever arm's off-axis part; a frame with no measurement at all) has no
    # finite bound: a weak prior keeps the system solvable and marks those frames, whose
    # variance is then the prior's (:data:`UNBOUNDED_VAR`)
    prob.add_many([np.array([X(i) for i in range(n)])],
                  [np.broadcast_to(np.eye(6) / WEAK_PRIOR_STD, (n, 6, 6))])
    return prob


def roll_seen(inp: BoundInputs) -> np.ndarray:
    """(n,) the frames whose roll about the magnet axis a measurement sees: an end of an EVO
    measurement, or the known first frame. A sample sees only 5 DoF; between two samples the
    motion that the bound takes from the ground truth (item 4 of the module docstring) would
    turn their axes into a roll measurement inside a tracking loss, which no estimator has."""
    seen = np.zeros(len(inp.R), dtype=bool)
    if inp.evo is not None:
        seen[np.asarray(inp.evo.a, dtype=np.int64)] = True
        seen[np.asarray(inp.evo.b, dtype=np.int64)] = True
    if inp.options.anchored and len(seen):
        seen[0] = True
    return seen


def frame_covariances(inp: BoundInputs, prior: CalibrationPrior | None = None,
                      frames: Sequence[int] | None = None) -> np.ndarray:
    """(n, 6, 6) the bound: marginal covariance of each frame's ``[omega, v]`` (GTSAM), with the
    calibration known, or with it a nuisance (``BoundOptions.calibration`` ``"trained"``: its
    ``prior`` needed; :func:`nuisance_frame_covariances`); with
    ``BoundOptions.filtering_stride`` the filtering bound (:func:`filtering_covariances`).
    ``frames``: only those frames' (len(frames), 6, 6), of the smoother's bound."""
    if inp.options.filtering_stride is not None:
        if frames is not None:
            raise ValueError("the filtering bound is of its own frames")
        return filtering_covariances(inp, prior, inp.options.filtering_stride)
    idx = range(len(inp.R)) if frames is None else frames
    if inp.options.calibration == "trained":
        if prior is None:
            raise ValueError("the calibration as a nuisance needs its prior (CalibrationPrior)")
        return nuisance_frame_covariances(inp, prior, idx)
    return build_problem(inp).marginal_covariances([_frame_key(int(i)) for i in idx])


def truncated_inputs(inp: BoundInputs, k: int) -> BoundInputs:
    """``inp`` up to frame ``k``'s instant: its frames 0..k, the magnetic samples before it or
    on it (a sample between ``k`` and ``k + 1`` is later), EVO's measurements into frames up
    to ``k``, the drift's walk and the outliers up to it. Its bound at frame ``k`` is the
    filtering bound there: what the measurements up to then can tell of it."""
    f = np.asarray(inp.sample_frame, dtype=np.int64)
    alpha = np.zeros(len(f)) if inp.sample_alpha is None else np.asarray(inp.sample_alpha)
    keep = (f < k) | ((f == k) & (alpha == 0.0))
    evo = inp.evo
    if evo is not None:
        e = np.asarray(evo.b) <= k
        evo = replace(evo, a=np.asarray(evo.a)[e], b=np.asarray(evo.b)[e],
                      step=np.asarray(evo.step)[e], scale=np.asarray(evo.scale)[e],
                      rot_std=np.asarray(evo.rot_std)[e], trans_std=np.asarray(evo.trans_std)[e],
                      travel=np.asarray(evo.travel)[e],
                      bias_walk_std=(None if evo.bias_walk_std is None
                                     else np.asarray(evo.bias_walk_std)[:k + 1]),
                      outliers=tuple(i for i in evo.outliers if i <= k),
                      outlier_scale=(None if evo.outlier_scale is None
                                     else np.asarray(evo.outlier_scale)[:k + 1]))
    return replace(inp, R=inp.R[:k + 1], p=inp.p[:k + 1], sample_R=inp.sample_R[keep],
                   sample_p=inp.sample_p[keep], sample_frame=f[keep],
                   sample_alpha=None if inp.sample_alpha is None else alpha[keep], evo=evo)


def filtering_covariances(inp: BoundInputs, prior: CalibrationPrior | None,
                          stride: int) -> np.ndarray:
    """(n, 6, 6) the filtering bound, the limit of a causal estimator: at frame ``k`` (every
    ``stride``-th frame from ``stride`` on, and the last) the marginal covariance of its pose
    given the measurements up to its own instant (the bound of :func:`truncated_inputs`
    there, with the same options and prior); NaN at the other frames. Never below the
    smoother's bound, equal to it at the last frame. One truncated problem per frame bounded:
    about ``n / (2 stride)`` times the smoother's cost."""
    n = len(inp.R)
    out = np.full((n, 6, 6), np.nan)
    smoother = replace(inp.options, filtering_stride=None)
    for k in sorted(set(range(stride, n, stride)) | ({n - 1} if n > 1 else set())):
        sub = truncated_inputs(replace(inp, options=smoother), k)
        out[k] = frame_covariances(sub, prior, [k])[0]
    return out


def nuisance_coupling(inp: BoundInputs, offsets: Mapping[int, int], n_vars: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The test part's information between its variables and the calibration nuisance,
    ``J_xc`` (n_vars, d: rows at ``offsets``, the columns of :meth:`LinearProblem.information`),
    and on the nuisance itself, ``J_cc`` (d, d): ``sum_j C_j^T H_j^T W H_c,j``, ``C_j`` the
    sample's interpolation of its frames (as :func:`build_problem` carries it), ``H_j`` its
    pose Jacobian, ``H_c,j`` the calibration's (:func:`calibration_jacobian`), ``W`` the
    readings' weight."""
    from scipy.sparse import coo_matrix

    model, opts = inp.model, inp.options
    bg = opts.background
    W = model.reading_weight(opts.coil_residual == "unknown")
    d = nuisance_dim(model, bg)
    Jcc = calibration_information(model, inp.sample_R, inp.sample_p, W, background=bg)
    Jxc = np.zeros((n_vars, d))
    f = np.asarray(inp.sample_frame, dtype=np.int64)
    n_s, n = len(f), len(inp.R)
    if not n_s:
        return Jxc, Jcc
    alpha = np.zeros(n_s) if inp.sample_alpha is None else np.asarray(inp.sample_alpha)
    for i0 in range(0, n_s, 1000):
        sl = slice(i0, i0 + 1000)
        sub = replace(inp, sample_R=inp.sample_R[sl], sample_p=inp.sample_p[sl])
        shared, own = calibration_jacobian(model, sub.sample_R, sub.sample_p, background=bg)
        M = _cross_information(_weighted(W, pose_jacobian(model, sub.sample_R, sub.sample_p)),
                               shared, own)  # (m, 6, d): d sample pose, d calibration
        fr, a = f[sl], alpha[sl]
        for frames, w in ((fr, 1.0 - a), (np.minimum(fr + 1, n - 1), a)):
            use = (w > 0) & np.array([_frame_key(int(i)) in offsets for i in frames], bool)
            if not use.any():
                continue
            C = w[use, None, None] * np.swapaxes(_sample_adjoints(sub, frames)[use], 1, 2)
            contrib = (C @ M[use]).reshape(-1, d)  # (6 m', d)
            rows = (np.array([offsets[_frame_key(int(i))] for i in frames[use]])[:, None]
                    + np.arange(6)).ravel()
            scatter = coo_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))),
                                 shape=(n_vars, len(rows))).tocsr()
            Jxc += scatter @ contrib
    return Jxc, Jcc


def _scaled_inverse_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` for a symmetric positive definite ``A`` (dense), by Cholesky of its Jacobi
    scaling (its entries span many decades: angles, millimetres, microtesla)."""
    from scipy.linalg import cho_factor, cho_solve

    dsq = np.sqrt(np.diag(A))
    c = cho_factor(A / np.outer(dsq, dsq))
    return cho_solve(c, B / dsq[:, None]) / dsq[:, None]


def nuisance_frame_covariances(inp: BoundInputs, prior: CalibrationPrior,
                               frames: Sequence[int] | None = None) -> np.ndarray:
    """(n, 6, 6) the bound with the calibration a nuisance shared by every sample of the part,
    its ``prior`` information what the training part gave (:class:`CalibrationPrior`);
    ``frames``: only those frames' (len(frames), 6, 6).

    Woodbury (the Schur complement of the nuisance): with ``J_xx`` the information of the
    part's variables (:func:`build_problem`: frames, EVO's drift, outlier poses), ``J_xc`` and
    ``J_cc`` their coupling to the nuisance and its own (:func:`nuisance_coupling`),
    ``Sigma_xx = J_xx^-1 + Z S^-1 Z^T``, ``Z = J_xx^-1 J_xc``, ``S = J_cc + J_prior - J_xc^T
    Z``. ``J_xx^-1``'s frame blocks are GTSAM's marginals; ``Z`` one sparse LU (SuperLU, of
    ``J_xx``'s Jacobi scaling) solved for the d columns of the coupling; only the frames'
    6 x 6 blocks of the correction are formed."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    prob = build_problem(inp)
    n = len(inp.R)
    keys = [_frame_key(int(i)) for i in (range(n) if frames is None else frames)]
    cov = prob.marginal_covariances(keys)
    J, offsets = prob.information()
    n_vars = J.shape[0]
    Jxc, Jcc = nuisance_coupling(inp, offsets, n_vars)
    dsq = np.sqrt(J.diagonal())
    Ds = diags(1.0 / dsq)
    lu = splu((Ds @ J @ Ds).tocsc())
    Z = lu.solve(Jxc / dsq[:, None]) / dsq[:, None]
    S = prior.information + Jcc - Jxc.T @ Z
    S = 0.5 * (S + S.T)
    rows = [i for i in range(len(keys)) if keys[i] in offsets]
    if rows:
        Zf = np.concatenate([Z[offsets[keys[i]]:offsets[keys[i]] + 6] for i in rows])  # (6r, d)
        X = _scaled_inverse_solve(S, Zf.T).T  # (6r, d): S^-1 Z_i^T, frame by frame
        d = Zf.shape[1]
        corr = np.einsum("rid,rjd->rij", Zf.reshape(-1, 6, d), X.reshape(-1, 6, d))
        cov[rows] = cov[rows] + 0.5 * (corr + np.swapaxes(corr, 1, 2))
    return cov


def _nearest(t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """Index into ``t_to`` (increasing, non-empty) of the nearest to each of ``t_from``."""
    if len(t_to) == 1:
        return np.zeros(len(t_from), dtype=np.int64)
    j = np.clip(np.searchsorted(t_to, t_from), 1, len(t_to) - 1)
    return np.where(np.abs(t_from - t_to[j - 1]) <= np.abs(t_to[j] - t_from), j - 1, j)


def _sample_times(part: Recording, truth: Any) -> np.ndarray:
    """The part's magnetic samples (the raw readings' valid ones, or the 5-DoF stream's) on
    the camera clock by the true clock map."""
    stream = part.streams["hall"] if "hall" in part.streams else part.streams["mag"]
    use = np.asarray(stream.valid) if "hall" in part.streams else np.ones(len(stream.t), bool)
    return (np.asarray(stream.t)[use] - truth.clock_offset_s) / (1.0 + truth.clock_drift)


def training_poses(dataset: Dataset, split: str, source: SimulatorSource, lab: int
                   ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The true body poses ``(R_WB, p_WB)`` at the magnetic samples of the split's training
    parts recorded in lab ``lab`` (those inside their part's ground truth), by recording:
    where a lab calibrating its array with known poses takes them from."""
    from fusionlab.types import OPTIONAL_RAW_STREAMS

    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for sp in dataset.split(split).train:
        full = dataset.recording(sp.recording, skip_streams=OPTIONAL_RAW_STREAMS)
        origin = source.origin(full)
        if origin.lab != lab:
            continue
        _check_lab(source.lab(lab), origin.camera, full)
        part = full.slice_time(sp.t_start, sp.t_end)
        assert part.gt is not None and full.truth is not None
        t_cam = _sample_times(part, full.truth)
        t_gt = np.asarray(part.gt.t)
        t_cam = t_cam[(t_cam >= t_gt[0]) & (t_cam <= t_gt[-1])]
        if len(t_cam):
            R, p = _interpolated_poses(full, t_cam)
            if sp.recording in out:  # two parts of one recording: one background
                R, p = np.concatenate([out[sp.recording][0], R]), np.concatenate(
                    [out[sp.recording][1], p])
            out[sp.recording] = (R, p)
    return out


def simulated_inputs(part: Recording, full: Recording, source: SimulatorSource,
                     options: BoundOptions | None = None
                     ) -> tuple[BoundInputs, np.ndarray, dict[str, int]]:
    """:class:`BoundInputs` of a test ``part`` (a time slice of the simulated recording ``full``,
    with ``gt`` and ``truth``; its magnetic samples as the slice holds them), with the samples'
    camera times and the counts of what entered. Raises :class:`BoundUnavailable` when the lab
    or EVO drawn again are not the recording's."""
    from fusionlab.sim.evo import evo_step_model

    options = options or BoundOptions()
    origin = source.origin(full)
    lab = source.lab(origin.lab)
    _check_lab(lab, origin.camera, full)
    sim, cam, texture = _resimulate_evo(source, origin, full)
    assert full.gt is not None and full.truth is not None and part.gt is not None
    truth = full.truth
    t_full = np.asarray(full.gt.t)
    t_part = np.asarray(part.gt.t)
    i0 = int(np.searchsorted(t_full, t_part[0]))
    n = len(t_part)
    if not np.array_equal(t_full[i0:i0 + n], t_part):
        raise BoundUnavailable(f"recording {part.name}: the part is not a slice of its frames")
    R_full = full.gt.rotations.as_matrix()
    p_full = np.asarray(full.gt.positions_m)

    t_cam = _sample_times(part, truth)
    R_s, p_s = _interpolated_poses(full, t_cam)
    alpha = None
    if options.attach == "nearest":
        f = _nearest(t_cam, t_part)
    else:
        f = np.clip(np.searchsorted(t_part, t_cam, side="right") - 1, 0, n - 1)
        if options.attach == "interpolate" and n > 1:  # outside the frames: the end frame
            f = np.minimum(f, n - 2)
            alpha = np.clip((t_cam - t_part[f]) / (t_part[f + 1] - t_part[f]), 0.0, 1.0)
            f = np.where(alpha >= 1.0, f + 1, f)
            alpha = np.where(alpha >= 1.0, 0.0, alpha)

    # EVO of the part: steps between consecutive tracked frames, relocalizations across losses
    # (none into a new map's first frame), both ends inside the part
    R_BC, t_BC = truth.T_BC.rotation.as_matrix(), np.asarray(truth.T_BC.translation)
    steps = evo_step_model(p_full + R_full @ t_BC, Rotation.from_matrix(R_full @ R_BC), cam,
                           texture)
    valid = np.asarray(sim.valid)
    restart = np.zeros(len(valid), bool)
    if sim.map_index is not None:
        restart[1:] = np.diff(np.asarray(sim.map_index)) > 0
    scale = np.asarray(sim.scale) if sim.scale is not None else np.full(len(valid),
                                                                        truth.evo_scale)
    pairs: list[tuple[int, int]] = []
    last = i0 if valid[i0] else None
    for k in range(i0 + 1, i0 + n):
        if not valid[k]:
            continue
        if not restart[k] and last is not None:
            pairs.append((last, k))
        last = k
    a, b = (np.array([q[i] for q in pairs], dtype=np.int64) for i in (0, 1))
    is_step = a == b - 1
    reloc_rot, reloc_trans = texture * cam.reloc_rot_rad, texture * cam.reloc_trans_m
    b_t, b_r = steps.bias_std()
    w_t, w_r = steps.bias_walk_std()
    walk = np.zeros((n, 2))
    walk[1:] = np.column_stack([w_r[i0:i0 + n - 1], w_t[i0:i0 + n - 1]])
    walk[1:] = np.maximum(walk[1:], 1e-9 * np.column_stack([b_r[i0:i0 + n - 1],
                                                            b_t[i0:i0 + n - 1]]))
    outliers = tuple(int(i - i0) for i in np.flatnonzero(np.asarray(sim.outliers)[i0:i0 + n]) + i0)
    evo = EvoFactors(
        a=a - i0, b=b - i0, step=is_step, scale=scale[b],
        rot_std=np.where(is_step, steps.rot_noise[b - 1], reloc_rot),
        trans_std=np.where(is_step, steps.trans_noise[b - 1], reloc_trans),
        travel=np.where(is_step, steps.travel_m[b - 1], 0.0),
        bias_prior_std=(float(b_r[i0]), float(b_t[i0])) if n > 1 else (1.0, 1.0),
        bias_walk_std=walk, outliers=outliers,
        outlier_std=(cam.outlier_rot_rad, cam.outlier_trans_m),
        outlier_scale=scale[i0:i0 + n])
    inputs = BoundInputs(R=R_full[i0:i0 + n], p=p_full[i0:i0 + n], sample_R=R_s, sample_p=p_s,
                         sample_frame=f, model=HallModel.from_lab(lab, source.config),
                         R_BC=R_BC, t_BC=t_BC, evo=evo, options=options, sample_alpha=alpha)
    counts = {"frames": n, "magnetic_samples": len(t_cam), "evo_steps": int(is_step.sum()),
              "relocalizations": int((~is_step).sum()), "outliers": len(outliers)}
    return inputs, t_cam, counts


def recording_bound(part: Recording, full: Recording, source: SimulatorSource,
                    options: BoundOptions | None = None,
                    training: TrainingInformation | None = None) -> RecordingBound:
    """The bound on a test ``part`` of the simulated recording ``full``
    (:func:`simulated_inputs`), with the single-sample bound of the sample nearest each frame.
    With the calibration as a nuisance (``options.calibration`` ``"trained"``) its prior is
    ``training``'s for this recording (:meth:`TrainingInformation.prior`)."""
    t_start = time.perf_counter()
    inp, t_cam, counts = simulated_inputs(part, full, source, options)
    prior = None
    if inp.options.calibration == "trained":
        if training is None:
            raise ValueError("the calibration as a nuisance needs the training information")
        prior = training.prior()
        counts = {**counts, "training_samples": prior.samples}
    cov = frame_covariances(inp, prior)
    assert part.gt is not None
    t_part = np.asarray(part.gt.t)
    n = len(t_part)
    if len(t_cam):
        p_S, u_S = inp.model.magnet_S(inp.sample_R, inp.sample_p)
        single = single_sample_covariance(inp.model, p_S, u_S, background=inp.options.background)
        j = _nearest(t_part, t_cam)
        s_pos = np.einsum("nii->n", single[j, :3, :3])
        s_ax = np.einsum("nii->n", single[j, 3:, 3:])
    else:
        s_pos = s_ax = np.full(n, np.nan)
    return RecordingBound(part.name, t_part, cov, np.array(inp.model.m_B), s_pos, s_ax, counts,
                          time.perf_counter() - t_start, roll_seen(inp))


# ----------------------------------------------------------------------------------------------
# a comparison: every test part, pooled
# ----------------------------------------------------------------------------------------------
def _pooled(bounds: Sequence[RecordingBound], masks: Mapping[str, np.ndarray] | None,
            seed: int, labels: int = 2) -> dict[str, Any]:
    from .stats import bootstrap_rmse

    out: dict[str, Any] = {}
    for label, which in (("fused", "variances"), ("single_sample", "single_variances"))[:labels]:
        rows: dict[str, Any] = {}
        keys = BOUND_METRICS if which == "variances" else _SINGLE_METRICS
        for metric in keys:
            ss, nn = [], []
            for b in bounds:
                v = getattr(b, which)[metric]
                keep = np.isfinite(v) if masks is None else \
                    np.asarray(masks.get(b.name, np.ones(len(v), bool)), bool) & np.isfinite(v)
                ss.append(_SCALE[metric] ** 2 * float(v[keep].sum()))
                nn.append(float(keep.sum()))
            if sum(nn) == 0:
                rows[metric] = None
                continue
            iv = bootstrap_rmse([ss], [nn], seed=seed)
            rows[metric] = {"value": iv.value, "low": iv.low, "high": iv.high,
                            "n_frames": int(sum(nn))}
        out[label] = rows
    return out


def approximations(options: BoundOptions) -> list[str]:
    """The stated approximations of a bound with these options (:data:`APPROXIMATIONS`, the
    first item the calibration's as ``options`` sets it)."""
    if options.is_default_calibration:
        return list(APPROXIMATIONS)
    cal = ("array calibration (array pose, sensors' positions, sensitivity vectors and "
           "offsets, lever arm, magnet axis) unknown, shared by the recording's samples, its "
           "prior the information of the training part's samples at their true poses (with "
           "the build tolerance) -- calibrated on the training part, then fused; the magnet's "
           "moment, hand-eye, EVO scale and clock known (the ground-truth fit's)"
           if options.calibration == "trained" else
           "calibration known (array pose, sensors' positions, axes, gains and offsets, lever "
           "arm, magnet axis and moment, hand-eye, EVO scale, clock)")
    coil = ("; the coil residual unknown per sample in its known subspace (its currents are "
            "not in the data)" if options.coil_residual == "unknown" else
            "; the coil residual known")
    return [cal + coil, *APPROXIMATIONS[1:]]


def _training_informations(dataset: Dataset, split: str, source: SimulatorSource,
                           labs: Sequence[int], options: BoundOptions
                           ) -> dict[int, TrainingInformation]:
    out = {}
    for lab in sorted(set(labs)):
        poses = training_poses(dataset, split, source, lab)
        if not poses:
            raise BoundUnavailable(f"no training part was recorded in lab {lab}: its array "
                                   "is not calibrated on the training part")
        model = HallModel.from_lab(source.lab(lab), source.config)
        out[lab] = TrainingInformation.from_poses(model, poses, options)
    return out


def _methods_on_bound_frames(bounds: Sequence[RecordingBound],
                             masks: Mapping[str, np.ndarray] | None,
                             errors: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
                             seed: int) -> dict[str, Any]:
    """Per method and metric: its pooled RMSE on the frames the bound covers (the ``masks``'
    frames, every frame where None, where both the bound and the method's error are finite),
    the bound's RMSE equivalent on exactly those frames, and their ratio, each with its
    cluster-bootstrap interval over the test recordings. ``errors[method][recording][metric]``:
    the method's per-frame errors (mm, deg; NaN where it is invalid)."""
    from .stats import bootstrap_rmse, bootstrap_rmse_ratio

    variances = [b.variances for b in bounds]  # a property that computes: once per bound
    out: dict[str, Any] = {}
    for method, per in errors.items():
        rows: dict[str, Any] = {}
        for metric in BOUND_METRICS:
            se, sb, nn = [], [], []
            for b, var in zip(bounds, variances, strict=True):
                e = per.get(b.name, {}).get(metric)
                if e is None:
                    continue
                e = np.asarray(e, dtype=np.float64)
                v = var[metric]
                if e.shape != v.shape:
                    raise ValueError(f"{method} on {b.name}: {len(e)} frames, the bound {len(v)}")
                keep = np.isfinite(v) & np.isfinite(e)
                if masks is not None and b.name in masks:
                    keep &= np.asarray(masks[b.name], dtype=bool)
                if keep.any():
                    se.append(float(np.sum(e[keep] ** 2)))
                    sb.append(_SCALE[metric] ** 2 * float(v[keep].sum()))
                    nn.append(float(keep.sum()))
            if not nn:
                rows[metric] = None
                continue
            m = bootstrap_rmse([se], [nn], seed=seed)
            bnd = bootstrap_rmse([sb], [nn], seed=seed)
            r = bootstrap_rmse_ratio([se], [sb], seed=seed)
            rows[metric] = {"value": m.value, "low": m.low, "high": m.high,
                            "bound": bnd.value, "ratio": {"value": r.value, "low": r.low,
                                                          "high": r.high},
                            "n_frames": int(sum(nn)), "n_recordings": len(nn)}
        out[method] = rows
    return out


def comparison_bound(dataset: Dataset, split: str, test: Mapping[str, Recording],
                     masks: Mapping[str, np.ndarray] | None = None,
                     options: BoundOptions | None = None,
                     errors: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]] | None = None
                     ) -> dict[str, Any]:
    """The bound beside a comparison (JSON-ready): ``status`` ok / not available (``reason``),
    the pooled RMSE equivalents with their cluster-bootstrap interval over the test recordings
    on all test frames (``all``) and on the comparison's common frames (``common``, ``masks``),
    the single-sample bound beside it (with the calibration known only), per recording, the
    stated approximations and the time; with ``errors`` (method -> recording -> metric -> the
    per-frame errors, mm and deg) each method on the bound's own frames beside the bound there
    and their ratio (``methods``, :func:`_methods_on_bound_frames`: a frame inside a tracking
    loss has no bound on roll, rotation and position, so a method's error there has nothing to
    be set against). With ``options.calibration`` ``"trained"`` the
    calibration of each test recording's lab is a nuisance with the split's training parts
    of that lab as its prior (``training``: their samples and recordings)."""
    from fusionlab.types import OPTIONAL_RAW_STREAMS

    options = options or BoundOptions()
    t0, c0 = time.perf_counter(), time.process_time()
    head: dict[str, Any] = {"options": options.to_dict(), "approximations": approximations(options)}
    trained = options.calibration == "trained"
    try:
        source = simulator_source(dataset.attrs)
        fulls = {name: dataset.recording(name, skip_streams=OPTIONAL_RAW_STREAMS)
                 for name in test} if trained else {}
        infos = _training_informations(dataset, split, source,
                                       [source.origin(f).lab for f in fulls.values()],
                                       options) if trained else {}
        bounds = []
        for name, part in test.items():
            full = fulls.pop(name, None) or dataset.recording(name,
                                                              skip_streams=OPTIONAL_RAW_STREAMS)
            info = infos.get(source.origin(full).lab) if trained else None
            bounds.append(recording_bound(part, full, source, options, info))
    except BoundUnavailable as e:
        return {"status": "not available", "reason": str(e), **head,
                "time_s": time.perf_counter() - t0}
    seed = int(dataset.attrs.get("seed") or 0)
    labels = 1 if trained else 2
    per = {}
    for b in bounds:
        mask = None if masks is None else masks.get(b.name)
        per[b.name] = {"all": b.rms(), "common": b.rms(mask) if mask is not None else None,
                       **b.counts, "unbounded_frames": b.unbounded(), "time_s": b.time_s}
    extra: dict[str, Any] = {}
    if trained:
        extra["training"] = {"labs": {str(lab): {"samples": int(sum(t.samples.values())),
                                                 "recordings": list(t.parts)}
                                      for lab, t in infos.items()}}
    return {"status": "ok", "reason": None, **head, "preset": source.preset, **extra,
            "all": _pooled(bounds, None, seed, labels),
            "common": _pooled(bounds, masks, seed, labels) if masks is not None else None,
            "methods": _methods_on_bound_frames(bounds, masks, errors, seed) if errors else {},
            "recordings": per, "time_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0}
