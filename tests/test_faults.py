"""Tests of the fault-injection benchmark (evaluation/faults.py) and of the estimators'
robustness to it (baselines: the magnetic guard, EVO jump handling, sample sanity).

Everything runs on the smoke preset (simulated once per session by ``conftest.smoke``). The
regression thresholds are the ratios measured on the smoke preset's test parts (translation
RMSE under the fault / clean, valid frames, through the harness) plus a margin; the full grid on
the benchmark is ``fusionlab faults --preset benchmark`` (reports/faults).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evaluation import faults as F
from fusionlab.types import Dataset, Recording

# --- the fault functions ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def part(smoke: Dataset) -> Recording:
    """One smoke test part (s1-cam1, 8 s, 200 frames, ~400 magnetic samples)."""
    return smoke.parts("paper", "test")[0]


def _apply(name: str, rec: Recording, seed: int = 0) -> Recording:
    return F.FAULTS[name].apply(rec, F.fault_rng(seed, name, rec.name))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    return F._runs(mask)


def test_every_fault_keeps_ground_truth_and_is_deterministic(part: Recording) -> None:
    for name, fault in F.FAULTS.items():
        if fault.streaming:
            continue
        a, b = _apply(name, part), _apply(name, part)
        assert a.gt is part.gt and a.truth is part.truth and a.name == part.name
        for k in part.streams:
            np.testing.assert_array_equal(a.streams[k].t, b.streams[k].t)
            np.testing.assert_array_equal(a.streams[k].values, b.streams[k].values)
        changed = any(not np.array_equal(a.streams[k].values, part.streams[k].values,
                                         equal_nan=True)
                      or not np.array_equal(a.streams[k].t, part.streams[k].t)
                      or not np.array_equal(a.streams[k].valid, part.streams[k].valid)
                      for k in part.streams)
        assert changed, name
        other = _apply(name, part, seed=2)
        assert any(not np.array_equal(other.streams[k].values, a.streams[k].values,
                                      equal_nan=True)
                   or not np.array_equal(other.streams[k].t, a.streams[k].t)
                   or not np.array_equal(other.streams[k].valid, a.streams[k].valid)
                   for k in part.streams), name


def test_mag_stuck_is_constant_and_flagged_valid(part: Recording) -> None:
    bad = _apply("mag-stuck", part)
    diff = np.any(bad.mag.values != part.mag.values, axis=1)
    i0 = int(np.argmax(diff))
    span = part.mag.t[-1] - part.mag.t[0]
    assert 0.39 * span <= part.mag.t[i0] - part.mag.t[0] <= 0.61 * span
    assert (bad.mag.values[i0:] == bad.mag.values[i0]).all()  # bit for bit constant
    assert bad.mag.valid[i0:].all()
    np.testing.assert_array_equal(bad.mag.values[:i0], part.mag.values[:i0])
    noisy = _apply("mag-stuck-noisy", part)
    d = np.any(noisy.mag.values != part.mag.values, axis=1)
    j0 = int(np.argmax(d))
    assert noisy.mag.valid[j0:].all()
    spread = np.std(noisy.mag.values[j0:, :3], axis=0)
    assert (spread < 1e-3).all() and (spread > 1e-4).all()  # near-constant, not identical
    assert np.allclose(np.linalg.norm(noisy.mag.values[j0:, 3:6], axis=1), 1.0)


def test_mag_frozen_repeats_samples_exactly(part: Recording) -> None:
    bad = _apply("mag-frozen", part)
    rep = np.r_[False, np.all(bad.mag.values[1:] == bad.mag.values[:-1], axis=1)]
    runs = [r for r in _runs(rep) if r[1] - r[0] > 5]
    assert len(runs) == 3
    for a, b in runs:
        assert bad.mag.valid[a:b].all()
        length = part.mag.t[b - 1] - part.mag.t[a]
        assert 0.5 <= length <= 0.66  # 8 % of an 8-s part
    assert not np.all(part.mag.values[1:] == part.mag.values[:-1], axis=1).any()


def test_mag_clock_jump_shifts_every_magnetic_clock_stream(part: Recording) -> None:
    bad = _apply("mag-clock-jump", part)
    d = bad.mag.t - part.mag.t
    i0 = int(np.argmax(d > 0))
    assert i0 > 0 and np.allclose(d[i0:], 0.5) and (d[:i0] == 0).all()
    for k in ("hall", "mag_quality"):
        np.testing.assert_array_equal(bad.streams[k].t, bad.mag.t)
    np.testing.assert_array_equal(bad.mag.values, part.mag.values)
    np.testing.assert_array_equal(bad.evo.t, part.evo.t)


def test_mag_outlier_bursts_and_axis_flips(part: Recording) -> None:
    bad = _apply("mag-outlier-bursts", part)
    off = np.linalg.norm(bad.mag.values[:, :3] - part.mag.values[:, :3], axis=1)
    runs = _runs(off > 5e-3)
    assert len(runs) == 4
    for a, b in runs:
        assert 18 <= b - a <= 22 and bad.mag.valid[a:b].all()
        assert 0.010 < np.median(off[a:b]) < 0.035
    flips = _apply("mag-axis-flips", part)
    dot = np.sum(flips.mag.values[:, 3:6] * part.mag.values[:, 3:6], axis=1)
    flipped = dot < -0.999
    assert len(_runs(flipped)) == 3 and flips.mag.valid[flipped].all()
    np.testing.assert_array_equal(flips.mag.values[:, :3], part.mag.values[:, :3])


def test_invalid_samples_hold_garbage(part: Recording) -> None:
    mag = _apply("mag-invalid-nan", part)
    newly = part.mag.valid & ~mag.mag.valid
    assert 0.06 < newly.mean() < 0.14
    garbage = mag.mag.values[newly]
    assert (~np.isfinite(garbage)).any() and (np.abs(garbage[np.isfinite(garbage)]) >= 0).all()
    assert (np.abs(garbage) == 1e6).any() and (garbage == 0).any()
    np.testing.assert_array_equal(mag.mag.values[mag.mag.valid], part.mag.values[mag.mag.valid])
    evo = _apply("evo-invalid-nan", part)
    lost = part.evo.valid & ~evo.evo.valid
    assert 0.02 < lost.mean() < 0.08
    assert not (lost[1:] & lost[:-1]).any()  # isolated frames
    outage = _apply("mag-outage", part)
    runs = _runs(part.mag.valid & ~outage.mag.valid)
    assert len(runs) == 1
    a, b = runs[0]
    assert np.isnan(outage.mag.values[a:b]).all()
    assert 1.1 <= part.mag.t[b - 1] - part.mag.t[a] <= 1.21  # 15 % of 8 s


def test_evo_faults(part: Recording) -> None:
    loss = _apply("evo-loss-30s", part)
    runs = _runs(part.evo.valid & ~loss.evo.valid)
    assert len(runs) == 1
    a, b = runs[0]
    assert np.isnan(loss.evo.values[a:b]).all()
    assert 0.69 * 8.0 <= part.evo.t[b - 1] - part.evo.t[a] + 0.04 <= 0.71 * 8.0
    moved = np.linalg.norm(loss.evo.values[b:, :3] - part.evo.values[b:, :3], axis=1)
    assert 1e-4 < np.median(moved) < 5e-3  # relocalized with an error of a few mm at most
    jumps = _apply("evo-silent-jumps", part)
    np.testing.assert_array_equal(jumps.evo.valid, part.evo.valid)
    step = np.linalg.norm(np.diff(jumps.evo.values[:, :3], axis=0), axis=1)
    clean = np.linalg.norm(np.diff(part.evo.values[:, :3], axis=0), axis=1)
    big = np.flatnonzero(step - clean > 0.015)
    assert len(big) == 3
    frozen = _apply("evo-frozen", part)
    rep = np.r_[False, np.all(frozen.evo.values[1:] == frozen.evo.values[:-1], axis=1)]
    assert len([r for r in _runs(rep) if r[1] - r[0] > 5]) == 3
    assert frozen.evo.valid[rep].all()


def test_injection_touches_only_the_test_parts(smoke: Dataset) -> None:
    ds = F.inject_faults(smoke, "paper", F.FAULTS["mag-stuck"], seed=0)
    for a, b in zip(smoke.parts("paper", "train"), ds.parts("paper", "train"), strict=True):
        np.testing.assert_array_equal(a.mag.values, b.mag.values)
        np.testing.assert_array_equal(a.evo.values, b.evo.values, strict=True)
    for a, b in zip(smoke.parts("paper", "test"), ds.parts("paper", "test"), strict=True):
        assert not np.array_equal(a.mag.values, b.mag.values, equal_nan=True)
        np.testing.assert_array_equal(a.gt.positions_m, b.gt.positions_m)
    jump = F.inject_faults(smoke, "paper", F.FAULTS["mag-clock-jump"], seed=0)
    for a, b in zip(smoke.parts("paper", "test"), jump.parts("paper", "test"), strict=True):
        assert len(b.mag) < len(a.mag)  # the shifted samples past the part's end are cut


# --- the attainable reference (a perfect detector) ---------------------------------------------

#: Faults that only flag samples invalid: the fault run is their own reference.
FLAGGING = ("mag-outage", "mag-invalid-nan", "hall-nan-sensor", "evo-invalid-nan")


def test_every_fault_says_which_samples_it_corrupted(part: Recording) -> None:
    for name, fault in F.FAULTS.items():
        if fault.streaming:
            continue
        bad, corrupted = fault.inject(part, F.fault_rng(0, name, part.name))
        assert corrupted and all(m.any() for m in corrupted.values()), name
        for k, m in corrupted.items():
            assert m.dtype == bool and m.shape == (len(part.streams[k]),), (name, k)
        ref = F.flagged(part, corrupted)
        for k, s in part.streams.items():  # flagged: validity cleared, nothing else changed
            np.testing.assert_array_equal(ref.streams[k].t, s.t)
            np.testing.assert_array_equal(ref.streams[k].values, s.values)
            np.testing.assert_array_equal(ref.streams[k].valid,
                                          s.valid & ~corrupted.get(k, np.zeros(len(s), bool)))


def test_flagged_mag_stuck_has_exactly_the_stuck_samples_invalid(part: Recording) -> None:
    for name in ("mag-stuck", "mag-stuck-noisy"):
        bad, corrupted = F.FAULTS[name].inject(part, F.fault_rng(0, name, part.name))
        stuck = np.any(bad.mag.values != part.mag.values, axis=1)
        i0 = int(np.argmax(stuck))
        assert i0 > 0 and stuck[i0:].all()  # stuck from the onset to the end of the part
        ref = F.flagged(part, corrupted)
        np.testing.assert_array_equal(ref.mag.valid, part.mag.valid & ~stuck)
        assert not ref.mag.valid[i0:].any() and (ref.mag.valid[:i0] == part.mag.valid[:i0]).all()
        assert ref.evo is part.evo and set(corrupted) == {"mag", "hall"}  # the raw counterpart


def test_clock_jump_and_frame_changes_flag_their_first_sample_only(part: Recording) -> None:
    _, jump = F.FAULTS["mag-clock-jump"].inject(part, F.fault_rng(0, "mag-clock-jump", part.name))
    assert {k: int(m.sum()) for k, m in jump.items()} == {k: 1 for k in jump}
    assert "mag" in jump
    _, rel = F.FAULTS["evo-silent-jumps"].inject(part, F.fault_rng(0, "evo-silent-jumps",
                                                                   part.name))
    assert int(rel["evo"].sum()) == 3


def test_flags_only_detects_the_faults_that_are_their_own_reference(smoke: Dataset) -> None:
    for name, fault in F.FAULTS.items():
        if fault.streaming:
            continue
        faulted = F.inject_faults(smoke, "paper", fault, seed=0)
        reference = F.inject_faults(smoke, "paper", fault, seed=0, flag=True)
        assert F.flags_only(faulted, reference, "paper") == (name in FLAGGING), name


def test_reference_of_a_flagging_fault_equals_its_fault_run(smoke: Dataset) -> None:
    """The shortcut is sound: a method on the flagged copy (clean values behind the invalid
    flags) returns exactly what it returns on the fault (garbage behind them)."""
    from evaluation.harness import MethodEntry, compare

    base = F.trimmed_to_test(smoke, "paper")
    fuser = F.Prefitted(F.fit_method("ekf", smoke, "paper"))
    for name in ("mag-outage", "evo-invalid-nan"):
        rmse = []
        for flag in (False, True):
            ds = F.inject_faults(base, "paper", F.FAULTS[name], seed=0, flag=flag)
            res = compare(ds, [MethodEntry.from_fuser(fuser, "ekf", group="classical")],
                          "paper", workers=1)
            rmse.append(res.methods[0].pooled.translation_mm.rmse)
        assert rmse[0] == rmse[1], name


def _cell(ratio: float, reference: float | None, *, t: float = 2.0, n_nan: int = 0,
          status: str = "ok") -> dict[str, object]:
    return {"translation_ratio": ratio, "reference_translation_ratio": reference,
            "translation_rmse_mm": t, "n_nan": n_nan, "n_exceptions": 0, "status": status}


def test_attainable_aim_rule() -> None:
    assert F.attainable_aim(None) == F.attainable_aim(math.nan) == F.RATIO_AIM == 1.5
    assert F.attainable_aim(1.2) == 1.5
    assert F.attainable_aim(1.65) == pytest.approx(1.815)

    def judge(cell: dict[str, object]) -> tuple[bool, bool]:
        c = F._verdict(cell, 4.35, True)
        return c["passed"], c["passed_plain"]

    assert judge(_cell(1.4, 1.0)) == (True, True)
    assert judge(_cell(1.67, 1.65)) == (True, False)  # a perfect detector gets 1.65x
    assert judge(_cell(1.81, 1.65)) == (True, False)
    assert judge(_cell(1.82, 1.65)) == (False, False)  # more than 10 % above it
    assert judge(_cell(1.67, 1.2)) == (False, False)  # the detector reaches 1.5x: 1.5x it is
    assert judge(_cell(1.67, None)) == (False, False)
    assert judge(_cell(1.2, 1.0, t=5.0)) == (False, False)  # worse than the healthy sensor
    assert judge(_cell(1.2, 1.0, n_nan=3)) == (False, False)
    assert judge(_cell(1.7, 1.65, status="partial")) == (False, False)
    c = F._verdict(_cell(1.67, 1.65), 4.35, True)
    assert c["checks"]["ratio_ok"] is False and c["checks"]["attainable_ok"] is True
    single = F._verdict(_cell(1.2, 1.0, t=9.0), 4.35, False)  # a single sensor: no healthy bar
    assert single["passed"] and "beats_healthy_sensor" not in single["checks"]
    d = {"cells": {"a": {"ekf": F._verdict(_cell(1.67, 1.65), 4.35, True),
                         "ukf": F._verdict(_cell(1.67, 1.2), 4.35, True),
                         "evo-only": F._verdict(_cell(3.0, 3.0), None, False),
                         "deep": {"status": "n/a"}},
                   "b": {"ekf": F._verdict(_cell(1.1, None), None, True)}}}
    assert F.aim_counts(d) == {"fused_cells": 3, "miss_plain_aim": 2, "miss_attainable_aim": 1}


# --- the estimators under the faults ----------------------------------------------------------

#: The registered configurations' ratios and their margin live in the library (the same check
#: is a tuning trial's constraint): evaluation.faults.SMOKE_RATIOS, SMOKE_MARGIN.
MEASURED = F.SMOKE_RATIOS
MARGIN = F.SMOKE_MARGIN
GRID_METHODS = ("evo-only", "magnetic-only", "ekf", "graph-batch", "graph-isam2")
GRID_FAULTS = F.SMOKE_FAULTS


@pytest.fixture(scope="module")
def grid(smoke: Dataset) -> F.FaultResults:
    """The harness run (in this process) of the grid above on the smoke preset."""
    return F.run_faults(smoke, GRID_METHODS, GRID_FAULTS, workers=1)


@pytest.mark.parametrize("method,fault", sorted(MEASURED))
def test_fault_regression(grid: F.FaultResults, method: str, fault: str) -> None:
    c = grid.cell(fault, method)
    assert c["status"] == "ok" and c["n_exceptions"] == 0, c.get("errors")
    assert c["n_nan"] == 0
    assert c["coverage"] > 0.9
    assert c["translation_ratio"] < MEASURED[method, fault] + MARGIN, c
    assert c["translation_rmse_mm"] <= c["healthy_translation_rmse_mm"], c


def test_fault_grid_report(grid: F.FaultResults, tmp_path) -> None:
    d = grid.to_dict()
    assert d["format"] == F.FAULTS_FORMAT
    json.dumps(d, allow_nan=False)
    text = F.render_markdown(d)
    assert "| mag-stuck |" in text and "ekf" in text
    assert d["version"] == 2 and d["reference_slack"] == 1.1
    counts = d["summary"]
    assert counts == F.aim_counts(d) and counts["fused_cells"] == 3 * len(GRID_FAULTS)
    assert (f"| plain: ratio <= 1.5 | {counts['miss_plain_aim']} of {counts['fused_cells']} |"
            in text)
    assert f"{counts['miss_attainable_aim']} of {counts['fused_cells']} |" in text
    assert "## Attainable reference" in text and "### The plain 1.5x aim" in text
    for fault in GRID_FAULTS:
        for method in GRID_METHODS:
            c = grid.cell(fault, method)
            assert c["reference"] == ("self" if fault in FLAGGING else "flagged")
            assert c["detection_gap"] == pytest.approx(
                c["translation_ratio"] / c["reference_translation_ratio"])
            if fault in FLAGGING:
                assert c["reference_translation_ratio"] == c["translation_ratio"]
    # a perfect detector on a stuck sensor: the magnetic-only method's reference is near clean
    assert grid.cell("mag-stuck", "magnetic-only")["reference_translation_ratio"] < 1.2
    # the single-sensor references: a magnetic fault breaks magnetic-only, not evo-only
    assert grid.cell("mag-stuck", "magnetic-only")["translation_ratio"] > 2.0
    assert grid.cell("mag-stuck", "evo-only")["translation_ratio"] == pytest.approx(1.0)


# --- the streaming forms ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def causal_fusers(smoke: Dataset) -> dict[str, object]:
    return {name: F.fit_method(name, smoke, "paper") for name in ("ekf", "ukf", "graph-isam2")}


@pytest.mark.parametrize("kind", [f[0] for f in F.STREAM_FAULTS if f[1] != "hall"])
@pytest.mark.parametrize("method", ["ekf", "ukf", "graph-isam2"])
def test_streams_skip_bad_samples(smoke: Dataset, causal_fusers: dict[str, object],
                                  method: str, kind: str) -> None:
    """A zero axis, a zero quaternion, a 1e6 m position, a 3-value sample, a NaN sample flagged
    valid: skipped and counted, never raised; every later output equals the run without it."""
    rec = smoke.parts("paper", "test")[1].slice_frames(0, 120)
    c = F.run_stream_fault(causal_fusers[method], F.FAULTS[kind], [rec], at=0.4)
    assert c["n_exceptions"] == 0, c["errors"]
    assert c["n_nan"] == 0
    assert c["skipped"] is not None and c["skipped"] >= 1
    assert c["max_diff_after_mm"] < 1e-6
    assert math.isfinite(c["translation_rmse_mm"])


def test_batch_estimate_skips_implausible_valid_samples(smoke: Dataset,
                                                        causal_fusers: dict[str, object]) -> None:
    """A valid sample at 1e6 m is representable in a Recording: the batch forms skip it too."""
    import dataclasses

    rec = smoke.parts("paper", "test")[1].slice_frames(0, 120)
    values = rec.mag.values.copy()
    values[50, :3] = 1e6
    bad = dataclasses.replace(rec, streams={**rec.streams, "mag": rec.mag.with_(values=values)})
    for name in ("ekf", "graph-isam2"):
        fuser = causal_fusers[name]
        e = fuser.estimate(bad.stripped(), initial_pose=rec.gt.poses[0])
        ref = fuser.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
        assert e.info["skipped"] == 1
        assert np.isfinite(e.trajectory.positions_m).all()
        assert np.abs(e.trajectory.positions_m - ref.trajectory.positions_m).max() < 2e-4


# --- the command ------------------------------------------------------------------------------


def test_cli_writes_the_three_files(tmp_path) -> None:
    from fusionlab_cli import main

    out = tmp_path / "faults"
    args = ["faults", "--out", str(out), "--methods", "evo-only,ekf", "--faults",
            "mag-stuck,stream-mag-zero-axis", "--workers", "1", "--stream-recordings", "1",
            "--quiet"]
    assert main(args) == 0
    for name in ("results.json", "report.md", "faults.png"):
        assert (out / name).is_file(), name
    d = json.loads((out / "results.json").read_text())
    assert d["format"] == "fusionlab-faults"
    assert d["cells"]["mag-stuck"]["ekf"]["n_exceptions"] == 0
    assert main(args) == 0  # a previous fault report is refreshed
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("not a report")
    assert main(["faults", "--out", str(other), "--methods", "ekf", "--quiet"]) == 2
    assert (other / "keep.txt").read_text() == "not a report"
    assert main(["faults", "--out", str(tmp_path / "x"), "--faults", "nope"]) == 2
