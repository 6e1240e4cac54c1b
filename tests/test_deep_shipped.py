"""The shipped Endo-VMFuseNet checkpoints on the benchmark they were trained for.

Three things are checked on ``simulate_preset("benchmark", seed=0)`` (about 10-20 s to
simulate): the simulator still produces the data the checkpoints were trained on (same generator,
content within `fusionlab.provenance.RTOL`; if not,
retrain them with the commands in ``deep/checkpoints/README.md``); ``fusionlab compare`` finds
each for its configuration; and their accuracy on the test part (20 recordings x 1000 frames,
each anchored at its first ground-truth pose) holds: regression thresholds a few per cent above
the measured values, and, for the anchored model, a win over both single-sensor methods,
computed here on the same frames (calibrated on the training split, as in ``compare``).
"""

from __future__ import annotations

import pytest

from deep.bench import accuracy
from deep.checkpoint import shipped_checkpoints
from deep.fuser import EndoVMFuseNet
from deep.provider import find_shipped_checkpoint, match_checkpoint
from deep.variants import VARIANTS
from fusionlab.provenance import generator_identity
from fusionlab.types import Dataset

pytest.importorskip("fusionlab.sim.presets")

#: variant -> translation mm / rotation deg / direction deg RMSE thresholds, about 4-7 % above
#: the measured 5.30 / 7.55 / 6.26, 2.49 / 4.11 / 3.18 (the anchored network), 3.22 / 104 /
#: 27.9 and, on the raw Hall readings, 5.36 / 7.57 / 6.25; the unanchored network has no rotation
#: threshold: without the anchor roll is a guess
THRESHOLDS = {"endo-vmfusenet": (5.6, 8.0, 6.6), "endo-vmfusenet-anchored": (2.6, 4.4, 3.4),
              "endo-vmfusenet-unanchored": (3.4, None, 30.0),
              "endo-vmfusenet-hall": (5.65, 8.0, 6.6)}
#: file -> (config it must be found for, thresholds): each variant's shipped checkpoint
SHIPPED = {v.shipped: (v.config, *THRESHOLDS[v.name]) for v in VARIANTS.values()}


@pytest.fixture(scope="module")
def bench_data() -> Dataset:
    from fusionlab.sim import simulate_preset

    return simulate_preset("benchmark", seed=0)


@pytest.fixture(scope="module")
def scores(bench_data: Dataset) -> dict[str, dict[str, float]]:
    tests = bench_data.parts("paper", "test")
    out = {}
    for path in shipped_checkpoints():
        if path.name in SHIPPED:
            out[path.name] = accuracy(EndoVMFuseNet.from_checkpoint(path), tests)
    return out


def _single_sensor(name: str, ds: Dataset) -> dict[str, float]:
    from fusionlab.registry import make_method

    method = make_method(name).fit(ds.parts("paper", "train") + ds.parts("paper", "validation"))
    return accuracy(method, ds.parts("paper", "test"))


def test_checkpoints_match_the_simulated_benchmark(bench_data: Dataset) -> None:
    """By generator and content within tolerance (not by bytes: another machine's rounding
    must not make the shipped networks unusable)."""
    names = {p.name for p in shipped_checkpoints()}
    assert set(SHIPPED) <= names
    gen = generator_identity(bench_data.attrs)
    train = bench_data.parts("paper", "train")
    for name, (config, *_) in SHIPPED.items():
        path = next(p for p in shipped_checkpoints() if p.name == name)
        verdict = match_checkpoint(path, train, generator=gen, config=config)
        assert verdict.matches, (f"{verdict.describe()}: retrain it "
                                 "(deep/checkpoints/README.md)")
        found = find_shipped_checkpoint(train, config=config, generator=gen)
        assert found is not None and found.name == name


def test_shipped_accuracy_holds(scores: dict[str, dict[str, float]]) -> None:
    for name, (_, t_mm, r_deg, d_deg) in SHIPPED.items():
        s = scores[name]
        assert s["valid_frames"] == s["frames"] == 20000
        assert s["trans_rmse_mm"] < t_mm, (name, s)
        assert s["dir_rmse_deg"] < d_deg, (name, s)
        if r_deg is not None:
            assert s["rot_rmse_deg"] < r_deg, (name, s)


def test_anchored_model_beats_both_single_sensors(bench_data: Dataset,
                                                  scores: dict[str, dict[str, float]]) -> None:
    """In translation (measured 2.49 mm against 2.98 and 4.35) and, against magnetic-only, in
    the direction of the magnet axis (3.18 against 4.06 deg)."""
    deep = scores[VARIANTS["endo-vmfusenet-anchored"].shipped]
    for name in ("magnetic-only", "evo-only"):
        ref = _single_sensor(name, bench_data)
        assert deep["trans_rmse_mm"] < 0.95 * ref["trans_rmse_mm"], (name, deep, ref)
        if name == "magnetic-only":
            assert deep["dir_rmse_deg"] < 0.95 * ref["dir_rmse_deg"], (name, deep, ref)
