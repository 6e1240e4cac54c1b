"""Tests of the self-calibrating EKF ``ekf-selfcal`` (baselines.filters.selfcal).

Cross-checks of independent paths: with every calibration state clamped at the truth the
augmented filter is the plain ``ekf`` given that calibration (to 1e-9, on clean and faulty
recordings); the motion and measurement Jacobians are the numerical ones; the clock-offset state
recovers a known offset on a hand-built recording; on the smoke preset's lab each calibration
state converges towards the simulator's truth where the motion excites it and stays at its prior,
estimate and covariance, where it does not (a capsule held still; one that only translates); the
augmented state's NEES on smoke; streaming equals batch; the noise levels come from the streams
alone. Seeded, with explicit tolerances.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.calibration import noise_from_streams
from baselines.calibration.config import CalibrationError
from baselines.calibration.types import Calibration, ClockModel, NoiseModel
from baselines.filters import EKF, EKFSelfCal, SelfCalConfig
from baselines.filters import selfcal as S
from baselines.filters.cores import FilterState
from baselines.filters.motion import Motion, MotionKind
from fusionlab import lie
from fusionlab.fuser import replay
from fusionlab.geometry import Pose
from fusionlab.registry import group_of, make_method
from fusionlab.types import (
    EVO_COLUMNS,
    MAG_COLUMNS,
    Dataset,
    Recording,
    RecordingMeta,
    Stream,
    Trajectory,
)

#: every calibration prior zero: the states are clamped at the reference
CLAMPED = {name: 0.0 for name in SelfCalConfig._PRIORS}
#: the plain filter's noise multipliers (FilterConfig's defaults)
PLAIN_SCALES = {"evo_noise_scale": 1.0, "mag_pos_noise_scale": 3.0, "mag_axis_noise_scale": 2.5}
#: the filter told the truth about white noise (and so no calibration walk for correlated errors)
WHITE = {"evo_noise_scale": 1.0, "mag_pos_noise_scale": 1.0, "mag_axis_noise_scale": 1.0,
         "calibration_walk_per_s": 0.0}


# --- the priors are the simulator's spreads ----------------------------------------------------
def test_priors_are_the_simulators_spreads() -> None:
    from fusionlab.design import DESIGN_M_B, DESIGN_P_BM_M
    from fusionlab.sim.clock import ClockParams
    from fusionlab.sim.evo import CAMERAS
    from fusionlab.sim.simulate import MountParams

    cfg, m = SelfCalConfig(), MountParams()
    assert cfg.prior_hand_eye_rot_rad == pytest.approx(m.T_BC_rot_std_rad)
    assert cfg.prior_hand_eye_trans_m == pytest.approx(m.T_BC_trans_std_m)
    assert cfg.prior_array_rot_rad == pytest.approx(m.T_WS_rot_std_rad)
    assert cfg.prior_array_trans_m == pytest.approx(m.T_WS_trans_std_m)
    assert cfg.prior_lever_m == pytest.approx(m.p_BM_std_m)
    assert cfg.prior_axis_rad == pytest.approx(m.m_B_tilt_std_rad)
    # the offset's prior: the rms of |t0| ~ U[a, b] with either sign
    c = ClockParams()
    draws = np.random.default_rng(0).uniform(c.offset_min_abs_s, c.offset_max_abs_s, 200_000)
    assert S.OFFSET_PRIOR_S == pytest.approx(float(np.sqrt(np.mean(draws ** 2))), rel=2e-3)
    # the scale's: the cameras' 1 / s about 1
    inv = np.array([1.0 / cam.scale for cam in CAMERAS])
    assert cfg.prior_scale == pytest.approx(float(np.sqrt(np.mean((inv - 1) ** 2))), abs=0.01)
    ref = EKFSelfCal(noise=NoiseModel()).reference  # the design values are the prior mean
    np.testing.assert_array_equal(ref.p_BM_m, DESIGN_P_BM_M)
    np.testing.assert_array_equal(ref.m_B, DESIGN_M_B)
    assert not ref.T_BC and ref.calibrated is False


def test_registry_and_config() -> None:
    m = make_method("ekf-selfcal")
    assert isinstance(m, EKFSelfCal) and m.name == "ekf-selfcal" and m.calibration is None
    assert group_of("ekf-selfcal") == "classical-selfcal"
    with pytest.raises(Exception, match="prior_scale"):
        SelfCalConfig(prior_scale=-1.0)
    assert SelfCalConfig.from_any({"prior_offset_s": 0.1}).prior_offset_s == 0.1


# --- clamped at the truth, the augmented filter is the plain one --------------------------------
@pytest.fixture(scope="module")
def smoke_truth(smoke: Dataset) -> Calibration:
    """The smoke preset's true calibration with the noise levels its training streams give."""
    noise = noise_from_streams([r.stripped() for r in smoke.parts("paper", "train")])
    return Calibration.from_truth(list(smoke.recordings.values())).with_(noise=noise)


def _faulty(rec: Recording) -> Recording:
    """Tracking losses, magnetic dropouts and gross outliers: the replay, bridge, gating and
    recovery paths of the engine."""
    rng = np.random.default_rng(7)
    t = rec.evo.t
    lost = ((t >= t[0] + 2.0) & (t < t[0] + 3.0)) | ((t >= t[0] + 6.0) & (t < t[0] + 6.5))
    ev = rec.evo.values.copy()
    ev[lost] = np.nan
    mv = rec.mag.values.copy()
    drop = rng.random(len(mv)) < 0.05
    bad = (rng.random(len(mv)) < 0.02) & ~drop
    mv[drop] = np.nan
    mv[bad, :3] += rng.uniform(-0.03, 0.03, size=(bad.sum(), 3))
    streams = dict(rec.streams)
    streams["evo"] = rec.evo.with_(values=ev, valid=rec.evo.valid & ~lost)
    streams["mag"] = rec.mag.with_(values=mv, valid=rec.mag.valid & ~drop)
    return dataclasses.replace(rec, streams=streams)


def test_clamped_at_truth_equals_the_plain_ekf(smoke: Dataset, smoke_truth: Calibration) -> None:
    """Zero prior covariance (and no process noise) on every calibration state, the reference
    the truth: the same trajectory as ``ekf`` with the true calibration, to 1e-9 (clean test
    parts, and a faulty recording through every path of the engine)."""
    calib = smoke_truth
    cfg = {**CLAMPED, **PLAIN_SCALES}
    recs = [*smoke.parts("paper", "test"), _faulty(smoke["s1-cam3"].slice_frames(0, 300))]
    for rec in recs:
        T0, test = rec.gt.poses[0], rec.stripped()
        a = EKF(calibration=calib).estimate(test, initial_pose=T0)
        b = EKFSelfCal(cfg, reference=calib, noise=calib.noise).estimate(test, initial_pose=T0)
        dp = np.abs(a.trajectory.positions_m - b.trajectory.positions_m).max()
        dr = (a.trajectory.rotations.inv() * b.trajectory.rotations).magnitude().max()
        print(f"{rec.name}: max |dp| {dp:.2e} m, |dR| {dr:.2e} rad")
        assert dp < 1e-9 and dr < 1e-9
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_allclose(a.trajectory.covariances, b.trajectory.covariances,
                                   rtol=1e-6, atol=1e-18)
        for k in ("mag_accepted", "mag_rejected", "mag_recoveries", "bridges", "replays"):
            assert a.info[k] == b.info[k], k
        sc = b.info["selfcal"]
        assert np.all(sc["sigma"] == 0.0)  # clamped: the calibration never moved
        np.testing.assert_array_equal(sc["p_BM"][-1], calib.p_BM_m)
    assert b.info["bridges"] >= 1 and b.info["mag_rejected"] >= 1


# --- Jacobians ------------------------------------------------------------------------------------
def _state(rng: np.random.Generator, m0: np.ndarray) -> S.CalState:
    B0 = lie.tangent_basis(m0)
    u = rng.normal(size=2) * 0.03
    m, J = S.CalState.axis(m0, B0, u)
    return S.CalState(lie.so3_exp(rng.normal(size=3) * 0.05), rng.normal(size=3) * 1e-3, 1.05,
                      lie.so3_exp(rng.normal(size=3) * 0.03), rng.normal(size=3) * 3e-3,
                      np.array([5e-4, -2e-4, -0.012]), u, m, J, 0.03)


def _perturbed(fs: FilterState, dx: np.ndarray, m0: np.ndarray) -> FilterState:
    """The state whose error relative to ``fs`` is ``dx`` (the filter's conventions)."""
    c = fs.cal
    m, J = S.CalState.axis(m0, lie.tangent_basis(m0), c.u_m + dx[22:24])
    c2 = S.CalState(c.R_X @ lie.so3_exp(dx[6:9]), c.t_X + dx[9:12], c.f + dx[12],
                    c.W @ lie.so3_exp(dx[13:16]), c.w + dx[16:19], c.p_BM + dx[19:22],
                    c.u_m + dx[22:24], m, J, c.offset + dx[24])
    return FilterState(fs.R @ lie.so3_exp(dx[:3]), fs.p + dx[3:6], fs.P, cal=c2)


def _error(a: FilterState, b: FilterState) -> np.ndarray:
    """The error state of ``a`` at the nominal ``b``."""
    e = np.zeros(S.N_STATES)
    e[:3], e[3:6] = lie.so3_log(b.R.T @ a.R), a.p - b.p
    e[6:9], e[9:12] = lie.so3_log(b.cal.R_X.T @ a.cal.R_X), a.cal.t_X - b.cal.t_X
    e[12] = a.cal.f - b.cal.f
    e[13:16], e[16:19] = lie.so3_log(b.cal.W.T @ a.cal.W), a.cal.w - b.cal.w
    e[19:22], e[22:24] = a.cal.p_BM - b.cal.p_BM, a.cal.u_m - b.cal.u_m
    e[24] = a.cal.offset - b.cal.offset
    return e


def test_jacobians_match_numerical(monkeypatch) -> None:
    """F of the motion (every column) and H of two stacked 5-DoF samples (pose, array pose,
    lever arm, axis; the clock offset to the constant-twist approximation) against central
    differences of the nominal propagation and of ``z - h``."""
    rng = np.random.default_rng(0)
    m0 = np.array([0.02, -0.03, 1.0]) / np.linalg.norm([0.02, -0.03, 1.0])
    core = S._SelfCalCore(SelfCalConfig(), np.array([1e-3, -2e-3, 5e-4]), m0)
    c = _state(rng, m0)
    fs = FilterState(lie.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.05,
                     np.eye(S.N_STATES), cal=c)
    phi = np.array([0.1, -0.2, 0.15])
    mo = Motion(lie.so3_exp(phi), np.array([1e-3, 2e-3, -1.5e-3]), phi, np.zeros(6),
                MotionKind.EVO)
    seen = {}
    real = S.kf_predict

    def spy(P, F, Q):
        seen["F"] = F
        return real(P, F, Q)

    monkeypatch.setattr(S, "kf_predict", spy)
    nominal = core.predict(fs, mo)
    F = seen["F"]
    eps = 1e-6
    Fn = np.zeros_like(F)
    for j in range(S.N_STATES):
        d = np.zeros(S.N_STATES)
        d[j] = eps
        up = core.predict(_perturbed(fs, d, m0), mo)
        dn = core.predict(_perturbed(fs, -d, m0), mo)
        Fn[:, j] = (_error(up, nominal) - _error(dn, nominal)) / (2 * eps)
    np.testing.assert_allclose(F, Fn, atol=1e-8)

    eng = S._SelfCalEngine(core, SelfCalConfig(), Calibration(p_BM_m=c.p_BM, m_B=m0), None)
    z_p = fs.p + fs.R @ c.p_BM + rng.normal(size=3) * 1e-3
    z_m = lie.so3_exp(rng.normal(size=3) * 0.05) @ fs.R @ c.m_B
    mags = [(0.987, z_p, z_m), (0.969, z_p + 1e-3, z_m)]

    def residual(state: FilterState, shift: float) -> np.ndarray:
        samples = eng._samples(mo, 1.0, 0.04, [(t - shift, a, b) for t, a, b in mags], None,
                               state)
        return core.linearize(state, samples)

    y0, H = residual(fs, 0.0)
    Hn = np.zeros_like(H)
    for j in range(S.N_STATES):
        d = np.zeros(S.N_STATES)
        d[j] = eps
        Hn[:, j] = -(residual(_perturbed(fs, d, m0), eps if j == 24 else 0.0)[0]
                     - residual(_perturbed(fs, -d, m0), -eps if j == 24 else 0.0)[0]) / (2 * eps)
    direct = [*range(6), *range(13, 24)]  # the hand-eye enters through the motion, not h
    np.testing.assert_allclose(H[:, direct], Hn[:, direct], atol=1e-7)
    np.testing.assert_allclose(H[:, 24], Hn[:, 24], rtol=0.1, atol=0.02)


# --- a hand-built recording ----------------------------------------------------------------------
CAMERA = "cam-hand"


def _hand_built(offset_s: float, *, seed: int = 0, n: int = 1000, rate: float = 25.0
                ) -> tuple[Recording, Calibration]:
    """A capsule circling at ~15 mm/s while it turns, EVO and 50 Hz magnetic samples with known
    white noise; the magnetic clock ``t_mag = offset + t_cam``. Returns the recording (gt, no
    truth) and its true calibration (clock excluded)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate

    def pose(tq: np.ndarray) -> tuple[np.ndarray, Rotation]:
        tq = np.asarray(tq)[:, None]
        p = np.array([0.0, 0.0, -0.07]) + 0.015 * np.c_[np.sin(tq), np.cos(0.8 * tq),
                                                           0.4 * np.sin(0.5 * tq)]
        rv = np.array([0.3, 0.2, 0.5]) * np.sin(np.array([0.4, 0.3, 0.35]) * tq)
        return p, Rotation.from_rotvec(rv)

    T_BC = Pose(np.array([5e-4, -3e-4, 2e-4]), Rotation.from_rotvec([0.03, -0.02, 0.01]))
    T_WS = Pose(np.array([1e-3, -2e-3, 1e-3]), Rotation.from_rotvec([0.01, 0.02, -0.01]))
    p_BM, m_B = np.array([3e-4, -2e-4, -0.012]), np.array([0.0, 0.0, 1.0])
    p, R = pose(t)
    T_WC = Pose(p, R) @ Pose(np.tile(T_BC.translation, (n, 1)),
                             Rotation.concatenate([T_BC.rotation] * n))
    T_VC = T_WC[0].inv() @ T_WC
    # EVO: white noise on each relative step
    inc = T_VC[:-1].inv() @ T_VC[1:]
    noisy = Pose(np.asarray(inc.translation) + rng.normal(scale=2e-5, size=(n - 1, 3)),
                 inc.rotation * Rotation.from_rotvec(rng.normal(scale=2e-4, size=(n - 1, 3))))
    Rs, ps = [np.eye(3)], [np.zeros(3)]
    for k in range(n - 1):
        ps.append(ps[-1] + Rs[-1] @ noisy.translation[k])
        Rs.append(Rs[-1] @ noisy.rotation[k].as_matrix())
    quat = Rotation.from_matrix(np.array(Rs)).as_quat()
    evo = Stream("evo", t, np.c_[np.array(ps), quat], np.ones(n, bool), frame="V", units="m",
                 rate_hz=rate, dof=6, columns=EVO_COLUMNS)
    t_cam = np.arange(-0.2, t[-1], 0.02)
    t_cam = t_cam[t_cam >= 0]
    pm, Rm = pose(t_cam)
    T_SW = T_WS.inv()
    pos = T_SW.apply(pm + Rm.apply(p_BM)) + rng.normal(scale=1e-3, size=(len(t_cam), 3))
    ax = T_SW.rotation.apply((Rm * Rotation.from_rotvec(
        rng.normal(scale=0.02, size=(len(t_cam), 3)))).apply(m_B))
    mag = Stream("mag", t_cam + offset_s, np.c_[pos, ax], np.ones(len(t_cam), bool), frame="S",
                 units="m", rate_hz=50.0, dof=5, columns=MAG_COLUMNS)
    gt = Trajectory(t, p, R.as_quat(), name="gt")
    rec = Recording("hand-built", {"evo": evo, "mag": mag}, gt,
                    RecordingMeta(camera=CAMERA, camera_rate_hz=rate, seed=seed))
    noise = NoiseModel(evo_trans_m=2e-5, evo_rot_rad=2e-4, mag_pos_m=1e-3, mag_axis_rad=0.02)
    calib = Calibration(T_WS=T_WS, T_BC={CAMERA: T_BC}, evo_scale={CAMERA: 1.0}, p_BM_m=p_BM,
                        m_B=m_B, estimate_unseen_clock=False, noise=noise)
    return rec, calib


@pytest.mark.parametrize("offset_s", [0.08, -0.05])
def test_clock_offset_state_recovers_a_known_offset(offset_s: float) -> None:
    """The spatial calibration clamped at the truth, the clock started at 0 with the default
    prior (76 ms): the offset state ends within 5 ms of the truth, inside 3 sigma, its
    sigma below a fifth of the prior; the trajectory beats the raw-clock filter.
    Measured: +80 ms -> +76.4 +- 2.1 ms, -50 ms -> -53.5 +- 2.1 ms (the same noise draws)."""
    rec, calib = _hand_built(offset_s)
    cfg = {**CLAMPED, **WHITE, "prior_offset_s": S.OFFSET_PRIOR_S}
    fuser = EKFSelfCal(cfg, reference=calib, noise=calib.noise)
    est = fuser.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
    h = est.info["selfcal"]
    got, sigma = float(h["offset_s"][-1]), float(h["sigma"][-1, 18])
    print(f"offset {1e3 * offset_s:+.1f} ms: estimated {1e3 * got:+.2f} +- {1e3 * sigma:.2f} ms")
    assert abs(got - offset_s) < 5e-3
    assert abs(got - offset_s) < 3 * sigma
    assert sigma < S.OFFSET_PRIOR_S / 5
    raw = EKF(calibration=calib).estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
    rmse = [float(np.sqrt(np.mean(np.sum((e.trajectory.positions_m - rec.gt.positions_m) ** 2,
                                         axis=1)))) for e in (est, raw)]
    assert rmse[0] < rmse[1]


# --- observability on the smoke preset's lab ------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_selfcal(smoke: Dataset) -> EKFSelfCal:
    return EKFSelfCal().fit(smoke.parts("paper", "train"))


def _lab_recording(smoke: Dataset, kind: str) -> Recording:
    """A recording of the smoke preset's lab (its array, capsule and camera 1) along a
    hand-made ground truth: ``static`` (held still) or ``translation`` (moving, never turning)."""
    from fusionlab.sim.presets import PRESETS
    from fusionlab.sim.simulate import draw_lab, simulate_recording
    from fusionlab.sim.trajectory import SmoothTrajectory

    cfg = PRESETS["smoke"].config
    ref = smoke["s1-cam1"]
    p0, R0 = ref.gt.positions_m.mean(axis=0), ref.gt.rotations[0]
    t = np.linspace(0.0, 24.5, 300)
    p = np.tile(p0, (len(t), 1))
    if kind == "translation":
        p = p + 0.012 * np.c_[np.sin(0.5 * t), np.cos(0.4 * t) - 1, 0.5 * np.sin(0.3 * t)]
    traj = SmoothTrajectory.from_samples(t, p, Rotation.concatenate([R0] * len(t)))
    return simulate_recording(cfg, draw_lab(cfg, 0), seed=0, stomach=0, camera=0, n_frames=600,
                              trajectory=traj)


def _run(fuser: EKFSelfCal, rec: Recording) -> dict:
    return fuser.estimate(rec.stripped(), initial_pose=rec.gt.poses[0]).info["selfcal"]


def _ratio(h: dict, block: str) -> np.ndarray:
    a, b = h["state_slices"][block]
    return h["sigma"][-1, a:b] / h["prior_sigma"][a:b]


def test_unexcited_states_stay_at_their_prior(smoke: Dataset, smoke_selfcal) -> None:
    """Held still, nothing excites the hand-eye, the scale or the clock offset: each ends at its
    prior, the estimate at the design value and the covariance at the prior's (within 5 %).
    Moving without turning excites the hand-eye rotation, the scale and the offset (their sigma
    below 0.75 of the prior: the calibration walk keeps them from falling further) but still
    not the hand-eye lever (it enters only through rotation)."""
    still = _run(smoke_selfcal, _lab_recording(smoke, "static"))
    for block in ("T_BC_rot", "T_BC_trans", "scale", "clock_offset"):
        r = _ratio(still, block)
        print(f"static {block}: sigma / prior {np.round(r, 3)}")
        assert np.all(r > 0.95), block
    assert np.degrees(np.linalg.norm(still["T_BC_rotvec"][-1])) < 0.3
    assert np.linalg.norm(still["T_BC_t"][-1]) < 0.05e-3
    assert abs(still["scale"][-1] - 1.0) < 0.005
    assert abs(still["offset_s"][-1]) < 0.005
    moving = _run(smoke_selfcal, _lab_recording(smoke, "translation"))
    for block in ("T_BC_rot", "scale", "clock_offset"):
        r = _ratio(moving, block)
        print(f"translation {block}: sigma / prior {np.round(r, 3)}")
        assert np.all(r < 0.75), block
    r = _ratio(moving, "T_BC_trans")
    print(f"translation T_BC_trans: sigma / prior {np.round(r, 3)}")
    assert np.all(r > 0.95)
    assert np.linalg.norm(moving["T_BC_t"][-1]) < 0.1e-3


def _errors(h: dict, truth) -> np.ndarray:
    """Per recorded frame: hand-eye rotation (deg), lever (mm), scale (%), array rotation
    (deg), translation (mm), lever arm (mm), axis (deg), clock offset (ms)."""
    R_bc = Rotation.from_rotvec(h["T_BC_rotvec"])
    R_ws = Rotation.from_rotvec(h["T_WS_rotvec"])
    return np.c_[np.degrees((truth.T_BC.rotation.inv() * R_bc).magnitude()),
                 1e3 * np.linalg.norm(h["T_BC_t"] - truth.T_BC.translation, axis=1),
                 100 * np.abs(h["scale"] / truth.evo_scale - 1),
                 np.degrees((truth.T_WS.rotation.inv() * R_ws).magnitude()),
                 1e3 * np.linalg.norm(h["T_WS_t"] - truth.T_WS.translation, axis=1),
                 1e3 * np.linalg.norm(h["p_BM"] - truth.p_BM_m, axis=1),
                 np.degrees(np.arccos(np.clip(h["m_B"] @ truth.m_B, -1, 1))),
                 1e3 * np.abs(h["offset_s"] - truth.clock_offset_s)]


def test_smoke_states_converge_on_exciting_motion(smoke: Dataset, smoke_selfcal) -> None:
    """The four smoke recordings, whole (600 frames), from the design values: pooled over them,
    every calibration state but the lever arm ends closer to the simulator's truth than it
    started and with its sigma below 0.9 of the prior (the calibration walk keeps the sigmas
    from falling further); the lever arm (0.7 mm from the design here, inside its 0.8 mm prior)
    stays within 3 of its final sigma.

    Measured, rms over the recordings, start -> end: hand-eye 6.2 -> 3.4 deg, 1.5 -> 1.1 mm,
    scale 5.4 -> 2.2 %, array 3.9 -> 3.1 deg, 3.8 -> 2.4 mm, axis 3.6 -> 1.3 deg, offset 77 ->
    59 ms; lever arm 0.67 -> 0.97 mm."""
    start, end, ratio, lever_sigma = [], [], [], []
    for rec in smoke.recordings.values():
        h = _run(smoke_selfcal, rec)
        e = _errors(h, rec.truth)
        start.append(e[0])
        end.append(e[-1])
        ratio.append(h["sigma"][-1] / h["prior_sigma"])
        a, b = h["state_slices"]["p_BM"]
        lever_sigma.append(1e3 * float(np.linalg.norm(h["sigma"][-1, a:b])))
    s0, s1 = (np.sqrt(np.mean(np.square(x), axis=0)) for x in (start, end))
    names = ["T_BC rot", "T_BC trans", "scale", "T_WS rot", "T_WS trans", "p_BM", "m_B",
             "offset"]
    for n, a, b in zip(names, s0, s1, strict=True):
        print(f"{n}: {a:.2f} -> {b:.2f}")
    for k in (0, 1, 2, 3, 4, 6, 7):
        assert s1[k] < s0[k], names[k]
    mean_ratio = np.mean(ratio, axis=0)
    for block in ("T_BC_rot", "T_BC_trans", "scale", "T_WS_rot", "T_WS_trans", "m_B",
                  "clock_offset"):
        a, b = h["state_slices"][block]
        assert np.all(mean_ratio[a:b] < 0.9), block
    assert s1[5] < 3 * float(np.sqrt(np.mean(np.square(lever_sigma))))


# --- consistency ----------------------------------------------------------------------------------
def _true_error(fs: FilterState, rec: Recording, t: float) -> np.ndarray:
    """The true error state of a filter state (reference: the design values, raw clock)."""
    tr, c, gt = rec.truth, fs.cal, rec.gt
    i = int(np.searchsorted(gt.t, t))
    e = np.zeros(S.N_STATES)
    e[:3] = lie.so3_log(fs.R.T @ gt.rotations[i].as_matrix())
    e[3:6] = gt.positions_m[i] - fs.p
    e[6:9] = lie.so3_log(c.R_X.T @ tr.T_BC.rotation.as_matrix())
    e[9:12] = tr.T_BC.translation - c.t_X
    e[12] = 1.0 / tr.evo_scale - c.f
    e[13:16] = lie.so3_log(c.W.T @ tr.T_WS.rotation.as_matrix())
    e[16:19] = tr.T_WS.translation - c.w
    e[19:22] = tr.p_BM_m - c.p_BM
    m0 = np.array([0.0, 0.0, 1.0])
    e[22:24] = lie.tangent_basis(m0) @ tr.m_B / (m0 @ tr.m_B) - c.u_m
    e[24] = tr.clock_offset_s + tr.clock_drift * t - c.offset
    return e


def _nees(smoke: Dataset, method: EKFSelfCal) -> tuple[float, dict[str, list[float]]]:
    """Mean NEES of the 25-D state at every frame of the smoke recordings, and per block / dim."""
    total, blocks = [], {k: [] for k in S.STATE_SLICES}
    for rec in smoke.recordings.values():
        test = rec.stripped()
        stream = method.stream(initial_pose=rec.gt.poses[0], recording=test)
        for m in replay(test, ClockModel(0.2).mag_to_cam):
            if stream.push(m) is None:
                continue
            fs = stream.state
            e = _true_error(fs, rec, m.t)
            total.append(float(e @ np.linalg.solve(fs.P, e)))
            for k, s in S.STATE_SLICES.items():
                blocks[k].append(float(e[s] @ np.linalg.solve(fs.P[s, s], e[s]))
                                 / (s.stop - s.start))
    return float(np.mean(total)), blocks


def test_nees_of_the_augmented_state_on_smoke(smoke: Dataset, smoke_selfcal) -> None:
    """Mean NEES of the whole 25-D error state (pose and calibration) at every frame of the four
    smoke recordings. With the calibration walk on (``calibration_walk_per_s`` 0.01) the
    covariance is honest: the mean inside the chi-square 95 % band of one 25-D sample ([13.1,
    40.6]; the frames' errors are strongly correlated in time, so the band of a mean over them
    would be too narrow a test), each block within 0.2-2.5 times its dimension. The default
    (no walk: the validation search's choice, more accurate) is more confident, its NEES above
    the walking filter's. Measured: walk 24.6, per block 0.47 (lever arm) to 1.85 (array
    rotation) times its dimension; default 39.1, at the band's top (docs/conventions.md,
    "Self-calibration")."""
    from scipy.stats import chi2

    walking = EKFSelfCal({"calibration_walk_per_s": 0.01}).fit(smoke.parts("paper", "train"))
    mean, blocks = _nees(smoke, walking)
    default, _ = _nees(smoke, smoke_selfcal)
    print(f"mean NEES {mean:.1f} (dim {S.N_STATES}), default {default:.1f}; per block / dim: "
          + ", ".join(f"{k} {np.mean(v):.2f}" for k, v in blocks.items()))
    assert chi2.ppf(0.025, S.N_STATES) <= mean <= chi2.ppf(0.975, S.N_STATES)
    for k, v in blocks.items():
        assert 0.2 <= np.mean(v) <= 2.5, k
    assert default > mean


# --- streaming, fitting, the smoke split ----------------------------------------------------------
def test_streaming_equals_batch(smoke: Dataset, smoke_selfcal) -> None:
    """Pushed sample by sample (each magnetic sample arriving before its estimated time), the
    stream gives the batch trajectory; its calibration is the batch's final one."""
    rec = _faulty(smoke["s2-cam1"].slice_frames(0, 300))
    T0, test = rec.gt.poses[0], rec.stripped()
    batch = smoke_selfcal.estimate(test, initial_pose=T0)
    stream = smoke_selfcal.stream(initial_pose=T0, recording=test)
    poses = [p for m in replay(test, ClockModel(0.2).mag_to_cam)
             if (p := stream.push(m)) is not None]
    assert len(poses) == len(rec)
    p = np.array([x.translation for x in poses])
    np.testing.assert_allclose(p, batch.trajectory.positions_m, rtol=0, atol=1e-9)
    q = Rotation.concatenate([x.rotation for x in poses])
    assert (q.inv() * batch.trajectory.rotations).magnitude().max() < 1e-9
    cal = stream.calibration
    h = batch.info["selfcal"]
    assert cal.clocks["_"].offset_s == pytest.approx(float(h["offset_s"][-1]), abs=1e-12)
    assert cal.scale(rec.meta.camera) == pytest.approx(float(h["scale"][-1]), rel=1e-12)


def test_noise_levels_come_from_the_streams_alone(smoke: Dataset) -> None:
    """``fit`` hands the training recordings' streams, stripped, to ``noise_from_streams``,
    which refuses ground truth; the levels do not change when the ground truth does."""
    train = smoke.parts("paper", "train")
    with pytest.raises(CalibrationError):
        noise_from_streams(train)
    a = EKFSelfCal().fit(train).noise
    shifted = [dataclasses.replace(r, gt=Trajectory(r.gt.t, r.gt.positions_m + 1.0,
                                                    r.gt.quats_xyzw)) for r in train]
    b = EKFSelfCal().fit(shifted).noise
    assert a == b
    # the stream-only EVO level is the truth-fitted one's (roughness of white increments)
    print(a)
    assert 1e-6 < a.evo_trans_m < 1e-4 and 1e-5 < a.evo_rot_rad < 1e-2
    assert 3e-4 < a.mag_pos_m < 5e-3 and math.radians(0.5) < a.mag_axis_rad < math.radians(10)


def test_smoke_selfcal_far_below_uncalibrated(smoke: Dataset, smoke_selfcal) -> None:
    """Translational RMSE pooled over the smoke test parts: far below the uncalibrated ekf's.
    Measured: selfcal 1.21 mm, ekf-uncalibrated 5.06 mm, ekf (calibrated on ground truth)
    0.67 mm (8 s test parts: the calibration has little time to converge)."""
    uncal = make_method("ekf-uncalibrated").fit([])
    errs = {"selfcal": [], "uncal": []}
    for rec in smoke.parts("paper", "test"):
        for k, m in (("selfcal", smoke_selfcal), ("uncal", uncal)):
            e = m.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
            assert e.valid.all()
            errs[k].append(np.linalg.norm(e.trajectory.positions_m - rec.gt.positions_m, axis=1))
    sc, un = (float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for v in errs.values())
    print(f"selfcal {1e3 * sc:.2f} mm, uncalibrated {1e3 * un:.2f} mm")
    assert sc < 0.5 * un


# --- the report -----------------------------------------------------------------------------------
def test_compare_reports_the_self_calibration(smoke: Dataset, tmp_path) -> None:
    """A comparison with ``ekf-selfcal`` carries its final calibration errors per test
    recording (rms and worst over them, the design values' beside them) in ``results.json``,
    the table in ``report.md`` and the convergence figure; without a self-calibrating method
    neither the table nor the figure appears."""
    import json

    from evaluation.calibration_check import SELFCAL_ERRORS, selfcal_errors
    from evaluation.harness import compare
    from evaluation.report import write_report

    result = compare(smoke, ["ekf", "ekf-selfcal"], "paper", workers=1)
    write_report(result, tmp_path / "r")
    d = json.loads((tmp_path / "r" / "results.json").read_text())
    chk = next(m for m in d["methods"] if m["name"] == "ekf-selfcal")["calibration_check"]
    assert chk["self_calibrated"] and chk["n_recordings"] == 4
    assert set(chk["rms"]) == set(SELFCAL_ERRORS) == set(chk["design_rms"])
    est = result.method("ekf-selfcal").estimates["s1-cam1"]
    final = {k: float(v[-1]) for k, v in
             selfcal_errors(est.info["selfcal"], smoke["s1-cam1"].truth).items()}
    assert chk["recordings"]["s1-cam1"] == pytest.approx(final)
    # the design values' errors are those of the uncalibrated mode: identity hand-eye etc.
    tr = smoke["s1-cam1"].truth
    assert chk["design_worst"]["T_WS_rot_deg"] == pytest.approx(
        float(np.degrees(tr.T_WS.rotation.magnitude())))
    text = (tmp_path / "r" / "report.md").read_text()
    assert "Self-calibrated, no calibration step and no ground truth" in text
    assert (tmp_path / "r" / "selfcal_convergence.png").stat().st_size > 10_000
    assert next(m for m in d["methods"] if m["name"] == "ekf")["calibration_check"]["worst"]
    plain = compare(smoke, ["ekf"], "paper", workers=1)
    write_report(plain, tmp_path / "p")
    assert not (tmp_path / "p" / "selfcal_convergence.png").exists()
    assert "Self-calibrated" not in (tmp_path / "p" / "report.md").read_text()


def test_bench_times_the_self_calibrating_filter_against_the_plain_one() -> None:
    """``fusionlab bench``'s filters rows: ``ekf-selfcal`` in frames/s, its reference the plain
    EKF's frames/s of the same run and the ratio how many times slower it is."""
    from evaluation.bench.filters import bench_rows

    rows = {r.figure.split(" on ")[0]: r for r in bench_rows(quick=True)}
    sc, ekf = rows["ekf-selfcal"], rows["ekf"]
    assert sc.unit == "frames/s" and sc.value > 0 and sc.reference == "ekf, this run"
    assert sc.reference_value == pytest.approx(ekf.value)
    assert sc.ratio == pytest.approx(ekf.value / sc.value)
    assert sc.aim == ">= 1 000 frames/s"
