"""Speed benchmark of every component, with ratios against simple references run alongside.

``fusionlab bench`` (or ``python -m evaluation.bench``) prints one table. Absolute times on a
shared machine are noisy; each figure therefore comes with a reference measured in the same run
(real time for the simulator, a per-sample ``scipy.optimize.least_squares`` loop for the magnetic
solver, ...), and the ratio is the number to compare across machines.

One module per component, each with ``bench_rows(quick) -> list[BenchRow]``:
:mod:`~evaluation.bench.simulation` (and the recording the methods are timed on),
:mod:`~evaluation.bench.solver` (``python -m evaluation.bench.solver``),
:mod:`~evaluation.bench.filters` (``python -m evaluation.bench.filters``),
:mod:`~evaluation.bench.graph`, :mod:`~evaluation.bench.tight` (``python -m
evaluation.bench.tight``); the network's benchmark is its own package's
(``deep.bench.bench_rows``). :mod:`~evaluation.bench.run` runs them (:data:`COMPONENTS`,
:func:`run_bench`), :mod:`~evaluation.bench.table` holds :class:`BenchRow` and the table.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = [
    "BenchRow",
    "run_bench",
    "bench_simulation",
    "bench_recording",
    "COMPONENTS",
    "format_table",
    "bench_filters",
    "reference_step_us",
    "DESIGN_REFERENCE_US",
    "bench_solver",
]

# loaded on first use, so that ``python -m evaluation.bench.solver`` (or ``.filters``) runs a
# module the package has not imported yet
_WHERE = {
    "BenchRow": "table", "format_table": "table",
    "run_bench": "run", "COMPONENTS": "run",
    "bench_simulation": "simulation", "bench_recording": "simulation",
    "bench_filters": "filters", "reference_step_us": "filters", "DESIGN_REFERENCE_US": "filters",
    "bench_solver": "solver",
}

if TYPE_CHECKING:
    from .filters import DESIGN_REFERENCE_US, bench_filters, reference_step_us
    from .run import COMPONENTS, run_bench
    from .simulation import bench_recording, bench_simulation
    from .solver import bench_solver
    from .table import BenchRow, format_table


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
