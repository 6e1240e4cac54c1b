"""The sweep's figure: RMSE against the varied factor, one colour per method."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .model import METRICS, SweepResult

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_sweep"]

_PLOTTED = ("translation_mm", "rotation_deg", "direction_deg")
_DPI = 110


def _log_if_wide(ax: Any, values: Sequence[float]) -> None:
    """Log y axis when the positive values span more than a factor 30."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    v = np.array([x for x in values if x is not None and np.isfinite(x) and x > 0])
    if v.size == 0 or float(v.max()) / float(v.min()) <= 30:
        return
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_sweep(result: SweepResult, path: str | os.PathLike[str]) -> Path:
    """RMSE against the factor (translation, rotation, direction), one colour per method.

    Colours and line styles are the comparison figures' (:func:`evaluation.plots.method_styles`).
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from ..plots import method_styles

    f = result.factor
    x = np.array([f.display(v) for v in result.values])
    styles = method_styles(list(result.methods))
    fig: Figure = Figure(figsize=(14.0, 4.8), dpi=_DPI, layout="constrained")
    shown: set[str] = set()
    for j, metric in enumerate(_PLOTTED):
        ax = fig.add_subplot(1, len(_PLOTTED), j + 1)
        everything: list[float] = []
        for m, row in result.series(metric).items():
            y = np.array([np.nan if v is None else v for v in row], dtype=float)
            if not np.isfinite(y).any():
                continue
            shown.add(m)
            st = styles[m]
            ax.plot(x, y, marker="o", ms=4, **st.line())
            everything += [v for v in row if v is not None]
        _log_if_wide(ax, everything)
        ax.set_xlabel(f.axis_label())
        ax.set_title(METRICS[metric], fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.set_xticks(x)
    handles = [Line2D([], [], **{**styles[m].line(), "lw": 1.8, "alpha": 1.0}, marker="o", ms=4,
                      label=m) for m in result.methods if m in shown]
    missing = [f"{m} ({'/'.join(sorted(set(s)))})" for m, s in result.statuses().items()
               if m not in shown]
    if missing:
        handles.append(Line2D([], [], ls="none", label="not shown: " + ", ".join(missing)))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(max(len(handles), 1), 5),
               fontsize=9, frameon=False)
    p = result.protocol.get("preset", {})
    fig.suptitle(f"{result.kind.value} sweep: {f.label} ({p.get('name', '')}, seed "
                 f"{result.protocol.get('seed')}; magnetic-only has no rotation)", fontsize=11)
    out = Path(path)
    fig.savefig(out, format="png", dpi=_DPI)
    return out
