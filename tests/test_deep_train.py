"""Endo-VMFuseNet training on the smoke preset: the loss decreases; regression thresholds.

The thresholds compare with the single-sensor baselines of ``baselines.single`` (calibrated on
the same training part), or, where that module is missing, with the same numbers computed here
from the simulator's true calibration (true ``T_WS``, lever arm, hand-eye and scale: an oracle
the network never sees; fine as a reference number, never as a network input).

What holds on smoke (measured; smoke is a plumbing preset), for the
anchored network in residual mode with learnt per-camera extrinsics (``anchor="residual"``,
``camera_extrinsics``, with the auxiliary ``base_loss``: the untrained network is EVO anchored at
the initial pose with identity extrinsics, 1.25 mm on smoke's test part): 60 short epochs bring
it to 0.66 mm (training seeds 1, 2, 3: 0.69, 0.73, 0.69 mm; the paper's learning rate 1e-3
instead of 2e-3: 0.66 mm), which beats ``magnetic-only`` (1.82 mm) and ``evo-only`` (0.87 mm;
EVO through the hand-eye transform and scale that ``baselines.calibration`` estimates per
camera). The hand-eye rotation the network learns is within 0.2-0.3 deg of the simulator's
(true 4.6 and 7.5 deg), its lever arm within 0.25 mm, its EVO scale within 1.1 %. Without
``base_loss`` (extrinsics trained only through the output): 0.72 mm (seeds 0.74, 0.74, 0.74),
hand-eye within 0.6-1.0 deg. Without the extrinsics (a camera-agnostic network) the same
training gave 0.90 mm (seeds 0.99, 0.88): 4 x 360 training frames of two cameras do not teach
a generic network the per-camera calibration that calibrated EVO has over smoke's 8-s test
ranges.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deep.bench import accuracy
from deep.config import AnchorMode, DeepConfig, RotationRep
from deep.fuser import EndoVMFuseNet
from fusionlab.geometry import Pose
from fusionlab.types import Dataset, Recording

pytest.importorskip("fusionlab.sim.presets")


@pytest.fixture(scope="module")
def smoke() -> Dataset:
    from fusionlab.sim import simulate_preset

    return simulate_preset("smoke", seed=0)


def test_loss_decreases_on_smoke(smoke: Dataset) -> None:
    fuser = EndoVMFuseNet(DeepConfig(hidden_size=24, max_epochs=6, window_frames=30,
                                     chunks_per_sequence=2, batch_size=4), checkpoint=None)
    fuser.fit_split(smoke.parts("paper", "train"), smoke.parts("paper", "validation"))
    h = fuser.checkpoint.history
    assert len(h) == 6
    assert h[-1]["train_loss"] < 0.6 * h[0]["train_loss"]
    assert np.isfinite([x["val_loss"] for x in h]).all()
    assert fuser.checkpoint.beta > 0


# ------------------------------------------------------------------------------------------------
# single-sensor reference numbers
# ------------------------------------------------------------------------------------------------


def _rmse_mm(errors: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)) * 1e3)


def _oracle_magnetic_mm(tests: list[Recording]) -> float:
    """Magnetic position through the true T_WS, true clock and true lever arm (oracle)."""
    errs = []
    for r in tests:
        tr, m = r.truth, r.mag
        ok = m.valid
        t_cam = tr.mag_to_cam(m.t[ok])
        p_w = tr.T_WS.apply(np.array(m.values[ok, :3]))
        idx = np.clip(np.searchsorted(t_cam, r.frame_times, side="right") - 1, 0, len(t_cam) - 1)
        p_wb = p_w[idx] - r.gt.rotations.apply(np.array(tr.p_BM_m))
        errs.append(np.linalg.norm(p_wb - r.gt.positions_m, axis=1))
    return _rmse_mm(errs)


def _oracle_evo_mm(tests: list[Recording]) -> float:
    """EVO through the true hand-eye and scale, anchored at the first gt pose (oracle)."""
    errs = []
    for r in tests:
        tr, ev = r.truth, r.evo
        n = len(ev)
        poses = ev.poses()
        t_cb = tr.T_BC.inv()
        t_vb = Pose(np.asarray(poses.translation) / tr.evo_scale, poses.rotation) @ Pose(
            np.tile(t_cb.translation, (n, 1)), Rotation.concatenate([t_cb.rotation] * n))
        a = int(np.flatnonzero(ev.valid)[0])
        t0 = r.gt.poses[0] @ t_vb[a].inv()
        t_wb = Pose(np.tile(t0.translation, (n, 1)), Rotation.concatenate([t0.rotation] * n)) \
            @ t_vb
        errs.append(np.linalg.norm(np.asarray(t_wb.translation) - r.gt.positions_m,
                                   axis=1)[ev.valid])
    return _rmse_mm(errs)


def _baseline_mm(name: str, smoke: Dataset) -> tuple[float, str]:
    """Translational RMSE of a baseline on smoke's test part, and where the number came from."""
    tests = smoke.parts("paper", "test")
    try:
        from fusionlab.registry import make_method

        method = make_method(name)
    except ImportError:
        oracle = _oracle_magnetic_mm if name == "magnetic-only" else _oracle_evo_mm
        return oracle(tests), "oracle (true calibration)"
    method.fit(smoke.parts("paper", "train") + smoke.parts("paper", "validation"))
    return accuracy(method, tests)["trans_rmse_mm"], "baselines.single"


#: the smoke test's network: anchored, residual, small; 30-frame windows, 3 per sequence (90
#: frames, so 16 sequences and 12 optimiser steps per epoch on smoke's 4 x 360 training frames)
SMOKE_CONFIG = DeepConfig(hidden_size=48, max_epochs=60, patience=100, anchor=AnchorMode.RESIDUAL,
                          rotation=RotationRep.SIX_D, head_skip=True, mag_to_core=True,
                          camera_extrinsics=True, base_loss=1.0, window_frames=30,
                          chunks_per_sequence=3,
                          batch_size=4, lr=2e-3, num_threads=1)


@pytest.fixture(scope="module")
def trained(smoke: Dataset) -> dict[str, Any]:
    """A short training of the anchored network on smoke (about 10 s), scored on smoke's test
    part; ``untrained_mm``: the same network before training (anchored EVO, identity
    calibration)."""
    from deep.checkpoint import Checkpoint
    from deep.data import PreparedRecording, fit_normalization
    from deep.model import EndoVMFuseNetModel

    train, val = smoke.parts("paper", "train"), smoke.parts("paper", "validation")
    fuser = EndoVMFuseNet(SMOKE_CONFIG, checkpoint=None)
    fuser.fit_split(train, val)
    out = accuracy(fuser, smoke.parts("paper", "test"))
    model = EndoVMFuseNetModel(SMOKE_CONFIG)
    fit_normalization(model, [PreparedRecording.from_recording(r) for r in train], SMOKE_CONFIG)
    start = EndoVMFuseNet(SMOKE_CONFIG, checkpoint=None)
    start._use(Checkpoint(model.eval(), SMOKE_CONFIG, 1.0), None)
    start._fitted = True
    out["untrained_mm"] = accuracy(start, smoke.parts("paper", "test"))["trans_rmse_mm"]
    out["best_epoch"] = fuser.checkpoint.info["best_epoch"]
    out["fuser"] = fuser
    return out


def test_deep_beats_magnetic_only_on_smoke(smoke: Dataset, trained: dict[str, Any]) -> None:
    mag_mm, source = _baseline_mm("magnetic-only", smoke)
    assert trained["valid_frames"] == trained["frames"]
    assert trained["trans_rmse_mm"] < mag_mm, (trained, mag_mm, source)
    # training, not the anchored start, does it (measured: 1.25 -> 0.66 mm)
    assert trained["best_epoch"] > 0
    assert trained["trans_rmse_mm"] < 0.7 * trained["untrained_mm"], trained
    assert trained["trans_rmse_mm"] < 0.76  # absolute regression threshold (measured 0.66)
    assert trained["dir_rmse_deg"] < 0.9  # measured 0.53
    assert trained["rot_rmse_deg"] < 1.2  # measured 0.72


def test_deep_beats_evo_only_on_smoke(smoke: Dataset, trained: dict[str, Any]) -> None:
    evo_mm, source = _baseline_mm("evo-only", smoke)
    assert trained["trans_rmse_mm"] < 0.9 * evo_mm, (trained, evo_mm, source)  # 0.66 vs 0.87


def test_network_learns_each_cameras_hand_eye_and_scale(smoke: Dataset,
                                                       trained: dict[str, Any]) -> None:
    """The per-camera extrinsics, learnt by back-propagation from identity, approach the
    simulator's true ``T_BC`` and EVO scale (the oracle is read here only to score them)."""
    import torch

    model = trained["fuser"].model
    truth = {r.meta.camera: r.truth for r in smoke.parts("paper", "train")}
    assert set(model.cameras) == set(truth)
    for k, cam in enumerate(model.cameras):
        with torch.no_grad():
            r_bc, t_bc, scale = model.extrinsics(torch.tensor([k]))
        true = truth[cam]
        learnt = Rotation.from_matrix(r_bc[0].double().numpy())
        err_deg = np.degrees((learnt.inv() * true.T_BC.rotation).magnitude())
        start_deg = np.degrees(true.T_BC.rotation.magnitude())
        assert err_deg < 1.0 and err_deg < 0.2 * start_deg, (cam, err_deg, start_deg)  # 0.2, 0.3
        lever_err = np.linalg.norm(t_bc[0].double().numpy() - np.asarray(true.T_BC.translation))
        assert lever_err < 0.5e-3, (cam, lever_err)  # measured 0.15, 0.25 mm (levers 1-2 mm)
        assert abs(float(scale[0]) - true.evo_scale) < 0.02, (cam, float(scale[0]))  # 0.007, 0.011


# ------------------------------------------------------------------------------------------------
# validation with context (config.val_context)
# ------------------------------------------------------------------------------------------------


def test_validation_part_is_seen_after_its_training_part() -> None:
    from deep.data import PreparedRecording, build_sequence
    from deep.testing import synthetic_recording
    from deep.train import _val_sequences

    rec = synthetic_recording("r", n_frames=150, seed=2)
    train, val = rec.slice_frames(0, 110), rec.slice_frames(110, 150)
    p_tr, p_va = PreparedRecording.from_recording(train), PreparedRecording.from_recording(val)
    assert p_tr.continued_by(p_va) and not p_va.continued_by(p_tr)
    cfg = DeepConfig(hidden_size=4, anchor=AnchorMode.INPUT, window_frames=50,
                     chunks_per_sequence=4)  # sequences of 200 frames: all 110 as context
    (seq,) = _val_sequences([p_va], cfg, [p_tr])
    whole = build_sequence(PreparedRecording.from_recording(rec), 0, 150, cfg.rotation,
                           cfg.anchor)
    # the joined parts are the whole recording, features, magnetic gather and anchor alike
    assert seq.score_from == 110 and len(seq) == 150
    np.testing.assert_array_equal(seq.mag_idx, whole.mag_idx)
    np.testing.assert_allclose(seq.evo, whole.evo)
    np.testing.assert_allclose(seq.mag, whole.mag)
    np.testing.assert_allclose(seq.anchor, whole.anchor)
    # shorter sequences: only the end of the training part, as the anchor's start
    (short,) = _val_sequences([p_va], cfg.with_(chunks_per_sequence=2), [p_tr])
    assert short.score_from == 60 and len(short) == 100
    part = build_sequence(PreparedRecording.from_recording(rec), 50, 150, cfg.rotation,
                          cfg.anchor)
    np.testing.assert_allclose(short.anchor, part.anchor)
    np.testing.assert_allclose(short.evo, part.evo)
    # without context (or without a matching training part) the part is seen on its own
    (own,) = _val_sequences([p_va], cfg.with_(val_context=False), [p_tr])
    assert own.score_from == 0 and len(own) == 40
    other = PreparedRecording.from_recording(synthetic_recording("other", n_frames=110))
    (alone,) = _val_sequences([p_va], cfg, [other])
    assert alone.score_from == 0 and len(alone) == 40


def test_validation_scores_only_the_frames_after_the_context() -> None:
    import dataclasses

    import torch

    from deep.data import PreparedRecording, build_sequence, fit_normalization
    from deep.model import EndoVMFuseNetModel
    from deep.testing import synthetic_recording
    from deep.train import validate

    torch.manual_seed(0)
    rec = synthetic_recording("r", n_frames=120, seed=3)
    prep = PreparedRecording.from_recording(rec)
    cfg = DeepConfig(hidden_size=6)
    model = EndoVMFuseNetModel(cfg)
    fit_normalization(model, [prep], cfg)
    seq = build_sequence(prep, 0, 120, cfg.rotation, cfg.anchor)
    full = validate(model, [seq])
    tail = validate(model, [dataclasses.replace(seq, score_from=80)])
    # the scored tail equals the same frames' errors computed by hand from the whole run
    from deep.infer import predict_sequences

    (t, _), = predict_sequences(model, [seq])
    err = np.linalg.norm(t[80:] - seq.target_pos[80:], axis=1)
    assert tail.trans_rmse_mm == pytest.approx(np.sqrt(np.mean(err ** 2)) * 1e3, rel=1e-5)
    assert tail.trans_rmse_mm != pytest.approx(full.trans_rmse_mm, rel=1e-3)
