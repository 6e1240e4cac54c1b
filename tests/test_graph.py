"""Tests of the GTSAM factor-graph fusers (baselines/graph/).

Cross-checks of independent paths (batch LM vs iSAM2; streaming vs the batch API; vectorized vs
per-sample compensation), factor conventions, causality, accuracy regression thresholds on the
smoke preset (against EVO-only and magnetic-only computed here from the same calibration), and
sensor faults. Calibration: the simulator's truth with robust noise levels from the training
residuals (``oracle_noise``), so these tests do not depend on the calibration fitter.
"""

from __future__ import annotations

import dataclasses
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from baselines.calibration import clock_for
from baselines.calibration.types import Calibration
from baselines.common import prepare
from baselines.graph import (
    GraphBatch,
    GraphConfig,
    GraphISAM2,
    MagAssociation,
    RobustKernel,
    associate_magnetic,
    bench_graph,
    oracle_noise,
    recording_measurements,
)
from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Estimate
from fusionlab.geometry import Pose, angle_between, axis_to_rotation
from fusionlab.types import Dataset, Recording

# --- fixtures and single-sensor references ----------------------------------------------------


@pytest.fixture(scope="module")
def calib(smoke: Dataset) -> Calibration:
    cal = Calibration.from_truth(list(smoke.recordings.values()))
    return cal.with_(noise=oracle_noise(smoke.parts("paper", "train"), cal))


@pytest.fixture(scope="module")
def test_parts(smoke: Dataset) -> list[Recording]:
    return smoke.parts("paper", "test")


def _t0(rec: Recording) -> Pose:
    assert rec.gt is not None
    return rec.gt.poses[0]


def _pos_sq_errors(est_positions: np.ndarray, rec: Recording) -> np.ndarray:
    assert rec.gt is not None
    return np.sum((est_positions - rec.gt.positions_m) ** 2, axis=1)


def evo_only_positions(rec: Recording, cal: Calibration) -> np.ndarray:
    """EVO body increments chained from the first ground-truth pose (held across losses)."""
    ev = prepare(rec.stripped(), cal).evo
    cur = _t0(rec)
    out = [cur.translation]
    for i in range(1, len(ev.t)):
        if ev.inc_valid[i]:
            cur = cur @ ev.inc[i]
        out.append(cur.translation)
    return np.array(out)


def mag_only_positions(rec: Recording, cal: Calibration) -> np.ndarray:
    """Magnetic samples interpolated at the frames: p_WB = p_WM - R p_BM (R from the axis)."""
    prep = prepare(rec.stripped(), cal)
    mg, t = prep.mag, prep.evo.t
    v = mg.valid
    p = np.column_stack([np.interp(t, mg.t_cam[v], mg.p_WM[v][:, k]) for k in range(3)])
    m = np.column_stack([np.interp(t, mg.t_cam[v], mg.m_W[v][:, k]) for k in range(3)])
    R = axis_to_rotation(m) * axis_to_rotation(cal.m_B)[0].inv()
    return p - R.apply(cal.p_BM_m)


def pooled_rmse_mm(sq_errors: list[np.ndarray]) -> float:
    return 1e3 * math.sqrt(float(np.mean(np.concatenate(sq_errors))))


def _check_estimate(e: Estimate) -> None:
    traj = e.trajectory
    valid = e.valid
    assert np.isfinite(traj.positions_m[valid]).all()
    assert np.isfinite(traj.quats_xyzw[valid]).all()


# --- factor conventions and compensation ------------------------------------------------------


def test_attitude_and_gps_factor_conventions() -> None:
    """AttitudeFactorPose3(nRef=m_W, bMeasured=m_B) is zero iff R_WB m_B = m_W; GPSFactorArm
    is zero iff p_WB + R_WB l = p."""
    rng = np.random.default_rng(1)
    R = gtsam.Rot3.Expmap(rng.normal(size=3))
    pose = gtsam.Pose3(R, rng.normal(size=3))
    m_B = np.array([0.05, -0.02, 1.0]) / np.linalg.norm([0.05, -0.02, 1.0])
    m_W = R.rotate(m_B)
    lever = np.array([0.001, 0.0, -0.012])
    values = gtsam.Values()
    values.insert(X(0), pose)
    model2 = gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
    good = gtsam.AttitudeFactorPose3(X(0), gtsam.Unit3(m_W), model2, gtsam.Unit3(m_B))
    swapped = gtsam.AttitudeFactorPose3(X(0), gtsam.Unit3(m_B), model2, gtsam.Unit3(m_W))
    assert good.error(values) < 1e-20
    assert swapped.error(values) > 1.0
    gps = gtsam.GPSFactorArm(X(0), pose.transformFrom(lever), lever,
                             gtsam.noiseModel.Isotropic.Sigma(3, 1e-3))
    assert gps.error(values) < 1e-20


@pytest.mark.parametrize("to_next", [False, True])
def test_compensated_lever_arm_predicts_the_magnet_at_the_sample_time(to_next: bool) -> None:
    """X(j) (l_B) = T(t_s) p_BM and R(j) b_B = R(t_s) m_B for T(t_s) = X(k-1) (Exp(beta w), beta t),
    the interpolation the compensation assumes; vectorized path = per-sample (gtsam) path."""
    rng = np.random.default_rng(2)
    rv, tr = rng.normal(scale=0.05, size=3), rng.normal(scale=2e-3, size=3)
    beta = 0.37
    T_prev = Pose(rng.normal(size=3), Rotation.from_rotvec(rng.normal(size=3)))
    inc = Pose(tr, Rotation.from_rotvec(rv))
    T_next = T_prev @ inc
    T_s = T_prev @ Pose(beta * tr, Rotation.from_rotvec(beta * rv))
    p_BM = np.array([0.0005, -0.0002, -0.012])
    m_B = np.array([0.0, 0.06, 1.0]) / np.linalg.norm([0.0, 0.06, 1.0])
    t_frames = np.array([0.0, 0.04])
    assoc = MagAssociation.NEXT_FRAME if to_next else MagAssociation.NEAREST
    beta_s = beta if to_next else 0.3  # NEAREST attaches beta < 0.5 to the previous frame
    if not to_next:
        T_s = T_prev @ Pose(beta_s * tr, Rotation.from_rotvec(beta_s * rv))
    a = associate_magnetic(t_frames, np.vstack([np.zeros(3), rv]), np.vstack([np.zeros(3), tr]),
                           np.array([beta_s * 0.04]), p_BM, m_B, assoc, 0.05)
    T_j = T_next if to_next else T_prev
    assert a["frame"][0] == (1 if to_next else 0) and a["release"][0] == 1
    np.testing.assert_allclose(T_j.apply(a["lever_B"][0]), T_s.apply(p_BM), atol=1e-15)
    np.testing.assert_allclose(T_j.rotation.apply(a["axis_B"][0]), T_s.rotation.apply(m_B),
                               atol=1e-14)


def test_association_modes() -> None:
    t = np.array([0.0, 0.04, 0.08])
    z = np.zeros((3, 3))
    samples = np.array([-0.10, -0.01, 0.01, 0.03, 0.04, 0.09])  # too early, lead, in, in, on, after
    p_BM, m_B = np.zeros(3), np.array([0.0, 0.0, 1.0])
    nxt = associate_magnetic(t, z, z, samples, p_BM, m_B, MagAssociation.NEXT_FRAME, 0.05)
    assert nxt["sample"].tolist() == [1, 2, 3, 4]
    assert nxt["frame"].tolist() == [0, 1, 1, 1]
    assert nxt["release"].tolist() == [0, 1, 1, 1]
    near = associate_magnetic(t, z, z, samples, p_BM, m_B, MagAssociation.NEAREST, 0.05)
    assert near["frame"].tolist() == [0, 0, 1, 1]
    assert near["release"].tolist() == [0, 1, 1, 1]
    interp = associate_magnetic(t, z, z, samples, p_BM, m_B, MagAssociation.INTERPOLATE, 0.05)
    assert interp["sample"].tolist() == [1, 2, 2, 3, 3, 4]
    assert interp["frame"].tolist() == [0, 0, 1, 0, 1, 1]
    np.testing.assert_allclose(interp["weight"], [1.0, 0.75, 0.25, 0.25, 0.75, 1.0], atol=1e-12)
    # information is conserved: the weights of each sample sum to one
    sums = np.bincount(interp["sample"], weights=interp["weight"])
    np.testing.assert_allclose(sums[[1, 2, 3, 4]], 1.0, atol=1e-12)


# --- cross-checks: batch vs iSAM2, streaming vs batch API, causality --------------------------

#: Tight solver tolerances, and the smoother's bridge as iSAM2's: the very same graph.
TIGHT = dict(isam2_relinearize_rot_rad=1e-4, isam2_relinearize_trans_m=1e-5,
             isam2_partial_relinearization_check=False, lm_relative_tol=1e-10,
             lm_max_iterations=100, smoother_bridge_speed_m_s=None)


def test_batch_and_isam2_agree_at_the_last_frame(test_parts: list[Recording],
                                                calib: Calibration) -> None:
    """Same graph, same measurements: the smoother's last pose is the filter's last pose."""
    for rec in test_parts:
        s = rec.stripped()
        eb = GraphBatch(TIGHT, calibration=calib).estimate(s, initial_pose=_t0(rec))
        ei = GraphISAM2(dict(TIGHT, isam2_smoothed_updates=2), calibration=calib).estimate(
            s, initial_pose=_t0(rec))
        assert eb.info["n_mag_factors"] == ei.info["n_mag_factors"] > 0
        d_p = np.linalg.norm(eb.trajectory.positions_m[-1] - ei.trajectory.positions_m[-1])
        d_r = (eb.trajectory.rotations[-1].inv() * ei.trajectory.rotations[-1]).magnitude()
        assert d_p < 1e-5, rec.name  # 10 um (measured <= 4.5 um)
        assert np.degrees(d_r) < 1e-2, rec.name  # measured <= 0.007 deg
        # the whole iSAM2 solution (full back-substitution) is the batch optimum too
        sm = ei.info["smoothed"]
        assert np.abs(sm.positions_m - eb.trajectory.positions_m).max() < 1e-5, rec.name  # <= 4


def test_default_isam2_stays_close_to_batch(test_parts: list[Recording],
                                           calib: Calibration) -> None:
    """With the default (cheaper) relinearization the last pose stays within 0.1 mm of the batch
    optimum (measured 0.03 mm at most on the smoke test parts)."""
    for rec in test_parts:
        s = rec.stripped()
        eb = GraphBatch(calibration=calib).estimate(s, initial_pose=_t0(rec))
        ei = GraphISAM2(calibration=calib).estimate(s, initial_pose=_t0(rec))
        d_p = np.linalg.norm(eb.trajectory.positions_m[-1] - ei.trajectory.positions_m[-1])
        assert d_p < 1e-4, rec.name


@pytest.mark.parametrize("association", list(MagAssociation))
def test_streaming_equals_the_batch_api_isam2(test_parts: list[Recording], calib: Calibration,
                                              association: MagAssociation) -> None:
    rec = test_parts[1]
    s = rec.stripped()
    fuser = GraphISAM2(GraphConfig(association=association), calibration=calib)
    e = fuser.estimate(s, initial_pose=_t0(rec))
    stream = fuser.stream(initial_pose=_t0(rec), recording=s)
    out = [p for m in recording_measurements(s, clock_for(calib, s))
           if (p := stream.push(m)) is not None]
    assert len(out) == len(s.evo)
    P = np.array([p.translation for p in out])
    R = Rotation.concatenate([p.rotation for p in out])
    np.testing.assert_allclose(P, e.trajectory.positions_m, atol=1e-10)
    assert (R.inv() * e.trajectory.rotations).magnitude().max() < 1e-9


def test_streaming_in_raw_time_order_stays_close(test_parts: list[Recording],
                                                 calib: Calibration) -> None:
    """Measurements merged by raw timestamps (magnetic clock 20-120 ms off): late samples are
    still attached to their own frames, added late; the result stays within 0.1 mm of the
    camera-time-ordered run (measured 0.045 mm)."""
    rec = test_parts[0]
    s = rec.stripped()
    fuser = GraphISAM2(calibration=calib)
    e = fuser.estimate(s, initial_pose=_t0(rec))
    stream = fuser.stream(initial_pose=_t0(rec), recording=s)
    out = [p for m in recording_measurements(s) if (p := stream.push(m)) is not None]
    P = np.array([p.translation for p in out])
    assert np.isfinite(P).all() and len(P) == len(s.evo)
    assert np.abs(P - e.trajectory.positions_m).max() < 1e-4


def test_isam2_outputs_are_causal(test_parts: list[Recording], calib: Calibration) -> None:
    """Changing every measurement after frame k leaves the outputs of frames 0..k unchanged."""
    rec = test_parts[2].stripped()
    k = 120
    t_k = rec.evo.t[k]
    rng = np.random.default_rng(3)
    evo, mag = rec.evo, rec.mag
    ev = evo.values.copy()
    ev[k + 1:, :3] += rng.normal(scale=5e-3, size=(len(ev) - k - 1, 3))
    t_cam = clock_for(calib, rec).mag_to_cam(mag.t)
    mv = mag.values.copy()
    late = t_cam > t_k
    mv[late, :3] += rng.normal(scale=1e-2, size=(int(late.sum()), 3))
    streams = dict(rec.streams)
    streams["evo"] = evo.with_(values=ev)
    streams["mag"] = mag.with_(values=mv)
    streams.pop("hall", None)
    changed = dataclasses.replace(rec, streams=streams)
    f = GraphISAM2(calibration=calib)
    a = f.estimate(rec, initial_pose=_t0(test_parts[2]))
    b = f.estimate(changed, initial_pose=_t0(test_parts[2]))
    pa, pb = a.trajectory.positions_m, b.trajectory.positions_m
    np.testing.assert_array_equal(pa[:k + 1], pb[:k + 1])
    assert np.abs(pa[k + 1:] - pb[k + 1:]).max() > 1e-4


def test_without_magnetic_data_the_graph_is_evo_dead_reckoning(test_parts: list[Recording],
                                                                calib: Calibration) -> None:
    """No magnetic sample: the optimum is the prior chained through the EVO increments."""
    rec = test_parts[3]
    s = rec.stripped()
    s = _with_streams(s, mag=s.mag.with_(valid=np.zeros(len(s.mag), bool),
                                         values=np.full(s.mag.values.shape, np.nan)))
    ref = evo_only_positions(rec, calib)
    for cls in FUSERS:
        e = cls(calibration=calib).estimate(s, initial_pose=_t0(rec))
        assert e.info["n_mag_factors"] == 0
        np.testing.assert_allclose(e.trajectory.positions_m, ref, atol=1e-9)


@pytest.mark.parametrize("association", list(MagAssociation))
@pytest.mark.parametrize("bridge", ["zero-motion", "last-increment"])
def test_options_run_and_stay_accurate(test_parts: list[Recording], calib: Calibration,
                                       association: MagAssociation, bridge: str) -> None:
    rec = _tracking_loss(test_parts[0], float(test_parts[0].evo.t[50]), 1.0, seed=7)
    cfg = GraphConfig(association=association, bridge=bridge)  # type: ignore[arg-type]
    for cls in FUSERS:
        e = cls(cfg, calibration=calib).estimate(rec.stripped(), initial_pose=_t0(rec))
        _check_estimate(e)
        assert _rmse_mm(e, rec) < 2.5  # measured 0.99 (batch), 1.55 mm: roll drifts in the loss


# --- accuracy regression (smoke preset, paper split) ------------------------------------------


@pytest.fixture(scope="module")
def smoke_results(test_parts: list[Recording], calib: Calibration) -> dict[str, float]:
    sq: dict[str, list[np.ndarray]] = {k: [] for k in ("batch", "isam2", "evo", "mag")}
    for rec in test_parts:
        s = rec.stripped()
        for key, cls in (("batch", GraphBatch), ("isam2", GraphISAM2)):
            e = cls(calibration=calib).estimate(s, initial_pose=_t0(rec))
            _check_estimate(e)
            assert e.valid.all()
            sq[key].append(_pos_sq_errors(e.trajectory.positions_m, rec))
        sq["evo"].append(_pos_sq_errors(evo_only_positions(rec, calib), rec))
        sq["mag"].append(_pos_sq_errors(mag_only_positions(rec, calib), rec))
    return {k: pooled_rmse_mm(v) for k, v in sq.items()}


def test_fusion_beats_each_sensor_alone(smoke_results: dict[str, float]) -> None:
    """Measured (seed 0): batch 0.58 mm, iSAM2 0.64, EVO-only 0.77, magnetic-only 1.89."""
    r = smoke_results
    assert r["batch"] < r["evo"] and r["batch"] < r["mag"]
    assert r["isam2"] < r["evo"] and r["isam2"] < r["mag"]
    assert r["batch"] <= r["isam2"] + 0.05  # the smoother is not worse than the filter


def test_translational_rmse_regression_thresholds(smoke_results: dict[str, float]) -> None:
    assert smoke_results["batch"] < 0.72  # measured 0.58 mm
    assert smoke_results["isam2"] < 0.80  # measured 0.64 mm


def test_uncalibrated_mode_runs_and_is_worse(test_parts: list[Recording],
                                             smoke_results: dict[str, float]) -> None:
    sq = []
    for rec in test_parts:
        e = GraphBatch(calibrated=False).estimate(rec.stripped(), initial_pose=_t0(rec))
        _check_estimate(e)
        assert e.info["calibrated"] is False
        sq.append(_pos_sq_errors(e.trajectory.positions_m, rec))
    assert pooled_rmse_mm(sq) > 2.0 * smoke_results["batch"]  # measured 5.4 mm vs 0.58 mm


# --- faults -----------------------------------------------------------------------------------


def _rmse_mm(e: Estimate, rec: Recording) -> float:
    return 1e3 * math.sqrt(float(np.mean(_pos_sq_errors(e.trajectory.positions_m, rec))))


def _with_streams(rec: Recording, **streams) -> Recording:
    s = dict(rec.streams)
    s.pop("hall", None)  # hall must share mag's timestamps; the fusers do not read it
    s.update(streams)
    return dataclasses.replace(rec, streams=s)


def _tracking_loss(rec: Recording, t_start: float, duration_s: float, seed: int) -> Recording:
    """EVO invalid for ``duration_s``, then relocalized with a jump (mm, deg) in V."""
    evo = rec.evo
    rng = np.random.default_rng(seed)
    lost = (evo.t >= t_start) & (evo.t < t_start + duration_s)
    after = evo.t >= t_start + duration_s
    T = evo.poses()
    J = Pose(rng.normal(scale=1e-3, size=3), Rotation.from_rotvec(rng.normal(scale=0.02, size=3)))
    Tj = J @ T[after]
    v = evo.values.copy()
    v[after, :3] = Tj.translation
    v[after, 3:7] = Tj.rotation.as_quat()
    v[lost] = np.nan
    return _with_streams(rec, evo=evo.with_(values=v, valid=evo.valid & ~lost))


def _drop_mag(rec: Recording, fraction: float, seed: int) -> Recording:
    rng = np.random.default_rng(seed)
    keep = rng.random(len(rec.mag)) >= fraction
    return _with_streams(rec, mag=rec.mag.select(keep))


def _corrupt_mag(rec: Recording, fraction: float, seed: int) -> Recording:
    """Grossly wrong samples: position off by 2-5 cm, axis in a random direction."""
    rng = np.random.default_rng(seed)
    mag = rec.mag
    bad = rng.random(len(mag)) < fraction
    n = int(bad.sum())
    v = mag.values.copy()
    off = rng.normal(size=(n, 3))
    off *= rng.uniform(0.02, 0.05, size=(n, 1)) / np.linalg.norm(off, axis=1, keepdims=True)
    v[bad, :3] += off
    ax = rng.normal(size=(n, 3))
    v[bad, 3:6] = ax / np.linalg.norm(ax, axis=1, keepdims=True)
    return _with_streams(rec, mag=mag.with_(values=v))


@pytest.fixture(scope="module")
def fault_recording(smoke: Dataset) -> Recording:
    """A whole 600-frame smoke recording (24 s), anchored at its first ground-truth pose."""
    return smoke["s2-cam1"]


@pytest.fixture(scope="module")
def clean_rmse(fault_recording: Recording, calib: Calibration) -> dict[str, float]:
    return {cls.name: _rmse_mm(cls(calibration=calib).estimate(
        fault_recording.stripped(), initial_pose=_t0(fault_recording)), fault_recording)
        for cls in (GraphBatch, GraphISAM2)}


FUSERS = [GraphBatch, GraphISAM2]


@pytest.mark.parametrize("cls", FUSERS, ids=lambda c: c.name)
def test_fault_two_second_tracking_loss(cls, fault_recording: Recording, calib: Calibration,
                                       clean_rmse: dict[str, float]) -> None:
    rec = _tracking_loss(fault_recording, 8.0, 2.0, seed=4)
    e = cls(calibration=calib).estimate(rec.stripped(), initial_pose=_t0(rec))
    assert e.info["n_bridge_factors"] >= 50  # 2 s at 25 Hz
    assert e.valid.all()
    _check_estimate(e)
    err = np.sqrt(_pos_sq_errors(e.trajectory.positions_m, rec))
    assert err.max() < 4e-3  # magnetic data carry the pose through the loss (measured 2.5 mm)
    assert _rmse_mm(e, rec) < clean_rmse[cls.name] + 0.5  # measured +0.11 (batch), +0.20


@pytest.mark.parametrize("cls", FUSERS, ids=lambda c: c.name)
def test_fault_dropped_magnetic_samples(cls, fault_recording: Recording, calib: Calibration,
                                       clean_rmse: dict[str, float]) -> None:
    rec = _drop_mag(fault_recording, 0.05, seed=5)
    e = cls(calibration=calib).estimate(rec.stripped(), initial_pose=_t0(rec))
    assert e.valid.all()
    _check_estimate(e)
    assert _rmse_mm(e, rec) < clean_rmse[cls.name] + 0.1  # measured -0.005


@pytest.mark.parametrize("cls", FUSERS, ids=lambda c: c.name)
def test_fault_gross_magnetic_outliers(cls, fault_recording: Recording, calib: Calibration,
                                      clean_rmse: dict[str, float]) -> None:
    """1 % of the samples 2-5 cm off with random axes: with the Huber kernel the estimate barely
    moves (measured 0.03 mm at most), a plain least-squares graph 0.34 mm."""
    rec = _corrupt_mag(fault_recording, 0.01, seed=6)
    moved = {}
    for kernel in (RobustKernel.HUBER, RobustKernel.NONE):
        f = cls(GraphConfig(robust=kernel), calibration=calib)
        clean = f.estimate(fault_recording.stripped(), initial_pose=_t0(rec))
        e = f.estimate(rec.stripped(), initial_pose=_t0(rec))
        assert e.valid.all()
        _check_estimate(e)
        if kernel is RobustKernel.HUBER:
            assert _rmse_mm(e, rec) < clean_rmse[cls.name] + 0.1
        moved[kernel] = np.abs(e.trajectory.positions_m - clean.trajectory.positions_m).max()
    assert moved[RobustKernel.HUBER] < 1e-4
    assert moved[RobustKernel.HUBER] < moved[RobustKernel.NONE]


def test_no_initial_pose_starts_from_the_magnetic_samples(test_parts: list[Recording],
                                                         calib: Calibration) -> None:
    rec = test_parts[0]
    s = rec.stripped()
    assert rec.gt is not None and rec.truth is not None
    for cls in FUSERS:
        e = cls(calibration=calib).estimate(s)
        _check_estimate(e)
        assert e.valid.mean() > 0.95
        assert _rmse_mm(e, rec) < 3.0  # measured 0.85 (batch), 1.19 mm
        a_est = e.trajectory.rotations.apply(np.array(calib.m_B))
        a_gt = rec.gt.rotations.apply(np.array(rec.truth.m_B))
        assert np.degrees(np.sqrt(np.mean(angle_between(a_est, a_gt)[e.valid] ** 2))) < 5.0


def test_no_initial_pose_and_no_magnetic_sample_is_an_error(test_parts: list[Recording],
                                                            calib: Calibration) -> None:
    rec = test_parts[0].stripped()
    rec = _with_streams(rec, mag=rec.mag.with_(valid=np.zeros(len(rec.mag), bool),
                                               values=np.full(rec.mag.values.shape, np.nan)))
    with pytest.raises(MethodError, match="no initial pose"):
        GraphBatch(calibration=calib).estimate(rec)


# --- API --------------------------------------------------------------------------------------


def test_config_validation_and_mapping() -> None:
    c = GraphConfig.from_any({"robust": "cauchy", "association": "interpolate", "robust_k": 2.0})
    assert c.robust is RobustKernel.CAUCHY and c.association is MagAssociation.INTERPOLATE
    assert GraphConfig.from_any(c.to_dict()) == c
    with pytest.raises(ConfigError, match="robust"):
        GraphConfig(robust="biweight")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="robust_k"):
        GraphConfig(robust_k=-1.0)
    with pytest.raises(ConfigError, match="unknown GraphConfig"):
        GraphConfig.from_any({"huber": 1.0})
    with pytest.raises(ConfigError, match="smoother_bridge_speed_m_s"):
        GraphConfig(smoother_bridge_speed_m_s=0.0)
    assert GraphConfig(smoother_bridge_speed_m_s=None).smoother_bridge_speed_m_s is None


def test_registry_modes(test_parts: list[Recording], calib: Calibration) -> None:
    from fusionlab.registry import make_method

    unc = make_method("graph-isam2-uncalibrated")
    assert isinstance(unc, GraphISAM2) and unc.calibrated is False
    rec = test_parts[0]
    e = unc.estimate(rec.stripped(), initial_pose=_t0(rec))  # nominal: nothing to fit
    assert e.method == "graph-isam2-uncalibrated"
    cal = make_method("graph-batch", calibration=calib)
    assert cal.calibrated is True
    assert cal.estimate(rec.stripped(), initial_pose=_t0(rec)).valid.all()


def test_fit_calls_the_calibration_fitter(monkeypatch: pytest.MonkeyPatch, smoke: Dataset,
                                          calib: Calibration) -> None:
    import baselines.calibration as calibration_module

    seen: list[int] = []

    def fake_calibrate(train):
        seen.append(len(train))
        return calib

    monkeypatch.setattr(calibration_module, "calibrate", fake_calibrate)
    f = GraphBatch().fit(smoke.parts("paper", "train"))
    assert seen == [4] and f.calibration is calib
    with pytest.raises(MethodError, match="not fitted"):
        GraphBatch().estimate(smoke.parts("paper", "test")[0].stripped())


def test_measurements_are_in_camera_time_order(test_parts: list[Recording],
                                               calib: Calibration) -> None:
    rec = test_parts[0].stripped()
    clock = clock_for(calib, rec)
    ms = recording_measurements(rec, clock)
    t = np.array([clock.mag_to_cam(np.array([m.t]))[0] if m.stream == "mag" else m.t
                  for m in ms])
    assert (np.diff(t) >= 0).all()
    assert sum(m.stream == "evo" for m in ms) == len(rec.evo)


def test_bench_graph_reports(test_parts: list[Recording]) -> None:
    b = bench_graph(test_parts[0], repeats=1)
    for key in ("batch_total_s", "isam2_update_ms_mean", "isam2_update_ms_p99",
                "stream_ms_per_frame", "n_factors"):
        assert b[key] > 0
    assert b["n_frames"] == len(test_parts[0].evo)
