"""``fusionlab bench``: every component's benchmark, one table, optionally saved as JSON.

Each component is a function ``(quick) -> list[BenchRow]``; a component whose module is missing
or fails is reported as such and the others still run.
"""

from __future__ import annotations

import importlib
import json
import traceback
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from . import filters, graph, solver, tight
from .simulation import bench_simulation
from .table import BenchRow, format_table

__all__ = ["COMPONENTS", "run_bench"]


def _component(module: str, function: str) -> Callable[[bool], list[BenchRow]]:
    """A benchmark living in another module: ``function(quick) -> list[BenchRow | dict]``."""

    def run(quick: bool) -> list[BenchRow]:
        fn = getattr(importlib.import_module(module), function)
        rows = fn(quick=quick)
        return [r if isinstance(r, BenchRow) else BenchRow(**r) for r in rows]

    run.__name__ = f"{module}.{function}"
    return run


#: component name -> benchmark function (quick) -> rows
COMPONENTS: dict[str, Callable[[bool], list[BenchRow]]] = {
    "simulation": bench_simulation,
    "magnetic solver": solver.bench_rows,
    "filters": filters.bench_rows,
    "graph": graph.bench_rows,
    "tight": tight.bench_rows,
    # the network's own benchmark, in its package (deep/bench.py)
    "deep": _component("deep.bench", "bench_rows"),
}


def run_bench(quick: bool = False, out: Path | None = None,
              components: list[str] | None = None) -> tuple[list[BenchRow], dict[str, str]]:
    """Run the benchmarks, print the table, optionally save JSON. Returns (rows, failures)."""
    from fusionlab.errors import ConfigError

    names = components or list(COMPONENTS)
    unknown = [n for n in names if n not in COMPONENTS]
    if unknown:
        raise ConfigError(f"unknown benchmark component(s) {unknown}; known: {list(COMPONENTS)}")
    rows: list[BenchRow] = []
    failures: dict[str, str] = {}
    for name in names:
        try:
            rows.extend(COMPONENTS[name](quick))
        except ModuleNotFoundError as e:
            failures[name] = f"module {e.name} not available"
        except Exception as e:  # a component failing must not stop the others
            failures[name] = f"{type(e).__name__}: {e}"
            traceback.print_exc()
    print(format_table(rows, failures))
    if out is not None:
        from fusionlab.io import atomic_write

        with atomic_write(Path(out)) as tmp:
            Path(tmp).write_text(json.dumps({"rows": [asdict(r) for r in rows],
                                             "failures": failures}, indent=2))
    return rows, failures
