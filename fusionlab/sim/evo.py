"""Endoscopic cameras and a pose-level model of endoscopic visual odometry (EVO).

The paper's EVO (Turan et al., section "Endoscopic Visual Odometry") estimates depth by
shape-from-shading and the camera's motion by sparse optical flow followed by dense
photometric/volumetric alignment, with loop closure and relocalization after tracking failures.
We do not render images; we model what such an estimator outputs, frame by frame:

* it integrates noisy *relative* motions in the camera frame, so its error is a random walk plus a
  drift from a slowly wandering bias, growing with the distance the image has moved;
* its metric scale comes from shape-from-shading depth and is off by a per-camera factor;
* it loses track now and then (blur, specular highlights, bubbles), the frames meanwhile carry no
  pose, and it relocalizes afterwards with an extra error (a jump);
* occasionally one frame's pose is an outlier (a wrong match) that the next frame does not keep.

Output: the pose of the camera C in EVO's own origin V (the camera at its first frame), so the
first pose is the identity. Frames: ``T_WC`` is the camera in the world (``T_WB T_BC``);
``T_VC_k = T_VC_{k-1} (+) measured T_{C_{k-1} C_k}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as _field

import numpy as np
from scipy.spatial.transform import Rotation

from ..provenance import OMIT_DEFAULT

__all__ = [
    "CAMERAS",
    "CameraProfile",
    "EvoSimResult",
    "EvoStepModel",
    "evo_step_model",
    "frame_times",
    "simulate_evo",
]


@dataclass(frozen=True)
class CameraProfile:
    """One endoscopic camera and the error profile of EVO run on its images.

    Noise and bias magnitudes are nominal (``texture = 1``); :func:`simulate_evo` multiplies them,
    and the tracking-loss rate, by the stomach's texture factor. "Image travel" is the distance
    the view moves: ``|dp| + scene_depth_m * |dtheta|`` (a rotation by dtheta shifts the image as
    much as a translation by scene depth times dtheta), in metres.
    """

    name: str  # identifier used in recording names
    rate_hz: float  # frame rate (the paper names 25 and 30 Hz)
    trans_noise_frac: float  # white noise on each relative translation: std per axis / |dp|
    trans_noise_floor_m: float  # absolute std per axis and frame (jitter of a still camera)
    rot_noise_rad: float  # white noise on each relative rotation: std per axis and frame
    rot_noise_frac: float  # additional rotation noise: std per axis / |dtheta|
    scene_depth_m: float  # typical distance to the mucosa: converts rotation to image travel
    trans_bias_init: float  # initial translation bias, std per axis (m of error per m of travel)
    trans_bias_walk_per_sqrt_m: float  # bias random walk: std grows by this per sqrt(m) travel
    rot_bias_init_rad_per_m: float  # initial rotation bias, std per axis (rad per m of travel)
    rot_bias_walk_rad_per_m_sqrt_m: float  # its random walk per sqrt(m) of image travel
    scale: float  # metric scale of EVO translations (shape-from-shading depth error)
    loss_rate_per_min: float  # tracking-loss events per minute for a still camera, texture 1
    loss_speed_ref_rad_s: float  # the loss hazard grows as (1 + |omega| / ref) (motion blur)
    loss_duration_median_s: float  # tracking-loss durations are log-normal with this median
    loss_duration_sigma: float  # ... and this shape (std of the log)
    loss_duration_max_s: float  # ... truncated here
    loss_free_start_s: float  # no random loss this soon after the first frame (initialisation)
    reloc_trans_m: float  # relocalization jump: std per axis of the translation error
    reloc_rot_rad: float  # relocalization jump: std per axis of the rotation error
    outlier_prob: float  # probability that one valid frame's pose is an outlier
    outlier_trans_m: float  # outlier: std per axis of its translation error
    outlier_rot_rad: float  # outlier: std per axis of its rotation error
    # ---- beyond the benchmark: every one off by default (and then left out of the
    # ---- configuration hash), so the benchmark's cameras and data stay as they were; the
    # ---- realistic preset (fusionlab.sim.realism) switches them on
    #: the per-frame noise is Student-t with these degrees of freedom (0: Gaussian)
    noise_dof: float = _field(default=0.0, metadata=OMIT_DEFAULT)
    #: correlation time of the per-frame noise, AR(1) (0: white)
    noise_corr_s: float = _field(default=0.0, metadata=OMIT_DEFAULT)
    #: log-scale random walk: std per sqrt(m) of image travel (0: a constant scale)
    scale_walk_per_sqrt_m: float = _field(default=0.0, metadata=OMIT_DEFAULT)
    #: probability that a tracking loss ends in a new map rather than a relocalization
    map_restart_prob: float = _field(default=0.0, metadata=OMIT_DEFAULT)
    #: a new map's scale: ``scale * exp(N(0, this))``
    map_scale_log_std: float = _field(default=0.0, metadata=OMIT_DEFAULT)

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("camera name must not be empty")
        positive = (
            "rate_hz",
            "scale",
            "loss_speed_ref_rad_s",
            "loss_duration_median_s",
            "loss_duration_max_s",
        )
        for field in positive:
            v = getattr(self, field)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"camera '{self.name}': {field} must be > 0, got {v}")
        non_negative = (
            "trans_noise_frac",
            "trans_noise_floor_m",
            "rot_noise_rad",
            "rot_noise_frac",
            "scene_depth_m",
            "trans_bias_init",
            "trans_bias_walk_per_sqrt_m",
            "rot_bias_init_rad_per_m",
            "rot_bias_walk_rad_per_m_sqrt_m",
            "loss_rate_per_min",
            "loss_duration_sigma",
            "loss_free_start_s",
            "reloc_trans_m",
            "reloc_rot_rad",
            "outlier_trans_m",
            "outlier_rot_rad",
            "noise_corr_s",
            "scale_walk_per_sqrt_m",
            "map_scale_log_std",
        )
        for field in non_negative:
            v = getattr(self, field)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"camera '{self.name}': {field} must be >= 0, got {v}")
        if not 0.0 <= self.outlier_prob < 1.0:
            raise ValueError(
                f"camera '{self.name}': outlier_prob must be in [0, 1), got {self.outlier_prob}"
            )
        if not (self.noise_dof == 0.0 or (math.isfinite(self.noise_dof) and self.noise_dof > 2)):
            raise ValueError(f"camera '{self.name}': noise_dof must be 0 (Gaussian) or > 2 "
                             f"(finite variance), got {self.noise_dof}")
        if not 0.0 <= self.map_restart_prob <= 1.0:
            raise ValueError(f"camera '{self.name}': map_restart_prob must be in [0, 1], got "
                             f"{self.map_restart_prob}")


_DEG = math.pi / 180.0

# Four commercial endoscopic cameras (the paper: "four different commercial endoscopic cameras";
# 25 Hz and 30 Hz both named). Their makes are not given, so the profiles are assumptions, ranked
# by image quality. Magnitudes are set so that EVO alone drifts by several mm and several degrees
# over a 100-120 s recording (the paper's Fig. 7 shows EVO drifting with path length), clearly
# worse than fusion. Measured mean end-of-recording error over 100 s, 10 seeds (mm / deg):
#            SLOW        SCAN        FAST
#   cam1   2.5 / 1.9   3.7 / 3.4   7.7 / 5.4
#   cam2   4.7 / 3.5   5.9 / 5.8  14.3 / 10.4
#   cam3   2.8 / 1.5   5.7 / 3.8  13.9 / 7.6
#   cam4   3.6 / 5.6   8.1 / 7.3  19.6 / 11.6
CAMERAS: tuple[CameraProfile, ...] = (
    CameraProfile(
        name="cam1-25hz-hd",  # high-definition capsule camera: the best EVO of the four
        rate_hz=25.0,  # the paper's camera rate
        trans_noise_frac=0.03,  # 3 % of each step: dense alignment on a well-lit image
        trans_noise_floor_m=4e-6,  # 4 um per frame when still
        rot_noise_rad=0.010 * _DEG,  # 0.01 deg per frame
        rot_noise_frac=0.01,  # 1 % of each rotation step
        scene_depth_m=0.03,  # mucosa ~20-40 mm away in an insufflated stomach
        trans_bias_init=0.002,  # 0.2 % of image travel: a well-tracked monocular VO
        trans_bias_walk_per_sqrt_m=0.003,  # the bias wanders as the mucosa's texture changes
        rot_bias_init_rad_per_m=1.0 * _DEG,  # 1 deg per m of image travel
        rot_bias_walk_rad_per_m_sqrt_m=1.5 * _DEG,  # wandering rotational drift
        scale=0.96,  # shape-from-shading depth 4 % short (assumed: metric SfS is good to ~10 %)
        loss_rate_per_min=0.4,  # rare losses on a good image
        loss_speed_ref_rad_s=60 * _DEG,  # at 60 deg/s the loss hazard doubles (blur)
        loss_duration_median_s=0.6,  # relocalization usually within a second
        loss_duration_sigma=0.6,  # durations spread 0.3-1.8 s (one sigma: x0.55 .. x1.8)
        loss_duration_max_s=5.0,  # a loss never lasts longer in the recordings we model
        loss_free_start_s=5.0,  # EVO initialises on the first frames
        reloc_trans_m=0.0006,  # relocalization lands within ~0.6 mm per axis
        reloc_rot_rad=0.8 * _DEG,  # and within ~1 deg
        outlier_prob=0.001,  # one frame in a thousand is a wrong match
        outlier_trans_m=0.002,  # a wrong match is off by mm
        outlier_rot_rad=2.0 * _DEG,  # and by degrees
    ),
    CameraProfile(
        name="cam2-25hz-lowcost",  # cheaper sensor, more noise, more losses
        rate_hz=25.0,  # the paper's camera rate
        trans_noise_frac=0.05,  # noisier images -> noisier alignment
        trans_noise_floor_m=8e-6,  # 8 um per frame when still
        rot_noise_rad=0.020 * _DEG,  # 0.02 deg per frame
        rot_noise_frac=0.02,  # 2 % of each rotation step
        scene_depth_m=0.03,  # same stomachs
        trans_bias_init=0.0035,  # 0.35 % of image travel
        trans_bias_walk_per_sqrt_m=0.005,  # wanders more
        rot_bias_init_rad_per_m=1.8 * _DEG,  # 1.8 deg per m
        rot_bias_walk_rad_per_m_sqrt_m=2.5 * _DEG,  # wanders more
        scale=1.07,  # depth 7 % long (poor illumination model)
        loss_rate_per_min=1.2,  # loses track about once a minute
        loss_speed_ref_rad_s=40 * _DEG,  # more motion blur (longer exposure)
        loss_duration_median_s=0.9,  # slower to relocalize
        loss_duration_sigma=0.7,  # wider spread
        loss_duration_max_s=5.0,  # cap
        loss_free_start_s=5.0,  # initialisation
        reloc_trans_m=0.0010,  # relocalization within ~1 mm per axis
        reloc_rot_rad=1.5 * _DEG,  # and ~1.5 deg
        outlier_prob=0.003,  # more wrong matches
        outlier_trans_m=0.003,  # mm-level
        outlier_rot_rad=3.0 * _DEG,  # degree-level
    ),
    CameraProfile(
        name="cam3-30hz-standard",  # standard-definition capsule camera at 30 Hz
        rate_hz=30.0,  # the paper's other camera rate
        trans_noise_frac=0.04,  # between cam1 and cam2
        trans_noise_floor_m=5e-6,  # 5 um per frame when still
        rot_noise_rad=0.012 * _DEG,  # per frame (more frames per second than the 25 Hz ones)
        rot_noise_frac=0.015,  # 1.5 % of each rotation step
        scene_depth_m=0.03,  # same stomachs
        trans_bias_init=0.0025,  # 0.25 % of image travel
        trans_bias_walk_per_sqrt_m=0.004,  # moderate wander
        rot_bias_init_rad_per_m=1.2 * _DEG,  # 1.2 deg per m
        rot_bias_walk_rad_per_m_sqrt_m=2.0 * _DEG,  # moderate wander
        scale=0.94,  # depth 6 % short
        loss_rate_per_min=0.7,  # occasional losses
        loss_speed_ref_rad_s=70 * _DEG,  # short exposure at 30 Hz: less blur
        loss_duration_median_s=0.5,  # quick recovery
        loss_duration_sigma=0.6,  # spread
        loss_duration_max_s=5.0,  # cap
        loss_free_start_s=5.0,  # initialisation
        reloc_trans_m=0.0008,  # ~0.8 mm per axis
        reloc_rot_rad=1.0 * _DEG,  # ~1 deg
        outlier_prob=0.002,  # occasional wrong matches
        outlier_trans_m=0.002,  # mm-level
        outlier_rot_rad=2.0 * _DEG,  # degree-level
    ),
    CameraProfile(
        name="cam4-30hz-miniature",  # miniature low-resolution sensor: narrow view, most drift
        rate_hz=30.0,  # the paper's other camera rate
        trans_noise_frac=0.06,  # few pixels -> coarse flow
        trans_noise_floor_m=10e-6,  # 10 um per frame when still
        rot_noise_rad=0.025 * _DEG,  # per frame
        rot_noise_frac=0.025,  # 2.5 % of each rotation step
        scene_depth_m=0.03,  # same stomachs
        trans_bias_init=0.004,  # 0.4 % of image travel
        trans_bias_walk_per_sqrt_m=0.006,  # wanders most
        rot_bias_init_rad_per_m=2.0 * _DEG,  # 2 deg per m
        rot_bias_walk_rad_per_m_sqrt_m=3.0 * _DEG,  # wanders most
        scale=1.09,  # depth 9 % long
        loss_rate_per_min=1.5,  # loses track most often
        loss_speed_ref_rad_s=50 * _DEG,  # narrow field of view: fast rotations lose it
        loss_duration_median_s=1.0,  # slow recovery
        loss_duration_sigma=0.7,  # wide spread
        loss_duration_max_s=5.0,  # cap
        loss_free_start_s=5.0,  # initialisation
        reloc_trans_m=0.0012,  # ~1.2 mm per axis
        reloc_rot_rad=2.0 * _DEG,  # ~2 deg
        outlier_prob=0.004,  # most wrong matches
        outlier_trans_m=0.003,  # mm-level
        outlier_rot_rad=3.0 * _DEG,  # degree-level
    ),
)


@dataclass(frozen=True, eq=False)
class EvoSimResult:
    """EVO output at the camera frames: pose of C in V; NaN where tracking was lost."""

    t_s: np.ndarray  # (N,) frame times, camera clock
    positions_V: np.ndarray  # (N, 3) p_VC in metres, EVO scale; NaN where not valid
    quats_V: np.ndarray  # (N, 4) R_VC as [x, y, z, w]; NaN where not valid
    valid: np.ndarray  # (N,) bool: False during tracking losses
    loss_segments: list[tuple[int, int]]  # half-open frame ranges [start, stop) of lost tracking
    outliers: np.ndarray  # (N,) bool: valid frames whose pose is an outlier (truth, diagnostics)
    map_index: np.ndarray | None = None  # (N,) int: which EVO map (0 first) each frame belongs to
    scale: np.ndarray | None = None  # (N,) the true EVO scale at each frame (truth, diagnostics)

    def rotations_V(self) -> Rotation:
        """R_VC of the valid frames only (a Rotation cannot hold NaN)."""
        return Rotation.from_quat(self.quats_V[self.valid])


def frame_times(rate_hz: float, n_frames: int) -> np.ndarray:
    """Camera frame times k / rate_hz, k = 0 .. n_frames - 1 (camera clock), (n_frames,)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames}")
    return np.arange(int(n_frames), dtype=np.float64) / rate_hz


def _loss_mask_forced(t: np.ndarray, force_loss: list[tuple[float, float]] | None) -> np.ndarray:
    mask = np.zeros(t.size, dtype=bool)
    for rng_ in force_loss or []:
        try:
            t_a, t_b = (float(x) for x in rng_)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"force_loss entries must be (t_start, t_end), got {rng_!r}") from exc
        if not (math.isfinite(t_a) and math.isfinite(t_b) and t_a < t_b):
            raise ValueError(f"force_loss range must have t_start < t_end, got {rng_!r}")
        mask |= (t >= t_a) & (t < t_b)  # frames in [t_start, t_end) are lost
    if mask[0]:
        raise ValueError(
            f"force_loss covers the first frame (t = {t[0]} s): EVO's first frame defines V and "
            "is always valid"
        )
    return mask


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _segments(invalid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges of the runs of True in ``invalid``."""
    d = np.diff(np.concatenate([[0], invalid.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


@dataclass(frozen=True, eq=False)
class EvoStepModel:
    """What EVO's error does on each frame-to-frame step, from the true motion alone (no random
    draw): the model :func:`simulate_evo` draws from, and what the Cramér-Rao bound of a
    recording (``evaluation/bound.py``) takes as EVO's noise.

    Step ``k`` goes from frame ``k`` to ``k + 1`` (``m = N - 1`` steps). Measured (while tracked),
    in the camera frame of the step's first frame::

        dp_meas = s dp + l_k b_t,k + trans_noise_k xi,     R_meas = R_rel Exp(l_k b_r,k +
        rot_noise_k xi'),

    ``xi``, ``xi'`` standard normal per axis, ``l_k`` the image travel, and the biases ``b`` random
    walks in the travel: ``b_k = b_{k-1} + w_k``, ``w_k ~ N(0, walk_std_k^2)`` per axis, from
    ``b ~ N(0, init_std^2)`` before the first step (:meth:`bias_std`, :meth:`bias_walk_std`).
    """

    profile: CameraProfile
    R_rel: Rotation  #: (m) true relative rotations R_{C_k C_k+1}
    dp_rel: np.ndarray  #: (m, 3) true relative translations in C_k (m)
    step_m: np.ndarray  #: (m,) |dp|
    step_rad: np.ndarray  #: (m,) |dtheta|
    travel_m: np.ndarray  #: (m,) image travel |dp| + scene depth |dtheta|
    texture: float | np.ndarray  #: the stomach's texture, times the step factors if any
    bias_texture: float  #: the stomach's texture alone (what multiplies the biases)
    trans_noise: np.ndarray  #: (m,) white translation noise, std per axis (EVO units)
    rot_noise: np.ndarray  #: (m,) white rotation noise, std per axis (rad)

    def bias_walk_std(self) -> tuple[np.ndarray, np.ndarray]:
        """(m,) std per axis of each step's bias increment ``w_k``: translation (m of error
        per m of travel), rotation (rad per m)."""
        pr, root = self.profile, np.sqrt(self.travel_m)
        return (self.bias_texture * pr.trans_bias_walk_per_sqrt_m * root,
                self.bias_texture * pr.rot_bias_walk_rad_per_m_sqrt_m * root)

    def bias_std(self) -> tuple[np.ndarray, np.ndarray]:
        """(m,) std per axis of the bias at each step (its prior there: the initial spread and
        the walk up to and including the step), translation and rotation."""
        pr, cum = self.profile, np.cumsum(self.travel_m)
        tex = self.bias_texture
        return (tex * np.sqrt(pr.trans_bias_init**2 + pr.trans_bias_walk_per_sqrt_m**2 * cum),
                tex * np.sqrt(pr.rot_bias_init_rad_per_m**2
                              + pr.rot_bias_walk_rad_per_m_sqrt_m**2 * cum))


def evo_step_model(p_WC: np.ndarray, R_WC: Rotation, profile: CameraProfile, texture: float,
                   step_factor: np.ndarray | None = None) -> EvoStepModel:
    """:class:`EvoStepModel` of a camera moving along ``p_WC`` (N, 3), ``R_WC`` (N rotations, N
    >= 2), with the stomach's ``texture`` and the optional per-step ``step_factor`` (N - 1,) of
    :func:`simulate_evo`."""
    pr = profile
    R_prev_inv = R_WC[:-1].inv()
    R_rel = R_prev_inv * R_WC[1:]
    dp_rel = R_prev_inv.apply(np.diff(p_WC, axis=0))
    step_m = np.linalg.norm(dp_rel, axis=1)  # |dp|
    step_rad = np.linalg.norm(R_rel.as_rotvec(), axis=1)  # |dtheta|
    travel_m = step_m + pr.scene_depth_m * step_rad  # image travel of each step
    tex = texture if step_factor is None else texture * step_factor
    return EvoStepModel(
        profile=pr, R_rel=R_rel, dp_rel=dp_rel, step_m=step_m, step_rad=step_rad,
        travel_m=travel_m, texture=tex, bias_texture=float(texture),
        trans_noise=tex * (pr.trans_noise_frac * step_m + pr.trans_noise_floor_m),
        rot_noise=tex * (pr.rot_noise_rad + pr.rot_noise_frac * step_rad))


def simulate_evo(
    t_frames: np.ndarray,
    T_WC_positions: np.ndarray,
    T_WC_rotations: Rotation,
    profile: CameraProfile,
    texture: float,
    rng: np.random.Generator,
    force_loss: list[tuple[float, float]] | None = None,
    step_factor: np.ndarray | None = None,
) -> EvoSimResult:
    """Simulate EVO's output for a camera moving along ``T_WC`` at the frame times.

    Parameters
    ----------
    t_frames:
        (N,) strictly increasing frame times, camera clock, seconds.
    T_WC_positions, T_WC_rotations:
        True camera poses in W at those frames: (N, 3) positions and N rotations ``R_WC``.
    profile:
        The camera's error profile (e.g. one of :data:`CAMERAS`).
    texture:
        The stomach's texture factor: multiplies noise and bias stds and the loss rate.
    rng:
        The only source of randomness. All random numbers are drawn up front in a fixed order, so
        a profile with some effect switched off keeps the others' realisations.
    force_loss:
        Extra tracking losses as time ranges ``[t_start, t_end)`` (fault injection); may not
        cover the first frame.
    step_factor:
        (N - 1,) factors of each step's white noise and loss hazard on top of ``texture``: the
        texture-poor stretches of a recording (:mod:`fusionlab.sim.conditions`); None: 1.

    With ``profile.map_restart_prob`` > 0 a loss may end in a *new map* instead of a
    relocalization: its frame V is the camera at the map's first frame, whose pose is then
    exactly the identity, and its scale is drawn anew (docs/conventions.md, "EVO maps").
    """
    t = np.array(t_frames, dtype=np.float64).reshape(-1)  # a copy: the result owns it
    p_WC = np.asarray(T_WC_positions, dtype=np.float64)
    n = t.size
    if n < 1:
        raise ValueError("t_frames must hold at least one frame")
    if p_WC.shape != (n, 3):
        raise ValueError(f"T_WC_positions must have shape ({n}, 3), got {p_WC.shape}")
    if not isinstance(T_WC_rotations, Rotation) or T_WC_rotations.single:
        raise ValueError("T_WC_rotations must be a Rotation holding one rotation per frame")
    if len(T_WC_rotations) != n:
        raise ValueError(f"T_WC_rotations holds {len(T_WC_rotations)} rotations, expected {n}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p_WC))):
        raise ValueError("t_frames and T_WC_positions must be finite")
    if n > 1 and np.any(np.diff(t) <= 0.0):
        bad = int(np.argmax(np.diff(t) <= 0.0)) + 1
        raise ValueError(f"t_frames must increase strictly; index {bad} does not")
    if not isinstance(profile, CameraProfile):
        raise ValueError(f"profile must be a CameraProfile, got {type(profile).__name__}")
    if not (math.isfinite(texture) and texture > 0.0):
        raise ValueError(f"texture must be > 0, got {texture}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    forced = _loss_mask_forced(t, force_loss)
    pr = profile
    m = n - 1  # number of frame-to-frame steps
    if step_factor is not None:
        step_factor = np.asarray(step_factor, dtype=np.float64).reshape(-1)
        if step_factor.shape != (m,) or not np.all(np.isfinite(step_factor)) or np.any(
                step_factor < 0.0):
            raise ValueError(f"step_factor must hold {m} finite factors >= 0")

    # ---- random numbers, all drawn here, in a fixed order --------------------------------
    xi_t = rng.standard_normal((m, 3))  # white translation noise
    xi_r = rng.standard_normal((m, 3))  # white rotation noise
    xi_b0 = rng.standard_normal((2, 3))  # initial biases (translation, rotation)
    xi_bw = rng.standard_normal((m, 2, 3))  # bias random-walk increments
    u_loss = rng.uniform(size=n)  # loss onsets
    z_loss = rng.standard_normal(n)  # loss durations (log-normal)
    xi_jump = rng.standard_normal((n, 6))  # relocalization jumps
    u_out = rng.uniform(size=n)  # outlier frames
    xi_out = rng.standard_normal((n, 6))  # outlier errors
    # beyond the benchmark (drawn after the benchmark's numbers, which they leave as they were)
    u_tail = rng.uniform(size=(m, 2))  # Student-t mixing of the noise (translation, rotation)
    xi_scale = rng.standard_normal(m)  # log-scale random walk
    u_restart = rng.uniform(size=n)  # new map after a loss
    xi_map = rng.standard_normal(n)  # a new map's scale

    # ---- true relative motion T_{C_{k-1} C_k} ---------------------------------------------
    R_WC = T_WC_rotations
    if m == 0:  # a single frame: the identity pose, nothing else to simulate
        return EvoSimResult(
            t_s=_frozen(t),
            positions_V=_frozen(np.zeros((1, 3))),
            quats_V=_frozen(np.array([[0.0, 0.0, 0.0, 1.0]])),
            valid=_frozen(np.ones(1, dtype=bool)),
            loss_segments=[],
            outliers=_frozen(np.zeros(1, dtype=bool)),
            map_index=_frozen(np.zeros(1, dtype=np.int64)),
            scale=_frozen(np.array([pr.scale])),
        )
    steps = evo_step_model(p_WC, R_WC, pr, texture, step_factor)
    R_rel, dp_rel = steps.R_rel, steps.dp_rel
    step_rad, travel_m = steps.step_rad, steps.travel_m

    # ---- wandering biases: b_k = b_0 + sum_j sigma_w sqrt(l_j) xi_j ------------------------
    walk = xi_bw * np.sqrt(travel_m)[:, None, None]
    b_t = texture * (
        pr.trans_bias_init * xi_b0[0] + pr.trans_bias_walk_per_sqrt_m * np.cumsum(walk[:, 0], 0)
    )
    b_r = texture * (
        pr.rot_bias_init_rad_per_m * xi_b0[1]
        + pr.rot_bias_walk_rad_per_m_sqrt_m * np.cumsum(walk[:, 1], 0)
    )

    # ---- the per-frame noise: Gaussian and white, or heavy-tailed and correlated -----------
    # (correlated first, then heavy-tailed: each step's error keeps the t-distribution's tails;
    # the other way round the correlation would average them away)
    if pr.noise_corr_s > 0.0:
        xi_t, xi_r = _ar1(xi_t, t, pr.noise_corr_s), _ar1(xi_r, t, pr.noise_corr_s)
    if pr.noise_dof > 0.0:
        xi_t, xi_r = _student_t(xi_t, u_tail[:, 0], pr.noise_dof), \
            _student_t(xi_r, u_tail[:, 1], pr.noise_dof)
    tex = steps.texture

    # ---- tracking losses ------------------------------------------------------------------
    invalid = forced.copy()
    if pr.loss_rate_per_min > 0.0:
        dt = np.diff(t)
        omega = step_rad / dt
        # hazard: lambda = rate texture (1 + |omega| / omega_ref); P(onset in dt) = 1 - e^{-l dt}
        lam = pr.loss_rate_per_min / 60.0 * tex * (1.0 + omega / pr.loss_speed_ref_rad_s)
        p_onset = -np.expm1(-lam * dt)
        dur = np.minimum(
            pr.loss_duration_median_s * np.exp(pr.loss_duration_sigma * z_loss),
            pr.loss_duration_max_s,
        )
        k = 1
        while k < n:
            if t[k] - t[0] >= pr.loss_free_start_s and u_loss[k] < p_onset[k - 1]:
                stop = max(int(np.searchsorted(t, t[k] + dur[k], side="left")), k + 1)
                invalid[k:stop] = True
                k = stop + 1  # the relocalized frame is tracked before another loss may start
            else:
                k += 1
    valid = ~invalid

    # ---- maps: after a loss EVO relocalizes in its map, or starts a new one ----------------
    reloc = np.zeros(n, dtype=bool)
    reloc[1:] = valid[1:] & ~valid[:-1]  # first tracked frame after a loss
    restart = reloc & (u_restart < pr.map_restart_prob)
    map_index = np.cumsum(restart)
    # the scale of each frame: the map's own (the first map's is the camera's), then a
    # log-scale random walk with the image travel, restarted with every map
    if pr.map_scale_log_std > 0.0 or pr.scale_walk_per_sqrt_m > 0.0:
        log_s = np.zeros(n)
        log_s[1:] = np.cumsum(pr.scale_walk_per_sqrt_m * np.sqrt(travel_m) * xi_scale)
        starts = np.flatnonzero(restart)
        base = np.r_[0.0, pr.map_scale_log_std * xi_map[starts]]  # log of scale / camera's
        first = np.r_[0, starts]  # first frame of each map
        log_s = log_s - log_s[first][map_index] + base[map_index]
        scale_f = pr.scale * np.exp(log_s)
        scale_step: float | np.ndarray = scale_f[1:, None]  # the scale a step is measured in
    else:
        scale_f = np.full(n, pr.scale)
        scale_step = pr.scale

    # ---- measured relative motion ---------------------------------------------------------
    # dp_meas = s dp + l b_t + texture (frac |dp| + floor) xi
    sig_t = steps.trans_noise
    dp_meas = scale_step * dp_rel + travel_m[:, None] * b_t + sig_t[:, None] * xi_t
    # R_meas = R_rel Exp(e), e = l b_r + texture (sigma + frac |dtheta|) xi
    sig_r = steps.rot_noise
    e_r = travel_m[:, None] * b_r + sig_r[:, None] * xi_r
    R_meas = R_rel * Rotation.from_rotvec(e_r)

    # ---- integrate: T_VC_k = T_VC_{k-1} (+) measured relative motion ----------------------
    Rm = R_meas.as_matrix()
    jump_R = Rotation.from_rotvec(texture * pr.reloc_rot_rad * xi_jump[:, 3:]).as_matrix()
    pos = np.full((n, 3), np.nan)
    mats = np.full((n, 3, 3), np.nan)
    R_cur, p_cur = np.eye(3), np.zeros(3)  # V = C_0: the first pose is the identity
    pos[0], mats[0] = p_cur, R_cur
    last = 0  # index of the last valid frame
    for k in range(1, n):
        if not valid[k]:
            continue
        if restart[k]:  # a new map: its frame V is the camera here, the pose the identity
            R_cur, p_cur = np.eye(3), np.zeros(3)
            pos[k], mats[k] = p_cur, R_cur
            last = k
            continue
        if last == k - 1:  # tracked: compose this frame's measured step
            dR, dp = Rm[k - 1], dp_meas[k - 1]
        else:  # relocalized after a loss: the true motion over the gap, plus a jump
            R_last_inv = R_WC[last].inv()
            R_gap = (R_last_inv * R_WC[k]).as_matrix()  # R_{C_last C_k}
            p_gap = R_last_inv.apply(p_WC[k] - p_WC[last])  # p_{C_last C_k}
            dR = R_gap @ jump_R[k]
            dp = scale_f[k] * p_gap + texture * pr.reloc_trans_m * xi_jump[k, :3]
        p_cur = p_cur + R_cur @ dp  # p_VC_k = p_VC_{k-1} + R_VC_{k-1} dp
        R_cur = R_cur @ dR  # R_VC_k = R_VC_{k-1} dR
        pos[k], mats[k] = p_cur, R_cur
        last = k

    quats = np.full((n, 4), np.nan)
    quats[valid] = Rotation.from_matrix(mats[valid]).as_quat()
    quats[restart] = [0.0, 0.0, 0.0, 1.0]  # exactly: a map's origin (docs/conventions.md)

    # ---- single-frame outliers (not propagated) -------------------------------------------
    outliers = valid & (u_out < pr.outlier_prob) & ~restart  # a map's origin is exact
    outliers[0] = False  # the first frame defines V
    if np.any(outliers):
        idx = np.flatnonzero(outliers)
        pos[idx] += pr.outlier_trans_m * xi_out[idx, :3]
        spike = Rotation.from_rotvec(pr.outlier_rot_rad * xi_out[idx, 3:])
        quats[idx] = (Rotation.from_quat(quats[idx]) * spike).as_quat()

    return EvoSimResult(
        t_s=_frozen(t),
        positions_V=_frozen(pos),
        quats_V=_frozen(quats),
        valid=_frozen(valid),
        loss_segments=_segments(invalid),
        outliers=_frozen(outliers),
        map_index=_frozen(map_index.astype(np.int64)),
        scale=_frozen(scale_f),
    )


def _student_t(xi: np.ndarray, u: np.ndarray, dof: float) -> np.ndarray:
    """Rows of ``xi`` (standard normal) made multivariate Student-t with ``dof`` degrees of
    freedom and unit variance per axis: ``xi sqrt((dof - 2) / w)``, ``w ~ chi2(dof)`` from the
    uniforms ``u`` (one per row)."""
    from scipy.stats import chi2

    w = chi2.ppf(np.clip(u, 1e-300, 1.0 - 1e-16), dof)
    return xi * np.sqrt((dof - 2.0) / w)[:, None]


def _ar1(xi: np.ndarray, t: np.ndarray, tau_s: float) -> np.ndarray:
    """Rows of unit-variance white noise made stationary AR(1) with correlation time ``tau_s``:
    ``e_k = phi e_{k-1} + sqrt(1 - phi^2) xi_k``, ``phi = exp(-dt / tau)`` at the median frame
    interval (frames are regular), ``e_0 = xi_0``."""
    from scipy.signal import lfilter

    dt = float(np.median(np.diff(t)))
    phi = math.exp(-dt / tau_s)
    c = math.sqrt(1.0 - phi * phi)
    zi = xi[:1] * (1.0 - c)  # lfilter's e_0 = c xi_0 + zi: this makes e_0 = xi_0
    return lfilter([c], [1.0, -phi], xi, axis=0, zi=zi)[0]
