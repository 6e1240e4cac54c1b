"""Sweeps: re-simulate with one factor varied, run the methods, RMSE against the factor.

``run_sweep(kind, values, methods)`` simulates one dataset per value of the varied factor, runs
:func:`evaluation.harness.compare` on each (same protocol as ``fusionlab compare``: fit on the
``paper`` split's training part, estimate its test part, score without alignment) and returns a
:class:`SweepResult`; with ``out_dir`` it writes ``results.json``, ``rmse_vs_<kind>.png`` and
``report.md`` there, atomically. Its numbers feed claim C4 (:meth:`SweepResult.offset_sweep`,
:func:`read_offset_sweep`; judged in :mod:`evaluation.claims`) and C3 (the claims table evaluated
at every misalignment).

One trade per module; every public name is importable from this package:

- :mod:`~evaluation.sweeps.factors`: the factors (offset, calibration, noise), their units,
  defaults and ranges, and how a level maps onto the simulator's own variations
  (:mod:`fusionlab.sim.variations`);
- :mod:`~evaluation.sweeps.data`: the data per value (:data:`SWEEP_PRESETS`, the lab and the
  recordings' seed);
- :mod:`~evaluation.sweeps.options`: the default methods and :class:`SweepOptions`;
- :mod:`~evaluation.sweeps.deep_plan`: how the deep methods meet the swept data
  (:class:`DeepTraining`: the benchmark's network, trained once, or trained per value);
- :mod:`~evaluation.sweeps.model`: the result types :class:`SweepPoint`, :class:`SweepResult`;
- :mod:`~evaluation.sweeps.run`: :func:`run_sweep`;
- :mod:`~evaluation.sweeps.plots`, :mod:`~evaluation.sweeps.markdown`,
  :mod:`~evaluation.sweeps.io`: the figure, ``report.md``, writing and reading the folder;
- :mod:`~evaluation.sweeps.regime`: the regime map, two factors varied together
  (``fusionlab regime``): which method wins in each cell and by how much, the cells stored as
  they finish (:class:`evaluation.study.CellStore`).

**Engine**: every value is one task of :func:`evaluation.engine.run_tasks` (``backend``,
``address``, ``workers`` of :func:`run_sweep`): one Ray task per value by default when Ray is
installed (each holds one value's data; its deep training, if per value, runs in it), else the
values one after the other in this process, with a note; both give the same results (a test).

**Run time** of the default sweeps (5 values, the 7 default methods, serially with 2 workers,
on the shared 2-core development machine; the benchmark dataset already cached, the shipped
benchmark checkpoint present): offset 49-78 s, noise 56 s, calibration 156 s (a training per
value). Without a shipped checkpoint the offset and noise sweeps add the benchmark's training,
at most ``deep_budget_s`` (300 s), and a first run adds the benchmark's simulation (about 20 s).
"""

from __future__ import annotations

from .data import (
    SWEEP_PRESETS,
    recording_seed,
    resolve_preset,
    simulate_factors_dataset,
    simulate_sweep_dataset,
)
from .deep_plan import PretrainedDeep
from .factors import (
    FACTORS,
    FactorSpec,
    NoiseTarget,
    SweepKind,
    check_factor_acts,
    check_values,
    misaligned_lab,
    sweep_config,
)
from .io import read_offset_sweep, read_sweep, write_sweep
from .markdown import render_markdown
from .model import METRICS, SWEEP_FORMAT, SWEEP_VERSION, SweepPoint, SweepResult
from .options import (
    DEEP_METHOD,
    DEFAULT_DEEP_BUDGET_S,
    DEFAULT_METHODS,
    EXTRA_DEEP_METHODS,
    DeepTraining,
    SweepOptions,
    default_methods,
)
from .plots import plot_sweep
from .regime import (
    DEFAULT_REGIME_METHODS,
    REGIME_DEEP,
    RegimeCell,
    RegimePlan,
    cell_decision,
    regime_cells,
    run_regime,
    summarise_regime,
    write_regime_report,
)
from .run import run_sweep

__all__ = [
    "SweepKind",
    "NoiseTarget",
    "DeepTraining",
    "FactorSpec",
    "FACTORS",
    "SWEEP_PRESETS",
    "DEFAULT_METHODS",
    "EXTRA_DEEP_METHODS",
    "default_methods",
    "DEEP_METHOD",
    "DEFAULT_DEEP_BUDGET_S",
    "SweepOptions",
    "SweepPoint",
    "SweepResult",
    "PretrainedDeep",
    "run_sweep",
    "check_values",
    "check_factor_acts",
    "resolve_preset",
    "recording_seed",
    "sweep_config",
    "misaligned_lab",
    "simulate_sweep_dataset",
    "simulate_factors_dataset",
    "plot_sweep",
    "render_markdown",
    "write_sweep",
    "read_sweep",
    "read_offset_sweep",
    "SWEEP_FORMAT",
    "SWEEP_VERSION",
    "METRICS",
    "RegimeCell",
    "RegimePlan",
    "REGIME_DEEP",
    "DEFAULT_REGIME_METHODS",
    "regime_cells",
    "run_regime",
    "cell_decision",
    "summarise_regime",
    "write_regime_report",
]
