"""Calibration: hand-eye and EVO scale, array pose, lever arm and axis, clocks, noise levels.

Two kinds of data: hand-made recordings whose every parameter is chosen here (smooth sinusoidal
motion, exact or lightly noisy sensors), where calibration must be near exact; and the
simulator's smoke preset, where it must recover the truth within tolerances measured on it
(seed 0; the figures in comments are what this code gave).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import baselines.calibration as calibration_package
from baselines.calibration import (
    CalibrationConfig,
    CalibrationError,
    ClockSearchConfig,
    ProfileKind,
    calibrate,
    calibrate_hand_eye,
    clock_for,
    estimate_clock_online,
    estimate_clock_online_detailed,
)
from baselines.calibration.clock import _masked_ncc
from baselines.calibration.magnetic import _clock_residual, _MagRec
from baselines.calibration.streams import _GtInterp, _mag_valid
from baselines.calibration.types import Calibration, ClockModel
from evaluation.calibration_check import (
    benchmark_calibration,
    calibration_report,
    clock_oracle_error,
)
from fusionlab.errors import FusionlabError
from fusionlab.geometry import Pose
from fusionlab.sim.presets import simulate_preset
from fusionlab.types import (
    EVO_COLUMNS,
    MAG_COLUMNS,
    Recording,
    RecordingMeta,
    Stream,
    Trajectory,
    Truth,
)

# --- hand-made recordings ---------------------------------------------------------------------
T_BC_TRUE = Pose(np.array([0.002, -0.001, 0.004]), Rotation.from_rotvec([0.05, -0.03, 0.10]))
T_WS_TRUE = Pose(np.array([0.001, -0.002, 0.003]), Rotation.from_rotvec([0.02, -0.01, 0.03]))
P_BM_TRUE = np.array([0.0005, -0.0003, -0.012])
M_B_TRUE = np.array([0.03, -0.02, 1.0]) / np.linalg.norm([0.03, -0.02, 1.0])


def _body_pose(t: np.ndarray, phase: float) -> Pose:
    """Smooth motion: sinusoids of 10-25 mm and ~30 deg, 0.1-0.4 Hz (tens of deg/s)."""
    t = np.asarray(t, dtype=float)[:, None]
    amp = np.array([0.020, 0.012, 0.008])
    p = (np.array([0.0, 0.0, -0.065]) + amp * np.sin(2 * np.pi * np.array([0.13, 0.21, 0.17]) * t
                                                     + phase)
         + 0.4 * amp * np.sin(2 * np.pi * np.array([0.37, 0.29, 0.41]) * t + 2 * phase))
    rv = (np.array([0.5, 0.35, 0.6]) * np.sin(2 * np.pi * np.array([0.11, 0.23, 0.16]) * t
                                                + 3 * phase)
          + 0.15 * np.sin(2 * np.pi * np.array([0.31, 0.27, 0.35]) * t + phase))
    R0 = Rotation.from_rotvec([0.0, np.pi / 2, 0.0])  # z_B horizontal, as a capsule lies
    return Pose(p, Rotation.from_rotvec(rv) * R0)


def handmade(name: str = "hand", *, n: int = 900, rate: float = 30.0, offset: float = 0.047,
             drift: float = 30e-6, scale: float = 1.06, evo_noise: float = 0.0,
             mag_noise: float = 0.0, loss: tuple[int, int] | None = None, phase: float = 0.0,
             camera: str = "camX", seed: int = 0) -> Recording:
    """A recording with known truth: every stream follows the measurement model exactly, plus
    white noise of the given size (EVO m and rad per pose; magnetic m and rad per sample)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    T_WB = _body_pose(t, phase)
    T_WC = T_WB @ Pose(np.tile(T_BC_TRUE.translation, (n, 1)), T_BC_TRUE.rotation
                       * Rotation.identity(n))
    T_VC = Pose(np.tile(T_WC[0].inv().translation, (n, 1)),
                T_WC[0].inv().rotation * Rotation.identity(n)) @ T_WC
    pos = scale * np.array(T_VC.translation) + evo_noise * rng.normal(size=(n, 3))
    rot = T_VC.rotation * Rotation.from_rotvec(evo_noise * rng.normal(size=(n, 3)))
    valid = np.ones(n, bool)
    if loss is not None:  # tracking loss, then a relocalization jump of V
        a, b = loss
        valid[a:b] = False
        J = Pose(np.array([4e-4, -3e-4, 2e-4]), Rotation.from_rotvec([0.01, 0.0, -0.008]))
        after = Pose(pos[b:], rot[b:])
        after = Pose(np.tile(J.translation, (n - b, 1)), J.rotation * Rotation.identity(n - b)) \
            @ after
        pos[b:] = after.translation
        rot = Rotation.concatenate([rot[:b], after.rotation])
    q = rot.as_quat()
    pos[~valid] = np.nan
    q[~valid] = np.nan
    evo = Stream("evo", t, np.c_[pos, q], valid, frame="V", units="m", rate_hz=rate, dof=6,
                 columns=EVO_COLUMNS)
    # magnetic samples on their own clock: t_mag = offset + (1 + drift) t_cam
    t_end = t[-1] + 1.0 / rate
    k = np.arange(math.ceil(max(offset, 0.0) * 50.0), math.floor((offset + (1 + drift) * t_end)
                                                                 * 50.0))
    t_mag = k / 50.0
    t_cam = (t_mag - offset) / (1 + drift)
    keep = (t_cam >= 0) & (t_cam <= t[-1]) & (k % 37 != 5)  # some samples dropped
    t_mag, t_cam = t_mag[keep], t_cam[keep]
    Tm = _body_pose(t_cam, phase)
    p_WM = Tm.apply(P_BM_TRUE)
    m_W = Tm.rotation.apply(M_B_TRUE)
    p_S = T_WS_TRUE.inv().apply(p_WM) + mag_noise * rng.normal(size=p_WM.shape)
    m_S = T_WS_TRUE.rotation.inv().apply(m_W) + mag_noise * 20 * rng.normal(size=m_W.shape)
    m_S /= np.linalg.norm(m_S, axis=1, keepdims=True)
    mvalid = np.ones(len(t_mag), bool)
    mvalid[len(t_mag) // 3] = False  # one failed solve
    vals = np.c_[p_S, m_S]
    vals[~mvalid] = np.nan
    mag = Stream("mag", t_mag, vals, mvalid, frame="S", units="m", rate_hz=50.0, dof=5,
                 columns=MAG_COLUMNS)
    gt = Trajectory.from_poses(t, T_WB, name="gt")
    truth = Truth(T_BC=T_BC_TRUE, T_WS=T_WS_TRUE, T_WV=T_WC[0], p_BM_m=P_BM_TRUE, m_B=M_B_TRUE,
                  evo_scale=scale, clock_offset_s=offset, clock_drift=drift,
                  magnet_moment_Am2=0.15)
    meta = RecordingMeta(stomach=0, camera=camera, trajectory_kind="handmade",
                         camera_rate_hz=rate, seed=seed)
    return Recording(name, {"evo": evo, "mag": mag}, gt=gt, meta=meta, truth=truth)


def _angle_deg(a: Rotation, b: Rotation) -> float:
    return float(np.degrees((a.inv() * b).magnitude()))


# --- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def smoke():
    return simulate_preset("smoke", seed=0)


@pytest.fixture(scope="module")
def smoke_train(smoke):
    return smoke.parts("paper", "train")


@pytest.fixture(scope="module")
def smoke_calib(smoke_train) -> Calibration:
    return calibrate(smoke_train)


# --- exact recovery on hand-made data ---------------------------------------------------------
def test_noise_free_handmade_is_recovered_almost_exactly() -> None:
    recs = [handmade("h0", offset=0.047, drift=30e-6, phase=0.0, loss=(400, 430)),
            handmade("h1", offset=-0.083, drift=-20e-6, phase=1.3)]
    calib = calibrate(recs, CalibrationConfig(fit_clock_drift=True))
    T = calib.T_BC["camX"]
    assert _angle_deg(T.rotation, T_BC_TRUE.rotation) < 1e-3
    assert np.linalg.norm(T.translation - T_BC_TRUE.translation) < 1e-6
    assert calib.scale("camX") == pytest.approx(1.06, rel=1e-6)
    assert _angle_deg(calib.T_WS.rotation, T_WS_TRUE.rotation) < 0.01
    assert np.linalg.norm(calib.T_WS.translation - T_WS_TRUE.translation) < 2e-5
    assert np.linalg.norm(calib.p_BM_m - P_BM_TRUE) < 2e-5
    assert np.degrees(np.arccos(np.clip(calib.m_B @ M_B_TRUE, -1, 1))) < 0.01
    for r in recs:
        c, tr = calib.clocks[r.name], r.truth
        assert abs(c.offset_s - tr.clock_offset_s) < 2e-4
        assert abs(c.drift - tr.clock_drift) < 10e-6


def test_hand_eye_scale_is_found_despite_a_relocalization_jump_and_noise() -> None:
    recs = [handmade("h0", evo_noise=2e-5, loss=(300, 340), seed=1),
            handmade("h1", evo_noise=2e-5, phase=0.7, seed=2)]
    res = calibrate_hand_eye(recs, CalibrationConfig())
    assert _angle_deg(res.T_BC.rotation, T_BC_TRUE.rotation) < 0.05
    assert np.linalg.norm(res.T_BC.translation - T_BC_TRUE.translation) < 1e-4
    assert res.scale == pytest.approx(1.06, rel=1e-3)


def test_analytic_clock_jacobian_matches_finite_differences() -> None:
    r = handmade()
    t, p, m = _mag_valid(r)
    mr = _MagRec(r.name, t[5:-5], p[5:-5], m[5:-5], _GtInterp(r))
    f = _clock_residual(mr, T_WS_TRUE.rotation, np.array(T_WS_TRUE.translation), P_BM_TRUE,
                        M_B_TRUE, 1e-3, 0.05)
    o, d = 0.05, 2e-5
    _, J = f(o, d)
    J_o = (f(o + 1e-6, d)[0] - f(o - 1e-6, d)[0]) / 2e-6
    J_d = (f(o, d + 1e-7)[0] - f(o, d - 1e-7)[0]) / 2e-7
    assert np.abs(J[:, 0] - J_o).max() < 1e-6 * np.abs(J_o).max()
    assert np.abs(J[:, 1] - J_d).max() < 1e-6 * np.abs(J_d).max()


def test_masked_ncc_matches_a_brute_force_loop() -> None:
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(size=400))
    L = 7
    y = np.roll(x, L) + 0.1 * rng.normal(size=400)  # y[n] = x[n - L]
    mx, my = np.ones(400, bool), np.ones(400, bool)
    mx[100:130] = False
    my[250:260] = False
    lags, c = _masked_ncc(y, my, x, mx, 50)
    for lag in (-12, -3, 0, 5, 7, 20):
        n = np.arange(400)
        sel = (n - lag >= 0) & (n - lag < 400)
        a, b = y[n[sel]], x[n[sel] - lag]
        w = my[n[sel]] & mx[n[sel] - lag]
        ref = np.corrcoef(a[w], b[w])[0, 1]
        assert c[lags == lag][0] == pytest.approx(ref, abs=1e-9)
    assert lags[np.argmax(c)] == L


# --- clocks without ground truth --------------------------------------------------------------
@pytest.mark.parametrize("offset, drift", [(0.047, 30e-6), (-0.112, -40e-6)])
def test_estimate_clock_online_recovers_a_known_offset(offset: float, drift: float) -> None:
    train = [handmade("h0", mag_noise=3e-4, evo_noise=1e-5, seed=4),
             handmade("h1", phase=1.1, mag_noise=3e-4, evo_noise=1e-5, seed=5)]
    calib = calibrate(train)
    unseen = handmade("unseen", offset=offset, drift=drift, phase=2.2, mag_noise=3e-4,
                      evo_noise=1e-5, loss=(500, 530), seed=6).stripped()
    assert "unseen" not in calib.clocks
    clock = estimate_clock_online(unseen, calib)
    tt = unseen.frame_times
    true = offset + (1 + drift) * tt
    assert np.max(np.abs(clock.cam_to_mag(tt) - true)) < 2e-3
    # clock_for uses the same rule for an unseen recording
    assert clock_for(calib, unseen).offset_s == pytest.approx(clock.offset_s, abs=1e-9)
    # with the drift fitted as well (prior 50 ppm) the mapping is as good
    with_drift = estimate_clock_online(unseen, calib, ClockSearchConfig(fit_drift_online=True))
    assert np.max(np.abs(with_drift.cam_to_mag(tt) - true)) < 2e-3
    assert abs(with_drift.drift) < 200e-6
    # the coarse cross-correlation alone gets within a few grid steps
    coarse = estimate_clock_online_detailed(unseen, calib, ClockSearchConfig(refine=False))
    assert abs(coarse.clock.offset_s - (offset + drift * tt.mean())) < 0.02


def test_estimate_clock_online_on_a_fast_smoke_recording(smoke, smoke_calib) -> None:
    """s1-cam3 (fast motion) seen as a new recording: its 20 s pin the clock to a few ms."""
    rec = smoke["s1-cam3"]
    calib = smoke_calib.with_(clocks={})
    tr = rec.truth
    clock = estimate_clock_online(rec.stripped(), calib)
    tt = rec.frame_times
    err = np.abs(clock.cam_to_mag(tt) - (tr.clock_offset_s + (1 + tr.clock_drift) * tt))
    assert err.max() < 0.015  # measured 7.1 ms
    for kind in ProfileKind:  # every profile kind gets the coarse offset to within 40 ms
        est = estimate_clock_online_detailed(rec.stripped(), calib,
                                             ClockSearchConfig(profile=kind, refine=False))
        assert abs(est.clock.offset_s - tr.clock_offset_s) < 0.04, kind


# --- the simulator's truth --------------------------------------------------------------------
def test_calibration_recovers_smoke_truth(smoke_train, smoke_calib) -> None:
    rep = calibration_report(smoke_calib, smoke_train)
    w = rep.worst()
    # measured on seed 0: 0.28 deg, 0.16 mm, 0.67 %; 0.24 deg, 0.16 mm; 0.31 mm, 0.38 deg
    assert w["T_BC_rot_deg"] < 0.6
    assert w["T_BC_trans_mm"] < 0.5
    assert w["evo_scale_pct"] < 1.5
    assert w["T_WS_rot_deg"] < 0.5
    assert w["T_WS_trans_mm"] < 0.6
    assert w["p_BM_mm"] < 0.8
    assert w["m_B_deg"] < 1.0
    kinds = {r.name: r.meta.trajectory_kind for r in smoke_train}
    for name, e in rep.errors["clocks"].items():
        if kinds[name] == "fast":  # measured 1.4 ms
            assert abs(e["offset_ms"]) < 10.0
        # slow 13-s pieces hardly constrain the clock (measured up to 150 ms), but where the
        # capsule barely moves a clock error barely matters: |v| |dt| stays sub-millimetre
        # (measured at most 0.24 mm)
    for r in smoke_train:
        e = rep.errors["clocks"][r.name]
        speed = np.linalg.norm(np.diff(r.gt.positions_m, axis=0), axis=1) / np.diff(r.gt.t)
        assert np.sqrt(np.mean(speed**2)) * e["max_map_ms"] * 1e-3 < 0.6e-3


def test_noise_levels_come_from_the_residuals(smoke_calib) -> None:
    n = smoke_calib.noise
    assert 0.3e-3 < n.mag_pos_m < 3e-3  # measured 0.79 mm
    assert np.radians(0.5) < n.mag_axis_rad < np.radians(6.0)  # measured 1.7 deg
    assert 1e-6 < n.evo_trans_m < 1e-4  # measured 8 um per frame
    assert np.radians(1e-3) < n.evo_rot_rad < np.radians(0.2)  # measured 0.015 deg per frame
    rep = smoke_calib.report
    assert rep["magnetic"]["residual_pos_mm_rms"] > 0
    assert set(rep["hand_eye"]) == set(smoke_calib.T_BC)


def test_report_without_and_with_truth(smoke_train, smoke_calib) -> None:
    plain = calibration_report(smoke_calib)
    assert plain.errors == {} and plain.worst() == {}
    assert "T_WS" in plain.to_text()
    full = calibration_report(smoke_calib, smoke_train)
    text = str(full)
    assert "error" in text and "worst" in text
    d = full.to_dict()
    assert set(d["errors"]["clocks"]) == {r.name for r in smoke_train}
    with pytest.raises(CalibrationError, match="no truth"):
        calibration_report(smoke_calib, [smoke_train[0].stripped()])


def test_clock_oracle_is_exact_on_noise_free_handmade_data() -> None:
    """With the true spatial calibration and exact magnetic data, only what the clock model
    leaves out remains: nothing when the drift is fitted; with the drift held at 0 (the default)
    the offset absorbs about 30 ppm times the mean time (0.45 ms)."""
    r = handmade()  # 30 s, offset 47 ms, drift 30 ppm
    o_err, map_err = clock_oracle_error(r, CalibrationConfig(fit_clock_drift=True))
    assert abs(o_err) < 2e-5 and map_err < 2e-5  # measured 5.3 us
    o_err, map_err = clock_oracle_error(r)
    assert 1e-4 < o_err < 1e-3 and map_err < 1e-3  # measured 0.37 ms, 0.53 ms
    with pytest.raises(CalibrationError, match="needs gt and truth"):
        clock_oracle_error(r.stripped())


def test_benchmark_calibration_sets_the_errors_beside_the_oracle(smoke_train, smoke_calib) -> None:
    rep, clocks = benchmark_calibration(preset="smoke")  # the same fit as smoke_calib (cached)
    assert rep.to_dict() == calibration_report(smoke_calib, smoke_train).to_dict()
    assert set(clocks) == {r.name for r in smoke_train}
    for name, c in clocks.items():
        assert c["offset_ms"] == rep.errors["clocks"][name]["offset_ms"]
        if c["kind"] == "fast":  # measured 1.4 ms; the oracle 1.1 ms
            assert abs(c["oracle_offset_ms"]) < 5.0
        assert 0.0 <= c["position_mm"] < 0.6  # measured at most 0.24 mm


def test_the_package_names_resolve_and_the_types_import_alone() -> None:
    """Every name ``baselines.calibration`` lists imports; its data types alone load no fit."""
    for name in calibration_package.__all__:
        assert getattr(calibration_package, name) is not None, name
    code = ("import sys, baselines.calibration.types; "
            "assert 'cv2' not in sys.modules and 'baselines.calibration.fit' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120,
                   cwd=Path(__file__).resolve().parent.parent)


def test_json_round_trip(tmp_path, smoke_calib) -> None:
    path = tmp_path / "calib.json"
    smoke_calib.save(path)
    back = Calibration.load(path)
    assert back.to_dict() == smoke_calib.to_dict()
    for cam, T in smoke_calib.T_BC.items():
        assert np.allclose(back.T_BC[cam].as_matrix(), T.as_matrix(), atol=1e-12)
        assert back.scale(cam) == smoke_calib.scale(cam)
    assert np.allclose(back.T_WS.as_matrix(), smoke_calib.T_WS.as_matrix(), atol=1e-12)
    assert np.array_equal(back.p_BM_m, smoke_calib.p_BM_m)
    assert np.allclose(back.m_B, smoke_calib.m_B, atol=1e-15)
    assert back.clocks == smoke_calib.clocks
    assert back.noise == smoke_calib.noise
    assert back.report["magnetic"]["n_samples"] == smoke_calib.report["magnetic"]["n_samples"]


# --- bad input --------------------------------------------------------------------------------
def test_calibrate_on_recordings_without_gt_names_the_recording(smoke_train) -> None:
    bad = [smoke_train[0], smoke_train[1].stripped()]
    with pytest.raises(FusionlabError, match=rf"recording '{smoke_train[1].name}'.*ground truth"):
        calibrate(bad)
    with pytest.raises(CalibrationError):
        calibrate([])


def test_calibrate_rejects_a_recording_too_short_to_use() -> None:
    short = handmade("tiny").slice_frames(0, 5)
    with pytest.raises(CalibrationError, match="recording 'tiny'"):
        calibrate([short])


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        CalibrationConfig(pair_spans_s=())
    with pytest.raises(ValueError):
        ClockSearchConfig(grid_s=0.0)


def test_nominal_calibration_keeps_raw_clocks() -> None:
    r = handmade().stripped()
    assert clock_for(Calibration.nominal(), r) == ClockModel()
