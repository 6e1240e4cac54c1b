"""Tests of the EKF and UKF fusers (baselines.filters) and their filterpy adapter.

Cross-checks of independent paths: EKF = UKF = a plain linear Kalman filter on a
linear-Gaussian case; analytic Jacobians = numerical ones; streaming = batch; NEES consistency on
a hand-made recording with known white noise; fused beats each sensor alone on the smoke preset;
faults (tracking losses, dropouts, gross outliers, a wrong initial pose) keep every valid frame
finite and the error bounded. Seeded, with explicit tolerances. The calibration is the
simulator's truth (``Calibration.from_truth``) with noise levels measured against the truth, so
nothing here depends on ``baselines.calibration.calibrate``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines import _filterpy_adapter as fa
from baselines import filters as F
from baselines.calibration import clock_for
from baselines.calibration.types import Calibration, ClockModel, NoiseModel
from baselines.common import prepare
from baselines.filters import cores
from baselines.filters.cores import _EkfCore
from evaluation.bench import bench_filters
from fusionlab import lie
from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Measurement
from fusionlab.geometry import Pose, interpolate_poses
from fusionlab.registry import make_method
from fusionlab.types import (
    EVO_COLUMNS,
    MAG_COLUMNS,
    Dataset,
    Recording,
    RecordingMeta,
    Stream,
    Trajectory,
)

CAMERA = "cam-test"
FILTERS = (F.EKF, F.UKF)


# --- a hand-made recording with known white noise ---------------------------------------------
@dataclasses.dataclass(frozen=True)
class Synthetic:
    recording: Recording
    calibration: Calibration


def _pose_at(t: np.ndarray, kind: str) -> tuple[np.ndarray, Rotation]:
    """Smooth ground truth: sinusoids in position (mm, mm/s) and orientation (0.1 rad/s)."""
    t = np.asarray(t, dtype=float)[:, None]
    p = np.array([0.01, -0.02, 0.05]) + np.array([8e-3, 6e-3, 4e-3]) * np.sin(
        np.array([0.3, 0.4, 0.5]) * t + np.array([0.1, 1.0, 2.0]))
    if kind == "translation":
        return p, Rotation.identity(len(t))
    rv = np.array([0.3, 0.2, 0.4]) * np.sin(np.array([0.2, 0.3, 0.25]) * t + np.array([0.5, 0, 1]))
    return p, Rotation.from_rotvec([0.2, -0.1, 0.3]) * Rotation.from_rotvec(rv)


def synthetic(seed: int, n_frames: int = 400, *, noise: NoiseModel, kind: str = "general",
              rate_hz: float = 25.0, mag_at_frames: bool = False) -> Synthetic:
    """EVO increments and magnetic samples drawn exactly from the filters' noise model.

    EVO: ``dT_meas = (dR Exp(n_rot), dp + n_trans)`` per frame in the body frame, integrated in
    V and seen through a hand-eye ``T_BC`` and a scale; magnetic: ``p_WM + n`` and the axis
    rotated by a tangent-plane angle, both in S, at 50 Hz on an offset, drifting clock (or, with
    ``mag_at_frames``, one sample exactly at each frame on the camera clock).
    """
    rng = np.random.default_rng(seed)
    general = kind != "translation"
    T_BC = Pose(np.array([2e-3, -1e-3, 5e-3]), Rotation.from_rotvec([0.05, -0.03, 0.02])) \
        if general else Pose.identity()
    scale = 1.05 if general else 1.0
    T_WS = Pose(np.array([3e-3, -2e-3, -0.06]), Rotation.from_rotvec([0.03, 0.02, -0.05])) \
        if general else Pose.identity()
    p_BM = np.array([5e-4, -2e-4, -0.012]) if general else np.zeros(3)
    m_B = np.array([0.02, -0.03, 1.0]) / np.linalg.norm([0.02, -0.03, 1.0])
    clock = ClockModel(0.037, 2e-5) if general and not mag_at_frames else ClockModel()

    t = np.arange(n_frames) / rate_hz + 1.0
    p, R = _pose_at(t, kind)
    # EVO: noisy body increments, integrated from T_VB(0) = T_BC^-1 (camera at V's origin)
    Rm = R.as_matrix()
    T_CB = T_BC.inv()
    R_VB = [T_CB.rotation.as_matrix()]
    p_VB = [np.array(T_CB.translation)]
    for i in range(1, n_frames):
        dR = Rm[i - 1].T @ Rm[i]
        dp = Rm[i - 1].T @ (p[i] - p[i - 1])
        dR = dR @ F.so3_exp(rng.normal(scale=noise.evo_rot_rad, size=3))
        dp = dp + rng.normal(scale=noise.evo_trans_m, size=3)
        p_VB.append(p_VB[-1] + R_VB[-1] @ dp)
        R_VB.append(R_VB[-1] @ dR)
    T_VB = Pose(np.array(p_VB), Rotation.from_matrix(np.array(R_VB)))
    T_VC = T_VB @ Pose(np.tile(T_BC.translation, (n_frames, 1)),
                       Rotation.concatenate([T_BC.rotation] * n_frames))
    evo_values = np.column_stack([T_VC.translation * scale, T_VC.rotation.as_quat()])
    evo = Stream("evo", t, evo_values, np.ones(n_frames, bool), frame="V", units="m",
                 rate_hz=rate_hz, dof=6, columns=EVO_COLUMNS)

    # magnetic samples
    if mag_at_frames:
        t_cam = t.copy()
    else:
        t_cam = np.arange(t[0] - 0.013, t[-1], 0.02) + rng.uniform(-5e-4, 5e-4)
    pm, Rmag = _pose_at(t_cam, kind)
    p_WM = pm + Rmag.apply(p_BM) + rng.normal(scale=noise.mag_pos_m, size=(len(t_cam), 3))
    a = Rmag.apply(m_B)
    b1 = np.cross(a, [1.0, 0.0, 0.0])
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(a, b1)
    n = rng.normal(scale=noise.mag_axis_rad, size=(len(t_cam), 2))
    a = Rotation.from_rotvec(n[:, :1] * b1 + n[:, 1:] * b2).apply(a)
    T_SW = T_WS.inv()
    mag_values = np.column_stack([T_SW.apply(p_WM), T_SW.rotation.apply(a)])
    mag = Stream("mag", clock.cam_to_mag(t_cam), mag_values, np.ones(len(t_cam), bool),
                 frame="S", units="m", rate_hz=50.0, dof=5, columns=MAG_COLUMNS)

    gt = Trajectory(t, p, R.as_quat(), name="gt")
    name = f"synthetic-{kind}-{seed}"
    rec = Recording(name, {"evo": evo, "mag": mag}, gt,
                    RecordingMeta(camera=CAMERA, camera_rate_hz=rate_hz, seed=seed))
    calib = Calibration(T_WS=T_WS, T_BC={CAMERA: T_BC}, evo_scale={CAMERA: scale}, p_BM_m=p_BM,
                        m_B=m_B, clocks={name: clock}, estimate_unseen_clock=False, noise=noise)
    return Synthetic(rec, calib)


KNOWN = NoiseModel(evo_trans_m=2e-5, evo_rot_rad=2e-4, mag_pos_m=1e-3, mag_axis_rad=0.02)
#: the filter told the truth about the noise (no discount for correlated magnetic errors)
WHITE = F.FilterConfig(mag_pos_noise_scale=1.0, mag_axis_noise_scale=1.0)


def errors(est_traj: Trajectory, gt: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame error [Log(R_est^T R_gt), p_gt - p_est] (the filter's error convention)."""
    d_rot = (est_traj.rotations.inv() * gt.rotations).as_rotvec()
    return d_rot, gt.positions_m - est_traj.positions_m


def trans_rmse(est_traj: Trajectory, gt: Trajectory, valid: np.ndarray | None = None) -> float:
    e = np.linalg.norm(est_traj.positions_m - gt.positions_m, axis=1)
    if valid is not None:
        e = e[valid]
    return float(np.sqrt(np.mean(e ** 2)))


# --- the adapter ------------------------------------------------------------------------------
def test_kf_update_is_joseph_form_and_nis_identity() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + 0.1 * np.eye(6)
    H = rng.normal(size=(5, 6))
    r = rng.uniform(0.5, 2.0, size=5)
    y = rng.normal(size=5)
    step = fa.kf_update(P, y, H, r)
    R = np.diag(r)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(6) - K @ H
    np.testing.assert_allclose(step.dx, K @ y, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(step.P, I_KH @ P @ I_KH.T + K @ R @ K.T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(step.P, P - K @ S @ K.T, rtol=1e-9, atol=1e-11)  # optimal gain
    assert step.nis == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-10)


def test_kf_predict_and_ensure_pd() -> None:
    rng = np.random.default_rng(1)
    P = np.diag(rng.uniform(1, 2, 6))
    Fm = rng.normal(size=(6, 6))
    Q = np.eye(6) * 0.3
    np.testing.assert_allclose(fa.kf_predict(P, Fm, Q), Fm @ P @ Fm.T + Q, rtol=1e-12)
    bad = np.diag([1.0, 1.0, -1e-3, 2.0, 1.0, 1.0]) + 1e-9 * rng.normal(size=(6, 6))
    fixed, repaired = fa.ensure_pd(bad)
    assert repaired
    np.testing.assert_allclose(fixed, fixed.T, atol=0)
    np.linalg.cholesky(fixed)  # positive-definite now
    same, repaired = fa.ensure_pd(P)
    assert not repaired
    np.testing.assert_allclose(same, P)


def test_tangent_ukf_linear_equals_kf() -> None:
    """On a linear model the adapter's UKF (filterpy, vectorized) equals the linear KF."""
    rng = np.random.default_rng(2)
    ukf = fa.TangentUKF(6, alpha=1.0, beta=2.0, kappa=0.0,
                        x_mean_fn=lambda s, w: w @ s, residual_x=lambda a, b: a - b)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.eye(6)
    Fm = np.eye(6) + 0.1 * rng.normal(size=(6, 6))
    Q = 0.01 * np.eye(6)
    x, P_ukf = ukf.predict(P, lambda s: s @ Fm.T, Q)
    np.testing.assert_allclose(x, 0, atol=1e-12)
    np.testing.assert_allclose(P_ukf, Fm @ P @ Fm.T + Q, rtol=1e-10)
    H = rng.normal(size=(3, 6))
    r = np.array([0.5, 1.0, 2.0])
    z = rng.normal(size=3)
    step = ukf.update(P_ukf, z, np.diag(r), lambda s: s @ H.T)
    ref = fa.kf_update(P_ukf, z, H, r)
    np.testing.assert_allclose(step.dx, ref.dx, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(step.P, ref.P, rtol=1e-9, atol=1e-12)
    assert step.nis == pytest.approx(ref.nis, rel=1e-9)


# --- the magnetic measurement model -----------------------------------------------------------
def test_ekf_measurement_jacobian_matches_numerical(monkeypatch) -> None:
    """Analytic H of the 5-DoF magnetic model against central differences of h(x), and the EKF
    core updating with exactly that H."""
    rng = np.random.default_rng(4)
    core = _EkfCore(F.FilterConfig())
    for _ in range(10):
        R = F.so3_exp(rng.normal(size=3))
        p = rng.normal(size=3) * 0.01
        lever = rng.normal(size=3) * 0.01
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        z_m = R @ F.so3_exp(rng.normal(size=3) * 0.3) @ axis
        s = F.MagSample(p + 1e-3, z_m, lever, axis)
        B = lie.tangent_basis(z_m)

        def h(dx: np.ndarray, R: np.ndarray = R, p: np.ndarray = p, s: F.MagSample = s,
              B: np.ndarray = B) -> np.ndarray:
            Rt = R @ F.so3_exp(dx[:3])
            a = (Rt @ s.axis)[None, None]
            return np.concatenate([p + dx[3:] + Rt @ s.lever,
                                   lie.sphere_chart(a, B[None], s.z_m[None])[0, 0]])

        eps = 1e-6
        H_num = np.column_stack([(h(e * eps) - h(-e * eps)) / (2 * eps) for e in np.eye(6)])
        y0 = np.concatenate([s.z_p, [0.0, 0.0]]) - h(np.zeros(6))
        y, H = core.model.linearize(R, p, (s,))
        np.testing.assert_allclose(y, y0, atol=1e-12)
        np.testing.assert_allclose(H, H_num, atol=1e-8)
        P = np.eye(6) * 1e-2
        step = core.propose(F.FilterState(R, p, P), (s,), np.ones(5) * 1e-4)
        np.testing.assert_allclose(step.y, y0, atol=1e-12)
        np.testing.assert_array_equal(_ekf_jacobian(monkeypatch, core, R, p, s), H)


def _ekf_jacobian(monkeypatch: pytest.MonkeyPatch, core: _EkfCore, R: np.ndarray, p: np.ndarray,
                  s: F.MagSample) -> np.ndarray:
    """H as the EKF core hands it to kf_update."""
    captured: dict[str, np.ndarray] = {}
    orig = cores.kf_update

    def spy(P: np.ndarray, y: np.ndarray, H: np.ndarray, r: np.ndarray) -> fa.GaussianStep:
        captured["H"] = H.copy()
        return orig(P, y, H, r)

    with monkeypatch.context() as m:
        m.setattr(cores, "kf_update", spy)
        core.propose(F.FilterState(R, p, np.eye(6)), (s,), np.ones(5))
    return captured["H"]


# --- linear-Gaussian cross-check: EKF = UKF = plain KF ----------------------------------------
def test_ekf_ukf_match_linear_kf_on_translation_only_case() -> None:
    noise = NoiseModel(evo_trans_m=1e-4, evo_rot_rad=1e-12, mag_pos_m=1e-3, mag_axis_rad=0.1)
    syn = synthetic(5, 150, noise=noise, kind="translation", mag_at_frames=True)
    rec, calib = syn.recording, syn.calibration
    cfg = F.FilterConfig(use_mag_axis=False, gate_probability=None, init_rot_sigma_rad=1e-9,
                         init_pos_sigma_m=1e-3, evo_outlier_rot_rad=math.inf,
                         evo_outlier_trans_m=math.inf, mag_pos_noise_scale=1.0)
    p0 = Pose(rec.gt.positions_m[0], Rotation.identity())
    ests = [cls(cfg, calibration=calib).estimate(rec.stripped(), initial_pose=p0)
            for cls in FILTERS]

    # plain linear KF on position, from the adapter: x' = x + dp, z = x + v
    prep = prepare(rec, calib)
    dp = np.asarray(prep.evo.inc.translation)
    z = prep.mag.p_WM
    x, P = np.array(rec.gt.positions_m[0]), np.eye(3) * 1e-6
    xs, Ps = [], []
    for i in range(len(rec)):
        if i > 0:
            x = x + dp[i]
            P = fa.kf_predict(P, np.eye(3), np.eye(3) * noise.evo_trans_m ** 2)
        step = fa.kf_update(P, z[i] - x, np.eye(3), np.full(3, noise.mag_pos_m ** 2))
        x, P = x + step.dx, step.P
        xs.append(x)
        Ps.append(P)
    xs, Ps = np.array(xs), np.array(Ps)
    for est in ests:
        np.testing.assert_allclose(est.trajectory.positions_m, xs, rtol=0, atol=1e-10)
        np.testing.assert_allclose(est.trajectory.covariances[:, 3:, 3:], Ps, rtol=1e-7,
                                   atol=1e-16)
    np.testing.assert_allclose(ests[0].trajectory.positions_m, ests[1].trajectory.positions_m,
                               rtol=0, atol=1e-10)


# --- consistency: NEES on known white noise ---------------------------------------------------
@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_nees_consistent_on_known_noise(cls: type[F.KalmanFuser]) -> None:
    """Mean NEES of the 6-D pose error over 6 seeded runs of 300 frames: expected 6.

    Measured: EKF 5.8, UKF 5.8 (0.97 x dim). Asserted band [0.5, 2] x 6.
    """
    nees = []
    for seed in range(6):
        syn = synthetic(100 + seed, 300, noise=KNOWN)
        rec = syn.recording
        est = cls(WHITE, calibration=syn.calibration).estimate(
            rec.stripped(), initial_pose=rec.gt.poses[0])
        d_rot, d_pos = errors(est.trajectory, rec.gt)
        e = np.hstack([d_rot, d_pos])
        P = est.trajectory.covariances
        nees.append(np.einsum("ni,ni->n", e, np.linalg.solve(P, e[:, :, None])[:, :, 0]))
    mean = float(np.mean(np.concatenate(nees)))
    print(f"{cls.name}: mean NEES {mean:.2f} (state dim 6)")
    assert 0.5 * 6 <= mean <= 2.0 * 6


# --- the smoke preset -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_setup(smoke: Dataset) -> tuple[Dataset, Calibration]:
    """The smoke preset (conftest, once per session) and its truth calibration with noise
    levels measured on the training split."""
    train = smoke.parts("paper", "train")
    calib = Calibration.from_truth(list(smoke.recordings.values()))
    return smoke, calib.with_(noise=truth_noise(train, calib))


def truth_noise(train: list[Recording], calib: Calibration) -> NoiseModel:
    """Noise levels of the training recordings against ground truth (robust sigmas), as a lab
    would fit them: EVO body increments per frame, magnetic position per axis and axis angle
    per tangent axis."""
    mad = 1.4826
    ev_t, ev_r, mg_p, mg_a = [], [], [], []
    for r in train:
        prep = prepare(r, calib)
        gt = r.gt
        Rg = gt.rotations.as_matrix()
        ok = prep.evo.inc_valid
        dR_gt = np.einsum("nji,njk->nik", Rg[:-1], Rg[1:])
        dp_gt = np.einsum("nji,nj->ni", Rg[:-1], np.diff(gt.positions_m, axis=0))
        inc = prep.evo.inc
        ev_t.append((np.asarray(inc.translation)[1:] - dp_gt)[ok[1:]])
        d = Rotation.from_matrix(dR_gt).inv() * inc.rotation[1:]
        ev_r.append(d.as_rotvec()[ok[1:]])
        m = prep.mag
        inside = m.valid & (m.t_cam >= gt.t[0]) & (m.t_cam <= gt.t[-1])
        T = interpolate_poses(gt.t, gt.poses, m.t_cam[inside])
        mg_p.append(m.p_WM[inside] - T.apply(calib.p_BM_m))
        a = T.rotation.apply(calib.m_B)
        mg_a.append(np.arccos(np.clip(np.sum(a * m.m_W[inside], axis=1), -1, 1)))

    def sig(x: list[np.ndarray]) -> float:
        v = np.concatenate(x).ravel()
        return float(mad * np.median(np.abs(v - np.median(v))))

    ang = np.concatenate(mg_a)
    return NoiseModel(evo_trans_m=sig(ev_t), evo_rot_rad=sig(ev_r), mag_pos_m=sig(mg_p),
                      mag_axis_rad=float(np.sqrt(np.mean(ang ** 2) / 2)))


def _pooled_rmse(errs: list[np.ndarray]) -> float:
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e ** 2)))


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_smoke_fusion_beats_each_sensor(smoke_setup, cls: type[F.KalmanFuser]) -> None:
    """Translational RMSE pooled over the smoke preset's test split, all methods on the same
    (truth) calibration; the single-sensor methods are ``baselines.single``'s.

    Measured (mm): EKF 0.653, UKF 0.653; evo-only 0.768, magnetic-only 1.817 (EVO anchored at
    the true first pose drifts little over these 8 s segments; the benchmark's 40 s segments
    separate them more). Thresholds: below 0.72 mm, and below 0.9 x the better single sensor.
    """
    from baselines.single import EvoOnly, MagneticOnly

    ds, calib = smoke_setup
    evo_m, mag_m = EvoOnly.from_calibration(calib), MagneticOnly.from_calibration(calib)
    fused, evo, mag = [], [], []
    for rec in ds.parts("paper", "test"):
        T0, test = rec.gt.poses[0], rec.stripped()
        est = cls(calibration=calib).estimate(test, initial_pose=T0)
        assert est.valid.all()
        for out, e in ((fused, est), (evo, evo_m.estimate(test, initial_pose=T0)),
                       (mag, mag_m.estimate(test, initial_pose=T0))):
            err = np.linalg.norm(e.trajectory.positions_m - rec.gt.positions_m, axis=1)
            out.append(err[e.valid])
    f, e, m = _pooled_rmse(fused), _pooled_rmse(evo), _pooled_rmse(mag)
    print(f"{cls.name}: fused {f * 1e3:.3f} mm, evo-only {e * 1e3:.3f}, magnetic-only "
          f"{m * 1e3:.3f}")
    assert f < 0.72e-3
    assert f < 0.9 * min(e, m)


def test_smoke_ekf_and_ukf_agree(smoke_setup) -> None:
    """Two independent implementations of the same model on real (simulated) data."""
    ds, calib = smoke_setup
    rec = ds.parts("paper", "test")[1]
    a, b = (cls(calibration=calib).estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
            for cls in FILTERS)
    d = np.linalg.norm(a.trajectory.positions_m - b.trajectory.positions_m, axis=1)
    ang = (a.trajectory.rotations.inv() * b.trajectory.rotations).magnitude()
    assert d.max() < 0.1e-3
    assert np.degrees(ang.max()) < 0.5


# --- faults -----------------------------------------------------------------------------------
def with_stream(rec: Recording, name: str, **changes) -> Recording:
    streams = dict(rec.streams)
    streams[name] = rec.streams[name].with_(**changes)
    return dataclasses.replace(rec, streams=streams)


def evo_losses(rec: Recording, starts_s: list[float], duration_s: float) -> Recording:
    t = rec.evo.t
    lost = np.zeros(len(t), bool)
    for s in starts_s:
        lost |= (t >= t[0] + s) & (t < t[0] + s + duration_s)
    values = rec.evo.values.copy()
    values[lost] = np.nan
    return with_stream(rec, "evo", valid=rec.evo.valid & ~lost, values=values)


def mag_dropouts(rec: Recording, fraction: float, seed: int) -> Recording:
    rng = np.random.default_rng(seed)
    drop = rng.random(len(rec.mag)) < fraction
    values = rec.mag.values.copy()
    values[drop] = np.nan
    return with_stream(rec, "mag", valid=rec.mag.valid & ~drop, values=values)


def mag_outliers(rec: Recording, fraction: float, seed: int) -> tuple[Recording, int]:
    """Grossly wrong samples: positions anywhere within +-50 mm of the mean, random axes."""
    rng = np.random.default_rng(seed)
    bad = (rng.random(len(rec.mag)) < fraction) & rec.mag.valid
    values = rec.mag.values.copy()
    centre = np.nanmean(values[rec.mag.valid, :3], axis=0)
    values[bad, :3] = centre + rng.uniform(-0.05, 0.05, size=(bad.sum(), 3))
    ax = rng.normal(size=(bad.sum(), 3))
    values[bad, 3:6] = ax / np.linalg.norm(ax, axis=1, keepdims=True)
    return with_stream(rec, "mag", values=values), int(bad.sum())


@pytest.fixture(scope="module")
def clean_runs(smoke_setup):
    """Clean full smoke recordings (600 frames) and each filter's error on them."""
    ds, calib = smoke_setup
    recs = list(ds.recordings.values())
    out = {}
    for cls in FILTERS:
        out[cls.name] = [trans_rmse(cls(calibration=calib).estimate(
            r.stripped(), initial_pose=r.gt.poses[0]).trajectory, r.gt) for r in recs]
    return recs, out


def _check_faulty(cls: type[F.KalmanFuser], calib: Calibration, recs: list[Recording],
                  clean: list[float], factor: float, margin_m: float, max_m: float
                  ) -> list[dict]:
    infos = []
    for rec, ref in zip(recs, clean, strict=True):
        est = cls(calibration=calib).estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
        traj = est.trajectory
        assert est.valid.all()
        assert np.isfinite(traj.positions_m).all() and np.isfinite(traj.quats_xyzw).all()
        err = np.linalg.norm(traj.positions_m - rec.gt.positions_m, axis=1)
        rmse = float(np.sqrt(np.mean(err ** 2)))
        print(f"{cls.name} {rec.name}: rmse {rmse * 1e3:.2f} mm (clean {ref * 1e3:.2f}), "
              f"max {err.max() * 1e3:.2f} mm")
        assert rmse <= factor * ref + margin_m
        assert err.max() <= max_m
        infos.append(est.info)
    return infos


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_fault_evo_tracking_losses(smoke_setup, clean_runs, cls: type[F.KalmanFuser]) -> None:
    """Three 2-s tracking losses per recording: bridged by EVO's increment across each."""
    _, calib = smoke_setup
    recs, clean = clean_runs
    faulty = [evo_losses(r, [3.0, 9.0, 15.0], 2.0) for r in recs]
    infos = _check_faulty(cls, calib, faulty, clean[cls.name], 2.0, 0.5e-3, 6e-3)
    assert sum(i["bridges"] for i in infos) >= 3 * len(recs) - 1


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_fault_magnetic_dropouts(smoke_setup, clean_runs, cls: type[F.KalmanFuser]) -> None:
    _, calib = smoke_setup
    recs, clean = clean_runs
    faulty = [mag_dropouts(r, 0.05, seed=i) for i, r in enumerate(recs)]
    _check_faulty(cls, calib, faulty, clean[cls.name], 1.2, 0.1e-3, 3e-3)


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_fault_gross_magnetic_outliers(smoke_setup, clean_runs, cls: type[F.KalmanFuser]) -> None:
    """1 % grossly wrong samples: gated out (at least 90 % of them rejected)."""
    _, calib = smoke_setup
    recs, clean = clean_runs
    faulty, n_bad = zip(*(mag_outliers(r, 0.01, seed=10 + i) for i, r in enumerate(recs)),
                        strict=True)
    infos = _check_faulty(cls, calib, list(faulty), clean[cls.name], 1.2, 0.1e-3, 3e-3)
    assert sum(i["mag_rejected"] for i in infos) >= 0.9 * sum(n_bad)
    assert sum(i["mag_recoveries"] for i in infos) == 0


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_recovers_from_wrong_initial_pose(smoke_setup, cls: type[F.KalmanFuser]) -> None:
    """A 20 mm wrong initial position: every sample is rejected at first; the recovery rule
    (consecutive rejected samples that agree) re-opens the gate instead of locking out."""
    ds, calib = smoke_setup
    rec = ds.parts("paper", "test")[0]
    T0 = rec.gt.poses[0]
    wrong = Pose(np.array(T0.translation) + np.array([0.02, 0.0, 0.0]), T0.rotation)
    est = cls(calibration=calib).estimate(rec.stripped(), initial_pose=wrong)
    err = np.linalg.norm(est.trajectory.positions_m - rec.gt.positions_m, axis=1)
    assert est.info["mag_recoveries"] >= 1
    assert err[0] > 0.019
    assert np.sqrt(np.mean(err[50:] ** 2)) < 2e-3  # after 2 s


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_starts_from_magnetic_samples_without_initial_pose(smoke_setup, cls) -> None:
    ds, calib = smoke_setup
    rec = ds.parts("paper", "test")[2]
    est = cls(calibration=calib).estimate(rec.stripped())
    assert est.valid.sum() >= len(rec) - 2  # started at the first frame with a sample
    v = est.valid
    assert np.isfinite(est.trajectory.positions_m).all()
    assert trans_rmse(est.trajectory, rec.gt, v) < 3e-3
    axes_est = est.trajectory.rotations[v].apply(calib.m_B)
    axes_gt = rec.gt.rotations[v].apply(calib.m_B)
    ang = np.degrees(np.arccos(np.clip(np.sum(axes_est * axes_gt, axis=1), -1, 1)))
    assert np.sqrt(np.mean(ang ** 2)) < 5.0


# --- streaming = batch ------------------------------------------------------------------------
@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_streaming_equals_batch(smoke_setup, cls: type[F.KalmanFuser]) -> None:
    """On a faulty recording (losses, dropouts, outliers: every code path), pushing the samples
    one by one gives the batch trajectory."""
    ds, calib = smoke_setup
    rec = ds["s1-cam3"].slice_frames(0, 300)
    rec = evo_losses(rec, [2.0, 6.0], 1.0)
    rec = mag_dropouts(rec, 0.05, seed=3)
    rec, _ = mag_outliers(rec, 0.02, seed=4)
    fuser = cls(calibration=calib)
    T0 = rec.gt.poses[0]
    test = rec.stripped()
    batch = fuser.estimate(test, initial_pose=T0)
    stream = fuser.stream(initial_pose=T0, recording=test)
    poses = [p for m in F.recording_measurements(test, clock_for(calib, test))
             if (p := stream.push(m)) is not None]
    assert len(poses) == len(rec)
    p = np.array([x.translation for x in poses])
    q = Rotation.concatenate([x.rotation for x in poses])
    np.testing.assert_allclose(p, batch.trajectory.positions_m, rtol=0, atol=1e-9)
    ang = (q.inv() * batch.trajectory.rotations).magnitude()
    assert ang.max() < 1e-9
    assert stream.counters["bridges"] == batch.info["bridges"] >= 1
    assert stream.counters["mag_rejected"] == batch.info["mag_rejected"] >= 1


@pytest.mark.parametrize("cls", FILTERS, ids=["ekf", "ukf"])
def test_delayed_samples_inside_a_bridged_loss_are_replayed_at_their_own_times(
        smoke_setup, cls: type[F.KalmanFuser]) -> None:
    """The magnetic samples of a tracking loss delivered late, all at the frame where EVO
    comes back (each older than ``max_mag_lag_s`` there: delayed samples): the bridge's replay
    applies each at its own time, so from that frame on the filter is the one that got them on
    time, to 1e-9. Before, the replay re-filtered the loss without them and every later delayed
    sample from inside it was seen through the velocity model's motion instead of EVO's."""
    ds, calib = smoke_setup
    rec = evo_losses(ds["s1-cam3"].slice_frames(0, 300), [4.0], 1.0)
    test = rec.stripped()
    # the guard off: a second without samples, then a burst, opens its clock test, which holds
    # the next samples back (a legitimate difference, not the one tested here)
    fuser = cls({"mag_guard": False}, calibration=calib)
    T0 = rec.gt.poses[0]
    ms = list(F.recording_measurements(test, clock_for(calib, test)))
    evo = test.evo
    lost = np.flatnonzero(~evo.valid)
    t_ref = float(evo.t[lost[0] - 1])  # the last frame EVO tracked, the replay's start
    t_back = float(evo.t[lost[-1] + 1])  # the first frame EVO tracks again
    clock = clock_for(calib, test)
    lag = fuser.config.max_mag_lag_s

    def held(m: Measurement) -> bool:
        t_cam = float(clock.mag_to_cam(m.t))
        return m.stream == "mag" and t_ref < t_cam <= t_back - lag - 0.02

    late = [m for m in ms if held(m)]
    assert len(late) >= 40
    rest = [m for m in ms if not held(m)]
    k = next(i for i, m in enumerate(rest) if m.stream == "evo" and abs(m.t - t_back) < 1e-9)
    runs = {}
    for name, order in (("on time", ms), ("late", [*rest[:k], *late, *rest[k:]])):
        stream = fuser.stream(initial_pose=T0, recording=test)
        poses = [p for m in order if (p := stream.push(m)) is not None]
        runs[name] = (np.array([x.translation for x in poses]), stream.counters)
    (p_on, c_on), (p_late, c_late) = runs["on time"], runs["late"]
    assert c_late["mag_delayed"] >= 40 and c_on["mag_delayed"] == 0
    assert c_late["bridges"] == c_on["bridges"] == 1
    i_back = int(lost[-1] + 1)
    np.testing.assert_allclose(p_late[i_back:], p_on[i_back:], rtol=0, atol=1e-9)
    # inside the loss the late run had no sample: it dead-reckoned, and was worse there
    inside = slice(int(lost[0]), i_back)
    err = {n: np.linalg.norm(p[inside] - rec.gt.positions_m[inside], axis=1).max()
           for n, p in (("on", p_on), ("late", p_late))}
    assert err["late"] > err["on"]


def test_stream_rejects_frames_out_of_order(smoke_setup) -> None:
    ds, calib = smoke_setup
    with pytest.raises(MethodError):  # calibrated: the camera must be known
        F.EKF(calibration=calib).stream(initial_pose=Pose.identity())
    with pytest.raises(MethodError):
        F.EKF(calibration=calib).estimate(
            dataclasses.replace(ds["s1-cam1"].stripped(), meta=RecordingMeta(camera="other")))
    s = F.EKF(calibration=calib).stream(initial_pose=Pose.identity(), camera="cam1-25hz-hd")
    v = np.array([0, 0, 0, 0, 0, 0, 1.0])
    s.push(Measurement("evo", 1.0, v))
    with pytest.raises(MethodError):
        s.push(Measurement("evo", 1.0, v))
    assert s.push(Measurement("mag", 1.01, np.full(6, np.nan), valid=False)) is None
    assert s.push(Measurement("other", 1.02, v)) is None


# --- API, modes, registry ---------------------------------------------------------------------
def test_registry_modes_and_config() -> None:
    f = make_method("ekf-uncalibrated")
    assert isinstance(f, F.EKF) and not f.calibrated
    assert f.calibration is not None and not f.calibration.calibrated
    u = make_method("ukf", {"gate_probability": 0.99})
    assert isinstance(u, F.UKF) and u.calibrated and u.filter_config.gate_probability == 0.99
    with pytest.raises(MethodError):  # calibrated mode must be fitted first
        u.estimate(synthetic(0, 20, noise=KNOWN).recording.stripped())
    with pytest.raises(ConfigError):
        F.FilterConfig.from_any({"gate_probabilty": 0.9})
    with pytest.raises(ConfigError):
        F.FilterConfig(gate_probability=1.5)
    assert F.FilterConfig().gate_threshold() == pytest.approx(20.515, abs=1e-3)  # chi2(5)


def test_fit_calls_calibrate_lazily_in_calibrated_mode_only(monkeypatch) -> None:
    """``fit`` fits with ``baselines.calibration.calibrate`` (stubbed here: this test must not
    depend on the calibration code); the uncalibrated mode never calls it."""
    syn = synthetic(3, 50, noise=KNOWN)
    calls: list[int] = []
    fake = types.ModuleType("baselines.calibration")

    def calibrate(train: list[Recording]) -> Calibration:
        calls.append(len(train))
        return syn.calibration

    fake.calibrate = calibrate  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "baselines.calibration", fake)
    f = F.UKF().fit([syn.recording])
    assert calls == [1] and f.calibration is syn.calibration
    est = f.estimate(syn.recording.stripped(), initial_pose=syn.recording.gt.poses[0])
    assert est.valid.all() and est.method == "ukf"
    u = F.EKF(calibrated=False).fit([syn.recording])
    assert calls == [1] and not u.calibration.calibrated


def test_estimate_refuses_recording_with_ground_truth() -> None:
    syn = synthetic(1, 20, noise=KNOWN)
    with pytest.raises(MethodError):
        F.EKF(calibration=syn.calibration).estimate(syn.recording)


def test_uncalibrated_mode_is_worse(smoke_setup) -> None:
    """The nominal calibration (identity extrinsics, nominal lever arm, raw clocks) runs, stays
    finite, and is clearly worse than the calibrated filter on the same data."""
    ds, calib = smoke_setup
    rec = ds.parts("paper", "test")[0]
    T0 = rec.gt.poses[0]
    cal = F.EKF(calibration=calib).estimate(rec.stripped(), initial_pose=T0)
    unc = F.EKF(calibrated=False).estimate(rec.stripped(), initial_pose=T0)
    assert unc.valid.all() and np.isfinite(unc.trajectory.positions_m).all()
    assert trans_rmse(unc.trajectory, rec.gt) > 3 * trans_rmse(cal.trajectory, rec.gt)


def test_bench_filters_reports_speeds() -> None:
    syn = synthetic(2, 60, noise=KNOWN)
    res = bench_filters(syn.recording, repeats=1, calibration=syn.calibration,
                        methods=("ekf", "ukf", "ekf-selfcal"))
    for name in ("ekf", "ukf", "ekf-selfcal"):
        r = res[name]
        assert r["frames"] == 60 and r["frames_per_s"] > 0 and r["reference_us"] > 0
        assert r["steps_per_frame"] > 0
