"""Stomach workspaces and the ground-truth trajectories of the capsule (frame B in frame W).

The paper records three kinds of motion in five pig stomachs (Turan et al., section "Results"):
slow incremental translations and rotations; comprehensive scans with many local loop closures;
fast, complex rotations and translations. We generate each kind as a continuous-time trajectory
that can be evaluated at *any* instant, since the magnetic samples (50 Hz, own clock) fall
between the camera frames (25 or 30 Hz).

Frames and conventions (docs/conventions.md, "Frames"): W is the motion-capture world frame,
z_W up, its origin near the workspace; the Hall-sensor array lies above the workspace, at
``z_W = center_W_m[2] + depth_below_array_m``. B is the capsule body, z_B along the capsule's long
axis. Positions are in metres, times in seconds, angles in radians.

Construction of a trajectory:

* position: a uniform cubic B-spline (C2). Every control point lies inside the stomach ellipsoid
  shrunk by :data:`FILL_FRACTION`; a B-spline lies in the convex hull of its control points and the
  ellipsoid is convex, so the whole curve stays strictly inside (no post-hoc check needed);
* orientation: ``R_WB = Rz(yaw) Ry(pi/2 - pitch) Rz(roll)`` at key times, interpolated by
  :class:`scipy.spatial.transform.RotationSpline` (continuous angular rate and acceleration).
  z_B then points along ``[cos(pitch) cos(yaw), cos(pitch) sin(yaw), sin(pitch)]``; roll about z_B
  varies, so a 5-DoF magnetic sensor cannot see it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline
from scipy.spatial.transform import Rotation, RotationSpline

__all__ = [
    "FILL_FRACTION",
    "STOMACHS",
    "TRAJECTORY_PROFILES",
    "AngularVelocityFrame",
    "SmoothTrajectory",
    "Stomach",
    "TrajectoryKind",
    "TrajectoryProfile",
    "generate_trajectory",
]

# Control points stay within this fraction of the ellipsoid's normalized radius: a capsule of
# ~10 mm x 25 mm (typical size) keeps its centre ~5 mm or more from the stomach wall.
FILL_FRACTION = 0.8

# Times may overshoot [0, duration] by this much (float round-off of k / rate grids).
_TIME_TOLERANCE_S = 1e-9


# ----------------------------------------------------------------------------------------------
# Workspace
# ----------------------------------------------------------------------------------------------


def _as_vec3(value: object, name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Stomach:
    """One stomach workspace: an axis-aligned ellipsoid in W, below the Hall-sensor array.

    The ellipsoid's long axis is x_W; ``semi_axes_m`` are half of the total extents.
    """

    index: int  # 1-based id of the stomach, as in the benchmark's recording names
    center_W_m: np.ndarray  # (3,) centre of the workspace in W; W's origin is near it
    semi_axes_m: np.ndarray  # (3,) half-extents along x_W, y_W, z_W (DESIGN: ~100 x 60 x 50 mm)
    depth_below_array_m: float  # array plane to workspace centre, along z_W (array above)
    texture: float  # EVO noise multiplier: 1 nominal, > 1 poorer (smooth, wet, less textured)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_W_m", _as_vec3(self.center_W_m, "center_W_m"))
        object.__setattr__(self, "semi_axes_m", _as_vec3(self.semi_axes_m, "semi_axes_m"))
        if np.any(self.semi_axes_m <= 0.0):
            raise ValueError(f"semi_axes_m must be positive, got {self.semi_axes_m}")
        if not (math.isfinite(self.depth_below_array_m) and self.depth_below_array_m > 0.0):
            raise ValueError(f"depth_below_array_m must be > 0, got {self.depth_below_array_m}")
        if self.depth_below_array_m <= self.semi_axes_m[2]:
            raise ValueError(
                f"depth_below_array_m ({self.depth_below_array_m}) must exceed the vertical "
                f"semi-axis ({self.semi_axes_m[2]}): the workspace lies entirely below the array"
            )
        if not (math.isfinite(self.texture) and self.texture > 0.0):
            raise ValueError(f"texture must be > 0, got {self.texture}")

    @property
    def array_height_W_m(self) -> float:
        """z_W of the sensor array's plane."""
        return float(self.center_W_m[2] + self.depth_below_array_m)

    def normalized_radius(self, points_W_m: np.ndarray) -> np.ndarray:
        """Ellipsoidal radius of each point: < 1 inside, 1 on the wall. Shape (N,)."""
        p = np.asarray(points_W_m, dtype=np.float64).reshape(-1, 3)
        # r = || (p - c) / a ||
        return np.linalg.norm((p - self.center_W_m) / self.semi_axes_m, axis=1)

    def contains(self, points_W_m: np.ndarray) -> np.ndarray:
        """Whether each point is strictly inside the ellipsoid. Shape (N,) bool."""
        return self.normalized_radius(points_W_m) < 1.0


# Five stomachs that differ in size (+-10 % around 100 x 60 x 50 mm), in how they lie on the bench
# (centre offsets of a few mm), in depth below the array (55-75 mm, so the capsule spans about
# 35-95 mm: the range where Son et al. 2016 report mm-level magnetic localization), and in
# mucosal texture (0.8-1.4: EVO noise differs between stomachs, Turan et al. 2017).
STOMACHS: tuple[Stomach, ...] = (
    Stomach(1, (0.000, 0.000, 0.000), (0.050, 0.030, 0.025), 0.060, 1.0),
    Stomach(2, (0.003, -0.002, 0.001), (0.054, 0.028, 0.024), 0.055, 0.8),
    Stomach(3, (-0.002, 0.003, -0.001), (0.047, 0.032, 0.026), 0.065, 1.2),
    Stomach(4, (0.001, 0.001, 0.002), (0.052, 0.031, 0.023), 0.070, 0.9),
    Stomach(5, (-0.003, -0.001, 0.000), (0.049, 0.029, 0.027), 0.075, 1.4),
)


# ----------------------------------------------------------------------------------------------
# Trajectory kinds and their parameters
# ----------------------------------------------------------------------------------------------


class TrajectoryKind(Enum):
    """The paper's three kinds of motion."""

    SLOW = "slow"  # uncomplicated paths with slow incremental translations and rotations
    SCAN = "scan"  # comprehensive scans with many local loop closures (revisits of places)
    FAST = "fast"  # complex paths with fast rotational and translational movements


class AngularVelocityFrame(Enum):
    """Frame in which an angular velocity is expressed."""

    BODY = "body"  # omega_B: R_WB(t + dt) = R_WB(t) Exp(omega_B dt)
    WORLD = "world"  # omega_W = R_WB omega_B: R_WB(t + dt) = Exp(omega_W dt) R_WB(t)


@dataclass(frozen=True)
class TrajectoryProfile:
    """How one kind of trajectory is drawn. Angles in radians, lengths in metres.

    Control points (positions) and key rotations share one grid of spacing ``knot_interval_s``.
    Between loops the capsule *wanders*: a correlated random walk of control points and angles.
    A *loop* is ``loop_points`` control points on a circle, traversed ``loop_repeats`` times, with
    a matching periodic orientation pattern, so places are revisited with similar views.
    """

    knot_interval_s: float  # spacing of control points and key rotations (sets the smoothness)
    step_m: float  # rms wander step between control points; mean speed ~ step / interval
    step_persistence: float  # correlation of successive wander steps, in [0, 1)
    yaw_step_rad: float  # rms change of yaw per key (wander)
    pitch_std_rad: float  # stationary std of pitch (elevation of z_B), mean-reverting to 0
    pitch_max_rad: float  # pitch clipped to +-this (the axis is mostly horizontal-ish)
    roll_step_rad: float  # rms change of roll about z_B per key (wander)
    angle_persistence: float  # correlation of successive angle steps, in [0, 1)
    loop_fraction: float  # fraction of control points spent in loops (0: no loops)
    loop_points: int  # control points per loop turn (a turn lasts loop_points * interval)
    loop_radius_m: tuple[float, float]  # loop radius drawn uniformly in this range
    loop_repeats: tuple[int, int]  # turns per loop, drawn uniformly in [lo, hi]
    loop_angle_amp_rad: float  # amplitude of the periodic yaw / pitch / roll swing in a loop
    revisit_prob: float  # probability that a new loop returns to an earlier loop's site
    repeat_jitter_m: float  # control-point scatter between turns (actuation repeatability)
    wander_between_loops: tuple[int, int]  # wander steps between loops, uniform in [lo, hi]


# Speeds of a magnetically actuated capsule (our reading, not a measured source: demonstrations of
# magnetic capsule actuation, e.g. Son et al. 2017, inspect at a few mm/s and reposition at
# ~10-30 mm/s; the external field turns the capsule at tens of deg/s at most, since faster
# turns lose the capsule's contact with the mucosa and blur the images).
# Measured means over 100 s, 10 seeds, the 5 stomachs (99th percentile in brackets):
# SLOW 2.4 (4.7) mm/s, 5 (11) deg/s; SCAN 6 (10) mm/s, 15 (23) deg/s;
# FAST 14 (28) mm/s, 39 (85) deg/s.
TRAJECTORY_PROFILES: dict[TrajectoryKind, TrajectoryProfile] = {
    TrajectoryKind.SLOW: TrajectoryProfile(
        knot_interval_s=2.0,  # gentle, incremental: one new control point every 2 s
        step_m=0.006,  # ~2.5 mm/s: slow inspection speed
        step_persistence=0.6,  # incremental: keeps going roughly the same way
        yaw_step_rad=math.radians(6.0),  # ~3-5 deg/s: slow incremental rotations
        pitch_std_rad=math.radians(12.0),  # axis mostly horizontal, tilting by ~10-25 deg
        pitch_max_rad=math.radians(40.0),  # a capsule resting on the mucosa rarely tilts more
        roll_step_rad=math.radians(6.0),  # roll wanders as much as yaw: unobservable to 5-DoF
        angle_persistence=0.6,  # incremental rotations keep their sense for a few keys
        loop_fraction=0.0,  # no deliberate loops
        loop_points=6,  # unused (no loops)
        loop_radius_m=(0.006, 0.010),  # unused (no loops)
        loop_repeats=(2, 3),  # unused (no loops)
        loop_angle_amp_rad=0.0,  # unused (no loops)
        revisit_prob=0.0,  # unused (no loops)
        repeat_jitter_m=0.0,  # unused (no loops)
        wander_between_loops=(4, 8),  # unused (no loops)
    ),
    TrajectoryKind.SCAN: TrajectoryProfile(
        knot_interval_s=1.0,  # a loop turn of 6 points takes ~6 s
        step_m=0.008,  # ~8 mm/s transits between scan sites (loops ~6 mm/s)
        step_persistence=0.7,  # transits go somewhere, they do not dither
        yaw_step_rad=math.radians(8.0),  # re-aiming the camera between sites
        pitch_std_rad=math.radians(15.0),  # scans look up and down more than slow paths
        pitch_max_rad=math.radians(45.0),  # tilts up to tens of degrees
        roll_step_rad=math.radians(8.0),  # roll drifts between sites
        angle_persistence=0.5,  # moderate
        loop_fraction=0.75,  # "comprehensive scans with many local loop closures"
        loop_points=6,  # six control points make a round loop with a cubic B-spline
        loop_radius_m=(0.007, 0.012),  # local loops of ~15-25 mm diameter around a site
        loop_repeats=(2, 3),  # each place is passed 2-3 times: local loop closures
        loop_angle_amp_rad=math.radians(12.0),  # the view sweeps +-12 deg around the site
        revisit_prob=0.35,  # some scans return to an earlier site: global loop closures
        repeat_jitter_m=0.0003,  # 0.3 mm: repeatability of magnetic actuation
        wander_between_loops=(1, 3),  # short transits between sites
    ),
    TrajectoryKind.FAST: TrajectoryProfile(
        knot_interval_s=0.5,  # brisk changes of direction
        step_m=0.0095,  # ~14 mm/s mean, peaks ~30 mm/s (fast positioning)
        step_persistence=0.4,  # "complex": frequent changes of direction
        yaw_step_rad=math.radians(11.0),  # tens of deg/s (external magnet swings the capsule)
        pitch_std_rad=math.radians(20.0),  # larger tilts than the slow kinds
        pitch_max_rad=math.radians(50.0),  # still away from the Euler singularity at 90 deg
        roll_step_rad=math.radians(11.0),  # fast roll too
        angle_persistence=0.4,  # complex, fast-changing rotations
        loop_fraction=0.0,  # no deliberate loops
        loop_points=6,  # unused (no loops)
        loop_radius_m=(0.006, 0.010),  # unused (no loops)
        loop_repeats=(2, 3),  # unused (no loops)
        loop_angle_amp_rad=0.0,  # unused (no loops)
        revisit_prob=0.0,  # unused (no loops)
        repeat_jitter_m=0.0,  # unused (no loops)
        wander_between_loops=(4, 8),  # unused (no loops)
    ),
}


# ----------------------------------------------------------------------------------------------
# The continuous-time trajectory
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SmoothTrajectory:
    """Continuous-time pose of B in W over ``[0, duration_s]`` (camera clock).

    Position is a C2 cubic spline, orientation a :class:`RotationSpline`. All methods take any
    array of times inside ``[0, duration_s]`` and return one row per time.
    """

    duration_s: float  # length of the trajectory; times run from 0
    position_spline: BSpline  # p_WB(t), vector-valued cubic spline (C2)
    rotation_spline: RotationSpline  # R_WB(t)
    kind: TrajectoryKind | None = None  # how it was drawn; None for imported trajectories
    stomach_index: int | None = None  # Stomach.index it was drawn in; None if imported

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")

    @classmethod
    def from_samples(
        cls,
        t_s: np.ndarray,
        positions_W_m: np.ndarray,
        rotations_WB: Rotation,
    ) -> SmoothTrajectory:
        """Interpolate sampled poses (e.g. an imported TUM ground truth) with C2 splines.

        ``t_s`` must start at 0 and increase strictly; at least 4 samples.
        """
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        p = np.asarray(positions_W_m, dtype=np.float64)
        if t.size < 4:
            raise ValueError(f"need at least 4 samples to build a cubic spline, got {t.size}")
        if p.shape != (t.size, 3) or len(rotations_WB) != t.size:
            raise ValueError(
                f"shapes do not match: t {t.shape}, positions {p.shape}, "
                f"rotations {len(rotations_WB)}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("times and positions must be finite")
        if t[0] != 0.0:
            raise ValueError(f"t_s must start at 0 (shift the timestamps), got t_s[0] = {t[0]}")
        if np.any(np.diff(t) <= 0.0):
            bad = int(np.argmax(np.diff(t) <= 0.0)) + 1
            raise ValueError(f"t_s must increase strictly; index {bad} does not")
        return cls(
            duration_s=float(t[-1]),
            position_spline=make_interp_spline(t, p, k=3),  # not-a-knot cubic: C2
            rotation_spline=RotationSpline(t, rotations_WB),
        )

    def _times(self, t: np.ndarray | float) -> np.ndarray:
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(tt)):
            raise ValueError("times must be finite")
        lo, hi = -_TIME_TOLERANCE_S, self.duration_s + _TIME_TOLERANCE_S
        if tt.size and (tt.min() < lo or tt.max() > hi):
            raise ValueError(
                f"times must lie in [0, {self.duration_s}] s, got range [{tt.min()}, {tt.max()}] s"
            )
        return np.clip(tt, 0.0, self.duration_s)

    def positions(self, t: np.ndarray | float) -> np.ndarray:
        """p_WB(t): position of the body origin in W, (N, 3) metres."""
        return self.position_spline(self._times(t))

    def velocities(self, t: np.ndarray | float) -> np.ndarray:
        """dp_WB/dt in W, (N, 3) m/s."""
        return self.position_spline(self._times(t), nu=1)

    def accelerations(self, t: np.ndarray | float) -> np.ndarray:
        """d2p_WB/dt2 in W, (N, 3) m/s^2 (continuous: the spline is C2)."""
        return self.position_spline(self._times(t), nu=2)

    def rotations(self, t: np.ndarray | float) -> Rotation:
        """R_WB(t): orientation of B in W, N rotations."""
        return self.rotation_spline(self._times(t))

    def angular_velocities(
        self,
        t: np.ndarray | float,
        frame: AngularVelocityFrame = AngularVelocityFrame.BODY,
    ) -> np.ndarray:
        """Angular velocity of B w.r.t. W, (N, 3) rad/s; body frame (omega_B) by default."""
        tt = self._times(t)
        omega_B = np.atleast_2d(self.rotation_spline(tt, 1))
        if frame is AngularVelocityFrame.BODY:
            return omega_B
        if frame is AngularVelocityFrame.WORLD:
            return self.rotation_spline(tt).apply(omega_B)  # omega_W = R_WB omega_B
        raise ValueError(f"frame must be an AngularVelocityFrame, got {frame!r}")

    def axes_W(self, t: np.ndarray | float) -> np.ndarray:
        """z_B expressed in W (the capsule's long axis), (N, 3) unit vectors."""
        return self.rotations(t).apply([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------


def _rotations_from_angles(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> Rotation:
    # R_WB = Rz(yaw) Ry(pi/2 - pitch) Rz(roll): z_B -> [c(p) c(y), c(p) s(y), s(p)] (intrinsic ZYZ)
    return Rotation.from_euler("ZYZ", np.column_stack([yaw, 0.5 * np.pi - pitch, roll]))


@dataclass(frozen=True)
class _LoopSite:
    """A place scanned by loops: a ring of control points and a base view (internal)."""

    center_W_m: np.ndarray  # (3,) ring centre
    radius_m: float  # ring radius
    u: np.ndarray  # (3,) first unit vector spanning the ring's plane
    w: np.ndarray  # (3,) second unit vector, orthogonal to u
    angles: np.ndarray  # (3,) base [yaw, pitch, roll] of the view while scanning here


class _Builder:
    """Appends control points and key angles for one trajectory (internal)."""

    def __init__(
        self, stomach: Stomach, profile: TrajectoryProfile, rng: np.random.Generator
    ) -> None:
        self.stomach = stomach
        self.profile = profile
        self.rng = rng
        self.points: list[np.ndarray] = []
        self.angles: list[np.ndarray] = []  # [yaw, pitch, roll] per control point
        self._step = np.zeros(3)
        self._angle_step = np.zeros(3)

    # -- geometry helpers --------------------------------------------------------------------

    def _inside(self, p: np.ndarray, fill: float = FILL_FRACTION) -> np.ndarray:
        """Project p radially onto the ellipsoid shrunk to ``fill`` if it lies outside it."""
        r = float(self.stomach.normalized_radius(p)[0])
        if r <= fill:
            return p
        c = self.stomach.center_W_m
        return c + (p - c) * (fill / r)  # same ray from the centre, on the shrunk wall

    def random_interior_point(self, fill: float) -> np.ndarray:
        """Uniform point in the ellipsoid shrunk to ``fill``."""
        d = self.rng.normal(size=3)
        d /= np.linalg.norm(d)
        r = fill * self.rng.uniform() ** (1.0 / 3.0)  # uniform in volume
        return self.stomach.center_W_m + self.stomach.semi_axes_m * d * r

    def _append(self, p: np.ndarray, a: np.ndarray) -> None:
        self.points.append(self._inside(p))
        self.angles.append(a.copy())

    def _wander_angles(self, a: np.ndarray) -> np.ndarray:
        prof = self.profile
        rho = prof.angle_persistence
        sig = np.array([prof.yaw_step_rad, 0.0, prof.roll_step_rad])
        # correlated steps: s_k = rho s_{k-1} + sqrt(1 - rho^2) sigma xi
        xi = self.rng.normal(size=3)
        self._angle_step = rho * self._angle_step + math.sqrt(1 - rho**2) * sig * xi
        yaw = a[0] + self._angle_step[0]
        roll = a[2] + self._angle_step[2]
        # pitch: discrete Ornstein-Uhlenbeck around 0, theta_k = phi theta_{k-1} + sqrt(1-phi^2)
        # sigma xi, stationary std sigma = pitch_std_rad; phi = 0.8 decorrelates over ~5 keys
        phi = 0.8
        pitch = phi * a[1] + math.sqrt(1 - phi**2) * prof.pitch_std_rad * self.rng.normal()
        pitch = float(np.clip(pitch, -prof.pitch_max_rad, prof.pitch_max_rad))
        return np.array([yaw, pitch, roll])

    # -- moves -------------------------------------------------------------------------------

    def start(self) -> None:
        p0 = self.random_interior_point(0.6 * FILL_FRACTION)
        prof = self.profile
        a0 = np.array(
            [
                self.rng.uniform(-np.pi, np.pi),  # any heading
                np.clip(
                    self.rng.normal(0.0, prof.pitch_std_rad),
                    -prof.pitch_max_rad,
                    prof.pitch_max_rad,
                ),
                self.rng.uniform(-np.pi, np.pi),  # any roll
            ]
        )
        self._append(p0, a0)

    def wander(self, n_steps: int) -> None:
        prof = self.profile
        rho = prof.step_persistence
        sigma = prof.step_m / math.sqrt(3.0)  # per-axis std of an rms step of step_m
        for _ in range(n_steps):
            p = self.points[-1]
            self._step = rho * self._step + math.sqrt(1 - rho**2) * sigma * self.rng.normal(size=3)
            q = p + self._step
            if self.stomach.normalized_radius(q)[0] > FILL_FRACTION:
                # bounce: head for a random interior point, keeping the step length
                target = self.random_interior_point(0.5 * FILL_FRACTION)
                d = target - p
                self._step = d / max(np.linalg.norm(d), 1e-12) * np.linalg.norm(self._step)
                q = p + self._step
            self._append(q, self._wander_angles(self.angles[-1]))

    def transit(self, target_p: np.ndarray, target_a: np.ndarray) -> None:
        """Straight-ish move to a target pose, steps no longer than step_m / 15 deg."""
        p, a = self.points[-1], self.angles[-1]
        da = target_a - a
        da[0] = (da[0] + np.pi) % (2 * np.pi) - np.pi  # shortest way round in yaw
        da[2] = (da[2] + np.pi) % (2 * np.pi) - np.pi  # and in roll
        n = int(
            max(
                np.ceil(np.linalg.norm(target_p - p) / self.profile.step_m),
                np.ceil(np.max(np.abs(da)) / math.radians(15.0)),
                1,
            )
        )
        for i in range(1, n + 1):
            f = i / n
            self._append(p + f * (target_p - p), a + f * da)
        self._step = np.zeros(3)
        self._angle_step = np.zeros(3)

    def loop(self, site: _LoopSite, repeats: int) -> None:
        prof = self.profile
        n = prof.loop_points
        phase = 2 * np.pi * np.arange(n) / n
        ring = site.center_W_m + site.radius_m * (
            np.cos(phase)[:, None] * site.u + np.sin(phase)[:, None] * site.w
        )
        amp = prof.loop_angle_amp_rad
        swing = amp * np.column_stack([np.sin(phase), np.cos(phase), np.sin(phase + 1.0)])
        ring_angles = site.angles + swing
        a_now = self.angles[-1]
        # unwrap the ring's yaw / roll to the current angles so the transit takes the short way
        offset = np.zeros(3)
        for j in (0, 2):
            offset[j] = 2 * np.pi * np.round((a_now[j] - ring_angles[0, j]) / (2 * np.pi))
        ring_angles = ring_angles + offset
        self.transit(ring[0], ring_angles[0])
        for _ in range(repeats):
            for i in list(range(1, n)) + [0]:
                jitter = prof.repeat_jitter_m * self.rng.normal(size=3)
                self._append(ring[i] + jitter, ring_angles[i])

    def new_site(self) -> _LoopSite:
        prof = self.profile
        radius = self.rng.uniform(*prof.loop_radius_m)
        # keep the whole ring inside: centre within the ellipsoid shrunk by the radius
        fill_c = FILL_FRACTION - radius / float(np.min(self.stomach.semi_axes_m))
        center = self.random_interior_point(max(fill_c, 0.1))
        normal = self.rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        u = np.cross(normal, self.rng.normal(size=3))
        u /= np.linalg.norm(u)
        w = np.cross(normal, u)
        angles = np.array(
            [
                self.rng.uniform(-np.pi, np.pi),
                np.clip(
                    self.rng.normal(0.0, prof.pitch_std_rad),
                    -prof.pitch_max_rad + prof.loop_angle_amp_rad,
                    prof.pitch_max_rad - prof.loop_angle_amp_rad,
                ),
                self.rng.uniform(-np.pi, np.pi),
            ]
        )
        return _LoopSite(center, float(radius), u, w, angles)


def generate_trajectory(
    stomach: Stomach,
    kind: TrajectoryKind,
    duration_s: float,
    rng: np.random.Generator,
    profile: TrajectoryProfile | None = None,
) -> SmoothTrajectory:
    """Draw a ground-truth trajectory of the capsule in ``stomach``; deterministic from ``rng``.

    ``profile`` overrides :data:`TRAJECTORY_PROFILES` ``[kind]``.
    """
    if not isinstance(stomach, Stomach):
        raise ValueError(f"stomach must be a Stomach, got {type(stomach).__name__}")
    if not isinstance(kind, TrajectoryKind):
        raise ValueError(f"kind must be a TrajectoryKind, got {kind!r}")
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    prof = TRAJECTORY_PROFILES[kind] if profile is None else profile
    _check_profile(prof)

    # Uniform knots t_j = (j - 3) h: n_seg segments cover [0, n_seg h] = [0, duration].
    n_seg = max(int(math.ceil(duration_s / prof.knot_interval_s - 1e-9)), 2)
    h = duration_s / n_seg
    n_ctrl = n_seg + 3  # control points c_0 .. c_{n_seg+2}

    b = _Builder(stomach, prof, rng)
    b.start()
    sites: list[_LoopSite] = []
    while len(b.points) < n_ctrl:
        if prof.loop_fraction > 0.0 and rng.uniform() < prof.loop_fraction:
            if sites and rng.uniform() < prof.revisit_prob:
                site = sites[int(rng.integers(len(sites)))]
            else:
                site = b.new_site()
                sites.append(site)
            b.loop(site, int(rng.integers(prof.loop_repeats[0], prof.loop_repeats[1] + 1)))
            b.wander(
                int(rng.integers(prof.wander_between_loops[0], prof.wander_between_loops[1] + 1))
            )
        else:
            b.wander(1 if prof.loop_fraction == 0.0 else 2)

    ctrl = np.array(b.points[:n_ctrl])
    angles = np.array(b.angles[:n_ctrl])
    knots = (np.arange(n_ctrl + 4) - 3.0) * h
    pos = BSpline(knots, ctrl, 3, extrapolate=False)
    # Key rotation j at t = j h takes the angles of control point j + 1, whose B-spline basis
    # peaks at t = j h: the view and the place stay in step (matters for revisits).
    t_keys = np.arange(n_seg + 1) * h
    a = angles[1 : n_seg + 2]
    rot = RotationSpline(t_keys, _rotations_from_angles(a[:, 0], a[:, 1], a[:, 2]))
    return SmoothTrajectory(
        duration_s=float(duration_s),
        position_spline=pos,
        rotation_spline=rot,
        kind=kind,
        stomach_index=stomach.index,
    )


def _check_profile(p: TrajectoryProfile) -> None:
    if not p.knot_interval_s > 0.0:
        raise ValueError(f"knot_interval_s must be > 0, got {p.knot_interval_s}")
    if not p.step_m > 0.0:
        raise ValueError(f"step_m must be > 0, got {p.step_m}")
    for name in ("step_persistence", "angle_persistence"):
        v = getattr(p, name)
        if not 0.0 <= v < 1.0:
            raise ValueError(f"{name} must be in [0, 1), got {v}")
    for name in ("loop_fraction", "revisit_prob"):
        v = getattr(p, name)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    if not 0.0 < p.pitch_max_rad < math.radians(80.0):
        raise ValueError(f"pitch_max_rad must be in (0, 80 deg), got {p.pitch_max_rad}")
    if p.loop_fraction > 0.0:
        if not 0.0 <= p.loop_angle_amp_rad < p.pitch_max_rad:
            raise ValueError(
                f"loop_angle_amp_rad must be in [0, pitch_max_rad), got {p.loop_angle_amp_rad}"
            )
        if p.loop_points < 4:
            raise ValueError(f"loop_points must be >= 4, got {p.loop_points}")
        if not 0.0 < p.loop_radius_m[0] <= p.loop_radius_m[1]:
            raise ValueError(f"loop_radius_m must be 0 < lo <= hi, got {p.loop_radius_m}")
        if not 1 <= p.loop_repeats[0] <= p.loop_repeats[1]:
            raise ValueError(f"loop_repeats must be 1 <= lo <= hi, got {p.loop_repeats}")
        if not 0 <= p.wander_between_loops[0] <= p.wander_between_loops[1]:
            raise ValueError(
                f"wander_between_loops must be 0 <= lo <= hi, got {p.wander_between_loops}"
            )
