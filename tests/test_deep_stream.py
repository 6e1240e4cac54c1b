"""Streaming Endo-VMFuseNet equals batch inference; the Fuser API end to end on tiny data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deep.bench import stream_measurements
from deep.config import AnchorMode, DeepConfig, RotationRep
from deep.data import PreparedRecording, fit_normalization, init_head_skip
from deep.fuser import EndoVMFuseNet
from deep.model import EndoVMFuseNetModel
from deep.testing import synthetic_recording, synthetic_set
from fusionlab.errors import MethodError
from fusionlab.fuser import Measurement


def _fitted(config: DeepConfig) -> EndoVMFuseNet:
    """An untrained but normalised model behind the Fuser API (no training needed here)."""
    torch.manual_seed(0)
    recs = synthetic_set(2, n_frames=120)
    model = EndoVMFuseNetModel(config, cameras=sorted({r.meta.camera for r in recs}))
    preps = [PreparedRecording.from_recording(r) for r in recs]
    fit_normalization(model, preps, config)
    if config.head_skip:
        init_head_skip(model, preps, config)
    from deep.checkpoint import Checkpoint

    fuser = EndoVMFuseNet(config, checkpoint=None)
    fuser._use(Checkpoint(model.eval(), config, 0.01), None)
    fuser._fitted = True
    return fuser


@pytest.mark.parametrize("config", [
    DeepConfig(hidden_size=12, dropout=0.2),
    DeepConfig(hidden_size=12, anchor=AnchorMode.INPUT, head_skip=True,
               rotation=RotationRep.SIX_D),
    DeepConfig(hidden_size=12, rotation=RotationRep.QUATERNION, head_skip=True),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL, rotation=RotationRep.EULER_VECTOR),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL, rotation=RotationRep.QUATERNION,
               head_skip=True),
    DeepConfig(hidden_size=12, mag_to_core=True, head_skip=True),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
               head_skip=True, mag_to_core=True),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
               head_skip=True, mag_to_core=True, body_rotation=True),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
               head_skip=True, mag_to_core=True, body_rotation=True, camera_extrinsics=True,
               base_input=True),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL, rotation=RotationRep.SIX_D,
               head_skip=True, camera_extrinsics=True),
    DeepConfig(hidden_size=12, core_layers=2, dropout=0.2),
    DeepConfig(hidden_size=12, anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
               head_skip=True, mag_to_core=True, body_rotation=True, camera_extrinsics=True,
               base_input=True, core_layers=3),
], ids=["paper", "anchor-6d-skip", "quat-skip", "residual-euler", "residual-quat-skip",
        "mag-to-core-skip", "residual-rotation-6d", "body-rotation", "anchored-extrinsics",
        "residual-extrinsics", "paper-2-core-layers", "anchored-3-core-layers"])
def test_streaming_equals_batch(config: DeepConfig) -> None:
    rec = synthetic_recording(n_frames=90, rate_hz=30.0, seed=4, evo_loss=(30, 40),
                              mag_invalid_fraction=0.1).stripped()
    truth = synthetic_recording(n_frames=90, rate_hz=30.0, seed=4)
    fuser = _fitted(config)
    if config.anchor.has_base:
        # zero-initialised head: give it something to do
        with torch.no_grad():
            for p in fuser.model.head.parameters():
                p.normal_(0.0, 0.1)
            if config.camera_extrinsics:
                for p in (fuser.model.cam_rotvec, fuser.model.cam_lever_cm,
                          fuser.model.cam_log_scale):
                    p.normal_(0.0, 0.05)
    anchor = truth.gt.poses[0]
    batch = fuser.estimate(rec, initial_pose=anchor)
    stream = fuser.stream(initial_pose=anchor, recording=rec)
    poses = [p for m in stream_measurements(rec) if (p := stream.push(m)) is not None]
    assert len(poses) == len(rec.frame_times)
    pos = np.array([p.translation for p in poses])
    np.testing.assert_allclose(pos, batch.trajectory.positions_m, atol=1e-5)
    rot_err = [(p.rotation.inv() * r).magnitude() for p, r in
               zip(poses, batch.trajectory.rotations, strict=True)]
    assert max(rot_err) < 1e-4
    assert batch.valid.all() and np.isfinite(batch.trajectory.positions_m).all()


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_one_step_lstm_path_equals_the_fused_module(layers: int) -> None:
    """``_lstm``'s one-step path (``torch.lstm_cell`` per layer, states side by side) computes
    what ``nn.LSTM`` computes from the same stacked state, step after step."""
    from deep.model import _lstm

    torch.manual_seed(layers)
    lstm = torch.nn.LSTM(5, 7, num_layers=layers, batch_first=True).eval()
    x = torch.randn(3, 6, 5)
    h = torch.randn(3, 7 * layers)
    c = torch.randn(3, 7 * layers)
    out, h_all, c_all = _lstm(lstm, x, h, c)
    h1, c1 = h, c
    for t in range(x.shape[1]):
        o, h1, c1 = _lstm(lstm, x[:, t:t + 1], h1, c1)
        torch.testing.assert_close(o[:, 0], out[:, t], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(h1, h_all, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(c1, c_all, atol=1e-6, rtol=1e-5)
    # the state is the layers' states side by side: layer k's is nn.LSTM's h_n[k]
    _, (hn, cn) = lstm(x, (h.view(3, layers, 7).transpose(0, 1).contiguous(),
                           c.view(3, layers, 7).transpose(0, 1).contiguous()))
    torch.testing.assert_close(h_all, hn.transpose(0, 1).reshape(3, 7 * layers))
    assert h_all.shape == (3, 7 * layers)


def test_stream_skips_out_of_order_and_ignores_hall() -> None:
    fuser = _fitted(DeepConfig(hidden_size=4))
    s = fuser.stream()
    assert s.push(Measurement("hall", 0.0, np.zeros(64))) is None
    assert s.push(Measurement("mag", 0.1, np.array([0, 0, -0.06, 0, 0, 1.0]))) is None
    assert s.push(Measurement("mag", 0.05, np.array([0, 0, -0.06, 0, 0, 1.0]))) is None
    assert s.push(Measurement("mag", float("nan"), np.array([0, 0, -0.06, 0, 0, 1.0]))) is None
    assert s.skipped == {"mag: timestamp out of order": 1, "mag: timestamp not finite": 1}


def _bad_sample_cases(rec) -> list[tuple[str, int, np.ndarray]]:
    """(stream, index, bad values) of single corrupt samples in a recording."""
    i_mag, i_evo = len(rec.mag) // 2, len(rec.evo) // 2
    far = np.array(rec.mag.values[i_mag]).copy()
    far[:3] = 1e6
    zero_axis = np.array(rec.mag.values[i_mag]).copy()
    zero_axis[3:] = 0.0
    zero_quat = np.array(rec.evo.values[i_evo]).copy()
    zero_quat[3:] = 0.0
    nan_evo = np.array(rec.evo.values[i_evo]).copy()
    nan_evo[0] = np.inf
    return [("mag", i_mag, far), ("mag", i_mag, zero_axis), ("mag", i_mag, far[:3]),
            ("evo", i_evo, zero_quat), ("evo", i_evo, nan_evo), ("evo", i_evo, np.ones(3))]


@pytest.mark.parametrize("config", [
    DeepConfig(hidden_size=8, head_skip=True, mag_to_core=True),
    DeepConfig(hidden_size=8, anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
               head_skip=True, mag_to_core=True, body_rotation=True),
], ids=["paper-skip", "anchored"])
def test_a_bad_streamed_sample_is_an_invalid_sample_and_never_raises(config: DeepConfig
                                                                      ) -> None:
    """A corrupt sample (1e6 m, zero axis or quaternion, inf, wrong length) is consumed as the
    same sample flagged invalid: every later frame equals that stream's, and is finite."""
    rec = synthetic_recording(n_frames=60, rate_hz=30.0, seed=5).stripped()
    anchor = synthetic_recording(n_frames=60, rate_hz=30.0, seed=5).gt.poses[0]
    fuser = _fitted(config)
    for stream_name, index, bad in _bad_sample_cases(rec):
        clean = stream_measurements(rec)
        k = [i for i, m in enumerate(clean) if m.stream == stream_name][index]
        corrupt = list(clean)
        corrupt[k] = Measurement(stream_name, clean[k].t, bad, True)
        flagged = list(clean)
        flagged[k] = Measurement(stream_name, clean[k].t, clean[k].values, False)
        runs = []
        for ms in (corrupt, flagged):
            s = fuser.stream(initial_pose=anchor, recording=rec)
            runs.append((np.array([p.translation for m in ms if (p := s.push(m)) is not None]),
                         s.skipped))
        (got, skipped), (want, _) = runs
        assert sum(skipped.values()) == 1, (stream_name, bad, skipped)
        assert got.shape == (len(rec.frame_times), 3) and np.isfinite(got).all()
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=str((stream_name, bad)))


def test_anchor_mode_requires_initial_pose() -> None:
    fuser = _fitted(DeepConfig(hidden_size=4, anchor=AnchorMode.INPUT))
    rec = synthetic_recording(n_frames=30).stripped()
    with pytest.raises(MethodError, match="initial_pose"):
        fuser.estimate(rec)
    with pytest.raises(MethodError, match="initial_pose"):
        fuser.stream()


def test_estimate_refuses_recordings_with_ground_truth() -> None:
    fuser = _fitted(DeepConfig(hidden_size=4))
    with pytest.raises(MethodError, match="stripped"):
        fuser.estimate(synthetic_recording(n_frames=30))


def test_registry_builds_the_deep_fuser() -> None:
    from fusionlab.registry import make_method

    f = make_method("endo-vmfusenet", {"hidden_size": 8})
    assert isinstance(f, EndoVMFuseNet) and f.deep_config.hidden_size == 8 and f.causal


def test_single_steps_are_inference_only() -> None:
    from deep.model import StepCell

    fuser = _fitted(DeepConfig(hidden_size=4))
    model = fuser.model
    model.train()
    try:
        with pytest.raises(RuntimeError, match="eval"):
            StepCell(model)
    finally:
        model.eval()
    cell = StepCell(model)
    t, r = cell.frame(np.zeros(model.evo_norm.shift.numel()))
    assert t.shape == (3,) and r.shape == (3,) and cell.core_h.shape == (1, 4)
    assert not cell.core_h.requires_grad  # detached weights: no autograd graph per frame
