"""The trajectory Cramér-Rao bound (evaluation/bound.py): its Jacobians against numerical ones,
the graph's marginals against a dense inverse, what more information does, the single-sample
bound, EVO's noise model against the simulator, a Monte-Carlo efficient estimator, and the bound
of a simulated dataset (and "not available" where it is not defined)."""

from __future__ import annotations

import math
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.bound import (
    BoundInputs,
    BoundOptions,
    BoundUnavailable,
    EvoFactors,
    HallModel,
    RecordingBound,
    TrainingInformation,
    comparison_bound,
    evo_step_jacobians,
    frame_covariances,
    pose_jacobian,
    reading_gradients,
    sample_pose5_jacobian,
    simulated_inputs,
    simulator_source,
    single_sample_covariance,
)
from fusionlab.sim.magnetics import dipole_field, nominal_sensor_positions
from fusionlab.sim.presets import PRESETS
from fusionlab.types import OPTIONAL_RAW_STREAMS, Dataset


# ----------------------------------------------------------------------------------------------
# a small hand-built case
# ----------------------------------------------------------------------------------------------
def _model(rng: np.random.Generator, *, noise_T: float = 1e-6, grid: int = 8,
           pitch: float = 0.02) -> HallModel:
    xs = (np.arange(grid) - (grid - 1) / 2) * pitch
    gx, gy = np.meshgrid(xs, xs)
    sensors = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    k = len(sensors)
    sensors = sensors + rng.normal(scale=3e-4, size=(k, 3))
    tilt = np.zeros((k, 3))
    tilt[:, :2] = rng.normal(scale=math.radians(2.0), size=(k, 2))
    axes = Rotation.from_rotvec(tilt).apply([0.0, 0.0, 1.0])
    R_WS = Rotation.from_rotvec(rng.normal(scale=0.02, size=3))
    t_WS = rng.normal(scale=3e-3, size=3)
    m_B = np.array([0.03, -0.02, 1.0])
    return HallModel(sensors_S=sensors, axes_S=axes, gains=1.0 + rng.normal(scale=0.01, size=k),
                     moment_Am2=0.16, noise_T=noise_T, background_std_T=0.5e-6,
                     R_SW=R_WS.inv().as_matrix(), t_SW=-R_WS.inv().apply(t_WS),
                     p_BM_m=np.array([6e-4, -5e-4, -0.012]), m_B=m_B / np.linalg.norm(m_B))


def _pose(R: np.ndarray, p: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(R), p)


def _poses(rng: np.random.Generator, n: int, *, depth: float = 0.065, motion: float = 1.0
           ) -> tuple[np.ndarray, np.ndarray]:
    """A capsule turning and moving below the array (``motion`` 1: 0.15 rad and 4 mm per axis
    and frame, so that every term of the Jacobians shows)."""
    rv = np.cumsum(rng.normal(scale=0.15 * motion, size=(n, 3)), axis=0)
    R = Rotation.from_rotvec(rv).as_matrix()
    p = np.array([0.0, 0.0, -depth]) + np.cumsum(rng.normal(scale=4e-3 * motion, size=(n, 3)),
                                                 axis=0)
    return R, p


def _case(seed: int = 0, *, n: int = 6, per_frame: int = 2, noise_T: float = 1e-6,
          grid: int = 8, evo: bool = True, background: bool = True, anchored: bool = True,
          lost: tuple[int, ...] = (3,), outlier: int | None = 2, evo_scale: float = 1.0,
          attach: str = "nearest", motion: float = 1.0) -> BoundInputs:
    """n frames; ``per_frame`` samples between each frame and the next (near the geodesic
    between them), attached to the nearest frame or interpolated; EVO steps between tracked
    frames, a relocalization across each lost frame, an outlier frame; drift; the background."""
    rng = np.random.default_rng(seed)
    model = _model(rng, noise_T=noise_T, grid=grid)
    R, p = _poses(rng, n, motion=motion)
    f, alpha, sR, sp = [], [], [], []
    for i in range(n - 1):
        for j in range(per_frame):
            frac = (j + 0.5) / per_frame
            T = _pose(R[i], p[i]).slerp(frac, _pose(R[i + 1], p[i + 1]))
            T = T.compose(gtsam.Pose3.Expmap(rng.normal(scale=1e-4 * motion, size=6)))
            sR.append(T.rotation().matrix())
            sp.append(T.translation())
            if attach == "interpolate":
                f.append(i)
                alpha.append(frac)
            else:
                f.append(i if frac < 0.5 else i + 1)
    R_BC = Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix()
    t_BC = np.array([1e-3, -5e-4, 8e-4])
    factors = None
    if evo:
        tracked = [i for i in range(n) if i not in lost]
        a = np.array(tracked[:-1])
        b = np.array(tracked[1:])
        step = a == b - 1
        m = len(a)
        factors = EvoFactors(
            a=a, b=b, step=step, scale=np.full(m, evo_scale),
            rot_std=np.where(step, 2e-4, 0.015), trans_std=np.where(step, 6e-6, 6e-4),
            travel=np.where(step, 2e-3, 0.0), bias_prior_std=(0.02, 0.003),
            bias_walk_std=np.column_stack([np.full(n, 2e-3), np.full(n, 4e-4)]),
            outliers=() if outlier is None else (outlier,), outlier_std=(0.035, 0.002),
            outlier_scale=np.full(n, evo_scale))
    return BoundInputs(R=R, p=p, sample_R=np.array(sR), sample_p=np.array(sp),
                       sample_frame=np.array(f), model=model, R_BC=R_BC, t_BC=t_BC,
                       evo=factors, options=BoundOptions(anchored=anchored,
                                                         background=background, attach=attach),
                       sample_alpha=np.array(alpha) if attach == "interpolate" else None)


def _psd_at_least(big: np.ndarray, small: np.ndarray, rtol: float = 1e-9) -> bool:
    """big - small is positive semi-definite (to rounding), for every stacked matrix."""
    d = big - small
    ev = np.linalg.eigvalsh(0.5 * (d + np.swapaxes(d, -1, -2)))
    scale = np.abs(np.linalg.eigvalsh(big)).max(axis=-1, keepdims=True)
    return bool(np.all(ev >= -rtol * scale))


# ----------------------------------------------------------------------------------------------
# Jacobians against numerical ones
# ----------------------------------------------------------------------------------------------
def _readings(model: HallModel, p_S: np.ndarray, u_S: np.ndarray) -> np.ndarray:
    """g_k n_k . B(s_k) from the dipole's full field (not the rotated-frame B_z)."""
    b = dipole_field(p_S[None], model.moment_Am2 * u_S[None], model.sensors_S)[0]
    return model.gains * np.einsum("kc,kc->k", b, model.axes_S)


def test_reading_gradients_match_the_dipole_field_numerically() -> None:
    rng = np.random.default_rng(1)
    model = _model(rng)
    p = np.array([0.004, -0.007, -0.07])
    u = np.array([0.3, -0.2, 0.93])
    u /= np.linalg.norm(u)
    val, G_p, G_u = reading_gradients(model, p[None], u[None])
    assert np.allclose(val[0], _readings(model, p, u), rtol=1e-12, atol=1e-18)
    h = 1e-7
    num_p = np.column_stack([(_readings(model, p + h * e, u) - _readings(model, p - h * e, u))
                             / (2 * h) for e in np.eye(3)])
    assert np.allclose(G_p[0], num_p, rtol=1e-6, atol=1e-6 * np.abs(num_p).max())
    for d in (np.cross(u, [1.0, 0, 0]), np.cross(u, [0, 1.0, 0])):  # tangent directions
        d = d / np.linalg.norm(d)
        plus = (u + h * d) / np.linalg.norm(u + h * d)
        minus = (u - h * d) / np.linalg.norm(u - h * d)
        num = (_readings(model, p, plus) - _readings(model, p, minus)) / (2 * h)
        assert np.allclose(G_u[0] @ d, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())


def test_pose_jacobian_matches_numerical() -> None:
    rng = np.random.default_rng(2)
    model = _model(rng)
    R, p = _poses(rng, 3)
    H = pose_jacobian(model, R, p)
    h = 1e-7
    for i in range(3):
        X = _pose(R[i], p[i])

        def read(d: np.ndarray, X: gtsam.Pose3 = X) -> np.ndarray:
            Y = X.compose(gtsam.Pose3.Expmap(d))
            p_S, u_S = model.magnet_S(Y.rotation().matrix()[None], Y.translation()[None])
            return _readings(model, p_S[0], u_S[0])

        num = np.column_stack([(read(h * e) - read(-h * e)) / (2 * h) for e in np.eye(6)])
        assert np.allclose(H[i], num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_sample_pose5_jacobian_matches_numerical() -> None:
    rng = np.random.default_rng(3)
    model = _model(rng)
    R, p = _poses(rng, 2)
    J = sample_pose5_jacobian(model, R, p)
    p_S0, u_S0 = model.magnet_S(R, p)
    from fusionlab.lie import tangent_bases

    e1, e2 = tangent_bases(u_S0)
    h = 1e-7
    for i in range(2):
        X = _pose(R[i], p[i])

        def five(d: np.ndarray, X: gtsam.Pose3 = X, i: int = i) -> np.ndarray:
            Y = X.compose(gtsam.Pose3.Expmap(d))
            ps, us = model.magnet_S(Y.rotation().matrix()[None], Y.translation()[None])
            return np.r_[ps[0], e1[i] @ us[0], e2[i] @ us[0]]

        num = np.column_stack([(five(h * e) - five(-h * e)) / (2 * h) for e in np.eye(6)])
        assert np.allclose(J[i], num, rtol=1e-6, atol=1e-9)


def test_evo_step_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(4)
    R, p = _poses(rng, 2)
    R_BC = Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix()
    t_BC = np.array([1e-3, -5e-4, 8e-4])
    s = 1.07
    A_a, A_b = evo_step_jacobians(R_BC, t_BC, R[:1], p[:1], R[1:], p[1:], s)
    T_BC = _pose(R_BC, t_BC)

    def meas(Xa: gtsam.Pose3, Xb: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        Ca, Cb = Xa.compose(T_BC), Xb.compose(T_BC)
        rel = Ca.between(Cb)
        return rel.rotation().matrix(), s * rel.translation()

    Xa, Xb = _pose(R[0], p[0]), _pose(R[1], p[1])
    R0, t0 = meas(Xa, Xb)
    h = 1e-7

    def residual(da: np.ndarray, db: np.ndarray) -> np.ndarray:
        Rm, tm = meas(Xa.compose(gtsam.Pose3.Expmap(da)), Xb.compose(gtsam.Pose3.Expmap(db)))
        return np.r_[Rotation.from_matrix(R0.T @ Rm).as_rotvec(), tm - t0]

    z = np.zeros(6)
    num_a = np.column_stack([(residual(h * e, z) - residual(-h * e, z)) / (2 * h)
                             for e in np.eye(6)])
    num_b = np.column_stack([(residual(z, h * e) - residual(z, -h * e)) / (2 * h)
                             for e in np.eye(6)])
    assert np.allclose(A_a[0], num_a, rtol=1e-6, atol=1e-8)
    assert np.allclose(A_b[0], num_b, rtol=1e-6, atol=1e-8)


def test_single_sample_bound_is_the_solvers_crb_for_an_ideal_array() -> None:
    from fusionlab.sim.mag_solver import crb
    from fusionlab.sim.magnetics import DEFAULT_MAGNETIC_PARAMS

    sensors = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
    k = len(sensors)
    model = HallModel(sensors_S=sensors, axes_S=np.tile([0.0, 0, 1], (k, 1)), gains=np.ones(k),
                      moment_Am2=0.16, noise_T=2e-6, background_std_T=0.5e-6,
                      R_SW=np.eye(3), t_SW=np.zeros(3), p_BM_m=np.zeros(3),
                      m_B=np.array([0.0, 0, 1]))
    rng = np.random.default_rng(5)
    p = np.column_stack([rng.uniform(-0.03, 0.03, (20, 2)), rng.uniform(-0.09, -0.04, 20)])
    u = rng.normal(size=(20, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cov = single_sample_covariance(model, p, u, background=False)
    ref = crb(p, u, sensors, 0.16, 2e-6)
    assert np.allclose(np.sqrt(np.einsum("nii->n", cov[:, :3, :3])), ref.position_std_m,
                       rtol=1e-10)
    assert np.allclose(np.sqrt(np.einsum("nii->n", cov[:, 3:, 3:])), ref.axis_std_rad,
                       rtol=1e-10)
    # the background as a nuisance only adds uncertainty
    assert _psd_at_least(single_sample_covariance(model, p, u, background=True), cov)


# ----------------------------------------------------------------------------------------------
# the graph's marginals against an independent dense computation
# ----------------------------------------------------------------------------------------------
def _dense_covariances(inp: BoundInputs, prior: np.ndarray | None = None) -> np.ndarray:
    """The bound by stacking every raw row (64 per sample, 6 per EVO measurement, the priors)
    of J and Sigma^-1, numpy's inverse of J^T Sigma^-1 J, the frame blocks read off. Independent
    of the factor graph: no QR reduction, no whitening per factor, the outlier as its own
    6-vector (camera frame) instead of a second pose, adjoints from GTSAM's Pose3.

    With ``prior`` (the calibration's prior information, ``BoundOptions.calibration``
    "trained"): the calibration (and the background) one more column block of every sample's
    rows, ``prior`` added to its information; with the coil residual unknown, each sample's
    coil currents its own columns (the model's raw ``G_true - G_model``, no projection)."""
    from evaluation.bound import WEAK_PRIOR_STD, calibration_jacobian, nuisance_dim

    n = len(inp.R)
    opts, model, evo = inp.options, inp.model, inp.evo
    cols: dict[tuple[str, int], int] = {}
    coil = opts.coil_residual == "unknown"
    trained = prior is not None
    d_c = nuisance_dim(model, opts.background)
    n_coils = model.coil_residual.shape[1] if coil else 0

    def col(kind: str, i: int, d: int = 6) -> int:
        if (kind, i) not in cols:
            cols[(kind, i)] = sum(_DIMS[k] for k, _ in cols)
        return cols[(kind, i)]

    _DIMS = {"x": 6, "b": 6, "z": 6, "g": 3, "c": d_c, "q": n_coils}
    rows: list[tuple[dict[tuple[str, int], np.ndarray], np.ndarray]] = []  # blocks, sigmas
    first = 1 if opts.anchored else 0
    for i in range(first, n):
        col("x", i)
    if trained:
        col("c", 0)
    elif opts.background:
        col("g", 0)
    if trained:
        shared, own = calibration_jacobian(model, inp.sample_R, inp.sample_p,
                                           background=opts.background)
    # samples
    H = pose_jacobian(model, inp.sample_R, inp.sample_p)
    alpha = np.zeros(len(inp.sample_frame)) if inp.sample_alpha is None else inp.sample_alpha
    for j, f in enumerate(inp.sample_frame):
        T = _pose(inp.sample_R[j], inp.sample_p[j])
        blocks = {}
        for i, w in ((int(f), 1.0 - alpha[j]), (int(f) + 1, alpha[j])):
            if w > 0:
                Delta = _pose(inp.R[i], inp.p[i]).between(T)
                blocks[("x", i)] = w * H[j] @ Delta.inverse().AdjointMap()
        if trained:
            k = model.n_sensors
            Hc = np.zeros((k, d_c))
            s0 = shared.shape[2]
            Hc[:, :s0] = shared[j]
            for kk in range(k):
                Hc[kk, s0 + 7 * kk:s0 + 7 * kk + 7] = own[j, kk]
            blocks[("c", 0)] = Hc
        elif opts.background:
            blocks[("g", 0)] = model.background_jacobian()
        if coil:
            blocks[("q", j)] = model.coil_residual
        rows.append((blocks, np.full(model.n_sensors, model.noise_T)))
    if opts.background and not trained:
        rows.append(({("g", 0): np.eye(3)}, np.full(3, model.background_std_T)))
    if evo is not None:
        ad_bc = _pose(inp.R_BC, inp.t_BC).AdjointMap()  # camera tangent -> body tangent
        A_a, A_b = evo_step_jacobians(inp.R_BC, inp.t_BC, inp.R[evo.a], inp.p[evo.a],
                                      inp.R[evo.b], inp.p[evo.b], evo.scale)
        for m in range(len(evo.a)):
            blocks: dict[tuple[str, int], np.ndarray] = {}
            for i, A in ((int(evo.a[m]), A_a[m]), (int(evo.b[m]), A_b[m])):
                blocks[("x", i)] = blocks.get(("x", i), 0) + A
                if i in evo.outliers:
                    blocks[("z", i)] = A @ ad_bc
            if evo.step[m]:
                blocks[("b", int(evo.b[m]))] = evo.travel[m] * np.eye(6)
            rows.append((blocks, np.r_[[evo.rot_std[m]] * 3, [evo.trans_std[m]] * 3]))
        if evo.step.any():
            r0, t0 = evo.bias_prior_std
            rows.append(({("b", 1): np.eye(6)}, np.r_[[r0] * 3, [t0] * 3]))
            for k in range(2, n):
                w = evo.bias_walk_std[k]
                rows.append(({("b", k - 1): -np.eye(6), ("b", k): np.eye(6)},
                             np.r_[[w[0]] * 3, [w[1]] * 3]))
        for i in evo.outliers:
            rows.append(({("z", i): np.eye(6)}, np.r_[[evo.outlier_std[0]] * 3,
                                                      [evo.outlier_std[1] / evo.scale[0]] * 3]))
    for i in range(n):
        rows.append(({("x", i): np.eye(6)}, np.full(6, WEAK_PRIOR_STD)))
    for blocks, _ in rows:  # every variable a column
        for kind, i in blocks:
            if not (kind == "x" and i == 0 and opts.anchored):
                col(kind, i)
    dim = sum(_DIMS[k] for k, _ in cols)
    J, sig = [], []
    for blocks, s in rows:
        r = np.zeros((len(s), dim))
        for (kind, i), A in blocks.items():
            if kind == "x" and i == 0 and opts.anchored:
                continue  # known
            c = cols[(kind, i)]
            r[:, c:c + A.shape[1]] += A
        J.append(r)
        sig.append(s)
    J = np.vstack(J)
    info = J.T @ (J / np.concatenate(sig)[:, None] ** 2)
    if trained:
        c = cols[("c", 0)]
        info[c:c + d_c, c:c + d_c] += prior
    d = np.sqrt(np.diag(info))
    C = np.linalg.inv(info / np.outer(d, d)) / np.outer(d, d)
    out = np.zeros((n, 6, 6))
    for i in range(first, n):
        c = cols[("x", i)]
        out[i] = C[c:c + 6, c:c + 6]
    return out


@pytest.mark.parametrize("kwargs", [{}, {"background": False}, {"anchored": False},
                                    {"outlier": None, "lost": ()}, {"evo_scale": 0.93},
                                    {"attach": "interpolate"},
                                    {"attach": "interpolate", "anchored": False}])
def test_graph_bound_equals_the_dense_inverse(kwargs: dict) -> None:
    inp = _case(7, **kwargs)
    got = frame_covariances(inp)
    ref = _dense_covariances(inp)
    assert np.all(np.isfinite(got))
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True) + 1e-300
    assert np.abs(got - ref).max() / scale.max() < 1e-9
    assert np.allclose(got, ref, rtol=1e-7, atol=1e-9 * scale.max())


# ----------------------------------------------------------------------------------------------
# the array calibration as a nuisance, its prior the training part's information
# ----------------------------------------------------------------------------------------------
def _with_coils(inp: BoundInputs, seed: int = 0, *, calibration: str = "trained",
                coil: str = "unknown") -> BoundInputs:
    """``inp`` with a coil residual (5 coils, a few uT per ampere), the array's build tolerance
    and the calibration and coil options."""
    rng = np.random.default_rng(seed + 100)
    k = inp.model.n_sensors
    model = replace(inp.model, coil_residual=rng.normal(scale=3e-6, size=(k, 5)),
                    build_std=np.r_[[3e-4] * 3, [math.radians(2.0)] * 2, [0.01, 1.5e-6]])
    return replace(inp, model=model, options=replace(inp.options, calibration=calibration,
                                                     coil_residual=coil))


def _training(inp: BoundInputs, seed: int = 0, n: int = 120, parts: int = 2
              ) -> TrainingInformation:
    """A training part of ``parts`` recordings (``n`` samples each at known poses below the
    array) for ``inp``'s lab, with its options."""
    rng = np.random.default_rng(seed + 200)
    poses = {f"train{i}": _poses(rng, n, motion=0.3) for i in range(parts)}
    return TrainingInformation.from_poses(inp.model, poses, inp.options)


def _perturbed_readings(model: HallModel, R: np.ndarray, p: np.ndarray, c: np.ndarray
                        ) -> np.ndarray:
    """(K,) the readings of the body pose ``(R, p)`` with the calibration moved by ``c`` (the
    layout of calibration_jacobian with the background), from the dipole's full field."""
    from fusionlab.lie import tangent_bases

    k = model.n_sensors
    R_WS = model.R_SW.T @ Rotation.from_rotvec(c[:3]).as_matrix()
    t_WS = -model.R_SW.T @ model.t_SW + c[3:6]
    e1, e2 = tangent_bases(model.m_B[None])
    m_B = model.m_B + c[9] * e1[0] + c[10] * e2[0]
    per = c[14:].reshape(k, 7)
    v = model.gains[:, None] * model.axes_S + per[:, 3:6]
    g = np.linalg.norm(v, axis=1)
    moved = replace(model, R_SW=R_WS.T, t_SW=-R_WS.T @ t_WS, p_BM_m=model.p_BM_m + c[6:9],
                    m_B=m_B / np.linalg.norm(m_B), sensors_S=model.sensors_S + per[:, :3],
                    axes_S=v / g[:, None], gains=g)
    p_S, u_S = moved.magnet_S(R[None], p[None])
    return _readings(moved, p_S[0], u_S[0]) + per[:, 6] + v @ c[11:14]


def test_calibration_jacobian_matches_numerical() -> None:
    from evaluation.bound import calibration_jacobian, nuisance_dim

    rng = np.random.default_rng(21)
    model = _model(rng, grid=4)
    R, p = _poses(rng, 2)
    shared, own = calibration_jacobian(model, R, p, background=True)
    d = nuisance_dim(model, True)
    assert shared.shape == (2, 16, 14) and own.shape == (2, 16, 7) and d == 14 + 7 * 16
    scale = np.r_[[1e-3] * 3, [1e-3] * 3, [1e-3] * 3, [1e-3] * 2, [1e-6] * 3,
                  np.tile([1e-3] * 3 + [1e-3] * 3 + [1e-6], 16)]
    for i in range(2):
        dense = np.zeros((16, d))
        dense[:, :14] = shared[i]
        for k in range(16):
            dense[k, 14 + 7 * k:21 + 7 * k] = own[i, k]
        h = 1e-5
        num = np.column_stack([(_perturbed_readings(model, R[i], p[i], h * s * e)
                                - _perturbed_readings(model, R[i], p[i], -h * s * e))
                               / (2 * h * s) for s, e in zip(scale, np.eye(d), strict=True)])
        col_scale = np.abs(num).max(axis=0) + 1e-30
        assert np.abs(dense - num).max(axis=0).max() > 0  # not trivially equal
        assert np.all(np.abs(dense - num) <= 1e-6 * col_scale + 1e-9 * np.abs(num).max()), i


def test_calibration_information_is_the_stacked_jacobians() -> None:
    from evaluation.bound import calibration_information, calibration_jacobian

    inp = _with_coils(_case(22, grid=4))
    model = inp.model
    R, p = _poses(np.random.default_rng(3), 5)
    for coil in (False, True):
        W = model.reading_weight(coil)
        shared, own = calibration_jacobian(model, R, p, background=True)
        ref = 0.0
        for j in range(len(R)):
            Hc = np.zeros((16, 14 + 7 * 16))
            Hc[:, :14] = shared[j]
            for k in range(16):
                Hc[k, 14 + 7 * k:21 + 7 * k] = own[j, k]
            ref = ref + Hc.T @ W @ Hc
        got = calibration_information(model, R, p, W, background=True, chunk=2)
        assert np.allclose(got, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())


@pytest.mark.parametrize("kwargs", [{}, {"coil": "known"}, {"background": False},
                                    {"attach": "interpolate"},
                                    {"attach": "interpolate", "anchored": False}])
def test_nuisance_bound_equals_the_dense_inverse(kwargs: dict) -> None:
    kwargs = dict(kwargs)
    coil = kwargs.pop("coil", "unknown")
    inp = _with_coils(_case(23, **kwargs), coil=coil)
    prior = _training(inp).prior()
    got = frame_covariances(inp, prior)
    ref = _dense_covariances(inp, prior.information)
    assert np.all(np.isfinite(got))
    scale = np.abs(ref).max()
    assert np.abs(got - ref).max() / scale < 1e-9
    # and the nuisance mattered: not the known calibration's bound
    known = frame_covariances(replace(inp, options=replace(inp.options, calibration="known")))
    assert np.abs(got - known).max() / scale > 1e-4


# ----------------------------------------------------------------------------------------------
# the filtering bound: each frame given the measurements up to its instant
# ----------------------------------------------------------------------------------------------
def test_truncation_keeps_the_measurements_up_to_the_frames_instant() -> None:
    """Up to frame k: the samples before it and on it (one between k and k + 1 is later),
    EVO's measurements into frames up to k, the drift's walk and the outliers up to k."""
    from evaluation.bound import truncated_inputs

    inp = _case(31, n=8, attach="interpolate", lost=(5,), outlier=6)
    sub = truncated_inputs(inp, 5)
    assert len(sub.R) == 6 and len(sub.p) == 6
    f, a = inp.sample_frame, inp.sample_alpha
    assert len(sub.sample_frame) == int(((f < 5) | ((f == 5) & (a == 0))).sum()) == 10
    assert np.all(sub.evo.b <= 5) and len(sub.evo.b) == int((inp.evo.b <= 5).sum())
    assert sub.evo.outliers == () and len(sub.evo.bias_walk_std) == 6
    np.testing.assert_array_equal(sub.sample_p, inp.sample_p[:10])
    whole = _case(31, n=8, attach="nearest", lost=(5,), outlier=6)  # attached whole
    g = whole.sample_frame
    assert len(truncated_inputs(whole, 5).sample_frame) == int((g <= 5).sum())


@pytest.mark.parametrize("kwargs", [{"attach": "interpolate"},
                                    {"attach": "interpolate", "lost": (), "outlier": 3},
                                    {"anchored": False, "attach": "nearest"}])
def test_the_filtering_bound_is_the_truncated_problems_dense_inverse(kwargs: dict) -> None:
    """At every bounded frame k the filtering bound is the inverse of the information of the
    measurements up to k (the dense path, independent of the graph, on the truncated inputs),
    above the smoother's bound (future measurements only add information) where a later
    measurement exists, equal to it at the last frame, and NaN at the frames it skips."""
    from evaluation.bound import truncated_inputs

    inp = _case(32, n=9, **kwargs)
    smooth = frame_covariances(inp)
    filt = frame_covariances(replace(inp, options=replace(inp.options, filtering_stride=2)))
    bounded = [2, 4, 6, 8]
    assert np.isnan(filt[[0, 1, 3, 5, 7]]).all() and np.isfinite(filt[bounded]).all()
    for k in bounded:
        ref = _dense_covariances(truncated_inputs(inp, k))[k]
        scale = np.abs(ref).max()
        assert np.abs(filt[k] - ref).max() / scale < 1e-9
    np.testing.assert_allclose(filt[8], smooth[8], rtol=1e-9,
                               atol=1e-12 * np.abs(smooth).max())
    assert _psd_at_least(filt[[2, 4, 6]], smooth[[2, 4, 6]])
    tr_f, tr_s = (np.einsum("nii->n", c[[2, 4, 6]]) for c in (filt, smooth))
    assert np.all(tr_f > (1.0 + 1e-3) * tr_s)  # 2-8 % above in these small cases


def test_the_filtering_bound_with_the_calibration_a_nuisance() -> None:
    """The same with the calibration trained: the truncated problem's dense inverse with the
    training prior, above the smoother's nuisance bound."""
    from evaluation.bound import truncated_inputs

    inp = _with_coils(_case(33, n=8, attach="interpolate"))
    prior = _training(inp).prior()
    filt = frame_covariances(replace(inp, options=replace(inp.options, filtering_stride=3)),
                             prior)
    smooth = frame_covariances(inp, prior)
    for k in (3, 6, 7):
        ref = _dense_covariances(truncated_inputs(inp, k), prior.information)[k]
        assert np.abs(filt[k] - ref).max() / np.abs(ref).max() < 1e-9
    assert _psd_at_least(filt[[3, 6]], smooth[[3, 6]])
    with pytest.raises(ValueError, match="filtering_stride"):
        BoundOptions(filtering_stride=0)


def test_the_calibration_as_a_nuisance_only_raises_the_bound() -> None:
    inp = _with_coils(_case(24, attach="interpolate"))
    training = _training(inp)
    known_cal = frame_covariances(replace(inp, options=replace(inp.options,
                                                               calibration="known")))
    trained = frame_covariances(inp, training.prior())
    assert _psd_at_least(trained, known_cal)  # frame by frame
    assert np.all(np.einsum("nii->n", trained[1:]) > np.einsum("nii->n", known_cal[1:]))
    # the coil residual unknown: above it known, with the calibration known or not
    coil_known = replace(inp, options=replace(inp.options, coil_residual="known"))
    training_k = _training(coil_known)
    assert _psd_at_least(trained, frame_covariances(coil_known, training_k.prior()))
    assert _psd_at_least(known_cal, frame_covariances(
        replace(coil_known, options=replace(coil_known.options, calibration="known"))))
    # more training information: a lower bound
    more = _training(inp, n=400)
    assert _psd_at_least(trained, frame_covariances(inp, more.prior()))


@pytest.mark.parametrize("coil", ["known", "unknown"])
def test_huge_training_information_gives_the_known_calibrations_bound(coil: str) -> None:
    inp = _with_coils(_case(25, attach="interpolate"), coil=coil)
    training = _training(inp)
    known = frame_covariances(replace(inp, options=replace(inp.options, calibration="known")))
    scale = np.abs(known).max()
    gaps = [np.abs(frame_covariances(inp, training.prior(s)) - known).max() / scale
            for s in (1e2, 1e4, 1e6)]
    assert gaps[0] > 1e-5  # the training part's information mattered
    assert gaps[1] < 0.1 * gaps[0] and gaps[2] < 0.1 * gaps[1] and gaps[2] < 1e-7


# ----------------------------------------------------------------------------------------------
# more information never raises the bound; the trajectory below one sample
# ----------------------------------------------------------------------------------------------
def test_more_information_never_raises_the_bound() -> None:
    base = frame_covariances(_case(11, grid=6))
    assert _psd_at_least(base, frame_covariances(_case(11, grid=6, noise_T=0.5e-6)))
    assert _psd_at_least(frame_covariances(_case(11, grid=6, evo=False)), base)
    # more sensors: the same case with a 10x10 array of the same pitch (every 6x6 sensor kept
    # would need the same drawn errors; the bigger array is drawn anew, so compare each against
    # its own fewer-sensors version: the first 36 of its own sensors)
    big = _case(12, grid=10)
    keep = np.arange(36)
    m = big.model
    small = replace(big, model=replace(m, sensors_S=m.sensors_S[keep], axes_S=m.axes_S[keep],
                                       gains=m.gains[keep]))
    assert _psd_at_least(frame_covariances(small), frame_covariances(big))
    # more samples: the same frames with only every other sample
    half = replace(big, sample_R=big.sample_R[::2], sample_p=big.sample_p[::2],
                   sample_frame=big.sample_frame[::2])
    assert _psd_at_least(frame_covariances(half), frame_covariances(big))


def test_the_trajectory_bound_is_below_the_single_sample_bound_at_each_sample() -> None:
    for kwargs in ({}, {"background": False}, {"evo": False}):
        inp = _case(13, **kwargs)
        cov = frame_covariances(inp)
        f = inp.sample_frame
        Delta = [_pose(inp.R[i], inp.p[i]).between(_pose(inp.sample_R[j], inp.sample_p[j]))
                 for j, i in enumerate(f)]
        ad = np.array([D.inverse().AdjointMap() for D in Delta])
        J5 = sample_pose5_jacobian(inp.model, inp.sample_R, inp.sample_p) @ ad
        traj5 = J5 @ cov[f] @ np.swapaxes(J5, 1, 2)
        p_S, u_S = inp.model.magnet_S(inp.sample_R, inp.sample_p)
        single = single_sample_covariance(inp.model, p_S, u_S, background=inp.options.background)
        assert _psd_at_least(single, traj5, rtol=1e-7)
        assert np.all(np.einsum("nii->n", traj5[:, :3, :3])
                      < np.einsum("nii->n", single[:, :3, :3]))


def test_frames_inside_a_loss_have_no_finite_bound_but_their_axis_direction() -> None:
    from evaluation.bound import UNBOUNDED_VAR, roll_seen

    lost = [3, 4, 5]
    for attach in ("nearest", "interpolate"):
        inp = _case(14, n=8, lost=tuple(lost), outlier=None, attach=attach, motion=0.02)
        cov = frame_covariances(inp)
        assert list(np.flatnonzero(~roll_seen(inp))) == lost
        b = RecordingBound("hand", np.arange(8.0), cov, inp.model.m_B, np.ones(8), np.ones(8),
                           {}, 0.0, roll_seen(inp))
        v = b.variances
        for k in ("translation_mm", "rotation_deg", "roll_deg"):
            assert np.isnan(v[k][lost]).all() and np.isfinite(v[k][[1, 2, 6, 7]]).all()
        assert np.isfinite(v["direction_deg"]).all()
        assert b.unbounded()["roll_deg"] == 3 and b.rms()["translation_mm"] is not None
        # with realistic motion between samples the roll there is all but the weak prior's
        m = inp.model.m_B
        assert (np.einsum("i,nij,j->n", m, cov[lost, :3, :3], m) > 0.1 * UNBOUNDED_VAR).all()


# ----------------------------------------------------------------------------------------------
# EVO's noise model is the simulator's
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("white", [1.0, 0.01])
def test_evo_step_model_is_the_covariance_of_the_simulators_errors(white: float) -> None:
    """simulate_evo on one camera path, 4000 seeds, no losses and no outliers: the empirical
    covariance of its measured steps' errors (rotation, translation, every step) is the model's
    white noise plus the drift of the random-walk biases (EvoStepModel). Per step the white
    noise dominates (5 % of the step against 0.35 % of the travel); with it scaled by 0.01 the
    drift does, and the steps' errors are correlated by the shared biases."""
    from fusionlab.sim.evo import CAMERAS, evo_step_model, simulate_evo

    c = CAMERAS[1]
    cam = replace(c, loss_rate_per_min=0.0, outlier_prob=0.0,
                  trans_noise_frac=white * c.trans_noise_frac,
                  trans_noise_floor_m=white * c.trans_noise_floor_m,
                  rot_noise_rad=white * c.rot_noise_rad, rot_noise_frac=white * c.rot_noise_frac)
    rng = np.random.default_rng(20)
    m = 6
    R, p = _poses(rng, m + 1)
    R_WC = Rotation.from_matrix(R)
    t = np.arange(m + 1) / 25.0
    texture = 1.2
    steps = evo_step_model(p, R_WC, cam, texture)
    R_rel_T = np.swapaxes(steps.R_rel.as_matrix(), 1, 2)
    errs = []
    for s in range(4000):
        e = simulate_evo(t, p, R_WC, cam, texture, np.random.default_rng(1000 + s))
        Rv = Rotation.from_quat(e.quats_V).as_matrix()
        Rv_T = np.swapaxes(Rv[:-1], 1, 2)
        rot = Rotation.from_matrix(R_rel_T @ Rv_T @ Rv[1:]).as_rotvec()
        dp = np.einsum("kij,kj->ki", Rv_T, np.diff(e.positions_V, axis=0))
        errs.append(np.column_stack([rot, dp - cam.scale * steps.dp_rel]).ravel())
    emp = np.cov(np.array(errs).T)
    # the model: white per step, drift l_j l_k Cov(b_j, b_k), Cov = prior up to min(j, k)
    b_t, b_r = steps.bias_std()
    model = np.zeros((6 * m, 6 * m))
    for j in range(m):
        for k in range(m):
            i = min(j, k)
            lj, lk = steps.travel_m[j], steps.travel_m[k]
            blk = np.diag(np.r_[[lj * lk * b_r[i] ** 2] * 3, [lj * lk * b_t[i] ** 2] * 3])
            if j == k:
                blk += np.diag(np.r_[[steps.rot_noise[k] ** 2] * 3,
                                     [steps.trans_noise[k] ** 2] * 3])
            model[6 * j:6 * j + 6, 6 * k:6 * k + 6] = blk
    d = np.sqrt(np.diag(model))
    corr_err = np.abs(emp / np.outer(d, d) - model / np.outer(d, d))
    assert np.allclose(np.diag(emp) / np.diag(model), 1.0, atol=0.1)  # 4000 draws: ~2 % sd
    assert corr_err.max() < 0.08
    if white < 1:  # the drift shows: neighbouring steps' errors strongly correlated
        corr = model / np.outer(d, d)
        assert corr[0, 6] > 0.5 and corr[3, 9] > 0.5


# ----------------------------------------------------------------------------------------------
# an efficient estimator reaches the bound
# ----------------------------------------------------------------------------------------------
def test_least_squares_on_simulated_measurements_reaches_the_bound() -> None:
    """Measurements simulated from the bound's own nonlinear model (the dipole readings of each
    sample at its pose between two frames, EVO's relative camera motion with drift), solved by
    GTSAM's Levenberg-Marquardt with custom factors whose Jacobians are numerical (not the
    bound's) and the sample's pose the geodesic between its frames (``Pose3.slerp``, not the
    bound's first-order interpolation): the estimates' errors have the bound's covariance
    (normalised error 6 per frame, within sampling error)."""
    inp = _case(21, n=4, per_frame=1, lost=(), outlier=None, background=False, grid=6,
                noise_T=1.0e-6, attach="interpolate", motion=0.05)
    cov = frame_covariances(inp)
    model, evo = inp.model, inp.evo
    T_BC = _pose(inp.R_BC, inp.t_BC)
    truth = [_pose(inp.R[i], inp.p[i]) for i in range(4)]
    alpha = inp.sample_alpha
    # a sample's pose: the geodesic between its two frames at its place, times the (known)
    # departure of the true pose from that geodesic
    E = [truth[f].slerp(alpha[j], truth[f + 1]).between(_pose(inp.sample_R[j], inp.sample_p[j]))
         for j, f in enumerate(inp.sample_frame)]

    def read(Xa: gtsam.Pose3, Xb: gtsam.Pose3, a: float, E_j: gtsam.Pose3) -> np.ndarray:
        Y = Xa.slerp(a, Xb).compose(E_j)
        p_S, u_S = model.magnet_S(Y.rotation().matrix()[None], Y.translation()[None])
        return _readings(model, p_S[0], u_S[0])

    def evo_meas(Xa: gtsam.Pose3, Xb: gtsam.Pose3, bias: np.ndarray, l: float) -> np.ndarray:
        rel = Xa.compose(T_BC).between(Xb.compose(T_BC))
        return np.r_[rel.rotation().matrix().ravel(), evo.scale[0] * rel.translation(),
                     l * bias]

    def numeric(fun, values, keys, kinds, eps=1e-7):
        cols = []
        base = fun(values)
        for key, kind in zip(keys, kinds, strict=True):
            J = np.zeros((len(base), 6))
            for c in range(6):
                e = np.zeros(6)
                e[c] = eps
                plus, minus = gtsam.Values(values), gtsam.Values(values)
                if kind == "pose":
                    x = values.atPose3(key)
                    plus.update(key, x.retract(e))
                    minus.update(key, x.retract(-e))
                else:
                    x = values.atVector(key)
                    plus.update(key, x + e)
                    minus.update(key, x - e)
                J[:, c] = (fun(plus) - fun(minus)) / (2 * eps)
            cols.append(J)
        return base, cols

    X = [gtsam.symbol("x", i) for i in range(4)]
    Bk = [gtsam.symbol("b", i) for i in range(4)]
    rng = np.random.default_rng(22)
    errors = []
    n_trials = 150
    for _ in range(n_trials):
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.NonlinearEqualityPose3(X[0], truth[0]))
        for j, f in enumerate(inp.sample_frame):
            z = read(truth[f], truth[f + 1], alpha[j], E[j]) \
                + model.noise_T * rng.standard_normal(model.n_sensors)
            noise = gtsam.noiseModel.Isotropic.Sigma(model.n_sensors, model.noise_T)

            def err_mag(this, v, jac, a=float(alpha[j]), E_j=E[j], z=z):
                ka, kb = this.keys()

                def fun(vals):
                    return read(vals.atPose3(ka), vals.atPose3(kb), a, E_j) - z

                if jac is None:
                    return fun(v)
                r, J = numeric(fun, v, [ka, kb], ["pose", "pose"])
                jac[0], jac[1] = J
                return r

            graph.add(gtsam.CustomFactor(noise, [X[f], X[f + 1]], err_mag))
        # biases: drawn from their prior and walk
        r0, t0 = evo.bias_prior_std
        bias = {1: np.r_[r0 * rng.standard_normal(3), t0 * rng.standard_normal(3)]}
        for k in range(2, 4):
            w = evo.bias_walk_std[k]
            bias[k] = bias[k - 1] + np.r_[w[0] * rng.standard_normal(3),
                                          w[1] * rng.standard_normal(3)]
        graph.add(gtsam.PriorFactorVector(Bk[1], np.zeros(6), gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[[r0] * 3, [t0] * 3])))
        for k in range(2, 4):
            w = evo.bias_walk_std[k]
            graph.add(gtsam.BetweenFactorVector(Bk[k - 1], Bk[k], np.zeros(6),
                                                gtsam.noiseModel.Diagonal.Sigmas(
                                                    np.r_[[w[0]] * 3, [w[1]] * 3])))
        for m_ in range(len(evo.a)):
            a, b, l = int(evo.a[m_]), int(evo.b[m_]), float(evo.travel[m_])
            rel = truth[a].compose(T_BC).between(truth[b].compose(T_BC))
            e_r = l * bias[b][:3] + evo.rot_std[m_] * rng.standard_normal(3)
            e_t = l * bias[b][3:] + evo.trans_std[m_] * rng.standard_normal(3)
            R_meas = rel.rotation().matrix() @ Rotation.from_rotvec(e_r).as_matrix()
            t_meas = evo.scale[0] * rel.translation() + e_t
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[evo.rot_std[m_]] * 3,
                                                           [evo.trans_std[m_]] * 3])

            def err_evo(this, v, jac, R_meas=R_meas, t_meas=t_meas, l=l):
                ka, kb, kbias = this.keys()

                def fun(vals):
                    Xa, Xb = vals.atPose3(ka), vals.atPose3(kb)
                    bv = vals.atVector(kbias)
                    rel_ = Xa.compose(T_BC).between(Xb.compose(T_BC))
                    rot = Rotation.from_matrix(rel_.rotation().matrix().T @ R_meas).as_rotvec()
                    return np.r_[rot - l * bv[:3],
                                 t_meas - evo.scale[0] * rel_.translation() - l * bv[3:]]

                if jac is None:
                    return fun(v)
                r, J = numeric(fun, v, [ka, kb, kbias], ["pose", "pose", "vector"])
                for i_, Ji in enumerate(J):
                    jac[i_] = Ji
                return r

            graph.add(gtsam.CustomFactor(noise, [X[a], X[b], Bk[b]], err_evo))
        init = gtsam.Values()
        for i in range(4):
            init.insert(X[i], truth[i])
        for k in range(1, 4):
            init.insert(Bk[k], np.zeros(6))
        est = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
        errors.append([truth[i].localCoordinates(est.atPose3(X[i])) for i in range(1, 4)])
    errors = np.array(errors)  # (trials, 3 frames, 6)
    for i in range(3):
        C = cov[i + 1]
        nees = np.einsum("ti,ij,tj->t", errors[:, i], np.linalg.inv(C), errors[:, i])
        # chi-square with 6 degrees of freedom: mean 6, sd of the mean sqrt(12 / trials)
        assert abs(nees.mean() - 6.0) < 4.0 * math.sqrt(12.0 / n_trials), (i, nees.mean())
        emp = np.cov(errors[:, i].T)
        assert 0.75 < np.trace(emp[3:, 3:]) / np.trace(C[3:, 3:]) < 1.3
        assert 0.75 < np.trace(emp[:3, :3]) / np.trace(C[:3, :3]) < 1.3


# ----------------------------------------------------------------------------------------------
# simulated data, and what is not simulated
# ----------------------------------------------------------------------------------------------
def _smoke_test(smoke: Dataset) -> dict:
    return {r.name: r for r in smoke.iter_parts("paper", "test",
                                                skip_streams=OPTIONAL_RAW_STREAMS)}


def test_bound_of_the_smoke_test_parts(smoke: Dataset) -> None:
    test = _smoke_test(smoke)
    out = comparison_bound(smoke, "paper", test)
    assert out["status"] == "ok", out.get("reason")
    fused, single = out["all"]["fused"], out["all"]["single_sample"]
    for k in ("translation_mm", "rotation_deg", "direction_deg", "roll_deg"):
        assert 0 < fused[k]["low"] <= fused[k]["value"] <= fused[k]["high"]
    # a whole test part's readings and EVO: far below one sample's bound
    assert fused["translation_mm"]["value"] < 0.5 * single["translation_mm"]["value"]
    assert fused["direction_deg"]["value"] < 0.5 * single["direction_deg"]["value"]
    for v in out["recordings"].values():
        assert v["magnetic_samples"] > v["frames"] and v["evo_steps"] > 0
    # the raw readings' own stream gives the same samples as the 5-DoF stream's clock
    name = next(iter(test))
    with_hall = next(r for r in smoke.iter_parts("paper", "test") if r.name == name)
    src = simulator_source(smoke.attrs)
    a = simulated_inputs(test[name], smoke.recording(name), src)
    b = simulated_inputs(with_hall, smoke.recording(name), src)
    assert np.array_equal(a[1], b[1])


def test_each_method_is_set_against_the_bound_on_the_bounds_own_frames(smoke: Dataset) -> None:
    """``bound.methods``: a method whose error at each frame is the bound's own standard
    deviation stands at 1x the bound, one at twice it at 2x, whatever it does on the frames the
    bound leaves out (inside a loss) or where it is invalid; a frame mask narrows both sides."""
    from evaluation.bound import BOUND_METRICS, recording_bound

    test = _smoke_test(smoke)
    src = simulator_source(smoke.attrs)
    sd = {}
    for name, part in test.items():
        v = recording_bound(part, smoke.recording(name, skip_streams=OPTIONAL_RAW_STREAMS),
                            src).variances
        sd[name] = {k: np.sqrt(v[k]) * (1e3 if k == "translation_mm" else math.degrees(1.0))
                    for k in BOUND_METRICS}
    rng = np.random.default_rng(3)
    at, twice = {}, {}
    for name, per in sd.items():
        at[name], twice[name] = {}, {}
        invalid = rng.random(len(next(iter(per.values())))) < 0.2  # the method's: ignored
        for k, e in per.items():
            e = np.where(np.isfinite(e), e, 1e3)  # where the bound is not finite: ignored
            e = np.where(invalid, np.nan, e)
            at[name][k], twice[name][k] = e, 2.0 * e
    masks = {name: np.arange(len(next(iter(per.values())))) % 3 != 0 for name, per in sd.items()}
    out = comparison_bound(smoke, "paper", test, masks, errors={"at": at, "twice": twice})
    assert out["status"] == "ok", out.get("reason")
    for k in BOUND_METRICS:
        a, b = out["methods"]["at"][k], out["methods"]["twice"][k]
        assert a["ratio"]["value"] == pytest.approx(1.0, rel=1e-9)
        assert b["ratio"]["value"] == pytest.approx(2.0, rel=1e-9)
        assert b["ratio"]["low"] == pytest.approx(2.0, rel=1e-9)  # every resample is 2x
        assert a["value"] == pytest.approx(a["bound"], rel=1e-9)
        n = sum(int((np.isfinite(at[r][k]) & (at[r][k] < 1e3) & masks[r]).sum()) for r in at)
        assert a["n_frames"] == n
    # a frame inside a loss is out of T, R and roll, not of D
    assert out["methods"]["at"]["direction_deg"]["n_frames"] >= \
        out["methods"]["at"]["translation_mm"]["n_frames"]
    # without errors: no method rows
    assert comparison_bound(smoke, "paper", test)["methods"] == {}


@pytest.mark.parametrize("attach", ["nearest", "previous"])
def test_attaching_samples_whole_to_one_frame_changes_little(smoke: Dataset, attach: str
                                                             ) -> None:
    test = _smoke_test(smoke)
    interp = comparison_bound(smoke, "paper", test)["all"]["fused"]
    whole = comparison_bound(smoke, "paper", test, options=BoundOptions(attach=attach))
    for k, v in whole["all"]["fused"].items():
        assert abs(v["value"] / interp[k]["value"] - 1) < 0.03, k


def test_bound_not_available_without_the_simulators_truth(smoke: Dataset) -> None:
    test = _smoke_test(smoke)
    imported = Dataset("lab", smoke.recordings, smoke.splits, {"generator": "fusionlab.import"})
    out = comparison_bound(imported, "paper", test)
    assert out["status"] == "not available" and "not simulated" in out["reason"]
    edited = Dataset("smoke", smoke.recordings, smoke.splits,
                     {**smoke.attrs, "config_hash": "0" * 16})
    out = comparison_bound(edited, "paper", test)
    assert out["status"] == "not available" and "config_hash" in out["reason"]
    with pytest.raises(BoundUnavailable, match="outside the bound's Gaussian model"):
        from fusionlab.provenance import config_hash
        from fusionlab.sim.simulate import dataset_layout

        p = PRESETS["realistic"]
        lay = dataset_layout(p.name, p.config, stomachs=p.stomachs, cameras=p.cameras,
                             n_frames=p.n_frames, test_fraction=p.test_fraction,
                             validation_fraction=p.validation_fraction,
                             unseen_test_stomachs=p.unseen_test_stomachs)
        simulator_source({"generator": "fusionlab.sim", "sim_version": smoke.attrs["sim_version"],
                          "preset": "realistic", "seed": 0, "config_hash": config_hash(lay)})
    # EVO that is not what the seed gives: refused, not bounded wrongly
    name = next(iter(test))
    rec = smoke.recording(name)
    evo = rec.streams["evo"]
    vals = np.array(evo.values)
    vals[5:, 0] += 1e-6
    moved = replace(rec, streams={**rec.streams, "evo": replace(evo, values=vals)})
    with pytest.raises(BoundUnavailable, match="EVO simulated again"):
        simulated_inputs(test[name], moved, simulator_source(smoke.attrs))


def test_bound_of_another_lab_and_of_whole_recordings() -> None:
    """The unseen-lab split's test recordings (``-lab1``: another capsule, array and mountings,
    drawn again and checked against their truth) and the unseen-stomach split's (whole
    recordings, from EVO's first frame)."""
    from fusionlab.sim import simulate_preset

    ds = simulate_preset("smoke", seed=0, unseen_lab=True)
    for split in ("unseen-lab", "unseen-stomach"):
        test = {r.name: r for r in ds.iter_parts(split, "test",
                                                 skip_streams=OPTIONAL_RAW_STREAMS)}
        out = comparison_bound(ds, split, test)
        assert out["status"] == "ok", (split, out.get("reason"))
        assert 0 < out["all"]["fused"]["translation_mm"]["value"] < 0.2
        if split == "unseen-lab":  # no training part in the test recordings' lab
            from evaluation.bound import CALIBRATED_ON_TRAINING

            tr = comparison_bound(ds, split, test, options=CALIBRATED_ON_TRAINING)
            assert tr["status"] == "not available" and "lab 1" in tr["reason"]
    assert all(name.endswith("-lab1") for name in
               (p.recording for p in ds.split("unseen-lab").test))
