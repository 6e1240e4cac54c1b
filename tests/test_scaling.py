"""Learning curves (evaluation/scaling.py, evaluation/datasets.py scaling_splits, fusionlab
scaling): the splits keep one validation and test set, the budgets scale, the summary's gap
equals an independent computation from the unit tables, a stored run resumes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fusionlab.errors import ConfigError


@pytest.fixture(scope="module")
def smoke2(tmp_path_factory):
    """The smoke preset with 2 takes and the learning-curve splits, in a private cache."""
    from evaluation.datasets import cached_preset

    d = tmp_path_factory.mktemp("scaling-cache")
    return d, cached_preset("smoke", 0, directory=d, takes=2, scaling=(0.5, 1.0, 2.0))


def test_splits_share_validation_and_test_and_scale_the_training_part(smoke2) -> None:
    _, cached = smoke2
    ds = cached.dataset
    x05, x1, x2 = (ds.split(n) for n in ("x0.5", "x1", "x2"))
    paper = ds.split("paper")
    assert x05.test == x1.test == x2.test and x05.validation == x1.validation == x2.validation
    # the fixed test set is the paper split's test part of the first take only
    assert {p.recording for p in x1.test} == {p.recording for p in paper.test
                                              if "-t" not in p.recording}
    assert len(x2.train) == 2 * len(x1.train) and len(x05.train) * 2 == len(x1.train)
    # 1/2 of the recordings keeps every stomach and every camera
    names = [p.recording for p in x05.train]
    assert {n.split("-")[0] for n in names} == {p.recording.split("-")[0] for p in x1.train}
    assert {n.split("-")[1] for n in names} == {p.recording.split("-")[1] for p in x1.train}
    # whole training parts: each kept part is the paper split's part of that recording
    assert set(x05.train) <= set(x1.train) and set(x1.train) <= set(paper.train)


def test_sizes_and_budgets() -> None:
    from evaluation.datasets import parse_sizes, takes_for_sizes
    from evaluation.scaling import epoch_budget

    assert parse_sizes("4, 0.25,1") == (0.25, 1.0, 4.0)
    assert takes_for_sizes((0.25, 1.0, 16.0)) == 16
    for bad in ("", "0", "1.5", "0.3", "a", "1,1", "-2"):
        with pytest.raises(ConfigError):
            parse_sizes(bad)
    b = {f: dict(epoch_budget(f)) for f in (0.25, 1.0, 4.0, 16.0)}
    assert b[1.0] == {"max_epochs": 80, "patience": 20, "lr_patience": 6}
    assert b[0.25]["max_epochs"] == 320 and b[0.25]["patience"] == 80
    # samples seen: 4x gets a quarter of the epochs; 16x the floor of 10
    assert b[4.0]["max_epochs"] == 20 and b[16.0]["max_epochs"] == 10
    assert b[16.0]["patience"] == 3 and b[16.0]["lr_patience"] == 2


def test_scaling_run_summary_and_resume(smoke2, tmp_path, monkeypatch) -> None:
    from evaluation import scaling as SC
    from evaluation.study import CellStore
    from evaluation.units import UnitTable, unit_rmse

    cache, _ = smoke2
    monkeypatch.setenv("FUSIONLAB_CACHE", str(cache))
    plan = SC.ScalingPlan(preset="smoke", seed=0, sizes=(0.5, 1.0, 2.0),
                          deep_methods=("endo-vmfusenet",), classical_methods=("ekf",),
                          train_seeds=(0, 1), seeded_up_to=1.0, epochs=1)
    store = CellStore(tmp_path / "cells")
    d = SC.run_scaling(plan, backend="serial", store=store)
    sizes = {row["size"]: row for row in d["sizes"]}
    assert sorted(sizes) == [0.5, 1.0, 2.0]
    frames = {f: sizes[f]["methods"]["endo-vmfusenet"]["train_frames"] for f in sizes}
    assert frames[0.5] * 2 == frames[1.0] and frames[2.0] == 2 * frames[1.0]
    assert sizes[0.5]["methods"]["endo-vmfusenet"]["train_seeds"] == [0, 1]
    assert sizes[2.0]["methods"]["endo-vmfusenet"]["train_seeds"] == [0]
    for row in sizes.values():
        for m in row["methods"].values():
            t = m["translation_mm"]
            assert 0 < t["low"] <= t["value"] <= t["high"]
    # the gap at 1x from the unit tables, independently: the geometric mean of the per-recording
    # RMSE ratios, each training seed paired with ekf on the same recordings
    cells = [c for c in (store.load(c) for c in SC.scaling_cells(plan))
             if c["cell"]["split"] == "x1"]
    main = next(c for c in cells if not c["cell"].get("train_seed"))
    ekf = unit_rmse(UnitTable.from_dict(main["units"]["own"]), "ekf", "translation_mm")
    logs = [np.log(unit_rmse(UnitTable.from_dict(c["units"]["own"]), "endo-vmfusenet",
                             "translation_mm") / ekf) for c in cells]
    expect = math.exp(float(np.mean(np.concatenate(logs))))
    got = sizes[1.0]["methods"]["endo-vmfusenet"]["ratio_to_best"]["translation_mm"]
    assert got["ratio"]["value"] == pytest.approx(expect, rel=1e-9)
    assert got["n_units"] == 2 * len(ekf)
    # written, and resumed: the same plan again runs nothing
    report = SC.write_scaling_report(d, tmp_path / "out")
    assert "Learning curves" in report.read_text()
    assert json.loads((tmp_path / "out" / "results.json").read_text())["plan"]["epochs"] == 1
    again = SC.run_scaling(plan, backend="serial", store=store)
    assert all(c.get("reused") for c in again["cells"])
    # a report of what is stored names the cells that are not
    store.path(SC.scaling_cells(plan)[-1]).unlink()
    part = SC.run_scaling(plan, backend="serial", store=store, stored_only=True)
    assert len(part["missing_cells"]) == 1 and 2.0 not in {r["size"] for r in part["sizes"]}
