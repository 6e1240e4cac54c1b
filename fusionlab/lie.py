"""SO(3) and unit-sphere (S2) kernels on plain arrays: the one home of these helpers.

:mod:`fusionlab.geometry` works on :class:`scipy.spatial.transform.Rotation` objects (poses,
composition, interpolation, alignment); this module holds what the estimators need on raw
rotation matrices and vectors, single and in batches, where a ``Rotation`` per call would cost
more than the formula: ``Exp`` / ``Log`` (Rodrigues), the skew matrix, rotating vectors by many
rotation vectors, cross products, the angle between vectors, the minimal rotation taking z onto
an axis, and on S2 tangent bases, the chart (log map) at a unit vector and its Jacobian.

Conventions: a rotation vector ``phi`` is axis times angle (frames as in docs/conventions.md),
``Exp(phi) = I + sin(t)/t [phi]x + (1 - cos t)/t^2 [phi]x^2`` with ``t = |phi|``; ``Log`` is its
inverse with angles in [0, pi]; ``[v]x u = v x u``. Every function here is checked against scipy
``Rotation`` in ``tests/test_lie.py``; the closed forms are kept (not replaced by scipy calls)
because the filters' numbers are fixed by them to the last bit, and scipy is used where it is the
formula (angles near pi in :func:`so3_log_batch`, the rotation of :func:`axis_to_rotation`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "hat",
    "hat_batch",
    "so3_exp",
    "so3_log",
    "so3_exp_batch",
    "so3_log_batch",
    "so3_right_jacobian_inv_batch",
    "rotate_batch",
    "rotate_many",
    "rotation_about",
    "cross",
    "cross_rows",
    "angle_between",
    "axis_to_rotation",
    "tangent_basis",
    "tangent_bases",
    "tangent_basis_batch",
    "sphere_chart",
    "sphere_chart_jacobian",
    "sphere_chart_jacobian_batch",
]

_I3 = np.eye(3)
#: below this squared angle (rad^2) Exp uses the second-order series of its coefficients
_SMALL_T2 = 1e-12


# --- SO(3) ------------------------------------------------------------------------------------
def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix ``[v]x`` with ``[v]x u = v x u``."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def hat_batch(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) skew matrices ``[v_i]x`` of the rows of v (n, 3)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: ``Exp(phi) = I + sin(t)/t [phi]x + (1 - cos t)/t^2 [phi]x^2``, t = |phi|."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    t2 = x * x + y * y + z * z
    if t2 < _SMALL_T2:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    # [phi]x^2 = phi phi^T - t^2 I
    return np.array([
        [1.0 + b * (x * x - t2), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 + b * (y * y - t2), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - t2)],
    ])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix: ``theta = atan2(|v|/2, (tr R - 1)/2)``,
    ``phi = theta / (2 sin theta) v`` with ``v = vee(R - R^T)``; near pi from the symmetric part.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    theta = math.atan2(s, c)
    if theta < 1e-6:
        f = 0.5 * (1.0 + theta * theta / 6.0)
    elif theta < 3.0:
        f = 0.5 * theta / s
    else:  # near pi: axis from (R + R^T)/2 = cos(t) I + (1 - cos t) n n^T
        S = 0.5 * (R + R.T) - c * _I3
        k = int(np.argmax(np.diag(S)))
        n = S[:, k] / math.sqrt(max(S[:, k] @ S[:, k], 1e-300))
        if n @ np.array([vx, vy, vz]) < 0:
            n = -n
        return theta * n
    return np.array([f * vx, f * vy, f * vz])


def _exp_coefficients(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t^2, sin(t)/t, (1 - cos t)/t^2)`` of rotation vectors (k, 3), series below 1e-6 rad."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < _SMALL_T2
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    return t2, a, b


def so3_exp_batch(phi: np.ndarray) -> np.ndarray:
    """``Exp`` of rotation vectors (k, 3) -> (k, 3, 3)."""
    t2, a, b = _exp_coefficients(phi)
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    R = np.empty((len(phi), 3, 3))
    R[:, 0, 0] = 1.0 + b * (x * x - t2)
    R[:, 0, 1] = b * x * y - a * z
    R[:, 0, 2] = b * x * z + a * y
    R[:, 1, 0] = b * x * y + a * z
    R[:, 1, 1] = 1.0 + b * (y * y - t2)
    R[:, 1, 2] = b * y * z - a * x
    R[:, 2, 0] = b * x * z - a * y
    R[:, 2, 1] = b * y * z + a * x
    R[:, 2, 2] = 1.0 + b * (z * z - t2)
    return R


def so3_log_batch(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (k, 3) of rotation matrices (k, 3, 3) (scipy for angles near pi)."""
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
                 axis=1)
    s = 0.5 * np.sqrt(np.einsum("ij,ij->i", v, v))
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    small = theta < 1e-6
    f = np.where(small, 0.5 * (1.0 + theta * theta / 6.0), 0.5 * theta / np.where(small, 1, s))
    out = f[:, None] * v
    far = theta >= 3.0
    if far.any():
        out[far] = Rotation.from_matrix(R[far]).as_rotvec()
    return out


def so3_right_jacobian_inv_batch(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobians of rotation vectors (k, 3) -> (k, 3, 3), so that
    ``Log(Exp(phi) Exp(d)) = phi + Jr^-1(phi) d`` to first order in d:
    ``Jr^-1 = I + [phi]x / 2 + (1 / t^2 - (1 + cos t) / (2 t sin t)) [phi]x^2`` (the coefficient's
    series ``1/12 + t^2/720`` below 1e-3 rad)."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < 1e-6
    t = np.sqrt(np.where(small, 1.0, t2))
    c = np.where(small, 1.0 / 12.0 + t2 / 720.0,
                 1.0 / np.where(small, 1.0, t2) - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    H = hat_batch(phi)
    return np.eye(3) + 0.5 * H + c[:, None, None] * (H @ H)


def rotate_batch(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Exp(phi_k) v`` for rotation vectors (k, 3) and one vector v (3,) (Rodrigues)."""
    _, a, b = _exp_coefficients(phi)
    pxv = cross_rows(phi, v)
    return v + a[:, None] * pxv + b[:, None] * cross_rows(phi, pxv)


def rotate_many(phi: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``Exp(phi_k) v_j`` for rotation vectors (k, 3) and vectors (m, 3): (k, m, 3)."""
    _, a, b = _exp_coefficients(phi)
    P = phi[:, None, :]
    pxv = cross(P, V[None, :, :])
    return V[None, :, :] + a[:, None, None] * pxv + b[:, None, None] * cross(P, pxv)


def rotation_about(u: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` (rad) about the unit vector ``u`` (axis-angle Rodrigues:
    ``c I + s [u]x + (1 - c) u u^T``); ``so3_exp(angle * u)`` up to rounding."""
    x, y, z = float(u[0]), float(u[1]), float(u[2])
    c, s_ = math.cos(angle), math.sin(angle)
    k = 1.0 - c
    return np.array([[c + x * x * k, x * y * k - z * s_, x * z * k + y * s_],
                     [y * x * k + z * s_, c + y * y * k, y * z * k - x * s_],
                     [z * x * k - y * s_, z * y * k + x * s_, c + z * z * k]])


# --- vectors ----------------------------------------------------------------------------------
def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Broadcasting cross product over the last axis (np.cross is slow on small arrays)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def cross_rows(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) with (k, 3) or (3,) (np.cross is slow on small arrays)."""
    out = np.empty(u.shape if u.ndim == 2 else v.shape)
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    out[:, 0] = u1 * v2 - u2 * v1
    out[:, 1] = u2 * v0 - u0 * v2
    out[:, 2] = u0 * v1 - u1 * v0
    return out


def angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle (rad) between vectors along the last axis; robust near 0 and pi (atan2 form).

    The vectors need not be unit: ``atan2(|u x v|, u . v)`` is scale-free.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    c = np.linalg.norm(np.cross(u, v), axis=-1)
    dot = np.sum(u * v, axis=-1)
    return np.arctan2(c, dot)


def axis_to_rotation(axes: np.ndarray) -> Rotation:
    """The minimal rotation taking z onto each axis (N, 3) (normalised first; roll about the
    axis zero; -z gives pi about x).

    Used to give a 5-DoF (position + axis) estimate a full orientation for export; the roll part
    is arbitrary and such estimates are scored by direction, not rotation.
    """
    axes = np.atleast_2d(np.asarray(axes, dtype=np.float64))
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    c = np.cross(z, axes)
    sin = np.linalg.norm(c, axis=1)
    cos = axes @ z
    angle = np.arctan2(sin, cos)
    rotvec = np.zeros_like(axes)
    ok = sin > 1e-12
    rotvec[ok] = c[ok] / sin[ok, None] * angle[ok, None]
    flip = (~ok) & (cos < 0)
    rotvec[flip] = np.array([np.pi, 0.0, 0.0])
    return Rotation.from_rotvec(rotvec)


# --- the unit sphere S2 -----------------------------------------------------------------------
def _basis_rows(z: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The rows of :func:`tangent_basis` as plain floats."""
    zx, zy, zz = z.tolist()
    ax, ay, az = abs(zx), abs(zy), abs(zz)
    if ax <= ay and ax <= az:  # e = x: z x e = (0, zz, -zy)
        b1 = (0.0, zz, -zy)
    elif ay <= az:  # e = y: (-zz, 0, zx)
        b1 = (-zz, 0.0, zx)
    else:  # e = z: (zy, -zx, 0)
        b1 = (zy, -zx, 0.0)
    n = math.sqrt(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2])
    ux, uy, uz = b1[0] / n, b1[1] / n, b1[2] / n
    return (ux, uy, uz), (zy * uz - zz * uy, zz * ux - zx * uz, zx * uy - zy * ux)


def tangent_basis(z: np.ndarray) -> np.ndarray:
    """(2, 3): rows b1, b2, an orthonormal basis of the plane normal to the unit vector z
    (``b1 = z x e / |z x e|`` with e the coordinate axis least aligned with z, ties to x then
    y; ``b2 = z x b1``, so that ``(b1, b2, z)`` is right-handed). Continuous except where the
    least aligned axis switches; at ``z = e_z`` it is ``((0, 1, 0), (-1, 0, 0))``."""
    return np.array(_basis_rows(z))


def tangent_bases(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent vectors (e1, e2), each (N, 3), at unit axes u (N, 3): the simulator's
    magnetic solver's basis (fusionlab/sim/magnetics.py).

    ``e1 = normalize(h x u)`` with the helper ``h = x`` unless ``|u_x| > 0.8`` (then y);
    ``e2 = u x e1``, so that ``(e1, e2, u)`` is right-handed. Another rule than
    :func:`tangent_basis` (both are valid charts; each is kept because the numbers of its users,
    the recorded solver iterates and the filters' residual coordinates, depend on it to the last
    bit). The basis jumps where the helper switches, which is harmless for a solver that
    re-derives it at every iterate.
    """
    u = np.atleast_2d(np.asarray(axes, dtype=float))
    helper = np.zeros_like(u)
    use_y = np.abs(u[:, 0]) > 0.8
    helper[~use_y, 0] = 1.0
    helper[use_y, 1] = 1.0
    e1 = cross_rows(helper, u)
    e1 /= np.sqrt(np.sum(e1 * e1, axis=1, keepdims=True))
    return e1, cross_rows(u, e1)


def tangent_basis_batch(Z: np.ndarray) -> np.ndarray:
    """:func:`tangent_basis` of unit vectors (k, 3) -> (k, 2, 3), row by row the same rule
    (the least aligned coordinate axis, ties to x then y)."""
    Z = np.asarray(Z, dtype=np.float64)
    a = np.abs(Z)
    ex = (a[:, 0] <= a[:, 1]) & (a[:, 0] <= a[:, 2])
    ey = ~ex & (a[:, 1] <= a[:, 2])
    ez = ~ex & ~ey
    b1 = np.zeros_like(Z)
    b1[ex, 1], b1[ex, 2] = Z[ex, 2], -Z[ex, 1]
    b1[ey, 0], b1[ey, 2] = -Z[ey, 2], Z[ey, 0]
    b1[ez, 0], b1[ez, 1] = Z[ez, 1], -Z[ez, 0]
    b1 /= np.sqrt(np.einsum("ij,ij->i", b1, b1))[:, None]
    return np.stack([b1, cross_rows(Z, b1)], axis=1)


def sphere_chart(a: np.ndarray, B: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Chart (log map) of S2 at each of k unit vectors ``Z`` (k, 3), with tangent bases ``B``
    (k, 2, 3) (rows as :func:`tangent_basis`), of vectors ``a`` (s, k, 3): (s, k, 2),
    ``theta / sin(theta) B a`` with theta the angle between a and z (the coordinates of the
    geodesic from z to a/|a|; a need not be unit); ``B a`` where ``sin(theta) <= 1e-12``."""
    w = np.einsum("skd,kjd->skj", a, B)
    s = np.sqrt(np.einsum("skj,skj->sk", w, w))
    theta = np.arctan2(s, np.einsum("skd,kd->sk", a, Z))
    ok = s > 1e-12
    return w * np.where(ok, theta / np.where(ok, s, 1.0), 1.0)[:, :, None]


def sphere_chart_jacobian(z: np.ndarray, a: np.ndarray
                          ) -> tuple[float, float, tuple[tuple[float, float, float], ...]]:
    """Chart of S2 at the unit vector z (basis :func:`tangent_basis`) of one vector a, and its
    Jacobian, in plain floats: ``(c0, c1, J)`` with ``c = (theta/s) w`` and ``J = d c / d a``
    (2 rows of 3), where ``w = B a``, ``s = |w|``, ``cos = z.a``, ``theta = atan2(s, cos)``:
    ``J = (theta/s) B + w [((s cos - theta)/s^3) w^T B - z^T]`` (exact for unit a; the limit
    ``J = B`` below ``s = 1e-8``)."""
    (ux, uy, uz), (vx, vy, vz) = _basis_rows(z)
    zx, zy, zz = z.tolist()
    ax, ay, az = a.tolist()
    w0 = ux * ax + uy * ay + uz * az
    w1 = vx * ax + vy * ay + vz * az
    c = zx * ax + zy * ay + zz * az
    s = math.hypot(w0, w1)
    theta = math.atan2(s, c)
    if s < 1e-8:
        r = 1.0
        J = ((ux, uy, uz), (vx, vy, vz))
    else:
        r = theta / s
        k = (s * c - theta) / (s * s * s)
        dx_ = k * (w0 * ux + w1 * vx) - zx
        dy_ = k * (w0 * uy + w1 * vy) - zy
        dz_ = k * (w0 * uz + w1 * vz) - zz
        J = ((r * ux + w0 * dx_, r * uy + w0 * dy_, r * uz + w0 * dz_),
             (r * vx + w1 * dx_, r * vy + w1 * dy_, r * vz + w1 * dz_))
    return r * w0, r * w1, J


def sphere_chart_jacobian_batch(Z: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sphere_chart_jacobian` of k pairs: the chart at unit vectors ``Z`` (k, 3) of unit
    vectors ``A`` (k, 3) -> ``(c (k, 2), J (k, 2, 3))``, the same formula (the limit ``J = B``
    below ``s = 1e-8``)."""
    B = tangent_basis_batch(Z)
    w = np.einsum("kjd,kd->kj", B, A)
    c = np.einsum("kd,kd->k", Z, A)
    s = np.sqrt(np.einsum("kj,kj->k", w, w))
    theta = np.arctan2(s, c)
    tiny = s < 1e-8
    ss = np.where(tiny, 1.0, s)
    r = np.where(tiny, 1.0, theta / ss)
    k = np.where(tiny, 0.0, (ss * c - theta) / (ss * ss * ss))
    d = k[:, None] * np.einsum("kj,kjd->kd", w, B) - Z  # (k, 3)
    J = r[:, None, None] * B + np.where(tiny[:, None, None], 0.0, w[:, :, None] * d[:, None, :])
    return r[:, None] * w, J
