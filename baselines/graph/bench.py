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
