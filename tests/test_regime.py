"""The regime map: cells on Ray equal the serial ones, a run resumes from its stored cells, each
cell's winner and margin equal an independent computation from its unit tables, bad input is a
ConfigError (exit code 2 from the command line).

Everything runs on the ``smoke`` preset (2x2 grid: EVO drift x EVO tracking losses) with
classical methods, seeded; the deep method's per-cell training once, with a 1 s budget.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as sps

from evaluation.study import CellStore
from evaluation.sweeps import RegimePlan, cell_decision, regime_cells, run_regime
from evaluation.units import MIN_COVERAGE, UnitScores, UnitTable
from fusionlab.errors import ConfigError
from fusionlab_cli import main

ARGS = ["regime", "--x", "evo-drift", "--y", "evo-losses", "--x-values", "1,3",
        "--y-values", "1,4", "--methods", "evo-only,magnetic-only,ekf", "--preset", "smoke",
        "--backend", "serial", "--workers", "1", "--quiet"]
PLAN = RegimePlan("evo-drift", (1.0, 3.0), "evo-losses", (1.0, 4.0),
                  ("evo-only", "magnetic-only", "ekf"), preset="smoke")
#: what differs between two runs of the same cell: times, and whether it was reused
_MEASURED = {"wall_time_s", "fit_time_s", "reused", "train_seconds", "seconds_per_epoch"}


def _numbers(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _numbers(v) for k, v in d.items() if k not in _MEASURED}
    if isinstance(d, list):
        return [_numbers(v) for v in d]
    return d


@pytest.fixture(scope="module")
def mapped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """The 2x2 smoke map run once by the command line, serially: (report folder, cell store,
    results.json)."""
    root = tmp_path_factory.mktemp("regime")
    out, cells = root / "out", root / "cells"
    assert main([*ARGS, "--out", str(out), "--cells-dir", str(cells)]) == 0
    return out, cells, json.loads((out / "results.json").read_text())


def test_the_map_is_written_with_its_command_and_every_cell(mapped) -> None:
    out, cells, d = mapped
    assert d["format"] == "fusionlab-regime" and d["run"]["backend"] == "serial"
    assert sorted(p.name for p in out.iterdir()) == [".fusionlab-report.json", "regime.png",
                                                     "report.md", "results.json"]
    assert (out / "regime.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "fusionlab regime --x evo-drift --y evo-losses" in report
    assert "## Winner in translation" in report and "## Winner in rotation" in report
    assert [(c["x_value"], c["y_value"]) for c in d["cells"]] == [(1, 1), (3, 1), (1, 4), (3, 4)]
    assert len(list(cells.iterdir())) == 4
    # the factors reached the simulator: a different dataset per cell, fewer frames tracked
    # with 4x the losses, and more drift: evo-only's error grows with the drift factor
    assert len({c["dataset"]["fingerprint"] for c in d["cells"]}) == 4
    by = {(c["x_value"], c["y_value"]): c for c in d["cells"]}
    assert by[(1, 4)]["evo_tracked"] < by[(1, 1)]["evo_tracked"]
    evo = {k: c["methods"]["evo-only"]["own"]["translation_mm"]["value"] for k, c in by.items()}
    assert evo[(3, 1)] > evo[(1, 1)] and evo[(3, 4)] > evo[(1, 4)]
    for c in d["cells"]:
        for m in c["methods"].values():
            t = m["common"]["translation_mm"]
            assert 0 < t["low"] <= t["value"] <= t["high"]
        # magnetic-only has no rotation, so it never wins it
        assert c["decisions"]["rotation_deg"]["winner"] != "magnetic-only"


def test_ray_and_serial_give_the_same_cells(mapped) -> None:
    pytest.importorskip("ray")
    _, _, serial = mapped
    ray = run_regime(PLAN, backend="ray", workers=2)
    assert ray["run"]["backend"] == "ray"
    assert json.dumps(_numbers(ray["cells"]), sort_keys=True) == \
        json.dumps(_numbers(serial["cells"]), sort_keys=True)


def test_the_same_command_resumes_from_every_stored_cell(mapped, monkeypatch) -> None:
    out, cells, first = mapped
    import evaluation.sweeps.regime as R

    def must_not_run(*a: Any, **k: Any) -> None:
        raise AssertionError("a stored cell was run again")

    monkeypatch.setattr(R, "run_regime_cell", must_not_run)
    assert main([*ARGS, "--out", str(out), "--cells-dir", str(cells), "--force"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["run"]["cells_reused"] == 4 and all(c["reused"] for c in again["cells"])
    assert _numbers(again["cells"]) == _numbers(first["cells"])
    assert "4 of 4 cells reused" in (out / "report.md").read_text()
    # a cell of another plan is not found in the store
    store = CellStore(cells)
    other = RegimePlan("evo-drift", (1.0, 3.0), "evo-losses", (1.0, 4.0), ("evo-only",),
                       preset="smoke").checked()
    assert all(store.load(c) is None for c in regime_cells(other))
    assert all(store.load(c) is not None for c in regime_cells(PLAN.checked()))


def _independent(cell: dict, metric: str) -> dict:
    """Winner, runner-up, paired ratio and p-value from the cell's unit tables, by hand."""
    common, own = cell["units"]["common"], cell["units"]["own"]
    frames = cell["test_frames"]
    pooled, per_unit = {}, {}
    for name, m in common["methods"].items():
        cov = sum(own["methods"][name]["n"]) / frames
        ss = np.array([np.nan if v is None else v for v in m["sum_sq"][metric]])
        n = np.array(m["n"], dtype=float)
        if cov < MIN_COVERAGE or not np.isfinite(ss).any():
            continue
        pooled[name] = math.sqrt(np.nansum(ss) / n[np.isfinite(ss)].sum())
        per_unit[name] = np.sqrt(ss / n)
    ranked = sorted(pooled, key=pooled.get)
    w, r = ranked[0], ranked[1]
    log_ratio = np.log(per_unit[r] / per_unit[w])
    return {"winner": w, "runner_up": r, "winner_rmse": pooled[w],
            "ratio": math.exp(float(np.mean(log_ratio))),
            "p": float(sps.wilcoxon(log_ratio).pvalue)}


def test_winner_and_margin_equal_an_independent_computation(mapped) -> None:
    _, _, d = mapped
    for cell in d["cells"]:
        for metric in ("translation_mm", "rotation_deg"):
            got, want = cell["decisions"][metric], _independent(cell, metric)
            assert (got["winner"], got["runner_up"]) == (want["winner"], want["runner_up"])
            assert got["winner_rmse"] == pytest.approx(want["winner_rmse"], rel=1e-12)
            assert got["margin"]["ratio"]["value"] == pytest.approx(want["ratio"], rel=1e-12)
            assert got["margin"]["p_value"] == pytest.approx(want["p"], rel=1e-12)
            # 4 test recordings: no two-sided signed-rank test reaches 5 %, every cell a tie
            assert got["verdict"] == "tie" and not got["significant"]


def _table(rmse: dict[str, list[float]]) -> UnitTable:
    """A common-frame table of per-unit RMSE (100 frames per unit)."""
    k = len(next(iter(rmse.values())))
    methods = {name: UnitScores("classical", True, 6, np.full(k, 100),
                                {"translation_mm": 100 * np.square(np.array(v))},
                                {}, np.zeros((k, 0), dtype=np.int64))
               for name, v in rmse.items()}
    return UnitTable("common", tuple((0, f"r{i}") for i in range(k)), (), methods)


def test_a_consistent_margin_is_significant_and_a_contradicted_one_is_not() -> None:
    rng = np.random.default_rng(3)
    base = rng.uniform(1.0, 2.0, 12)
    t = _table({"a": list(base), "b": list(1.3 * base), "c": list(2.0 * base)})
    dec = cell_decision(t, ["a", "b", "c"], "translation_mm")
    assert dec["winner"] == "a" and dec["runner_up"] == "b"
    assert dec["margin"]["ratio"]["value"] == pytest.approx(1.3)
    assert dec["significant"] and dec["verdict"] == "winner"
    assert cell_decision(t, ["b", "c"], "translation_mm")["winner"] == "b"  # candidates only
    # pooled RMSE favours "big" (one recording dominates it), the recordings favour "small"
    t = _table({"big": [1.0] * 11 + [10.0], "small": [1.2] * 11 + [12.0]})
    t2 = _table({"small": [0.5] * 11 + [20.0], "big": [1.0] * 11 + [10.0]})
    assert cell_decision(t, ["big", "small"], "translation_mm")["verdict"] == "winner"
    dec = cell_decision(t2, ["big", "small"], "translation_mm")
    assert dec["winner"] == "big" and dec["verdict"] == "runner-up" and not dec["significant"]
    assert cell_decision(t, [], "translation_mm") is None


@pytest.mark.parametrize("change, match", [
    (dict(x="drift"), "factor"),
    (dict(y="evo-drift"), "must differ"),
    (dict(x_values=(-1.0, 1.0)), "outside"),
    (dict(y_values=(1.0, 1.0)), "repeat"),
    (dict(y="mag-axis", y_values=(0.0, 2.0)), "simulates the same data"),
    (dict(methods=("evo-only", "no-such-method")), "no-such-method"),
    (dict(methods=("ekf", "ekf")), "twice"),
    (dict(preset="no-such-preset"), "preset"),
    (dict(deep_training="once"), "deep training"),
    (dict(deep_budget_s=0.0), "budget"),
    (dict(deep_epochs=0), "epochs"),
    (dict(deep_epochs=2.5), "epochs"),
    (dict(seed=-1), "seed"),
])
def test_bad_factors_values_and_options_are_config_errors(change: dict, match: str) -> None:
    base = dict(x="evo-drift", x_values=(1.0, 3.0), y="evo-losses", y_values=(1.0, 4.0),
                methods=("evo-only",), preset="smoke")
    with pytest.raises(ConfigError, match=match):
        RegimePlan(**{**base, **change}).checked()


def test_bad_input_on_the_command_line_is_exit_code_2_without_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    for bad in (["--x", "bogus"], ["--x-values", "1,a"], ["--y", "mag-axis", "--y-values", "0,2"],
                ["--deep-training", "sometimes"]):
        args = list(ARGS)
        for flag, value in zip(bad[::2], bad[1::2], strict=True):
            if flag in args:
                args[args.index(flag) + 1] = value
            else:
                args += [flag, value]
        assert main([*args, "--out", str(out), "--cells-dir", str(tmp_path / "c")]) == 2
        err = capsys.readouterr().err
        assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "c").exists()


def test_the_deep_method_is_retrained_in_each_cell_within_its_budget(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    plan = RegimePlan("evo-drift", (2.0,), "evo-losses", (1.0,),
                      ("evo-only", "endo-vmfusenet-anchored"), preset="smoke",
                      deep_training="per-value", deep_budget_s=1.0)
    d = run_regime(plan, backend="serial", workers=1)
    (cell,) = d["cells"]
    m = cell["methods"]["endo-vmfusenet-anchored"]
    assert m["status"] == "ok" and m["group"] == "deep"
    assert m["training"]["train_frames"] > 0 and m["training"]["epochs_run"] >= 1
    facts = d["deep_methods"]["endo-vmfusenet-anchored"]
    assert facts["training"] == "per-value" and facts["budget_s"] == 1.0
    from evaluation.sweeps.regime import write_regime_report

    report = write_regime_report(d, tmp_path / "out").read_text()
    assert "at most 1 s of training per cell" in report and "## Deep training per cell" in report


def test_a_pretrained_deep_method_is_labelled_and_a_missing_one_reported(monkeypatch) -> None:
    import evaluation.sweeps.regime as R

    def unavailable(plan, *a: Any, **k: Any) -> None:
        plan.status, plan.error = "unavailable", "not implemented here: no deep"

    monkeypatch.setattr(R, "_prepare_model", unavailable)
    plan = RegimePlan("evo-drift", (1.0,), "evo-losses", (1.0,),
                      ("evo-only", "endo-vmfusenet-anchored"), preset="smoke",
                      deep_training="pretrained")
    d = run_regime(plan, backend="serial", workers=1)
    (cell,) = d["cells"]
    assert cell["methods"]["endo-vmfusenet-anchored"]["status"] == "unavailable"
    assert cell["methods"]["evo-only"]["status"] == "ok"
    assert "NOT retrained" in d["deep_methods"]["endo-vmfusenet-anchored"]["note"]
    assert any("unavailable" in n for n in d["run"]["notes"])
    assert cell["decisions"]["translation_mm"]["winner"] == "evo-only"


def test_an_epoch_cap_replaces_the_time_cap_and_keys_the_cells(tmp_path: Path) -> None:
    """``deep_epochs`` alone: no time cap, the cap in every cell's key, the training stopped
    at it and said in the report; without it a cell's key is the one stored before there
    was an epoch cap (a resumed map still finds its cells)."""
    pytest.importorskip("torch")
    from evaluation.sweeps.regime import regime_cells, write_regime_report

    base = dict(x="evo-drift", x_values=(2.0,), y="evo-losses", y_values=(1.0,),
                methods=("evo-only", "endo-vmfusenet-anchored"), preset="smoke")
    capped = RegimePlan(**base, deep_epochs=2).checked()
    assert capped.deep_budget_s is None and capped.deep_epochs == 2
    (cell,) = regime_cells(capped)
    assert cell.key_fields()["deep_epochs"] == 2 and cell.key_fields()["deep_budget_s"] is None
    (plain,) = regime_cells(RegimePlan(**base).checked())
    assert "deep_epochs" not in plain.key_fields() and plain.key_fields() != cell.key_fields()
    both = RegimePlan(**base, deep_epochs=2, deep_budget_s=30.0).checked()
    assert both.deep_budget_s == 30.0
    d = run_regime(capped, backend="serial", workers=1)
    m = d["cells"][0]["methods"]["endo-vmfusenet-anchored"]
    assert m["status"] == "ok" and 1 <= m["training"]["epochs_run"] <= 2
    assert d["protocol"]["deep_epochs"] == 2
    assert d["deep_methods"]["endo-vmfusenet-anchored"]["epochs_cap"] == 2
    report = write_regime_report(d, tmp_path / "out").read_text()
    assert "at most 2 epochs of training per cell" in report
    assert "budget 2 epochs of training per cell" in report
