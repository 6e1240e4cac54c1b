"""The magnetic localization system's clock, and the instants of its samples.

The camera clock is the reference (motion capture was synchronised with the camera,
docs/conventions.md). The magnetic system runs on its own clock::

    t_mag = t0 + (1 + drift) * t_cam + jitter

with an offset ``t0`` and a drift drawn per recording. Its samples are triggered on a regular
grid of its own clock, ``k / rate``; each sample's *timestamp* carries a jitter (host-side
time-stamping latency), and some samples never arrive (dropped singly or in bursts). The truth a
simulator needs is the camera-clock instant of each sample, where the ground truth is evaluated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = [
    "ClockParams",
    "MagSampleTimes",
    "MagneticClock",
    "OffsetSign",
    "draw_magnetic_clock",
    "magnetic_sample_times",
]

# Jitter draws are truncated at this many standard deviations: keeps timestamps increasing.
_JITTER_TRUNCATION = 4.0


class OffsetSign(Enum):
    """Which system's clock is ahead at the camera's first frame."""

    POSITIVE = "positive"  # t0 > 0: the magnetic system started first
    NEGATIVE = "negative"  # t0 < 0: the camera started first
    EITHER = "either"  # each with probability 1/2


@dataclass(frozen=True)
class ClockParams:
    """How the magnetic clock and its sampling are drawn for one recording."""

    rate_hz: float = 50.0  # the paper: "50 Hz data coming from magnetic sensors"
    offset_min_abs_s: float = 0.020  # |t0| >= 20 ms: separate software starts (DESIGN: tens of ms)
    offset_max_abs_s: float = 0.120  # |t0| <= 120 ms: a few camera frames at most
    offset_sign: OffsetSign = OffsetSign.EITHER  # two hand-started systems: either may lead
    drift_max: float = 50e-6  # |drift| <= 50 ppm: a common crystal oscillator's tolerance
    jitter_rms_s: float = 0.3e-3  # 0.3 ms rms: USB / serial time-stamping latency
    drop_prob: float = 0.015  # 1.5 % of samples lost singly (bus errors, failed reads)
    burst_rate_per_min: float = 0.5  # a burst of consecutive drops every ~2 min (host stalls)
    burst_len_min: int = 5  # bursts drop 5 ... (0.1 s at 50 Hz)
    burst_len_max: int = 25  # ... to 25 consecutive samples (0.5 s)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if not 0.0 <= self.offset_min_abs_s <= self.offset_max_abs_s:
            raise ValueError(
                "offsets must satisfy 0 <= offset_min_abs_s <= offset_max_abs_s, got "
                f"{self.offset_min_abs_s} and {self.offset_max_abs_s}"
            )
        if not isinstance(self.offset_sign, OffsetSign):
            raise ValueError(f"offset_sign must be an OffsetSign, got {self.offset_sign!r}")
        if not 0.0 <= self.drift_max < 1e-2:
            raise ValueError(f"drift_max must be in [0, 1e-2), got {self.drift_max}")
        if not self.jitter_rms_s >= 0.0:
            raise ValueError(f"jitter_rms_s must be >= 0, got {self.jitter_rms_s}")
        if 2.0 * _JITTER_TRUNCATION * self.jitter_rms_s >= 1.0 / self.rate_hz:
            raise ValueError(
                f"jitter_rms_s ({self.jitter_rms_s} s) is too large for {self.rate_hz} Hz: "
                f"timestamps must stay increasing (need 8 * jitter < period)"
            )
        if not 0.0 <= self.drop_prob < 1.0:
            raise ValueError(f"drop_prob must be in [0, 1), got {self.drop_prob}")
        if not self.burst_rate_per_min >= 0.0:
            raise ValueError(f"burst_rate_per_min must be >= 0, got {self.burst_rate_per_min}")
        if not 1 <= self.burst_len_min <= self.burst_len_max:
            raise ValueError(
                "burst lengths must satisfy 1 <= burst_len_min <= burst_len_max, got "
                f"{self.burst_len_min} and {self.burst_len_max}"
            )


@dataclass(frozen=True)
class MagneticClock:
    """The affine map between the camera clock and the magnetic clock of one recording."""

    offset_s: float  # t0: magnetic-clock reading at camera time 0
    drift: float  # dimensionless rate error (1 ppm = 1e-6)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset_s) and math.isfinite(self.drift)):
            raise ValueError(
                f"offset_s and drift must be finite, got {self.offset_s}, {self.drift}"
            )
        if not abs(self.drift) < 1e-2:
            raise ValueError(f"|drift| must be < 1e-2, got {self.drift}")

    def to_mag(self, t_cam: np.ndarray | float) -> np.ndarray:
        """t_mag = t0 + (1 + drift) t_cam (no jitter: that is per sample)."""
        return self.offset_s + (1.0 + self.drift) * np.asarray(t_cam, dtype=np.float64)

    def to_cam(self, t_mag: np.ndarray | float) -> np.ndarray:
        """t_cam = (t_mag - t0) / (1 + drift), the inverse of :meth:`to_mag`."""
        return (np.asarray(t_mag, dtype=np.float64) - self.offset_s) / (1.0 + self.drift)


@dataclass(frozen=True, eq=False)
class MagSampleTimes:
    """The magnetic samples of one recording that arrived, on both clocks."""

    t_mag: np.ndarray  # (M,) timestamps on the magnetic clock: k / rate + jitter, increasing
    t_cam: np.ndarray  # (M,) true camera-clock instants of the samples, within [0, duration]
    grid_index: np.ndarray  # (M,) int: k of each sample on the magnetic clock's grid
    clock: MagneticClock  # the recording's clock map
    n_dropped: int  # samples inside the recording that were dropped (singly or in bursts)


def draw_magnetic_clock(params: ClockParams, rng: np.random.Generator) -> MagneticClock:
    """Draw one recording's offset t0 and drift from ``params``."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    magnitude = rng.uniform(params.offset_min_abs_s, params.offset_max_abs_s)
    u_sign = rng.uniform()
    if params.offset_sign is OffsetSign.POSITIVE:
        sign = 1.0
    elif params.offset_sign is OffsetSign.NEGATIVE:
        sign = -1.0
    else:
        sign = 1.0 if u_sign < 0.5 else -1.0
    drift = rng.uniform(-params.drift_max, params.drift_max)
    return MagneticClock(offset_s=float(sign * magnitude), drift=float(drift))


def magnetic_sample_times(
    duration_s: float,
    params: ClockParams,
    rng: np.random.Generator,
    clock: MagneticClock | None = None,
) -> MagSampleTimes:
    """Draw the magnetic samples of a recording lasting ``duration_s`` on the camera clock.

    Samples are triggered at ``t_mag = k / rate`` on the magnetic clock for every integer k >= 0
    whose instant ``to_cam(k / rate)`` lies in ``[0, duration_s]``; their timestamps get the
    jitter (so ``t_mag - clock.to_mag(t_cam)`` is the jitter of each sample); the
    dropped ones are removed. ``clock`` fixes the clock map instead of drawing it (tests, faults).
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s}")
    if not isinstance(params, ClockParams):
        raise ValueError(f"params must be ClockParams, got {type(params).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    drawn = draw_magnetic_clock(params, rng)  # drawn even if unused: same stream either way
    clk = drawn if clock is None else clock
    if not isinstance(clk, MagneticClock):
        raise ValueError(f"clock must be a MagneticClock, got {type(clk).__name__}")

    # Grid k / rate on the magnetic clock, restricted to camera instants in [0, duration]. The
    # magnetic clock reads 0 when that system starts, so k >= 0: if the camera started first
    # (t0 < 0) the magnetic stream begins |t0| late.
    rate = params.rate_hz
    k_lo = max(math.ceil(float(clk.to_mag(0.0)) * rate - 1e-9), 0)
    k_hi = math.floor(float(clk.to_mag(duration_s)) * rate + 1e-9)
    k = np.arange(k_lo, k_hi + 1, dtype=np.int64)
    t_grid = k / rate
    t_cam = np.clip(clk.to_cam(t_grid), 0.0, duration_s)  # clip: round-off at the ends only
    n = k.size

    # Per-sample draws, in a fixed order.
    jitter = (
        np.clip(rng.standard_normal(n), -_JITTER_TRUNCATION, _JITTER_TRUNCATION)
        * params.jitter_rms_s
    )
    dropped = rng.uniform(size=n) < params.drop_prob  # single drops
    # Bursts: Poisson number over the recording, uniform start, uniform length.
    n_bursts = int(rng.poisson(params.burst_rate_per_min / 60.0 * duration_s))
    starts = rng.integers(0, max(n, 1), size=n_bursts)
    lengths = rng.integers(params.burst_len_min, params.burst_len_max + 1, size=n_bursts)
    for s0, ln in zip(starts, lengths, strict=True):
        dropped[s0 : s0 + ln] = True

    keep = ~dropped
    t_mag = t_grid[keep] + jitter[keep]  # timestamp = trigger instant + time-stamping jitter
    out = {"t_mag": t_mag, "t_cam": t_cam[keep], "grid_index": k[keep]}
    for arr in out.values():
        arr.setflags(write=False)
    return MagSampleTimes(clock=clk, n_dropped=int(dropped.sum()), **out)
