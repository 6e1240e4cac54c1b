"""``ekf-tight`` (baselines/tight/filter.py): the raw update against the loose one where the raw
model reduces to the 5-DoF solution, streaming against batch, sensor faults, and its accuracy
on the smoke preset."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from baselines._filterpy_adapter import kf_update
from baselines.calibration.streams import _GtInterp
from baselines.calibration.types import Calibration
from baselines.common import GuardConfig
from baselines.filters import EKF
from baselines.filters.cores import FilterState, _EkfCore
from baselines.measurement import MagSample
from baselines.tight import (
    ArrayCalibration,
    ArrayFitConfig,
    EKFTight,
    HallModel,
    RingModel,
    field_along,
    tight_measurements,
)
from baselines.tight.filter import HallSample, TightConfig, _TightCore
from evaluation import faults as F
from fusionlab.geometry import Pose
from fusionlab.lie import so3_exp, tangent_basis
from fusionlab.registry import TIGHT_GROUP, make_method, method_names, resolve
from fusionlab.sim.magnetics import DEFAULT_MAGNETIC_PARAMS, nominal_sensor_positions, ring_moment
from fusionlab.types import Dataset, Recording

GRID = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
SIGMA = 1e-6


# --- the case where the raw model reduces to the 5-DoF output ---------------------------------
# An ideal array (the design grid at the true array pose, unit gains, axes along z_S, no
# offsets, no nuisance), the pure dipole the solver assumes, white noise sigma per reading, and
# readings without noise, so that the 5-DoF solution is exactly the magnet's pose. Then the
# readings say, to first order, what the solution with its Fisher covariance says: with
# J = d readings / d (p_W, tangent coordinates of the axis) at the solution,
# |z - h(x)|^2 / sigma^2 = (theta(x) - theta_hat)^T (J^T J / sigma^2) (theta(x) - theta_hat) +
# O(|theta - theta_hat|^3), and the chart of the loose update is the tangent coordinates at the
# measured axis. So the tight update equals the loose update whose noise is sigma^2 (J^T J)^-1
# (plus the same extra compensation variance), exactly at the solution and to second order in
# the prior's error elsewhere.
def _ideal(T_WS: Pose, p_BM: np.ndarray, m_B: np.ndarray) -> ArrayCalibration:
    k = len(GRID)
    return ArrayCalibration.from_array(T_WS, GRID, np.tile([0.0, 0.0, 1.0], (k, 1)), np.ones(k),
                                       np.zeros(k), SIGMA, p_BM_m=p_BM, m_B=m_B,
                                       magnet=RingModel(ring_moment(DEFAULT_MAGNETIC_PARAMS), 0.0))


class _FisherCore(_EkfCore):
    """The loose EKF's core with each sample's noise the solver's Fisher covariance
    ``sigma^2 (J^T J)^-1`` at the solution, plus its extra compensation variance."""

    def __init__(self, cfg, array: ArrayCalibration) -> None:
        super().__init__(cfg)
        self.array = array

    def propose(self, fs, samples, r):
        y, H = self.model.linearize(fs.R, fs.p, samples)
        ys, Hs = [], []
        for j, s in enumerate(samples):
            B = tangent_basis(s.z_m)
            _, der = field_along(s.z_p[None], s.z_m[None], self.array.positions_W,
                                 self.array.vectors_W, self.array.magnet,
                                 (B[0][None], B[1][None]))
            J = der[0].T  # (K, 5): d/dp_W, d/d along the chart's basis
            C = SIGMA ** 2 * np.linalg.inv(J.T @ J)
            C += np.diag([s.extra_var[0]] * 3 + [s.extra_var[1]] * 2)
            L = np.linalg.cholesky(C)
            ys.append(np.linalg.solve(L, y[5 * j:5 * j + 5]))
            Hs.append(np.linalg.solve(L, H[5 * j:5 * j + 5]))
        return kf_update(fs.P, np.concatenate(ys), np.vstack(Hs), np.ones(5 * len(samples)))


def _with_ideal_readings(rec: Recording, array: ArrayCalibration) -> Recording:
    """``rec`` with noise-free readings of the ideal array at the true magnet poses, and the
    5-DoF stream that exactly (the solution of noise-free readings is the pose)."""
    tr = rec.truth
    assert tr is not None
    t_mag = np.asarray(rec.mag.t)
    t_cam = (t_mag - tr.clock_offset_s) / (1.0 + tr.clock_drift)
    gt = _GtInterp(rec)
    P, rot = gt(t_cam)
    R = rot.as_matrix()
    n = len(t_mag)
    p_W = P + R @ tr.p_BM_m
    m_W = R @ tr.m_B
    z = HallModel(array).predict(R, P, np.tile(tr.p_BM_m, (n, 1)), np.tile(tr.m_B, (n, 1)))
    R_SW = tr.T_WS.rotation.inv()
    p_S = R_SW.apply(p_W - np.asarray(tr.T_WS.translation))
    m_S = R_SW.apply(m_W)
    inside = (t_cam > gt.t0) & (t_cam < gt.t1)
    mag = rec.mag.with_(values=np.c_[p_S, m_S / np.linalg.norm(m_S, axis=1, keepdims=True)],
                        valid=inside)
    hall = rec.streams["hall"].with_(values=z, valid=inside)
    return dataclasses.replace(rec, streams={**rec.streams, "mag": mag, "hall": hall})


@pytest.fixture(scope="module")
def ideal_case(smoke: Dataset) -> tuple[Recording, Calibration, ArrayCalibration]:
    rec = smoke[smoke.parts("paper", "test")[0].name].slice_frames(0, 300)
    calib = Calibration.from_truth([rec])
    tr = rec.truth
    array = _ideal(tr.T_WS, tr.p_BM_m, tr.m_B)
    return _with_ideal_readings(rec, array), calib, array


#: the model that reduces to the 5-DoF solution: the pure dipole, white noise, no background
#: states (a uniform field's unknown is not in the solver's model)
_DIPOLE_WHITE = {"octupole": False, "hall_noise_scale": 1.0, "background_unknown": False}


def test_one_update_equals_the_loose_update_with_the_solvers_information(ideal_case) -> None:
    rec, calib, array = ideal_case
    tr = rec.truth
    cfg = TightConfig.from_any(_DIPOLE_WHITE)
    tight = _TightCore(cfg, HallModel(array))
    loose = _FisherCore(cfg, array)
    pose = rec.gt.poses[50]
    R0, p0 = pose.rotation.as_matrix(), np.asarray(pose.translation)
    z = HallModel(array).predict(R0, p0, tr.p_BM_m[None], tr.m_B[None])[0]
    z_p, z_m = p0 + R0 @ tr.p_BM_m, R0 @ tr.m_B
    P = np.diag([np.deg2rad(0.5) ** 2] * 3 + [(0.5e-3) ** 2] * 3)
    hs = HallSample(z_p, z_m, tr.p_BM_m, tr.m_B, (0.0, 0.0), z)
    ms = MagSample(z_p, z_m, tr.p_BM_m, tr.m_B)

    def both(dx: np.ndarray):
        fs = FilterState(R0 @ so3_exp(dx[:3]), p0 + dx[3:], P)
        return tight.propose(fs, (hs,), np.zeros(0)), loose.propose(fs, (ms,), np.zeros(5))

    # at the solution: the same posterior covariance, no correction
    a, b = both(np.zeros(6))
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-22)
    assert np.abs(a.dx).max() < 1e-12 and np.abs(b.dx).max() < 1e-12
    # away from it: the corrections agree to second order in the prior's error
    rng = np.random.default_rng(0)
    d = rng.normal(size=6) * np.r_[[np.deg2rad(0.3)] * 3, [0.3e-3] * 3]
    gaps = []
    for scale in (1.0, 0.1):
        a, b = both(scale * d)
        np.testing.assert_allclose(a.dx, b.dx, rtol=0, atol=0.05 * scale * np.abs(d).max())
        gaps.append(float(np.abs(a.dx - b.dx).max()))
    assert gaps[1] < gaps[0] / 30  # quadratic: 100x for a 10x smaller error (measured 100x)


def test_the_tight_filter_equals_the_loose_one_where_the_model_reduces(ideal_case) -> None:
    """The whole recording (EVO motion, compensation, gating, joint updates, losses) with noise-free
    ideal readings: ``ekf-tight`` on the readings and the loose EKF on the 5-DoF solution with
    the solver's Fisher covariance give the same trajectory; the plain ``ekf`` (fixed noise) does
    not."""
    rec, calib, array = ideal_case
    t0 = rec.gt.poses[0]
    test = rec.stripped()
    tight = EKFTight(_DIPOLE_WHITE, calibration=calib, array=array).estimate(test,
                                                                             initial_pose=t0)

    class FisherEKF(EKF):
        def _engine(self, initial_pose, camera=""):
            eng = super()._engine(initial_pose, camera)
            eng.core = _FisherCore(self.config, array)
            return eng

    fisher = FisherEKF(calibration=calib).estimate(test, initial_pose=t0)
    plain = EKF(calibration=calib).estimate(test, initial_pose=t0)
    v = tight.valid & fisher.valid
    assert v.mean() > 0.95
    gap = np.abs(tight.trajectory.positions_m - fisher.trajectory.positions_m)[v].max()
    gap_plain = np.abs(tight.trajectory.positions_m - plain.trajectory.positions_m)[v].max()
    assert gap < 1e-7  # 0.1 um (measured 9 nm): second-order differences only
    assert gap_plain > 100 * gap  # measured 54 um
    err = np.linalg.norm(tight.trajectory.positions_m - rec.gt.positions_m, axis=1)[v]
    assert err.max() < 1e-4  # exact readings: the filter sits on the truth


# --- streaming, faults, accuracy -----------------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_tight(smoke: Dataset) -> EKFTight:
    cfg = {"array_fit": ArrayFitConfig(max_samples=1500, rounds=2).to_dict()}
    return EKFTight(cfg).fit(smoke.parts("paper", "train"))


def _rmse(est, rec: Recording) -> float:
    e = est.trajectory.positions_m - rec.gt.positions_m
    return float(np.sqrt(np.mean(np.sum(e[est.valid] ** 2, axis=1))))


@pytest.mark.parametrize("case", ["clean", "dropout"])
def test_streaming_equals_batch(smoke: Dataset, smoke_tight: EKFTight, case: str) -> None:
    """The stream gives the batch's poses, EVO's drift states and (with a 0.3 s dropout) the
    readings' clock test included."""
    part = smoke.parts("paper", "test")[1]
    if case == "dropout":
        mid = float(part.mag.t[len(part.mag.t) // 2])
        part = _dropped(part, mid, mid + 0.3)
    rec = part.stripped()
    t0 = part.gt.poses[0]
    batch = smoke_tight.estimate(rec, initial_pose=t0)
    assert batch.info["evo_drift"] is not None
    assert batch.info["clock_tests"] == (1 if case == "dropout" else 0)
    stream = smoke_tight.stream(initial_pose=t0, recording=rec)
    clock = stream.clock
    poses = []
    for m in tight_measurements(rec, clock):
        out = stream.push(m)
        if m.stream == "evo" and out is not None:
            poses.append(np.asarray(out.translation))
    np.testing.assert_allclose(np.array(poses), batch.trajectory.positions_m[batch.valid],
                               rtol=0, atol=1e-9)


def _with_background(rec: Recording, vectors_W: np.ndarray, b_W: np.ndarray) -> Recording:
    """``rec`` with a uniform field ``b_W`` (T) added to every reading, as each sensor reads it
    (``v_k . b``: the lab's ambient drift since the array was zeroed)."""
    hall = rec.streams["hall"]
    z = np.array(hall.values) + vectors_W @ b_W
    return dataclasses.replace(rec, streams={**rec.streams, "hall": hall.with_(values=z)})


def test_the_background_field_is_projected_not_averaged(smoke: Dataset, smoke_tight: EKFTight
                                                         ) -> None:
    """A recording's uniform background is unknown and constant over it: as white noise of its
    size it would be a bias on every sample (docs/conventions.md, "Tightly coupled fusion").
    The fit adds its three patterns to the nuisance; a filter with them keeps its error under a
    background four times the simulator's drift, one without them does not."""
    array = smoke_tight.array
    q = array.report["rounds"][-1]["n_coil_nuisance"]
    U = array.nuisance
    assert U.shape[1] == q + 3
    # the last three columns span the uniform field's patterns
    B = np.linalg.qr(array.vectors_W)[0]
    assert np.linalg.svd(U[:, q:].T @ B, compute_uv=False).min() > 0.999
    # the projection (the background not a state: the filter before session 18, the graph's
    # start screen) against no projection
    cfg = dataclasses.replace(smoke_tight.config, background_unknown=False)
    projected = EKFTight(cfg, calibration=smoke_tight.calibration, array=array,
                         evo_noise=smoke_tight.evo_noise, evo_drift=smoke_tight.evo_drift)
    without = EKFTight(cfg, calibration=smoke_tight.calibration,
                       array=array.with_(nuisance=U[:, :q], nuisance_cov=array.nuisance_cov[:q, :q],
                                         n_background=0), evo_noise=smoke_tight.evo_noise)
    b = np.array([2.0, -2.0, 2.0]) * 1e-6
    clean, with_bg, without_bg = [], [], []
    for part in smoke.parts("paper", "test"):
        t0 = part.gt.poses[0]
        bg = _with_background(part, array.vectors_W, b)
        clean.append(_rmse(projected.estimate(part.stripped(), initial_pose=t0), part))
        with_bg.append(_rmse(projected.estimate(bg.stripped(), initial_pose=t0), part))
        without_bg.append(_rmse(without.estimate(bg.stripped(), initial_pose=t0), part))
    clean_m, with_m, without_m = (float(np.mean(x)) for x in (clean, with_bg, without_bg))
    # measured 0.158 against 0.142 mm, 1.12x, with EVO's per-step noise (session 16: the
    # filter leans on the readings more while moving, and 2 uT is twice the patterns' prior
    # sd); 0.239 against 0.222, 1.08x, with the pooled sigma; 1.199 mm without the patterns
    assert with_m < 1.2 * clean_m
    assert without_m > 2.0 * with_m


def test_the_background_as_states_is_estimated_and_a_negligible_one_changes_nothing(
        smoke: Dataset, smoke_tight: EKFTight, ideal_case) -> None:
    """``background_unknown``: the uniform field as three filter states. A constant field added
    to every reading moves their final estimate by that field and the error little; with a
    negligible prior, on an array without background patterns, the states carry nothing and
    the filter is the one without them."""
    assert smoke_tight.config.background_unknown  # the shipped default
    states = smoke_tight
    b = np.array([2.0, -2.0, 2.0]) * 1e-6
    moved, ratios = [], []
    for part in smoke.parts("paper", "test")[:2]:
        t0 = part.gt.poses[0]
        clean = states.estimate(part.stripped(), initial_pose=t0)
        bg = states.estimate(_with_background(part, smoke_tight.array.vectors_W, b).stripped(),
                             initial_pose=t0)
        moved.append(np.subtract(bg.info["background_T"], clean.info["background_T"]))
        ratios.append(_rmse(bg, part) / _rmse(clean, part))
    # measured: the estimate moved by b to 0.05 uT, the error 1.00-1.01x
    np.testing.assert_allclose(moved, [b, b], rtol=0, atol=0.3e-6)
    assert max(ratios) < 1.1
    rec, calib, array = ideal_case
    assert array.n_background == 0 and array.shared_nuisance is None
    t0 = rec.gt.poses[0]
    plain = EKFTight(_DIPOLE_WHITE, calibration=calib, array=array)
    none = EKFTight({**_DIPOLE_WHITE, "background_unknown": True, "background_sd_T": 1e-15},
                    calibration=calib, array=array)
    a = none.estimate(rec.stripped(), initial_pose=t0)
    c = plain.estimate(rec.stripped(), initial_pose=t0)
    assert c.info["background_T"] is None and np.abs(a.info["background_T"]).max() < 1e-12
    np.testing.assert_array_equal(a.valid, c.valid)
    np.testing.assert_allclose(a.trajectory.positions_m, c.trajectory.positions_m, atol=1e-9)


def _hall_faults(rec: Recording, rng: np.random.Generator) -> Recording:
    """Sensor faults of the readings: 3 dead sensors (stuck at 0 T), 2 stuck at a rail (+30 mT),
    spikes of 200 uT on 5 % of the readings of 4 others, a 1 s run of samples saturated
    everywhere, and 10 % of the rows flagged invalid holding NaN."""
    hall = rec.streams["hall"]
    z = np.array(hall.values)
    valid = hall.valid.copy()
    k = z.shape[1]
    ids = rng.choice(k, 9, replace=False)
    z[:, ids[:3]] = 0.0
    z[:, ids[3:5]] = 0.03
    spikes = rng.random((len(z), 4)) < 0.05
    z[:, ids[5:9]] += np.where(spikes, 2e-4, 0.0)
    t = np.asarray(hall.t)
    burst = (t > t[len(t) // 2]) & (t < t[len(t) // 2] + 1.0)
    z[burst] = 0.05
    bad = rng.random(len(z)) < 0.10
    z[bad] = np.nan
    valid &= ~bad
    return dataclasses.replace(rec, streams={**rec.streams, "hall": hall.with_(values=z,
                                                                              valid=valid)})


@pytest.mark.parametrize("fault", ["hall"] + [n for n, f in F.FAULTS.items()
                                             if f.inject is not None])
def test_sensor_faults_never_yield_nan(smoke: Dataset, smoke_tight: EKFTight, fault: str
                                       ) -> None:
    part = smoke.parts("paper", "test")[0]
    rng = np.random.default_rng(7)
    if fault == "hall":
        bad = _hall_faults(part, rng)
    else:
        bad = F.FAULTS[fault].inject(part, rng).recording
    t0 = part.gt.poses[0]
    est = smoke_tight.estimate(bad.stripped(), initial_pose=t0)
    traj = est.trajectory
    assert np.isfinite(traj.positions_m[est.valid]).all()
    assert np.isfinite(traj.quats_xyzw[est.valid]).all()
    assert est.valid.mean() > 0.8
    clean = _rmse(smoke_tight.estimate(part.stripped(), initial_pose=t0), part)
    assert _rmse(est, part) < 2.0 * clean + 1.5e-3
    if fault == "hall":  # the screen dropped the bad sensors, the rest carried the filter
        assert est.info["hall_sensors_dropped"] > 0
        assert _rmse(est, part) < 1.5 * clean + 0.2e-3
    # the streaming form: NaN readings in valid measurements are skipped, never raised
    stream = smoke_tight.stream(initial_pose=t0, recording=bad.stripped())
    from fusionlab.fuser import Measurement

    for m in tight_measurements(bad.stripped(), stream.clock)[:400]:
        if m.stream == "hall" and m.valid is False:
            m = Measurement("hall", m.t, m.values, True)  # NaN flagged valid: corrupt
        out = stream.push(m)
        if out is not None:
            assert np.isfinite(np.asarray(out.translation)).all()


def test_smoke_accuracy_and_registry(smoke: Dataset, smoke_tight: EKFTight) -> None:
    loose = EKF().fit(smoke.parts("paper", "train"))
    e_t, e_l = [], []
    for part in smoke.parts("paper", "test"):
        t0 = part.gt.poses[0]
        e_t.append(_rmse(smoke_tight.estimate(part.stripped(), initial_pose=t0), part))
        e_l.append(_rmse(loose.estimate(part.stripped(), initial_pose=t0), part))
    rms_t, rms_l = math.sqrt(np.mean(np.square(e_t))), math.sqrt(np.mean(np.square(e_l)))
    assert rms_t < 0.6e-3  # regression threshold
    assert rms_t < 0.6 * rms_l
    # the registry: opt-in, both modes, the raw readings declared
    default = method_names(default_only=True)
    assert "ekf-tight" not in default and "graph-batch-tight" not in default
    assert {"ekf-tight", "ekf-tight-uncalibrated", "graph-batch-tight",
            "graph-batch-tight-uncalibrated"} <= set(method_names())
    spec, cal = resolve("ekf-tight-uncalibrated")
    assert spec.group == TIGHT_GROUP and not cal
    unc = make_method("ekf-tight-uncalibrated")
    assert unc.raw_streams == ("hall",) and not unc.calibrated and unc.array is not None
    assert not unc.array.calibrated


def test_a_recording_without_readings_is_refused(smoke: Dataset, smoke_tight: EKFTight) -> None:
    from fusionlab.errors import MethodError

    part = smoke.parts("paper", "test")[0].stripped()
    bare = dataclasses.replace(part, streams={k: v for k, v in part.streams.items()
                                              if k != "hall"})
    with pytest.raises(MethodError, match="hall"):
        smoke_tight.estimate(bare, initial_pose=smoke.parts("paper", "test")[0].gt.poses[0])


# --- EVO's process noise per step ----------------------------------------------------------------
def test_the_step_noise_is_a_frames_variance_per_frame_spanned() -> None:
    """An increment's variances: ``(floor + frac |step|)^2`` per axis for one frame, the
    rotation's and translation's scaled apart; over ``k`` frames ``k`` times a frame's at the
    mean step (a constant sigma gives the pooled ``q k``); an unknown camera's is the pooled."""
    from baselines.calibration.evo_steps import EvoStepNoise, StepNoise
    from baselines.tight.filter import _step_noise

    noise = EvoStepNoise({"cam1": StepNoise(1e-4, 0.02)}, {"cam1": StepNoise(5e-6, 0.05)},
                         (StepNoise(2e-4, 0.0), StepNoise(1e-5, 0.0)))
    q = _step_noise(noise, "cam1", 1.0, 2.0)
    phi, dp = np.array([0.0, 0.03, 0.04]), np.array([3e-4, 0.0, 4e-4])  # 0.05 rad, 0.5 mm
    one = q(phi, dp, 1)
    np.testing.assert_allclose(one[:3], (1e-4 + 0.02 * 0.05) ** 2, rtol=1e-12)
    np.testing.assert_allclose(one[3:], (2.0 * (5e-6 + 0.05 * 5e-4)) ** 2, rtol=1e-12)
    three = q(3 * phi, 3 * dp, 3)  # three such frames
    np.testing.assert_allclose(three, 3 * one, rtol=1e-12)
    pooled = _step_noise(noise, "cam9", 1.0, 1.0)(phi, dp, 4)
    np.testing.assert_allclose(pooled, 4 * np.array([4e-8] * 3 + [1e-10] * 3), rtol=1e-12)


def test_evos_step_noise_makes_the_filter_better(smoke: Dataset, smoke_tight: EKFTight) -> None:
    """Fitted on the training part, EVO's per-step noise (the translation's times
    ``evo_step_scale``) in place of the pooled sigma: on the smoke test parts 0.137 against
    0.222 mm (measured, with EVO's drift states; 0.142 without them); the fit is in the
    info, and a calibration injected without it keeps the pooled sigma."""
    assert smoke_tight.evo_noise is not None
    pooled = EKFTight(dataclasses.replace(smoke_tight.config, evo_step_noise=False),
                      calibration=smoke_tight.calibration, array=smoke_tight.array)
    bare = EKFTight(smoke_tight.config, calibration=smoke_tight.calibration,
                    array=smoke_tight.array)
    step, flat, injected = [], [], []
    for part in smoke.parts("paper", "test"):
        t0 = part.gt.poses[0]
        est = smoke_tight.estimate(part.stripped(), initial_pose=t0)
        assert est.info["evo_step_noise"] is not None
        step.append(_rmse(est, part))
        flat.append(_rmse(pooled.estimate(part.stripped(), initial_pose=t0), part))
        b = bare.estimate(part.stripped(), initial_pose=t0)
        assert b.info["evo_step_noise"] is None
        injected.append(_rmse(b, part))
    assert np.mean(step) < 0.8 * np.mean(flat)
    np.testing.assert_allclose(injected, flat, rtol=1e-12)


# --- EVO's drift as filter states ---------------------------------------------------------------
def test_the_drift_predict_is_the_linearized_motion() -> None:
    """With EVO's drift (``beta``, 3 states after the pose), an EVO increment moves the body by
    its translation less ``l beta``: the predicted nominal moves by the transition ``F``'s
    columns for a small error injected in each state (rotation, position, drift), the drift's
    exactly (it enters linearly), and a velocity-model motion leaves the drift alone."""
    from baselines.calibration.evo_steps import DriftWalk
    from baselines.filters.motion import Motion, MotionKind

    walk, depth = DriftWalk(3e-3, 2e-3), 0.03
    core = _TightCore(TightConfig(), HallModel(_ideal(Pose.identity(), np.zeros(3),
                                                      np.array([0.0, 0.0, 1.0])), 1.0),
                      (walk, depth))
    rng = np.random.default_rng(7)
    R0 = so3_exp(rng.normal(size=3))
    P0 = np.diag(rng.uniform(1e-8, 1e-6, 9))
    fs = FilterState(R0, rng.normal(size=3) * 0.05, P0, cal=np.array([2e-3, -1e-3, 4e-3]))
    phi, dp = np.array([0.01, -0.02, 0.005]), np.array([4e-4, -2e-4, 1e-4])
    m = Motion(so3_exp(phi), dp, phi, np.full(6, 1e-9), MotionKind.EVO)
    l = float(np.linalg.norm(dp) + depth * np.linalg.norm(phi))
    out = core.predict(fs, m)
    np.testing.assert_allclose(out.p, fs.p + R0 @ (dp - l * fs.cal), atol=1e-15)
    np.testing.assert_array_equal(out.cal, fs.cal)
    # F from the covariance it propagates: P' = F P F^T + Q with P = e_i e_i^T eps
    eps = 1e-8
    for i in range(9):
        dx = np.zeros(9)
        dx[i] = 1e-6
        moved = core.predict(core.inject(fs, dx, P0), m)
        Pi = np.zeros((9, 9))
        Pi[i, i] = eps
        Fi = np.sqrt(np.diag(core.predict(FilterState(R0, fs.p, Pi, cal=fs.cal), m).P)[3:6]
                     - np.concatenate([m.q, np.full(3, l * walk.walk ** 2)])[3:6])
        got = np.abs(moved.p - out.p) / 1e-6
        np.testing.assert_allclose(got, Fi / math.sqrt(eps), rtol=2e-3, atol=1e-9)
    # the walk per metre of travel, and no motion of the drift without EVO
    P = core.predict(FilterState(R0, fs.p, np.zeros((9, 9)), cal=fs.cal), m).P
    np.testing.assert_allclose(np.diag(P)[6:], l * walk.walk ** 2, rtol=1e-12)
    vel = core.predict(fs, Motion(so3_exp(phi), dp, phi, np.full(6, 1e-9), MotionKind.VELOCITY))
    np.testing.assert_allclose(vel.p, fs.p + R0 @ dp, atol=1e-15)
    np.testing.assert_array_equal(np.diag(vel.P)[6:], np.diag(P0)[6:])


def test_no_drift_is_the_filter_without_its_states(smoke: Dataset, smoke_tight: EKFTight
                                                   ) -> None:
    """Drift states whose prior and walk are negligible carry nothing: the filter with them
    equals the filter without them (the raw update's zero columns, the reset's identity on
    them), and its info gives their final estimate."""
    from baselines.calibration.evo_steps import DriftWalk, EvoDrift

    none = EvoDrift({}, DriftWalk(1e-12, 1e-12), 0.03)
    kw = {"calibration": smoke_tight.calibration, "array": smoke_tight.array,
          "evo_noise": smoke_tight.evo_noise}
    with_states = EKFTight(smoke_tight.config, evo_drift=none, **kw)
    without = EKFTight(dataclasses.replace(smoke_tight.config, evo_drift=False), **kw)
    part = smoke.parts("paper", "test")[0]
    a = with_states.estimate(part.stripped(), initial_pose=part.gt.poses[0])
    b = without.estimate(part.stripped(), initial_pose=part.gt.poses[0])
    assert b.info["evo_drift"] is None and len(a.info["evo_drift"]["final_bias"]) == 3
    assert np.abs(a.info["evo_drift"]["final_bias"]).max() < 1e-9
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.trajectory.positions_m, b.trajectory.positions_m, atol=1e-9)


# --- the clock test on the raw readings ---------------------------------------------------------
def _dropped(part: Recording, t0: float, t1: float) -> Recording:
    """``part`` with its magnetic samples (and their readings) in ``[t0, t1)`` lost: a gap in
    the timestamps that is a dropout, not a jump."""
    keep = ~((part.mag.t >= t0) & (part.mag.t < t1))
    streams = dict(part.streams)
    for name in ("mag", "hall", "mag_quality"):
        if name in streams:
            streams[name] = streams[name].select(keep)
    return dataclasses.replace(part, streams=streams)


@pytest.mark.parametrize("case", ["jump", "dropout"])
def test_the_clock_test_is_judged_by_the_readings(smoke: Dataset, smoke_tight: EKFTight,
                                                  case: str) -> None:
    """A step in the magnetic timestamps: the raw readings' misfit at the pose of each
    hypothesis decides it (the guard's likelihood ratio, ``clock_from_misfit``), the right
    verdict on a 0.5 s clock jump and on a 0.3 s dropout, after the fewest samples the guard
    allows; the estimate within a little of the clean part's."""
    part = smoke.parts("paper", "test")[0]
    t0 = part.gt.poses[0]
    if case == "jump":
        bad = F.FAULTS["mag-clock-jump"].inject(part, np.random.default_rng(3)).recording
    else:
        mid = float(part.mag.t[len(part.mag.t) // 2])
        bad = _dropped(part, mid, mid + 0.3)
    est = smoke_tight.estimate(bad.stripped(), initial_pose=t0)
    assert est.info["clock_tests"] == 1
    assert est.info["clock_jumps"] == (1 if case == "jump" else 0)
    assert est.info["clock_reversals"] == 0
    # decided within a few samples of the guard's fewest (GuardConfig.clock_min_samples, 5;
    # measured 5 on the jump, 6 on the dropout with the background states): the distances to
    # EVO's path hold them for up to clock_decide_s (1 s, 50 samples)
    assert est.info["clock_held"] <= 2 * GuardConfig().clock_min_samples
    clean = _rmse(smoke_tight.estimate(part.stripped(), initial_pose=t0), part)
    assert _rmse(est, part) < 1.3 * clean + 0.05e-3
