"""GTSAM factor-graph fusion of EVO and 5-DoF magnetic localization (docs/architecture.md,
section 4).

One ``Pose3`` variable ``X(i) = T_WB(i)`` per camera frame. Factors (all built-in C++ factors):

- **EVO**: ``BetweenFactorPose3(X(i-1), X(i), dT_i)`` with ``dT_i = T_VB(i-1)^-1 T_VB(i)`` from
  :func:`baselines.common.prepare`; error ``Log(dT_i^-1 X(i-1)^-1 X(i))``, noise
  ``NoiseModel.evo_rot_rad`` / ``evo_trans_m`` per frame (optionally robust: EVO has outlier
  frames).
- **Bridge** across tracking losses (no usable increment): a weak ``BetweenFactorPose3`` of zero
  motion (or of the last usable increment), sigma ``bridge_speed * dt``, so that no variable is
  ever under-constrained (roll is observed by EVO alone).
- **Magnet position**: ``GPSFactorArm(X(j), p_WM, l_B)``, error ``p_WB + R_WB l_B - p_WM``.
- **Magnet axis**: ``AttitudeFactorPose3(X(j), nRef=m_W, bMeasured=b_B)``, zero when
  ``R_WB b_B = m_W`` (gtsam: ``nRef`` rotated into the body against ``bMeasured``).
- **Prior** on ``X(0)``: tight at ``initial_pose`` (the protocol grants the ground-truth body pose
  at the first test frame), else loose from the first magnetic sample with a free roll.

Time alignment. A magnetic sample at camera time ``t_s`` (via the calibrated clock) lies between
frames ``k-1`` and ``k`` (``beta = (t_s - t_{k-1}) / (t_k - t_{k-1})``). It is attached to a
frame ``j`` with the EVO motion between ``t_j`` and ``t_s`` compensated *in the body frame*:
``T_WB(t_s) = X(j) D`` with ``D = dT_k^beta`` (j = k-1) or ``D = dT_k^-1 dT_k^beta`` (j = k),
interpolated on SO(3) x R^3, so ``p_WM = X(j) (D p_BM)``: a lever arm ``l_B = t_D + R_D p_BM``
and a body axis ``b_B = R_D m_B``. The compensation is exact up to EVO noise and needs no
velocity state. :class:`MagAssociation` picks ``j``: the next frame (causal, default), the nearer
frame, or both with the information split as ``(1 - beta, beta)`` (interpolation).

Robustness (``fusionlab faults``). Every sample is sanity-checked first
(:func:`baselines.common.prepare`, :func:`baselines.common.clean_sample`: non-finite, non-unit,
absurdly far or wrongly sized samples, and bit-identical repeats of the previous sample, are
skipped and counted in ``info['skipped']`` / the stream's ``skipped``). EVO frames pass
:class:`baselines.common.EvoTrack`: an increment beyond the capsule's physical speed (an
unflagged relocalization jump, a one-frame wrong match) is not an EVO factor but a bridge, and a
robust **span** factor of EVO's increment from the last trusted frame ties the frame after a
tracking loss or a wrong match (EVO's noise plus the relocalization error), with no bridge into
it. Magnetic samples pass :class:`baselines.common.MagGuard` (a stuck output against EVO's
motion is dropped; a magnetic clock jump is detected and re-locked online, the samples then
attached to the frames of their corrected times). The stuck samples used before the guard found
the run are taken back: the batch smoother leaves them out with hindsight, iSAM2 removes their
factors at the frame of the detection (``removeFactorIndices``; the poses already output stay).
Magnetic and EVO factors are Huber-robust.
Levenberg-Marquardt starts from a causal complementary estimate (EVO pulled toward the magnetic
samples) instead of EVO dead reckoning, and a consistency check flags frames whose pose the
magnetic samples contradict (invalid, not a confident wrong pose). iSAM2 retries an update that
GTSAM finds indeterminate without that frame's magnetic factors.

Solvers. :class:`GraphBatch` builds the whole graph and runs Levenberg-Marquardt (a smoother).
:class:`GraphISAM2` adds each frame's factors as the frame arrives (a sample is released at the
first frame at or after it) and records the newest pose right after each update: causal, earlier
outputs are never revised. Both build the same graph, but for the smoother's tighter bridge
across tracking losses (:attr:`GraphConfig.smoother_bridge_speed_m_s`) and its hindsight on
stuck magnetic samples; with the same bridge they agree at the last frame.

Speed (this 2-core machine, 3000 frames, ~14 800 factors): batch 0.3-0.5 s per recording (LM
4-6 iterations with fitted noise); iSAM2 0.24 ms per frame on average, 99th percentile 0.8 ms
(CPU time; wall-clock percentiles grow with the machine's load). See :func:`bench_graph`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Estimate, Measurement, StreamingFuser, sample_time
from fusionlab.geometry import Pose, angle_between, axis_to_rotation, interpolate_poses
from fusionlab.lie import rotation_about
from fusionlab.options import config_from
from fusionlab.types import Recording, Trajectory

from .calibration import clock_for
from .calibration.types import Calibration, ClockModel, NoiseModel
from .common import (
    MAX_RATE_RAD_S,
    MAX_SPEED_M_S,
    CalibratedFuser,
    EvoTrack,
    GuardConfig,
    MagGuard,
    Prepared,
    RepeatFilter,
    clean_sample,
    prepare,
    recording_measurements,
    screened_mag,
)

__all__ = [
    "RobustKernel",
    "MagAssociation",
    "LossBridge",
    "GraphConfig",
    "GraphInputs",
    "graph_inputs",
    "associate_magnetic",
    "GraphBatch",
    "GraphISAM2",
    "GraphISAM2Stream",
    "recording_measurements",
    "oracle_noise",
    "bench_graph",
]


# --- options ----------------------------------------------------------------------------------
class RobustKernel(Enum):
    """M-estimator wrapped around the magnetic (and optionally EVO) noise models."""

    NONE = "none"
    HUBER = "huber"  #: quadratic within k sigma, linear outside (convex; default k = 1.345)
    CAUCHY = "cauchy"  #: redescending-ish, rho = k^2/2 log(1 + (r/k)^2)
    TUKEY = "tukey"  #: redescending, zero weight beyond k sigma (needs a good initial guess)


class MagAssociation(Enum):
    """Which frame a magnetic sample between frames k-1 and k is attached to."""

    NEXT_FRAME = "next-frame"  #: frame k (the first frame at or after it): causal
    NEAREST = "nearest"  #: the nearer of k-1 and k (at most half a frame ahead of the output)
    INTERPOLATE = "interpolate"  #: both, information split (1 - beta, beta)


class LossBridge(Enum):
    """What ties two consecutive poses when EVO gives no usable increment (tracking loss)."""

    ZERO_MOTION = "zero-motion"  #: weak between factor of the identity (random walk)
    LAST_INCREMENT = "last-increment"  #: weak between factor of the last usable increment


@dataclass(frozen=True)
class GraphConfig:
    """Options of the factor-graph fusers (sigmas come from the calibration's NoiseModel).

    Attributes
    ----------
    robust:
        M-estimator on the magnetic factors (and on EVO when ``robust_evo``).
    robust_k:
        Its threshold in sigma units (Huber 1.345: 95 % efficiency on Gaussian data).
    robust_evo:
        Also make the EVO between factors robust (EVO has occasional outlier frames).
    evo_sigma_scale, mag_pos_sigma_scale, mag_axis_sigma_scale:
        Multipliers on the NoiseModel's sigmas (EVO per frame; magnetic per sample). Magnetic
        errors are mostly systematic (sensor gains and placement, coil residual), correlated
        over many consecutive samples, so the per-sample residual sigma overstates their
        information: x2 (tuned on windows of the smoke preset's training frames; 2-3 are
        equally good, 1 is 5-10 % worse).
    use_mag_position, use_mag_axis:
        Which magnetic factors to add (GPSFactorArm, AttitudeFactorPose3).
    association:
        How magnetic samples are attached to frames (:class:`MagAssociation`).
    max_lead_s:
        Samples up to this long before the first frame are attached to it (uncompensated);
        earlier ones, and samples after the last frame, are dropped.
    bridge, bridge_speed_m_s, bridge_rate_rad_s:
        The factor across tracking losses and its sigmas per second (sigma = rate * dt).
    smoother_bridge_speed_m_s:
        The batch smoother's ``bridge_speed_m_s`` (None: the same). A smoother has the samples
        on both sides of every pose and gains from a tighter random walk across a loss (the
        magnetic samples' errors are correlated over ~0.3 s, so more of their scatter is
        noise than the per-sample sigma says), where the causal solver's newest pose would
        lag behind a moving capsule. 10 mm/s, chosen on the benchmark's *training* parts
        with a 30 s EVO loss injected (graph-batch translation RMSE 1.81 mm at 20 mm/s, 1.63
        at 10, 1.25 vs 1.33 at 7.5 on half of them; clean 0.914 -> 0.883 mm); iSAM2 on the
        same parts gets worse with it (1.48 -> 1.68 mm), so it keeps ``bridge_speed_m_s``.
    prior_trans_m, prior_rot_rad:
        Sigma of the prior at a given ``initial_pose`` (ground truth: tight).
    free_prior_trans_m, free_prior_tilt_rad, free_prior_roll_rad:
        Sigma of the prior from the first magnetic sample when no initial pose is given. Roll
        about the magnet axis is then unobservable (only EVO's increments carry it) and stays
        near the prior's zero roll whatever its sigma; 0.5 rad, not pi, because iSAM2's
        Cholesky rejects as indeterminate an information ratio of ~1e11 between EVO's
        translation (7 um per frame) and a pi-sigma roll.
    lm_max_iterations, lm_relative_tol:
        Levenberg-Marquardt stopping rules (batch). With fitted noise LM converges in 3-6
        iterations; with the generic noise of the uncalibrated mode the robust kernel's
        reweighting gives a long, flat tail (30+ iterations at 1e-6): 1e-4 stops it after
        8-20 with the same RMSE (within 0.1 %).
    isam2_relinearize_rot_rad, isam2_relinearize_trans_m, isam2_relinearize_skip:
        iSAM2 relinearization: every ``skip`` updates, a pose whose delta exceeds either
        threshold (rotation, translation part of the Pose3 tangent) is relinearized. One
        threshold for both (gtsam's scalar form) would mix radians and metres: 0.01 never
        relinearizes a sub-centimetre correction, and robust reweighting then stalls. The
        defaults (0.01 rad, 1 mm, every update) cost 0.24 ms per frame over 3000 frames; 1e-3 /
        1e-4 cost ~10x more for < 3 % lower causal RMSE (the tests use 1e-4 / 1e-5 to check
        that iSAM2 reaches the batch optimum).
    isam2_partial_relinearization_check:
        Check the thresholds only in the cliques the new factors touch (gtsam's
        ``enablePartialRelinearizationCheck``): old poses that drift past a threshold are not
        relinearized until new factors reach them. 3-6x faster on average and a 5-20x lower
        99th percentile on the benchmark, with the same RMSE (measured within 1 %).
    isam2_smoothed_updates:
        Extra iSAM2 updates after the last frame for ``info['smoothed']`` (not causal output);
        0 disables the smoothed trajectory.
    evo_max_speed_m_s, evo_max_rate_rad_s:
        An EVO increment faster than this (0.1 m/s, 90 deg/s: about 3x the fastest capsule
        motion in the ground truth) is an unflagged relocalization jump: treated as a tracking
        break (a bridge factor instead of the increment).
    span_losses, max_span_s, reloc_rot_sigma_rad, reloc_trans_sigma_m:
        Across a tracking loss of at most ``max_span_s``, a robust between factor of EVO's
        increment from the last tracked frame before the loss to the first one after it, with
        EVO's noise plus its relocalization error (2 deg, 1.5 mm per axis, as the filters'),
        unless that increment is itself a jump; across a dropout of one or two frames whose
        increment continues the motion (:func:`baselines.common.gap_continuous`) EVO's noise
        alone. The span alone ties the loss's last frame (no bridge factor into it: the
        bridges' free roll would leak into it).
    mag_guard:
        Screen the magnetic samples with :class:`baselines.common.MagGuard` (a stuck output
        against EVO's motion; magnetic clock jumps re-locked online, the samples then attached
        to the frames of their corrected times).
    causal_init, init_gain_tracked, init_gain_lost:
        Start Levenberg-Marquardt (batch) from a causal complementary estimate: EVO increments
        (or the span across a loss), each frame pulled toward its magnetic samples by a gain
        (0.05 while EVO tracks, 0.5 across a loss, in position and tilt), instead of EVO dead
        reckoning alone, whose zero-motion guess across a long loss can fall into a wrong basin
        (e.g. the magnet axis flipped).
    consistency_check, consistency_axis_rad, consistency_pos_sigmas, consistency_window_s:
        A frame is reported invalid when most (at least 3, more than half) of the magnetic
        samples of the trailing ``consistency_window_s`` disagree with the solution by more
        than ``consistency_axis_rad`` in axis or ``consistency_pos_sigmas`` magnetic sigmas in
        position and EVO does not support the frame (a tracking loss), or when they disagree
        over three such windows whatever EVO says: a confidently wrong pose is flagged instead
        of returned as valid, a short magnetic burst against a tracked pose is not. A frame
        that EVO does not support and that no magnetic sample of the trailing window reaches
        is invalid too (neither sensor).
    """

    robust: RobustKernel = RobustKernel.HUBER
    robust_k: float = 1.345
    robust_evo: bool = True
    evo_sigma_scale: float = 1.0
    mag_pos_sigma_scale: float = 2.0
    mag_axis_sigma_scale: float = 2.0
    use_mag_position: bool = True
    use_mag_axis: bool = True
    association: MagAssociation = MagAssociation.NEXT_FRAME
    max_lead_s: float = 0.05
    bridge: LossBridge = LossBridge.ZERO_MOTION
    bridge_speed_m_s: float = 0.02
    bridge_rate_rad_s: float = math.radians(60.0)
    smoother_bridge_speed_m_s: float | None = 0.01
    prior_trans_m: float = 1.0e-4
    prior_rot_rad: float = math.radians(0.05)
    free_prior_trans_m: float = 0.01
    free_prior_tilt_rad: float = math.radians(20.0)
    free_prior_roll_rad: float = 0.5
    lm_max_iterations: int = 25
    lm_relative_tol: float = 1.0e-4
    isam2_relinearize_rot_rad: float = 1.0e-2
    isam2_relinearize_trans_m: float = 1.0e-3
    isam2_relinearize_skip: int = 1
    isam2_partial_relinearization_check: bool = True
    isam2_smoothed_updates: int = 0
    evo_max_speed_m_s: float = MAX_SPEED_M_S
    evo_max_rate_rad_s: float = MAX_RATE_RAD_S
    span_losses: bool = True
    max_span_s: float = 10.0
    reloc_rot_sigma_rad: float = math.radians(2.0)
    reloc_trans_sigma_m: float = 1.5e-3
    mag_guard: bool = True
    causal_init: bool = True
    init_gain_tracked: float = 0.05
    init_gain_lost: float = 0.5
    consistency_check: bool = True
    consistency_axis_rad: float = math.radians(60.0)
    consistency_pos_sigmas: float = 20.0
    consistency_window_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("robust", "association", "bridge"):
            enum_type = {"robust": RobustKernel, "association": MagAssociation,
                         "bridge": LossBridge}[name]
            value = getattr(self, name)
            if not isinstance(value, enum_type):
                try:
                    object.__setattr__(self, name, enum_type(value))
                except ValueError:
                    known = ", ".join(e.value for e in enum_type)
                    raise ConfigError(f"GraphConfig.{name}: unknown value {value!r} "
                                      f"(known: {known})") from None
        positive = ("robust_k", "evo_sigma_scale", "mag_pos_sigma_scale", "mag_axis_sigma_scale",
                    "bridge_speed_m_s", "bridge_rate_rad_s", "prior_trans_m", "prior_rot_rad",
                    "free_prior_trans_m", "free_prior_tilt_rad", "free_prior_roll_rad",
                    "lm_relative_tol", "isam2_relinearize_rot_rad", "isam2_relinearize_trans_m",
                    "evo_max_speed_m_s", "evo_max_rate_rad_s", "max_span_s",
                    "reloc_rot_sigma_rad", "reloc_trans_sigma_m", "init_gain_tracked",
                    "init_gain_lost", "consistency_axis_rad", "consistency_pos_sigmas",
                    "consistency_window_s")
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"GraphConfig.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.max_lead_s) and self.max_lead_s >= 0):
            raise ConfigError(f"GraphConfig.max_lead_s must be >= 0, got {self.max_lead_s!r}")
        for name in ("lm_max_iterations", "isam2_relinearize_skip"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"GraphConfig.{name} must be >= 1")
        if int(self.isam2_smoothed_updates) < 0:
            raise ConfigError("GraphConfig.isam2_smoothed_updates must be >= 0")
        v = self.smoother_bridge_speed_m_s
        if v is not None and not (math.isfinite(float(v)) and float(v) > 0):
            raise ConfigError(f"GraphConfig.smoother_bridge_speed_m_s must be finite and > 0 "
                              f"or None, got {v!r}")

    @classmethod
    def from_any(cls, config: GraphConfig | Mapping[str, Any] | None) -> GraphConfig:
        """A GraphConfig from None (defaults), a GraphConfig, or a mapping of its fields."""
        return config_from(cls, config, "GraphConfig")

    def to_dict(self) -> dict[str, Any]:
        return {k: (v.value if isinstance(v, Enum) else v) for k, v in asdict(self).items()}


# --- the graph's inputs -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class GraphInputs:
    """Everything the graph is built from, per frame and per magnetic factor.

    Magnetic factors are listed in release order (by sample time). ``mag_frame[j]`` is the frame
    whose pose the factor constrains, ``mag_release[j]`` the frame at whose update it enters the
    iSAM2 graph (the first frame at or after the sample: ``mag_frame <= mag_release``).
    """

    t: np.ndarray  #: (N,) frame times, camera clock
    inc_rotvec: np.ndarray  #: (N, 3) body increment rotation (rotation vector), row 0 zero
    inc_trans_m: np.ndarray  #: (N, 3) body increment translation (m)
    inc_valid: np.ndarray  #: (N,) usable EVO increment into frame i
    mag_frame: np.ndarray  #: (K,) int
    mag_release: np.ndarray  #: (K,) int
    mag_p_W: np.ndarray  #: (K, 3) measured magnet centre in W
    mag_m_W: np.ndarray  #: (K, 3) measured unit magnet axis in W
    lever_B: np.ndarray  #: (K, 3) compensated lever arm l_B = t_D + R_D p_BM
    axis_B: np.ndarray  #: (K, 3) compensated body axis b_B = R_D m_B
    weight: np.ndarray  #: (K,) information weight (1, or the interpolation split)
    n_dropped: int = 0  #: valid magnetic samples outside the frames' time span
    #: per frame b: (a, rotvec, trans, lost) of EVO's increment from the last trusted frame a
    #: into b across a tracking loss (lost) or a wrong match, or None (see EvoTrack)
    spans: tuple[tuple[int, np.ndarray, np.ndarray, bool] | None, ...] = ()
    n_jumps: int = 0  #: EVO increments refused as jumps
    guard: dict[str, int] | None = None  #: the magnetic guard's counters
    n_skipped: int = 0  #: samples flagged valid that could not be used (bad values, repeats)
    #: (K,) camera time of each factor's sample (clock-jump corrected); empty: unknown
    mag_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    #: (frame, onset) of each stuck run the guard found: at that frame's update the magnetic
    #: factors of samples since the onset are taken back (removed from the iSAM2 problem)
    takebacks: tuple[tuple[int, float], ...] = ()

    def __len__(self) -> int:
        return len(self.t)


def _compensation(beta: np.ndarray, to_next: np.ndarray, rotvec: np.ndarray, trans: np.ndarray,
                  p_BM: np.ndarray, m_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lever arms and body axes of samples at fraction ``beta`` of increments (rotvec, trans).

    ``P = (Exp(beta w), beta t)`` is the pose at the sample relative to frame k-1; relative to
    frame k it is ``D = dT^-1 P = (Exp(-(1 - beta) w), -(1 - beta) R^T t)``. Returns
    ``l_B = t_D + R_D p_BM`` and ``b_B = R_D m_B``, each (K, 3).
    """
    beta = np.asarray(beta, dtype=np.float64)
    if beta.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    c = np.where(to_next, beta - 1.0, beta)  # rotation fraction: beta (to k-1) or beta - 1 (to k)
    R_D = Rotation.from_rotvec(c[:, None] * rotvec)
    R_inc_T = Rotation.from_rotvec(-rotvec)
    t_prev = beta[:, None] * trans
    t_next = (beta - 1.0)[:, None] * R_inc_T.apply(trans)
    t_D = np.where(to_next[:, None], t_next, t_prev)
    return t_D + R_D.apply(p_BM), R_D.apply(m_B)


def associate_magnetic(t_frames: np.ndarray, inc_rotvec: np.ndarray, inc_trans_m: np.ndarray,
                       t_samples: np.ndarray, p_BM: np.ndarray, m_B: np.ndarray,
                       association: MagAssociation, max_lead_s: float) -> dict[str, np.ndarray]:
    """Attach magnetic samples (camera-clock times) to frames, with EVO motion compensation.

    Returns arrays ``sample`` (index into ``t_samples``), ``frame``, ``release``, ``lever_B``,
    ``axis_B``, ``weight`` in release order. See the module docstring for the equations.
    """
    t_frames = np.asarray(t_frames, dtype=np.float64)
    t_s = np.asarray(t_samples, dtype=np.float64)
    n = len(t_frames)
    k = np.searchsorted(t_frames, t_s, side="left")  # first frame with t_k >= t_s
    lead = (k == 0) & (t_frames[0] - t_s <= max_lead_s) if n else np.zeros(len(t_s), bool)
    inside = (k > 0) & (k < n)
    idx_lead = np.flatnonzero(lead)
    idx_in = np.flatnonzero(inside)
    kk = k[idx_in]
    beta = (t_s[idx_in] - t_frames[kk - 1]) / (t_frames[kk] - t_frames[kk - 1])
    rv, tr = inc_rotvec[kk], inc_trans_m[kk]
    parts: list[tuple[np.ndarray, ...]] = []
    # (sample, frame, release, to_next, beta, weight, rotvec, trans)
    if association is MagAssociation.NEXT_FRAME:
        parts.append((idx_in, kk, kk, np.ones(len(kk), bool), beta, np.ones(len(kk)), rv, tr))
    elif association is MagAssociation.NEAREST:
        nxt = beta >= 0.5
        parts.append((idx_in, np.where(nxt, kk, kk - 1), kk, nxt, beta, np.ones(len(kk)), rv, tr))
    else:  # INTERPOLATE: both bracketing frames, information (1 - beta) and beta
        prev_ok = beta < 1.0
        parts.append((idx_in[prev_ok], kk[prev_ok] - 1, kk[prev_ok],
                      np.zeros(int(prev_ok.sum()), bool), beta[prev_ok], 1.0 - beta[prev_ok],
                      rv[prev_ok], tr[prev_ok]))
        next_ok = beta > 0.0
        parts.append((idx_in[next_ok], kk[next_ok], kk[next_ok], np.ones(int(next_ok.sum()), bool),
                      beta[next_ok], beta[next_ok], rv[next_ok], tr[next_ok]))
    z = np.zeros((len(idx_lead), 3))
    parts.append((idx_lead, np.zeros(len(idx_lead), int), np.zeros(len(idx_lead), int),
                  np.ones(len(idx_lead), bool), np.ones(len(idx_lead)), np.ones(len(idx_lead)),
                  z, z))
    cat = [np.concatenate([p[i] for p in parts]) for i in range(8)]
    sample, frame, release, to_next, b, weight, rvs, trs = cat
    lever, axis = _compensation(b, to_next.astype(bool), rvs.reshape(-1, 3), trs.reshape(-1, 3),
                                p_BM, m_B)
    order = np.lexsort((frame, sample))  # by sample time, then frame (interpolation pairs)
    return {"sample": sample[order].astype(int), "frame": frame[order].astype(int),
            "release": release[order].astype(int), "lever_B": lever[order],
            "axis_B": axis[order], "weight": weight[order]}


def _evo_track(config: GraphConfig) -> EvoTrack:
    return EvoTrack(max_speed_m_s=config.evo_max_speed_m_s,
                    max_rate_rad_s=config.evo_max_rate_rad_s,
                    reloc_trans_m=config.reloc_trans_sigma_m,
                    reloc_rot_rad=config.reloc_rot_sigma_rad, max_span_s=config.max_span_s)


def _span_of(span: tuple[int, np.ndarray, np.ndarray, bool] | None, config: GraphConfig
             ) -> tuple[int, np.ndarray, np.ndarray, bool] | None:
    """EvoTrack's span as a factor's data: (a, rotvec, trans, lost), or None (disabled)."""
    if span is None or not config.span_losses:
        return None
    a, dR, dp, lost = span
    return a, Rotation.from_matrix(dR).as_rotvec(), np.asarray(dp, dtype=np.float64), lost


def graph_inputs(prep: Prepared, config: GraphConfig, *, hindsight: bool = False
                 ) -> GraphInputs:
    """The graph's inputs from a prepared recording (:func:`baselines.common.prepare`): EVO
    increments (jumps refused), spans across tracking losses, and the magnetic samples as the
    guard lets them through, attached to frames (the frame order of
    :class:`GraphISAM2Stream`, sample by sample, so both see the same graph). ``hindsight``
    (the batch smoother): the samples of a stuck run used before its detection are dropped
    too."""
    evo, mag, calib = prep.evo, prep.mag, prep.calibration
    n = len(evo.t)
    inc_rv = np.where(evo.inc_valid[:, None], evo.inc.rotation.as_rotvec(), 0.0)
    inc_t = np.where(evo.inc_valid[:, None], evo.inc.translation, 0.0)
    inc_valid = evo.inc_valid.copy()
    spans: list[tuple[int, np.ndarray, np.ndarray, bool] | None] = [None] * n
    fv = evo.frame_valid
    R_V = evo.poses_V.rotation.as_matrix()
    p_V = np.asarray(evo.poses_V.translation)
    track = _evo_track(config)
    for i in range(n):
        ok, span = track.step(float(evo.t[i]), R_V[i] if fv[i] else None,
                              p_V[i] if fv[i] else None)
        inc_valid[i] &= ok
        spans[i] = _span_of(span, config)
    inc_rv = np.where(inc_valid[:, None], inc_rv, 0.0)
    inc_t = np.where(inc_valid[:, None], inc_t, 0.0)
    valid = np.flatnonzero(mag.valid)
    valid = valid[np.argsort(mag.t_cam[valid], kind="stable")]
    t_base = mag.t_cam[valid]
    t_used = t_base.copy()
    min_release = np.searchsorted(evo.t, t_base, side="left")
    guard_counts = None
    takebacks: list[tuple[int, float]] = []
    if config.mag_guard and len(valid):
        guard = MagGuard(calib.p_BM_m, calib.noise.mag_pos_m)
        keep = np.zeros(len(valid), bool)
        bounds = np.searchsorted(min_release, np.arange(n + 1), side="left")
        for i in range(n):
            guard.frame(float(evo.t[i]), R_V[i] if fv[i] else None, p_V[i] if fv[i] else None)
            if bounds[i] == bounds[i + 1]:
                continue
            released = guard.samples([(float(t_base[q]), mag.p_WM[valid[q]], q)
                                      for q in range(bounds[i], bounds[i + 1])])
            for tq, _, q in released:
                keep[q], t_used[q], min_release[q] = True, tq, i
            if guard.new_stuck is not None:  # found stuck at frame i: take back since onset
                takebacks.append((i, float(guard.new_stuck)))
                guard.new_stuck = None
        keep[bounds[n]:] = True  # after the last frame: dropped by the association anyway
        if hindsight:  # a smoother: the stuck samples used before each detection go too
            for t_on, t_det in guard.stuck_runs:
                keep &= ~((t_used >= t_on) & (t_used <= t_det))
        valid, t_used, min_release = valid[keep], t_used[keep], min_release[keep]
        guard_counts = dict(guard.counters)
    a = associate_magnetic(evo.t, inc_rv, inc_t, t_used, calib.p_BM_m, calib.m_B,
                           config.association, config.max_lead_s)
    s = valid[a["sample"]]
    release = np.maximum(a["release"], np.minimum(min_release[a["sample"]], n - 1))
    n_used = len(np.unique(a["sample"]))
    order = np.argsort(release, kind="stable")  # release order (late samples: their frame)
    return GraphInputs(
        t=evo.t, inc_rotvec=inc_rv, inc_trans_m=inc_t, inc_valid=inc_valid,
        mag_frame=a["frame"][order], mag_release=release[order], mag_p_W=mag.p_WM[s][order],
        mag_m_W=mag.m_W[s][order], lever_B=a["lever_B"][order], axis_B=a["axis_B"][order],
        weight=a["weight"][order], n_dropped=int(mag.valid.sum()) - n_used,
        spans=tuple(spans), n_jumps=track.n_jumps, guard=guard_counts,
        mag_t=t_used[a["sample"]][order], takebacks=() if hindsight else tuple(takebacks),
    )


# --- factors ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _MagFactor:
    """One magnetic factor pair on X(frame) (see :class:`GraphInputs` for the fields)."""

    frame: int
    p_W: np.ndarray
    m_W: np.ndarray
    lever_B: np.ndarray
    axis_B: np.ndarray
    weight: float
    t: float = math.nan  #: camera time of the sample (for a take-back)


@dataclass(frozen=True, eq=False)
class _Frame:
    """One frame as the incremental solver consumes it."""

    i: int
    dt: float  #: t_i - t_{i-1} (0 for the first frame)
    rotvec: np.ndarray
    trans: np.ndarray
    inc_valid: bool
    mag: tuple[_MagFactor, ...]  #: the magnetic factors released at this frame
    span: tuple[int, np.ndarray, np.ndarray, bool] | None = None  #: see GraphInputs.spans
    #: onset of a stuck run found at this frame: the factors of its samples are taken back
    takeback: float | None = None


def _mag_factors(inp: GraphInputs, idx: Sequence[int] | np.ndarray) -> tuple[_MagFactor, ...]:
    has_t = len(inp.mag_t) == len(inp.mag_frame)
    return tuple(_MagFactor(int(inp.mag_frame[j]), inp.mag_p_W[j], inp.mag_m_W[j],
                            inp.lever_B[j], inp.axis_B[j], float(inp.weight[j]),
                            float(inp.mag_t[j]) if has_t else math.nan) for j in idx)


def _frames(inp: GraphInputs) -> list[_Frame]:
    """Per frame: its increment and the magnetic factors released at it (in order)."""
    order = np.argsort(inp.mag_release, kind="stable")
    bounds = np.searchsorted(inp.mag_release[order], np.arange(len(inp) + 1))
    dt = np.concatenate([[0.0], np.diff(inp.t)])
    spans = inp.spans or (None,) * len(inp)
    takeback: dict[int, float] = {}
    for i, t_on in inp.takebacks:
        takeback[i] = min(t_on, takeback.get(i, t_on))
    return [_Frame(i, float(dt[i]), inp.inc_rotvec[i], inp.inc_trans_m[i],
                   bool(inp.inc_valid[i]) if i > 0 else False,
                   _mag_factors(inp, order[bounds[i]:bounds[i + 1]]), spans[i], takeback.get(i))
            for i in range(len(inp))]


def _pose3(rotvec: np.ndarray, trans: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(np.asarray(rotvec, dtype=np.float64)),
                       np.asarray(trans, dtype=np.float64))


def _pose3_from(p: Pose) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(p.rotation.as_matrix()), np.asarray(p.translation, float))


def _robust(kernel: RobustKernel, k: float, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    if kernel is RobustKernel.NONE:
        return base
    m = {RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
         RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy,
         RobustKernel.TUKEY: gtsam.noiseModel.mEstimator.Tukey}[kernel]
    return gtsam.noiseModel.Robust.Create(m.Create(k), base)


def _diag6(s_rot: float, s_trans: float) -> gtsam.noiseModel.Diagonal:
    """Pose3 tangent order is (rotation, translation)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([s_rot] * 3 + [s_trans] * 3))


class _Factors:
    """Noise models and factor construction, shared by the batch and incremental solvers."""

    def __init__(self, config: GraphConfig, calib: Calibration) -> None:
        c, nm = config, calib.noise
        self.config = config
        self.calib = calib
        evo = _diag6(nm.evo_rot_rad * c.evo_sigma_scale, nm.evo_trans_m * c.evo_sigma_scale)
        self.evo = _robust(c.robust, c.robust_k, evo) if c.robust_evo else evo
        self.sig_pos = nm.mag_pos_m * c.mag_pos_sigma_scale
        self.sig_axis = nm.mag_axis_rad * c.mag_axis_sigma_scale
        self._mag: dict[float, tuple[gtsam.noiseModel.Base, gtsam.noiseModel.Base]] = {}
        self._bridge: dict[float, gtsam.noiseModel.Base] = {}
        self._evo_sig = (nm.evo_rot_rad * c.evo_sigma_scale, nm.evo_trans_m * c.evo_sigma_scale)

    def span(self, fr: _Frame) -> gtsam.BetweenFactorPose3 | None:
        """EVO's increment from the last trusted frame, X(a) -> X(b), across a tracking loss
        or a wrong match: EVO's noise over the frames spanned (plus the relocalization error
        across a loss), Huber-robust (a wrong relocalization)."""
        if fr.span is None:
            return None
        a, rv, tr, _ = fr.span
        model = self.span_model(fr.span, max(fr.i - a, 1))
        return gtsam.BetweenFactorPose3(X(a), X(fr.i), _pose3(rv, tr), model)

    def span_model(self, span: tuple[int, np.ndarray, np.ndarray, bool], k: int
                   ) -> gtsam.noiseModel.Base:
        """Noise of a span over k frames (EVO's per-frame noise times sqrt(k), plus the
        relocalization error across a loss), Huber-robust."""
        c = self.config
        lost = span[3]
        s_rot = math.hypot(self._evo_sig[0] * math.sqrt(k), c.reloc_rot_sigma_rad * lost)
        s_tr = math.hypot(self._evo_sig[1] * math.sqrt(k), c.reloc_trans_sigma_m * lost)
        return _robust(RobustKernel.HUBER if c.robust is RobustKernel.NONE else c.robust,
                       c.robust_k, _diag6(s_rot, s_tr))

    def _mag_models(self, w: float) -> tuple[gtsam.noiseModel.Base, gtsam.noiseModel.Base]:
        if w not in self._mag:
            c = self.config
            f = 1.0 / math.sqrt(w)  # a weight-w share of one sample's information: sigma/sqrt(w)
            self._mag[w] = (
                _robust(c.robust, c.robust_k,
                        gtsam.noiseModel.Isotropic.Sigma(3, self.sig_pos * f)),
                _robust(c.robust, c.robust_k,
                        gtsam.noiseModel.Isotropic.Sigma(2, self.sig_axis * f)))
        return self._mag[w]

    def odometry(self, fr: _Frame, last: _Frame | None, bridge: gtsam.Pose3 | None = None
                 ) -> tuple[gtsam.BetweenFactorPose3, gtsam.Pose3]:
        """The factor between X(i-1) and X(i), and the increment that predicts X(i).
        ``bridge``: the motion a bridge factor assumes (default: the config's)."""
        i = fr.i
        if fr.inc_valid:
            dT = _pose3(fr.rotvec, fr.trans)
            return gtsam.BetweenFactorPose3(X(i - 1), X(i), dT, self.evo), dT
        c = self.config
        key = round(fr.dt, 9)
        if key not in self._bridge:  # sigma = rate * dt: a random walk across the loss
            self._bridge[key] = _diag6(c.bridge_rate_rad_s * fr.dt, c.bridge_speed_m_s * fr.dt)
        if bridge is not None:
            dT = bridge
        elif c.bridge is LossBridge.LAST_INCREMENT and last is not None:
            dT = _pose3(last.rotvec, last.trans)
        else:
            dT = gtsam.Pose3()
        return gtsam.BetweenFactorPose3(X(i - 1), X(i), dT, self._bridge[key]), dT

    def add_magnetic(self, graph: gtsam.NonlinearFactorGraph, f: _MagFactor) -> None:
        pos_model, axis_model = self._mag_models(f.weight)
        key = X(f.frame)
        if self.config.use_mag_position:  # e = p_WB + R_WB l_B - p_WM
            graph.add(gtsam.GPSFactorArm(key, f.p_W, f.lever_B, pos_model))
        if self.config.use_mag_axis:  # zero when R_WB b_B = m_W
            graph.add(gtsam.AttitudeFactorPose3(key, gtsam.Unit3(f.m_W), axis_model,
                                                gtsam.Unit3(f.axis_B)))

    def prior(self, initial_pose: Pose | None, first: _MagFactor | None
              ) -> tuple[gtsam.PriorFactorPose3, gtsam.Pose3]:
        """Prior on X(0): tight at ``initial_pose``, else loose from the first magnetic factor."""
        c = self.config
        if initial_pose is not None:
            if not initial_pose.single:
                raise MethodError("initial_pose must be a single pose")
            pose = _pose3_from(initial_pose)
            return (gtsam.PriorFactorPose3(X(0), pose, _diag6(c.prior_rot_rad, c.prior_trans_m)),
                    pose)
        if first is None:
            raise MethodError("no initial pose and no magnetic sample to start from")
        calib = self.calib
        # R0 m_B = m_W with zero roll: R0 = A(m_W) A(m_B)^-1, A(a) the minimal z -> a rotation
        A_B = axis_to_rotation(calib.m_B)[0]
        R0 = axis_to_rotation(first.m_W)[0] * A_B.inv()
        p0 = first.p_W - R0.apply(calib.p_BM_m)
        U = A_B.as_matrix()  # a body-frame basis whose third column is m_B (the roll axis)
        cov = np.zeros((6, 6))
        cov[:3, :3] = U @ np.diag([c.free_prior_tilt_rad ** 2, c.free_prior_tilt_rad ** 2,
                                   c.free_prior_roll_rad ** 2]) @ U.T
        cov[3:, 3:] = np.eye(3) * c.free_prior_trans_m ** 2
        pose = gtsam.Pose3(gtsam.Rot3(R0.as_matrix()), p0)
        return gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(cov)), pose


def _trajectory(t: np.ndarray, R: np.ndarray, p: np.ndarray, name: str, rec: str) -> Trajectory:
    return Trajectory(t, p, Rotation.from_matrix(R).as_quat(), name=name, recording=rec)


def _poses_from_values(values: gtsam.Values, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(R (n, 3, 3), p (n, 3)) of X(0..n-1) from a Values holding exactly those poses."""
    a = gtsam.utilities.extractPose3(values)  # rows: R row-major (9), t (3), in key order
    if a.shape[0] != n:
        raise MethodError(f"graph solution holds {a.shape[0]} poses, expected {n}")
    return a[:, :9].reshape(n, 3, 3), a[:, 9:12]


# --- the incremental engine (shared by GraphISAM2 and its streaming form) ---------------------
class _Isam2Engine:
    """Adds one frame at a time to an iSAM2 problem; returns the newest pose after each update."""

    def __init__(self, config: GraphConfig, calib: Calibration, initial_pose: Pose | None) -> None:
        self.config = config
        self.factors = _Factors(config, calib)
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()  # per tangent dimension: (rotation, translation)
        thresholds.insert(("x", np.array([config.isam2_relinearize_rot_rad] * 3
                                         + [config.isam2_relinearize_trans_m] * 3)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = int(config.isam2_relinearize_skip)
        params.enablePartialRelinearizationCheck = bool(config.isam2_partial_relinearization_check)
        self.isam = gtsam.ISAM2(params)
        self.initial_pose = initial_pose
        self.n = 0  #: frames added so far
        self._last_pose: gtsam.Pose3 | None = None
        self._last_inc: _Frame | None = None
        self._poses: dict[int, gtsam.Pose3] = {}  #: recent outputs (the guess after a loss)
        #: (sample time, iSAM2 factor indices) of the magnetic factors added, in order, for a
        #: take-back (kept for the guard's history: a stuck run starts within it)
        self._mag_index: deque[tuple[float, list[int]]] = deque()
        self._t_newest = -math.inf
        self._history_s = GuardConfig().history_s
        self.failed_updates = 0
        self.taken_back = 0  #: magnetic factors removed after a stuck run was found
        self.update_s: list[float] = []  #: wall time of each add_frame (s)
        #: CPU time of each add_frame (s): on a shared machine, free of time-slice preemption
        self.update_cpu_s: list[float] = []

    def add_frame(self, fr: _Frame, first_mag: _MagFactor | None = None) -> gtsam.Pose3:
        """Frame ``fr.i`` (= the number of frames so far) and its released magnetic factors."""
        t0, c0 = time.perf_counter(), time.thread_time()
        if fr.i != self.n:
            raise MethodError(f"frame {fr.i} added out of order (expected {self.n})")
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        span = None
        if fr.i > 0 and fr.span is not None and fr.span[0] in self._poses:
            span = self.factors.span(fr)
        if fr.i == 0:
            factor, guess = self.factors.prior(self.initial_pose, first_mag)
        elif span is not None:
            # EVO's increment from the last trusted frame ties this frame, the bridges across
            # the loss do not (their free roll would leak into it)
            factor = span
            guess = self._poses[fr.span[0]].compose(_pose3(fr.span[1], fr.span[2]))
        else:
            factor, dT = self.factors.odometry(fr, self._last_inc)
            guess = self._last_pose.compose(dT)
            if fr.inc_valid:
                self._last_inc = fr
        graph.add(factor)
        values.insert(X(fr.i), guess)
        sizes = []
        for f in fr.mag:
            n0 = graph.size()
            self.factors.add_magnetic(graph, f)
            sizes.append(graph.size() - n0)
        remove = self._take_back(fr.takeback) if fr.takeback is not None else []
        try:
            result = self.isam.update(graph, values, remove)
        except RuntimeError:  # an indeterminate system: this frame without its magnetic data
            self.failed_updates += 1
            graph = gtsam.NonlinearFactorGraph()
            graph.add(factor)
            self.isam.update(graph, values, remove)
        else:
            idx = list(result.getNewFactorsIndices())[1:]
            for f, k in zip(fr.mag, sizes, strict=True):
                self._mag_index.append((f.t, idx[:k]))
                idx = idx[k:]
            for f in fr.mag:
                if math.isfinite(f.t):
                    self._t_newest = max(self._t_newest, f.t)
            horizon = self._t_newest - self._history_s
            while self._mag_index and not self._mag_index[0][0] >= horizon:
                self._mag_index.popleft()
        pose = self.isam.calculateEstimatePose3(X(fr.i))
        self._poses[fr.i] = pose
        self._poses.pop(fr.i - int(self.config.max_span_s * 200) - 1, None)
        self._last_pose = pose
        self.n += 1
        self.update_s.append(time.perf_counter() - t0)
        self.update_cpu_s.append(time.thread_time() - c0)
        return pose

    def _take_back(self, t_on: float) -> list[int]:
        """Indices of the magnetic factors of samples at or after ``t_on`` (a stuck run found
        now: the stuck samples used before the detection), forgotten here once removed."""
        keep: deque[tuple[float, list[int]]] = deque()
        out: list[int] = []
        for t_s, idx in self._mag_index:
            if t_s >= t_on:
                out += idx
            else:
                keep.append((t_s, idx))
        self._mag_index = keep
        self.taken_back += len(out)
        return out

    def smoothed(self, extra_updates: int) -> tuple[np.ndarray, np.ndarray]:
        """The whole trajectory after ``extra_updates`` more iSAM2 iterations (not causal)."""
        for _ in range(extra_updates):
            self.isam.update()
        # full back-substitution: calculateEstimate() leaves deltas below the wildfire threshold
        return _poses_from_values(self.isam.calculateBestEstimate(), self.n)


# --- the fusers -------------------------------------------------------------------------------
class _GraphFuser(CalibratedFuser):
    """Shared parts: configuration, calibration (fitted, nominal or injected), preparation."""

    #: a smoother may drop, with hindsight, the stuck samples used before a detection
    _hindsight = False

    def __init__(self, config: GraphConfig | Mapping[str, Any] | None = None, *,
                 calibrated: bool = True, calibration: Calibration | None = None) -> None:
        super().__init__(GraphConfig.from_any(config), calibrated=calibrated,
                         calibration=calibration)

    def inputs(self, recording: Recording) -> GraphInputs:
        """The graph's inputs for a recording under this fuser's calibration and config."""
        return self._inputs(recording)[0]

    def _inputs(self, recording: Recording) -> tuple[GraphInputs, Prepared]:
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first",
                              recording=recording.name)
        if len(recording.evo) == 0:
            raise MethodError("recording has no camera frames", recording=recording.name)
        prep = prepare(recording, self.calibration)
        inp = graph_inputs(prep, self.config, hindsight=self._hindsight)
        skipped = int((recording.evo.valid & ~prep.evo.frame_valid).sum()
                      + (recording.mag.valid & ~prep.mag.valid).sum())
        return dataclasses.replace(inp, n_skipped=skipped), prep

    def _consistent(self, inp: GraphInputs, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Frames whose pose the magnetic samples do not contradict (see
        :attr:`GraphConfig.consistency_check`): per frame, the samples available by then
        (released at or before it) whose own frame lies in the trailing window."""
        n = len(inp)
        cfg = self.config
        if not cfg.consistency_check or not len(inp.mag_frame) or self.calibration is None:
            return np.ones(n, bool)
        j = inp.mag_frame
        Rj = R[j]
        axis = np.einsum("kab,kb->ka", Rj, inp.axis_B)
        cos = np.sum(axis * inp.mag_m_W, axis=1)
        pos = p[j] + np.einsum("kab,kb->ka", Rj, inp.lever_B) - inp.mag_p_W
        lim = cfg.consistency_pos_sigmas * self.calibration.noise.mag_pos_m
        bad = (cos < math.cos(cfg.consistency_axis_rad)) | (np.sum(pos * pos, axis=1) > lim ** 2)
        t_frame = inp.t[j]
        t_avail = np.maximum(t_frame, inp.t[inp.mag_release])
        start = np.searchsorted(inp.t, t_avail, side="left")

        def windowed(window_s: float) -> tuple[np.ndarray, np.ndarray]:
            stop = np.searchsorted(inp.t, t_frame + window_s, side="right")
            live = start < stop
            count = np.zeros(n + 1)
            nbad = np.zeros(n + 1)
            np.add.at(count, start[live], 1.0)
            np.add.at(count, stop[live], -1.0)
            np.add.at(nbad, start[live & bad], 1.0)
            np.add.at(nbad, stop[live & bad], -1.0)
            return np.cumsum(count)[:n], np.cumsum(nbad)[:n]

        def contradicted(window_s: float) -> np.ndarray:
            count, nbad = windowed(window_s)
            return (count >= 3) & (nbad > 0.5 * count)

        # EVO supports a frame it tracked into (an increment, or a span across a loss): there
        # a short contradiction is the magnetic sensor's fault (a burst), a long one is not
        spans = inp.spans or (None,) * n
        supported = inp.inc_valid | np.array([x is not None for x in spans], bool)
        supported[0] = True  # the prior
        short = contradicted(cfg.consistency_window_s)
        long = contradicted(3.0 * cfg.consistency_window_s)
        # neither sensor: EVO lost and no magnetic sample for a window (e.g. also stuck)
        blind = (windowed(cfg.consistency_window_s)[0] == 0) & ~supported
        return ~((short & ~supported) | long | blind)

    def _info(self, inp: GraphInputs, prep: Prepared) -> dict[str, Any]:
        return {
            "skipped": inp.n_skipped, "n_jumps": inp.n_jumps,
            "n_span_factors": sum(x is not None for x in inp.spans),
            **(inp.guard or {}),
            "calibrated": prep.calibration.calibrated,
            "clock_offset_s": prep.clock.offset_s, "clock_drift": prep.clock.drift,
            "n_frames": len(inp), "n_evo_factors": int(inp.inc_valid[1:].sum()),
            "n_bridge_factors": int((~inp.inc_valid[1:]).sum()),
            "n_mag_factors": len(inp.mag_frame), "n_mag_dropped": inp.n_dropped,
            "config": self.config.to_dict(),
        }


def _first(inp: GraphInputs) -> _MagFactor | None:
    return _mag_factors(inp, [0])[0] if len(inp.mag_frame) else None


class GraphBatch(_GraphFuser):
    """``graph-batch``: the whole factor graph, solved by Levenberg-Marquardt (a smoother).

    ``GraphBatch(config, calibrated=True).fit(train).estimate(rec.stripped(), initial_pose=T0)``;
    pass ``calibration=`` to use a given :class:`Calibration` without fitting.
    """

    name = "graph-batch"
    causal = False
    _hindsight = True

    def build(self, inp: GraphInputs, initial_pose: Pose | None
              ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The full graph and its initial values: the causal complementary estimate of
        :attr:`GraphConfig.causal_init` (EVO increments or spans, pulled toward the magnetic
        samples), or EVO dead reckoning from the prior pose."""
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first")
        cfg = self.config
        if cfg.smoother_bridge_speed_m_s is not None:
            cfg = dataclasses.replace(cfg, bridge_speed_m_s=cfg.smoother_bridge_speed_m_s)
        f = _Factors(cfg, self.calibration)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        prior, pose = f.prior(initial_pose, _first(inp))
        graph.add(prior)
        n = len(inp)
        by_frame: list[list[int]] = [[] for _ in range(n)]
        if cfg.causal_init:
            for j, fr_j in enumerate(inp.mag_frame.tolist()):
                by_frame[fr_j].append(j)
        poses: list[gtsam.Pose3] = [self._pull(pose, inp, by_frame[0], cfg.init_gain_lost)
                                    if cfg.causal_init else pose]
        last: _Frame | None = None
        dt = np.concatenate([[0.0], np.diff(inp.t)])
        spans = inp.spans or (None,) * n
        # the initial guess across a loss follows its span at a constant body twist (the
        # factors are iSAM2's: bridges inside, the span alone into the loss's last frame)
        along: dict[int, gtsam.Pose3] = {}
        for b, sp in enumerate(spans):
            if sp is not None:
                a = sp[0]
                step = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(_pose3(sp[1], sp[2])) / (b - a))
                along.update({j: step for j in range(a + 1, b + 1)})
        for i in range(1, n):
            fr = _Frame(i, float(dt[i]), inp.inc_rotvec[i], inp.inc_trans_m[i],
                        bool(inp.inc_valid[i]), (), spans[i])
            factor, dT = f.odometry(fr, last)
            if fr.span is not None:  # no bridge into it: the bridges' free roll would leak in
                factor = f.span(fr)
            if fr.inc_valid:
                last = fr
            graph.add(factor)
            pose = poses[-1].compose(along.get(i, dT))
            if cfg.causal_init and by_frame[i]:
                tracked = fr.inc_valid or fr.span is not None
                pose = self._pull(pose, inp, by_frame[i],
                                  cfg.init_gain_tracked if tracked else cfg.init_gain_lost,
                                  tracked)
            poses.append(pose)
        for i, pose_i in enumerate(poses):
            values.insert(X(i), pose_i)
        for m in _mag_factors(inp, range(len(inp.mag_frame))):
            f.add_magnetic(graph, m)
        return graph, values

    @staticmethod
    def _pull(pose: gtsam.Pose3, inp: GraphInputs, idx: list[int], gain: float,
              tracked: bool = False) -> gtsam.Pose3:
        """A pose pulled toward its frame's magnetic samples by ``gain`` (a complementary
        filter step): position by the position residual, tilt by the axis residual. Samples
        with a flipped axis (more than 90 deg off) are ignored, and, while EVO tracks, those
        more than 30 mm off."""
        R = pose.rotation().matrix()
        p = np.array(pose.translation(), dtype=np.float64)
        for j in idx:
            a = R @ inp.axis_B[j]
            m = inp.mag_m_W[j]
            cos = float(a @ m)
            err = inp.mag_p_W[j] - (p + R @ inp.lever_B[j])
            if cos < 0.0 or (tracked and float(err @ err) > 0.03 ** 2):
                continue
            p = p + gain * err
            c = np.array([a[1] * m[2] - a[2] * m[1], a[2] * m[0] - a[0] * m[2],
                          a[0] * m[1] - a[1] * m[0]])
            sn = math.sqrt(float(c @ c))
            if sn > 1e-12:
                R = rotation_about(c / sn, gain * math.atan2(sn, cos)) @ R
        return gtsam.Pose3(gtsam.Rot3(R), p)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        inp, prep = self._inputs(recording)
        graph, values = self.build(inp, initial_pose)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(self.config.lm_max_iterations))
        params.setRelativeErrorTol(float(self.config.lm_relative_tol))
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = opt.optimize()
        R, p = _poses_from_values(result, len(inp))
        traj = _trajectory(inp.t, R, p, self.name, recording.name)
        info = self._info(inp, prep)
        info.update(lm_iterations=int(opt.iterations()), initial_error=float(graph.error(values)),
                    final_error=float(graph.error(result)))
        valid = self._consistent(inp, R, p)
        info["n_inconsistent"] = int((~valid).sum())
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)


class GraphISAM2(_GraphFuser):
    """``graph-isam2``: the same graph solved incrementally by iSAM2, causally.

    At frame i the factors of frame i (EVO or bridge into X(i), the magnetic samples up to t_i)
    are added and the newest pose X(i) is recorded; earlier outputs are never revised. Without an
    ``initial_pose``, frames before the first magnetic sample are held back and output once the
    solver starts, marked invalid. :meth:`stream` gives the same run one measurement at a time.
    """

    name = "graph-isam2"
    causal = True

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        inp, prep = self._inputs(recording)
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first")
        engine = _Isam2Engine(self.config, self.calibration, initial_pose)
        n = len(inp)
        R = np.zeros((n, 3, 3))
        p = np.zeros((n, 3))
        valid = np.ones(n, bool)
        start = 0
        if initial_pose is None:  # the solver starts at the first frame with a magnetic sample
            start = int(inp.mag_release.min()) if len(inp.mag_release) else n
            if start >= n:
                raise MethodError("no initial pose and no magnetic sample to start from",
                                  recording=recording.name)
            valid[:start] = False
        first = _first(inp)
        for fr in _frames(inp):
            pose = engine.add_frame(fr, first)
            R[fr.i] = pose.rotation().matrix()
            p[fr.i] = pose.translation()
        traj = _trajectory(inp.t, R, p, self.name, recording.name)
        info = self._info(inp, prep)
        consistent = self._consistent(inp, R, p)
        info["n_inconsistent"] = int((valid & ~consistent).sum())
        info["failed_updates"] = engine.failed_updates
        info["mag_factors_taken_back"] = engine.taken_back
        valid &= consistent
        ms = np.asarray(engine.update_s[start:]) * 1e3
        cpu = np.asarray(engine.update_cpu_s[start:]) * 1e3
        info.update(update_ms_mean=float(ms.mean()), update_ms_p99=float(np.percentile(ms, 99)),
                    update_ms_max=float(ms.max()), update_cpu_ms_mean=float(cpu.mean()),
                    update_cpu_ms_p99=float(np.percentile(cpu, 99)), n_held_frames=start)
        if self.config.isam2_smoothed_updates > 0:
            Rs, ps = engine.smoothed(self.config.isam2_smoothed_updates)
            info["smoothed"] = _trajectory(inp.t, Rs, ps, self.name + "-smoothed",
                                           recording.name)
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)

    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None, clock: ClockModel | None = None) -> GraphISAM2Stream:
        """A streaming form: push ``evo`` and ``mag`` measurements in time order.

        The camera (hand-eye, EVO scale) and the magnetic clock come from ``recording`` (its
        ``meta.camera`` and ``baselines.calibration.clock_for``) or are given; without either,
        the camera is unknown (identity hand-eye, unit scale) and the clock raw.
        """
        if not self._fitted or self.calibration is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first")
        if recording is not None:
            camera = recording.meta.camera if camera is None else camera
            clock = clock_for(self.calibration, recording) if clock is None else clock
        return GraphISAM2Stream(self.config, self.calibration, initial_pose=initial_pose,
                                camera=camera or "", clock=clock or ClockModel())


class GraphISAM2Stream(StreamingFuser):
    """iSAM2 fusion one measurement at a time (the streaming form of :class:`GraphISAM2`).

    ``evo`` samples (pose of C in V, 7 values, camera clock) make frames; ``mag`` samples (p_S,
    m_S: 6 values, magnetic clock) are mapped into W and onto the camera clock, held until the
    first frame at or after them, and attached as in :func:`associate_magnetic`. A sample that
    arrives after its frame was processed (measurements merged by raw timestamps) is attached to
    the frames it belongs to all the same, by a factor added at the next update: the graph is
    the batch graph, only the outputs before its arrival lack it. Other streams are ignored.
    :meth:`push` returns the newest pose after each frame, or None (other samples, and frames
    held back before the solver can start without an initial pose). The per-sample
    work uses gtsam's C++ types (a scipy ``Rotation`` call costs 10-60 us, a gtsam one 0.5 us).
    """

    def __init__(self, config: GraphConfig, calib: Calibration, *, initial_pose: Pose | None,
                 camera: str, clock: ClockModel) -> None:
        self.config = config
        self.calib = calib
        self.clock = clock
        self._T_CB = _pose3_from(calib.hand_eye(camera).inv())
        self._T_WS = _pose3_from(calib.T_WS)
        self._scale = calib.scale(camera)
        self._p_BM = np.array(calib.p_BM_m, dtype=np.float64)
        self._m_B = np.array(calib.m_B, dtype=np.float64)
        self._engine = _Isam2Engine(config, calib, initial_pose)
        self._started = initial_pose is not None
        self._n = 0
        self._t_prev: float | None = None
        self._T_VB_prev: gtsam.Pose3 | None = None  # body pose in V at the previous frame
        self._pending: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t_cam, p_W, m_W)
        self._first: _MagFactor | None = None
        self._held: list[_Frame] = []  # frames waiting for the solver to start
        self._times: list[float] = []  # every frame's camera time (for late samples)
        self._incs: list[tuple[np.ndarray, np.ndarray]] = []  # every frame's increment
        self._repeats = RepeatFilter()
        self._guard = MagGuard(self._p_BM, calib.noise.mag_pos_m,
                               GuardConfig(enabled=config.mag_guard))
        self._track = _evo_track(config)
        #: samples flagged valid that could not be used (bad values, repeats, bad times):
        #: skipped and counted, never raised, never fed to the solver
        self.skipped = 0
        self.n_jumps = 0

    @property
    def counters(self) -> dict[str, Any]:
        return {"skipped": self.skipped, "n_jumps": self.n_jumps,
                "failed_updates": self._engine.failed_updates,
                "mag_factors_taken_back": self._engine.taken_back, **self._guard.counters}

    @property
    def update_s(self) -> list[float]:
        """Wall time (s) of each iSAM2 update so far."""
        return list(self._engine.update_s)

    def push(self, m: Measurement) -> Pose | None:
        if m.stream == "mag":
            self._push_mag(m)
            return None
        if m.stream != "evo":
            return None
        return self._push_frame(m)

    def _push_mag(self, m: Measurement) -> None:
        skipped, t_mag, v = screened_mag(self._repeats, m)
        self.skipped += skipped
        if v is None:
            return
        c = self.clock
        t_cam = (t_mag - c.offset_s) / (1.0 + c.drift)  # ClockModel.mag_to_cam
        p_W = self._T_WS.transformFrom(v[:3])  # p_W = T_WS p_S
        m_W = self._T_WS.rotation().rotate(v[3:6])  # m_W = R_WS m_S
        self._pending.append((t_cam, p_W, m_W / np.linalg.norm(m_W)))

    def _push_frame(self, m: Measurement) -> Pose | None:
        i = self._n
        t_i = sample_time(m)
        if not math.isfinite(t_i):
            self.skipped += 1  # a frame without a usable time: nothing to report it at
            return None
        if self._t_prev is not None and not t_i > self._t_prev:
            raise MethodError(f"evo sample at t = {t_i!r} s is not after the previous frame",
                              stream="evo", index=i)
        repeated = self._repeats.repeats("evo", m.values)
        v = clean_sample("evo", m.values) if m.valid else None
        if m.valid and (v is None or repeated):
            self.skipped += 1  # a bad or frozen sample: this frame is untracked
            v = None
        T_VB = None
        if v is not None:
            q = v[3:7]
            T_VC = gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), v[:3] / self._scale)
            T_VB = T_VC.compose(self._T_CB)  # T_VB = T_VC(t / s) T_BC^-1
        R_np = p_np = None
        if T_VB is not None:
            R_np, p_np = T_VB.rotation().matrix(), np.array(T_VB.translation())
        inc_ok, span = self._track.step(t_i, R_np, p_np)
        span = _span_of(span, self.config)
        self.n_jumps = self._track.n_jumps
        rv, tr, ok = np.zeros(3), np.zeros(3), False
        if T_VB is not None and self._T_VB_prev is not None and inc_ok:
            d = self._T_VB_prev.between(T_VB)  # dT_i = T_VB(i-1)^-1 T_VB(i)
            rv, tr, ok = gtsam.Rot3.Logmap(d.rotation()), np.array(d.translation()), True
        self._guard.frame(t_i, R_np, p_np)
        mags = self._release(i, t_i, rv, tr)
        takeback, self._guard.new_stuck = self._guard.new_stuck, None
        if self._first is None and mags:
            self._first = mags[0]
        fr = _Frame(i, 0.0 if self._t_prev is None else t_i - self._t_prev, rv, tr, ok, mags,
                    span, takeback)
        self._T_VB_prev, self._t_prev, self._n = T_VB, t_i, i + 1
        if not self._started:
            if self._first is None:
                self._held.append(fr)
                return None
            self._started = True
            for held in self._held:
                self._engine.add_frame(held, self._first)
            self._held = []
        pose = self._engine.add_frame(fr, self._first)
        return Pose(np.array(pose.translation()),
                    Rotation.from_quat(pose.rotation().toQuaternion().coeffs()))

    def _factor(self, frame: int, beta: float, to_next: bool, rv: np.ndarray, tr: np.ndarray,
                p_W: np.ndarray, m_W: np.ndarray, weight: float, t_s: float) -> _MagFactor:
        """One sample's factor; the same equations as :func:`_compensation`, with gtsam."""
        if to_next:  # D = (Exp(-(1 - beta) w), -(1 - beta) R^T t)
            R_D = gtsam.Rot3.Expmap((beta - 1.0) * rv)
            t_D = (beta - 1.0) * gtsam.Rot3.Expmap(-rv).rotate(tr)
        else:  # D = (Exp(beta w), beta t)
            R_D = gtsam.Rot3.Expmap(beta * rv)
            t_D = beta * tr
        return _MagFactor(frame, p_W, m_W, t_D + R_D.rotate(self._p_BM), R_D.rotate(self._m_B),
                          weight, t_s)

    def _release(self, i: int, t_i: float, rv: np.ndarray, tr: np.ndarray
                 ) -> tuple[_MagFactor, ...]:
        """The pending magnetic samples with t_cam <= t_i, as factors released at frame i.

        Each is attached as :func:`associate_magnetic` does, to its own bracket of frames
        (t_{k-1}, t_k]: for on-time samples k = i; a sample that arrived late (its camera time
        before t_{i-1}, e.g. when measurements are merged by raw timestamps) goes to the old
        frames it belongs to, as a factor added now.
        """
        self._times.append(t_i)
        self._incs.append((rv, tr))
        if not self._pending:
            return ()
        ready = sorted((s for s in self._pending if s[0] <= t_i), key=lambda s: s[0])
        self._pending = [s for s in self._pending if s[0] > t_i]
        out: list[_MagFactor] = []
        assoc = self.config.association
        for t_s, p_W, m_W in self._guard.samples(ready):
            k = bisect.bisect_left(self._times, t_s)  # first frame with t_k >= t_s
            if k == 0:  # before the first frame: attach uncompensated, or drop
                if self._times[0] - t_s <= self.config.max_lead_s:
                    out.append(self._factor(0, 1.0, True, np.zeros(3), np.zeros(3), p_W, m_W,
                                            1.0, t_s))
                continue
            t_a, t_b = self._times[k - 1], self._times[k]
            beta = (t_s - t_a) / (t_b - t_a)
            w, t = self._incs[k]
            if assoc is MagAssociation.NEXT_FRAME:
                out.append(self._factor(k, beta, True, w, t, p_W, m_W, 1.0, t_s))
            elif assoc is MagAssociation.NEAREST:
                nxt = beta >= 0.5
                out.append(self._factor(k if nxt else k - 1, beta, nxt, w, t, p_W, m_W, 1.0,
                                        t_s))
            else:  # INTERPOLATE: (1 - beta) on X(k-1), beta on X(k); ordered prev, next
                if beta < 1.0:
                    out.append(self._factor(k - 1, beta, False, w, t, p_W, m_W, 1.0 - beta,
                                            t_s))
                out.append(self._factor(k, beta, True, w, t, p_W, m_W, beta, t_s))
        return tuple(out)




# --- oracle noise (tests and benchmarks) ----------------------------------------------------
def oracle_noise(recordings: Sequence[Recording], calibration: Calibration) -> NoiseModel:
    """Robust noise levels from residuals against ground truth (tests, benchmarks, diagnostics).

    The sigmas are 1.4826 * median |r| (inlier levels, as a robust fitter reports them; the
    graph's Huber kernel handles the outliers): EVO per-frame increment residual
    ``Log(dT_gt^-1 dT_evo)`` per axis, magnetic position residual ``p_WM - (p_WB + R_WB p_BM)``
    per axis and axis angle ``angle(m_W, R_WB m_B) / sqrt(2)`` per tangent axis, the ground truth
    interpolated at the samples' camera times. Registered methods use the noise of their own
    calibration (:func:`baselines.calibration.calibrate`), never this.
    """
    rot, trans, pos, ang = [], [], [], []
    for r in recordings:
        if r.gt is None:
            raise MethodError("oracle noise needs ground truth", recording=r.name)
        prep = prepare(r, calibration)
        ev, gt = prep.evo, r.gt.poses
        ok = ev.inc_valid[1:]
        if ok.any():
            d = (gt[:-1].inv() @ gt[1:])[ok].inv() @ ev.inc[1:][ok]
            rot.append(d.rotation.as_rotvec().ravel())
            trans.append(np.asarray(d.translation).ravel())
        mg = prep.mag
        v = mg.valid & (mg.t_cam >= r.gt.t[0]) & (mg.t_cam <= r.gt.t[-1])
        if v.any():
            T = interpolate_poses(r.gt.t, gt, mg.t_cam[v])
            pos.append((mg.p_WM[v] - T.apply(calibration.p_BM_m)).ravel())
            ang.append(angle_between(mg.m_W[v], T.rotation.apply(calibration.m_B)) / math.sqrt(2))

    def sigma(parts: list[np.ndarray], default: float) -> float:
        if not parts:
            return default
        return float(1.4826 * np.median(np.abs(np.concatenate(parts))))

    d = NoiseModel()
    return NoiseModel(sigma(trans, d.evo_trans_m), sigma(rot, d.evo_rot_rad),
                      sigma(pos, d.mag_pos_m), sigma(ang, d.mag_axis_rad))


# --- speed ------------------------------------------------------------------------------------
def bench_graph(recording: Recording, *, calibration: Calibration | None = None,
                config: GraphConfig | Mapping[str, Any] | None = None,
                initial_pose: Pose | None = None, repeats: int = 3) -> dict[str, Any]:
    """Time graph-batch, graph-isam2 and the streaming form on one recording (best of repeats).

    The calibration defaults to the simulator's truth with :func:`oracle_noise` when the
    recording has one, else nominal;
    the initial pose to the ground truth's first pose when there is one. Returns seconds and
    milliseconds under self-describing keys, plus the recorded duration for an x-real-time ratio.
    """
    if calibration is None:
        if recording.truth is None or recording.gt is None:
            calibration = Calibration.nominal()
        else:
            calibration = Calibration.from_truth([recording])
            calibration = calibration.with_(noise=oracle_noise([recording], calibration))
    if initial_pose is None and recording.gt is not None:
        initial_pose = recording.gt.poses[0]
    cfg = GraphConfig.from_any(config)
    test = recording.stripped()
    n = len(test)
    batch = GraphBatch(cfg, calibration=calibration)
    isam = GraphISAM2(cfg, calibration=calibration)
    out: dict[str, Any] = {"recording": recording.name, "n_frames": n,
                           "n_mag_samples": int(test.mag.n_valid),
                           "duration_s": float(test.evo.t[-1] - test.evo.t[0])}
    best: dict[str, float] = {}

    def keep(key: str, value: float) -> None:
        best[key] = min(best.get(key, math.inf), value)

    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        inp = batch.inputs(test)
        t1 = time.perf_counter()
        graph, values = batch.build(inp, initial_pose)
        t2 = time.perf_counter()
        e = batch.estimate(test, initial_pose=initial_pose)
        keep("batch_prepare_s", t1 - t0)
        keep("batch_build_s", t2 - t1)
        keep("batch_total_s", e.runtime_s)
        out["batch_lm_iterations"] = e.info["lm_iterations"]
        out["n_factors"] = int(graph.size())
        ei = isam.estimate(test, initial_pose=initial_pose)
        if ei.runtime_s < best.get("isam2_total_s", math.inf):
            out.update({"isam2_" + k: ei.info[k] for k in (
                "update_ms_mean", "update_ms_p99", "update_ms_max", "update_cpu_ms_mean",
                "update_cpu_ms_p99")})
        keep("isam2_total_s", ei.runtime_s)
        clock = clock_for(calibration, test)
        measurements = recording_measurements(test, clock)
        stream = isam.stream(initial_pose=initial_pose, recording=test)
        t3 = time.perf_counter()
        for m in measurements:
            stream.push(m)
        keep("stream_total_s", time.perf_counter() - t3)
    out.update(best)
    out["batch_solve_s"] = out["batch_total_s"] - out["batch_prepare_s"] - out["batch_build_s"]
    out["isam2_ms_per_frame"] = 1e3 * out["isam2_total_s"] / n
    out["stream_ms_per_frame"] = 1e3 * out["stream_total_s"] / n
    return out

