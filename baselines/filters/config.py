"""Options of the ``ekf`` and ``ukf`` fusers (the filter: baselines/filters/__init__.py)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from fusionlab.errors import ConfigError
from fusionlab.options import config_from

__all__ = ["FilterConfig"]


@dataclass(frozen=True)
class FilterConfig:
    """Options of the ``ekf`` and ``ukf`` fusers (sigmas of the sensors come from the
    calibration's :class:`NoiseModel`; these are the filter's own choices).

    Attributes
    ----------
    gate_probability:
        Chi-square gate on each magnetic sample: rejected if ``NIS > chi2.ppf(p, dof)``
        (dof 5, or 3 without the axis). ``None`` disables gating.
    recovery_count:
        After this many consecutive rejected samples that agree with each other, ``P`` is
        inflated and the sample applied (the filter must not lock out).
    evo_noise_scale, mag_pos_noise_scale, mag_axis_noise_scale:
        Multipliers on the NoiseModel's sigmas (EVO per frame; magnetic position, axis). The
        magnetic defaults (3, 2.5) discount the samples' information: their errors are
        systematic and time-correlated (autocorrelation ~0.9 five samples apart at 50 Hz), so
        treating them as white with the fitted sigma over-trusts them. Chosen on the benchmark's
        *training* split (EKF translational RMSE 1.40 mm at (3, 2.5), 2.09 at (3, 1), 1.86 at
        (2, 2.5), 3.26 at (1, 1)).
    use_mag_axis:
        Use the 2-D axis residual (5-DoF update); False gives a position-only 3-DoF update.
    loss_rot_sigma_rad_sqrt_s, loss_trans_sigma_m_sqrt_s:
        Process noise densities of the velocity model (tracking loss, EVO outlier frames):
        ``Q = diag(q_rot^2 dt, q_trans^2 dt)`` per axis.
    velocity_smoothing_s:
        Time constant of the exponential average of EVO twists (the velocity model's input).
    velocity_decay_s:
        Across a tracking loss the extrapolated twist decays as ``exp(-t_loss / decay)``.
    evo_outlier_rot_rad, evo_outlier_trans_m, evo_outlier_frac:
        An EVO increment deviating from the last accepted increment's rate by more than these
        (per frame spanned) plus ``frac`` times the predicted motion is an outlier frame:
        skipped, the velocity model used instead. ``inf`` disables it.
    evo_max_outlier_run:
        After this many consecutive outlier frames the EVO segment is restarted at the current
        frame (a jump EVO keeps is not an outlier but an unmarked relocalization).
    bridge_losses:
        After a tracking loss, use EVO's increment across it (EVO relocalizes in its own frame
        V, with an error) when consistent with the filter: the loss is re-filtered with it.
    reloc_rot_sigma_rad, reloc_trans_sigma_m:
        EVO's relocalization error after a loss (per axis; the simulator's cameras: 0.8-2 deg,
        0.6-1.2 mm).
    max_bridge_s:
        Longest span re-filtered (a loss, or skipped outlier frames).
    bridge_gate_probability:
        A bridging increment is rejected (a wrong relocalization) when the pose it predicts
        differs from the filter's in position and tilt by more than ``chi2.ppf(p, 5)`` (roll is
        not checked: only EVO observes it). Loose on purpose: the filter's pose after a loss
        follows the magnetic samples and their systematic errors.
    init_rot_sigma_rad, init_pos_sigma_m:
        Initial covariance at a given ``initial_pose``.
    init_roll_sigma_rad:
        Roll variance about ``m_B`` when initialising from a magnetic sample (unobservable).
    max_mag_lag_s:
        Samples older than this at the frame where they are processed are delayed
        measurements: applied through the filter's own past pose at their time (the motion
        since then compensated as a lever arm), up to ``max_delay_s`` (2 s: a magnetic clock
        test holds samples back for at most 1 s, after a 0.5 s jump); older ones are dropped.
        A replay (a bridged loss, skipped outlier frames) applies the delayed samples that
        arrived since its saved state again, each at its own time.
    recovery_min_s:
        The recovery also needs the rejected run to last this long (1 s: longer than a burst of
        a solver locked on a wrong solution; the filter, while EVO tracks, cannot become wrong
        by many sigma within a second).
    max_axis_residual_rad:
        A sample whose axis is farther than this (90 deg) from the predicted one is rejected
        outright (a flipped axis: no motion flips the capsule between samples) and never counts
        toward a recovery.
    mag_guard:
        Screen the magnetic samples with :class:`baselines.common.MagGuard` (stuck output
        against EVO's motion, magnetic clock jumps re-locked online).
    max_valid_pos_sigma_m:
        A frame whose position standard deviation (largest axis) exceeds this (10 mm) is
        reported invalid: the filter has had neither sensor for seconds and does not vouch
        for it (never while a sensor works: with magnetic samples it stays near their noise).
    stuck_takeback_s:
        When the guard finds the output stuck, the state goes back to the last frame before
        the run began (at most this long ago) and on by the motion since: the stuck samples
        used before the detection are taken back.
    ukf_alpha, ukf_beta, ukf_kappa:
        Merwe scaled sigma points; the default (1, 2, 0) puts the 12 outer points at
        ``sqrt(6) sigma`` with non-negative covariance weights.
    """

    gate_probability: float | None = 0.999
    recovery_count: int = 10
    evo_noise_scale: float = 1.0
    mag_pos_noise_scale: float = 3.0
    mag_axis_noise_scale: float = 2.5
    use_mag_axis: bool = True
    loss_rot_sigma_rad_sqrt_s: float = 0.2
    loss_trans_sigma_m_sqrt_s: float = 5.0e-3
    velocity_smoothing_s: float = 0.2
    velocity_decay_s: float = 0.5
    evo_outlier_rot_rad: float = float(np.deg2rad(1.5))
    evo_outlier_trans_m: float = 1.5e-3
    evo_outlier_frac: float = 0.3
    evo_max_outlier_run: int = 3
    bridge_losses: bool = True
    reloc_rot_sigma_rad: float = float(np.deg2rad(2.0))
    reloc_trans_sigma_m: float = 1.5e-3
    max_bridge_s: float = 10.0
    bridge_gate_probability: float = 1.0 - 1e-6
    init_rot_sigma_rad: float = float(np.deg2rad(0.1))
    init_pos_sigma_m: float = 1.0e-4
    init_roll_sigma_rad: float = 1.0
    max_mag_lag_s: float = 0.1
    recovery_min_s: float = 1.0
    max_axis_residual_rad: float = float(np.deg2rad(90.0))
    mag_guard: bool = True
    max_valid_pos_sigma_m: float = 0.01
    max_delay_s: float = 2.0
    stuck_takeback_s: float = 5.0
    ukf_alpha: float = 1.0
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0

    def __post_init__(self) -> None:
        p = self.gate_probability
        if p is not None and not 0.0 < p < 1.0:
            raise ConfigError(f"gate_probability must be in (0, 1) or None, got {p!r}")
        if self.recovery_count < 2:
            raise ConfigError(f"recovery_count must be >= 2, got {self.recovery_count}")
        for name in ("evo_noise_scale", "mag_pos_noise_scale", "mag_axis_noise_scale",
                     "velocity_smoothing_s", "velocity_decay_s", "init_rot_sigma_rad",
                     "init_pos_sigma_m", "init_roll_sigma_rad", "ukf_alpha"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"FilterConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("loss_rot_sigma_rad_sqrt_s", "loss_trans_sigma_m_sqrt_s", "max_mag_lag_s",
                     "recovery_min_s", "max_axis_residual_rad", "max_delay_s",
                     "stuck_takeback_s", "max_valid_pos_sigma_m",
                     "evo_outlier_rot_rad", "evo_outlier_trans_m", "reloc_rot_sigma_rad",
                     "reloc_trans_sigma_m", "max_bridge_s"):
            v = getattr(self, name)
            if not v >= 0:
                raise ConfigError(f"FilterConfig.{name} must be >= 0, got {v!r}")
        if self.evo_max_outlier_run < 0:
            raise ConfigError("FilterConfig.evo_max_outlier_run must be >= 0")

    @property
    def mag_dof(self) -> int:
        return 5 if self.use_mag_axis else 3

    def gate_threshold(self) -> float:
        """``chi2.ppf(gate_probability, dof)``; inf when gating is off."""
        if self.gate_probability is None:
            return math.inf
        return float(chi2.ppf(self.gate_probability, self.mag_dof))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_any(cls, config: FilterConfig | Mapping[str, Any] | None) -> FilterConfig:
        """A FilterConfig from None (defaults), a FilterConfig, or a mapping of its fields."""
        return config_from(cls, config, "FilterConfig")
