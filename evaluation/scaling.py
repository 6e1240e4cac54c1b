"""Learning curves: does more training data close the deep methods' gap? (``fusionlab scaling``)

Every method is fitted on a growing training part of **one lab** and scored on **one fixed test
set** (:func:`evaluation.datasets.scaling_splits`): sizes are multiples of the paper split's
training part (36 000 camera frames on the benchmark), ``1/k`` of its recordings below 1x and
``K`` takes (new recordings of every stomach-camera pair in the same lab,
``fusionlab simulate --takes``) above. Validation (early stopping) and test parts are the paper
split's on the first take at every size, so only the training data change.

The grid is the multi-seed study's (:class:`evaluation.study.StudyCell` cells on the engine,
stored as they finish, so the same command resumes): per size one cell with every method at
training seed 0, and at the sizes up to ``seeded_up_to`` one deep-only cell per further
training seed.

**Training budget.** The deep methods' epoch counts are budgets in samples seen, not in epochs:
at size ``f`` the maximum epochs are ``max(min(10, epochs), ceil(epochs / f))``, the early-stopping
and learning-rate patiences ``ceil(patience / f)`` and ``ceil(lr_patience / f)`` (at least 3
and 2), so every size gets the optimiser steps of ``epochs`` passes over the 1x data (twice
that at most, from the floor, at 16x) and stops after the same number of samples without
improvement. At 1x with training seed 0 this is the shipped checkpoints' budget (60-80 epochs,
patience 20), so their files are used there (their weights, config and training part match).

**Statistics.** Each method's pooled RMSE has a 95 % cluster-bootstrap interval
(:func:`evaluation.units.pooled_interval`): over training seeds, then test recordings, where a
size has several training seeds, over the recordings otherwise. The gap to the best calibrated
classical fuser at the same size is the paired ratio (:func:`evaluation.units.paired`: the
geometric mean of per-recording RMSE ratios, paired bootstrap interval), each training seed
paired with the classical fuser on the same recordings. The answer: the smallest size at which
a deep method's ratio is at most ``target`` (1.2) in translation *and* rotation, or none; and a
fit of ``a + b n^-c`` to its translation curve (:func:`scipy.optimize.curve_fit`), whose ``a``
is the asymptote the curve approaches (indicative with few sizes; the fit's standard error is
given).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fusionlab.errors import ConfigError
from fusionlab.progress import ProgressFn, noop_progress

from .datasets import scaling_split_name, takes_for_sizes
from .study import CellStore, StudyCell, interval_dict, run_grid
from .units import UnitTable, concat, paired, pooled_interval

__all__ = ["SCALING_FORMAT", "DEFAULT_SIZES", "ScalingPlan", "epoch_budget", "scaling_cells",
           "summarise_scaling", "write_scaling_report", "check_scaling_target", "run_scaling"]

SCALING_FORMAT = "fusionlab-scaling"
SCALING_VERSION = 1
DEFAULT_SIZES = (0.25, 1.0, 4.0, 16.0)
_METRICS = ("translation_mm", "rotation_deg")


def epoch_budget(size: float, *, epochs: int = 80, patience: int = 20, lr_patience: int = 6,
                 min_epochs: int = 10) -> tuple[tuple[str, Any], ...]:
    """The deep methods' run options at ``size`` (see the module docstring: a budget in
    samples seen)."""
    if not size > 0:
        raise ConfigError(f"size must be > 0, got {size}")
    return (("max_epochs", max(min(min_epochs, epochs), math.ceil(epochs / size))),
            ("patience", max(3, math.ceil(patience / size))),
            ("lr_patience", max(2, math.ceil(lr_patience / size))))


@dataclass(frozen=True)
class ScalingPlan:
    """What ``fusionlab scaling`` runs."""

    preset: str = "benchmark"
    seed: int = 0
    sizes: tuple[float, ...] = DEFAULT_SIZES
    deep_methods: tuple[str, ...] = ("endo-vmfusenet", "endo-vmfusenet-anchored")
    classical_methods: tuple[str, ...] = ("ekf", "graph-batch")
    train_seeds: tuple[int, ...] = (0, 1, 2)
    #: sizes up to this one get every training seed; larger ones seed 0 only
    seeded_up_to: float = 1.0
    epochs: int = 80  #: the 1x budget (epochs at 1x; see :func:`epoch_budget`)
    deep: str = "auto"

    def __post_init__(self) -> None:
        if not self.sizes:
            raise ConfigError("the learning curve needs at least one size")
        if not self.deep_methods and not self.classical_methods:
            raise ConfigError("the learning curve needs a method")
        if 0 not in self.train_seeds:
            raise ConfigError("--train-seeds must include 0 (the seed every size has)")


def scaling_cells(plan: ScalingPlan) -> list[StudyCell]:
    """The grid, smallest size first: a run stopped part of the way (out of time) leaves the
    curve complete up to some size, with all its training seeds, and resumes from there."""
    takes = takes_for_sizes(plan.sizes)
    methods = tuple(plan.classical_methods) + tuple(plan.deep_methods)
    cells: list[StudyCell] = []
    for size in sorted(plan.sizes):
        common = dict(preset=plan.preset, seed=plan.seed, split=scaling_split_name(size),
                      deep=plan.deep, takes=takes, scaling=tuple(plan.sizes),
                      deep_options=epoch_budget(size, epochs=plan.epochs))
        cells.append(StudyCell(methods=methods, train_seed=0, **common))
        if size <= plan.seeded_up_to and plan.deep_methods:
            cells += [StudyCell(methods=tuple(plan.deep_methods), train_seed=t, **common)
                      for t in plan.train_seeds if t != 0]
    return cells


def run_scaling(plan: ScalingPlan, *, backend: str = "ray", address: str | None = None,
                workers: int | None = None, progress: ProgressFn = noop_progress,
                store: CellStore | None = None, stored_only: bool = False) -> dict[str, Any]:
    """Simulate (or find) the dataset, run the grid, and summarise it. ``stored_only``: run
    nothing, summarise the cells ``store`` already holds (a run still going, or stopped) and
    name the missing ones."""
    from .datasets import cached_preset

    t0 = time.perf_counter()
    takes = takes_for_sizes(plan.sizes)
    if not stored_only:  # once, here: every cell then finds the file in the cache
        cached_preset(plan.preset, plan.seed, takes=takes, scaling=tuple(plan.sizes),
                      progress=progress)
    cells = scaling_cells(plan)
    missing: list[str] = []
    if stored_only:
        if store is None:
            raise ConfigError("a report of the stored cells needs the cell store")
        results = []
        for c in cells:
            r = store.load(c)
            if r is None:
                missing.append(c.label)
            else:
                results.append(r)
        if not any(not r["cell"].get("train_seed") for r in results):
            raise ConfigError(f"no finished cell in {store.directory} for this plan yet")
    else:
        results = run_grid(cells, backend=backend, address=address, workers=workers,
                           progress=progress, store=store)
    out = summarise_scaling(results, plan)
    out["missing_cells"] = missing
    out["dataset"] = {"takes": takes, "fingerprints": sorted({str(r.get("fingerprint"))
                                                             for r in results})}
    out["wall_time_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------------------------
# summary
# ----------------------------------------------------------------------------------------------
def _relabel(table: UnitTable, seed: int) -> UnitTable:
    """The table with every unit's seed set to ``seed`` (a training seed as the bootstrap's
    outer cluster)."""
    return replace(table, units=tuple((seed, rec) for _, rec in table.units))


def _pair_table(a: UnitTable, name: str, b: UnitTable, other: str, seed: int) -> UnitTable:
    """``name`` from ``a`` beside ``other`` from ``b`` on the same test recordings (the units of
    a training seed's cell and of the main cell), their seed set to ``seed``."""
    if a.units != b.units or a.frames != b.frames or a.lengths_m != b.lengths_m:
        raise ValueError("cells to pair must score the same test recordings")
    return _relabel(UnitTable(a.frames, a.units, a.lengths_m,
                              {name: a.methods[name], other: b.methods[other]}), seed)


def summarise_scaling(cells: Sequence[Mapping[str, Any]], plan: ScalingPlan) -> dict[str, Any]:
    """Per size and method: pooled RMSE intervals, the paired ratio to the best calibrated
    classical fuser, training time and memory; the answer per deep method."""
    by_size: dict[float, list[Mapping[str, Any]]] = {}
    for c in cells:
        size = float(c["cell"]["split"][1:])
        by_size.setdefault(size, []).append(c)
    sizes: list[dict[str, Any]] = []
    for size in sorted(by_size):
        group = by_size[size]
        main = next((c for c in group if not c["cell"].get("train_seed")), None)
        if main is None:  # only extra training seeds stored so far: wait for the main cell
            continue
        tables = {int(c["cell"].get("train_seed") or 0): UnitTable.from_dict(c["units"]["own"])
                  for c in group}
        row: dict[str, Any] = {"size": size, "split": main["cell"]["split"],
                               "test_frames": int(sum(main["n_frames"].values())),
                               "methods": {}, "peak_rss_mib": max(
                                   float(c.get("peak_rss_mib") or 0.0) for c in group),
                               "wall_time_s": sum(float(c["wall_time_s"]) for c in group)}
        classical = [m for m in plan.classical_methods if m in tables[0].methods]
        for name in plan.classical_methods + plan.deep_methods:
            seeds = sorted(t for t, tab in tables.items() if name in tab.methods)
            if not seeds:
                row["methods"][name] = {"status": main["methods"].get(name, {}).get("status",
                                                                                     "absent")}
                continue
            joined = concat([_relabel(tables[t], t) for t in seeds])
            m: dict[str, Any] = {
                "status": main["methods"][name]["status"], "train_seeds": seeds,
                **{k: interval_dict(pooled_interval(joined, name, k)) for k in _METRICS},
                "per_seed": {str(t): {k: interval_dict(pooled_interval(tables[t], name, k))
                                      for k in _METRICS} for t in seeds},
                "fit_time_s": [next(c for c in group if int(c["cell"].get("train_seed") or 0)
                                    == t)["methods"][name].get("fit_time_s") for t in seeds],
            }
            trainings = [c["methods"][name].get("training") for c in group
                         if name in c["methods"] and c["methods"][name].get("training")]
            if trainings:
                m["training"] = trainings
                m["train_frames"] = trainings[0].get("train_frames")
            row["methods"][name] = m
        # the best calibrated classical fuser at this size, by pooled translation RMSE
        best = min(classical, default=None,
                   key=lambda n: (row["methods"][n].get("translation_mm") or {}).get(
                       "value", math.inf))
        row["best_classical"] = best
        if best is not None:
            for name in plan.deep_methods:
                m = row["methods"].get(name, {})
                if "train_seeds" not in m:
                    continue
                pairs = concat([_pair_table(tables[t], name, tables[0], best, t)
                                for t in m["train_seeds"]])
                m["ratio_to_best"] = {}
                for k in _METRICS:
                    pc = paired(pairs, name, k, best, k)
                    m["ratio_to_best"][k] = None if pc is None else pc.to_dict()
        sizes.append(row)
    answers = {name: _answer(sizes, name, plan) for name in plan.deep_methods}
    return {"format": SCALING_FORMAT, "version": SCALING_VERSION, "plan": _plan_dict(plan),
            "sizes": sizes, "answers": answers,
            "cells": [{k: v for k, v in c.items() if k != "units"} for c in cells]}


def _plan_dict(plan: ScalingPlan) -> dict[str, Any]:
    from dataclasses import asdict

    return json.loads(json.dumps(asdict(plan)))


TARGET_RATIO = 1.2


def _answer(sizes: Sequence[Mapping[str, Any]], name: str, plan: ScalingPlan
            ) -> dict[str, Any]:
    """The smallest size within :data:`TARGET_RATIO` of the best classical fuser in both
    metrics (point estimate; ``sure`` when the interval's upper end is too), and the fitted
    asymptote of the translation curve."""
    within = sure = None
    for row in sizes:
        r = row["methods"].get(name, {}).get("ratio_to_best") or {}
        vals = [r.get(k) for k in _METRICS]
        if any(v is None for v in vals):
            continue
        if within is None and all(v["ratio"]["value"] <= TARGET_RATIO for v in vals):
            within = row["size"]
        if sure is None and all(v["ratio"]["high"] <= TARGET_RATIO for v in vals):
            sure = row["size"]
    return {"target_ratio": TARGET_RATIO, "within_at_size": within,
            "surely_within_at_size": sure, "asymptote": _asymptote(sizes, name)}


def _asymptote(sizes: Sequence[Mapping[str, Any]], name: str) -> dict[str, Any] | None:
    """Fit T(f) = a + b f^-c (a, b >= 0, 0 < c <= 2) to the pooled translation RMSE, weighted
    by the intervals' half-widths; None with fewer than 4 sizes (3 parameters)."""
    import numpy as np
    from scipy.optimize import curve_fit

    pts = [(row["size"], row["methods"][name]["translation_mm"]) for row in sizes
           if (row["methods"].get(name) or {}).get("translation_mm")]
    if len(pts) < 4:
        return None
    f = np.array([p[0] for p in pts])
    y = np.array([p[1]["value"] for p in pts])
    sd = np.array([max((p[1]["high"] - p[1]["low"]) / 3.92, 1e-3) for p in pts])

    def model(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
        return a + b * x ** (-c)

    try:
        popt, pcov = curve_fit(model, f, y, p0=(y.min() * 0.8, max(y[0] - y.min(), 1e-3), 0.5),
                               sigma=sd, absolute_sigma=True,
                               bounds=([0.0, 0.0, 1e-3], [np.inf, np.inf, 2.0]), maxfev=20000)
    except (RuntimeError, ValueError) as e:
        return {"error": str(e)}
    se = np.sqrt(np.clip(np.diag(pcov), 0.0, None))
    return {"a_mm": float(popt[0]), "a_se_mm": float(se[0]), "b_mm": float(popt[1]),
            "c": float(popt[2]), "n_sizes": len(pts)}


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------
def _fmt(iv: Mapping[str, Any] | None) -> str:
    if not iv:
        return "–"
    return f"{iv['value']:.3g} [{iv['low']:.3g}, {iv['high']:.3g}]"


def render_scaling(d: Mapping[str, Any], figure: str | None, command: str) -> str:
    plan = d["plan"]
    lines = ["# Learning curves: does more training data close the gap?", "",
             f"Preset `{plan['preset']}`, dataset seed {plan['seed']} (a development seed), one "
             "lab; training sizes as multiples of the paper split's training part; the same "
             "validation and test parts at every size (the paper split's on the first take: "
             f"{d['sizes'][0]['test_frames'] if d['sizes'] else 0} test frames). Written by "
             f"`{command}`"
             + (f" in {d['wall_time_s']:.0f} s" if d.get("wall_time_s") else "") + ".", "",
             "Each value is the pooled RMSE on each method's own valid frames with its 95 % "
             "interval (cluster bootstrap over training seeds, then test recordings). The deep "
             "methods are learned (supervised by motion-capture ground truth), the classical "
             "ones calibrated on the same training part; epoch budgets scale as 1/size "
             "(`evaluation/scaling.py`).", ""]
    if d.get("missing_cells"):
        lines += [f"**Partial**: {len(d['missing_cells'])} cells of the plan have not finished; "
                  "the same command without `--report-only` resumes them (finished cells are "
                  "reused): " + "; ".join(d["missing_cells"]) + ".", ""]
    if figure:
        lines += [f"![learning curves]({figure})", ""]
    names = plan["classical_methods"] + plan["deep_methods"]
    lines += ["## Translation (mm) and rotation (deg)", "",
              "| size | training frames | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    for row in d["sizes"]:
        frames = next((m.get("train_frames") for m in row["methods"].values()
                       if m.get("train_frames")), None)
        cells = []
        for n in names:
            m = row["methods"].get(n, {})
            if "translation_mm" not in m:
                cells.append(m.get("status", "–"))
                continue
            seeds = len(m.get("train_seeds", []))
            extra = f" ({seeds} seeds)" if seeds > 1 else ""
            cells.append(f"{_fmt(m['translation_mm'])} mm / {_fmt(m['rotation_deg'])} deg"
                         + extra)
        lines.append(f"| {row['size']:g}x | {frames if frames else '–'} | "
                     + " | ".join(cells) + " |")
    lines += ["", "## Gap to the best calibrated classical fuser (paired ratio, 95 % interval)",
              "", "| size | best classical | " + " | ".join(
                  f"{n} T | {n} R" for n in plan["deep_methods"]) + " |",
              "|---|---|" + "---|---|" * len(plan["deep_methods"])]
    for row in d["sizes"]:
        cells = []
        for n in plan["deep_methods"]:
            r = (row["methods"].get(n) or {}).get("ratio_to_best") or {}
            for k in _METRICS:
                v = r.get(k)
                cells.append(_fmt(v["ratio"]) if v else "–")
        lines.append(f"| {row['size']:g}x | {row.get('best_classical') or '–'} | "
                     + " | ".join(cells) + " |")
    lines += ["", "## The answer", ""]
    for n, a in d["answers"].items():
        w, s = a["within_at_size"], a["surely_within_at_size"]
        txt = (f"within {a['target_ratio']:g}x of the best classical fuser in T and R from "
               f"{w:g}x" + (f" (interval too from {s:g}x)" if s is not None else
                            " (the interval's upper end never is)")) if w is not None else \
            f"never within {a['target_ratio']:g}x in T and R at the sizes run"
        asy = a.get("asymptote")
        if asy and "a_mm" in asy:
            txt += (f"; translation fit a + b f^-c: asymptote a = {asy['a_mm']:.3g} "
                    f"+- {asy['a_se_mm']:.2g} mm (c = {asy['c']:.2f}, {asy['n_sizes']} sizes)")
        else:
            txt += "; no asymptote fitted (it needs 4 sizes)"
        lines.append(f"- **{n}**: {txt}.")
    lines += ["", "## Time and memory", "",
              "| size | method | training frames | epochs run | s per epoch | training s | "
              "fit s |", "|---|---|---|---|---|---|---|"]
    for row in d["sizes"]:
        for n in names:
            m = row["methods"].get(n) or {}
            fits = [f for f in m.get("fit_time_s") or [] if f is not None]
            fit = f"{sum(fits) / len(fits):.0f}" if fits else "–"
            tr = m.get("training") or []
            if tr:
                ep = "/".join(str(t.get("epochs_run", "?")) for t in tr)
                spe = "/".join(f"{t.get('seconds_per_epoch', math.nan):.1f}" for t in tr)
                ts = "/".join(f"{t.get('train_seconds', math.nan):.0f}" for t in tr)
                lines.append(f"| {row['size']:g}x | {n} | {m.get('train_frames', '–')} | {ep} | "
                             f"{spe} | {ts} | {fit} |")
            elif "translation_mm" in m:
                lines.append(f"| {row['size']:g}x | {n} | – | – | – | – | {fit} |")
    lines += ["", "Largest resident memory of a process that ran a size's cells (MiB; the "
              "process may have run smaller cells, or simulated the dataset, before): "
              + ", ".join(f"{row['size']:g}x {row['peak_rss_mib']:.0f}" for row in d["sizes"])
              + ".", "",
              "Training seconds come from each checkpoint's record (a shipped or cached "
              "checkpoint: the run that trained it, on this machine class, one torch thread).",
              ""]
    return "\n".join(lines)


def plot_scaling(d: Mapping[str, Any], path: Path) -> None:
    """T and R pooled RMSE against training frames (log), 95 % intervals; classical dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plan = d["plan"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, k, unit in zip(axes, _METRICS, ("mm", "deg"), strict=True):
        for n in plan["classical_methods"] + plan["deep_methods"]:
            xs, ys, lo, hi = [], [], [], []
            for row in d["sizes"]:
                v = (row["methods"].get(n) or {}).get(k)
                if v:
                    xs.append(row["size"])
                    ys.append(v["value"])
                    lo.append(v["value"] - v["low"])
                    hi.append(v["high"] - v["value"])
            if xs:
                style = "--" if n in plan["classical_methods"] else "-"
                ax.errorbar(xs, ys, yerr=[lo, hi], fmt=style + "o", capsize=3, label=n)
        ax.set_xscale("log", base=2)
        ticks = [row["size"] for row in d["sizes"]]
        ax.set_xticks(ticks, [f"{t:g}x" for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("training data (x the paper split's training part)")
        ax.set_ylabel(f"{'translation' if k == 'translation_mm' else 'rotation'} RMSE ({unit})")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{plan['preset']} seed {plan['seed']}: learning curves on one fixed test set "
                 "(95 % intervals)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_scaling_target(out: str | os.PathLike[str], *, force: bool) -> None:
    """Raise the ConfigError :func:`write_scaling_report` would raise, before a long run."""
    from fusionlab.io.atomic import check_publish_target

    check_publish_target(out, kind="scaling", force=force)


def write_scaling_report(d: Mapping[str, Any], out_dir: str | os.PathLike[str], *,
                         force: bool = False, command: str = "fusionlab scaling") -> Path:
    """``results.json``, ``report.md`` and ``learning_curves.png``, published atomically."""
    from .publish import publish_report

    return publish_report(out_dir, d, kind="scaling", force=force, clean=True,
                          plot=plot_scaling, figure="learning_curves.png",
                          render=lambda fig: render_scaling(d, fig, command))
