"""Evaluation: metrics, the comparison harness, plots, report, claims, sweeps, benchmarks.

``from evaluation import compare`` works; the harness (and matplotlib) load on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["compare", "ComparisonResult", "write_report", "evaluate_claims", "comparison_bound"]

_WHERE = {
    "compare": "evaluation.harness",
    "ComparisonResult": "evaluation.harness",
    "write_report": "evaluation.report",
    "evaluate_claims": "evaluation.claims",
    "comparison_bound": "evaluation.bound",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'evaluation' has no attribute '{name}'")
