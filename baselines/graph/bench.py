"""Timing of the graph fusers on one recording (:func:`bench_graph`, for
``evaluation/bench/graph.py``)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

from fusionlab.geometry import Pose
from fusionlab.types import Recording

from ..calibration import clock_for
from ..calibration.types import Calibration
from ..common import recording_measurements
from .batch import GraphBatch
from .config import GraphConfig
from .isam2 import GraphISAM2
from .oracle import oracle_noise


def bench_graph(recording: Recording, *, calibration: Calibration | None = None,
                config: GraphConfig | Mapping[str, Any] | None = None,
                initial_pose: Pose | None = None, repeats: int = 3) -> dict[str, Any]:
    """Time graph-batch, graph-isam2 and the streaming form on one recording (best of repeats).

    The calibration defaults to the simulator's truth with :func:`oracle_noise` when the
    recording has one, else nominal;
    the initial pose to the ground truth's first pose when there is one. Returns seconds and
    milliseconds under self-describing keys, plus the recorded duration for an x-real-time ratio.
    """
    if calibration is None:
        if recording.truth is None or recording.gt is None:
            calibration = Calibration.nominal()
        else:
            calibration = Calibration.from_truth([recording])
            calibration = calibration.with_(noise=oracle_noise([recording], calibration))
    if initial_pose is None and recording.gt is not None:
        initial_pose = recording.gt.poses[0]
    cfg = GraphConfig.from_any(config)
    test = recording.stripped()
    n = len(test)
    batch = GraphBatch(cfg, calibration=calibration)
    isam = GraphISAM2(cfg, calibration=calibration)
    out: dict[str, Any] = {"recording": recording.name, "n_frames": n,
                           "n_mag_samples": int(test.mag.n_valid),
                           "duration_s": float(test.evo.t[-1] - test.evo.t[0])}
    best: dict[str, float] = {}

    def keep(key: str, value: float) -> None:
        best[key] = min(best.get(key, math.inf), value)

    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        inp = batch.inputs(test)
        t1 = time.perf_counter()
        graph, values = batch.build(inp, initial_pose)
        t2 = time.perf_counter()
        e = batch.estimate(test, initial_pose=initial_pose)
        keep("batch_prepare_s", t1 - t0)
        keep("batch_build_s", t2 - t1)
        keep("batch_total_s", e.runtime_s)
        out["batch_lm_iterations"] = e.info["lm_iterations"]
        out["n_factors"] = int(graph.size())
        ei = isam.estimate(test, initial_pose=initial_pose)
        if ei.runtime_s < best.get("isam2_total_s", math.inf):
            out.update({"isam2_" + k: ei.info[k] for k in (
                "update_ms_mean", "update_ms_p99", "update_ms_max", "update_cpu_ms_mean",
                "update_cpu_ms_p99")})
        keep("isam2_total_s", ei.runtime_s)
        clock = clock_for(calibration, test)
        measurements = recording_measurements(test, clock)
        stream = isam.stream(initial_pose=initial_pose, recording=test)
        t3 = time.perf_counter()
        for m in measurements:
            stream.push(m)
        keep("stream_total_s", time.perf_counter() - t3)
    out.update(best)
    out["batch_solve_s"] = out["batch_total_s"] - out["batch_prepare_s"] - out["batch_build_s"]
    out["isam2_ms_per_frame"] = 1e3 * out["isam2_total_s"] / n
    out["stream_ms_per_frame"] = 1e3 * out["stream_total_s"] / n
    return out


def bench_graph_selfcal(recording: Recording, *, train_fraction: float = 0.6,
                        repeats: int = 3) -> dict[str, Any]:
    """Time ``graph-batch-selfcal`` on one recording: its lab fit on the first
    ``train_fraction`` of the frames (the training streams; nothing of the ground truth is
    used) and its estimate on the rest (best of ``repeats``), beside ``graph-batch`` with the
    simulator's truth as its calibration (:func:`oracle_noise`) on the same frames, in the
    same run. Both get the same noise levels. Returns frames, seconds and frames/s under
    self-describing keys."""
    from .selfcal import GraphBatchSelfCal

    if recording.truth is None or recording.gt is None:
        raise ValueError("bench_graph_selfcal needs a simulated recording (truth, gt)")
    n = len(recording)
    k = max(2, min(n - 2, int(round(train_fraction * n))))
    train, test = recording.slice_frames(0, k), recording.slice_frames(k)
    assert test.gt is not None
    calibration = Calibration.from_truth([recording])
    calibration = calibration.with_(noise=oracle_noise([recording], calibration))
    initial = test.gt.poses[0]
    bare = test.stripped()
    selfcal = GraphBatchSelfCal(noise=calibration.noise)
    t0 = time.perf_counter()
    selfcal.fit([train])
    fit_s = time.perf_counter() - t0
    batch = GraphBatch(calibration=calibration)
    best = {"selfcal": math.inf, "batch": math.inf}
    for _ in range(max(1, int(repeats))):
        best["selfcal"] = min(best["selfcal"],
                              selfcal.estimate(bare, initial_pose=initial).runtime_s)
        best["batch"] = min(best["batch"], batch.estimate(bare, initial_pose=initial).runtime_s)
    m = len(test)
    return {"recording": recording.name, "train_frames": k, "test_frames": m,
            "lab_fit_s": fit_s, "lab_fit_frames_per_s": k / fit_s,
            "selfcal_s": best["selfcal"], "selfcal_frames_per_s": m / best["selfcal"],
            "batch_s": best["batch"], "batch_frames_per_s": m / best["batch"]}
