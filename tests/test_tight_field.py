"""The raw-reading measurement model (baselines/tight/field.py, model.py): the ring's field
against magpylib's exact geometry, the analytic Jacobians against numerical ones, and the
compressed update against the full 64-reading Kalman update."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines._filterpy_adapter import kf_update
from baselines.tight import (
    ArrayCalibration,
    HallModel,
    RingModel,
    field_along,
    field_components,
    fit_kappa,
    octupole_kappa,
)
from baselines.tight.filter import _compress
from fusionlab.geometry import Pose
from fusionlab.lie import so3_exp
from fusionlab.sim.magnetics import (
    DEFAULT_MAGNETIC_PARAMS,
    dipole_bz,
    dipole_field,
    nominal_sensor_positions,
    ring_field,
    ring_moment,
)

P = DEFAULT_MAGNETIC_PARAMS
GRID = nominal_sensor_positions(P.array)


def _magnets(rng: np.random.Generator, n: int, depth: tuple[float, float]
             ) -> tuple[np.ndarray, np.ndarray]:
    p = np.c_[rng.uniform(-0.04, 0.04, n), rng.uniform(-0.03, 0.03, n),
              -rng.uniform(*depth, n)]
    u = rng.normal(size=(n, 3))
    return p, u / np.linalg.norm(u, axis=1, keepdims=True)


@pytest.mark.parametrize("depth", [0.04, 0.06, 0.09])
def test_dipole_plus_octupole_matches_magpylibs_ring(depth: float) -> None:
    rng = np.random.default_rng(0)
    p, u = _magnets(rng, 24, (depth, depth + 0.005))
    exact = ring_field(p, u, GRID, P)
    model = RingModel.design()
    full = field_components(p, u, GRID, model)[0]
    dip = field_components(p, u, GRID, model.dipole())[0]
    err_full = np.sqrt(np.mean((full - exact) ** 2))
    err_dip = np.sqrt(np.mean((dip - exact) ** 2))
    # the octupole takes out the ring's departure from a dipole: > 20x smaller, and below the
    # 1 uT noise of a reading with a wide margin at every depth of the workspace
    assert err_full < err_dip / 20
    assert err_full < 0.1e-6
    assert np.abs(full - exact).max() < 0.6e-6


def test_the_closed_form_octupole_is_the_one_fitted_to_magpylib() -> None:
    kappa = octupole_kappa(P)
    assert kappa == pytest.approx(-79.875e-6, rel=1e-12)  # 2 c^2 - 3 (a1^2 + a2^2) / 2
    assert fit_kappa(P) == pytest.approx(kappa, rel=0.01)


def test_the_dipole_kernel_along_vectors_is_the_dipole_field() -> None:
    rng = np.random.default_rng(1)
    p, u = _magnets(rng, 5, (0.04, 0.09))
    m = ring_moment(P)
    B = dipole_field(p, m * u, GRID)
    V = rng.normal(scale=0.05, size=(len(GRID), 3)) + [0.0, 0.0, 1.0]
    h, _ = field_along(p, u, GRID, V, RingModel(m, 0.0))
    np.testing.assert_allclose(h, np.einsum("nkc,kc->nk", B, V), rtol=1e-12, atol=1e-20)
    # without vectors the solver's e_z, exactly as before
    ez = np.tile([0.0, 0.0, 1.0], (len(GRID), 1))
    h_z, _ = field_along(p, u, GRID, ez, RingModel(m, 0.0))
    np.testing.assert_allclose(h_z, dipole_bz(p, u, m, GRID), rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("kappa_on", [False, True])
def test_field_gradients_match_numerical(kappa_on: bool) -> None:
    rng = np.random.default_rng(2)
    p, u = _magnets(rng, 4, (0.04, 0.09))
    model = RingModel.design() if kappa_on else RingModel.design().dipole()
    V = rng.normal(scale=0.05, size=(len(GRID), 3)) + [0.0, 0.0, 1.0]
    d = rng.normal(size=(4, 3))
    h, der = field_along(p, u, GRID, V, model, (d,))
    eps = 1e-7
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        num = (field_along(p + e, u, GRID, V, model)[0]
               - field_along(p - e, u, GRID, V, model)[0]) / (2 * eps)
        np.testing.assert_allclose(der[:, i], num, rtol=0, atol=1e-7 * np.abs(der).max())
    num = (field_along(p, u + eps * d, GRID, V, model)[0]
           - field_along(p, u - eps * d, GRID, V, model)[0]) / (2 * eps)
    np.testing.assert_allclose(der[:, 3], num, rtol=0, atol=1e-7 * np.abs(der[:, 3]).max())


def _array(rng: np.random.Generator, q: int = 3) -> ArrayCalibration:
    k = len(GRID)
    T = Pose(rng.normal(scale=3e-3, size=3), Rotation.from_rotvec(rng.normal(scale=0.02, size=3)))
    tilt = rng.normal(scale=0.03, size=(k, 3))
    tilt[:, 2] = 1.0
    U = np.linalg.qr(rng.normal(size=(k, q)))[0]
    return ArrayCalibration.from_array(
        T, GRID + rng.normal(scale=3e-4, size=(k, 3)),
        tilt / np.linalg.norm(tilt, axis=1, keepdims=True), 1 + rng.normal(scale=0.01, size=k),
        rng.normal(scale=1.5e-6, size=k), 1e-6 * (1 + 0.1 * rng.random(k)), nuisance=U,
        nuisance_cov=np.diag([1e-10, 5e-11, 1e-11][:q]))


def _pose_sample(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
    R = so3_exp(rng.normal(scale=0.5, size=3))
    lever = np.array([0.5e-3, -0.3e-3, -12e-3])
    axis = np.array([0.02, -0.03, 1.0])
    axis /= np.linalg.norm(axis)
    p = np.array([0.01, -0.005, -0.065]) - R @ lever
    return R, p, lever, axis


def test_reading_jacobian_wrt_the_body_error_state_matches_numerical() -> None:
    """H = dh/d[dtheta_B, dp_W] at R Exp(dtheta), p + dp, and the magnet's G (position, axis
    turned by dtheta_j), against central differences."""
    rng = np.random.default_rng(3)
    model = HallModel(_array(rng))
    R, p, lever, axis = _pose_sample(rng)
    h, H, G = model.linearize(R, p, lever[None], axis[None])
    h0 = model.predict(R, p, lever[None], axis[None])
    np.testing.assert_allclose(h, h0, rtol=1e-12, atol=1e-12 * np.abs(h0).max())
    eps = 1e-7
    num = np.empty((len(GRID), 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        plus = model.predict(R @ so3_exp(d[:3]), p + d[3:], lever[None], axis[None])[0]
        minus = model.predict(R @ so3_exp(-d[:3]), p - d[3:], lever[None], axis[None])[0]
        num[:, i] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(H[0], num, rtol=0, atol=2e-6 * np.abs(num).max())
    # G: the position block is dh/dp_WM (= dh/dp); the axis block the rotation of the axis alone
    np.testing.assert_allclose(G[0][:, :3], H[0][:, 3:], rtol=1e-12)
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        lever_fixed = R @ lever  # keep the magnet where it is: turn the axis only
        up = model.predict(np.eye(3), p + lever_fixed, np.zeros((1, 3)),
                           (R @ so3_exp(d) @ axis)[None])[0]
        dn = model.predict(np.eye(3), p + lever_fixed, np.zeros((1, 3)),
                           (R @ so3_exp(-d) @ axis)[None])[0]
        np.testing.assert_allclose(G[0][:, 3 + j], (up - dn) / (2 * eps), rtol=0,
                                   atol=2e-6 * np.abs(G[0][:, 3:]).max())


@pytest.mark.parametrize("dropped_k, extra", [(0, False), (0, True), (5, False), (5, True)])
def test_information_and_compression_equal_the_full_kalman_update(dropped_k: int,
                                                                   extra: bool) -> None:
    """The sample's information (the used sensors' noise with the nuisance and the extra pose
    variance) and its 6-row compression give the same posterior and NIS as filterpy's update
    on every used reading with the dense noise."""
    rng = np.random.default_rng(4 + dropped_k)
    model = HallModel(_array(rng), noise_scale=1.3)
    R, p, lever, axis = _pose_sample(rng)
    _, H, G = model.linearize(R, p, lever[None], axis[None])
    H, G = H[0], G[0]
    k = len(GRID)
    y = rng.normal(scale=2e-6, size=k)
    dropped = np.zeros(k, bool)
    dropped[rng.choice(k, dropped_k, replace=False)] = True
    vp, va = (2e-8, 3e-5) if extra else (0.0, 0.0)
    yz = np.where(dropped, 0.0, y)
    Hz = np.where(dropped[:, None], 0.0, H)
    A, b, c = model.information(yz, Hz, G, dropped if dropped_k else None, vp, va)
    used = ~dropped
    Rz = model.R_z[np.ix_(used, used)] + (vp * G[used, :3] @ G[used, :3].T
                                          + va * G[used, 3:] @ G[used, 3:].T)
    W = np.linalg.inv(Rz)
    np.testing.assert_allclose(A, H[used].T @ W @ H[used], rtol=1e-8)
    np.testing.assert_allclose(b, H[used].T @ W @ y[used], rtol=1e-8)
    assert c == pytest.approx(float(y[used] @ W @ y[used]), rel=1e-8)
    P = np.diag([1e-4] * 3 + [1e-7] * 3)
    blk = _compress(A, b, c)
    small = kf_update(P, blk.y6, blk.H6, np.ones(6))
    # the full update: whitened readings through filterpy
    L = np.linalg.cholesky(Rz)
    yw = np.linalg.solve(L, y[used])
    Hw = np.linalg.solve(L, H[used])
    full = kf_update(P, yw, Hw, np.ones(int(used.sum())))
    np.testing.assert_allclose(small.dx, full.dx, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(small.P, full.P, rtol=1e-7, atol=1e-18)
    assert small.nis + blk.perp == pytest.approx(full.nis, rel=1e-7)


def test_stacked_information_and_a_joint_compression_equal_the_samples_one_by_one() -> None:
    """``information_batch`` of three samples (one without extra variance) equals
    ``information`` of each; their summed information, compressed once, gives filterpy's
    update on all 192 whitened readings stacked (the filter's joint step of a frame)."""
    rng = np.random.default_rng(11)
    model = HallModel(_array(rng), noise_scale=1.2)
    poses = [_pose_sample(rng) for _ in range(3)]
    H = np.stack([model.linearize(R, p, lv[None], ax[None])[1][0] for R, p, lv, ax in poses])
    G = np.stack([model.linearize(R, p, lv[None], ax[None])[2][0] for R, p, lv, ax in poses])
    y = rng.normal(scale=2e-6, size=(3, len(GRID)))
    vp, va = np.array([2e-8, 0.0, 1e-8]), np.array([3e-5, 0.0, 2e-5])
    A, b, c = model.information_batch(y, H, G, vp, va)
    for j in range(3):
        Aj, bj, cj = model.information(y[j], H[j], G[j], None, float(vp[j]), float(va[j]))
        np.testing.assert_allclose(A[j], Aj, rtol=1e-10)
        np.testing.assert_allclose(b[j], bj, rtol=1e-10)
        assert c[j] == pytest.approx(cj, rel=1e-10)
    P = np.diag([1e-4] * 3 + [1e-7] * 3)
    blk = _compress(A.sum(axis=0), b.sum(axis=0), float(c.sum()))
    joint = kf_update(P, blk.y6, blk.H6, np.ones(6))
    yw, Hw = [], []
    for j in range(3):
        Rz = model.R_z + vp[j] * G[j, :, :3] @ G[j, :, :3].T + va[j] * G[j, :, 3:] @ G[j, :, 3:].T
        L = np.linalg.cholesky(Rz)
        yw.append(np.linalg.solve(L, y[j]))
        Hw.append(np.linalg.solve(L, H[j]))
    full = kf_update(P, np.concatenate(yw), np.vstack(Hw), np.ones(3 * len(GRID)))
    np.testing.assert_allclose(joint.dx, full.dx, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(joint.P, full.P, rtol=1e-7, atol=1e-18)
    assert joint.nis + blk.perp == pytest.approx(full.nis, rel=1e-7)
