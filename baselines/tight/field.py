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
sensor k reads ``v_k . B(s_k)``, ``v_k = g_k n_k`` its *sensitivity vector*. Both multipoles are
evaluated in one pass (:func:`field_along`), independently of the solver's dipole kernel
(``fusionlab.sim.magnetics._bz_core``), which the tests hold it against; the whole field vector,
which the array calibration needs, is the same with the three unit vectors as the sensors'.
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
    ring_moment,
)

__all__ = ["RingModel", "octupole_kappa", "fit_kappa", "field_along", "field_components",
           "ring_field_model"]

_C_DIPOLE = MU0 / (4.0 * math.pi)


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


def field_along(p: np.ndarray, u: np.ndarray, sensors: np.ndarray, vectors: np.ndarray,
                model: RingModel, directions: tuple[np.ndarray, ...] = ()
                ) -> tuple[np.ndarray, np.ndarray]:
    """What sensors with sensitivity vectors ``vectors`` (K, 3) at ``sensors`` (K, 3) read of
    magnets at p (n, 3) with unit axes u (n, 3): ``v_k . B(s_k)`` (n, K), and its derivatives
    (n, 3 + D, K): d/dp (3 rows), then d/du . d for each direction d (n, 3) (u unconstrained).

    Dipole and octupole in one pass over the shared geometry (``r = s - p``, ``rho``,
    ``a = r . u``, ``r . v``, ``u . v``), every dot product with the sensors a matrix product,
    so that a few samples (the filter's) cost few array operations. With ``n . B = C M F``,

    ``F = 3 (r.v) a / rho^5 - (u.v) / rho^3 - (kappa / 4) [w (u.v) + g (r.v)]``,
    ``w = 15 a^2 / rho^7 - 3 / rho^5``, ``g = a (15 / rho^7 - 35 a^2 / rho^9)``;

    ``dF/dr = c_r r + c_u u + c_v v`` and ``dF/du . d = e_r (r.d) + e_v (d.v)``: the dipole's
    ``c_r = 3 (u.v) / rho^5 - 15 (r.v) a / rho^7``, ``c_u = 3 (r.v) / rho^5``, ``c_v = 3 a /
    rho^5``, ``e_r = c_u``, ``e_v = -1 / rho^3``; the octupole adds ``-(kappa / 4)`` times
    ``beta``, ``alpha``, ``g``, ``alpha``, ``w`` to them, ``alpha = 30 a (u.v) / rho^7 + (r.v)
    s``, ``beta = (u.v) s + (r.v) (315 a^3 / rho^11 - 105 a / rho^9)``, ``s = 15 / rho^7 - 105
    a^2 / rho^9``; and ``dB/dp = -dB/dr``.
    """
    cm = _C_DIPOLE * model.moment_Am2
    q = -0.25 * model.kappa_m2
    S, V = sensors, vectors
    r = S[None, :, :] - p[:, None, :]  # (n, K, 3)
    i2 = 1.0 / np.einsum("nkc,nkc->nk", r, r)
    i3 = i2 * np.sqrt(i2)
    i5 = i3 * i2
    a = u @ S.T - np.einsum("nc,nc->n", p, u)[:, None]  # r . u
    rv = np.einsum("kc,kc->k", S, V)[None, :] - p @ V.T  # r . v
    uv = u @ V.T  # u . v
    a_i5 = a * i5
    # the dipole: F = 3 rv a i5 - uv i3
    F = 3.0 * rv * a_i5 - uv * i3
    c_r = 3.0 * uv * i5 - 15.0 * i2 * rv * a_i5
    c_u = 3.0 * rv * i5
    c_v = 3.0 * a_i5
    e_r = 3.0 * rv * i5
    e_v = -i3
    if q != 0.0:
        i7 = i5 * i2
        i9 = i7 * i2
        a2 = a * a
        w = 15.0 * a2 * i7 - 3.0 * i5
        s15 = 15.0 * i7 - 105.0 * a2 * i9
        g = a * (15.0 * i7 - 35.0 * a2 * i9)
        alpha = 30.0 * a * uv * i7 + rv * s15
        beta = uv * s15 + rv * (a * (315.0 * a2 * i9 * i2 - 105.0 * i9))
        F += q * (w * uv + g * rv)
        c_r += q * beta
        c_u += q * alpha
        c_v += q * g
        e_r += q * alpha
        e_v += q * w
    nd = len(directions)
    out = np.empty((len(p), 3 + nd, S.shape[0]))
    # dB/dp = -C M dF/dr
    grad = c_r[:, :, None] * r + c_u[:, :, None] * u[:, None, :] + c_v[:, :, None] * V[None]
    out[:, :3] = (-cm) * grad.transpose(0, 2, 1)
    if nd:
        D = np.stack(directions, axis=1)  # (n, D, 3)
        rd = D @ S.T - (D @ p[:, :, None])  # (n, D, K): r . d
        out[:, 3:] = cm * (e_r[:, None] * rd + e_v[:, None] * (D @ V.T))
    return cm * F, out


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
