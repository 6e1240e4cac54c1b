"""Training data known by what generated them, content compared with a float64 tolerance, and
checkpoints that carry a checksum (fusionlab.provenance, deep.provider.match_checkpoint)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from deep.checkpoint import Checkpoint, load_checkpoint, read_checkpoint, save_checkpoint
from deep.config import DeepConfig
from deep.data import recordings_fingerprint
from deep.model import EndoVMFuseNetModel
from deep.provider import find_checkpoint, match_checkpoint
from deep.train import training_data_record
from fusionlab.errors import CheckpointError
from fusionlab.provenance import (
    RTOL,
    canonical,
    compare_signatures,
    config_hash,
    content_signature,
    generator_identity,
    generator_mismatch,
)
from fusionlab.sim import SimConfig, simulate_preset
from fusionlab.types import Dataset, Recording

TINY = DeepConfig(hidden_size=8)


def perturbed(rec: Recording, rel: float, seed: int) -> Recording:
    """Every float array of ``rec`` changed by ``rel`` relative: values multiplied by
    (1 +- rel) with random signs, timestamps by (1 + rel) (streams that share a clock keep
    sharing it)."""
    rng = np.random.default_rng(seed)

    def jitter(a: np.ndarray) -> np.ndarray:
        return np.asarray(a) * (1.0 + rel * rng.choice([-1.0, 1.0], size=np.shape(a)))

    streams = {k: dataclasses.replace(s, t=s.t * (1.0 + rel), values=jitter(s.values))
               for k, s in rec.streams.items()}
    gt = rec.gt
    assert gt is not None
    q = jitter(gt.quats_xyzw)
    gt = dataclasses.replace(gt, t=gt.t * (1.0 + rel), positions_m=jitter(gt.positions_m),
                             quats_xyzw=q / np.linalg.norm(q, axis=1, keepdims=True))
    return dataclasses.replace(rec, streams=streams, gt=gt)


@pytest.fixture(scope="module")
def changed() -> Dataset:
    """The smoke preset with one simulator parameter changed: the clock's jitter."""
    from fusionlab.sim.presets import PRESETS

    cfg = PRESETS["smoke"].config
    clock = dataclasses.replace(cfg.clock, jitter_rms_s=cfg.clock.jitter_rms_s * 1.5)
    return simulate_preset("smoke", seed=0, config=dataclasses.replace(cfg, clock=clock))


def _tiny_checkpoint(directory: Path, ds: Dataset, name: str = "tiny.pt") -> Path:
    train, val = ds.parts("paper", "train"), ds.parts("paper", "validation")
    model = EndoVMFuseNetModel(TINY)
    ck = Checkpoint(model, TINY, 0.01, ds.fingerprint(), recordings_fingerprint(train),
                    recordings_fingerprint(val), recordings_fingerprint(train + val),
                    training_data=training_data_record(train, val, generator_identity(ds.attrs)))
    return save_checkpoint(directory / name, ck)


def test_simulated_data_carry_their_generator(smoke: Dataset, changed: Dataset) -> None:
    gen = generator_identity(smoke.attrs)
    assert gen is not None and gen["preset"] == "smoke" and gen["seed"] == 0
    assert generator_identity(simulate_preset("smoke", seed=0).attrs) == gen
    other = generator_identity(changed.attrs)
    assert other is not None and other["config_hash"] != gen["config_hash"]
    assert "config_hash" in (generator_mismatch(gen, other) or "")
    assert generator_mismatch(gen, None) is None  # imported data: the content decides
    assert generator_identity({"generator": "x"}) is None


def test_config_hash_is_immune_to_rounding_but_not_to_a_parameter() -> None:
    cfg = SimConfig()
    bumped = dataclasses.replace(cfg.clock, rate_hz=cfg.clock.rate_hz * (1 + 1e-15))
    assert config_hash(dataclasses.replace(cfg, clock=bumped)) == config_hash(cfg)
    moved = dataclasses.replace(cfg.clock, rate_hz=cfg.clock.rate_hz * (1 + 1e-6))
    assert config_hash(dataclasses.replace(cfg, clock=moved)) != config_hash(cfg)
    assert canonical(np.float64(0.1) + np.float64(0.2)) == canonical(0.3)
    with pytest.raises(TypeError):
        canonical(object())


def test_every_array_perturbed_by_1e_12_still_matches(smoke: Dataset) -> None:
    train = smoke.parts("paper", "train")
    stored = content_signature(train)
    moved = [perturbed(r, 1e-12, i) for i, r in enumerate(train)]
    assert recordings_fingerprint(moved) != recordings_fingerprint(train)  # other bytes
    diff = compare_signatures(stored, content_signature(moved))
    assert diff.within_tolerance, diff.describe()
    assert 0.0 < diff.max_rel < 1e-10
    far = [perturbed(r, 1e-7, i) for i, r in enumerate(train)]
    diff = compare_signatures(stored, content_signature(far))
    assert not diff.within_tolerance and diff.max_rel > 10 * RTOL
    assert "relative" in diff.describe() and "recording" in diff.describe()


def test_one_simulator_parameter_changed_does_not_match(smoke: Dataset,
                                                        changed: Dataset) -> None:
    a, b = smoke.parts("paper", "train"), changed.parts("paper", "train")
    diff = compare_signatures(content_signature(a), content_signature(b))
    assert not diff.within_tolerance, diff.describe()


def test_structural_differences_are_named(smoke: Dataset) -> None:
    train = smoke.parts("paper", "train")
    stored = content_signature(train)
    assert "lacks" in compare_signatures(stored, content_signature(train[1:])).describe()
    shorter = [train[0].slice_frames(0, len(train[0]) - 1)] + train[1:]
    assert "shape" in compare_signatures(stored, content_signature(shorter)).describe()


def test_a_checkpoint_is_found_by_generator_and_tolerance(tmp_path: Path, smoke: Dataset,
                                                          changed: Dataset) -> None:
    path = _tiny_checkpoint(tmp_path, smoke)
    gen = generator_identity(smoke.attrs)
    train = smoke.parts("paper", "train")
    exact = match_checkpoint(path, train, generator=gen, config=TINY)
    assert exact.matches and exact.how == "fingerprint"
    # fit(train) gets training + validation together: the checkpoint's val_fraction is carved
    split = smoke.split("paper")
    ends = {p.recording: p.t_end for p in split.validation}
    whole = [smoke[p.recording].slice_time(p.t_start, ends[p.recording]) for p in split.train]
    v = match_checkpoint(path, whole, generator=gen, config=TINY)
    assert v.matches and v.how == "tolerance", v.describe()
    moved = [perturbed(r, 1e-12, i) for i, r in enumerate(train)]
    found, verdicts = find_checkpoint(moved, generator=gen, config=TINY, directories=[tmp_path])
    assert found == path and verdicts[0].how == "tolerance", verdicts[0].describe()
    # another configuration of the same network is never a match
    assert not match_checkpoint(path, train, generator=gen, config=DeepConfig()).matches
    # one simulator parameter changed: refused by the generator, and by the content alone
    other = changed.parts("paper", "train")
    v = match_checkpoint(path, other, generator=generator_identity(changed.attrs), config=TINY)
    assert not v.matches and "config_hash" in v.reason
    v = match_checkpoint(path, other, generator=None, config=TINY)
    assert not v.matches and "differs by up to" in v.reason or "validity" in v.reason


def test_checkpoint_checksum_refuses_an_edited_tensor(tmp_path: Path, smoke: Dataset) -> None:
    path = _tiny_checkpoint(tmp_path, smoke)
    ck = load_checkpoint(path)  # a clean file loads
    assert ck.training_data is not None
    payload = read_checkpoint(path)
    key = next(iter(payload["state_dict"]))
    payload["state_dict"][key] = payload["state_dict"][key].clone()
    payload["state_dict"][key].view(-1)[0] += 1e-3
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(tmp_path / "edited.pt")
    del payload["checksum"]
    torch.save(payload, tmp_path / "stripped.pt")
    with pytest.raises(CheckpointError, match="no checksum"):
        read_checkpoint(tmp_path / "stripped.pt")


def test_the_shipped_checkpoints_record_their_generator() -> None:
    from deep.checkpoint import shipped_checkpoints

    for path in shipped_checkpoints():
        p = read_checkpoint(path)  # verifies the checksum
        gen = p["training_data"]["generator"]
        assert gen["generator"] == "fusionlab.sim" and gen["preset"] == "benchmark"
        assert gen["seed"] == 0 and p["version"] == 2
