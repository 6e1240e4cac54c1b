"""EVO's per-step noise and drift (baselines/calibration/evo_steps.py) and the tight graph's EVO
factor with drift (baselines/tight/drift.py): the fits against synthetic truth, the noise held
out on smoke, the factor's Jacobian and its reduction to gtsam's between factor."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.calibration.evo_steps import (
    DriftWalk,
    EvoDrift,
    EvoStepNoise,
    StepNoise,
    _drift_component,
    _fit_component,
    fit_evo_drift,
    fit_evo_step_noise,
)
from baselines.calibration.hand_eye import increment_errors
from fusionlab.types import Dataset


def test_the_step_noise_fit_recovers_floor_and_fraction_past_outliers() -> None:
    rng = np.random.default_rng(3)
    n = 6000
    step = rng.uniform(0.0, 1e-3, n)
    sig = 5e-6 + 0.04 * step
    e = rng.standard_normal((n, 3)) * sig[:, None]
    bad = rng.choice(n, 30, replace=False)  # wrong matches: a hundred sigmas
    e[bad] += rng.normal(0.0, 3e-3, (30, 3))
    fit = _fit_component(e, step, trim_sigma=5.0, max_rounds=6)
    assert fit.floor == pytest.approx(5e-6, rel=0.06)
    assert fit.frac == pytest.approx(0.04, rel=0.04)
    assert 30 / n <= fit.trimmed < 60 / n
    # a pooled sigma, the median's, would be one number for the still and the fast steps
    slow, fast = fit.sigma(np.array([0.0, 1e-3]))
    assert fast > 5 * slow


def test_the_drift_moments_recover_its_spread_and_walk() -> None:
    """e = l b + noise, b a random walk in the travel from a spread at the start: the windows'
    moments give both back (each recording starts anew, as the training parts do)."""
    rng = np.random.default_rng(11)
    prior, walk, floor = 4e-3, 6e-3, 8e-6
    parts = []
    for _ in range(40):
        n = 1500
        lt = rng.uniform(2e-4, 2e-3, n)
        b = prior * rng.standard_normal(3) + np.cumsum(
            walk * np.sqrt(lt)[:, None] * rng.standard_normal((n, 3)), axis=0)
        e = lt[:, None] * b + floor * rng.standard_normal((n, 3))
        parts.append((e, lt, np.full(n, floor ** 2)))
    w = _drift_component(parts, window=100)
    # the spread is the bias's at any step (the start's plus what it walked since)
    travel = np.mean([p[1].sum() for p in parts])
    spread = np.sqrt(prior ** 2 + walk ** 2 * travel / 2)
    assert w.prior == pytest.approx(spread, rel=0.25)
    assert w.walk == pytest.approx(walk, rel=0.3)


def test_step_noise_refuses_bad_values_and_an_unseen_camera_gets_the_pooled_fit() -> None:
    with pytest.raises(ValueError, match="floor > 0"):
        StepNoise(0.0, 0.1)
    with pytest.raises(ValueError, match="frac >= 0"):
        StepNoise(1e-6, float("nan"))
    a, b = StepNoise(1e-4, 0.01), StepNoise(2e-6, 0.03)
    pooled = (StepNoise(3e-4, 0.02), StepNoise(9e-6, 0.05))
    model = EvoStepNoise({"cam": a}, {"cam": b}, pooled)
    rv, tr = np.array([[0.0, 0.0, 0.02]]), np.array([[0.0, 1e-3, 0.0]])
    r, t = model.sigmas("cam", rv, tr)
    assert r[0] == pytest.approx(1e-4 + 0.01 * 0.02) and t[0] == pytest.approx(2e-6 + 3e-5)
    r, t = model.sigmas("other", rv, tr)
    assert r[0] == pytest.approx(3e-4 + 0.02 * 0.02) and t[0] == pytest.approx(9e-6 + 5e-5)
    drift = EvoDrift({"cam": DriftWalk(1e-3, 2e-3)}, DriftWalk(5e-3, 6e-3), 0.03)
    assert drift.of("cam").prior == 1e-3 and drift.of("other").walk == 6e-3


@pytest.fixture(scope="module")
def smoke_fit(smoke: Dataset):
    from baselines.calibration import calibrate

    train = smoke.parts("paper", "train")
    calib = calibrate(train)
    steps = fit_evo_step_noise(train, calib.T_BC, calib.evo_scale)
    return calib, steps


def test_the_step_noise_whitens_the_held_out_residuals(smoke: Dataset, smoke_fit) -> None:
    """Fitted on the training parts, the per-step sigmas make the *validation and test*
    parts' residuals unit-variance (inside the trimming), for each camera, where the pooled
    sigma does not: too wide for the still steps and too narrow for the fast ones."""
    calib, steps = smoke_fit
    held = smoke.parts("paper", "validation") + smoke.parts("paper", "test")
    assert set(steps.trans) == {r.meta.camera for r in held}
    for cam in steps.trans:
        z_step, z_pool, size = [], [], []
        for c, err, meas in increment_errors([r for r in held if r.meta.camera == cam],
                                             calib.T_BC, calib.evo_scale):
            sr, st = steps.sigmas(c, meas.rotation.as_rotvec(), meas.translation)
            z_step.append(err.translation / st[:, None])
            z_pool.append(err.translation / calib.noise.evo_trans_m)
            size.append(np.linalg.norm(meas.translation, axis=1))
        zs, zp, s = np.concatenate(z_step), np.concatenate(z_pool), np.concatenate(size)
        inside = (np.abs(zs) < 5).all(axis=1)
        assert inside.mean() > 0.98
        assert np.sqrt(np.mean(zs[inside] ** 2)) == pytest.approx(1.0, abs=0.12)
        # the pooled sigma by step size: the slowest and fastest thirds
        lo, hi = s < np.quantile(s, 1 / 3), s > np.quantile(s, 2 / 3)
        keep = (np.abs(zp) < 5 * np.abs(zp).std()).all(axis=1)
        rms = [np.sqrt(np.mean(zp[m & keep] ** 2)) for m in (lo, hi)]
        assert rms[1] > 1.5 * rms[0]
        rms_step = [np.sqrt(np.mean(zs[m & inside] ** 2)) for m in (lo, hi)]
        assert abs(rms_step[1] / rms_step[0] - 1.0) < 0.3


def test_the_drift_fit_on_smoke_is_finite_per_camera(smoke: Dataset, smoke_fit) -> None:
    calib, steps = smoke_fit
    drift = fit_evo_drift(smoke.parts("paper", "train"), calib.T_BC, calib.evo_scale, steps)
    assert set(drift.trans) <= set(steps.trans)
    for w in [*drift.trans.values(), drift.pooled]:
        assert np.isfinite([w.prior, w.walk]).all() and w.prior > 0 and w.walk > 0
        assert w.prior < 0.05  # a bias of under 5 % of the travel: EVO, not a wrong scale
    d = drift.to_dict()
    assert d["depth_m"] == 0.03 and set(d["trans"]) == set(drift.trans)


# --- the EVO factor with drift --------------------------------------------------------------
gtsam = pytest.importorskip("gtsam")


def _one_factor(rng: np.random.Generator, travel: float = 1.3e-3):
    from gtsam.symbol_shorthand import B, X
    from scipy.spatial.transform import Rotation

    from baselines.tight.drift import DriftFactors

    pa = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 0.05, 3))
    inc = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.005, 3)), rng.normal(0, 5e-4, 3))
    pb = pa.compose(inc)
    # the measurement: the increment, a little off (EVO's noise), as the factor sees it
    meas_R = inc.rotation().matrix() @ Rotation.from_rotvec(rng.normal(0, 2e-4, 3)).as_matrix()
    meas_t = inc.translation() + rng.normal(0, 2e-5, 3)
    df = DriftFactors(np.array([1]), np.array([0]), meas_R[None], meas_t[None],
                      np.array([travel]), np.array([2e-4]), np.array([3e-5]))
    v = gtsam.Values()
    v.insert(X(0), pa)
    v.insert(X(1), pb)
    v.insert(B(0), rng.normal(0, 5e-3, 3))
    return df, v, (X(0), X(1), B(0)), (meas_R, meas_t)


def test_the_drift_factors_jacobian_against_central_differences() -> None:
    df, v, (ka, kb, kc), _ = _one_factor(np.random.default_rng(5))
    e0, J = df.at(0, v.atPose3(ka), v.atPose3(kb), v, True)
    num = np.zeros_like(J)
    h = 1e-7
    for k in range(15):
        out = []
        for s in (1.0, -1.0):
            d = np.zeros(15)
            d[k] = s * h
            w = gtsam.Values()
            w.insert(ka, v.atPose3(ka).retract(d[0:6]))
            w.insert(kb, v.atPose3(kb).retract(d[6:12]))
            w.insert(kc, v.atVector(kc) + d[12:15])
            df.key = None  # a turn alone leaves the translations the cache is keyed on
            out.append(df.at(0, w.atPose3(ka), w.atPose3(kb), w, False)[0])
        num[:, k] = (out[0] - out[1]) / (2 * h)
    np.testing.assert_allclose(J, num, rtol=0, atol=2e-5 * np.abs(J).max())


def test_with_no_bias_the_drift_factor_is_gtsams_between_factor() -> None:
    """At a zero bias the factor's whitened error is gtsam's ``BetweenFactorPose3``'s with the
    same sigmas, to first order in the error (the translation is compared in the start's
    frame, not through SE(3)'s log)."""

    rng = np.random.default_rng(8)
    for _ in range(5):
        df, v, (ka, kb, kc), (Rm, tm) = _one_factor(rng)
        v.update(kc, np.zeros(3))
        df.key = None
        e, _ = df.at(0, v.atPose3(ka), v.atPose3(kb), v, False)
        between = gtsam.BetweenFactorPose3(ka, kb, gtsam.Pose3(gtsam.Rot3(Rm), tm),
                                           gtsam.noiseModel.Diagonal.Sigmas(
                                               np.array([2e-4] * 3 + [3e-5] * 3)))
        ref = between.whitenedError(v)
        # gtsam's error is Log(measured^-1 predicted), ours predicted against measured: the sign
        np.testing.assert_allclose(-e, ref, rtol=0, atol=0.02 * np.abs(ref).max())


def test_the_tight_graph_keeps_a_turn_the_loose_front_end_refuses() -> None:
    """The benchmark's ground truth turns at up to 108-119 deg/s: a 100 deg/s turn at 30 Hz is
    a real increment to the tight graph's front-end and a jump to the loose fusers' 90."""
    from scipy.spatial.transform import Rotation

    from baselines.graph.config import GraphConfig
    from baselines.graph.inputs import _evo_track
    from baselines.tight.graph import GraphTightConfig

    dt, rate = 1.0 / 30.0, np.radians(100.0)
    kept = {}
    for name, cfg in (("tight", GraphTightConfig()), ("loose", GraphConfig())):
        track = _evo_track(cfg)
        ok = []
        for k in range(8):
            R = Rotation.from_rotvec([0.0, 0.0, rate * dt * k]).as_matrix()
            ok.append(track.step(k * dt, R, np.array([1e-4 * k, 0.0, 0.0]))[0])
        kept[name] = ok[1:]
    assert all(kept["tight"])
    assert not any(kept["loose"])


def test_the_tight_graphs_new_options_refuse_bad_values() -> None:
    from baselines.tight.graph import GraphTightConfig
    from fusionlab.errors import ConfigError

    for bad in ({"drift_block": 0}, {"drift_block": 2.5}, {"background_sd_T": 0.0},
                {"background_sd_T": float("inf")}):
        with pytest.raises(ConfigError, match="drift_block|background_sd_T"):
            GraphTightConfig(**bad)
    cfg = GraphTightConfig(drift_block=10, background_sd_T=1e-6)
    assert cfg.to_dict()["drift_block"] == 10
