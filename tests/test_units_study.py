"""Paired units, the statistical claim rules and the multi-seed study (serial and Ray)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from evaluation.claims import MethodScores, evaluate_claims
from evaluation.units import (
    UnitScores,
    UnitTable,
    concat,
    paired,
    pooled_interval,
    pooled_rmse,
    unit_rmse,
    unit_table,
)

ROOT = Path(__file__).resolve().parents[1]


def _scores(rmse: list[float], n: int = 100, dof: int = 6, group: str = "classical",
            calibrated: bool | None = True) -> UnitScores:
    """A method whose unit u has RMSE rmse[u] on every metric, over n frames."""
    r = np.asarray(rmse, dtype=np.float64)
    k = r.size
    sums = {m: r**2 * n for m in ("translation_mm", "direction_deg")}
    for m in ("rotation_deg", "roll_deg"):
        sums[m] = r**2 * n if dof == 6 else np.full(k, np.nan)
    lengths = {m: (r * 3)[:, None] for m in ("translation_mm", "rotation_deg")}  # 3 segs of r
    return UnitScores(group, calibrated, dof, np.full(k, n, dtype=np.int64), sums, lengths,
                      np.full((k, 1), 3, dtype=np.int64))


def _table(methods: dict[str, UnitScores], seeds: list[int] | None = None) -> UnitTable:
    k = next(iter(methods.values())).n.size
    seeds = seeds or [0] * k
    return UnitTable("common", tuple((s, f"r{i}") for i, s in enumerate(seeds)), (0.1,), methods)


def _ms(name: str, group: str, calibrated: bool | None = None, dof: int = 6) -> MethodScores:
    return MethodScores(name, group, calibrated, dof=dof)


def _claims(table: UnitTable) -> dict[str, object]:
    scores = [_ms(n, s.group, s.calibrated, s.dof) for n, s in table.methods.items()]
    return {c.id: c for c in evaluate_claims(scores, units=table)}


def test_pooled_and_per_unit_rmse_by_hand() -> None:
    t = _table({"a": _scores([1.0, 2.0, 2.0])})
    assert np.allclose(unit_rmse(t, "a", "translation_mm"), [1, 2, 2])
    assert pooled_rmse(t, "a", "translation_mm") == pytest.approx(math.sqrt((1 + 4 + 4) / 3))
    iv = pooled_interval(t, "a", "translation_mm")
    assert iv is not None and iv.low <= iv.value <= iv.high
    assert iv.low >= 1.0 - 1e-12 and iv.high <= 2.0 + 1e-12  # resamples of {1, 2, 2}
    assert pooled_rmse(_table({"m": _scores([1.0], dof=5)}), "m", "rotation_deg") is None


def test_beats_needs_significance_not_just_wins() -> None:
    # A half of B on every unit: 6 units, exact two-sided Wilcoxon p = 2 / 2^6 = 0.03125 < 0.05
    six = _table({"deep": _scores([0.5] * 6, group="deep", calibrated=None),
                  "evo-only": _scores([1.0, 1.1, 1.2, 1.3, 1.4, 1.5], group="single-sensor")})
    pc = paired(six, "deep", "translation_mm", "evo-only")
    assert pc is not None and pc.p_value == pytest.approx(0.03125)
    assert pc.wins_a == 6 and pc.effect == pytest.approx(1.0) and pc.verdict == "A"
    c1 = _claims(six)["C1"]
    assert c1.checks[0].passed is True and "better on 6/6" in c1.checks[0].numbers
    assert c1.checks[0].stats is not None and c1.checks[0].stats["p_value"] == pytest.approx(
        0.03125)
    # 5 units, 5 wins: p = 2 / 2^5 = 0.0625, not significant: the check fails
    five = _table({"deep": _scores([0.5] * 5, group="deep", calibrated=None),
                   "evo-only": _scores([1.0, 1.1, 1.2, 1.3, 1.4], group="single-sensor")})
    assert _claims(five)["C1"].checks[0].passed is False


def test_matches_is_non_inferiority_on_the_ratio_interval() -> None:
    base = [1.0, 1.3, 0.8, 1.1, 0.9, 1.2, 1.0, 0.7]
    cal = _scores(base)
    same = _table({"deep": _scores(base, group="deep", calibrated=None), "ekf": cal})
    worse = _table({"deep": _scores([1.1 * x for x in base], group="deep", calibrated=None),
                    "ekf": cal})
    # C3 check 3: T(deep) matches T(best calibrated classical)
    assert _claims(same)["C3"].checks[2].passed is True  # ratio exactly 1 on every unit
    assert _claims(worse)["C3"].checks[2].passed is False  # ratio 1.1 > 1.05 on every unit


def test_sub_millimetre_needs_the_whole_interval_below() -> None:
    ok = _table({"deep": _scores([0.5, 0.6, 0.7, 0.8], group="deep", calibrated=None)})
    spread = _table({"deep": _scores([0.2, 0.3, 0.4, 1.6], group="deep", calibrated=None)})
    assert _claims(ok)["C2"].checks[0].passed is True
    # pooled RMSE 0.85 mm < 1, but its interval reaches above 1 mm
    assert pooled_rmse(spread, "deep", "translation_mm") < 1.0
    assert _claims(spread)["C2"].checks[0].passed is False


def test_c5_compares_direction_with_direction() -> None:
    t = _table({"deep": _scores([0.5] * 6, group="deep", calibrated=None),
                "magnetic-only": _scores([3.0] * 6, dof=5, group="single-sensor",
                                         calibrated=None)})
    c5 = _claims(t)["C5"]
    assert c5.checks[1].what == "D(deep) beats D(magnetic-only)"
    assert c5.checks[1].passed is True


def test_concat_and_round_trip() -> None:
    a = _table({"x": _scores([1.0, 2.0]), "y": _scores([3.0, 4.0])}, seeds=[0, 0])
    b = UnitTable("common", ((1, "r0"),), (0.1,), {"x": _scores([5.0])})
    j = concat([a, b])
    assert j.units == ((0, "r0"), (0, "r1"), (1, "r0")) and j.seeds == [0, 1]
    assert np.allclose(unit_rmse(j, "x", "translation_mm"), [1, 2, 5])
    assert np.isnan(unit_rmse(j, "y", "translation_mm")[2])  # y absent from seed 1
    back = UnitTable.from_dict(json.loads(json.dumps(j.to_dict())))
    assert back.units == j.units
    for m in ("x", "y"):
        assert np.array_equal(unit_rmse(back, m, "translation_mm"),
                              unit_rmse(j, m, "translation_mm"), equal_nan=True)
    with pytest.raises(ValueError, match="appears in two tables"):
        concat([a, a])


@pytest.fixture(scope="module")
def smoke_result():  # noqa: ANN201
    from evaluation.datasets import cached_preset
    from evaluation.harness import compare

    ds = cached_preset("smoke", 0)
    return compare(ds.path, ["evo-only", "magnetic-only", "ekf"], workers=1)


def test_common_frames_are_shared_and_own_frames_match_the_pooled_scores(smoke_result) -> None:
    common, own = unit_table(smoke_result, "common"), unit_table(smoke_result, "own")
    n = [common.methods[m].n for m in common.methods]
    assert all(np.array_equal(n[0], x) for x in n)  # the same frames for every method
    for m in smoke_result.methods:
        # the own-frame table, from the per-frame errors, equals the harness's pooled RMSE
        assert pooled_rmse(own, m.name, "translation_mm") == pytest.approx(
            m.pooled.translation_mm.rmse, rel=1e-12)
        assert own.methods[m.name].n.sum() == m.pooled.n_valid
        assert np.all(common.methods[m.name].n <= own.methods[m.name].n)
    # evo-only loses frames to tracking; the common set is at most its own
    assert common.methods["ekf"].n.sum() <= own.methods["evo-only"].n.sum()


def test_results_json_carries_units_and_statistical_claims(smoke_result) -> None:
    d = smoke_result.to_dict()
    assert set(d["units"]) == {"common", "own", "tracked:evo-only", "tracked:magnetic-only"}
    t = UnitTable.from_dict(d["units"]["common"])
    assert set(t.methods) == {"evo-only", "magnetic-only", "ekf"}


def test_tracked_frames_are_the_common_frames_a_sensor_tracks(smoke_result) -> None:
    """On smoke EVO alone takes part (coverage >= 90 %), so the common frames are within those
    it tracks: its tracked table, built by another mask, must equal the common one, method by
    method and metric by metric."""
    common = unit_table(smoke_result, "common")
    tracked = unit_table(smoke_result, "tracked:evo-only")
    assert set(tracked.methods) == set(common.methods)
    for name in tracked.methods:
        np.testing.assert_array_equal(tracked.methods[name].n, common.methods[name].n)
        for metric in ("translation_mm", "direction_deg"):
            assert pooled_rmse(tracked, name, metric) == pytest.approx(
                pooled_rmse(common, name, metric), rel=1e-12)
    with pytest.raises(ValueError, match="frames must be one of"):
        unit_table(smoke_result, "tracked:ekf")


def test_a_low_coverage_sensor_is_judged_on_the_frames_it_tracks() -> None:
    """EVO alone under 90 % coverage: without its tracked table C1's checks against it lack a
    number; with it, they are paired there (and the label says so)."""
    deep = _scores([0.5] * 6, group="deep", calibrated=None)
    evo = _scores([1.0, 1.1, 1.2, 1.3, 1.4, 1.5], group="single-sensor")
    common = _table({"deep": deep, "evo-only": evo})
    tracked = UnitTable("tracked:evo-only", common.units, common.lengths_m,
                        {"deep": _scores([2.0] * 6, group="deep", calibrated=None),
                         "evo-only": evo})
    scores = [_ms("deep", "deep"), MethodScores("evo-only", "single-sensor", None, coverage=0.69)]
    without = {c.id: c for c in evaluate_claims(scores, units=common)}["C1"]
    assert without.checks[0].passed is None and "coverage 69 % < 90 %" in without.checks[0].numbers
    with_ = {c.id: c for c in evaluate_claims(scores, units=common,
                                              tracked={"tracked:evo-only": tracked})}["C1"]
    first = with_.checks[0]
    assert "evo-only, on the 69 % of frames it tracks" in first.what
    # paired on the tracked table (deep 2.0 there, worse than EVO), not on the common one (0.5)
    assert first.passed is False and "better on 0/6" in first.numbers
    # a sensor at full coverage ignores its tracked table
    full = [_ms("deep", "deep"), MethodScores("evo-only", "single-sensor", None, coverage=1.0)]
    c1 = {c.id: c for c in evaluate_claims(full, units=common,
                                           tracked={"tracked:evo-only": tracked})}["C1"]
    assert c1.checks[0].passed is True and "tracks" not in c1.checks[0].what


def test_shipped_checkpoints_and_tests_never_touch_the_final_seeds() -> None:
    import torch

    from evaluation.study import DEVELOPMENT_SEEDS, FINAL_SEEDS

    assert not set(FINAL_SEEDS) & set(DEVELOPMENT_SEEDS)
    for path in sorted((ROOT / "deep" / "checkpoints").glob("*.pt")):
        ck = torch.load(path, weights_only=True, map_location="cpu")
        seed = ck["training_data"]["generator"]["seed"]
        assert seed not in FINAL_SEEDS, f"{path.name} was trained on final seed {seed}"
    pattern = re.compile(r"seeds?\s*[=:(]\s*[\[(]?\s*(\d+)")
    for src in sorted((ROOT / "tests").glob("*.py")):
        if src.name == Path(__file__).name:
            continue
        for m in pattern.finditer(src.read_text()):
            assert int(m.group(1)) not in FINAL_SEEDS, f"{src.name} uses a final seed"


def test_parse_seeds() -> None:
    from evaluation.study import FINAL_SEEDS, parse_seeds
    from fusionlab.errors import ConfigError

    assert parse_seeds("final") == FINAL_SEEDS
    assert parse_seeds("0, 2-4") == (0, 2, 3, 4)
    for bad in ("", "x", "1,1", "-1", "3-a"):
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_ray_and_serial_give_the_same_cells() -> None:
    pytest.importorskip("ray")
    from evaluation.study import StudyCell, run_grid, summarise

    cells = [StudyCell("smoke", s, "paper", ("evo-only", "ekf")) for s in (0, 1)]
    serial = run_grid(cells, backend="serial")
    remote = run_grid(cells, backend="ray", workers=2)

    def same(r: dict) -> str:  # everything but what is measured (times, memory)
        kept = {k: v for k, v in r.items() if k not in ("wall_time_s", "peak_rss_mib")}
        kept["methods"] = {n: {k: v for k, v in m.items() if k != "fit_time_s"}
                           for n, m in r["methods"].items()}
        return json.dumps(kept, sort_keys=True)

    assert [same(r) for r in serial] == [same(r) for r in remote]
    s = summarise(serial)
    assert s.tables["common"].seeds == [0, 1]
    assert {c["a"] for c in s.comparisons} == {"ekf"}
    assert s.methods["ekf"]["common"]["translation_mm"]["n_units"] == 8


def test_the_unanchored_ekf_recovers_roll_on_smoke() -> None:
    """Roll is observable without an anchor once the magnet axis turns (EVO gives the relative
    rotation, the axis history fixes the start: a Wahba problem); the anchor only shortens the
    transient. On each smoke test part the second half's roll error is below the whole range's,
    and small on average."""
    from evaluation.datasets import cached_preset
    from evaluation.harness import compare
    from evaluation.tuning import roll_recovery  # the tuning's development check reads it too

    res = compare(cached_preset("smoke", 0).path, ["ekf-unanchored"], workers=1)
    m = res.method("ekf-unanchored")
    assert m.group == "classical-unanchored" and m.pooled is not None
    whole, late = roll_recovery(res, "ekf-unanchored")
    assert len(whole) == len(m.scores)
    assert all(b < a for a, b in zip(whole, late, strict=True))
    assert np.mean(late) < 10.0 and np.mean(whole) > 2 * np.mean(late)


def _cell(seed: int, train_seed: int, methods: dict[str, UnitScores]) -> dict:
    t = UnitTable("common", tuple((seed, f"r{i}") for i in range(next(iter(methods.values()))
                                                                   .n.size)), (0.1,), methods)
    own = UnitTable("own", t.units, t.lengths_m, methods)
    return {"cell": {"preset": "p", "seed": seed, "split": "paper", "methods": list(methods),
                     "deep": "auto", "train_seed": train_seed},
            "fingerprint": "f", "wall_time_s": 1.0,
            "n_frames": {r: 100 for _, r in t.units},
            "methods": {n: {"status": "ok", "error": None, "group": m.group,
                            "calibrated": m.calibrated} for n, m in methods.items()},
            "units": {"common": t.to_dict(), "own": own.to_dict()}}


def test_training_seed_cells_form_their_own_table() -> None:
    from evaluation.study import summarise

    deep = {"endo-vmfusenet": _scores([1.0, 2.0, 2.0], group="deep", calibrated=None)}
    main = _cell(0, 0, {**deep, "evo-only": _scores([2.0, 3.0, 3.0], group="single-sensor",
                                                        calibrated=None)})
    other = _cell(0, 1, {"endo-vmfusenet": _scores([2.0, 2.0, 2.0], group="deep",
                                                   calibrated=None)})
    s = summarise([other, main])
    assert s.tables["common"].units == ((0, "r0"), (0, "r1"), (0, "r2"))  # main grid only
    row = s.training_seeds["endo-vmfusenet"]["0"]
    assert set(row["train_seeds"]) == {"0", "1"}
    assert row["translation_mm"]["min"] == pytest.approx(math.sqrt(3.0))
    assert row["translation_mm"]["max"] == pytest.approx(2.0)
    assert len(s.cells) == 2


def test_a_study_resumes_from_its_stored_cells(tmp_path: Path) -> None:
    from evaluation.study import CellStore, StudyCell, run_grid

    store = CellStore(tmp_path / "cells")
    cells = [StudyCell("smoke", 0, "paper", ("evo-only",)),
             StudyCell("smoke", 1, "paper", ("evo-only",))]
    first = run_grid(cells[:1], backend="serial", store=store)
    assert store.path(cells[0]).is_file() and not store.path(cells[1]).exists()
    seen: list[str] = []
    both = run_grid(cells, backend="serial", store=store,
                    progress=lambda done, total, what: seen.append(what))
    assert both[0].get("reused") and not both[1].get("reused")
    assert both[0]["units"] == first[0]["units"]
    assert any("1 of 2 cells reused" in w for w in seen)
    assert store.load(StudyCell("smoke", 0, "paper", ("ekf",))) is None  # another cell


def test_an_unseen_lab_cell_tests_on_the_other_labs_recordings() -> None:
    """A study cell on the ``unseen-lab`` split runs on the preset simulated with its second lab
    and scores the second lab's recordings (``<name>-lab1``), fitted on the first lab's training
    part; a paper cell of the same seed scores the first lab's."""
    from evaluation.study import STUDY_SPLITS, StudyCell, run_cell

    assert "unseen-lab" in STUDY_SPLITS
    lab = run_cell(StudyCell("smoke", 0, "unseen-lab", ("evo-only", "ekf")))
    paper = run_cell(StudyCell("smoke", 0, "paper", ("evo-only", "ekf")))
    assert lab["n_frames"] and all(name.endswith("-lab1") for name in lab["n_frames"])
    assert not any(name.endswith("-lab1") for name in paper["n_frames"])
    assert {n.removesuffix("-lab1") for n in lab["n_frames"]} == set(paper["n_frames"])
    assert lab["fingerprint"] != paper["fingerprint"]
    assert lab["methods"]["ekf"]["status"] == "ok"
