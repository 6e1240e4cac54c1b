"""Endo-VMFuseNet checkpoints: round trip with weights_only, clear errors, exact resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from deep.checkpoint import (
    CHECKPOINT_VERSION,
    load_checkpoint,
    payload_checksum,
    read_checkpoint,
)
from deep.config import AnchorMode, DeepConfig
from deep.fuser import EndoVMFuseNet
from deep.provider import find_shipped_checkpoint
from deep.testing import synthetic_set
from deep.train import train_model
from fusionlab.errors import CheckpointError

CFG = DeepConfig(hidden_size=8, window_frames=40, chunks_per_sequence=2, batch_size=4,
                 max_epochs=3, anchor=AnchorMode.INPUT, head_skip=True)


@pytest.fixture(scope="module")
def data():
    recs = synthetic_set(3, n_frames=160)
    return [r.slice_frames(0, 130) for r in recs], [r.slice_frames(130, 160) for r in recs], recs


@pytest.mark.parametrize("layers", [1, 2], ids=["one-core-layer", "two-core-layers"])
def test_round_trip_with_weights_only(tmp_path: Path, data, layers: int) -> None:
    train, val, recs = data
    cfg = CFG.with_(core_layers=layers)
    res = train_model(train, val, cfg, device="cpu")
    assert res.model.core_lstm.num_layers == layers
    path = tmp_path / "m.pt"
    from deep.checkpoint import save_checkpoint

    save_checkpoint(path, res.checkpoint("abc123"))
    raw = torch.load(path, weights_only=True)  # plain data only: no pickled classes
    assert raw["version"] == CHECKPOINT_VERSION and raw["beta"] == pytest.approx(res.beta)
    assert raw["dataset_fingerprint"] == "abc123" and "mag_norm.shift" in raw["state_dict"]
    ck = load_checkpoint(path, expected_fingerprint="abc123")
    assert ck.config == cfg and ck.beta == pytest.approx(res.beta)
    assert len(ck.history) == len(res.history)
    for k, v in res.model.state_dict().items():
        torch.testing.assert_close(ck.model.state_dict()[k], v, rtol=0, atol=0)
    fuser = EndoVMFuseNet.from_checkpoint(path)
    test = recs[0].slice_frames(130, 160)
    a = fuser.estimate(test.stripped(), initial_pose=test.gt.poses[0])
    b = EndoVMFuseNet.from_checkpoint(path).estimate(test.stripped(), initial_pose=test.gt.poses[0])
    np.testing.assert_array_equal(a.trajectory.positions_m, b.trajectory.positions_m)


def test_mismatches_are_clear_errors(tmp_path: Path, data) -> None:
    train, val, _ = data
    path = tmp_path / "m.pt"
    train_model(train, val, CFG.with_(max_epochs=1), device="cpu", checkpoint_path=path,
                dataset_fingerprint="aaaa")
    with pytest.raises(CheckpointError, match="fingerprint 'aaaa'.*not 'bbbb'"):
        load_checkpoint(path, expected_fingerprint="bbbb")
    payload = torch.load(path, weights_only=True)
    payload["version"] = 999
    torch.save(payload, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="version 999"):
        load_checkpoint(tmp_path / "old.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        read_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "missing.pt")
    payload = torch.load(path, weights_only=True)
    payload["config"]["hidden_size"] = 16  # weights no longer fit the config
    payload["checksum"] = payload_checksum(payload)  # an edit that keeps the checksum right
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not match the model"):
        load_checkpoint(tmp_path / "bad.pt")


def test_resume_continues_exactly(tmp_path: Path, data) -> None:
    train, val, _ = data
    cfg = CFG.with_(max_epochs=4, dropout=0.2)
    full = train_model(train, val, cfg, device="cpu")
    path = tmp_path / "run.pt"

    class Stop(Exception):
        pass

    def stop_after_2(log) -> None:
        if log.epoch == 2:
            raise Stop

    with pytest.raises(Stop):
        train_model(train, val, cfg, device="cpu", checkpoint_path=path, callback=stop_after_2)
    assert read_checkpoint(path)["resume"]["epoch"] == 2
    resumed = train_model(train, val, cfg, device="cpu", checkpoint_path=path, resume=True)
    assert [h.epoch for h in resumed.history] == [1, 2, 3, 4]
    np.testing.assert_allclose([h.val_loss for h in resumed.history],
                               [h.val_loss for h in full.history], rtol=1e-6)
    for k, v in full.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v)
    assert read_checkpoint(path)["resume"] is None  # finished
    with pytest.raises(CheckpointError, match="finished"):
        train_model(train, val, cfg, device="cpu", checkpoint_path=path, resume=True)
    with pytest.raises(CheckpointError, match="another config"):
        train_model(train, val, cfg.with_(hidden_size=4), device="cpu", checkpoint_path=path,
                    resume=True)


def test_resume_checks_every_field_and_the_checksum(tmp_path: Path, data) -> None:
    train, val, _ = data
    cfg = CFG.with_(max_epochs=3)
    path = tmp_path / "run.pt"

    class Stop(Exception):
        pass

    def stop_after_1(log) -> None:
        raise Stop

    with pytest.raises(Stop):
        train_model(train, val, cfg, device="cpu", checkpoint_path=path, callback=stop_after_1)
    good = read_checkpoint(path)
    edits = {
        "no resume fields": lambda st: st.clear(),
        "optimizer missing": lambda st: st.pop("optimizer"),
        "string beta": lambda st: st.update(beta="0.01"),
        "negative epoch": lambda st: st.update(epoch=-1),
        "NaN lr": lambda st: st.update(lr=float("nan")),
        "best without its errors": lambda st: st["best"].pop("trans_mean_m"),
        "history of numbers": lambda st: st.update(history=[1, 2]),
        "wrong optimizer state": lambda st: st.update(optimizer={"state": {}, "param_groups": []}),
    }
    for what, edit in edits.items():
        payload = torch.load(path, weights_only=True)
        edit(payload["resume"])
        payload["checksum"] = payload_checksum(payload)
        torch.save(payload, tmp_path / "edited.pt")
        with pytest.raises(CheckpointError, match="resume section") as e:
            train_model(train, val, cfg, device="cpu", checkpoint_path=tmp_path / "edited.pt",
                        resume=True)
        assert str(tmp_path / "edited.pt") in str(e.value), what
    # one optimizer value changed by many orders of magnitude without re-stamping: refused
    payload = torch.load(path, weights_only=True)
    state = next(iter(payload["resume"]["optimizer"]["state"].values()))
    state["exp_avg_sq"].view(-1)[0] *= 1e10
    torch.save(payload, tmp_path / "flipped.pt")
    with pytest.raises(CheckpointError, match="checksum"):
        train_model(train, val, cfg, device="cpu", checkpoint_path=tmp_path / "flipped.pt",
                    resume=True)
    assert good["resume"]["epoch"] == 1


def test_no_shipped_checkpoint_matches_unrelated_data(data) -> None:
    train, _, _ = data
    assert find_shipped_checkpoint(train) is None


def test_training_curve_of_a_shipped_checkpoint(tmp_path) -> None:
    """The curve is drawn from the history a checkpoint stores; no history is a clear error."""
    from deep.checkpoint import shipped_checkpoints
    from deep.plots import plot_checkpoint, plot_training_history
    from fusionlab.errors import ValidationError

    path = plot_checkpoint(shipped_checkpoints()[0], tmp_path / "curve.png")
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 10_000
    with pytest.raises(ValidationError, match="no training history"):
        plot_training_history([], tmp_path / "empty.png")
    assert not (tmp_path / "empty.png").exists()
