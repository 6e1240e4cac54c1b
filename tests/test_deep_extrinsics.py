"""Per-camera extrinsics learnt inside Endo-VMFuseNet (``DeepConfig.camera_extrinsics``).

The network holds, for each training camera, a hand-eye transform ``T_BC`` and an EVO scale as
parameters, and builds its base pose as ``T_W B0 T_BC T_C0Ct(t / s) T_CB``. These tests check
that formula against pose algebra done independently with :class:`fusionlab.geometry.Pose`,
that identity extrinsics change nothing, that an unknown camera gets the mean of the learnt
rows, and that the table survives a checkpoint. That training recovers the simulator's true
extrinsics is checked on smoke in ``tests/test_deep_train.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deep.bench import stream_measurements
from deep.config import AnchorMode, DeepConfig, RotationRep
from deep.data import PreparedRecording, build_sequence, fit_normalization
from deep.features import anchor_base, target_to_rotation
from deep.model import EndoVMFuseNetModel
from deep.testing import synthetic_recording, synthetic_set
from fusionlab.errors import ConfigError
from fusionlab.geometry import Pose

CONFIG = DeepConfig(hidden_size=8, anchor=AnchorMode.RESIDUAL, rotation=RotationRep.SIX_D,
                    camera_extrinsics=True)
T_BC = Pose(np.array([0.004, -0.003, 0.008]), Rotation.from_rotvec([0.05, -0.08, 0.06]))
SCALE = 0.93


def _tile(p: Pose, n: int) -> Pose:
    return Pose(np.tile(p.translation, (n, 1)), Rotation.concatenate([p.rotation] * n))


def _evo_from_body(t_wb: Pose, t_bc: Pose, scale: float) -> np.ndarray:
    """Noise-free EVO rows (x y z qx qy qz qw) of a camera at ``T_BC`` on the body path
    ``T_WB``, in an origin V of its own, translation scaled by ``scale``."""
    n = len(t_wb.translation)
    t_wc = t_wb @ _tile(t_bc, n)
    t_vw = Pose(np.array([0.02, 0.01, -0.03]), Rotation.from_rotvec([0.3, -0.2, 0.9])) \
        @ t_wc[0].inv()
    t_vc = _tile(t_vw, n) @ t_wc
    return np.concatenate([np.asarray(t_vc.translation) * scale, t_vc.rotation.as_quat()], axis=1)


def _set_row(model: EndoVMFuseNetModel, k: int, t_bc: Pose, scale: float) -> None:
    with torch.no_grad():
        model.cam_rotvec[k] = torch.tensor(t_bc.rotation.as_rotvec(), dtype=torch.float32)
        model.cam_lever_cm[k] = torch.tensor(np.asarray(t_bc.translation) * 100.0,
                                             dtype=torch.float32)
        model.cam_log_scale[k] = float(np.log(scale))


def _calibrated(model: EndoVMFuseNetModel, base: np.ndarray, camera: str | None) -> np.ndarray:
    with torch.no_grad():
        ext = model.extrinsics(model.camera_index([camera], 1))
        out = model.calibrate_base(torch.tensor(base[None], dtype=torch.float32), ext)
    return out[0].double().numpy()


def test_true_extrinsics_map_evo_onto_the_body_trajectory() -> None:
    rec = synthetic_recording(n_frames=120, seed=2)
    t_wb = rec.gt.poses
    values = _evo_from_body(t_wb, T_BC, SCALE)
    base = anchor_base(values, np.ones(len(values), bool), t_wb[0], RotationRep.SIX_D)
    model = EndoVMFuseNetModel(CONFIG, cameras=["cam-a", "cam-b"])
    _set_row(model, 1, T_BC, SCALE)
    out = _calibrated(model, base, "cam-b")
    np.testing.assert_allclose(out[:, :3], rec.gt.positions_m, atol=2e-6)
    rot, ok = target_to_rotation(out[:, 3:9], RotationRep.SIX_D)
    assert ok.all()
    assert np.degrees((rot.inv() * rec.gt.rotations).magnitude()).max() < 1e-3
    # the uncalibrated base (identity extrinsics: camera a) is off by the lever arm and scale
    plain = _calibrated(model, base, "cam-a")
    np.testing.assert_allclose(plain, base, atol=1e-6)
    assert np.linalg.norm(plain[:, :3] - rec.gt.positions_m, axis=1).max() > 1e-3
    # the anchor's columns pass through unchanged
    np.testing.assert_allclose(out[:, 9:], base[:, 9:], atol=1e-7)


def test_unknown_camera_gets_the_mean_of_the_learnt_rows() -> None:
    model = EndoVMFuseNetModel(CONFIG, cameras=["a", "b"])
    _set_row(model, 0, T_BC, 0.9)
    _set_row(model, 1, Pose(np.zeros(3), Rotation.identity()), 1.1)
    with torch.no_grad():
        r, t, s = model.extrinsics(model.camera_index(["nope", "", None, "a"], 4))
    mean_rotvec = 0.5 * T_BC.rotation.as_rotvec()
    np.testing.assert_allclose(r[0].numpy(),
                               Rotation.from_rotvec(mean_rotvec).as_matrix(), atol=1e-6)
    np.testing.assert_allclose(t[0].numpy(), 0.5 * np.asarray(T_BC.translation),
                               atol=1e-7)
    assert float(s[0]) == pytest.approx(np.exp(0.5 * (np.log(0.9) + np.log(1.1))), rel=1e-6)
    assert torch.equal(r[0], r[1]) and torch.equal(r[1], r[2])
    assert float(s[3]) == pytest.approx(0.9, rel=1e-6)
    # a table without rows (no camera named in training) is identity
    empty = EndoVMFuseNetModel(CONFIG)
    with torch.no_grad():
        r0, t0, s0 = empty.extrinsics(empty.camera_index(None, 2))
    np.testing.assert_allclose(r0.numpy(), np.stack([np.eye(3)] * 2), atol=0)
    assert float(t0.abs().max()) == 0.0 and float(s0.min()) == 1.0


def test_learnt_base_feeds_the_whole_network_and_streaming_agrees() -> None:
    """Through the Fuser API: batch and streaming inference apply the recording's camera row,
    and another camera's row gives another output."""
    from deep.checkpoint import Checkpoint
    from deep.fuser import EndoVMFuseNet

    recs = synthetic_set(2, n_frames=100)
    cams = sorted({r.meta.camera for r in recs})
    torch.manual_seed(0)
    model = EndoVMFuseNetModel(CONFIG, cameras=cams)
    fit_normalization(model, [PreparedRecording.from_recording(r) for r in recs], CONFIG)
    _set_row(model, 0, T_BC, SCALE)
    fuser = EndoVMFuseNet(CONFIG, checkpoint=None)
    fuser._use(Checkpoint(model.eval(), CONFIG, 0.01), None)
    fuser._fitted = True
    rec = recs[0]
    assert rec.meta.camera == cams[0]
    anchor = rec.gt.poses[0]
    batch = fuser.estimate(rec.stripped(), initial_pose=anchor).trajectory.positions_m
    stream = fuser.stream(initial_pose=anchor, recording=rec)
    got = [p for m in stream_measurements(rec.stripped()) if (p := stream.push(m)) is not None]
    np.testing.assert_allclose(np.array([p.translation for p in got]), batch, atol=1e-5)
    # untrained head: the output is the calibrated base, which the camera's row decides
    prep = PreparedRecording.from_recording(rec)
    seq = build_sequence(prep, 0, len(prep), RotationRep.SIX_D, AnchorMode.RESIDUAL, anchor)
    np.testing.assert_allclose(batch, _calibrated(model, seq.base, cams[0])[:, :3], atol=1e-5)
    other = fuser.stream(initial_pose=anchor, camera=cams[1])
    got_other = [p for m in stream_measurements(rec.stripped()) if (p := other.push(m)) is not None]
    assert np.abs(np.array([p.translation for p in got_other]) - batch).max() > 1e-4
    # a camera the network never saw: the mean of the learnt rows, finite, every frame valid
    import dataclasses

    unseen = dataclasses.replace(rec, meta=dataclasses.replace(rec.meta, camera="unseen-cam"))
    est = fuser.estimate(unseen.stripped(), initial_pose=anchor)
    assert np.isfinite(est.trajectory.positions_m).all() and np.asarray(est.valid).all()
    mean = EndoVMFuseNetModel(CONFIG, cameras=["m"])
    mean.load_state_dict({**model.state_dict(),
                          "cam_rotvec": model.cam_rotvec.mean(0, keepdim=True),
                          "cam_lever_cm": model.cam_lever_cm.mean(0, keepdim=True),
                          "cam_log_scale": model.cam_log_scale.mean(0, keepdim=True)})
    np.testing.assert_allclose(est.trajectory.positions_m[:, :3],
                               _calibrated(mean, seq.base, "m")[:, :3], atol=1e-5)


def test_checkpoint_keeps_the_camera_table(tmp_path) -> None:
    from deep.checkpoint import Checkpoint, load_checkpoint, save_checkpoint

    model = EndoVMFuseNetModel(CONFIG, cameras=["a", "b", "c"])
    _set_row(model, 2, T_BC, SCALE)
    path = save_checkpoint(tmp_path / "ext.pt", Checkpoint(model, CONFIG, 0.02))
    back = load_checkpoint(path).model
    assert back.cameras == ("a", "b", "c")
    assert torch.equal(back.cam_lever_cm, model.cam_lever_cm)
    assert torch.equal(back.cam_log_scale, model.cam_log_scale)


def test_camera_extrinsics_needs_a_residual_mode_in_6d() -> None:
    with pytest.raises(ConfigError, match="camera_extrinsics"):
        DeepConfig(camera_extrinsics=True)
    with pytest.raises(ConfigError, match="camera_extrinsics"):
        DeepConfig(camera_extrinsics=True, anchor=AnchorMode.RESIDUAL,
                   rotation=RotationRep.QUATERNION)
    with pytest.raises(ConfigError, match="base_input"):
        DeepConfig(base_input=True, anchor=AnchorMode.RESIDUAL, rotation=RotationRep.SIX_D)
    with pytest.raises(ValueError, match="repeat"):
        EndoVMFuseNetModel(CONFIG, cameras=["a", "a"])
    # without the option the model has no table, whatever cameras it is given
    plain = EndoVMFuseNetModel(CONFIG.with_(camera_extrinsics=False), cameras=["a"])
    assert plain.cameras == () and not any("cam_" in k for k in plain.state_dict())


def test_base_input_reads_the_calibrated_base_position() -> None:
    """With ``base_input`` the head skip's last three columns are the base position after the
    camera's extrinsics, normalised as the target: a head that copies them outputs the
    calibrated base position, whatever the LSTMs do."""
    from deep.infer import predict_sequences

    cfg = DeepConfig(hidden_size=8, anchor=AnchorMode.RESIDUAL_ROTATION,
                     rotation=RotationRep.SIX_D, head_skip=True, camera_extrinsics=True,
                     base_input=True)
    recs = synthetic_set(2, n_frames=80)
    torch.manual_seed(1)
    model = EndoVMFuseNetModel(cfg, cameras=sorted({r.meta.camera for r in recs}))
    fit_normalization(model, [PreparedRecording.from_recording(r) for r in recs], cfg)
    h = model.hidden_size
    assert model.head.in_features == h + 9 + 23 + 3  # LSTM, magnetic row, anchor, base position
    with torch.no_grad():
        model.head.weight[:3].zero_()
        model.head.bias[:3].zero_()
        model.head.weight[:3, -3:] = torch.eye(3)
    rec = recs[1]
    _set_row(model, model.cameras.index(rec.meta.camera), T_BC, SCALE)
    prep = PreparedRecording.from_recording(rec)
    seq = build_sequence(prep, 0, len(prep), cfg.rotation, cfg.anchor, rec.gt.poses[0])
    (t, _), = predict_sequences(model.eval(), [seq])
    want = _calibrated(model, seq.base, rec.meta.camera)[:, :3]
    np.testing.assert_allclose(t, want, atol=1e-5)
    assert np.abs(want - seq.base[:, :3]).max() > 1e-3  # the extrinsics moved it


def test_base_loss_trains_only_the_extrinsics() -> None:
    """The network's output carries the calibrated base; the auxiliary base loss built on it
    has a gradient for the extrinsics and for nothing else."""
    from deep.data import collate, split_chunks
    from deep.model import NetOutput
    from deep.train import pose_loss

    cfg = CONFIG.with_(base_loss=1.0, head_skip=True)
    recs = synthetic_set(2, n_frames=60)
    model = EndoVMFuseNetModel(cfg, cameras=sorted({r.meta.camera for r in recs}))
    fit_normalization(model, [PreparedRecording.from_recording(r) for r in recs], cfg)
    seqs = [build_sequence(PreparedRecording.from_recording(r), 0, 60, cfg.rotation, cfg.anchor)
            for r in recs]
    inp, targets = collate([split_chunks(s, 60)[0] for s in seqs])
    out, _ = model.train()(inp)
    assert out.base is not None and out.base.shape == (2, 60, 21)
    with torch.no_grad():
        want = model.calibrate_base(inp.base, model.extrinsics(
            model.camera_index(inp.cameras, 2)))
    torch.testing.assert_close(out.base.detach(), want)
    loss = pose_loss(NetOutput(out.base[..., :3], out.base[..., 3:9]), targets, 0.02,
                     cfg.rotation)
    loss.backward()
    with_grad = {n for n, p in model.named_parameters()
                 if p.grad is not None and float(p.grad.abs().max()) > 0}
    assert with_grad == {"cam_rotvec", "cam_lever_cm", "cam_log_scale"}
    with pytest.raises(ConfigError, match="base_loss"):
        DeepConfig(base_loss=1.0)


def test_learnt_extrinsics_are_scored_against_the_truth_in_the_report() -> None:
    """``EndoVMFuseNet.learnt_extrinsics`` -> ``check_learnt_extrinsics`` -> the report's table:
    the true extrinsics score zero, the identity start scores the true offsets."""
    from deep.checkpoint import Checkpoint
    from deep.fuser import EndoVMFuseNet
    from evaluation.calibration_check import check_learnt_extrinsics
    from evaluation.report import _extrinsics_table
    from fusionlab.sim import simulate_preset

    tests = {r.name: r for r in simulate_preset("smoke", seed=0).parts("paper", "test")}
    truth = {r.meta.camera: r.truth for r in tests.values()}
    cams = sorted(truth)
    model = EndoVMFuseNetModel(CONFIG, cameras=[*cams, "never-tested"])
    _set_row(model, 0, truth[cams[0]].T_BC, truth[cams[0]].evo_scale)
    fuser = EndoVMFuseNet(CONFIG, checkpoint=None)
    fuser._use(Checkpoint(model, CONFIG, 0.01), None)
    learnt = fuser.learnt_extrinsics()
    assert set(learnt) == {*cams, "never-tested"}
    chk = check_learnt_extrinsics(learnt, tests)
    assert chk is not None and set(chk["hand_eye"]) == set(cams)
    exact = chk["hand_eye"][cams[0]]
    assert exact["rot_deg"] < 1e-4 and exact["trans_mm"] < 1e-4 and abs(exact["scale_pct"]) < 1e-4
    ident = chk["hand_eye"][cams[1]]  # row left at the identity
    true1 = truth[cams[1]]
    assert ident["rot_deg"] == pytest.approx(np.degrees(true1.T_BC.rotation.magnitude()), rel=1e-4)
    assert ident["trans_mm"] == pytest.approx(1e3 * np.linalg.norm(true1.T_BC.translation),
                                              rel=1e-4)
    assert chk["worst"]["T_BC_rot_deg"] == pytest.approx(ident["rot_deg"])
    assert chk["identity_worst"]["T_BC_rot_deg"] >= chk["worst"]["T_BC_rot_deg"]
    table = "\n".join(_extrinsics_table([{"name": "endo-vmfusenet-anchored",
                                          "extrinsics_check": chk},
                                         {"name": "ekf", "extrinsics_check": None}]))
    assert "| endo-vmfusenet-anchored |" in table and "identity (the untrained start)" in table
    assert "ekf" not in table
    # a network without the option reports nothing, and nothing is checked
    plain = EndoVMFuseNet(CONFIG.with_(camera_extrinsics=False), checkpoint=None)
    plain._use(Checkpoint(EndoVMFuseNetModel(CONFIG.with_(camera_extrinsics=False)),
                          CONFIG.with_(camera_extrinsics=False), 0.01), None)
    assert plain.learnt_extrinsics() == {}
    assert check_learnt_extrinsics({}, tests) is None


def test_streaming_anchor_state_applies_the_extrinsics_as_the_model_does() -> None:
    """:class:`deep.features.AnchorFeatureState` with extrinsics (float64 numpy, the streaming
    path) gives the base that :meth:`calibrate_base` makes of the batch base, tracking losses
    included (held through them)."""
    from deep.features import AnchorFeatureState

    rec = synthetic_recording(n_frames=90, seed=5, evo_loss=(30, 45))
    values, valid = np.asarray(rec.evo.values), np.asarray(rec.evo.valid)
    anchor = rec.gt.poses[0]
    base = anchor_base(values, valid, anchor, RotationRep.SIX_D)
    model = EndoVMFuseNetModel(CONFIG, cameras=["c"])
    _set_row(model, 0, T_BC, SCALE)
    want = _calibrated(model, base, "c")
    with torch.no_grad():
        r_bc, t_bc, s = model.extrinsics(model.camera_index(["c"], 1))
    state = AnchorFeatureState(anchor, RotationRep.SIX_D,
                               (r_bc[0].double().numpy(), t_bc[0].double().numpy(), float(s[0])))
    rows = []
    for v, ok in zip(values, valid, strict=True):
        state.step(0.0, v, bool(ok))
        rows.append(state.base)
    np.testing.assert_allclose(np.array(rows), want, atol=2e-6)
    with pytest.raises(ValueError, match="6-D"):
        AnchorFeatureState(anchor, RotationRep.QUATERNION, (np.eye(3), np.zeros(3), 1.0))


def test_tracking_lost_at_the_start_and_magnetic_gaps_give_finite_poses() -> None:
    """EVO invalid for the first frames (the base is the anchor until EVO tracks) and invalid
    magnetic samples: batch and streaming stay finite and agree."""
    from deep.checkpoint import Checkpoint
    from deep.fuser import EndoVMFuseNet

    cfg = DeepConfig(hidden_size=8, anchor=AnchorMode.RESIDUAL_ROTATION,
                     rotation=RotationRep.SIX_D, head_skip=True, body_rotation=True,
                     camera_extrinsics=True, base_input=True)
    recs = synthetic_set(2, n_frames=80)
    model = EndoVMFuseNetModel(cfg, cameras=sorted({r.meta.camera for r in recs}))
    fit_normalization(model, [PreparedRecording.from_recording(r) for r in recs], cfg)
    _set_row(model, 0, T_BC, SCALE)
    fuser = EndoVMFuseNet(cfg, checkpoint=None)
    fuser._use(Checkpoint(model.eval(), cfg, 0.01), None)
    fuser._fitted = True
    rec = synthetic_recording(n_frames=80, rate_hz=25.0, seed=9, evo_loss=(0, 15),
                              mag_invalid_fraction=0.3)
    anchor = rec.gt.poses[0]
    est = fuser.estimate(rec.stripped(), initial_pose=anchor)
    pos = est.trajectory.positions_m
    assert np.isfinite(pos).all() and np.asarray(est.valid).all()
    stream = fuser.stream(initial_pose=anchor, recording=rec)
    got = [p for m in stream_measurements(rec.stripped()) if (p := stream.push(m)) is not None]
    np.testing.assert_allclose(np.array([p.translation for p in got]), pos, atol=1e-5)
