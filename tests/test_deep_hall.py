"""Endo-VMFuseNet on the raw Hall readings (``DeepConfig.mag_input`` ``hall``,
``endo-vmfusenet-hall``): it trains on smoke, batch and streaming agree, and faults of the
readings (NaN, saturated, stuck sensors, dropped samples) give finite poses, a masked reading
counting exactly as a missing one. The pose-input networks are untouched: their shipped
checkpoints are checked in ``tests/test_deep_shipped.py``, their numbers by
``tools/check-reference``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from deep.bench import stream_measurements
from deep.checkpoint import Checkpoint, load_checkpoint, read_checkpoint, save_checkpoint
from deep.config import HALL_CONFIG, DeepConfig, HallScale, MagInput
from deep.features import HallFeatureState, hall_features, hall_layout, hall_usable
from deep.fuser import EndoVMFuseNet, EndoVMFuseNetHall
from deep.model import EndoVMFuseNetModel, HallNorm
from deep.testing import untrained_fuser
from deep.variants import HALL, PAPER
from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Measurement
from fusionlab.types import Dataset, Recording

pytest.importorskip("fusionlab.sim.presets")

#: what the tests train and run: small, one thread, seeded
SMALL = {"hidden_size": 16, "window_frames": 30, "chunks_per_sequence": 2, "batch_size": 4,
         "num_threads": 1}


def _fitted(config: DeepConfig, train: list[Recording]) -> EndoVMFuseNet:
    """An untrained, normalised network behind the Fuser API, its head drawn at random."""
    return untrained_fuser(config, train)


def _streamed(fuser: EndoVMFuseNet, rec: Recording, anchor) -> np.ndarray:
    s = fuser.stream(initial_pose=anchor, recording=rec)
    poses = [p for m in stream_measurements(rec) if (p := s.push(m)) is not None]
    assert len(poses) == len(rec.frame_times)
    return np.array([np.r_[p.translation, p.rotation.as_rotvec()] for p in poses])


def _batch(fuser: EndoVMFuseNet, rec: Recording, anchor) -> tuple[np.ndarray, np.ndarray]:
    est = fuser.estimate(rec, initial_pose=anchor)
    traj = est.trajectory
    return np.c_[traj.positions_m, traj.rotations.as_rotvec()], est.valid


def _with_hall(rec: Recording, values: np.ndarray, valid: np.ndarray | None = None,
               keep: np.ndarray | None = None) -> Recording:
    """``rec`` with other Hall readings (valid: every reading finite, unless given) and, with
    ``keep``, only those magnetic samples (every magnetic-clock stream alike)."""
    hall = rec.streams["hall"]
    valid = np.isfinite(values).all(axis=1) if valid is None else valid
    streams = dict(rec.streams)
    streams["hall"] = hall.with_(values=values, valid=valid)
    if keep is not None:
        for k in ("mag", "mag_quality", "hall"):
            if k in streams:
                streams[k] = streams[k].select(keep)
    return dataclasses.replace(rec, streams=streams)


def _faulted(rec: Recording, rng: np.random.Generator) -> dict[str, Recording]:
    """The recording under each fault of the readings."""
    b = np.array(rec.streams["hall"].values)
    m, k = b.shape
    nan = b.copy()
    rows = rng.choice(m, m // 5, replace=False)
    for r in rows:
        nan[r, rng.choice(k, rng.integers(1, 9), replace=False)] = np.nan
    nan[rng.choice(m, 5, replace=False)] = np.nan  # whole samples lost
    saturated = b.copy()
    saturated[rows[: m // 10], rng.integers(0, k)] = 0.05  # beyond the 20 mT full scale
    saturated[rows[m // 10:], :4] = -1e3  # garbage
    stuck = b.copy()
    stuck[m // 3:, 27] = stuck[m // 3, 27]  # one sensor frozen from a third of the way on
    stuck[:, 9] = 0.0  # and a dead one
    keep = np.ones(m, bool)
    for start in rng.choice(m - 20, 4, replace=False):
        keep[start:start + 15] = False  # dropouts: 0.3 s bursts of samples never arrive
    flagged = np.ones(m, bool)
    flagged[rng.choice(m, m // 10, replace=False)] = False  # finite, flagged invalid
    return {"nan": _with_hall(rec, nan), "saturated": _with_hall(rec, saturated),
            "stuck": _with_hall(rec, stuck), "dropouts": _with_hall(rec, b, keep=keep),
            "flagged": _with_hall(rec, b, valid=flagged)}


@pytest.fixture(scope="module")
def parts(smoke: Dataset) -> tuple[list[Recording], list[Recording], list[Recording]]:
    return tuple(smoke.parts("paper", p) for p in ("train", "validation", "test"))


# ------------------------------------------------------------------------------------------------
# configuration, features, normalisation
# ------------------------------------------------------------------------------------------------


def test_the_hall_variant_is_the_paper_configuration_with_the_raw_input() -> None:
    assert HALL.config == PAPER.config.with_(mag_input=MagInput.HALL) == HALL_CONFIG
    assert HALL.key == "hall" and HALL.shipped == "benchmark-hall.pt" and HALL.anchored
    assert DeepConfig().mag_input is MagInput.POSE  # every other network reads the pose
    assert DeepConfig.from_dict(HALL_CONFIG.to_dict()) == HALL_CONFIG
    with pytest.raises(ConfigError, match="body_rotation reads the solver's magnet axis"):
        DeepConfig(anchor="residual-rotation", rotation="6d", body_rotation=True,
                   mag_input="hall")
    with pytest.raises(ConfigError, match="unknown magnetic input 'raw'; known: pose, hall"):
        DeepConfig(mag_input="raw")
    with pytest.raises(ConfigError, match="hall_full_scale_T must be > 0"):
        DeepConfig(hall_full_scale_T=0.0)
    with pytest.raises(ValueError, match="needs their number"):
        EndoVMFuseNetModel(HALL_CONFIG)


def test_a_reading_is_usable_when_finite_below_full_scale_and_its_sample_not_voided() -> None:
    b = np.array([[1e-5, np.nan, -3e-5, 0.03],
                  [1e-5, 2e-5, -3e-5, 4e-5],
                  [1e-5, 2e-5, -3e-5, 4e-5]])
    valid = np.array([False, True, False])  # row 0: a NaN clears it; row 2: voided otherwise
    ok = hall_usable(b, valid, 0.02)
    np.testing.assert_array_equal(ok, [[True, False, True, False], [True] * 4, [False] * 4])
    t = np.array([0.0, 0.02, 0.06])
    f = hall_features(t, b, valid, 0.02)
    cols = [c.name for c in hall_layout(4)]
    assert f.shape == (3, len(cols)) == (3, 11) and np.isfinite(f).all()
    np.testing.assert_array_equal(f[0, :4], [1e-5, 0.0, -3e-5, 0.0])
    np.testing.assert_array_equal(f[:, cols.index("valid")], [1, 1, 0])
    np.testing.assert_allclose(f[2, cols.index("logdt_prev")], np.log(0.04))
    state = HallFeatureState(4, 0.02)
    rows = [state.step(ti, bi, vi) for ti, bi, vi in zip(t, b, valid, strict=True)]
    np.testing.assert_array_equal(np.array(rows), f)
    np.testing.assert_array_equal(state.step(0.08, np.ones(3), True)[:9], 0.0)  # wrong length


@pytest.mark.parametrize("scale", list(HallScale))
def test_normalisation_is_fitted_on_the_training_readings(parts, scale: HallScale) -> None:
    """One scale for every sensor (the pattern across the array keeps its shape), no shift (zero
    field stays zero), the log's reference the median magnitude; all from the training part."""
    train = parts[0]
    config = HALL_CONFIG.with_(hall_scale=scale, hidden_size=8)
    fuser = _fitted(config, train)
    norm = fuser.model.mag_norm
    assert isinstance(norm, HallNorm) and fuser.model.hall_sensors == 64
    def seen(r: Recording) -> np.ndarray:  # the samples within the camera frames' span
        h = r.streams["hall"]
        return np.asarray(h.values)[(h.t >= r.frame_times[0]) & (h.t <= r.frame_times[-1])]

    raw = np.concatenate([seen(r) for r in train])
    b = raw
    ref = float(np.median(np.abs(b)))
    if scale is HallScale.LOG:
        assert float(norm.log_ref[0]) == pytest.approx(ref, rel=1e-6)
        b = np.sign(b) * np.log1p(np.abs(b) / ref)
    else:
        assert float(norm.log_ref[0]) == 0.0
    assert torch.all(norm.shift[:64] == 0)
    np.testing.assert_allclose(norm.scale[:64].numpy(), np.sqrt(np.mean(b ** 2)), rtol=1e-5)
    # the normalised readings have unit RMS, the flags pass as they are
    x = hall_features(np.arange(len(raw)) * 0.02, raw, np.ones(len(raw), bool), 0.02)
    y = norm(torch.as_tensor(x, dtype=torch.float32)).numpy()
    assert np.sqrt(np.mean(y[:, :64] ** 2)) == pytest.approx(1.0, rel=1e-4)
    np.testing.assert_array_equal(y[:, 64:129], x[:, 64:129])
    np.testing.assert_allclose(norm.numpy_fn()(x[5]), y[5], rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# training, batch against streaming, faults
# ------------------------------------------------------------------------------------------------


def test_the_raw_input_network_trains_on_smoke(parts) -> None:
    """Without the anchor, where every absolute position must come from the readings (EVO is
    only relative motion), the loss falls to under 60 % of the first epoch's in 8 short epochs
    (measured: 0.0356 -> 0.0156) and validation improves; the registered configuration, anchored
    as endo-vmfusenet, trains through the Fuser API."""
    train, val, _ = parts
    unanchored = EndoVMFuseNet(DeepConfig(mag_input="hall", max_epochs=8, patience=100,
                                          **{**SMALL, "hidden_size": 24}), checkpoint=None)
    unanchored.fit_split(train, val)
    h = unanchored.checkpoint.history
    assert len(h) == 8 and h[-1]["train_loss"] < 0.6 * h[0]["train_loss"]
    assert unanchored.checkpoint.info["best_epoch"] > 0
    assert unanchored.checkpoint.info["val_trans_rmse_mm"] < \
        0.9 * unanchored.checkpoint.info["val_initial_trans_rmse_mm"]
    fuser = EndoVMFuseNetHall({**SMALL, "max_epochs": 3}, checkpoint=None).fit_split(train, val)
    assert fuser.model.mag_input is MagInput.HALL and fuser.model.hall_sensors == 64
    h = fuser.checkpoint.history
    assert len(h) == 3 and np.isfinite([x["train_loss"] for x in h]).all()


@pytest.mark.parametrize("scale", list(HallScale))
def test_streaming_equals_batch(parts, scale: HallScale) -> None:
    train, _, tests = parts
    fuser = _fitted(HALL_CONFIG.with_(hall_scale=scale, **SMALL), train)
    for rec in tests[:2]:
        anchor = rec.gt.poses[0]
        batch, valid = _batch(fuser, rec.stripped(), anchor)
        assert valid.all()
        np.testing.assert_allclose(_streamed(fuser, rec.stripped(), anchor), batch, atol=1e-5)


def test_faults_of_the_readings_give_finite_poses_batch_and_streamed(parts) -> None:
    """NaN readings and lost samples, saturated and garbage readings, a frozen and a dead
    sensor, dropped samples, finite samples flagged invalid: every frame valid and finite,
    streaming equal to batch, and the poses still near the clean ones (within 5 mm: the
    network's own error on smoke is of that order)."""
    train, _, tests = parts
    fuser = _fitted(HALL_CONFIG.with_(**SMALL), train)
    rec = tests[0].stripped()
    anchor = tests[0].gt.poses[0]
    clean, _ = _batch(fuser, rec, anchor)
    for name, bad in _faulted(rec, np.random.default_rng(3)).items():
        got, valid = _batch(fuser, bad, anchor)
        assert valid.all() and np.isfinite(got).all(), name
        np.testing.assert_allclose(_streamed(fuser, bad, anchor), got, atol=1e-5, err_msg=name)
        assert np.abs(got[:, :3] - clean[:, :3]).max() < 5e-3, name


def test_a_masked_reading_counts_as_a_missing_one(parts) -> None:
    """A saturated or garbage reading reaches the network exactly as the same reading lost
    (NaN): the mask, not the value, is what it sees; a wrong-length streamed sample is one
    without readings, and counted."""
    train, _, tests = parts
    fuser = _fitted(HALL_CONFIG.with_(**SMALL), train)
    rec, anchor = tests[1].stripped(), tests[1].gt.poses[0]
    b = np.array(rec.streams["hall"].values)
    rows = np.arange(10, len(b), 7)
    saturated, lost = b.copy(), b.copy()
    saturated[rows, 20] = 0.5
    saturated[rows, 21] = -np.inf
    lost[rows, 20:22] = np.nan
    # the stream's flag as the simulator sets it: the saturated sample is "valid", the lost not
    got, _ = _batch(fuser, _with_hall(rec, saturated), anchor)
    want, _ = _batch(fuser, _with_hall(rec, lost), anchor)
    clean, _ = _batch(fuser, rec, anchor)
    np.testing.assert_array_equal(got, want)
    assert np.abs(got - clean).max() > 1e-7  # and the mask is not a no-op
    s = fuser.stream(initial_pose=anchor, recording=rec)
    ms = stream_measurements(rec)
    k = next(i for i, m in enumerate(ms) if m.stream == "hall")
    ms[k] = Measurement("hall", ms[k].t, np.ones(63), True)
    out = [p for m in ms if (p := s.push(m)) is not None]
    assert len(out) == len(rec.frame_times) and s.skipped == {"hall: 63 values, not 64": 1}


def test_the_raw_input_network_needs_the_hall_stream_and_ignores_mag(parts) -> None:
    train, _, tests = parts
    fuser = _fitted(HALL_CONFIG.with_(**SMALL), train)
    rec, anchor = tests[0].stripped(), tests[0].gt.poses[0]
    with pytest.raises(MethodError, match="has no 'hall' stream"):
        fuser.estimate(rec.without_streams(["hall"]), initial_pose=anchor)
    # the solver's pose does not enter: garbage there changes nothing
    mag = rec.mag
    moved = np.array(mag.values)
    moved[:, :3] += 0.01
    moved[:, 3:6] *= -1.0
    noisy = dataclasses.replace(rec, streams={**rec.streams, "mag": mag.with_(values=moved)})
    np.testing.assert_array_equal(_batch(fuser, noisy, anchor)[0], _batch(fuser, rec, anchor)[0])
    assert fuser.raw_streams == ("hall",)


def test_checkpoint_keeps_the_number_of_readings(parts, tmp_path: Path) -> None:
    train, _, tests = parts
    fuser = _fitted(HALL_CONFIG.with_(**SMALL), train)
    path = save_checkpoint(tmp_path / "hall.pt", fuser.checkpoint)
    assert read_checkpoint(path)["hall_sensors"] == 64
    loaded = EndoVMFuseNet.from_checkpoint(path)
    assert loaded.model.hall_sensors == 64 and loaded.deep_config == fuser.deep_config
    rec, anchor = tests[0].stripped(), tests[0].gt.poses[0]
    np.testing.assert_array_equal(_batch(loaded, rec, anchor)[0], _batch(fuser, rec, anchor)[0])
    # a pose network's payload has no such entry (its files are what they were)
    pose = EndoVMFuseNetModel(PAPER.config.with_(hidden_size=4))
    ck = save_checkpoint(tmp_path / "pose.pt", Checkpoint(pose, PAPER.config.with_(hidden_size=4),
                                                          1.0))
    assert "hall_sensors" not in read_checkpoint(ck)
    assert load_checkpoint(ck).model.hall_sensors == 0
