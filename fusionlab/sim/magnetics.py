"""Physical model of the magnetic localization system (after Son, Yim & Sitti 2016).

Frame S is the Hall-sensor array frame: the 64 mono-axial sensors lie in the plane z_S = 0 and
measure B_z; the capsule's ring magnet moves *below* the array (z_S < 0, 40-100 mm deep) and the
actuation electromagnets lie further below the workspace.

This module holds

* the parameters of the set-up (frozen dataclasses, every default with its source or reason),
* one drawn instance of a real array (:func:`draw_array`): true sensor positions, sensitive axes,
  gains and offsets, and the true and modelled actuation-coil field gains,
* the forward simulation of the Hall readings (:func:`simulate_hall`) with magpylib's exact ring
  geometry, so that the solver's dipole model carries a genuine model error,
* the closed-form dipole model and its analytic Jacobian used by :mod:`fusionlab.sim.mag_solver`.

Reference: D. Son, S. Yim, M. Sitti, "A 5-D localization method for a magnetically manipulated
untethered robot using a 2-D array of Hall-effect sensors", IEEE/ASME Trans. Mechatronics 21(2),
708-716, 2016 (8x8 mono-axial B_z array, electromagnet field subtracted with a model, 5-DoF with a
known moment, 2.1 +/- 0.8 mm and 6.7 +/- 4.3 deg within a 5 cm range, 200 Hz).

magpylib is imported lazily (it costs ~0.4 s), so importing this module stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.constants import mu_0
from scipy.spatial.transform import Rotation

from fusionlab.lie import axis_to_rotation as axes_to_rotation
from fusionlab.lie import tangent_bases as tangent_basis
from fusionlab.provenance import OMIT_DEFAULT

__all__ = [
    "MU0",
    "HallArrayParams",
    "RingMagnetParams",
    "CoilModel",
    "CoilParams",
    "MagneticParams",
    "MotionParams",
    "DEFAULT_MAGNETIC_PARAMS",
    "HallArray",
    "HallReadings",
    "RingDipoleError",
    "nominal_sensor_positions",
    "draw_array",
    "ring_moment",
    "ring_field",
    "axes_to_rotation",
    "coil_currents",
    "simulate_hall",
    "iron_image_field",
    "play_operator",
    "dipole_field",
    "dipole_bz",
    "dipole_bz_jacobian",
    "tangent_basis",
    "retract_axes",
    "ring_dipole_error",
    "sample_motion",
]

MU0: float = float(mu_0)
"""Vacuum permeability (T m / A), CODATA via scipy; the same constant magpylib uses."""

_C_DIPOLE: float = MU0 / (4.0 * np.pi)
"""mu0 / (4 pi), the dipole-field prefactor (T m / A)."""


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HallArrayParams:
    """The 8x8 mono-axial Hall array and its systematic errors (all 1-sigma values)."""

    n_rows: int = 8
    """Sensors along y_S: Son et al. 2016 use an 8x8 array of mono-axial Hall sensors."""
    n_cols: int = 8
    """Sensors along x_S (Son et al. 2016: 8x8)."""
    pitch_m: float = 0.020
    """Sensor spacing. 20 mm gives a 140 mm aperture, wider than the ~100 x 60 mm workspace plus
    a margin, which keeps the deep (80-100 mm) samples observable; the CRB anchors
    (docs/conventions.md, "Design figures") are quoted for pitches of 10-20 mm."""
    noise_T: float = 1.0e-6
    """White noise per reading of the 50 Hz magnetic stream, rms. Linear Hall ICs of the kind
    Son et al. used, amplified and digitised, give about 2 uT rms per conversion at their 200 Hz
    (the value behind the CRB anchors); averaging 4 conversions per 50 Hz sample halves
    it."""
    gain_std: float = 0.01
    """Residual relative sensitivity error per sensor after a bench calibration. Raw Hall IC
    sensitivities spread by several percent; a one-point calibration leaves about 1 %."""
    offset_std_T: float = 1.5e-6
    """Residual offset per sensor after zeroing with the magnet away (thermal drift of the Hall
    offset over a session, about 1-2 uT for ratiometric Hall ICs)."""
    placement_std_m: tuple[float, float, float] = (0.3e-3, 0.3e-3, 0.3e-3)
    """Placement error (x, y, z) of each sensing element against the nominal grid: hand-soldered
    through-hole Hall packages on a PCB sit within a few tenths of a millimetre."""
    tilt_std_rad: float = float(np.deg2rad(2.0))
    """Tilt of each sensor's sensitive axis about x_S and about y_S (per axis). Leaded Hall
    packages soldered upright lean by a degree or a few; 2 deg per axis lets the horizontal
    field leak into the B_z reading by about 3.5 %."""

    def __post_init__(self) -> None:
        if self.n_rows < 2 or self.n_cols < 2:
            raise ValueError(
                f"the array needs at least 2x2 sensors, got {self.n_rows}x{self.n_cols}"
            )
        if not self.pitch_m > 0:
            raise ValueError(f"pitch_m must be > 0, got {self.pitch_m}")
        for name in ("noise_T", "gain_std", "offset_std_T", "tilt_std_rad"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if len(self.placement_std_m) != 3 or min(self.placement_std_m) < 0:
            raise ValueError(f"placement_std_m must be 3 values >= 0, got {self.placement_std_m}")

    @property
    def n_sensors(self) -> int:
        """Number of sensors (64 for the default array)."""
        return self.n_rows * self.n_cols


@dataclass(frozen=True)
class RingMagnetParams:
    """The capsule's axially magnetised NdFeB ring magnet (centre = frame M origin)."""

    inner_radius_m: float = 4.5e-3
    """Inner radius: the ring sits around the capsule body (MASCE carries a ring magnet around
    its shell); a 9 mm bore leaves room for the camera and drug chamber."""
    outer_radius_m: float = 6.0e-3
    """Outer radius: 12 mm outer diameter stays within an 11-13 mm capsule-endoscope diameter."""
    height_m: float = 3.0e-3
    """Axial length. A short, wide ring is far from the dipole-equivalent aspect ratio, so the
    solver's dipole model carries a real octupole error (see :func:`ring_dipole_error`)."""
    polarization_T: float = 1.35
    """Magnetic polarization J = mu0 M of sintered NdFeB grade N45 (remanence Br 1.32-1.38 T in
    manufacturers' datasheets). With the geometry above the moment is 0.16 A m^2."""

    def __post_init__(self) -> None:
        if not 0 <= self.inner_radius_m < self.outer_radius_m:
            raise ValueError(
                "need 0 <= inner_radius_m < outer_radius_m, got "
                f"{self.inner_radius_m} and {self.outer_radius_m}"
            )
        if not self.height_m > 0 or not self.polarization_T > 0:
            raise ValueError("height_m and polarization_T must be > 0")


class CoilModel(Enum):
    """The model of the actuation coils' field that is subtracted from the readings."""

    DIPOLE = "dipole"
    """A point dipole per coil, m = N I pi R^2 (Son et al. 2016)."""
    LOOP = "loop"
    """The exact filamentary loop at the nominal pose."""


@dataclass(frozen=True)
class CoilParams:
    """Actuation electromagnets below the workspace, their currents and their model error."""

    lateral_positions_m: tuple[tuple[float, float], ...] = (
        (-0.06, -0.06),
        (0.06, -0.06),
        (-0.06, 0.06),
        (0.06, 0.06),
        (0.0, 0.0),
    )
    """Coil centres (x_S, y_S): four coils at the corners of the workspace and one under its
    centre, a common layout for planar magnetic actuation of a capsule."""
    depth_m: float = 0.17
    """Depth of the coil plane below the array: under the 40-90 mm workspace plus the table."""
    radius_m: float = 0.035
    """Mean winding radius of each coil (70 mm mean diameter)."""
    turns: int = 200
    """Turns per coil: 3 A gives ~11 mT at a coil centre and ~0.4 mT in the workspace above."""
    current_amplitude_A: float = 1.25
    """Peak current of each sinusoidal component of the actuation (the sum peaks at 2-3 A, "a few
    A"). Calibrated: with the dipole coil model it sets the subtraction residual (up to ~0.2 mT
    of coil field at the array, a few uT left), the largest systematic error; 1.0 / 1.25 / 1.5 A
    give 2.2 / 2.5 / 2.8 mm and 3.9 / 4.6 / 5.3 deg mean error (24 arrays x 1000 samples)."""
    current_frequencies_hz: tuple[float, float] = (0.05, 1.0)
    """Band of the actuation currents: the capsule is steered at 0.1-1 Hz rates."""
    n_current_components: int = 3
    """Sinusoids summed per coil (random frequency and phase): smooth, non-periodic currents."""
    placement_std_m: float = 1.0e-3
    """Placement error (per axis) of each true coil against its model: coils are mounted by hand
    under a table, a millimetre is a typical tolerance."""
    tilt_std_rad: float = float(np.deg2rad(0.5))
    """Tilt error of each coil axis (per axis about x and y)."""
    turns_gain_std: float = 0.01
    """Relative error of the modelled ampere-turns (winding count, current sensing), 1 %."""
    model: CoilModel = CoilModel.DIPOLE
    """How the subtracted coil field is modelled: as a dipole per coil, as Son et al. 2016 do
    (their second-order differentiation then suppresses what is left; we do not, so the residual
    stands for what survives it), or as the exact nominal loop (only placement/turns errors)."""
    core_hysteresis_A: float = field(default=0.0, metadata=OMIT_DEFAULT)
    """Hysteresis of the coils' soft-iron cores, as the half-width (A) of a play operator on each
    coil's current: the field follows the current only once it has moved this far the other
    way, so the modelled field, linear in the current, is off by up to this many amperes' worth
    of coil field, more the larger the current swings. 0: air-core coils (the benchmark)."""

    def __post_init__(self) -> None:
        if not self.core_hysteresis_A >= 0:
            raise ValueError(f"core_hysteresis_A must be >= 0, got {self.core_hysteresis_A}")
        if len(self.lateral_positions_m) < 1:
            raise ValueError("need at least one coil")
        if not self.depth_m > 0 or not self.radius_m > 0 or self.turns < 1:
            raise ValueError("depth_m, radius_m and turns must be positive")
        lo, hi = self.current_frequencies_hz
        if not 0 < lo <= hi:
            raise ValueError(f"current_frequencies_hz must satisfy 0 < lo <= hi, got {lo}, {hi}")
        if self.n_current_components < 1:
            raise ValueError("n_current_components must be >= 1")

    @property
    def n_coils(self) -> int:
        """Number of coils."""
        return len(self.lateral_positions_m)


@dataclass(frozen=True)
class MagneticParams:
    """All parameters of the magnetic localization set-up (defaults calibrated to Son et al.)."""

    array: HallArrayParams = field(default_factory=HallArrayParams)
    """The Hall array and its systematic errors."""
    magnet: RingMagnetParams = field(default_factory=RingMagnetParams)
    """The capsule's ring magnet."""
    coils: CoilParams = field(default_factory=CoilParams)
    """The actuation electromagnets."""
    background_std_T: float = 0.5e-6
    """Uniform background field change since zeroing, per component (ambient drift of the lab
    field, a moved table or instrument cart): a few tenths of a microtesla."""
    iron_plane_depth_m: float = field(default=0.0, metadata=OMIT_DEFAULT)
    """Depth below the array of a soft-iron plane under the workspace (the pole faces of the
    coils' cores and the steel bench they stand on): the capsule's magnet magnetizes it, and the
    array reads the field of the magnet's image in it, which the solver's dipole does not know.
    0: no iron (the benchmark)."""
    iron_plane_coupling: float = field(default=0.0, metadata=OMIT_DEFAULT)
    """The image's strength: ``(mu_r - 1) / (mu_r + 1)`` (about 1 for steel) times the share of
    the plane that is iron; the image of a moment ``m`` at ``p`` is ``k (-m_x, -m_y, m_z)`` at
    ``p`` mirrored in the plane."""

    def __post_init__(self) -> None:
        if not self.background_std_T >= 0:
            raise ValueError(f"background_std_T must be >= 0, got {self.background_std_T}")
        if not (self.iron_plane_depth_m >= 0 and 0 <= self.iron_plane_coupling <= 1):
            raise ValueError("iron_plane_depth_m must be >= 0 and iron_plane_coupling in [0, 1], "
                             f"got {self.iron_plane_depth_m}, {self.iron_plane_coupling}")
        if self.iron_plane_coupling > 0 and not self.iron_plane_depth_m > 0:
            raise ValueError("an iron plane (iron_plane_coupling > 0) needs iron_plane_depth_m > 0")


DEFAULT_MAGNETIC_PARAMS = MagneticParams()
"""The calibrated defaults (see :func:`fusionlab.sim.mag_solver.localization_error_stats`)."""


@dataclass(frozen=True)
class MotionParams:
    """A stand-in capsule motion inside an ellipsoidal workspace, for calibration and benchmarks.

    The project's trajectory generator lives elsewhere; this one only has to be smooth, fill the
    workspace and move at capsule speeds, so that the magnetic model can be calibrated alone.
    """

    centre_S_m: tuple[float, float, float] = (0.0, 0.0, -0.065)
    """Workspace centre: under the array centre, 65 mm deep (design: depth 40-100 mm)."""
    semi_axes_m: tuple[float, float, float] = (0.05, 0.03, 0.025)
    """Ellipsoid semi-axes: a 100 x 60 x 50 mm stomach-like volume (docs/conventions.md,
    "Design figures")."""
    frequencies_hz: tuple[float, float] = (0.01, 0.15)
    """Band of the position and axis sinusoids: speeds 4-26 mm/s and axis rates 9-61 deg/s
    (5-95 %), those of a magnetically steered capsule."""
    n_components: int = 4
    """Sinusoids per coordinate."""

    def __post_init__(self) -> None:
        if min(self.semi_axes_m) <= 0:
            raise ValueError(f"semi_axes_m must be > 0, got {self.semi_axes_m}")
        if self.centre_S_m[2] + self.semi_axes_m[2] >= 0:
            raise ValueError("the workspace must lie below the array (z_S < 0)")


# --------------------------------------------------------------------------------------------
# Array instance
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HallArray:
    """One concrete array as built, with the actuation coils of its lab (all in frame S).

    The solver knows only ``nominal_positions_S`` (and the ideal z_S sensitive axis, unit gain,
    zero offset); the rest is the truth that the simulator uses.
    """

    nominal_positions_S: np.ndarray
    """(K, 3) design positions of the sensing elements, z_S = 0."""
    true_positions_S: np.ndarray
    """(K, 3) as-built positions (nominal + placement error)."""
    true_axes_S: np.ndarray
    """(K, 3) unit sensitive axes as built (z_S tilted)."""
    gains: np.ndarray
    """(K,) relative sensitivities as built (1 + gain error)."""
    offsets_T: np.ndarray
    """(K,) residual offsets after zeroing."""
    coil_gain_true_T_per_A: np.ndarray
    """(K, n_coils) what each sensor reads per ampere in each coil, from the true coil and sensor
    geometry, gains and tilts: G_true."""
    coil_gain_model_T_per_A: np.ndarray
    """(K, n_coils) the modelled coil field, from the nominal coils and nominal sensors: G_model.
    The readings have G_model @ I subtracted, leaving (G_true - G_model) @ I."""

    def __post_init__(self) -> None:
        k = self.nominal_positions_S.shape[0]
        for name in ("nominal_positions_S", "true_positions_S", "true_axes_S"):
            if getattr(self, name).shape != (k, 3):
                raise ValueError(f"{name} must be ({k}, 3), got {getattr(self, name).shape}")
        for name in ("gains", "offsets_T"):
            if getattr(self, name).shape != (k,):
                raise ValueError(f"{name} must be ({k},), got {getattr(self, name).shape}")
        if self.coil_gain_true_T_per_A.shape != self.coil_gain_model_T_per_A.shape or (
            self.coil_gain_true_T_per_A.shape[0] != k
        ):
            raise ValueError("coil gain matrices must both be (K, n_coils)")

    @property
    def n_sensors(self) -> int:
        """Number of sensors K."""
        return int(self.nominal_positions_S.shape[0])

    @classmethod
    def ideal(cls, params: MagneticParams | None = None) -> HallArray:
        """An array without any systematic error and without coils' residual (for tests)."""
        params = params or DEFAULT_MAGNETIC_PARAMS
        nominal = nominal_sensor_positions(params.array)
        k = nominal.shape[0]
        zeros = np.zeros((k, params.coils.n_coils))
        return cls(
            nominal_positions_S=nominal,
            true_positions_S=nominal.copy(),
            true_axes_S=np.tile([0.0, 0.0, 1.0], (k, 1)),
            gains=np.ones(k),
            offsets_T=np.zeros(k),
            coil_gain_true_T_per_A=zeros,
            coil_gain_model_T_per_A=zeros.copy(),
        )


@dataclass(frozen=True)
class HallReadings:
    """Simulated Hall readings after subtraction of the modelled actuation field."""

    t_s: np.ndarray
    """(N,) sample times (magnetic clock)."""
    bz_T: np.ndarray
    """(N, K) readings: gain * (axis . B) + offset + background + coil residual + noise."""
    coil_currents_A: np.ndarray
    """(N, n_coils) the known actuation currents used for the subtraction."""


def nominal_sensor_positions(params: HallArrayParams) -> np.ndarray:
    """(K, 3) design grid centred on the S origin in z_S = 0, row-major (x fastest)."""
    xs = (np.arange(params.n_cols) - (params.n_cols - 1) / 2.0) * params.pitch_m
    ys = (np.arange(params.n_rows) - (params.n_rows - 1) / 2.0) * params.pitch_m
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])


def _coil_field_per_amp(
    centres: np.ndarray,
    rotations: Rotation,
    radius_m: float,
    ampere_turns: np.ndarray,
    sensors: np.ndarray,
) -> np.ndarray:
    """(n_coils, K, 3) B at the sensors per ampere of coil current (filamentary loop model)."""
    import magpylib as magpy

    out = np.empty((len(centres), len(sensors), 3))
    for j, centre in enumerate(centres):  # a handful of coils: one getB each
        loop = magpy.current.Circle(
            position=centre,
            orientation=rotations[j],
            diameter=2.0 * radius_m,
            current=float(ampere_turns[j]),
        )
        out[j] = loop.getB(sensors)
    return out


def draw_array(params: MagneticParams, rng: np.random.Generator) -> HallArray:
    """Draw one as-built array (sensor errors) together with its lab's coils (coil errors).

    Takes the whole :class:`MagneticParams`: the coil gain matrices depend on both the array and
    the coils as installed, so one drawn instance holds both (one lab set-up).
    """
    ap, cp = params.array, params.coils
    nominal = nominal_sensor_positions(ap)
    k = nominal.shape[0]
    true_pos = nominal + rng.normal(size=(k, 3)) * np.asarray(ap.placement_std_m)
    tilt = np.zeros((k, 3))
    tilt[:, :2] = rng.normal(scale=ap.tilt_std_rad, size=(k, 2))
    true_axes = Rotation.from_rotvec(tilt).apply([0.0, 0.0, 1.0])
    gains = 1.0 + rng.normal(scale=ap.gain_std, size=k)
    offsets = rng.normal(scale=ap.offset_std_T, size=k)

    n_c = cp.n_coils
    nominal_centres = np.column_stack(
        [np.asarray(cp.lateral_positions_m, dtype=float), np.full(n_c, -cp.depth_m)]
    )
    true_centres = nominal_centres + rng.normal(scale=cp.placement_std_m, size=(n_c, 3))
    coil_tilt = np.zeros((n_c, 3))
    coil_tilt[:, :2] = rng.normal(scale=cp.tilt_std_rad, size=(n_c, 2))
    true_turns = cp.turns * (1.0 + rng.normal(scale=cp.turns_gain_std, size=n_c))
    # G_true[k, j] = g_k * n_k . B_j(s_k^true) per ampere
    b_true = _coil_field_per_amp(
        true_centres, Rotation.from_rotvec(coil_tilt), cp.radius_m, true_turns, true_pos
    )
    g_true = gains[:, None] * np.einsum("jkc,kc->kj", b_true, true_axes)
    # G_model[k, j] = e_z . B_j^model(s_k^nominal) per ampere, nominal coils
    if cp.model is CoilModel.DIPOLE:
        # Son et al. 2016: each electromagnet modelled as a dipole, m = N I pi R^2 along z
        moment = np.tile([0.0, 0.0, cp.turns * np.pi * cp.radius_m**2], (n_c, 1))
        g_model = dipole_field(nominal_centres, moment, nominal)[:, :, 2].T.copy()
    else:
        b_model = _coil_field_per_amp(
            nominal_centres,
            Rotation.identity(n_c),
            cp.radius_m,
            np.full(n_c, float(cp.turns)),
            nominal,
        )
        g_model = b_model[:, :, 2].T.copy()
    return HallArray(
        nominal_positions_S=nominal,
        true_positions_S=true_pos,
        true_axes_S=true_axes,
        gains=gains,
        offsets_T=offsets,
        coil_gain_true_T_per_A=g_true,
        coil_gain_model_T_per_A=g_model,
    )


# --------------------------------------------------------------------------------------------
# Ring magnet (exact geometry, magpylib)
# --------------------------------------------------------------------------------------------


def ring_moment(params: RingMagnetParams | MagneticParams) -> float:
    """Equivalent dipole moment magnitude (A m^2): m = J V / mu0, V = pi (r2^2 - r1^2) h."""
    p = params.magnet if isinstance(params, MagneticParams) else params
    volume = np.pi * (p.outer_radius_m**2 - p.inner_radius_m**2) * p.height_m
    return float(p.polarization_T * volume / MU0)


def ring_field(
    positions_S: np.ndarray,
    axes_S: np.ndarray,
    sensors_S: np.ndarray,
    params: RingMagnetParams | MagneticParams | None = None,
) -> np.ndarray:
    """(N, K, 3) exact B of the ring magnet along a path, one vectorised magpylib call."""
    import magpylib as magpy

    p = params or DEFAULT_MAGNETIC_PARAMS
    ring = p.magnet if isinstance(p, MagneticParams) else p
    pos = np.atleast_2d(np.asarray(positions_S, dtype=float))
    magnet = magpy.magnet.CylinderSegment(
        dimension=(ring.inner_radius_m, ring.outer_radius_m, ring.height_m, 0.0, 360.0),
        polarization=(0.0, 0.0, ring.polarization_T),
        position=pos,
        orientation=axes_to_rotation(axes_S),
    )
    # getB(squeeze=False) -> (sources, path, observer groups, sensors, 3)
    return magnet.getB(np.asarray(sensors_S, dtype=float), squeeze=False)[0, :, 0]


# --------------------------------------------------------------------------------------------
# Actuation currents and Hall readings
# --------------------------------------------------------------------------------------------


def coil_currents(t: np.ndarray, rng: np.random.Generator, params: CoilParams) -> np.ndarray:
    """(N, n_coils) smooth actuation currents: a sum of sinusoids with random rate and phase."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be 1-D, got shape {t.shape}")
    n_c, n_s = params.n_coils, params.n_current_components
    lo, hi = params.current_frequencies_hz
    freq = rng.uniform(lo, hi, size=(n_c, n_s))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_c, n_s))
    amp = params.current_amplitude_A * rng.uniform(0.3, 1.0, size=(n_c, n_s))
    # I_j(t) = sum_s a_js sin(2 pi f_js t + phi_js)
    return np.einsum("js,njs->nj", amp, np.sin(2 * np.pi * freq * t[:, None, None] + phase))


def simulate_hall(
    positions_S: np.ndarray,
    axes_S: np.ndarray,
    t: np.ndarray,
    array: HallArray,
    params: MagneticParams,
    rng: np.random.Generator,
    *,
    currents_A: np.ndarray | None = None,
) -> HallReadings:
    """Simulate the 64 B_z readings of a magnet path, after the modelled coil field is removed.

    reading_k = g_k n_k . (B_ring(s_k) + B_bg) + o_k + [(G_true - G_model) I]_k + noise_k, with
    the ring's exact field at the true sensor positions s_k. ``currents_A`` (N, n_coils) are the
    actuation currents; when None they are drawn with :func:`coil_currents`. With an iron plane
    (``params.iron_plane_coupling``) B_ring gains the field of the magnet's image in it
    (:func:`iron_image_field`); with cored coils (``params.coils.core_hysteresis_A``) the coil
    term is ``G_true h(I) - G_model I``, ``h`` the :func:`play_operator`.
    """
    pos = np.asarray(positions_S, dtype=float)
    axes = np.asarray(axes_S, dtype=float)
    t = np.asarray(t, dtype=float)
    n = pos.shape[0]
    if pos.shape != (n, 3) or axes.shape != (n, 3) or t.shape != (n,):
        raise ValueError(
            f"positions_S and axes_S must be (N, 3) and t (N,), got {pos.shape}, {axes.shape}, "
            f"{t.shape}"
        )
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(axes))):
        raise ValueError("positions_S and axes_S must be finite")
    norms = np.linalg.norm(axes, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise ValueError(
            f"axes_S must be unit vectors (first bad index {np.argmax(np.abs(norms - 1) > 1e-6)})"
        )
    if np.any(pos[:, 2] >= 0):
        raise ValueError(
            f"the magnet must lie below the array (z_S < 0); index {np.argmax(pos[:, 2] >= 0)}"
        )
    n_c = array.coil_gain_true_T_per_A.shape[1]
    if currents_A is None:
        currents = coil_currents(t, rng, params.coils)
    else:
        currents = np.asarray(currents_A, dtype=float)
        if currents.shape != (n, n_c):
            raise ValueError(f"currents_A must be ({n}, {n_c}), got {currents.shape}")

    b = ring_field(pos, axes, array.true_positions_S, params)  # (N, K, 3)
    if params.iron_plane_coupling > 0:  # the magnet's image in the iron plane at z = -D
        b = b + iron_image_field(pos, axes, array.true_positions_S, params)
    b = b + rng.normal(scale=params.background_std_T, size=3)  # uniform background
    bz = array.gains * np.einsum("nkc,kc->nk", b, array.true_axes_S) + array.offsets_T
    if params.coils.core_hysteresis_A > 0:  # the cores' field follows a lagging current
        lagging = play_operator(currents, params.coils.core_hysteresis_A)
        bz = (bz + lagging @ array.coil_gain_true_T_per_A.T
              - currents @ array.coil_gain_model_T_per_A.T)
    else:
        bz = bz + currents @ (array.coil_gain_true_T_per_A - array.coil_gain_model_T_per_A).T
    bz = bz + rng.normal(scale=params.array.noise_T, size=bz.shape)
    return HallReadings(t_s=t.copy(), bz_T=bz, coil_currents_A=currents)


def iron_image_field(positions_S: np.ndarray, axes_S: np.ndarray, sensors_S: np.ndarray,
                     params: MagneticParams) -> np.ndarray:
    """(N, K, 3) field at the sensors of the magnet's image in the soft-iron plane
    ``z_S = -params.iron_plane_depth_m`` (method of images for a high-permeability half-space):
    a dipole ``k M (-u_x, -u_y, u_z)`` at ``(p_x, p_y, -2 D - p_z)``, ``k`` the coupling."""
    d, k = params.iron_plane_depth_m, params.iron_plane_coupling
    pos = np.asarray(positions_S, dtype=float)
    u = np.asarray(axes_S, dtype=float)
    image_p = np.c_[pos[:, 0], pos[:, 1], -2.0 * d - pos[:, 2]]
    image_m = (k * ring_moment(params)) * np.c_[-u[:, 0], -u[:, 1], u[:, 2]]
    return dipole_field(image_p, image_m, sensors_S)


def play_operator(x: np.ndarray, half_width: float) -> np.ndarray:
    """(N, C) the play (backlash) operator on each column of ``x`` (N, C): the output stays put
    until the input has moved ``half_width`` away from it, then follows at that distance; it
    starts at the first input. The simplest rate-independent hysteresis."""
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    if len(x) == 0:
        return out
    y = x[0].copy()
    for i, xi in enumerate(x):
        y = np.clip(y, xi - half_width, xi + half_width)
        out[i] = y
    return out


# --------------------------------------------------------------------------------------------
# Dipole model and its Jacobian
# --------------------------------------------------------------------------------------------


def dipole_field(p_m: np.ndarray, m: np.ndarray, sensors: np.ndarray) -> np.ndarray:
    """(N, K, 3) field of point dipoles m (N, 3) A m^2 at p_m (N, 3), at sensors (K, 3).

    B = mu0 / (4 pi) (3 r (r . m) / |r|^5 - m / |r|^3), r = s - p_m.
    """
    p_m = np.atleast_2d(np.asarray(p_m, dtype=float))
    m = np.atleast_2d(np.asarray(m, dtype=float))
    r = np.asarray(sensors, dtype=float)[None, :, :] - p_m[:, None, :]
    r2 = np.einsum("nkc,nkc->nk", r, r)
    inv_r3 = r2**-1.5
    rm = np.einsum("nkc,nc->nk", r, m)
    return _C_DIPOLE * (3.0 * r * (rm * inv_r3 / r2)[..., None] - m[:, None, :] * inv_r3[..., None])


def _bz_core(
    p: np.ndarray,
    u: np.ndarray,
    moment: np.ndarray | float,
    sensors: np.ndarray,
    directions: tuple[np.ndarray, ...] = (),
    normals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """B_z (n, K) of dipoles M u at p, and its derivatives stacked as (n, 3 + D, K):
    dB_z/dp (3 rows), then dB_z/du . d for each (n, 3) direction d in ``directions``.

    f = 3 r_z (r.u) / r^5 - u_z / r^3, B_z = C M f, r = s - p. Component form with in-place
    operations: this is the solver's inner loop.

    ``normals`` (K, 3): each sensor reads the field along its own vector ``n_k`` instead of
    ``e_z`` (a tilted sensor; its length a gain): ``n . B = C M (3 (r.n)(r.u) / r^5 - (u.n) /
    r^3)``, every ``z`` component above replaced by the one along ``n_k`` (and ``e_z`` in the
    gradient by ``n_k``). None: the solver's ``e_z``, computed exactly as without the option.
    """
    n, k = len(p), sensors.shape[0]
    rx = sensors[None, :, 0] - p[:, 0:1]
    ry = sensors[None, :, 1] - p[:, 1:2]
    rz = sensors[None, :, 2] - p[:, 2:3]
    inv_r2 = rx * rx
    inv_r2 += ry * ry
    inv_r2 += rz * rz
    np.divide(1.0, inv_r2, out=inv_r2)
    inv_r3 = np.sqrt(inv_r2)
    inv_r3 *= inv_r2
    inv_r5 = inv_r3 * inv_r2
    ux, uy, uz = u[:, 0:1], u[:, 1:2], u[:, 2:3]
    if normals is None:
        rn, un = rz, uz
    else:  # the components along each sensor's vector
        nx, ny, nz = normals[None, :, 0], normals[None, :, 1], normals[None, :, 2]
        rn = rx * nx + ry * ny + rz * nz
        un = ux * nx + uy * ny + uz * nz
    ru = rx * ux
    ru += ry * uy
    ru += rz * uz
    if np.ndim(moment) == 0:
        cm = _C_DIPOLE * float(moment)  # C M, a scalar
    else:
        cm = _C_DIPOLE * np.broadcast_to(np.asarray(moment, dtype=float), (n,))[:, None]
    a = rn * inv_r5
    a *= 3.0 * cm  # C M 3 r_z / r^5
    cm_r3 = cm * inv_r3  # C M / r^3
    bz = a * ru
    bz -= un * cm_r3
    out = np.empty((n, 3 + len(directions), k))
    # dB/dp = -dB/dr; df/dr = (3 u_z - 15 r_z (r.u)/r^2) r/r^5 + 3 r_z u/r^5 + 3 (r.u) e_z/r^5
    coef = rn * ru
    coef *= inv_r2
    coef *= 15.0
    coef -= 3.0 * un
    coef *= inv_r5
    coef *= cm
    np.multiply(coef, rx, out=out[:, 0])
    out[:, 0] -= a * ux
    np.multiply(coef, ry, out=out[:, 1])
    out[:, 1] -= a * uy
    np.multiply(coef, rz, out=out[:, 2])
    out[:, 2] -= a * uz
    ru *= inv_r5
    ru *= 3.0 * cm
    if normals is None:
        out[:, 2] -= ru
    else:
        out[:, 0] -= ru * nx
        out[:, 1] -= ru * ny
        out[:, 2] -= ru * nz
    # dB/du . d = C M (3 r_z (r.d) / r^5 - d_z / r^3)
    for i, d in enumerate(directions):
        o = out[:, 3 + i]
        np.multiply(rx, d[:, 0:1], out=o)
        o += ry * d[:, 1:2]
        o += rz * d[:, 2:3]
        o *= a
        if normals is None:
            o -= d[:, 2:3] * cm_r3
        else:
            o -= (d[:, 0:1] * nx + d[:, 1:2] * ny + d[:, 2:3] * nz) * cm_r3
    return bz, out


def _bz_grads(
    positions: np.ndarray, axes: np.ndarray, moment: np.ndarray | float, sensors: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """B_z (N, K) and the gradients dB_z/dp (N, K, 3), dB_z/du (N, K, 3) (u unconstrained)."""
    n = len(positions)
    basis = tuple(np.tile(e, (n, 1)) for e in np.eye(3))
    bz, d = _bz_core(positions, axes, moment, sensors, basis)
    d = d.transpose(0, 2, 1)
    return bz, d[..., :3], d[..., 3:]


def _as_batch(positions_S: np.ndarray, axes_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.atleast_2d(np.asarray(positions_S, dtype=float))
    u = np.atleast_2d(np.asarray(axes_S, dtype=float))
    if p.shape[1:] != (3,) or u.shape != p.shape:
        raise ValueError(f"positions and axes must both be (N, 3), got {p.shape} and {u.shape}")
    return p, u


def dipole_bz(
    positions_S: np.ndarray,
    axes_S: np.ndarray,
    moment_Am2: float | np.ndarray,
    sensors_S: np.ndarray,
) -> np.ndarray:
    """(N, K) B_z of dipoles of moment magnitude M along unit axes u at positions p."""
    p, u = _as_batch(positions_S, axes_S)
    return _bz_core(p, u, moment_Am2, np.asarray(sensors_S, dtype=float))[0]


def retract_axes(axes: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Tangent-plane update on the sphere: u' = normalize(u + d1 e1 + d2 e2), delta (N, 2)."""
    u = np.atleast_2d(np.asarray(axes, dtype=float))
    e1, e2 = tangent_basis(u)
    v = u + delta[:, :1] * e1 + delta[:, 1:2] * e2
    return v / np.sqrt(np.sum(v * v, axis=1, keepdims=True))


def dipole_bz_jacobian(
    positions_S: np.ndarray,
    axes_S: np.ndarray,
    moment_Am2: float | np.ndarray,
    sensors_S: np.ndarray,
    *,
    with_moment: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """B_z (N, K) and its analytic Jacobian (N, K, 5) [or (N, K, 6) with the moment].

    Columns: d/dp_x, d/dp_y, d/dp_z (T/m), then d/d(delta_1, delta_2) (T/rad) for the update
    u(delta) = normalize(u + delta_1 e1 + delta_2 e2) of :func:`retract_axes` at delta = 0
    (d u / d delta = [e1 e2], no polar singularity), and with ``with_moment`` dB_z/dM = B_z / M.
    """
    p, u = _as_batch(positions_S, axes_S)
    bz, jt = _bz_jacobian_t(p, u, moment_Am2, np.asarray(sensors_S, dtype=float))
    if with_moment:
        m = np.broadcast_to(np.asarray(moment_Am2, dtype=float), (len(p),))
        jt = np.concatenate([jt, (bz / m[:, None])[:, None, :]], axis=1)
    return bz, jt.transpose(0, 2, 1)


def _bz_jacobian_t(
    p: np.ndarray, u: np.ndarray, moment_Am2: float | np.ndarray, sensors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """B_z (n, K) and the *transposed* 5-column Jacobian (n, 5, K), without argument checks
    (the solver's inner loop: J^T J = Jt @ Jt^T is then one contiguous batched matmul)."""
    return _bz_core(p, u, moment_Am2, sensors, tangent_basis(u))


# --------------------------------------------------------------------------------------------
# Diagnostics and a stand-in motion
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RingDipoleError:
    """How far the ring's exact B_z departs from its equivalent dipole's, per depth."""

    depths_m: np.ndarray
    """(D,) depths below the array centre."""
    relative_error: np.ndarray
    """(D,) ||B_z,ring - B_z,dipole|| / ||B_z,ring|| over the 64 sensors, averaged over axes."""
    max_abs_error_T: np.ndarray
    """(D,) largest |B_z,ring - B_z,dipole| at any sensor and axis."""


def ring_dipole_error(
    depths_m: np.ndarray | list[float],
    params: MagneticParams | None = None,
    n_axes: int = 64,
    seed: int = 0,
) -> RingDipoleError:
    """Model error of the solver's dipole against the exact ring, under the array centre.

    The axes are drawn uniformly on the sphere (seeded); the sensors are the nominal grid.
    """
    params = params or DEFAULT_MAGNETIC_PARAMS
    depths = np.atleast_1d(np.asarray(depths_m, dtype=float))
    if np.any(depths <= 0):
        raise ValueError("depths_m must be > 0 (below the array)")
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n_axes, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    sensors = nominal_sensor_positions(params.array)
    moment = ring_moment(params)
    rel = np.empty(len(depths))
    mx = np.empty(len(depths))
    for i, d in enumerate(depths):
        pos = np.tile([0.0, 0.0, -d], (n_axes, 1))
        exact = ring_field(pos, axes, sensors, params)[..., 2]
        dip = dipole_bz(pos, axes, moment, sensors)
        err = exact - dip
        rel[i] = float(np.mean(np.linalg.norm(err, axis=1) / np.linalg.norm(exact, axis=1)))
        mx[i] = float(np.abs(err).max())
    return RingDipoleError(depths_m=depths, relative_error=rel, max_abs_error_T=mx)


def sample_motion(
    n_samples: int,
    rate_hz: float,
    rng: np.random.Generator,
    params: MotionParams | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth random magnet motion filling an ellipsoidal workspace: (t (N,), p_S (N,3), u_S (N,3)).

    Position: centre + semi_axes * s(t) with s a sum of sinusoids, pulled inside the unit ball;
    axis: a fixed random axis turned by a smooth rotation vector (sum of sinusoids).
    """
    params = params or MotionParams()
    if n_samples < 1 or not rate_hz > 0:
        raise ValueError(f"need n_samples >= 1 and rate_hz > 0, got {n_samples}, {rate_hz}")
    t = np.arange(n_samples) / rate_hz
    lo, hi = params.frequencies_hz

    def smooth(dim: int) -> np.ndarray:
        """Sums of sinusoids, each coordinate scaled to unit rms."""
        f = rng.uniform(lo, hi, size=(dim, params.n_components))
        ph = rng.uniform(0, 2 * np.pi, size=(dim, params.n_components))
        a = rng.uniform(0.5, 1.0, size=(dim, params.n_components))
        x = np.einsum("dc,ndc->nd", a, np.sin(2 * np.pi * f * t[:, None, None] + ph))
        return x / np.sqrt(0.5 * np.sum(a * a, axis=1))

    s = 0.6 * smooth(3)  # about 0.6 rms per axis: fills the ellipsoid, rarely clipped
    radius = np.linalg.norm(s, axis=1, keepdims=True)
    s = np.where(radius > 1.0, s / np.maximum(radius, 1e-12), s)  # inside the ellipsoid
    pos = np.asarray(params.centre_S_m) + s * np.asarray(params.semi_axes_m)
    u0 = rng.normal(size=3)
    u0 /= np.linalg.norm(u0)
    # u(t) = R(theta(t)) u0, theta a smooth rotation vector, 0.8 rad rms per component
    axes = Rotation.from_rotvec(0.25 * np.pi * smooth(3)).apply(u0)
    return t, pos, axes
