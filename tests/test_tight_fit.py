"""The array calibration (baselines/tight/fit.py) on the smoke preset's training part, against the
simulator's as-built array (fusionlab.sim.simulate.draw_lab: the errors the readings carry)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from baselines.calibration import calibrate
from baselines.tight import ArrayCalibration, ArrayFitConfig, fit_array, training_samples
from fusionlab.errors import FusionlabError
from fusionlab.sim import PRESETS
from fusionlab.sim.simulate import draw_lab
from fusionlab.types import Dataset


@pytest.fixture(scope="module")
def smoke_fit(smoke: Dataset):
    train = smoke.parts("paper", "train")
    calib = calibrate(train)
    return calib, fit_array(train, calib)


@pytest.fixture(scope="module")
def smoke_truth() -> tuple[ArrayCalibration, object]:
    lab = draw_lab(PRESETS["smoke"].config, 0)
    a = lab.array
    truth = ArrayCalibration.from_array(lab.T_WS, a.true_positions_S, a.true_axes_S, a.gains,
                                        a.offsets_T, 1e-6, p_BM_m=lab.p_BM_m, m_B=lab.m_B)
    return truth, lab


def _errors(fit: ArrayCalibration, truth: ArrayCalibration) -> dict[str, float]:
    """Per-sensor errors in each array's own frame (its rigid fit to the design grid; gains
    relative to their mean), and the common parts: the array pose and the mean gain."""
    f, t = fit.in_array_frame(), truth.in_array_frame()
    cos = np.sum(f["axes_S"] * t["axes_S"], axis=1)
    gf, gt = f["gains"], t["gains"]
    Tf, Tt = fit.T_WS, truth.T_WS
    return {"position_mm": 1e3 * float(np.sqrt(np.mean(np.sum(
                (f["positions_S"] - t["positions_S"]) ** 2, axis=1)))),
            "gain_pct": 100 * float(np.sqrt(np.mean((gf / gf.mean() - gt / gt.mean()) ** 2))),
            "tilt_deg": float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(cos, -1, 1)) ** 2)))),
            "offset_uT": 1e6 * float(np.sqrt(np.mean((fit.offsets_T - truth.offsets_T) ** 2))),
            "mean_gain_pct": 100 * float(gf.mean() / gt.mean() - 1),
            "T_WS_mm": 1e3 * float(np.linalg.norm(np.asarray(Tf.translation)
                                                  - np.asarray(Tt.translation))),
            "T_WS_deg": float(np.degrees((Tt.rotation.inv() * Tf.rotation).magnitude()))}


def _model_error(arr: ArrayCalibration, truth: ArrayCalibration, rec, lab) -> float:
    """rms (T) of ``arr``'s predicted readings against the true array's, noise and nuisance
    left out, at the magnet poses of ``rec`` (its ground truth at the true clock)."""
    from baselines.calibration.streams import _GtInterp
    from baselines.tight import HallModel

    t_cam = (np.asarray(rec.mag.t) - rec.truth.clock_offset_s) / (1 + rec.truth.clock_drift)
    gt = _GtInterp(rec)
    inside = (t_cam > gt.t0) & (t_cam < gt.t1)
    P, rot = gt(t_cam[inside])
    R = rot.as_matrix()
    n = len(P)

    def h(a: ArrayCalibration) -> np.ndarray:
        return HallModel(a).predict(R, P, np.tile(a.p_BM_m, (n, 1)), np.tile(a.m_B, (n, 1)))

    return float(np.sqrt(np.mean((h(arr) - h(truth.with_(p_BM_m=lab.p_BM_m, m_B=lab.m_B)))
                                 ** 2)))


def test_array_calibration_recovers_the_simulators_sensor_errors(smoke: Dataset, smoke_fit,
                                                                 smoke_truth) -> None:
    calib, fit = smoke_fit
    truth, lab = smoke_truth
    got = _errors(fit, truth)
    # the design array at the 5-DoF calibration's array pose: what a fit starts from
    design = ArrayCalibration.nominal(calib.T_WS, calib.p_BM_m, calib.m_B)
    base = _errors(design, truth)
    assert got["offset_uT"] < 0.2 * base["offset_uT"]
    assert got["tilt_deg"] < 0.7 * base["tilt_deg"]
    assert abs(got["mean_gain_pct"]) < 0.5 and got["T_WS_mm"] < 0.6 and got["T_WS_deg"] < 0.6
    # a sensor's gain and its distance to the magnet are one combination to a magnet 40-100 mm
    # below (the field falls as rho^-3): the readings fix the combination, each part only as
    # far as the build tolerance's prior (docs/conventions.md, "Tightly coupled fusion");
    # what counts is the model's readings at poses it was not fitted on
    test = smoke[smoke.parts("paper", "test")[0].name]
    assert _model_error(fit, truth, test, lab) < 0.15 * _model_error(design, truth, test, lab)
    assert _model_error(fit, truth, test, lab) < 0.3e-6
    # the lever arm and axis from the readings beat the 5-DoF fit's
    assert np.linalg.norm(fit.p_BM_m - lab.p_BM_m) < np.linalg.norm(calib.p_BM_m - lab.p_BM_m)
    ang = np.arccos(np.clip([fit.m_B @ lab.m_B, calib.m_B @ lab.m_B], -1, 1))
    assert ang[0] < ang[1]
    # what is left is the readings' 1 uT white noise (on the 64 - q readings outside the nuisance)
    q = fit.nuisance.shape[1]
    assert fit.report["white_rms_uT"] == pytest.approx(np.sqrt((64 - q) / 64), rel=0.1)


def test_the_coil_residual_is_identified_as_a_subspace(smoke_fit, smoke_truth) -> None:
    """(G_true - G_model) I(t): the currents are not in the data, its column space is: the
    fitted nuisance basis contains it (principal cosines near 1)."""
    _, fit = smoke_fit
    _, lab = smoke_truth
    a = lab.array
    Q = np.linalg.qr(a.coil_gain_true_T_per_A - a.coil_gain_model_T_per_A)[0]
    assert 5 <= fit.nuisance.shape[1] <= 8
    cosines = np.linalg.svd(Q.T @ fit.nuisance, compute_uv=False)
    assert cosines.min() > 0.98


def test_the_fit_caps_its_samples_and_refuses_recordings_without_readings(smoke: Dataset
                                                                          ) -> None:
    train = smoke.parts("paper", "train")
    calib = calibrate(train)
    all_ = training_samples(train, calib)
    capped = training_samples(train, calib, max_samples=500)
    assert len(capped.z) <= 500 < len(all_.z)
    assert ArrayFitConfig().max_samples * 64 * 18 * 8 < 80e6  # the Jacobian's bytes
    bare = [dataclasses.replace(r, streams={k: v for k, v in r.streams.items() if k != "hall"})
            for r in train]
    with pytest.raises(FusionlabError, match="hall"):
        fit_array(bare, calib)
