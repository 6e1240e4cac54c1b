"""Tests of the fault detectors the classical fusers share (baselines/common.py) and of their use
in the factor graphs (baselines/graph.py): each fires on its fault and stays quiet on clean data.

Synthetic streams (exact motion, known faults) and the smoke preset's parts (seconds).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.calibration_types import Calibration
from baselines.common import EvoTrack, gap_continuous, prepare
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
