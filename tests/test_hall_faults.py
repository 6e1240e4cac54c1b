"""Faults of the Hall array (``hall-*``) and the magnetic faults' raw counterparts in
evaluation/faults.py, and the tight fusers (baselines/tight/) under them, on the smoke preset
(docs/conventions.md, "Fault injection" and "Tightly coupled fusion")."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from baselines.tight import ArrayFitConfig, EKFTight, tight_measurements
from evaluation import faults as F
from fusionlab.fuser import Measurement
from fusionlab.registry import make_method
from fusionlab.types import Dataset, Recording

ARRAY_FAULTS = [n for n, f in F.FAULTS.items() if f.sensor == "hall" and not f.streaming]

#: Translation RMSE ratio (fault / clean, the four smoke test parts pooled) of the tight fusers
#: with the bad-sensor screen (the array fit of ``_FIT``), measured; a regression may add
#: MARGIN. The clean error is 0.142 mm (ekf-tight with EVO's drift states and the readings'
#: clock test, session 17; 0.150 with EVO's per-step process noise, session 16; 0.284 before
#: it, with the clocks fitted on the readings) and 0.102 mm (graph-batch-tight
#: with EVO's per-step noise and drift and the background as one unknown, session 15; 0.106
#: before them, 0.116 before its tighter prior at the initial pose), and the faults' extra
#: error weighs more: dead sensors 0.203 / 0.133 mm (0.240 in session 16, 0.407 / 0.136
#: before it), gain drift 0.362 / 0.416 mm (0.347 in session 16, 0.402 / 0.418 before it):
#: the filter's ratios rose because its clean error fell, and in session 17 the gain drift's
#: error rose a little too (the drift states follow the odometry, not the gains). The gain
#: drift is the one the shared
#: background does worse under (0.341 mm, 3.28x, with EVO's models alone; 0.337 mm, 3.20x,
#: before session 15): a drifting gain changes the readings along the background's patterns
#: over time, which the per-sample projection followed and one constant field cannot (before
#: the prior 0.175 and 0.348 mm, 1.51x and 3.01x). After the
#: onset more than half of the samples' 5-DoF solutions fail the solver's gate
#: (test_array_faults_values) and the tight fusers drop a sample whose ``mag`` is invalid.
MEASURED = {
    ("ekf-tight", "hall-dead-sensors"): 1.39, ("ekf-tight", "hall-noisy-sensor"): 1.01,
    ("ekf-tight", "hall-saturated-sensor"): 1.03, ("ekf-tight", "hall-nan-sensor"): 0.99,
    ("ekf-tight", "hall-gain-drift"): 2.75,
    ("graph-batch-tight", "hall-dead-sensors"): 1.30,
    ("graph-batch-tight", "hall-noisy-sensor"): 1.06,
    ("graph-batch-tight", "hall-saturated-sensor"): 1.01,
    ("graph-batch-tight", "hall-nan-sensor"): 0.97,
    ("graph-batch-tight", "hall-gain-drift"): 4.08,
}
MARGIN = 0.15
_FIT = {"array_fit": ArrayFitConfig(max_samples=1500, rounds=2).to_dict()}


@pytest.fixture(scope="module")
def part(smoke: Dataset) -> Recording:
    return smoke.parts("paper", "test")[0]


def _rows_changed(a, b) -> np.ndarray:
    same = np.all((a.values == b.values) | (np.isnan(a.values) & np.isnan(b.values)), axis=1)
    return ~same | (a.valid != b.valid)


# --- what the faults corrupt ------------------------------------------------------------------
@pytest.mark.parametrize("name", ARRAY_FAULTS)
def test_array_faults_corrupt_exactly_what_they_report(part: Recording, name: str) -> None:
    fault = F.FAULTS[name]
    assert fault.healthy_method == "evo-only"
    bad, corrupted = fault.inject(part, F.fault_rng(0, name, part.name))
    hall, clean = bad.streams["hall"], part.streams["hall"]
    rows = _rows_changed(hall, clean)
    assert rows.any() and np.array_equal(rows, corrupted["hall"])
    cols = np.flatnonzero(np.any((hall.values != clean.values)[rows], axis=0))
    assert len(cols) == (3 if name == "hall-dead-sensors" else 1)  # only the faulty sensors
    # the solver re-ran on exactly those samples: mag changed there and nowhere else
    mag = _rows_changed(bad.mag, part.mag)
    assert np.array_equal(corrupted["mag"], rows) and not (mag & ~rows).any()
    assert mag[rows].mean() > 0.9
    assert bad.evo is part.evo and bad.gt is part.gt
    # the flagged reference: the corrupted samples invalid in both streams, values clean
    ref = F.flagged(part, corrupted)
    assert not ref.streams["hall"].valid[rows].any() and not ref.mag.valid[rows].any()


def test_array_faults_values(part: Recording) -> None:
    rng = lambda n: F.fault_rng(0, n, part.name)  # noqa: E731
    clean = part.streams["hall"].values
    dead, c = F.hall_dead_sensors(part, rng("hall-dead-sensors"))
    z = dead.streams["hall"].values
    rows = c["hall"]
    cols = np.flatnonzero(np.any(z != clean, axis=0))
    assert np.all(z[np.ix_(rows, cols)] == 0.0) and rows[-1] and not rows[0]
    # a dead sensor's wrong readings reach the solver: more than half of its samples fail
    # its residual gate
    assert dead.mag.valid[rows].mean() < 0.5
    noisy, c = F.hall_noisy_sensor(part, rng("hall-noisy-sensor"))
    d = (noisy.streams["hall"].values - clean)[:, np.any(noisy.streams["hall"].values != clean,
                                                         axis=0)]
    assert 15e-6 < d.std() < 25e-6  # sqrt(20^2 - 1) uT added
    sat, c = F.hall_saturated_sensor(part, rng("hall-saturated-sensor"))
    zs = sat.streams["hall"].values
    col = int(np.flatnonzero(np.any(zs != clean, axis=0))[0])
    lim = np.abs(zs[:, col]).max()
    assert np.allclose(np.abs(zs[c["hall"], col]), lim)
    assert np.isclose(lim, 0.7 * np.abs(clean[:, col]).max())
    nan, c = F.hall_nan_sensor(part, rng("hall-nan-sensor"))
    assert not nan.streams["hall"].valid[c["hall"]].any()  # the data model: invalid
    assert not nan.mag.valid[c["hall"]].any()  # the solver cannot solve them
    assert np.isnan(nan.streams["hall"].values[c["hall"]]).sum() == c["hall"].sum()
    drift, c = F.hall_gain_drift(part, rng("hall-gain-drift"))
    zd = drift.streams["hall"].values
    col = int(np.flatnonzero(np.any(zd != clean, axis=0))[0])
    g = zd[:, col] / clean[:, col]
    assert g[0] == 1.0 and np.isclose(g[-1], 1.2) and np.all(np.diff(g) >= 0)


def test_resolve_refuses_a_solver_that_did_not_make_mag(part: Recording) -> None:
    """Another moment than the one that made ``mag``: the re-run does not reproduce it, so an
    array fault leaves ``mag`` as it is (reported: only ``hall`` corrupted)."""
    truth = dataclasses.replace(part.truth, magnet_moment_Am2=2 * part.truth.magnet_moment_Am2)
    other = dataclasses.replace(part, truth=truth)
    bad, c = F.hall_dead_sensors(other, F.fault_rng(0, "x", part.name))
    assert set(c) == {"hall"} and bad.mag is other.mag


def test_magnetic_faults_reach_the_readings(part: Recording) -> None:
    """Each ``mag-*`` fault's raw counterpart (its docstring): the same samples in ``hall``,
    or none where the fault is the solver's."""
    for name, same in (("mag-stuck", True), ("mag-stuck-noisy", True), ("mag-frozen", True),
                       ("mag-outage", True), ("mag-invalid-nan", True),
                       ("mag-outlier-bursts", False), ("mag-axis-flips", False)):
        bad, c = F.FAULTS[name].inject(part, F.fault_rng(0, name, part.name))
        rows = _rows_changed(bad.streams["hall"], part.streams["hall"])
        if same:
            assert np.array_equal(rows, c["hall"]) and rows.any(), name
            assert np.array_equal(c["hall"], c["mag"]), name
        else:
            assert "hall" not in c and not rows.any(), name
    bad, c = F.FAULTS["mag-outage"].inject(part, F.fault_rng(0, "mag-outage", part.name))
    assert np.array_equal(bad.streams["hall"].valid, bad.mag.valid)
    bad, c = F.FAULTS["mag-stuck"].inject(part, F.fault_rng(0, "mag-stuck", part.name))
    z = bad.streams["hall"].values[c["hall"]]
    assert np.all(z == z[0])
    # mag-stuck-noisy draws the readings' noise after the 5-DoF noise: mag as without readings
    bare = dataclasses.replace(part, streams={k: v for k, v in part.streams.items()
                                              if k != "hall"})
    a = F.mag_stuck_noisy(part, F.fault_rng(0, "s", part.name)).recording.mag
    b = F.mag_stuck_noisy(bare, F.fault_rng(0, "s", part.name)).recording.mag
    assert np.array_equal(a.values, b.values)
    jump, c = F.FAULTS["mag-clock-jump"].inject(part, F.fault_rng(0, "mag-clock-jump",
                                                                  part.name))
    assert np.array_equal(jump.streams["hall"].t, jump.mag.t)


# --- the raw readings kept or dropped ---------------------------------------------------------
def _captured(smoke: Dataset, monkeypatch, methods, faults) -> list[Dataset]:
    """The datasets ``run_faults`` hands the harness (its ``compare`` replaced by a recorder;
    the methods constructed, not fitted)."""
    import evaluation.harness as H

    seen: list[Dataset] = []

    def compare(ds, entries, split, **kw):
        seen.append(ds)
        return SimpleNamespace(methods=[])

    monkeypatch.setattr(H, "compare", compare)
    monkeypatch.setattr(F, "fit_method",
                        lambda name, ds, split, config=None: make_method(name, config))
    F.run_faults(smoke, methods, faults, workers=1)
    return seen


def test_hall_kept_only_when_a_method_reads_it(smoke: Dataset, monkeypatch) -> None:
    for methods, kept in ((("evo-only", "ekf"), False), (("ekf", "ekf-tight"), True),
                          (("graph-batch-tight",), True)):
        for faults in (["mag-outage"], ["hall-dead-sensors"]):
            seen = _captured(smoke, monkeypatch, methods, faults)
            assert len(seen) in (2, 3)  # clean, fault, flagged reference (mag-outage: self)
            for ds in seen:
                for r in ds.recordings.values():
                    assert ("hall" in r.streams) is kept, (methods, faults)
    # without the readings the array fault still reached mag (the solver re-ran on them)
    clean, bad, _ = _captured(smoke, monkeypatch, ("evo-only",), ["hall-dead-sensors"])
    name = smoke.split("paper").test[0].recording
    assert not np.array_equal(clean[name].mag.valid, bad[name].mag.valid)
    assert F.raw_streams_read([make_method("ekf"), make_method("ekf-tight")]) == ("hall",)
    assert F.raw_streams_read([make_method("ekf")]) == ()


# --- the tight fusers under the array faults --------------------------------------------------
@pytest.fixture(scope="module")
def tight(smoke: Dataset) -> EKFTight:
    return EKFTight(_FIT).fit(smoke.parts("paper", "train"))


def _pooled_mm(fuser, parts: list[Recording], truth: list[Recording]) -> float:
    e = []
    for p, t in zip(parts, truth, strict=True):
        est = fuser.estimate(p.stripped(), initial_pose=t.gt.poses[0])
        assert np.isfinite(est.trajectory.positions_m[est.valid]).all()
        assert np.isfinite(est.trajectory.quats_xyzw[est.valid]).all()
        assert est.valid.mean() > 0.9
        d = est.trajectory.positions_m - t.gt.positions_m
        e.append(np.sum(d[est.valid] ** 2, axis=1))
    return 1e3 * math.sqrt(float(np.mean(np.concatenate(e))))


def _faulted(smoke: Dataset, name: str) -> tuple[list[Recording], list[Recording]]:
    parts = smoke.parts("paper", "test")
    return [F.FAULTS[name].inject(p, F.fault_rng(0, name, p.name)).recording
            for p in parts], parts


@pytest.fixture(scope="module")
def graph(smoke: Dataset, tight: EKFTight):
    """``graph-batch-tight`` on the filter's calibrations, EVO's noise and drift fitted."""
    from baselines.tight import GraphBatchTight

    return GraphBatchTight({"filter": _FIT}, calibration=tight.calibration,
                           array=tight.array).fit(smoke.parts("paper", "train"))


@pytest.mark.parametrize("method,fault", sorted(MEASURED))
def test_tight_fusers_under_array_faults(smoke: Dataset, tight: EKFTight, graph, method: str,
                                         fault: str) -> None:
    fuser = tight if method == "ekf-tight" else graph
    bad, parts = _faulted(smoke, fault)
    ratio = _pooled_mm(fuser, bad, parts) / _pooled_mm(fuser, parts, parts)
    assert ratio < MEASURED[method, fault] + MARGIN, ratio


def test_the_bad_sensor_screen_helps_against_dead_sensors(smoke: Dataset, tight: EKFTight
                                                          ) -> None:
    """Three dead sensors (reading 0 T): the screen's two tests, the per-sensor innovation gate
    (5 sigma) and the stuck-reading run (``stuck_sensor_run`` 5), keep the filter within 1.39x
    of clean, each alone within 1.39x (the run) and 1.63x (the gate); with neither (a gate at
    1e9 sigma, no run test) the dead readings pull it to 25.9x (measured, session 18, with the
    background as states; session 17: 1.43, 1.43, 1.79 and 22.8x; session 16: 1.61,
    1.62, 1.87 and 21.7x in session 16; 1.44, 1.44, 1.54 and 11.5x before EVO's per-step noise
    halved the clean error)."""
    def variant(gate: float, run: int) -> EKFTight:
        cfg = dataclasses.replace(tight.config, sensor_gate_sigma=gate, stuck_sensor_run=run)
        return EKFTight(cfg, calibration=tight.calibration, array=tight.array,
                        evo_noise=tight.evo_noise, evo_drift=tight.evo_drift)

    untreated = variant(1e9, 0)
    bad, parts = _faulted(smoke, "hall-dead-sensors")
    clean = _pooled_mm(tight, parts, parts)
    assert _pooled_mm(untreated, parts, parts) == pytest.approx(clean, rel=1e-9)
    treated, plain = _pooled_mm(tight, bad, parts), _pooled_mm(untreated, bad, parts)
    assert treated < 1.75 * clean
    assert _pooled_mm(variant(1e9, 5), bad, parts) < 1.75 * clean  # the run test alone
    assert _pooled_mm(variant(5.0, 0), bad, parts) < 2.0 * clean  # the gate alone
    assert plain > 4.0 * clean and plain > 3.0 * treated


def test_a_stuck_sensor_is_masked_alike_in_the_batch_and_the_stream() -> None:
    """The run test on rows one at a time (the stream's) marks what the vectorised one does:
    from the reading completing a run of ``run`` identical readings on; NaN never runs."""
    from baselines.tight.filter import stuck_row, stuck_sensors

    rng = np.random.default_rng(4)
    v = rng.normal(size=(40, 5))
    v[10:30, 1] = 0.0  # dead from row 10
    v[5:8, 2] = v[5, 2]  # a run of 3: below 5
    v[20:, 3] = np.nan
    v[12:18, 4] = v[12, 4]  # a run of 6
    got = stuck_sensors(v, 5)
    want = np.zeros(v.shape, bool)
    want[14:30, 1] = True
    want[16:18, 4] = True
    np.testing.assert_array_equal(got, want)
    assert not stuck_sensors(v, 0).any()
    # with hindsight (the graph's), each run whole: from its first reading
    whole = np.zeros(v.shape, bool)
    whole[10:30, 1] = True
    whole[12:18, 4] = True
    np.testing.assert_array_equal(stuck_sensors(v, 5, hindsight=True), whole)
    np.testing.assert_array_equal(stuck_sensors(v[:13], 5, hindsight=True)[:, 4], False)
    assert not stuck_sensors(v, 0, hindsight=True).any()
    rows = []
    last, n = None, None
    for z in v:  # the stream's, as TightStream keeps it
        last, n, stuck = stuck_row(last, n, z, 5)
        rows.append(stuck)
    np.testing.assert_array_equal(np.array(rows), got)


def test_the_stream_masks_a_nan_reading_in_a_valid_row(smoke: Dataset, tight: EKFTight
                                                       ) -> None:
    """The one place a NaN reading can sit in a valid sample: a stream. One sensor NaN in
    every row from the middle on: the rows are used (not skipped) with that reading masked;
    half the row NaN: skipped."""
    part = smoke.parts("paper", "test")[1].slice_frames(0, 150)
    rec = part.stripped()
    t0 = part.gt.poses[0]

    def run(cols) -> tuple[np.ndarray, int]:
        s = tight.stream(initial_pose=t0, recording=rec)
        ms = tight_measurements(rec, s.clock)
        out = []
        for i, m in enumerate(ms):
            if m.stream == "hall" and i > len(ms) // 2 and len(cols):
                z = np.array(m.values, float)
                z[cols] = np.nan
                m = Measurement("hall", m.t, z, True)
            pose = s.push(m)
            if pose is not None and m.stream == "evo":
                out.append(np.asarray(pose.translation))
        return np.array(out), s.skipped

    ref, sk0 = run([])
    one, sk1 = run([7])
    half, sk2 = run(list(range(32)))
    assert np.isfinite(one).all() and np.isfinite(half).all()
    assert sk1 == sk0 and sk2 > sk0 + 50
    assert 0 < np.abs(one - ref).max() < 0.2e-3


def test_stream_fault_of_a_nan_reading(smoke: Dataset, tight: EKFTight) -> None:
    """``stream-hall-nan-sensor`` through ``run_stream_fault``: ``ekf-tight``'s stream masks the
    reading, nothing skipped, nothing raised; the run stays within 5 % of the clean one."""
    rec = smoke.parts("paper", "test")[1].slice_frames(0, 150)
    c = F.run_stream_fault(tight, F.FAULTS["stream-hall-nan-sensor"], [rec])
    assert c["n_exceptions"] == 0 and c["n_nan"] == 0, c["errors"]
    assert c["skipped"] == F.run_stream_fault(tight, F.FAULTS["stream-mag-zero-axis"],
                                              [rec])["skipped"] - 1
    assert 0 < c["max_diff_after_mm"] < 0.2 and c["translation_ratio"] < 1.05, c
    with pytest.raises(Exception, match="raw readings"):
        F.run_stream_fault(make_method("ekf").fit(smoke.parts("paper", "train")),
                           F.FAULTS["stream-hall-nan-sensor"], [rec])
