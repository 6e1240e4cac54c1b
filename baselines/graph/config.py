"""The options of the factor-graph fusers: :class:`GraphConfig` and its enums (docs/architecture.md,
section 2)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Any

from fusionlab.errors import ConfigError
from fusionlab.options import config_from

from ..common import MAX_RATE_RAD_S, MAX_SPEED_M_S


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
        An EVO increment faster than this (0.1 m/s, 90 deg/s; :data:`baselines.common
        .MAX_RATE_RAD_S`: the benchmark's ground truth turns faster in 0.1-0.2 % of its frames)
        is an unflagged relocalization jump: treated as a tracking break (a bridge factor
        instead of the increment).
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

    def evo_sigmas(self, noise: Any) -> tuple[float, float]:
        """1-sigma (rotation rad, translation m) of one EVO increment: the calibration's
        per-frame noise (``noise``: its :class:`~baselines.calibration.types.NoiseModel`)
        times ``evo_sigma_scale``."""
        return (noise.evo_rot_rad * self.evo_sigma_scale,
                noise.evo_trans_m * self.evo_sigma_scale)

    def to_dict(self) -> dict[str, Any]:
        return {k: (v.value if isinstance(v, Enum) else v) for k, v in asdict(self).items()}
