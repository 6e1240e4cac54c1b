"""The ring magnet's field at the sensors: dipole plus axial octupole, with analytic gradients.

The capsule's magnet is an axially magnetised ring (``fusionlab.sim.magnetics.RingMagnetParams``:
radii ``a1 < a2``, height ``h``). Outside a body with this symmetry the field is a sum of axial
multipoles of odd order only (the ring is symmetric under reflection in its mid-plane): dipole,
octupole (l = 3), l = 5, ... Their strengths follow from the field on the axis. For a uniformly
magnetised solid cylinder of radius ``a`` and half-height ``c`` the on-axis field is
``B(z) = J/2 [f(z + c) - f(z - c)]``, ``f(z) = z / sqrt(z^2 + a^2)``, whose expansion in ``1/z``
is ``J c a^2 / z^3 + J c a^2 (2 c^2 - 3 a^2 / 2) / z^5 + O(z^-7)``; a ring is the outer cylinder
minus the inner one. With the dipole's on-axis field ``2 C M / z^3`` (``C = mu0 / 4 pi``, ``M`` the
moment ``J V / mu0``) the octupole's is ``2 C M kappa / z^5``, where

    kappa = 2 c^2 - 3 (a1^2 + a2^2) / 2        (a length squared; -79.9 mm^2 for the design ring)

(:func:`octupole_kappa`). The l-th multipole's potential is ``q_l P_l(cos theta) / r^(l+1)``, so
the octupole's field at ``r = s - p`` from the magnet at ``p`` with axis ``u`` is
(``rho = |r|``, ``a = r . u``)

    B_3 = -(C M kappa / 4) [(15 a^2 / rho^7 - 3 / rho^5) u + (15 a / rho^7 - 35 a^3 / rho^9) r].

The next term (l = 5) is ``(a/rho)^4``-small: measured against magpylib's exact ring
(``fusionlab.sim.magnetics.ring_field``) over the benchmark's depths, the dipole alone is off by
2.0 uT rms (20 uT at worst) at 40 mm and 0.38 uT rms at 60 mm, dipole plus this octupole by
0.04 uT rms (0.44 uT at worst) at 40 mm and 0.003 uT at 60 mm, below the readings' 1 uT noise
everywhere in the workspace (40-100 mm). :func:`fit_kappa` fits ``kappa`` to magpylib's field
instead, a cross-check of the closed form (tests/test_tight_field.py).

Tilted sensors read the field along their own axis, and a sensor's gain scales what it reads:
sensor k reads ``v_k . B(s_k)``, ``v_k = g_k n_k`` its *sensitivity vector*. The dipole's part is
``fusionlab.sim.magnetics._bz_core`` (the solver's kernel) with its ``normals`` option (the
component along each sensor's vector), the octupole's a kernel of the same form
(:func:`_octupole_bz_core`); the whole field vector, which the array calibration needs, is the
same with the three unit vectors as normals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusionlab.sim.magnetics import (
    DEFAULT_MAGNETIC_PARAMS,
    MU0,
    MagneticParams,
    RingMagnetParams,
    _bz_core,
    ring_moment,
)

__all__ = ["RingModel", "octupole_kappa", "fit_kappa", "field_along", "field_components",
           "ring_field_model"]

_C_DIPOLE = MU0 / (4.0 * math.pi)
_E_Z = np.array([[0.0, 0.0, 1.0]])


def octupole_kappa(ring: RingMagnetParams | MagneticParams | None = None) -> float:
    """``kappa`` (m^2) of an axially magnetised ring: ``2 c^2 - 3 (a1^2 + a2^2) / 2`` (module
    docstring); the octupole's on-axis field is ``kappa / z^2`` times the dipole's."""
    p = ring or DEFAULT_MAGNETIC_PARAMS
    r = p.magnet if isinstance(p, MagneticParams) else p
    c = 0.5 * r.height_m
    return float(2.0 * c * c - 1.5 * (r.inner_radius_m ** 2 + r.outer_radius_m ** 2))


@dataclass(frozen=True)
class RingModel:
    """The magnet as the measurement model sees it: moment ``M`` (A m^2) and octupole
    ``kappa`` (m^2); ``kappa = 0`` is the solver's pure dipole."""

    moment_Am2: float
    kappa_m2: float

    @classmethod
    def design(cls, params: MagneticParams | None = None) -> RingModel:
        """The design ring's moment (``ring_moment``) and closed-form octupole."""
        p = params or DEFAULT_MAGNETIC_PARAMS
        return cls(ring_moment(p), octupole_kappa(p))

    def dipole(self) -> RingModel:
        return RingModel(self.moment_Am2, 0.0)


def _octupole_bz_core(p: np.ndarray, u: np.ndarray, cmk: float, sensors: np.ndarray,
                      directions: tuple[np.ndarray, ...] = (), normals: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The field along each sensor's vector ``n_k`` (``normals`` (K, 3); None: ``e_z``) of axial
    octupoles ``cmk = C M kappa`` at p (n, 3) with axes u (n, 3), (n, K), and its derivatives
    stacked (n, 3 + D, K) as ``_bz_core``'s: d/dp (3 rows), then d/du . d per direction.

    ``n . B = -(cmk / 4) G``, ``G = (15 a^2 / rho^7 - 3 / rho^5) (u.n) + (15 a / rho^7 - 35 a^3 /
    rho^9) (r.n)``; ``dG/dr = alpha u + beta r + gamma n`` with ``alpha = 30 a (u.n) / rho^7 +
    (r.n) (15 / rho^7 - 105 a^2 / rho^9)``, ``beta = (u.n) (15 / rho^7 - 105 a^2 / rho^9) + (r.n)
    (315 a^3 / rho^11 - 105 a / rho^9)``, ``gamma = 15 a / rho^7 - 35 a^3 / rho^9``;
    ``dG/du . d = alpha (r . d) + (d.n) (15 a^2 / rho^7 - 3 / rho^5)``; ``dB/dp = -dB/dr``."""
    n, k = len(p), sensors.shape[0]
    rx = sensors[None, :, 0] - p[:, 0:1]
    ry = sensors[None, :, 1] - p[:, 1:2]
    rz = sensors[None, :, 2] - p[:, 2:3]
    nv = _E_Z if normals is None else normals
    nx, ny, nz = nv[None, :, 0], nv[None, :, 1], nv[None, :, 2]
    i2 = 1.0 / (rx * rx + ry * ry + rz * rz)
    i5 = i2 * i2 * np.sqrt(i2)
    i7 = i5 * i2
    i9 = i7 * i2
    ux, uy, uz = u[:, 0:1], u[:, 1:2], u[:, 2:3]
    a = rx * ux + ry * uy + rz * uz
    rn = rx * nx + ry * ny + rz * nz
    un = ux * nx + uy * ny + uz * nz
    a2 = a * a
    w_u = 15.0 * a2 * i7 - 3.0 * i5  # the coefficient of u in G
    gamma = (15.0 * i7 - 35.0 * a2 * i9) * a  # the coefficient of r, and of n in dG/dr
    s15 = 15.0 * i7 - 105.0 * a2 * i9
    alpha = 30.0 * a * un * i7 + rn * s15
    beta = un * s15 + rn * (315.0 * a2 * a * i9 * i2 - 105.0 * a * i9)
    f = -0.25 * cmk
    bz = f * (w_u * un + gamma * rn)
    out = np.empty((n, 3 + len(directions), k))
    g = -f  # dB/dp = -dB/dr = (cmk / 4) dG/dr
    out[:, 0] = g * (alpha * ux + beta * rx + gamma * nx)
    out[:, 1] = g * (alpha * uy + beta * ry + gamma * ny)
    out[:, 2] = g * (alpha * uz + beta * rz + gamma * nz)
    for i, d in enumerate(directions):
        dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        out[:, 3 + i] = f * (alpha * (rx * dx + ry * dy + rz * dz)
                             + w_u * (dx * nx + dy * ny + dz * nz))
    return bz, out


def field_along(p: np.ndarray, u: np.ndarray, sensors: np.ndarray, vectors: np.ndarray,
                model: RingModel, directions: tuple[np.ndarray, ...] = ()
                ) -> tuple[np.ndarray, np.ndarray]:
    """What sensors with sensitivity vectors ``vectors`` (K, 3) at ``sensors`` (K, 3) read of
    magnets at p (n, 3) with unit axes u (n, 3): ``v_k . B(s_k)`` (n, K), and its derivatives
    (n, 3 + D, K): d/dp (3 rows), then d/du . d for each direction d (n, 3) (u unconstrained)."""
    h, der = _bz_core(p, u, model.moment_Am2, sensors, directions, vectors)
    if model.kappa_m2 != 0.0:
        ho, do = _octupole_bz_core(p, u, _C_DIPOLE * model.moment_Am2 * model.kappa_m2,
                                   sensors, directions, vectors)
        h += ho
        der += do
    return h, der


def field_components(p: np.ndarray, u: np.ndarray, sensors: np.ndarray, model: RingModel,
                     directions: tuple[np.ndarray, ...] = ()
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ring's field at the sensors and its derivatives, for magnets at p (n, 3) with unit
    axes u (n, 3) (module docstring): ``B`` (n, K, 3); ``dB/dp`` (n, K, 3, 3), ``[.., c, i] =
    dB_c / dp_i``; ``dB/du . d`` (n, K, 3, D) for each direction d (n, 3) of ``directions``
    (u unconstrained: a direction in its tangent plane is a rotation of the axis)."""
    n, k, nd = len(p), sensors.shape[0], len(directions)
    B = np.empty((n, k, 3))
    dBdp = np.empty((n, k, 3, 3))
    dBdu = np.empty((n, k, 3, nd))
    for c in range(3):
        e = np.zeros((k, 3))
        e[:, c] = 1.0
        bc, der = field_along(p, u, sensors, e, model, directions)
        B[:, :, c] = bc
        dBdp[:, :, c, :] = der[:, :3].transpose(0, 2, 1)
        dBdu[:, :, c, :] = der[:, 3:].transpose(0, 2, 1)
    return B, dBdp, dBdu


def ring_field_model(p: np.ndarray, u: np.ndarray, sensors: np.ndarray,
                     model: RingModel | None = None) -> np.ndarray:
    """(n, K, 3) the model's field (dipole plus octupole) of magnets at p with axes u."""
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    u = np.atleast_2d(np.asarray(u, dtype=np.float64))
    return field_components(p, u, np.asarray(sensors, dtype=np.float64),
                            model or RingModel.design())[0]


def fit_kappa(params: MagneticParams | None = None, *, depths_m: tuple[float, ...] = (
        0.04, 0.06, 0.08, 0.1), n_axes: int = 32, seed: int = 0) -> float:
    """``kappa`` fitted by linear least squares to magpylib's exact ring field
    (``fusionlab.sim.magnetics.ring_field``) at the nominal sensors, for magnets under the array
    at ``depths_m`` with random axes (seeded): the cross-check of :func:`octupole_kappa`. The
    residual ``B_ring - B_dipole`` is regressed on the octupole's field per unit ``kappa``."""
    from fusionlab.sim.magnetics import nominal_sensor_positions, ring_field

    params = params or DEFAULT_MAGNETIC_PARAMS
    rng = np.random.default_rng(seed)
    sensors = nominal_sensor_positions(params.array)
    rows, targets = [], []
    for d in depths_m:
        pos = np.c_[rng.uniform(-0.03, 0.03, n_axes), rng.uniform(-0.02, 0.02, n_axes),
                    np.full(n_axes, -d)]
        axes = rng.normal(size=(n_axes, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        exact = ring_field(pos, axes, sensors, params)
        m = ring_moment(params)
        dip = field_components(pos, axes, sensors, RingModel(m, 0.0))[0]
        unit = field_components(pos, axes, sensors, RingModel(m, 1.0))[0] - dip
        # weight each depth alike: relative to the field's size there
        w = 1.0 / np.sqrt(np.mean(exact ** 2))
        rows.append((w * unit).ravel())
        targets.append((w * (exact - dip)).ravel())
    x, y = np.concatenate(rows), np.concatenate(targets)
    return float(x @ y / (x @ x))
