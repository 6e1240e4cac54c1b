"""Tests of the fault detectors the classical fusers share (baselines/common.py) and of their use
in the factor graphs (baselines/graph/): each fires on its fault and stays quiet on clean data.

Synthetic streams (exact motion, known faults) and the smoke preset's parts (seconds).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.calibration import clock_for
from baselines.calibration.types import Calibration
from baselines.common import EvoTrack, gap_continuous, prepare, recording_measurements
from evaluation import faults as F
from fusionlab.types import Dataset, Recording

# --- EVO: a dropout of a few frames is not a relocalization -----------------------------------

RATE_HZ = 25.0
OMEGA = np.array([0.1, -0.2, 0.3])  # rad/s, body frame
VEL = np.array([0.01, 0.004, -0.006])  # m/s, body frame


def _twist_poses(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body poses in V under a constant body twist: times, rotations (n, 3, 3), positions."""
    t = np.arange(n) / RATE_HZ
    R = np.zeros((n, 3, 3))
    p = np.zeros((n, 3))
    step = Rotation.from_rotvec(OMEGA / RATE_HZ).as_matrix()
    R[0] = np.eye(3)
    for i in range(1, n):
        R[i] = R[i - 1] @ step
        p[i] = p[i - 1] + R[i - 1] @ (VEL / RATE_HZ)
    return t, R, p


def _spans(t: np.ndarray, R: np.ndarray, p: np.ndarray, lost: set[int]
           ) -> tuple[EvoTrack, list[tuple[int, int, bool]]]:
    """Feed frames to an EvoTrack (frames in ``lost`` untracked): (track, [(a, b, lost)])."""
    track = EvoTrack()
    out = []
    for i in range(len(t)):
        tracked = i not in lost
        _, span = track.step(float(t[i]), R[i] if tracked else None, p[i] if tracked else None)
        if span is not None:
            out.append((span[0], i, span[3]))
    return track, out


def test_gap_continuous_on_exact_motion() -> None:
    t, R, p = _twist_poses(12)
    dR, dp = R[4].T @ R[6], R[4].T @ (p[6] - p[4])
    assert gap_continuous(OMEGA, VEL, dR, dp, t[6] - t[4], 1)
    # a relocalization error of the size the simulator's cameras make (1 deg, 0.6 mm) fails
    err = Rotation.from_rotvec(np.radians([1.0, 0.0, 0.0])).as_matrix()
    assert not gap_continuous(OMEGA, VEL, err @ dR, dp, t[6] - t[4], 1)
    assert not gap_continuous(OMEGA, VEL, dR, dp + [6e-4, 0, 0], t[6] - t[4], 1)
    # too long a gap, or no rate before it: never a dropout
    dR3, dp3 = R[4].T @ R[8], R[4].T @ (p[8] - p[4])
    assert not gap_continuous(OMEGA, VEL, dR3, dp3, t[8] - t[4], 3)
    assert not gap_continuous(None, None, dR, dp, t[6] - t[4], 1)


def test_evo_track_dropouts_and_relocalizations() -> None:
    t, R, p = _twist_poses(60)
    # single and double dropouts, also back to back: no relocalization error
    track, spans = _spans(t, R, p, {10, 20, 21, 24})
    assert [(a, b) for a, b, _ in spans] == [(9, 11), (19, 22), (23, 25)]
    assert not any(lost for _, _, lost in spans)
    assert track.n_dropouts == 3 and track.segment == 1
    # EVO relocalized after the gap with an error (its frame V moved): a relocalization
    E = Rotation.from_rotvec(np.radians([0.0, 1.5, 0.0])).as_matrix()
    R2, p2 = R.copy(), p.copy()
    R2[11:] = E @ R[11:]
    p2[11:] = (E @ (p[11:] - p[11]).T).T + p[11] + [1e-3, 0.0, 0.0]
    track, spans = _spans(t, R2, p2, {10})
    assert spans == [(9, 11, True)] and track.n_dropouts == 0
    # a real tracking loss (10 frames): always a relocalization
    track, spans = _spans(t, R, p, set(range(30, 40)))
    assert spans == [(29, 40, True)] and track.n_dropouts == 0


@pytest.fixture(scope="module")
def calib(smoke: Dataset) -> Calibration:
    return Calibration.from_truth(list(smoke.recordings.values()))


def _track(rec: Recording, calib: Calibration) -> EvoTrack:
    prep = prepare(rec, calib)
    evo = prep.evo
    R = evo.poses_V.rotation.as_matrix()
    p = np.asarray(evo.poses_V.translation)
    track = EvoTrack()
    for i in range(len(evo.t)):
        ok = bool(evo.frame_valid[i])
        track.step(float(evo.t[i]), R[i] if ok else None, p[i] if ok else None)
    return track


def test_dropouts_found_in_evo_invalid_frames_not_in_clean_evo(smoke: Dataset,
                                                               calib: Calibration) -> None:
    """The simulator's own tracking losses last 0.2 s and more (5+ frames): never a dropout.
    Single invalid frames (evo-invalid-nan) mostly are."""
    fault = F.FAULTS["evo-invalid-nan"]
    found = gaps = 0
    for rec in smoke.parts("paper", "test"):
        assert _track(rec, calib).n_dropouts == 0
        bad = fault.apply(rec, F.fault_rng(0, fault.name, rec.name))
        inj = int((rec.evo.valid & ~bad.evo.valid).sum())
        found += _track(bad, calib).n_dropouts
        gaps += inj
    assert gaps > 10
    assert found >= 0.7 * gaps  # measured 0.9 on the benchmark's training parts


def test_graph_spans_across_dropouts_carry_no_relocalization(smoke: Dataset,
                                                             calib: Calibration) -> None:
    from baselines.graph import GraphConfig, graph_inputs

    rec = smoke.parts("paper", "test")[0]
    fault = F.FAULTS["evo-invalid-nan"]
    bad = fault.apply(rec, F.fault_rng(0, fault.name, rec.name))
    inp = graph_inputs(prepare(bad, calib), GraphConfig())
    spans = [s for s in inp.spans if s is not None]
    assert spans and sum(not s[3] for s in spans) >= 0.7 * len(spans)
    assert all(math.isfinite(float(np.sum(s[1]) + np.sum(s[2]))) for s in spans)


# --- the magnetic guard: a stuck output, its onset, and the take-back -------------------------

P_BM = np.array([0.0005, -0.0002, -0.012])


def _guard_run(stuck_at: float | None, noise_m: float, outliers: tuple[float, ...] = ()
               ) -> tuple[object, list[float], int]:
    """A capsule moving at 10 mm/s (EVO exact); magnetic samples at 50 Hz with 1 mm noise, from
    ``stuck_at`` s on stuck at the magnet's position then plus ``noise_m``; samples at the
    times in ``outliers`` (s after the onset) 2.5 mm off the stuck value. Returns the guard and
    the times of the samples it let through, and the number of samples."""
    from baselines.common import MagGuard

    rng = np.random.default_rng(7)
    guard = MagGuard(P_BM, 1e-3)
    v = np.array([0.01, 0.0, 0.0])
    used: list[float] = []
    t_mag = 0.0
    stuck_p = None
    n = 0
    for i in range(int(12 * RATE_HZ)):
        t = i / RATE_HZ
        guard.frame(t, np.eye(3), v * t)
        batch = []
        while t_mag <= t + 1e-9:
            p = v * t_mag + P_BM + rng.normal(0.0, 1e-3, 3)
            if stuck_at is not None and t_mag >= stuck_at:
                if stuck_p is None:
                    stuck_p = v * t_mag + P_BM
                p = stuck_p + rng.normal(0.0, noise_m, 3)
                if any(abs(t_mag - stuck_at - o) < 1e-6 for o in outliers):
                    p = stuck_p + np.array([2.5e-3, 0.0, 0.0])
            batch.append((t_mag, p))
            n += 1
            t_mag = round(t_mag + 0.02, 9)
        used += [s[0] for s in guard.samples(batch)]
    return guard, used, n


def test_guard_finds_a_stuck_output_and_its_onset() -> None:
    guard, used, _ = _guard_run(5.0, 0.5e-3, outliers=(0.3, 0.64))
    assert len(guard.stuck_runs) == 1
    onset, found = guard.stuck_runs[0]
    assert 5.0 < found < 7.0  # found within 2 s
    # a sample beyond the radius inside the run (a noisy stuck output) does not end it
    assert 4.7 <= onset <= 5.02
    assert max(t for t in used if t > 4.0) <= found + 1e-9  # nothing used after it is found


def test_guard_is_quiet_on_a_moving_output() -> None:
    guard, used, n = _guard_run(None, 0.0)
    assert guard.stuck_runs == [] and guard.counters["stuck_dropped"] == 0
    assert len(used) == n


def test_isam2_takes_back_the_stuck_samples(smoke: Dataset, calib: Calibration) -> None:
    """mag-stuck-noisy: the factors of the samples between the stuck run's onset and its
    detection are removed from iSAM2 (the batch API and the stream alike); none on clean
    data."""
    from baselines.calibration import clock_for
    from baselines.common import recording_measurements
    from baselines.graph import GraphISAM2

    fault = F.FAULTS["mag-stuck-noisy"]
    fuser = GraphISAM2(calibration=calib)
    n_taken = 0
    for rec in smoke.parts("paper", "test")[:2]:
        t0 = rec.gt.poses[0]
        clean = fuser.estimate(rec.stripped(), initial_pose=t0)
        assert clean.info["mag_factors_taken_back"] == 0
        bad = fault.apply(rec, F.fault_rng(0, fault.name, rec.name)).stripped()
        e = fuser.estimate(bad, initial_pose=t0)
        n_taken += e.info["mag_factors_taken_back"]
        assert np.isfinite(e.trajectory.positions_m).all()
        stream = fuser.stream(initial_pose=t0, recording=bad)
        out = [p for m in recording_measurements(bad, clock_for(calib, bad))
               if (p := stream.push(m)) is not None]
        assert stream.counters["mag_factors_taken_back"] == e.info["mag_factors_taken_back"]
        np.testing.assert_allclose(np.array([p.translation for p in out]),
                                   e.trajectory.positions_m, atol=1e-10)
    assert n_taken > 0


@pytest.fixture(scope="module")
def dropout_calib(smoke: Dataset) -> Calibration:
    return Calibration.from_truth(list(smoke.recordings.values()))


def test_ekf_replays_evo_dropouts_without_relocalization(
        smoke: Dataset, dropout_calib: Calibration) -> None:
    """Single invalid EVO frames (evo-invalid-nan) are replayed as dropouts, not bridged as
    relocalizations; the simulator's own losses (5+ frames) stay bridges; stream = batch."""
    from baselines.filters import EKF

    fault = F.FAULTS["evo-invalid-nan"]
    calib = dropout_calib
    fuser = EKF(calibration=calib)
    for rec in smoke.parts("paper", "test")[:2]:
        t0 = rec.gt.poses[0]
        clean = fuser.estimate(rec.stripped(), initial_pose=t0)
        bad = fault.apply(rec, F.fault_rng(0, fault.name, rec.name)).stripped()
        e = fuser.estimate(bad, initial_pose=t0)
        gaps = int((rec.evo.valid & ~bad.evo.valid).sum())
        assert e.info["replays"] - clean.info["replays"] >= 0.7 * gaps
        assert e.info["bridges"] - clean.info["bridges"] <= 0.3 * gaps
        assert np.isfinite(e.trajectory.positions_m).all()
        stream = fuser.stream(initial_pose=t0, recording=bad)
        out = [p for m in recording_measurements(bad, clock_for(calib, bad))
               if (p := stream.push(m)) is not None]
        np.testing.assert_allclose(np.array([p.translation for p in out]),
                                   e.trajectory.positions_m, atol=1e-9)


def _clock_test_run(jump_s: float, fake_s: float, judge: object = None
                    ) -> tuple[object, np.ndarray, np.ndarray]:
    """A capsule moving at 10 mm/s (EVO exact), magnetic samples at 50 Hz with 0.2 mm noise and
    a 0.3 s step in their timestamps at 4 s: with ``jump_s`` 0 a dropout (14 samples lost),
    else the clock jumping by ``jump_s`` (nothing lost). For ``fake_s`` s after the step the
    positions are those of ``0.28`` s earlier (a solver error that looks like a jump). Returns
    the guard, the causal correction of each sample it let through and the time stamps.
    ``judge``: the guard's :attr:`~baselines.common.MagGuard.judge`."""
    from baselines.common import MagGuard

    rng = np.random.default_rng(3)
    guard = MagGuard(P_BM, 1e-3)
    guard.judge = judge
    v = np.array([0.01, 0.0, 0.0])
    stream = []  # (time stamp, position), released at the first frame at or after the stamp
    for k in range(int(12 * 50)):
        t_true = k * 0.02
        if jump_s == 0.0 and 4.0 < t_true < 4.29:  # the dropout
            continue
        t_stamp = t_true + (jump_s if t_true > 4.0 + 1e-9 else 0.0)
        t_seen = t_true - (0.28 if 4.0 < t_true < 4.3 + fake_s else 0.0)
        stream.append((round(t_stamp, 9), v * t_seen + P_BM + rng.normal(0.0, 2e-4, 3),
                       len(stream), t_true))
    used: list[float] = []
    q = 0
    for i in range(int(12 * RATE_HZ)):
        t = i / RATE_HZ
        guard.frame(t, np.eye(3), v * t)
        batch = []
        while q < len(stream) and stream[q][0] <= t + 1e-9:
            batch.append(stream[q])
            q += 1
        # each used sample's correction: its stamp less the time the guard gives it
        used += [stream[s_[2]][0] - s_[0] for s_ in guard.samples(batch)]
    bases = [s_[0] for s_ in stream[:q]]
    return guard, np.array(used), np.array(bases)


def test_a_reversed_clock_verdict_is_applied_to_every_sample_in_hindsight() -> None:
    """A dropout first taken for a jump (the samples after it look 0.28 s early for 0.6 s): the
    causal guard shifts the samples until its monitor reverses the verdict, the smoother's
    hindsight offsets shift none; a true jump is corrected for every sample after it."""
    guard, used, bases = _clock_test_run(0.0, 0.6)
    assert guard.counters["clock_tests"] == 1 and guard.counters["clock_reversals"] == 1
    assert guard.counters["clock_jumps"] == 0  # the final verdict: a dropout
    assert np.sum(used > 0.1) >= 20  # causally, the samples before the reversal were moved
    np.testing.assert_array_equal(guard.hindsight_offsets(bases), 0.0)
    guard, used, bases = _clock_test_run(0.3, 0.0)
    assert np.sum(np.abs(used - 0.3) < 1e-3) >= 300  # causally corrected too
    assert guard.counters["clock_jumps"] == 1 and guard.counters["clock_reversals"] == 0
    off = guard.hindsight_offsets(bases)
    after = bases >= 4.0 + 0.3 - 1e-9
    np.testing.assert_allclose(off[after], 0.3, atol=1e-3)  # the step less one period ~ 0.3
    np.testing.assert_array_equal(off[~after], 0.0)


def test_a_fusers_own_clock_test_decides_once_and_falls_back_where_it_cannot_tell() -> None:
    """``MagGuard.judge``: the fuser's costs of a held sample under "dropout" and "jump" feed
    the guard's likelihood ratio, each sample's term capped at ``clock_llr /
    clock_min_samples``, so the fewest samples decide (4 held, the 5th decides); once
    decided, no monitor reverses it; a solver error that fools the distances to EVO's path
    (a verdict the monitor reverses, above) does not fool a judge that sees through it; where
    the judge returns None the guard's own test decides as without one."""
    from baselines.common import GuardConfig

    v = np.array([0.01, 0.0, 0.0])
    seen: list[tuple[float, float]] = []

    def truth(item, t_dropout, t_jump):
        """What raw readings would say: the sample's true position (not the solver's, which
        the 0.28 s error moves) against the pose at each time, sigma 0.2 mm."""
        seen.append((t_dropout, t_jump))
        p = v * item[3] + P_BM
        return tuple(float(np.sum((p - v * t - P_BM) ** 2)) / 4e-8 for t in (t_dropout, t_jump))

    min_n = GuardConfig().clock_min_samples
    for jump_s in (0.0, 0.3):
        seen.clear()
        guard, used, bases = _clock_test_run(jump_s, 0.0, truth)
        assert guard.counters["clock_jumps"] == (1 if jump_s else 0)
        assert guard.counters["clock_held"] == min_n - 1
        assert guard.counters["clock_reversals"] == 0
        assert len(seen) == min_n  # judged until decided, never after
    # a dropout whose samples look 0.28 s early for 0.6 s: the judge that sees through the
    # solver's error decides "dropout" at once, and nothing is moved or reversed
    guard, used, _ = _clock_test_run(0.0, 0.6, truth)
    assert guard.counters["clock_jumps"] == 0 and guard.counters["clock_reversals"] == 0
    assert np.all(np.abs(used) < 1e-9)
    plain, used_p, _ = _clock_test_run(0.0, 0.6)
    assert plain.counters["clock_reversals"] == 1 and np.sum(used_p > 0.1) >= 20
    # a judge that cannot tell: the guard's own test, as without one
    blind, used_b, _ = _clock_test_run(0.0, 0.6, lambda *a: None)
    plain, used_p, _ = _clock_test_run(0.0, 0.6)
    assert blind.counters == plain.counters
    np.testing.assert_array_equal(used_b, used_p)


def test_the_guards_window_arrays_mirror_its_history_through_growth_and_moved_clocks() -> None:
    """``baselines.common._Window`` (the stuck check's windows as masks) holds exactly the
    history's rows, newest first, while rows are appended past its capacity and dropped from
    the front, with times that go back (a clock verdict moves them)."""
    from collections import deque

    from baselines.common import _Window

    rng = np.random.default_rng(5)
    w, ref = _Window(capacity=8), deque()
    t = 0.0
    for i in range(400):
        t += 0.02 if i % 97 else -0.5  # a jump back now and then
        p = rng.normal(size=3)
        w.append(t, p)
        ref.append((t, p))
        while len(ref) > 30 or (ref and rng.random() < 0.3):
            ref.popleft()
            w.popleft()
        ts, ps = w.newest_first()
        assert ts.tolist() == [r[0] for r in reversed(ref)]
        assert np.array_equal(ps, np.array([r[1] for r in reversed(ref)]).reshape(-1, 3))
