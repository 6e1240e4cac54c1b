"""Tests of the SO(3) and S2 kernels (fusionlab.lie).

Independent paths: scipy ``Rotation`` for Exp / Log / rotation of vectors and the minimal
rotation; numpy's cross product; the single forms against the batch forms; central differences
for the chart's Jacobian; and the edge cases at angle 0 and pi. Seeded, explicit tolerances.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionlab import geometry, lie


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _rotvecs() -> np.ndarray:
    """Generic, tiny (series branch), zero, and near-pi rotation vectors."""
    rng = np.random.default_rng(3)
    return np.vstack([rng.normal(size=(20, 3)), 1e-9 * rng.normal(size=(3, 3)), np.zeros((1, 3)),
                      (math.pi - 1e-4) * np.array([[0.6, 0.8, 0.0], [0.0, 0.0, 1.0]]),
                      (math.pi - 0.1) * _unit(rng, 3)])


# --- SO(3) ------------------------------------------------------------------------------------
def test_so3_exp_log_match_scipy() -> None:
    vs = _rotvecs()
    for v in vs:
        R = lie.so3_exp(v)
        np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(lie.so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(lie.so3_exp_batch(vs), Rotation.from_rotvec(vs).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(lie.so3_log_batch(lie.so3_exp_batch(vs)),
                               Rotation.from_rotvec(vs).as_rotvec(), atol=1e-9)


def test_batch_forms_equal_the_single_forms() -> None:
    vs = _rotvecs()
    Rs = lie.so3_exp_batch(vs)
    for v, R in zip(vs, Rs, strict=True):
        np.testing.assert_allclose(R, lie.so3_exp(v), rtol=0, atol=1e-15)
    logs = lie.so3_log_batch(Rs)
    for R, phi in zip(Rs, logs, strict=True):
        np.testing.assert_allclose(phi, lie.so3_log(R), rtol=0, atol=1e-9)


def test_exp_log_at_zero_and_pi() -> None:
    assert np.array_equal(lie.so3_exp(np.zeros(3)), np.eye(3))
    assert np.array_equal(lie.so3_log(np.eye(3)), np.zeros(3))
    assert np.array_equal(lie.so3_log_batch(np.eye(3)[None]), np.zeros((1, 3)))
    # exactly pi: Log has angle pi and its Exp is the same rotation (the sign of the axis is free)
    rng = np.random.default_rng(7)
    for n in np.vstack([np.eye(3), _unit(rng, 5)]):
        R = Rotation.from_rotvec(math.pi * n).as_matrix()
        for phi in (lie.so3_log(R), lie.so3_log_batch(R[None])[0]):
            assert np.linalg.norm(phi) == pytest.approx(math.pi, abs=1e-9)
            np.testing.assert_allclose(abs(phi @ n), math.pi, atol=1e-9)
            np.testing.assert_allclose(lie.so3_exp(phi), R, atol=1e-12)
    # tiny angles: first order, Exp(phi) = I + [phi]x
    phi = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(lie.so3_exp(phi), np.eye(3) + lie.hat(phi), rtol=0, atol=1e-17)
    np.testing.assert_allclose(lie.so3_log(lie.so3_exp(phi)), phi, rtol=1e-9)


def test_hat_is_the_cross_product_and_skew() -> None:
    rng = np.random.default_rng(8)
    for v, u in zip(rng.normal(size=(10, 3)), rng.normal(size=(10, 3)), strict=True):
        S = lie.hat(v)
        np.testing.assert_array_equal(S, -S.T)
        np.testing.assert_allclose(S @ u, np.cross(v, u), atol=1e-15)


def test_rotate_batch_and_many_match_scipy() -> None:
    vs = _rotvecs()
    rng = np.random.default_rng(9)
    v = rng.normal(size=3)
    V = rng.normal(size=(4, 3))
    rot = Rotation.from_rotvec(vs)
    np.testing.assert_allclose(lie.rotate_batch(vs, v), rot.apply(v), atol=1e-12)
    many = lie.rotate_many(vs, V)
    assert many.shape == (len(vs), len(V), 3)
    for j, vj in enumerate(V):
        np.testing.assert_allclose(many[:, j], rot.apply(vj), atol=1e-12)
        np.testing.assert_allclose(many[:, j], lie.rotate_batch(vs, vj), rtol=0, atol=1e-15)


def test_rotation_about_matches_exp() -> None:
    rng = np.random.default_rng(10)
    for u, angle in zip(_unit(rng, 10), rng.uniform(-math.pi, math.pi, 10), strict=True):
        R = lie.rotation_about(u, float(angle))
        np.testing.assert_allclose(R, Rotation.from_rotvec(angle * u).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R, lie.so3_exp(angle * u), atol=1e-12)
    np.testing.assert_array_equal(lie.rotation_about(np.array([0.0, 0.0, 1.0]), 0.0), np.eye(3))


# --- vectors ----------------------------------------------------------------------------------
def test_cross_products_match_numpy() -> None:
    rng = np.random.default_rng(11)
    u, v = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    np.testing.assert_allclose(lie.cross_rows(u, v), np.cross(u, v), rtol=1e-15, atol=0)
    np.testing.assert_allclose(lie.cross_rows(u, v[0]), np.cross(u, v[0]), rtol=1e-15, atol=0)
    A, B = rng.normal(size=(2, 1, 3)), rng.normal(size=(1, 5, 3))
    out = lie.cross(A, B)
    assert out.shape == (2, 5, 3)
    np.testing.assert_allclose(out, np.cross(A, B), rtol=1e-15, atol=0)


def test_angle_between_is_robust_at_extremes() -> None:
    u = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    v = np.array([[1.0, 1e-9, 0], [-1.0, 0, 0], [0, 2.0, 0], [-1.0, 1e-9, 0]])
    np.testing.assert_allclose(lie.angle_between(u, v), [1e-9, np.pi, np.pi / 2, np.pi - 1e-9],
                               rtol=1e-6)
    assert lie.angle_between(u[0], u[0]) == 0.0
    # scale-free and equal to arccos of the unit vectors' dot product away from 0 and pi
    rng = np.random.default_rng(12)
    a, b = _unit(rng, 50), _unit(rng, 50)
    ang = lie.angle_between(3.0 * a, 0.5 * b)
    np.testing.assert_allclose(ang, np.arccos(np.sum(a * b, axis=1)), atol=1e-7)
    np.testing.assert_allclose(lie.angle_between(a, b[0]), lie.angle_between(a, b[:1]))


def test_axis_to_rotation_is_the_minimal_rotation_taking_z_onto_the_axis() -> None:
    rng = np.random.default_rng(5)
    axes = np.vstack([_unit(rng, 50), [[0, 0, -1.0], [0, 0, 1.0], [1.0, 0, 0]]])
    rot = lie.axis_to_rotation(axes)
    np.testing.assert_allclose(rot.apply([0, 0, 1.0]), axes, atol=1e-12)
    # minimal: the rotation vector is normal to z (no roll) except the flip
    np.testing.assert_allclose(rot.as_rotvec()[:-3, 2], 0.0, atol=1e-12)
    for a, r in zip(axes[:50], rot[:50], strict=True):
        ref, _ = Rotation.align_vectors(a[None], [[0.0, 0.0, 1.0]])
        np.testing.assert_allclose(r.as_matrix(), ref.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(rot[-3].as_rotvec(), [math.pi, 0, 0], atol=1e-12)  # -z
    np.testing.assert_allclose(rot[-2].as_matrix(), np.eye(3), atol=1e-15)  # +z
    # not unit: normalised first
    np.testing.assert_allclose(lie.axis_to_rotation(5.0 * axes[:5]).as_matrix(),
                               rot[:5].as_matrix(), atol=1e-15)


def test_geometry_reexports_the_vector_kernels() -> None:
    assert geometry.angle_between is lie.angle_between
    assert geometry.axis_to_rotation is lie.axis_to_rotation


# --- S2 ---------------------------------------------------------------------------------------
def _special_axes(rng: np.random.Generator) -> np.ndarray:
    return np.vstack([_unit(rng, 100), np.eye(3), -np.eye(3),
                      np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0]]) / [
                          [math.sqrt(2)], [math.sqrt(2)], [math.sqrt(3)]]])


def test_tangent_basis_is_a_right_handed_orthonormal_frame() -> None:
    rng = np.random.default_rng(13)
    for z in _special_axes(rng):
        B = lie.tangent_basis(z)
        assert B.shape == (2, 3)
        np.testing.assert_allclose(B @ B.T, np.eye(2), atol=1e-15)
        np.testing.assert_allclose(B @ z, 0.0, atol=1e-15)
        np.testing.assert_allclose(np.cross(B[0], B[1]), z, atol=1e-15)
    # the value at e_z (the calibration's magnet-axis chart starts there)
    np.testing.assert_array_equal(lie.tangent_basis(np.array([0.0, 0.0, 1.0])),
                                  [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def test_tangent_bases_batch_is_orthonormal_and_equals_row_by_row() -> None:
    rng = np.random.default_rng(14)
    u = _special_axes(rng)
    e1, e2 = lie.tangent_bases(u)
    np.testing.assert_allclose(np.sum(e1 * e1, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.sum(e2 * e2, axis=1), 1.0, atol=1e-15)
    for a, b in [(e1, e2), (e1, u), (e2, u)]:
        np.testing.assert_allclose(np.sum(a * b, axis=1), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.cross(e1, e2), u, atol=1e-15)
    for k in (0, 100, 103):
        f1, f2 = lie.tangent_bases(u[k])
        np.testing.assert_array_equal(f1[0], e1[k])
        np.testing.assert_array_equal(f2[0], e2[k])


def _exp_s2(z: np.ndarray, B: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The inverse of the chart: the point at geodesic coordinates c from z."""
    t = float(np.linalg.norm(c))
    if t == 0.0:
        return z
    return math.cos(t) * z + math.sin(t) * (c / t) @ B


def test_sphere_chart_is_the_log_map() -> None:
    rng = np.random.default_rng(15)
    Z = _special_axes(rng)
    B = np.array([lie.tangent_basis(z) for z in Z])
    a = np.stack([_unit(rng, len(Z)), Z, -Z + 1e-7 * _unit(rng, len(Z))])  # (3, k, 3)
    c = lie.sphere_chart(a, B, Z)
    assert c.shape == (3, len(Z), 2)
    np.testing.assert_allclose(np.linalg.norm(c, axis=-1), lie.angle_between(a, Z), atol=1e-12)
    for s in range(2):
        for k in range(len(Z)):
            np.testing.assert_allclose(_exp_s2(Z[k], B[k], c[s, k]), a[s, k], atol=1e-12)
    np.testing.assert_allclose(c[1], 0.0, atol=1e-15)  # the chart's origin
    np.testing.assert_allclose(lie.sphere_chart(2.5 * a[:2], B, Z), c[:2], atol=1e-12)  # no scale
    np.testing.assert_allclose(np.linalg.norm(c[2], axis=-1), math.pi, atol=1e-6)  # near -z


def test_sphere_chart_jacobian_matches_the_chart_and_central_differences() -> None:
    rng = np.random.default_rng(16)
    for z in _special_axes(rng)[::7]:
        B = lie.tangent_basis(z)
        for a in (lie.so3_exp(rng.normal(size=3) * 0.5) @ z, _unit(rng, 1)[0]):
            c0, c1, J = lie.sphere_chart_jacobian(z, a)

            def chart(x: np.ndarray, z: np.ndarray = z, B: np.ndarray = B) -> np.ndarray:
                return lie.sphere_chart(x[None, None], B[None], z[None])[0, 0]

            np.testing.assert_allclose([c0, c1], chart(a), atol=1e-14)
            eps = 1e-6
            # d chart / d a along the sphere (the formula is exact for unit a): tangent
            # directions only, since the chart is scale-free
            P = np.eye(3) - np.outer(a, a)
            num = np.column_stack([(chart(a + eps * e) - chart(a - eps * e)) / (2 * eps)
                                   for e in np.eye(3)])
            np.testing.assert_allclose(np.array(J) @ P, num @ P, atol=1e-7)
        # at the chart's origin: the value 0 and the limit J = B
        c0, c1, J = lie.sphere_chart_jacobian(z, z)
        np.testing.assert_allclose([c0, c1], 0.0, atol=1e-15)
        np.testing.assert_array_equal(np.array(J), B)


def test_the_batch_kernels_of_the_bulk_graph_equal_the_single_forms() -> None:
    """``hat_batch``, ``tangent_basis_batch`` and ``sphere_chart_jacobian_batch`` row by row
    equal the single forms (every least-aligned-axis case and the chart's origin), and
    ``so3_right_jacobian_inv_batch`` is the first-order map of ``Log(Exp(phi) Exp(d))``."""
    rng = np.random.default_rng(21)
    Z = np.concatenate([_special_axes(rng), _unit(rng, 40)])
    A = np.array([lie.so3_exp(rng.normal(size=3) * 0.4) @ z for z in Z])
    A[:3] = Z[:3]  # the chart's origin: the limit J = B
    np.testing.assert_array_equal(lie.hat_batch(A), np.array([lie.hat(a) for a in A]))
    np.testing.assert_array_equal(lie.tangent_basis_batch(Z),
                                  np.array([lie.tangent_basis(z) for z in Z]))
    c, J = lie.sphere_chart_jacobian_batch(Z, A)
    for k, (z, a) in enumerate(zip(Z, A, strict=True)):
        c0, c1, Jk = lie.sphere_chart_jacobian(z, a)
        np.testing.assert_allclose(c[k], [c0, c1], atol=1e-15)
        np.testing.assert_allclose(J[k], np.array(Jk), atol=1e-14)
    phi = np.concatenate([rng.normal(size=(20, 3)) * 0.8, rng.normal(size=(5, 3)) * 1e-5])
    Jr = lie.so3_right_jacobian_inv_batch(phi)
    eps = 1e-6
    for k, p in enumerate(phi):
        num = np.column_stack([
            (lie.so3_log(lie.so3_exp(p) @ lie.so3_exp(eps * e))
             - lie.so3_log(lie.so3_exp(p) @ lie.so3_exp(-eps * e))) / (2 * eps)
            for e in np.eye(3)])
        np.testing.assert_allclose(Jr[k], num, atol=1e-7)
