"""The realistic preset (fusionlab/sim/realism.py) and the unseen-lab split.

The realistic sensors are checked against the published figures they were grounded in
(``fusionlab.sim.realism.CITED_FIGURES``) on small seeded cases, with the tolerances stated in
each test; the benchmark and smoke presets must give the data they gave before any of it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import kurtosis

from fusionlab.geometry import Pose
from fusionlab.provenance import config_hash
from fusionlab.sim import simulate_preset
from fusionlab.sim.conditions import InVivoParams, draw_conditions
from fusionlab.sim.evo import CAMERAS, simulate_evo
from fusionlab.sim.presets import PRESETS
from fusionlab.sim.realism import CITED_FIGURES, REALISTIC_IN_VIVO, TRACKED_TARGETS
from fusionlab.sim.simulate import UNSEEN_LAB, SimConfig, draw_lab, simulate_recording
from fusionlab.types import evo_map_starts, is_evo_map_origin

REALISTIC = PRESETS["realistic"].config


def _fast_magnetics(cfg: SimConfig) -> SimConfig:
    """The same EVO and motion, a 5 Hz magnetic stream without raw readings (EVO-only tests)."""
    return replace(cfg, clock=replace(cfg.clock, rate_hz=5.0), include_hall=False)


# --- the benchmark and smoke presets are as they were ------------------------------------------
#: per stream (and the ground truth): the sum and the sum of magnitudes of the valid values and
#: their count, of the smoke preset (seed 0) and of two benchmark recordings. Until session 13
#: this test compared the data's SHA-256 (recorded at commit a61f90a), which holds on one CPU
#: only: numpy dispatches its float kernels on the CPU's SIMD level, and on an AVX2 machine
#: (X86_V3, no AVX-512) the same code gives the same data in all but the last bits and other
#: hashes. Recorded there (session 13), compared at 1e-6 relative; the counts exactly.
_DATA = {
    "smoke": {"evo": (1803.2518765484806, 3571.488702423477, 2392),
              "hall": (-0.8078618670373556, 6.180020524896333, 4308),
              "mag": (308.5053664107335, 6295.601690218335, 4308),
              "mag_quality": (14649.009803448585, 14649.009803448585, 4308),
              "gt": (-130.7456807742069, 4259.360217567426, 2400)},
    (0, 0): {"evo": (1611.465639073661, 4329.253670400038, 3000),
             "hall": (0.22895122850709426, 5.719001197168334, 5906),
             "mag": (4579.068079532641, 8258.845373431408, 5906),
             "mag_quality": (19041.012747168425, 19041.012747168425, 5906),
             "gt": (-215.1573110426508, 5013.471199100281, 3000)},
    (2, 3): {"evo": (2040.3467914791229, 4790.6003859896255, 2851),
             "hall": (0.2751366927854571, 5.887045998002954, 4888),
             "mag": (4285.9950411712125, 7489.217893264751, 4888),
             "mag_quality": (16933.011161206785, 16933.011161206785, 4888),
             "gt": (-188.7681233968535, 5268.223363464545, 3000)},
}


def _data_stats(recordings) -> dict[str, tuple[float, float, int]]:
    out: dict[str, list] = {}
    for r in recordings:
        for k in sorted(r.streams):
            st = r.streams[k]
            ok = np.asarray(st.valid, bool)
            x = np.asarray(st.values, dtype=np.float64)[ok]
            row = out.setdefault(k, [0.0, 0.0, 0])
            row[0] += float(np.nansum(x))
            row[1] += float(np.nansum(np.abs(x)))
            row[2] += int(ok.sum())
        row = out.setdefault("gt", [0.0, 0.0, 0])
        row[0] += float(np.sum(r.gt.positions_m))
        row[1] += float(np.sum(np.abs(r.gt.rotations.as_quat())))
        row[2] += len(r.gt.t)
    return {k: tuple(v) for k, v in out.items()}


def _same_data(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, (s, a, n) in want.items():
        assert got[k][2] == n, k
        assert got[k][:2] == pytest.approx((s, a), rel=1e-6), k


def test_benchmark_and_smoke_data_and_config_hash_are_unchanged(smoke) -> None:
    assert config_hash(SimConfig()) == "d5d8c2a67f0f6f5d"  # the configuration: exact
    _same_data(_data_stats(smoke.recordings.values()), _DATA["smoke"])
    p = PRESETS["benchmark"]
    lab = draw_lab(p.config, 0)
    for s, c in ((0, 0), (2, 3)):
        r = simulate_recording(p.config, lab, seed=0, stomach=s, camera=c, n_frames=3000)
        _same_data(_data_stats([r]), _DATA[(s, c)])


def test_new_parameters_at_their_default_stay_out_of_the_hash() -> None:
    from fusionlab.provenance import canonical

    cam = canonical(CAMERAS[0])
    assert "noise_dof" not in cam and "map_restart_prob" not in cam
    assert "noise_dof" in canonical(replace(CAMERAS[0], noise_dof=5.0))
    assert "in_vivo" not in canonical(SimConfig())
    assert config_hash(REALISTIC) != config_hash(SimConfig())


def test_the_realistic_preset_has_the_benchmark_layout() -> None:
    r, b = PRESETS["realistic"], PRESETS["benchmark"]
    assert (r.stomachs, r.cameras, r.n_frames, r.unseen_test_stomachs) == (
        b.stomachs, b.cameras, b.n_frames, b.unseen_test_stomachs)
    assert r.attrs["cited_figures"] is CITED_FIGURES


# --- EVO against its cited figures ----------------------------------------------------------------
def test_realistic_evo_tracks_as_elvira_et_al_report() -> None:
    """Tracked share per camera within 0.06 of its target (88 % C3VD ... 53 % explored real
    colonoscopy, Elvira et al. 2024) over the five stomachs of seed 0, 3000 frames each; every
    new map starts at the identity, and most losses start one."""
    cfg = _fast_magnetics(REALISTIC)
    lab = draw_lab(cfg, 0)
    shares, new_maps, losses = {}, 0, 0
    for c in range(4):
        recs = [simulate_recording(cfg, lab, seed=0, stomach=s, camera=c, n_frames=3000)
                for s in range(5)]
        shares[c] = float(np.mean([r.evo.valid.mean() for r in recs]))
        for r in recs:
            starts = evo_map_starts(r.evo.values, r.evo.valid)
            assert is_evo_map_origin(r.evo.values[starts]).all()
            new_maps += int(starts.sum())
            v = r.evo.valid.astype(np.int8)
            losses += int(np.sum(np.diff(v) == -1))
    for c, target in enumerate(TRACKED_TARGETS):
        assert abs(shares[c] - target) < 0.06, (c, shares[c], target)
    assert shares[0] > shares[2] > shares[1] > shares[3]
    assert 0.5 < new_maps / losses < 0.95  # most losses start a new map (ORB-SLAM3-like)


def _straight(n: int, rate: float, speed: float) -> tuple[np.ndarray, np.ndarray, Rotation]:
    t = np.arange(n) / rate
    p = np.c_[speed * t, np.zeros(n), np.zeros(n)]
    return t, p, Rotation.identity(n)


def test_evo_errors_are_heavy_tailed_and_correlated_as_configured() -> None:
    """Student-t with 5 dof (Kerl et al. 2013): excess kurtosis 6 (tolerance 3-12 over 40 000
    steps); the AR(1) correlation 0.3 s gives a lag-1 autocorrelation of ~0.7 at 25 Hz; the
    benchmark's camera: Gaussian and white (|kurtosis| < 0.3, |lag-1| < 0.05)."""
    n, rate = 40_000, 25.0
    t, p, R = _straight(n, rate, 0.01)
    quiet = replace(CAMERAS[0], trans_bias_init=0.0, trans_bias_walk_per_sqrt_m=0.0,
                    rot_bias_init_rad_per_m=0.0, rot_bias_walk_rad_per_m_sqrt_m=0.0,
                    loss_rate_per_min=0.0, outlier_prob=0.0)

    def errors(profile) -> np.ndarray:
        out = simulate_evo(t, p, R, profile, 1.0, np.random.default_rng(3))
        return np.diff(out.positions_V[:, 0]) / profile.scale - np.diff(p[:, 0])

    e0 = errors(quiet)
    assert abs(kurtosis(e0)) < 0.3
    assert abs(np.corrcoef(e0[1:], e0[:-1])[0, 1]) < 0.05
    e1 = errors(replace(quiet, noise_dof=5.0, noise_corr_s=0.3))
    assert 3.0 < kurtosis(e1) < 12.0
    assert 0.55 < np.corrcoef(e1[1:], e1[:-1])[0, 1] < 0.85
    assert np.std(e1) == pytest.approx(np.std(e0), rel=0.1)  # same size, heavier tails


def test_new_maps_restart_at_the_identity_with_their_own_scale() -> None:
    n, rate = 6000, 25.0
    t, p, R = _straight(n, rate, 0.005)
    prof = replace(CAMERAS[1], loss_rate_per_min=6.0, map_restart_prob=1.0,
                   map_scale_log_std=0.1, scale_walk_per_sqrt_m=0.1, outlier_prob=0.05)
    out = simulate_evo(t, p, R, prof, 1.0, np.random.default_rng(0))
    starts = evo_map_starts(np.c_[out.positions_V, out.quats_V], out.valid)
    assert starts.sum() >= 5
    assert np.array_equal(np.flatnonzero(np.diff(out.map_index)) + 1, np.flatnonzero(starts))
    assert not out.outliers[starts].any()
    scales = [out.scale[i] for i in np.flatnonzero(starts)]
    assert np.std(np.log(scales)) > 0.02  # every map its own scale
    # within a map the scale drifts: not constant between two map starts
    a, b = np.flatnonzero(starts)[:2]
    assert np.ptp(out.scale[a:b]) > 0.0
    # with restarts off, the same draws relocalize in one map
    same = simulate_evo(t, p, R, replace(prof, map_restart_prob=0.0), 1.0,
                        np.random.default_rng(0))
    assert np.array_equal(same.valid, out.valid) and same.map_index.max() == 0


# --- in-vivo conditions -------------------------------------------------------------------------
def test_breathing_and_contractions_lie_in_their_cited_ranges() -> None:
    """Respiratory displacement SD 2.7-8.8 mm (PMC10113698), contractions 3.3-5.18 mm at
    2.9-3.3 per minute (bioRxiv 2020.12.11.421743), breathing 12-20 per minute."""
    t = np.arange(0, 120, 0.04)
    for seed in range(20):
        c = draw_conditions(REALISTIC_IN_VIVO, 120.0, np.random.default_rng(seed))
        sd = np.linalg.norm(c.breathing(t).std(axis=0))
        assert 2.6e-3 < sd < 8.9e-3
        assert 12 / 60 <= c.breathing_hz <= 20 / 60
        assert abs(np.degrees(np.arccos(abs(c.breathing_m[0]) / np.linalg.norm(c.breathing_m)))
                   ) <= 20.0 * math.sqrt(2) + 1e-9
        assert 3.30e-3 - 1e-12 <= np.linalg.norm(c.contraction_m) <= 5.18e-3 + 1e-12
        assert 2.9 / 60 <= c.contraction_hz <= 3.3 / 60
        assert np.all(np.diff(c.path_time(t)) > 0)  # the warp only speeds up
    off = draw_conditions(InVivoParams(), 10.0, np.random.default_rng(0))
    assert not InVivoParams().active
    assert np.allclose(off.path_time(t[:250]), t[:250]) and not off.wall(t).any()


def test_breathing_is_in_the_ground_truth_and_not_in_evo() -> None:
    """The same recording with and without breathing: the ground truth differs by exactly the
    breathing displacement; EVO's frames only through the wall's contraction it sees too."""
    base = replace(_fast_magnetics(REALISTIC),
                   in_vivo=replace(REALISTIC_IN_VIVO, fast_rate_per_min=0.0,
                                   poor_texture_rate_per_min=0.0, contraction_amplitude_m=(0, 0)))
    still = replace(base, in_vivo=InVivoParams())
    lab = draw_lab(base, 0)
    a = simulate_recording(base, lab, seed=0, stomach=0, camera=0, n_frames=500)
    b = simulate_recording(still, lab, seed=0, stomach=0, camera=0, n_frames=500)
    # the conditions of that recording: the fifth child of its SeedSequence (stomach id 1)
    rng = np.random.default_rng(np.random.SeedSequence([0, 1, 0]).spawn(5)[4])
    c = draw_conditions(base.in_vivo, 20.0, rng)
    diff = a.gt.positions_m - b.gt.positions_m
    assert np.abs(diff).max() > 2e-3
    assert np.allclose(diff, c.breathing(a.frame_times), atol=1e-9)
    # EVO is driven by the camera against the wall, which breathes with it: EVO sees the same
    assert np.array_equal(a.evo.valid, b.evo.valid)
    assert np.allclose(a.evo.values[a.evo.valid], b.evo.values[b.evo.valid], atol=1e-9)
    # ... and the magnetic system sees the breathing
    assert not np.allclose(a.mag.values, b.mag.values, atol=1e-3, equal_nan=True)


# --- magnetic against Son et al. ----------------------------------------------------------------
def test_realistic_magnetic_axis_error_reaches_son_through_physical_sources() -> None:
    """Son et al. 2016: 2.1 +- 0.8 mm, 6.7 +- 4.3 deg (against the magnet's geometry). On
    seeds 0 and 1, six recordings of 600 frames each: the axis error against the geometric axis
    lies in 5-9.5 deg (6.7 +- 2.8, two thirds of Son's spread), the position error in 1.5-4.5
    mm; the iron and the cores' hysteresis add more than a degree to the per-sample axis error,
    the magnetization's deviation from the magnet's axis the rest."""
    from evaluation.diagnostics import sensor_diagnostics

    def stats(cfg: SimConfig) -> dict:
        recs = []
        for seed in (0, 1):
            lab = draw_lab(cfg, seed)
            recs += [simulate_recording(cfg, lab, seed=seed, stomach=s, camera=c, n_frames=600)
                     for s, c in ((0, 0), (2, 1), (4, 2))]
        return sensor_diagnostics(recs)["magnetic"]

    cfg = replace(REALISTIC, include_hall=False)
    m = stats(cfg)
    assert 5.0 < m["axis_deg_geometric_mean"] < 9.5
    assert m["axis_deg_geometric_mean"] > m["axis_deg_mean"]
    assert 1.5 < m["position_mm_mean"] < 4.5
    no_iron = replace(cfg, magnetic=replace(cfg.magnetic, iron_plane_coupling=0.0,
                                            coils=replace(cfg.magnetic.coils,
                                                          core_hysteresis_A=0.0)))
    assert stats(no_iron)["axis_deg_mean"] < m["axis_deg_mean"] - 1.0


def test_iron_image_and_play_operator() -> None:
    from fusionlab.sim.magnetics import (
        DEFAULT_MAGNETIC_PARAMS,
        dipole_field,
        iron_image_field,
        play_operator,
        ring_moment,
    )

    params = replace(DEFAULT_MAGNETIC_PARAMS, iron_plane_depth_m=0.1, iron_plane_coupling=1.0)
    p, u = np.array([[0.01, -0.02, -0.06]]), np.array([[0.6, 0.0, 0.8]])
    s = np.array([[0.0, 0.0, 0.0], [0.03, 0.01, 0.0]])
    img = iron_image_field(p, u, s, params)
    want = dipole_field(np.array([[0.01, -0.02, -0.14]]),
                        ring_moment(params) * np.array([[-0.6, 0.0, 0.8]]), s)
    assert np.allclose(img, want)
    x = np.r_[0.0, 1.0, 2.0, 1.5, 1.0, 0.0][:, None]
    assert np.allclose(play_operator(x, 0.5)[:, 0], [0.0, 0.5, 1.5, 1.5, 1.5, 0.5])


# --- the methods on realistic data ----------------------------------------------------------------
@pytest.fixture(scope="module")
def realistic_small():
    cfg = replace(REALISTIC, include_hall=False)
    lab = draw_lab(cfg, 0)
    train = [simulate_recording(cfg, lab, seed=0, stomach=s, camera=3, n_frames=900)
             for s in (0, 2)]
    test = simulate_recording(cfg, lab, seed=0, stomach=1, camera=3, n_frames=1200)
    return train, test


def test_classical_methods_run_on_realistic_data_without_nan(realistic_small) -> None:
    from fusionlab.registry import make_method

    train, test = realistic_small
    assert evo_map_starts(test.evo.values, test.evo.valid).sum() >= 1  # new maps to handle
    start = Pose(test.gt.positions_m[0], test.gt.rotations[0])
    for name in ("evo-only", "ekf", "graph-batch"):
        m = make_method(name)
        m.fit(train)
        est = m.estimate(test.stripped(), initial_pose=start)
        assert np.isfinite(est.trajectory.positions_m).all(), name
        err = np.linalg.norm(est.trajectory.positions_m - test.gt.positions_m, axis=1)
        assert np.sqrt(np.mean(err ** 2)) < (0.1 if name == "evo-only" else 0.02), name
    # the streaming EKF takes the same new maps as the batch one, to the last digits
    from baselines.calibration import clock_for
    from baselines.common import recording_measurements

    ekf = make_method("ekf")
    ekf.fit(train)
    batch = ekf.estimate(test.stripped(), initial_pose=start)
    stream = ekf.stream(initial_pose=start, recording=test.stripped())
    out = [q for m in recording_measurements(test.stripped(),
                                             clock_for(ekf.calibration, test.stripped()))
           if (q := stream.push(m)) is not None]
    np.testing.assert_allclose(np.array([q.translation for q in out]),
                               batch.trajectory.positions_m, atol=1e-10)


def test_evo_only_continues_each_new_map_where_the_last_left_off(realistic_small) -> None:
    from fusionlab.registry import make_method

    train, test = realistic_small
    m = make_method("evo-only")
    m.fit(train)
    start = Pose(test.gt.positions_m[0], test.gt.rotations[0])
    est = m.estimate(test.stripped(), initial_pose=start)
    p = est.trajectory.positions_m
    for s in np.flatnonzero(evo_map_starts(test.evo.values, test.evo.valid)):
        assert np.linalg.norm(p[s] - p[s - 1]) < 1e-9  # no jump back to the anchor
    assert est.info["new_maps"] >= 1


def test_evotrack_starts_a_segment_at_a_new_map_without_a_span() -> None:
    from baselines.common import EvoTrack

    tr = EvoTrack()
    eye, z = np.eye(3), np.zeros(3)
    tr.step(0.0, eye, z)
    tr.step(0.04, None, None)
    ok, span = tr.step(0.08, eye, np.array([1e-4, 0.0, 0.0]))  # plausible: bridged
    assert span is not None and tr.segment == 1
    tr.step(0.12, None, None)
    ok, span = tr.step(0.16, eye, z, new_map=True)  # a new map: its own segment
    assert span is None and not ok and tr.segment == 2 and tr.trusted


# --- the unseen-lab split -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_lab():
    return simulate_preset("smoke", unseen_lab=True)


def test_unseen_lab_tests_another_lab_on_the_same_recordings(smoke, smoke_lab) -> None:
    sp = smoke_lab.split("unseen-lab")
    paper = smoke_lab.split("paper")
    assert sp.train == paper.train and sp.validation == paper.validation
    assert all(p.recording.endswith(f"-lab{UNSEEN_LAB}") for p in sp.test)
    assert not {p.recording for p in sp.test} & {p.recording for p in sp.train}
    # the paper and unseen-stomach splits are the smoke preset's own
    for name in ("paper", "unseen-stomach"):
        assert smoke_lab.split(name).to_dict() == smoke.split(name).to_dict()
    for part in sp.test:
        twin = smoke.recordings[part.recording.removesuffix(f"-lab{UNSEEN_LAB}")]
        r = smoke_lab.recordings[part.recording]
        pt = smoke.split("paper").test
        assert part.t_start == next(p.t_start for p in pt if p.recording == twin.name)
        assert np.array_equal(r.gt.positions_m, twin.gt.positions_m)  # the same motion
        a, b = r.truth, twin.truth
        assert np.linalg.norm(a.T_WS.translation - b.T_WS.translation) > 1e-4  # another lab
        assert np.linalg.norm(a.p_BM_m - b.p_BM_m) > 1e-5
        assert not np.allclose(a.m_B, b.m_B)
        assert np.linalg.norm(a.T_BC.translation - b.T_BC.translation) > 1e-5
    # the lab streams are the dataset's own for lab 0 and never another seed's
    assert np.array_equal(draw_lab(SimConfig(), 0).array.gains,
                          draw_lab(SimConfig(), 0, 0).array.gains)
    assert not np.array_equal(draw_lab(SimConfig(), 0, 1).array.gains,
                              draw_lab(SimConfig(), 1).array.gains)
    # the training part is byte for byte the plain preset's (a checkpoint fits both)
    from deep.data import recordings_fingerprint

    assert recordings_fingerprint(smoke_lab.parts("unseen-lab", "train")) == \
        recordings_fingerprint(smoke.parts("paper", "train"))


def test_calibrated_fusers_keep_their_lab_and_estimate_the_new_clocks(smoke_lab) -> None:
    from baselines.calibration import calibrate, clock_for
    from fusionlab.registry import make_method

    train = smoke_lab.parts("unseen-lab", "train")
    test = smoke_lab.parts("unseen-lab", "test")
    calib = calibrate(train)
    assert not set(calib.clocks) & {r.name for r in test}  # no clock of the new lab's recordings
    r = test[0]
    from baselines.calibration.online import estimate_clock_online

    # estimated online from the recording's own streams, as for any unseen recording
    assert clock_for(calib, r.stripped()) == estimate_clock_online(r.stripped(), calib)
    ekf = make_method("ekf")
    ekf.fit(train)
    est = ekf.estimate(r.stripped(), initial_pose=Pose(r.gt.positions_m[0], r.gt.rotations[0]))
    assert np.isfinite(est.trajectory.positions_m).all()
    assert ekf.calibration.T_WS.translation.tolist() == calib.T_WS.translation.tolist()


def test_the_report_sets_the_sensors_beside_their_cited_figures(realistic_small) -> None:
    from evaluation.diagnostics import render_sensor_section, sensor_diagnostics

    train, test = realistic_small
    plain = sensor_diagnostics([test])
    assert "cited" not in plain and "realism" not in plain["evo"]  # the benchmark's report
    d = sensor_diagnostics([test], cited=CITED_FIGURES)
    figures = {row["figure"] for row in d["cited"]}
    assert any("C3VD" in f for f in figures) and any("axis" in f for f in figures)
    ev = d["evo"]["realism"]
    assert ev["tracked_fraction"] == pytest.approx(test.evo.valid.mean())
    assert ev["new_maps_per_min"] > 0 and ev["drift_percent_median"] > 0
    text = "\n".join(render_sensor_section(d))
    assert "| figure | cited | simulated here | source |" in text and "Elvira" in text
    assert "geometric axis" in text


def test_deep_streaming_equals_batch_across_new_maps(realistic_small) -> None:
    """The networks see EVO's new maps chained into the first map's frame
    (fusionlab.types.chain_evo_maps), in the batch features and the stream alike."""
    from deep.bench import stream_measurements
    from deep.config import ANCHORED_CONFIG
    from deep.testing import untrained_fuser
    from fusionlab.types import EvoMapChain, chain_evo_maps

    train, test = realistic_small
    v, ok = test.evo.values, test.evo.valid
    chained = chain_evo_maps(v, ok)
    chain = EvoMapChain()
    streamed = np.array([chain.step(v[i], bool(ok[i])) for i in range(len(v))])
    np.testing.assert_allclose(streamed[ok], chained[ok], atol=1e-12)
    for s in np.flatnonzero(evo_map_starts(v, ok)):  # each map starts where the last left off
        prev = np.flatnonzero(ok[:s])[-1]
        np.testing.assert_allclose(chained[s], chained[prev], atol=1e-12)
    cfg = replace(ANCHORED_CONFIG, hidden_size=12)
    fuser = untrained_fuser(cfg, train, cameras=[test.meta.camera])
    # a part as the harness cuts it (the stream and the batch differ on a recording's first
    # frames when a magnetic sample precedes the first frame, with or without new maps)
    part = test.slice_time(8.0, float(test.frame_times[-1]) + 1.0)
    assert evo_map_starts(part.evo.values, part.evo.valid).any()
    rec = part.stripped()
    anchor = Pose(part.gt.positions_m[0], part.gt.rotations[0])
    batch = fuser.estimate(rec, initial_pose=anchor)
    stream = fuser.stream(initial_pose=anchor, recording=rec)
    poses = [q for m in stream_measurements(rec) if (q := stream.push(m)) is not None]
    np.testing.assert_allclose(np.array([q.translation for q in poses]),
                               batch.trajectory.positions_m, atol=1e-5)
