"""The factor-graph fusers' speed: batch graph per recording, iSAM2 per frame, streaming, and
the self-calibrating batch graph.

Times :func:`baselines.graph.bench_graph` on one simulated recording (3000 frames; 600 when
quick), against the time the recording spans and its camera frame period; and
:func:`baselines.graph.bench_graph_selfcal` on the same recording: ``graph-batch-selfcal``'s
lab fit on its first 60 % and its estimate on the rest, in frames/s, the estimate's reference
the plain ``graph-batch``'s frames/s on the same frames in the same run (``ratio``: how many
times slower).
"""

from __future__ import annotations

from .simulation import bench_recording
from .table import BenchRow

__all__ = ["bench_rows"]


def bench_rows(quick: bool = False) -> list[BenchRow]:
    """Rows for ``fusionlab bench``: ``graph-batch``, ``graph-isam2`` update and streaming,
    ``graph-batch-selfcal``'s estimate and lab fit."""
    from baselines.graph import bench_graph, bench_graph_selfcal

    rec = bench_recording(quick, include_hall=True)
    b = bench_graph(rec, repeats=1 if quick else 3)
    span = b["duration_s"]
    period_ms = 1e3 * span / max(b["n_frames"] - 1, 1)
    what = f"{b['n_frames']} frames, {b['n_factors']} factors"
    rows = [
        BenchRow("graph", f"graph-batch per recording ({what})", b["batch_total_s"], "s",
                 "recorded time", span, span / b["batch_total_s"],
                 "<= 1 s per 3000-frame recording",
                 f"LM {b['batch_lm_iterations']} iterations; build {b['batch_build_s']:.3f} s"),
        BenchRow("graph", "graph-isam2 update per frame (mean)", b["isam2_update_ms_mean"], "ms",
                 "camera frame period", period_ms, period_ms / b["isam2_update_ms_mean"],
                 "<= 1 ms", f"p99 {b['isam2_update_ms_p99']:.2f} ms (CPU time: mean "
                 f"{b['isam2_update_cpu_ms_mean']:.3f}, p99 {b['isam2_update_cpu_ms_p99']:.2f})"),
        BenchRow("graph", "graph-isam2 streaming per frame (push, all samples)",
                 b["stream_ms_per_frame"], "ms", "camera frame period", period_ms,
                 period_ms / b["stream_ms_per_frame"], "<= 1 ms"),
    ]
    s = bench_graph_selfcal(rec, repeats=1 if quick else 3)
    return rows + [
        BenchRow("graph", f"graph-batch-selfcal on {s['test_frames']} frames (lab given)",
                 s["selfcal_frames_per_s"], "frames/s", "graph-batch, this run",
                 s["batch_frames_per_s"], s["batch_frames_per_s"] / s["selfcal_frames_per_s"],
                 "", "ratio = times slower than graph-batch (calibration as variables, "
                 "factors evaluated in bulk)"),
        BenchRow("graph", f"graph-batch-selfcal lab fit on {s['train_frames']} frames",
                 s["lab_fit_frames_per_s"], "frames/s", "graph-batch-selfcal estimate, this run",
                 s["selfcal_frames_per_s"], s["selfcal_frames_per_s"] / s["lab_fit_frames_per_s"],
                 "", "the training streams' graph without an anchor, from the design values"),
    ]
