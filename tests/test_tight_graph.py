"""``graph-batch-tight`` (baselines/tight/graph.py): the batched custom factor's Jacobian in
gtsam's tangent, the Python-driven Levenberg-Marquardt against gtsam's, accuracy on smoke, and
its benchmark rows."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from baselines.calibration.types import Calibration  # noqa: E402
from baselines.graph import GraphBatch  # noqa: E402
from baselines.tight import ArrayFitConfig, EKFTight, GraphBatchTight  # noqa: E402
from baselines.tight.graph import _levenberg_marquardt  # noqa: E402
from evaluation.bench.tight import truth_array  # noqa: E402
from fusionlab.types import Dataset  # noqa: E402


@pytest.fixture(scope="module")
def truth_graph(smoke: Dataset):
    """A smoke recording's graph under the simulator's calibration and as-built array."""
    from fusionlab.sim import PRESETS

    rec = smoke["s1-cam1"].slice_frames(0, 300)
    fuser = GraphBatchTight(calibration=Calibration.from_truth([rec]),
                            array=truth_array(PRESETS["smoke"].config))
    return rec, fuser, fuser.build(rec.stripped(), rec.gt.poses[0])


def test_the_custom_factor_jacobian_is_gtsams_tangent(truth_graph) -> None:
    """d e / d xi for ``X Exp(xi)`` (gtsam's Pose3 retraction), the analytic one against
    central differences of the factor's own error."""
    _, _, tg = truth_graph
    values = tg.values
    for j in (0, len(tg.factors) // 2, len(tg.factors) - 1):
        key = tg.factors[j].keys()[0]
        pose = values.atPose3(key)
        tg.batch.p = None
        e0, J = tg.batch.at(j, pose, values, True)
        num = np.empty_like(J)
        eps = 1e-6
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            out = []
            for s in (1.0, -1.0):
                v = gtsam.Values(values)
                v.update(key, pose.retract(s * d))
                tg.batch.p = None
                out.append(tg.batch.at(j, v.atPose3(key), v, False)[0])
            num[:, i] = (out[0] - out[1]) / (2 * eps)
        np.testing.assert_allclose(J, num, rtol=0, atol=1e-5 * np.abs(J).max())
        # and gtsam sees the same: the factor's linearization (unit noise, Huber weight 1),
        # on the pose and on the recording's background (G(0), a shared unknown)
        tg.batch.p = None
        A = tg.factors[j].linearize(values).jacobian()[0]
        np.testing.assert_allclose(A[:, :6], J, rtol=1e-9, atol=1e-12 * np.abs(J).max())
        kg = tg.factors[j].keys()[1]
        g0 = values.atVector(kg)
        num_g = np.empty((J.shape[0], 3))
        for i in range(3):
            out = []
            for s in (1.0, -1.0):
                v = gtsam.Values(values)
                v.update(kg, g0 + s * 1e-8 * np.eye(3)[i])
                tg.batch.p = None
                out.append(tg.batch.at(j, pose, v, False)[0])
            num_g[:, i] = (out[0] - out[1]) / 2e-8
        np.testing.assert_allclose(A[:, 6:], num_g, rtol=0, atol=1e-6 * np.abs(num_g).max())


def test_the_python_driven_lm_is_gtsams_lm(truth_graph) -> None:
    """The same iterations as ``gtsam.LevenbergMarquardtOptimizer`` (the same damping), to the
    same poses; gtsam's optimizer pays a copy of every pose per custom-factor callback."""
    _, _, tg = truth_graph
    n = tg.values.size()
    c0 = time.process_time()
    ours, it, e0, e1 = _levenberg_marquardt(tg.graph, tg.values, n, 3, 0.0)
    t_ours = time.process_time() - c0
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(3)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    c0 = time.process_time()
    theirs = gtsam.LevenbergMarquardtOptimizer(tg.graph, tg.values, params).optimize()
    t_gtsam = time.process_time() - c0
    assert it == 3 and e1 < e0
    assert tg.graph.error(ours) == pytest.approx(tg.graph.error(theirs), rel=1e-6)
    for i in range(0, n, 37):
        a, b = ours.atPose3(gtsam.symbol("x", i)), theirs.atPose3(gtsam.symbol("x", i))
        assert np.abs(np.asarray(a.translation()) - np.asarray(b.translation())).max() < 1e-7
    # measured on these 300 frames: 0.39 s against 0.21 s of CPU; the copy grows with the poses
    # (3000 frames and 6000 custom factors: 11 s against 0.2 s for three iterations)
    assert t_gtsam > t_ours


def test_smoke_accuracy(smoke: Dataset) -> None:
    train = smoke.parts("paper", "train")
    cfg = {"array_fit": ArrayFitConfig(max_samples=1500, rounds=2).to_dict()}
    tight = GraphBatchTight({"filter": cfg}).fit(train)
    loose = GraphBatch().fit(train)
    filt = EKFTight(cfg, calibration=tight.calibration, array=tight.array)
    sq = {"tight": [], "loose": [], "filter": []}
    for part in smoke.parts("paper", "test"):
        t0 = part.gt.poses[0]
        for name, f in (("tight", tight), ("loose", loose), ("filter", filt)):
            est = f.estimate(part.stripped(), initial_pose=t0)
            assert np.isfinite(est.trajectory.positions_m[est.valid]).all()
            e = est.trajectory.positions_m - part.gt.positions_m
            sq[name].append(np.sum(e[est.valid] ** 2, axis=1))
    rms = {k: float(np.sqrt(np.concatenate(v).mean())) for k, v in sq.items()}
    assert rms["tight"] < 0.5e-3  # regression threshold
    assert rms["tight"] < 0.8 * rms["loose"]  # measured 0.32 against 0.49 mm
    assert rms["tight"] < 1.1 * rms["filter"]


def test_bench_rows_on_the_quick_recording() -> None:
    from evaluation.bench.tight import bench_rows

    rows = bench_rows(quick=True)
    assert [r.figure.split(" (")[0].split(" on ")[0] for r in rows] == [
        "ekf-tight", "graph-batch-tight per recording",
        "custom magnetic factor, linearization per sample"]
    assert rows[0].reference == "ekf, this run" and rows[1].reference == "graph-batch, this run"
    assert all(r.value > 0 and r.ratio > 0 for r in rows)


# --- EVO's one-frame wrong matches (evo_spikes) -----------------------------------------------
def _with_spike(rec, frame: int, dp_m: np.ndarray, drot_rad: np.ndarray):
    """``rec`` with one frame's EVO pose moved (a wrong match the next frame does not keep)."""
    from scipy.spatial.transform import Rotation

    evo = rec.streams["evo"]
    v = np.array(evo.values)
    v[frame, :3] += dp_m
    v[frame, 3:7] = (Rotation.from_quat(v[frame, 3:7]) * Rotation.from_rotvec(drot_rad)).as_quat()
    return dataclasses.replace(rec, streams={**rec.streams, "evo": evo.with_(values=v)})


def test_evo_spikes_finds_the_wrong_match_and_nothing_on_a_clean_stream(smoke: Dataset) -> None:
    """A spike moves its neighbours' midpoints by half of itself: only the spike's frame is
    marked (untracked), and a clean stream, whose deviations are EVO's noise, has none at 20
    sigma; the simulator's outlier frames (truth) are what it finds on the smoke parts."""
    from baselines.tight.graph import evo_spikes
    from evaluation.bound import _resimulate_evo, simulator_source

    part = smoke.parts("paper", "test")[0]
    sig_r, sig_t = np.radians(0.025), 15e-6
    src = simulator_source(smoke.attrs)
    found_all, true_all = [], []
    for p in smoke.parts("paper", "test"):
        full = smoke.recording(p.name)
        sim = _resimulate_evo(src, src.origin(full), full)[0]
        i0 = int(np.searchsorted(np.asarray(full.gt.t), np.asarray(p.gt.t)[0]))
        true_all.append(set(np.flatnonzero(sim.outliers[i0:i0 + len(p.gt.t)]).tolist()))
        found_all.append(set(evo_spikes(p, sig_r, sig_t, 20.0)[1]))
    assert set().union(*found_all)  # the smoke parts do hold wrong matches
    for found, true in zip(found_all, true_all, strict=True):
        assert found <= true  # nothing but the simulator's outliers
    clean = next(j for j in range(50, len(part.gt.t) - 50)
                 if all(j + d not in true_all[0] for d in range(-2, 3)))
    bad = _with_spike(part, clean, np.array([2e-3, -1e-3, 1e-3]), np.zeros(3))
    out, found = evo_spikes(bad, sig_r, sig_t, 20.0)
    assert clean in found and clean - 1 not in found and clean + 1 not in found
    assert not out.streams["evo"].valid[clean] and out.streams["evo"].valid[clean + 1]
    rot = _with_spike(part, clean, np.zeros(3), np.radians([2.0, 0.0, -1.0]))
    assert clean in evo_spikes(rot, sig_r, sig_t, 20.0)[1]
    # a step EVO keeps (every frame from ``clean`` on moved) is no spike
    evo = part.streams["evo"]
    v = np.array(evo.values)
    v[clean:, :3] += np.array([2e-3, -1e-3, 1e-3])
    step = dataclasses.replace(part, streams={**part.streams, "evo": evo.with_(values=v)})
    assert not set(evo_spikes(step, sig_r, sig_t, 20.0)[1]) & {clean - 1, clean, clean + 1}


def test_a_wrong_match_is_taken_out_of_the_tight_graph(smoke: Dataset, truth_graph) -> None:
    """3 mm on one frame's EVO pose: the graph with the spike screen keeps that frame near its
    neighbours; without it (``spike_sigma`` None) the frame follows EVO's spike (a 3 mm step in
    one 25 Hz frame passes the physical-plausibility test of 4 mm). Measured: 0.512 mm at the
    frame with the screen (0.317 with the background projected per sample, which leaves the
    recording 0.098 mm RMS off against 0.082), 3.08 mm without."""
    from baselines.calibration.types import NoiseModel
    from fusionlab.sim import PRESETS

    rec, _, _ = truth_graph
    j = 150
    bad = _with_spike(rec, j, np.array([2e-3, 2e-3, -1e-3]), np.zeros(3))
    # EVO's noise as the benchmark's training part fits it (15 um, 0.025 deg per frame)
    calib = Calibration.from_truth([rec]).with_(
        noise=NoiseModel(evo_trans_m=15e-6, evo_rot_rad=float(np.radians(0.025))))
    array = truth_array(PRESETS["smoke"].config)
    err = {}
    for k in (20.0, None):
        est = GraphBatchTight({"spike_sigma": k}, calibration=calib, array=array).estimate(
            bad.stripped(), initial_pose=rec.gt.poses[0])
        err[k] = float(np.linalg.norm(est.trajectory.positions_m[j] - rec.gt.positions_m[j]))
        if k is not None:
            assert est.info["n_evo_spikes"] >= 1
    assert err[20.0] < 0.65e-3 < 1.5e-3 < err[None]


def test_the_graph_weighs_each_clock_verdict_and_reverses_a_wrong_one(smoke: Dataset,
                                                                      monkeypatch) -> None:
    """A 0.5 s magnetic clock jump on a smoke part, which the guard finds: the graph weighs the
    verdict and keeps it; handed the reversed (wrong) verdict, it stays far off with
    ``clock_hypotheses = 0`` and with the default weighs both, reverses it back and ends
    where the right verdict does (to the solver's tolerance: its start differs)."""
    from baselines.common import MagGuard
    from evaluation import faults as F
    from evaluation.scoring import frame_errors
    from fusionlab.sim import PRESETS

    rec = smoke["s1-cam3"].slice_frames(0, 300)
    part = F.FAULTS["mag-clock-jump"].inject(rec, F.fault_rng(0, "mag-clock-jump", rec.name)
                                            ).recording
    kw = {"calibration": Calibration.from_truth([rec]),
          "array": truth_array(PRESETS["smoke"].config)}

    def run(hyp):
        est = GraphBatchTight({"clock_hypotheses": hyp}, **kw).estimate(
            part.stripped(), initial_pose=part.gt.poses[0])
        err = frame_errors(est, part.gt, part.truth.m_B).translation_mm
        return est, float(np.sqrt(np.nanmean(err ** 2)))

    right, e_right = run(4)
    assert right.info["clock_tests"] == 1 and right.info["clock_jumps"] == 1
    assert right.info["clock_tests_weighed"] == 1 and right.info["clock_verdicts_reversed"] == 0
    # from here on the guard's verdict comes out reversed: a wrong one
    hindsight = MagGuard.hindsight_offsets
    monkeypatch.setattr(MagGuard, "hindsight_offsets",
                        lambda self, t, flip=(): hindsight(self, t, set(flip) ^ {0}))
    wrong, e_wrong = run(0)
    mended, e_mended = run(4)
    assert wrong.info["clock_tests_weighed"] == 0
    assert mended.info["clock_verdicts_reversed"] == 1
    assert e_wrong > 5.0 * e_right
    # to Levenberg-Marquardt's tolerance: the loose smoother's start took the wrong verdict
    # (measured 0.27666 against 0.27627 mm, final errors 4e-6 apart)
    assert e_mended == pytest.approx(e_right, rel=5e-3)
    assert mended.info["final_error"] == pytest.approx(right.info["final_error"], rel=1e-5)


def test_the_span_across_a_found_spike_is_evos_own_increment(truth_graph) -> None:
    """A spike's span (``i - 1`` to ``i + 1``, which EVO's tracker may have judged a
    relocalization) loses the relocalization error; not at the second frame, where the first
    may be the wrong match, nor where the span is another's."""
    from baselines.tight.graph import _spike_spans

    _, _, tg = truth_graph
    inp = tg.inputs
    spans = [None] * len(inp)
    rv, dp = np.array([0.01, -0.02, 0.0]), np.array([1e-3, 0.0, 0.0])
    spans[51] = (49, rv, dp, True)  # across a spike at 50
    spans[2] = (0, rv, dp, True)  # across a "spike" at 1: frame 0 has no increment into it
    spans[81] = (78, rv, dp, True)  # a two-frame loss, not a spike's span
    n = len(inp)
    spans[n - 1] = (n - 3, rv, dp, True)  # a "spike" at the second-last frame
    inp = dataclasses.replace(inp, spans=tuple(spans))
    assert bool(inp.inc_valid[49]) and bool(inp.inc_valid[52]) and not bool(inp.inc_valid[0])
    out = _spike_spans(inp, (1, 50, 80, n - 2))
    assert out.spans[51][3] is False
    np.testing.assert_array_equal(out.spans[51][1], rv)
    assert out.spans[2][3] is True and out.spans[81][3] is True and out.spans[n - 1][3] is True
    assert sum(s is not None for s in out.spans) == 4


def test_a_timing_is_weighed_on_the_readings_the_other_kept() -> None:
    """The rows of the samples both graphs have take the prior graph's reading mask, by sample
    index, whatever their order; a sample only the new graph has keeps its own screen."""
    from baselines.tight.graph import _same_readings

    rng = np.random.default_rng(5)
    used = np.ones((4, 64), bool)
    prior_used = rng.random((5, 64)) > 0.2
    prior_index = np.array([9, 3, 7, 1, 5])
    index = np.array([1, 2, 7, 9])  # sample 2 only in the new graph
    out = _same_readings(used, index, prior_used, prior_index)
    np.testing.assert_array_equal(out[0], prior_used[3])
    np.testing.assert_array_equal(out[1], used[1])
    np.testing.assert_array_equal(out[2], prior_used[2])
    np.testing.assert_array_equal(out[3], prior_used[0])
    np.testing.assert_array_equal(_same_readings(used, index, prior_used[:0], prior_index[:0]),
                                  used)


def test_the_graph_estimates_the_recordings_background_field(truth_graph) -> None:
    """A uniform field added to every reading of a recording (``v_k . B``, 3 uT along z and
    1 uT along x) is the graph's shared unknown ``G(0)``: its estimate moves by what was
    added, and the trajectory does not follow it."""
    rec, fuser, _ = truth_graph
    added = np.array([1e-6, 0.0, 3e-6])
    hall = rec.streams["hall"]
    shifted = hall.with_(values=np.asarray(hall.values) + fuser.array.vectors_W @ added)
    bad = dataclasses.replace(rec, streams={**rec.streams, "hall": shifted})
    t0 = rec.gt.poses[0]
    clean = fuser.estimate(rec.stripped(), initial_pose=t0)
    moved = fuser.estimate(bad.stripped(), initial_pose=t0)
    dg = np.asarray(moved.info["background_T"]) - np.asarray(clean.info["background_T"])
    np.testing.assert_allclose(dg, added, rtol=0, atol=0.15e-6)
    d = moved.trajectory.positions_m - clean.trajectory.positions_m
    assert float(np.sqrt(np.mean(np.sum(d ** 2, axis=1)))) < 20e-6


# --- the start and the screen at the solution ---------------------------------------------------
def test_either_start_reaches_the_same_minimum(truth_graph) -> None:
    """The loose smoother's start (``graph-batch``, a millimetre off) and the tight filter's
    (``ekf-tight``) end at the same minimum of the same graph: the final errors agree to
    1e-5 and the trajectories to a few micrometres, the loose start's cheaper."""
    rec, fuser, _ = truth_graph
    out = {}
    for start in ("graph-batch", "ekf-tight"):
        f = GraphBatchTight({"start": start}, calibration=fuser.calibration, array=fuser.array)
        out[start] = f.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
        assert out[start].info["start"] == start
        calib = f.calibration.with_(p_BM_m=f.array.p_BM_m, m_B=f.array.m_B)
        s = f._start(rec.stripped(), rec.gt.poses[0], calib).trajectory.positions_m
        out[start + " start"] = float(np.sqrt(np.mean(np.sum((s - rec.gt.positions_m) ** 2,
                                                             axis=1))))
    a, b = out["graph-batch"], out["ekf-tight"]
    assert a.info["final_error"] == pytest.approx(b.info["final_error"], rel=1e-5)
    # a worse start: measured 1.12 against 0.26 mm RMS
    assert out["graph-batch start"] > 2.0 * out["ekf-tight start"]
    d = a.trajectory.positions_m - b.trajectory.positions_m
    assert float(np.sqrt(np.mean(np.sum(d ** 2, axis=1)))) < 5e-6
    assert a.info["seconds_filter"] < b.info["seconds_filter"]


def test_the_readings_are_screened_again_at_the_solution(truth_graph, monkeypatch) -> None:
    """Two sensors read 40 uT too much over frames 100-200, and the graph starts 20 mm off
    there: the start's screen, most readings beyond 5 sigma at that start, drops the wrong
    ones, and the graph solved on them ends 0.38 mm RMS off. Screened again at its solution
    (``rescreen``), exactly the two bad sensors' readings are dropped and the graph, solved
    again, ends where the clean recording's does (measured 0.2157 against 0.2169 mm)."""
    rec, fuser, _ = truth_graph
    hall = rec.streams["hall"]
    z = np.array(hall.values, dtype=np.float64)
    rows = (hall.t > rec.evo.t[100]) & (hall.t <= rec.evo.t[200])
    z[np.ix_(rows, [10, 45])] += 40e-6
    bad = dataclasses.replace(rec, streams={**rec.streams, "hall": hall.with_(values=z)})
    t0 = rec.gt.poses[0]
    kw = {"calibration": fuser.calibration, "array": fuser.array}
    clean = GraphBatchTight(**kw).estimate(rec.stripped(), initial_pose=t0)
    start = GraphBatchTight._start

    def far_start(self, recording, initial_pose, calib):
        est = start(self, recording, initial_pose, calib)
        p = np.array(est.trajectory.positions_m)
        p[100:201, 0] += 0.02
        return dataclasses.replace(est, trajectory=dataclasses.replace(est.trajectory,
                                                                       positions_m=p))

    monkeypatch.setattr(GraphBatchTight, "_start", far_start)

    def rms(est) -> float:
        e = est.trajectory.positions_m - rec.gt.positions_m
        return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))

    screened = GraphBatchTight(**kw).estimate(bad.stripped(), initial_pose=t0)
    once = GraphBatchTight({"rescreen": 0}, **kw).estimate(bad.stripped(), initial_pose=t0)
    assert clean.info["rescreens"] == 0 and once.info["rescreens"] == 0
    assert screened.info["rescreens"] >= 1
    assert screened.info["hall_sensors_dropped"] == 2 * int(rows.sum())
    assert once.info["hall_sensors_dropped"] > screened.info["hall_sensors_dropped"]
    assert rms(screened) < 1.05 * rms(clean)
    assert rms(once) > 1.4 * rms(clean)
