"""Throughput of the batched 5-DoF magnetic solver against a per-sample scipy loop.

Both solve the same readings: a realistic, warm-started trajectory (the default magnetic model:
exact ring field, sensor errors, coil residual, noise) at 50 Hz. The batched solver runs the
whole trajectory; the reference ``scipy.optimize.least_squares`` loop (same model, analytic
Jacobian, warm-started from the previous sample) runs a contiguous subset, and its rate is
per sample. Run ``python -m evaluation.bench.solver``.
"""

from __future__ import annotations

import os
import time

import numpy as np

from fusionlab.sim.mag_solver import solve_batch, solve_scipy_loop
from fusionlab.sim.magnetics import (
    DEFAULT_MAGNETIC_PARAMS,
    draw_array,
    ring_moment,
    sample_motion,
    simulate_hall,
)

from .table import BenchRow

__all__ = ["bench_solver", "bench_rows"]


def bench_solver(n_samples: int = 4000, seed: int = 0, n_loop: int = 300, repeats: int = 3) -> dict:
    """Measure solves per second of :func:`solve_batch` and of :func:`solve_scipy_loop`.

    The batched rate is the best of ``repeats`` runs over all ``n_samples``; the loop runs once
    over the first ``n_loop`` samples. Rates are given per wall-clock second and per CPU second
    of this process (the latter is steadier on a shared machine). On a loaded machine, setting
    OPENBLAS_NUM_THREADS=1 keeps OpenBLAS from spinning threads against the other jobs. Returns
    a dict of plain numbers.
    """
    if n_samples < 1 or n_loop < 1 or repeats < 1:
        raise ValueError("n_samples, n_loop and repeats must be >= 1")
    rng = np.random.default_rng(seed)
    params = DEFAULT_MAGNETIC_PARAMS
    array = draw_array(params, rng)
    t, p, u = sample_motion(n_samples, 50.0, rng)
    bz = simulate_hall(p, u, t, array, params, rng).bz_T
    moment = ring_moment(params)

    solve_batch(bz[: min(n_samples, 64)], array, moment)  # warm up caches and imports
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        batched = solve_batch(bz, array, moment)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    n_ref = min(n_loop, n_samples)
    t0, c0 = time.perf_counter(), time.process_time()
    loop = solve_scipy_loop(bz[:n_ref], array, moment)
    loop_s, loop_cpu = time.perf_counter() - t0, time.process_time() - c0

    both = batched.valid[:n_ref] & loop.valid
    diff = np.linalg.norm(batched.positions_S[:n_ref] - loop.positions_S, axis=1)[both]
    err = np.linalg.norm(batched.positions_S - p, axis=1)[batched.valid]
    batched_rate = n_samples / best
    loop_rate = n_ref / loop_s
    return {
        "n_samples": n_samples,
        "n_loop_samples": n_ref,
        "batched_solves_per_s": batched_rate,
        "loop_solves_per_s": loop_rate,
        "speedup": batched_rate / loop_rate,
        "batched_cpu_solves_per_s": n_samples / best_cpu,
        "loop_cpu_solves_per_s": n_ref / loop_cpu,
        "cpu_speedup": (n_samples / best_cpu) / (n_ref / loop_cpu),
        "batched_mean_iterations": float(batched.iterations.mean()),
        "batched_valid_fraction": float(batched.valid.mean()),
        "max_position_diff_vs_loop_m": float(diff.max()) if diff.size else float("nan"),
        "mean_position_error_mm": float(err.mean() * 1e3) if err.size else float("nan"),
        "cpu_count": os.cpu_count() or 0,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"),
    }


def bench_rows(quick: bool = False) -> list[BenchRow]:
    """Rows for ``fusionlab bench``: batched solver vs the per-sample scipy loop, same inputs."""
    r = bench_solver(n_samples=1000 if quick else 4000, n_loop=100 if quick else 300,
                     repeats=1 if quick else 3)
    return [
        BenchRow(component="magnetic solver", figure=f"batched LM, {r['n_samples']} samples",
                 value=r["batched_solves_per_s"], unit="solves/s",
                 reference="scipy least_squares loop", reference_value=r["loop_solves_per_s"],
                 ratio=r["speedup"], aim=">= 20 000 solves/s and >= 20x"),
        BenchRow(component="magnetic solver", figure="batched LM per CPU-second",
                 value=r["batched_cpu_solves_per_s"], unit="solves/CPU-s",
                 reference="scipy loop per CPU-second",
                 reference_value=r["loop_cpu_solves_per_s"], ratio=r["cpu_speedup"], aim="",
                 note=f"load average {r['load_average_1min']:.1f}"),
    ]


if __name__ == "__main__":
    r = bench_solver()
    print(
        f"batched solver : {r['batched_solves_per_s']:10.0f} solves/s "
        f"({r['n_samples']} samples, {r['batched_mean_iterations']:.2f} LM iterations each, "
        f"{100 * r['batched_valid_fraction']:.1f} % valid)"
    )
    print(
        f"scipy loop     : {r['loop_solves_per_s']:10.0f} solves/s ({r['n_loop_samples']} samples)"
    )
    print(f"speedup        : {r['speedup']:10.1f} x")
    print(
        f"per CPU second : {r['batched_cpu_solves_per_s']:10.0f} vs "
        f"{r['loop_cpu_solves_per_s']:.0f} solves/s, {r['cpu_speedup']:.1f} x "
        "(process time: less sensitive to other jobs on the machine)"
    )
    print(
        f"agreement      : max |dp| {r['max_position_diff_vs_loop_m'] * 1e6:.2f} um "
        f"(mean error vs truth {r['mean_position_error_mm']:.2f} mm)"
    )
    print(f"machine        : {r['cpu_count']} CPUs, load average {r['load_average_1min']:.2f}")
