"""Variations of a simulation: a configuration or lab set-up with one factor set to a value.

How a study that varies one factor (``evaluation.sweeps``) changes the simulator without reaching
into its parameters. Each function returns a changed copy and leaves everything else as given:

- :func:`with_clock_offset`: every recording's magnetic clock offset ``t0`` set exactly;
- :func:`with_noise_scale`: the sensors' *random* errors scaled by a factor, the systematic ones
  kept;
- :func:`with_misalignment`: a lab whose hand-eye ``T_BC`` (every camera) and array pose ``T_WS``
  are off by exact magnitudes in fixed random directions;
- :func:`same_lab`: whether two configurations draw the same lab set-up for a seed.

The recordings of a changed configuration in a given lab are
:func:`fusionlab.sim.simulate.simulate_recordings`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ConfigError
from ..geometry import Pose
from .clock import OffsetSign
from .evo import CameraProfile
from .simulate import LabSetup, SimConfig, draw_lab

__all__ = [
    "MISALIGNMENT_STREAM",
    "with_clock_offset",
    "with_noise_scale",
    "scaled_camera_noise",
    "with_misalignment",
    "same_lab",
]

#: Tag of the random stream :func:`with_misalignment` draws its axes and directions from
#: (``SeedSequence([seed, MISALIGNMENT_STREAM])``; an arbitrary, fixed constant).
MISALIGNMENT_STREAM = 0x5EE9_0002


def with_clock_offset(config: SimConfig, offset_s: float) -> SimConfig:
    """``config`` with every recording's magnetic clock offset ``t0 = offset_s`` exactly.

    ``ClockParams.offset_min_abs_s = offset_max_abs_s = |offset_s|``, the sign fixed by the sign
    of ``offset_s`` (``OffsetSign.POSITIVE`` for ``offset_s >= 0``: the magnetic system started
    first). Drift, jitter and drops stay as configured, so ``truth.clock_offset_s`` equals
    ``offset_s``.
    """
    sign = OffsetSign.NEGATIVE if offset_s < 0 else OffsetSign.POSITIVE
    clock = replace(config.clock, offset_min_abs_s=abs(offset_s), offset_max_abs_s=abs(offset_s),
                    offset_sign=sign)
    return replace(config, clock=clock)


def scaled_camera_noise(cam: CameraProfile, factor: float) -> CameraProfile:
    """``cam`` with EVO's per-frame white noise and its wandering bias (its drift) scaled.

    Scaled: ``trans_noise_frac``, ``trans_noise_floor_m``, ``rot_noise_rad``, ``rot_noise_frac``,
    ``trans_bias_init``, ``trans_bias_walk_per_sqrt_m``, ``rot_bias_init_rad_per_m``,
    ``rot_bias_walk_rad_per_m_sqrt_m``. Kept: scale error, tracking losses, relocalization jumps,
    outliers.
    """
    f = factor
    return replace(
        cam,
        trans_noise_frac=f * cam.trans_noise_frac,
        trans_noise_floor_m=f * cam.trans_noise_floor_m,
        rot_noise_rad=f * cam.rot_noise_rad,
        rot_noise_frac=f * cam.rot_noise_frac,
        trans_bias_init=f * cam.trans_bias_init,
        trans_bias_walk_per_sqrt_m=f * cam.trans_bias_walk_per_sqrt_m,
        rot_bias_init_rad_per_m=f * cam.rot_bias_init_rad_per_m,
        rot_bias_walk_rad_per_m_sqrt_m=f * cam.rot_bias_walk_rad_per_m_sqrt_m,
    )


def with_noise_scale(config: SimConfig, factor: float, *, hall: bool = True,
                     evo: bool = True) -> SimConfig:
    """``config`` with the random errors of the Hall readings and / or of EVO times ``factor``.

    Hall: the white noise per reading ``HallArrayParams.noise_T``; EVO: every camera's
    :func:`scaled_camera_noise`. Systematic errors are kept: Hall gains, offsets, placement and
    tilt, the coil residual and background; EVO's scale error, tracking losses, relocalization
    jumps and outliers.
    """
    cfg = config
    if hall:
        array = replace(cfg.magnetic.array, noise_T=factor * cfg.magnetic.array.noise_T)
        cfg = replace(cfg, magnetic=replace(cfg.magnetic, array=array))
    if evo:
        cfg = replace(cfg, cameras=tuple(scaled_camera_noise(c, factor) for c in cfg.cameras))
    return cfg


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def with_misalignment(lab: LabSetup, angle_deg: float, distance_mm: float, *,
                      seed: int) -> LabSetup:
    """``lab`` with ``T_BC`` (every camera) and ``T_WS`` off by exactly ``angle_deg`` and
    ``distance_mm``: each rotated by that angle about a random axis and displaced by that distance
    in a random direction.

    The axes and directions come from their own stream of ``seed`` (:data:`MISALIGNMENT_STREAM`)
    and are the same at every magnitude (common random numbers); magnitude 0 gives identities,
    the uncalibrated methods' assumption. Array instance, magnet ``p_BM``, ``m_B`` and moment
    stay.
    """
    for what, v in (("angle_deg", angle_deg), ("distance_mm", distance_mm)):
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"misalignment {what} must be a finite number >= 0, got {v!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, MISALIGNMENT_STREAM]))
    n = len(lab.T_BC) + 1
    axes, dirs = _unit_vectors(rng, n), _unit_vectors(rng, n)
    angle, dist = math.radians(angle_deg), 1e-3 * distance_mm

    def pose(i: int) -> Pose:
        return Pose(dist * dirs[i], Rotation.from_rotvec(angle * axes[i]))

    return replace(lab, T_WS=pose(0), T_BC=tuple(pose(i + 1) for i in range(n - 1)))


def _lab_key(config: SimConfig, seed: int) -> tuple[bytes, ...]:
    """The bytes of a lab set-up: equal keys, same lab."""
    lab = draw_lab(config, seed)
    arrays = [np.r_[p.translation, p.rotation.as_quat()] for p in (lab.T_WS, *lab.T_BC)]
    arrays += [lab.p_BM_m, lab.m_B, np.array([lab.moment_Am2]), lab.array.true_positions_S,
               lab.array.true_axes_S, lab.array.gains, lab.array.offsets_T,
               lab.array.coil_gain_true_T_per_A]
    return tuple(np.ascontiguousarray(x, dtype=np.float64).tobytes() for x in arrays)


def same_lab(a: SimConfig, b: SimConfig, seed: int) -> bool:
    """Whether ``a`` and ``b`` draw the same lab set-up for ``seed`` (:func:`draw_lab`: array
    instance, ``T_WS``, every ``T_BC``, ``p_BM``, ``m_B``, moment), bit for bit."""
    return _lab_key(a, seed) == _lab_key(b, seed)
