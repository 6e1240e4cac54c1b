"""Single-sensor methods: evo-only and magnetic-only, through the registry and the Fuser API.

Their RMSE on the smoke test split is the bar the fused methods must beat (seed 0; the figures in
comments are what this code gave, the thresholds leave a margin).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from baselines.calibration import calibrate, clock_for
from baselines.calibration.types import Calibration
from baselines.single import (
    EvoOnly,
    EvoOnlyConfig,
    LeverArm,
    MagneticOnly,
    MagneticOnlyConfig,
)
from evaluation.metrics import evaluate_estimate, translational_errors_m
from fusionlab.errors import ConfigError, MethodError
from fusionlab.geometry import Pose
from fusionlab.registry import make_method
from fusionlab.sim.presets import simulate_preset


@pytest.fixture(scope="module")
def smoke():
    return simulate_preset("smoke", seed=0)


@pytest.fixture(scope="module")
def calib(smoke) -> Calibration:
    return calibrate(smoke.parts("paper", "train"))


@pytest.fixture(scope="module")
def test_parts(smoke):
    return smoke.parts("paper", "test")


def _pooled_rmse_mm(method, recordings) -> tuple[float, float]:
    """Translational RMSE (mm) over the valid frames of all recordings, and direction RMSE."""
    t_err, d_err = [], []
    for r in recordings:
        est = method.estimate(r.stripped(), initial_pose=r.gt.poses[0])
        assert np.array_equal(est.trajectory.t, r.frame_times)
        assert np.isfinite(est.trajectory.positions_m).all()
        m = evaluate_estimate(est, r.gt, r.truth.m_B)
        t_err.append(translational_errors_m(est.trajectory, r.gt)[est.valid])
        d_err.append(m.direction_deg.rmse)
    return 1e3 * float(np.sqrt(np.mean(np.concatenate(t_err) ** 2))), float(np.max(d_err))


def test_rmse_on_the_smoke_test_split_through_the_registry(smoke, test_parts) -> None:
    train = smoke.parts("paper", "train")
    evo = make_method("evo-only").fit(train)
    mag = make_method("magnetic-only").fit(train)
    assert isinstance(evo, EvoOnly) and isinstance(mag, MagneticOnly)
    evo_rmse, evo_dir = _pooled_rmse_mm(evo, test_parts)
    mag_rmse, mag_dir = _pooled_rmse_mm(mag, test_parts)
    # measured: evo-only 0.87 mm (worst direction 0.42 deg), magnetic-only 1.76 mm (3.3 deg)
    assert evo_rmse < 1.5
    assert evo_dir < 1.0
    assert mag_rmse < 3.0
    assert mag_dir < 6.0
    # the cached calibration equals a fresh fit: calibration is deterministic
    assert evo.calibration.to_dict() == calibrate(train, use_cache=False).to_dict()


def test_evo_only_is_anchored_and_follows_evo(calib, test_parts) -> None:
    r = test_parts[0]
    m = EvoOnly.from_calibration(calib)
    T0 = r.gt.poses[0]
    est = m.estimate(r.stripped(), initial_pose=T0)
    assert est.dof == 6 and est.valid.all()
    assert np.allclose(est.trajectory.poses[0].as_matrix(), T0.as_matrix(), atol=1e-12)
    # relative motion between frames is EVO's, mapped through T_BC and 1/s
    cam = r.meta.camera
    T_BC, s = calib.hand_eye(cam), calib.scale(cam)
    evo = r.evo.poses()
    i, j = 3, 60
    d_evo = evo[i].inv() @ evo[j]
    d_evo = Pose(np.array(d_evo.translation) / s, d_evo.rotation)
    d_est = est.trajectory.poses[i].inv() @ est.trajectory.poses[j]
    assert np.allclose(d_est.as_matrix(), (T_BC @ d_evo @ T_BC.inv()).as_matrix(), atol=1e-12)
    # no initial pose: the first body pose is the identity
    est0 = m.estimate(r.stripped())
    assert np.allclose(est0.trajectory.poses[0].as_matrix(), np.eye(4), atol=1e-12)


def test_evo_only_holds_the_last_pose_through_a_tracking_loss(calib, test_parts) -> None:
    r = test_parts[1].stripped()
    valid = r.evo.valid.copy()
    valid[50:70] = False
    vals = r.evo.values.copy()
    vals[50:70] = np.nan
    r = replace(r, streams={**r.streams, "evo": r.evo.with_(values=vals, valid=valid)})
    est = EvoOnly.from_calibration(calib).estimate(r, initial_pose=Pose.identity())
    assert not est.valid[50:70].any() and est.valid[:50].all() and est.valid[70:].all()
    p = est.trajectory.positions_m
    assert np.isfinite(p).all()
    assert np.allclose(p[50:70], p[49], atol=0)
    # after the loss EVO continues in V, and so does the estimate (no re-anchoring)
    full = EvoOnly.from_calibration(calib).estimate(test_parts[1].stripped(),
                                                    initial_pose=Pose.identity())
    assert np.allclose(p[70:], full.trajectory.positions_m[70:], atol=1e-12)


def test_evo_only_first_frame_lost(calib, test_parts) -> None:
    r = test_parts[0].stripped()
    valid = r.evo.valid.copy()
    valid[:5] = False
    vals = r.evo.values.copy()
    vals[:5] = np.nan
    r = replace(r, streams={**r.streams, "evo": r.evo.with_(values=vals, valid=valid)})
    T0 = test_parts[0].gt.poses[0]
    est = EvoOnly.from_calibration(calib).estimate(r, initial_pose=T0)
    assert not est.valid[:5].any()
    # anchored at the first tracked frame, frames before it hold the initial pose
    assert np.allclose(est.trajectory.poses[5].as_matrix(), T0.as_matrix(), atol=1e-12)
    assert np.allclose(est.trajectory.positions_m[:5], T0.translation, atol=1e-12)


def test_magnetic_only_is_five_dof_and_undoes_the_lever_arm(calib, test_parts) -> None:
    along = MagneticOnly.from_calibration(calib)
    raw = MagneticOnly.from_calibration(calib, MagneticOnlyConfig(lever_arm=LeverArm.NONE))
    est = along.estimate(test_parts[0].stripped())
    assert est.dof == 5 and est.axes_W is not None
    assert np.allclose(np.linalg.norm(est.axes_W, axis=1), 1.0)
    # the carrier rotation maps m_B onto the estimated axis
    assert np.allclose(est.trajectory.rotations.apply(calib.m_B), est.axes_W, atol=1e-9)
    rmse_along, _ = _pooled_rmse_mm(along, test_parts)
    rmse_raw, _ = _pooled_rmse_mm(raw, test_parts)
    # the magnet sits ~12 mm behind the body origin along its axis (measured 12.3 vs 1.76 mm)
    assert rmse_raw > 8.0
    assert rmse_along < rmse_raw / 3


def test_magnetic_only_marks_frames_without_nearby_samples_invalid(calib, test_parts) -> None:
    r = test_parts[0].stripped()
    t_cam = clock_for(calib, r).mag_to_cam(r.mag.t)
    gap = (t_cam > r.frame_times[40]) & (t_cam < r.frame_times[60])
    streams = {k: (s.select(~gap) if k in ("mag", "hall", "mag_quality") else s)
               for k, s in r.streams.items()}
    r = replace(r, streams=streams)
    est = MagneticOnly.from_calibration(calib).estimate(r)
    assert not est.valid[42:59].any()
    assert est.valid[:35].mean() > 0.9 and est.valid[65:].mean() > 0.9
    p = est.trajectory.positions_m
    assert np.isfinite(p).all() and np.isfinite(est.axes_W).all()
    last = int(np.flatnonzero(est.valid[:50])[-1])
    assert np.allclose(p[last:59][~est.valid[last:59]], p[last])


def test_magnetic_only_on_an_unseen_recording_estimates_its_clock(smoke, calib) -> None:
    rec = smoke["s1-cam3"].stripped()  # fast motion: the clock is well observable
    unseen = calib.with_(clocks={})
    est = MagneticOnly.from_calibration(unseen).estimate(rec)
    tr = smoke["s1-cam3"].truth
    assert abs(est.info["clock_offset_s"] - tr.clock_offset_s) < 0.01


def test_fuser_contract(smoke, calib, test_parts) -> None:
    with pytest.raises(MethodError, match="not fitted"):
        EvoOnly().estimate(test_parts[0].stripped())
    with pytest.raises(MethodError, match="gt or truth"):
        EvoOnly.from_calibration(calib).estimate(test_parts[0])
    with pytest.raises(ConfigError):
        EvoOnly(MagneticOnlyConfig())
    with pytest.raises(ConfigError):
        MagneticOnlyConfig(max_interp_gap_s=0.0)
    with pytest.raises(MethodError, match=f"recording '{test_parts[0].name}'"):
        MagneticOnly().fit([test_parts[0].stripped()])
    assert isinstance(EvoOnly(None).config, EvoOnlyConfig)
    assert EvoOnly().calibration is None  # what the harness reads with getattr
    other_camera = replace(test_parts[0].stripped(),
                           meta=replace(test_parts[0].meta, camera="cam9-unknown"))
    with pytest.raises(MethodError, match="camera 'cam9-unknown'"):
        EvoOnly.from_calibration(calib).estimate(other_camera)
    # the uncalibrated (nominal) calibration takes any camera as identity, unit scale
    assert EvoOnly.from_calibration(Calibration.nominal()).estimate(other_camera).valid.all()
    # a calibration given at construction is used as is by fit()
    m = EvoOnly(calibration=calib).fit(smoke.parts("paper", "train"))
    assert m.calibration is calib


def test_estimates_agree_after_a_json_round_trip(tmp_path, calib, test_parts) -> None:
    calib.save(tmp_path / "c.json")
    back = Calibration.load(tmp_path / "c.json")
    for cls in (EvoOnly, MagneticOnly):
        a = cls.from_calibration(calib).estimate(test_parts[2].stripped())
        b = cls.from_calibration(back).estimate(test_parts[2].stripped())
        assert np.allclose(a.trajectory.positions_m, b.trajectory.positions_m, atol=1e-12)
        assert np.array_equal(a.valid, b.valid)
