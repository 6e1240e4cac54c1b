"""The tightly coupled fusers' speed: ``ekf-tight`` frames/s and ``graph-batch-tight`` s per
recording, each against its loose counterpart timed in the same run on the same recording, and
the custom magnetic factor's cost against the built-in ones it replaces.

The recording is :func:`~evaluation.bench.simulation.bench_recording` with its raw readings
(3000 frames; 600 when quick). Both modes get the simulator's truth (no fitting time): the
calibration (``Calibration.from_truth``) and the as-built array at the true array pose with the
coil residual's true subspace as the nuisance (:func:`truth_array`), and EVO's step noise (both
tight fusers) and drift (the graph) fitted on the bench recording itself (what they cost, not
how well they do). The graph starts from the loose ``graph-batch`` (``GraphTightConfig.start``),
whose time is in its note. Per
figure the best of
``repeats`` runs, by wall clock, with the process CPU time in the note (steadier on a shared
machine). ``python -m evaluation.bench.tight [quick]`` prints the rows.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from .simulation import bench_recording
from .table import BenchRow

__all__ = ["bench_rows", "bench_tight", "truth_array"]


def truth_array(config: Any = None, seed: int = 0) -> Any:
    """The bench lab's as-built array (``fusionlab.sim.simulate.draw_lab``) as an
    ``ArrayCalibration``: true sensors and pose, the true coil residual's column space as the
    nuisance with a (20 uT)^2 coefficient variance and the background's patterns as the fit adds
    them (``ArrayCalibration.with_background``), 1 uT per reading."""
    from baselines.tight import ArrayCalibration, ArrayFitConfig
    from fusionlab.sim.simulate import SimConfig, draw_lab

    config = config or SimConfig(include_hall=True)
    lab = draw_lab(config, seed)
    a = lab.array
    U = np.linalg.qr(a.coil_gain_true_T_per_A - a.coil_gain_model_T_per_A)[0]
    return ArrayCalibration.from_array(lab.T_WS, a.true_positions_S, a.true_axes_S, a.gains,
                                       a.offsets_T, config.magnetic.array.noise_T, nuisance=U,
                                       nuisance_cov=(20e-6) ** 2 * np.eye(U.shape[1]),
                                       p_BM_m=lab.p_BM_m, m_B=lab.m_B
                                       ).with_background(ArrayFitConfig().background_sd_T)


def _best(fn: Any, repeats: int) -> tuple[float, float, Any]:
    """(best wall s, its CPU s, its result) of ``repeats`` calls: the result's own timings
    (the graph's start and Levenberg-Marquardt) are then those of the run whose wall is
    reported."""
    best, cpu, out = np.inf, np.inf, None
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        res = fn()
        w, c = time.perf_counter() - t0, time.process_time() - c0
        if w < best:
            best, cpu, out = w, c, res
    return best, cpu, out


def _linearize_us(graph: Any, values: Any, factors: list[Any], reset: Any = None,
                  repeats: int = 3) -> float:
    """Microseconds per factor to linearize ``factors`` alone at ``values`` (best of repeats;
    ``reset`` is called before each, so that a cached evaluation is redone)."""
    import gtsam

    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    best = np.inf
    for _ in range(repeats):
        if reset is not None:
            reset()
        t0 = time.perf_counter()
        g.linearize(values)
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / max(len(factors), 1)


def bench_tight(recording: Any = None, *, quick: bool = False, repeats: int = 3
                ) -> dict[str, Any]:
    """Seconds, frames/s and the graph's parts for the four fusers on one recording."""
    import gtsam

    from baselines.calibration.types import Calibration
    from baselines.filters import EKF
    from baselines.graph import GraphBatch
    from baselines.tight import EKFTight, GraphBatchTight

    rec = recording if recording is not None else bench_recording(quick, include_hall=True)
    calib = Calibration.from_truth([rec])
    array = truth_array()
    t0 = rec.gt.poses[0]
    test = rec.stripped()
    n = len(rec)
    out: dict[str, Any] = {"recording": rec.name, "frames": n}
    fusers = {"ekf": EKF(calibration=calib),
              # EVO's per-step noise fitted on the recording, as the graph's
              "ekf-tight": EKFTight(calibration=calib, array=array).fit([rec]),
              "graph-batch": GraphBatch(calibration=calib),
              # its EVO models fitted on the recording (fit() on injected calibrations)
              "graph-batch-tight": GraphBatchTight(calibration=calib, array=array).fit([rec])}
    for name, f in fusers.items():
        wall, cpu, est = _best(lambda f=f: f.estimate(test, initial_pose=t0), repeats)
        out[name] = {"seconds": wall, "cpu_seconds": cpu, "frames_per_s": n / wall,
                     "frames_per_cpu_s": n / max(cpu, 1e-9), "info": est.info}
    # the magnetic factors alone: the custom one per sample against the two built-in ones
    tg = fusers["graph-batch-tight"].build(test, t0)

    def reset() -> None:
        tg.batch.p = None

    out["custom_factor_us"] = _linearize_us(tg.graph, tg.values, tg.factors, reset)
    out["custom_factor_cached_us"] = _linearize_us(tg.graph, tg.values, tg.factors)
    loose = fusers["graph-batch"]
    inp = loose.inputs(test)
    graph, values = loose.build(inp, t0)
    mag = [graph.at(i) for i in range(graph.size())
           if isinstance(graph.at(i), (gtsam.GPSFactorArm, gtsam.AttitudeFactorPose3))]
    out["builtin_factor_us"] = _linearize_us(graph, values, mag)
    out["n_custom_factors"] = len(tg.factors)
    out["n_builtin_mag_factors"] = len(mag)
    return out


def bench_rows(quick: bool = False) -> list[BenchRow]:
    """``ekf-tight`` frames/s against ``ekf``'s; ``graph-batch-tight`` s per recording against
    ``graph-batch``'s; the custom factor's linearization against the built-in ones'."""
    b = bench_tight(quick=quick, repeats=1 if quick else 3)
    n = b["frames"]
    et, e = b["ekf-tight"], b["ekf"]
    gt, g = b["graph-batch-tight"], b["graph-batch"]
    gi = gt["info"]
    per_sample = 2.0 * b["builtin_factor_us"]  # a position and an axis factor per sample
    return [
        BenchRow("tight", f"ekf-tight on {n} frames", et["frames_per_s"], "frames/s",
                 "ekf, this run", e["frames_per_s"], e["frames_per_s"] / et["frames_per_s"],
                 ">= 1 000 frames/s",
                 f"{et['frames_per_cpu_s']:.0f} frames per CPU-s "
                 f"(ekf {e['frames_per_cpu_s']:.0f});"
                 " ratio = times slower than the loose EKF (64 readings per sample)"),
        BenchRow("tight", f"graph-batch-tight per recording ({n} frames, "
                 f"{b['n_custom_factors']} custom factors)", gt["seconds"], "s",
                 "graph-batch, this run", g["seconds"], gt["seconds"] / g["seconds"],
                 "<= 5 s per 3000-frame recording",
                 f"CPU {gt['cpu_seconds']:.2f} s; wall: the {gi['start']} start "
                 f"{gi['seconds_filter']:.2f} s, "
                 f"LM {gi['seconds_lm']:.2f} s ({gi['lm_iterations']} iterations, "
                 f"{gi['model_evaluations']} batched model evaluations "
                 f"{gi['seconds_model']:.2f} s, EVO's factors with drift "
                 f"{gi['seconds_drift_model']:.2f} s); ratio = times slower than graph-batch"),
        BenchRow("tight", "custom magnetic factor, linearization per sample (64 readings)",
                 b["custom_factor_us"], "us", "two built-in factors (GPSFactorArm + "
                 "AttitudeFactorPose3)", per_sample, b["custom_factor_us"] / per_sample,
                 "", f"cached (the batch already evaluated): {b['custom_factor_cached_us']:.1f} "
                 "us; the model of every sample is evaluated in one vectorised call per set of "
                 "poses, each callback only looks its factor up"),
    ]


def main(argv: list[str] | None = None) -> int:
    from .table import format_table

    args = sys.argv[1:] if argv is None else argv
    print(format_table(bench_rows(quick=bool(args and args[0] == "quick")), {}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
