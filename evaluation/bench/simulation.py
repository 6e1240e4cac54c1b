"""The simulator's speed, and the one simulated recording the method benchmarks run on."""

from __future__ import annotations

import time

from fusionlab.types import Recording

from .table import BenchRow

__all__ = ["bench_simulation", "bench_recording"]


def bench_simulation(quick: bool = False) -> list[BenchRow]:
    """Wall time to simulate a preset, against the real time the recordings span."""
    from fusionlab.sim import simulate_preset

    preset = "smoke" if quick else "benchmark"
    t0 = time.perf_counter()
    ds = simulate_preset(preset, seed=0)
    wall = time.perf_counter() - t0
    span = sum(float(r.evo.t[-1] - r.evo.t[0]) for r in ds.recordings.values())
    frames = sum(len(r.evo) for r in ds.recordings.values())
    return [
        BenchRow("simulation", f"simulate preset '{preset}' ({len(ds)} recordings, "
                 f"{frames} frames)", wall, "s", "recorded time", span, span / wall,
                 "benchmark in well under a minute", "ratio: x real time"),
    ]


def bench_recording(quick: bool = False, *, include_hall: bool = False) -> Recording:
    """The recording speed is measured on: the benchmark lab's first recording (stomach 0,
    camera 0, seed 0), 3000 frames (600 when quick); ``include_hall`` keeps the raw Hall
    readings."""
    from fusionlab.sim.simulate import SimConfig, draw_lab, simulate_recording

    config = SimConfig(include_hall=include_hall)
    return simulate_recording(config, draw_lab(config, 0), seed=0, stomach=0, camera=0,
                              n_frames=600 if quick else 3000)
