"""The array calibration (baselines/tight/fit.py) on the smoke preset's training part, against the
simulator's as-built array (fusionlab.sim.simulate.draw_lab: the errors the readings carry)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from baselines.calibration import calibrate
from baselines.tight import ArrayCalibration, ArrayFitConfig, fit_array, training_samples
from evaluation.calibration_check import (
    array_errors,
    lab_array_truth,
    model_error_T,
    nuisance_cosines,
)
from fusionlab.errors import FusionlabError
from fusionlab.types import Dataset


@pytest.fixture(scope="module")
def smoke_fit(smoke: Dataset):
    train = smoke.parts("paper", "train")
    calib = calibrate(train)
    return calib, fit_array(train, calib)


@pytest.fixture(scope="module")
def smoke_truth():
    return lab_array_truth("smoke", 0)


def test_array_calibration_recovers_the_simulators_sensor_errors(smoke: Dataset, smoke_fit,
                                                                 smoke_truth) -> None:
    calib, fit = smoke_fit
    truth, lab = smoke_truth
    got = array_errors(fit, truth)
    # the design array at the 5-DoF calibration's array pose: what a fit starts from
    design = ArrayCalibration.nominal(calib.T_WS, calib.p_BM_m, calib.m_B)
    base = array_errors(design, truth)
    assert got["offset_uT"] < 0.2 * base["offset_uT"]
    assert got["tilt_deg"] < 0.7 * base["tilt_deg"]
    assert abs(got["mean_gain_pct"]) < 0.5
    assert got["T_WS_trans_mm"] < 0.6 and got["T_WS_rot_deg"] < 0.6
    # a sensor's gain and its distance to the magnet are one combination to a magnet 40-100 mm
    # below (the field falls as rho^-3): the readings fix the combination, each part only as
    # far as the build tolerance's prior (docs/conventions.md, "Tightly coupled fusion");
    # what counts is the model's readings at poses it was not fitted on
    test = smoke.parts("paper", "test")
    # (measured 0.25-0.30 uT against the design's 1.73 uT; the flat combinations move with the
    # BLAS threads' rounding, the fit's readings hardly)
    assert model_error_T(fit, truth, test) < 0.25 * model_error_T(design, truth, test)
    assert model_error_T(fit, truth, test) < 0.4e-6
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
    assert 5 <= fit.nuisance.shape[1] <= 8
    assert nuisance_cosines(fit, lab).min() > 0.98


def test_the_fit_caps_its_samples_and_refuses_recordings_without_readings(smoke: Dataset
                                                                          ) -> None:
    train = smoke.parts("paper", "train")
    calib = calibrate(train)
    all_ = training_samples(train, calib)
    capped = training_samples(train, calib, max_samples=500)
    assert len(capped.z) <= 500 < len(all_.z)
    assert ArrayFitConfig().max_samples * 64 * 18 * (8 + 4) < 120e6  # the Jacobian's bytes
    bare = [dataclasses.replace(r, streams={k: v for k, v in r.streams.items() if k != "hall"})
            for r in train]
    with pytest.raises(FusionlabError, match="hall"):
        fit_array(bare, calib)


def test_the_readings_fix_each_training_clock(smoke: Dataset, smoke_fit) -> None:
    """fit_clocks from the 5-DoF calibration's clocks (on the smoke preset 1-150 ms off, its
    slow parts worst) and from those clocks put 40 ms further off: the same clocks from both
    starts, each closer to the simulator's than the 5-DoF fit's, the mean error a third of it
    or less (measured: 149 / 1.4 / 18 / 90 ms to 25 / 0.5 / 12 / 17 ms; the array, fitted
    with the 5-DoF clocks, keeps some of their error)."""
    from baselines.calibration.types import ClockModel
    from baselines.tight import fit_clocks

    train = smoke.parts("paper", "train")
    calib, array = smoke_fit
    clocks, report = fit_clocks(train, calib, array)
    off = calib.with_(clocks={k: ClockModel(c.offset_s + 0.04, c.drift)
                              for k, c in calib.clocks.items()})
    again, _ = fit_clocks(train, off, array)
    assert set(clocks) == set(again) == {r.name for r in train}

    def error(c: ClockModel, r) -> float:  # at the part's middle (the drift is held at 0)
        t = float(np.mean(r.gt.t))
        return abs(c.cam_to_mag(t) - t - r.truth.clock_offset_s - r.truth.clock_drift * t)

    old = np.array([error(calib.clocks[r.name], r) for r in train])
    new = np.array([error(clocks[r.name], r) for r in train])
    for r in train:
        assert abs(again[r.name].offset_s - clocks[r.name].offset_s) < 1e-4, r.name
        assert report[r.name]["offset_se_ms"] < 10.0
    assert np.all(new < old) and new.mean() < old.mean() / 3


def test_the_clock_fit_holds_a_given_drift_unless_asked_to_fit_it(smoke: Dataset, smoke_fit
                                                                   ) -> None:
    """A start clock with a drift keeps it (only the offset moves) by default, for every
    recording; with ``drift=True`` the drift moves too and its standard error is reported."""
    from baselines.calibration.types import ClockModel
    from baselines.tight import fit_clocks

    train = smoke.parts("paper", "train")
    calib, array = smoke_fit
    start = calib.with_(clocks={k: ClockModel(c.offset_s, 2e-5) for k, c in calib.clocks.items()})
    held, rep = fit_clocks(train, start, array)
    assert all(c.drift == 2e-5 for c in held.values()) and len(held) == len(train)
    assert all(v["drift_se"] is None for v in rep.values())
    free, rep = fit_clocks(train, start, array, drift=True)
    assert all(c.drift != 2e-5 for c in free.values())
    assert all(v["drift_se"] > 0 for v in rep.values())


def test_the_shared_background_nuisance_holds_the_coil_residual_whole(smoke_fit, smoke_truth
                                                                      ) -> None:
    """The nuisance for a fuser that estimates the background itself
    (``ArrayCalibration.shared_nuisance``, from the residuals less each recording's mean, no
    pattern projected) contains the coil residual's whole column space, its near-uniform share
    too, which the projected nuisance leaves to the background's columns: the per-sample
    nuisance without those columns misses part of it (measured: principal cosines at least
    0.997 against 0.585)."""
    import dataclasses

    _, fit = smoke_fit
    _, lab = smoke_truth
    shared = fit.without_background()
    assert shared.n_background == 0 and shared.nuisance.shape[1] >= 5
    assert nuisance_cosines(shared, lab).min() > 0.98
    q = fit.nuisance.shape[1] - fit.n_background
    coil_only = dataclasses.replace(fit, nuisance=fit.nuisance[:, :q],
                                    nuisance_cov=fit.nuisance_cov[:q, :q], n_background=0)
    assert nuisance_cosines(coil_only, lab).min() < 0.9
    d = fit.to_dict()
    assert np.asarray(d["shared_nuisance"]).shape == shared.nuisance.shape
