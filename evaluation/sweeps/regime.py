"""The regime map: two factors varied together; in each cell, which method wins and by how much.

A **cell** is one value of each factor (:class:`RegimeCell`): the preset re-simulated with both
set (:func:`~evaluation.sweeps.data.simulate_factors_dataset`, the two
:func:`~evaluation.sweeps.factors.sweep_config` composed; the same lab draw and the same motions
in every cell, as in a sweep), the methods run on it as a sweep runs them (compare on the
``paper`` split: the classical methods calibrated on the cell's training part, the deep methods
retrained on it under a time budget or applied as the benchmark trained them), and the result
kept as its unit tables (:mod:`evaluation.units`). Every cell is one task of
:func:`evaluation.engine.run_tasks` (Ray or serial, the same cells either way) and is stored as
it finishes (:class:`evaluation.study.CellStore`), so the same command run again resumes.

**Per cell** (:func:`summarise_regime`, on the common frames): every method's pooled RMSE with its
95 % cluster-bootstrap interval over the test recordings (:func:`evaluation.units.pooled_interval`);
per metric of :data:`WINNER_METRICS` the **winner** (lowest pooled RMSE among the methods that
cover at least :data:`evaluation.units.MIN_COVERAGE` of the test frames, the claims' rule) and
the **margin**: the runner-up's RMSE over the winner's, paired recording by recording
(:func:`evaluation.units.paired`: geometric mean of the per-recording ratios with its 95 %
interval, Wilcoxon signed-rank test); the margin is *significant* when that test separates the
two in the winner's favour at 5 %, else the cell is a **tie** (:func:`cell_decision`).

**Deep methods** (:data:`REGIME_DEEP`): ``per-value`` retrains every deep method on each cell's
training part, each training capped at ``deep_budget_s`` (``DeepConfig.time_budget_s``)
and/or ``deep_epochs`` (``DeepConfig.max_epochs``; alone, no time cap, so that a cell's
network does not depend on the machine's load; early stopping on the cell's validation part
may end it sooner); ``pretrained`` applies the
benchmark's network (the shipped checkpoint for the seed, else one trained now on the
benchmark's training part) unchanged in every cell: cheap, and labelled as such in the report,
since the network never saw the cell's conditions (nor, off the benchmark preset or where a
factor changes the lab set-up, its lab).

The report (:func:`write_regime_report`): ``results.json`` (every cell's summary and unit
tables), ``regime.png`` (a heatmap per metric: cells coloured by the winner, annotated with the
winner's RMSE and the margin, pale with "tie" where the paired test does not separate winner and
runner-up) and ``report.md`` with the command that wrote it, published atomically
(:func:`fusionlab.io.atomic.publish_directory`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError
from fusionlab.options import parse_enum
from fusionlab.progress import ProgressFn, noop_progress

from ..engine import check_backend, require_ray, resolve_backend
from ..study import CellStore, format_interval, interval_dict, run_stored
from ..units import MIN_COVERAGE, UnitTable, paired, pooled_interval, pooled_rmse
from .data import SPLIT, recording_seed, resolve_preset, simulate_factors_dataset, truth_summary
from .deep_plan import _budget_words, _DeepPlan, _plan_facts, _prepare_model
from .factors import (
    FACTORS,
    NoiseTarget,
    SweepKind,
    check_factor_acts,
    check_seed,
    check_values,
    sweep_config,
)
from .options import DEFAULT_DEEP_BUDGET_S, DeepTraining
from .run import _entries, _run_methods

if TYPE_CHECKING:
    from ..harness import MethodEntry

__all__ = ["REGIME_FORMAT", "REGIME_VERSION", "REGIME_DEEP", "DEFAULT_REGIME_METHODS",
           "WINNER_METRICS", "RegimeCell", "RegimePlan", "regime_cells", "run_regime_cell",
           "run_regime", "cell_decision", "summarise_regime", "render_regime", "plot_regime",
           "check_regime_target", "write_regime_report"]

REGIME_FORMAT = "fusionlab-regime"
REGIME_VERSION = 1
#: How the deep methods meet the cells (the command line's names of the sweeps' modes).
REGIME_DEEP: dict[str, DeepTraining] = {"per-value": DeepTraining.PER_VALUE,
                                        "pretrained": DeepTraining.BENCHMARK}
#: The methods of a map when none are given: both sensors, the EKF, the batch graph, the network.
DEFAULT_REGIME_METHODS = ("evo-only", "magnetic-only", "ekf", "graph-batch",
                          "endo-vmfusenet-anchored")
#: The metrics a cell names a winner in (the figure's panels).
WINNER_METRICS: dict[str, tuple[str, str]] = {"translation_mm": ("translation", "mm"),
                                              "rotation_deg": ("rotation", "deg")}
#: The pooled RMSE every method is reported with, per cell.
_REPORTED = ("translation_mm", "rotation_deg", "direction_deg")
_MAX_CELLS = 100


def _shown(kind: str, v: float) -> str:
    f = FACTORS[SweepKind(kind)]
    return f"{f.display(v):g}"


@dataclass(frozen=True)
class RegimeCell:
    """One cell of a map: ``methods`` on ``preset`` re-simulated at ``seed`` with factor ``x`` at
    ``x_value`` and ``y`` at ``y_value`` (library units), the deep methods trained as
    ``deep_training`` says (a key of :data:`REGIME_DEEP`) within ``deep_budget_s`` (None: no
    time cap) and ``deep_epochs`` (None: the configuration's own)."""

    preset: str
    seed: int
    x: str
    x_value: float
    y: str
    y_value: float
    methods: tuple[str, ...]
    deep_training: str
    deep_budget_s: float | None
    noise_target: str = NoiseTarget.BOTH.value
    deep_epochs: int | None = None

    @property
    def label(self) -> str:
        return (f"{self.x} {_shown(self.x, self.x_value)}, "
                f"{self.y} {_shown(self.y, self.y_value)}")

    def key_fields(self) -> dict[str, Any]:
        """The cell as stored (:class:`evaluation.study.CellStore`); without an epoch cap,
        the key of the cells stored before there was one."""
        d = json.loads(json.dumps(asdict(self)))
        if d["deep_epochs"] is None:
            del d["deep_epochs"]
        return d

    def factors(self) -> tuple[tuple[str, float], tuple[str, float]]:
        return (self.x, self.x_value), (self.y, self.y_value)


@dataclass(frozen=True)
class _CellTask:
    """A cell as a task of :func:`evaluation.engine.run_tasks`: the cell and what its run needs
    beyond it (the classical methods' entries, the deep methods' plans and, when pretrained,
    their checkpoints' bytes, so that a task on another node of a cluster finds them)."""

    cell: RegimeCell
    entries: tuple[MethodEntry, ...]
    plans: Mapping[str, _DeepPlan]
    checkpoints: Mapping[str, bytes]
    workers: int | None  #: compare's worker processes inside the task

    @property
    def label(self) -> str:
        return self.cell.label

    def key_fields(self) -> dict[str, Any]:
        return self.cell.key_fields()


@dataclass(frozen=True)
class RegimePlan:
    """A map's grid and protocol, checked (:meth:`checked`): ConfigError for a bad factor name,
    value, method, deep mode or budget, and for a factor that changes nothing on the preset."""

    x: str
    x_values: tuple[float, ...]
    y: str
    y_values: tuple[float, ...]
    methods: tuple[str, ...] = DEFAULT_REGIME_METHODS
    preset: str = "benchmark"
    seed: int = 0
    deep_training: str = "per-value"
    deep_budget_s: float | None = None  #: None: the sweeps' default for the mode
    noise_target: str = NoiseTarget.BOTH.value
    #: epoch cap of each deep training (``DeepConfig.max_epochs``), the same on any machine
    #: where a time cap is not; None: the configuration's own. Given without a budget: no
    #: time cap
    deep_epochs: int | None = None

    def checked(self) -> RegimePlan:
        x = parse_enum(SweepKind, self.x, "factor").value
        y = parse_enum(SweepKind, self.y, "factor").value
        if x == y:
            raise ConfigError(f"the two factors of a regime map must differ, got {x} twice")
        xv, yv = check_values(x, self.x_values), check_values(y, self.y_values)
        if len(xv) * len(yv) > _MAX_CELLS:
            raise ConfigError(f"a regime map takes at most {_MAX_CELLS} cells, got "
                              f"{len(xv)} x {len(yv)}")
        spec = resolve_preset(self.preset)
        noise = parse_enum(NoiseTarget, self.noise_target, "noise target").value
        # each factor on the preset (the other at its first value): it must change the data
        check_factor_acts(x, xv, sweep_config(y, yv[0], spec.config, noise_target=noise),
                          spec.name, noise_target=noise)
        check_factor_acts(y, yv, sweep_config(x, xv[0], spec.config, noise_target=noise),
                          spec.name, noise_target=noise)
        if self.deep_training not in REGIME_DEEP:
            raise ConfigError(f"deep training must be one of {', '.join(REGIME_DEEP)}, got "
                              f"{self.deep_training!r}")
        mode = REGIME_DEEP[self.deep_training]
        b = self.deep_budget_s
        if b is not None and (isinstance(b, bool) or not isinstance(b, int | float)
                              or not math.isfinite(b) or b <= 0):
            raise ConfigError(f"the deep budget must be a positive number of seconds, got {b!r}")
        e = self.deep_epochs
        if e is not None and (isinstance(e, bool) or not isinstance(e, int) or e < 1):
            raise ConfigError(f"the deep epochs must be a whole number >= 1, got {e!r}")
        budget = (None if b is None and e is not None
                  else float(DEFAULT_DEEP_BUDGET_S[mode] if b is None else b))
        if isinstance(self.methods, str) or any(not isinstance(m, str) for m in self.methods):
            raise ConfigError("a regime map's methods are registry names (its cells are stored "
                              "by them)")
        _entries(list(self.methods))  # unknown or repeated names: ConfigError
        return RegimePlan(x, xv, y, yv, tuple(self.methods), spec.name, check_seed(self.seed),
                          self.deep_training, budget, noise, e)

    @property
    def mode(self) -> DeepTraining:
        return REGIME_DEEP[self.deep_training]


def regime_cells(plan: RegimePlan) -> list[RegimeCell]:
    """The cells of a checked plan, row by row: ``y`` outer, ``x`` inner."""
    assert plan.deep_budget_s is not None or plan.deep_epochs is not None, "a checked plan"
    return [RegimeCell(plan.preset, plan.seed, plan.x, xv, plan.y, yv, plan.methods,
                       plan.deep_training, plan.deep_budget_s, plan.noise_target,
                       plan.deep_epochs)
            for yv in plan.y_values for xv in plan.x_values]


def _deep_in_training_lab(cell: RegimeCell) -> bool:
    """Whether the cell's data are simulated in the lab the benchmark's network was trained in."""
    from fusionlab.sim.presets import PRESETS
    from fusionlab.sim.variations import same_lab

    config = resolve_preset(cell.preset).config
    for kind, value in cell.factors():
        if kind == SweepKind.CALIBRATION.value:
            return False
        config = sweep_config(kind, value, config, noise_target=cell.noise_target)
    return same_lab(PRESETS["benchmark"].config, config, cell.seed)


def run_regime_cell(task: _CellTask, progress: ProgressFn = noop_progress) -> dict[str, Any]:
    """One cell: simulate its data, run its methods (a deep method trained per cell trains
    here), keep the unit tables. Returns the cell's JSON-ready result (stored as it is)."""
    t0 = time.perf_counter()
    cell = task.cell
    progress(0, 1, "simulate")
    ds = simulate_factors_dataset(cell.factors(), preset=cell.preset, seed=cell.seed,
                                  noise_target=cell.noise_target)
    result, notes = _run_methods(ds, task.entries, task.plans, task.checkpoints, task.workers,
                                 cell.label, progress)
    ran = {m.name: m for m in result.methods} if result is not None else {}
    methods: dict[str, dict[str, Any]] = {}
    for name in cell.methods:
        m = ran.get(name)
        plan = task.plans.get(name)
        if m is None:  # a deep method without a model (missing package, failed training)
            methods[name] = {"status": (plan.status if plan else None) or "failed",
                             "error": plan.error if plan else None, "group": "deep",
                             "calibrated": None, "coverage": None}
            continue
        methods[name] = {"status": m.status.value, "error": m.error,
                         # a pretrained network runs as a custom entry; it is the deep method
                         "group": "deep" if plan is not None else m.group,
                         "calibrated": m.calibrated,
                         "coverage": m.pooled.coverage if m.pooled is not None else None,
                         "fit_time_s": m.fit_time_s,
                         **({"training": dict(m.training)} if m.training else {})}
    tables = result.unit_tables() if result is not None else {}
    truth = truth_summary(ds).values()
    out: dict[str, Any] = {
        "cell": cell.key_fields(),
        "dataset": {"name": ds.name, "fingerprint": ds.fingerprint(),
                    "frames": int(sum(len(r.frame_times) for r in ds.recordings.values())),
                    "n_recordings": len(ds.recordings)},
        # what the factors did, over the recordings: EVO's and the magnetic stream's valid share
        "evo_tracked": _mean([t["evo_valid_fraction"] for t in truth]),
        "mag_valid": _mean([t["mag_valid_fraction"] for t in truth]),
        "methods": methods,
        "n_frames": ({rec: len(r.frame_times) for rec, r in result.recordings.items()}
                     if result is not None else {}),
        "units": {k: t.to_dict() for k, t in tables.items()},
        "notes": notes,
        "deep_plans": _plan_facts(task.plans),
        "wall_time_s": time.perf_counter() - t0,
    }
    if task.plans and cell.deep_training == "pretrained":
        out["deep_in_training_lab"] = _deep_in_training_lab(cell)
    return out


def _mean(v: Sequence[float]) -> float | None:
    return float(sum(v) / len(v)) if v else None


def run_regime(plan: RegimePlan, *, backend: str | None = None, address: str | None = None,
               workers: int | None = None, progress: ProgressFn = noop_progress,
               store: CellStore | None = None) -> dict[str, Any]:
    """Run a map's cells (those ``store`` holds are reused) and summarise them
    (:func:`summarise_regime`). ``backend``: ``"ray"`` (one Ray task per cell, ``workers``
    CPUs of a local Ray, or the cluster at ``address``), ``"serial"`` (the cells one after the
    other here; ``workers`` is then compare's worker processes inside each), or None: ray when
    Ray is installed, else serial with a note. Both give the same cells."""
    t0 = time.perf_counter()
    plan = plan.checked()
    backend, fallback = resolve_backend(backend, address)
    check_backend(backend, address=address, workers=workers)
    if backend == "ray":
        require_ray()
    cells = regime_cells(plan)
    entries, names = _entries(list(plan.methods))
    assert plan.deep_budget_s is not None or plan.deep_epochs is not None
    plans = {n: _DeepPlan(plan.mode, plan.deep_budget_s, epochs=plan.deep_epochs)
             for n, e in zip(names, entries, strict=True) if e is None}
    notes: list[str] = [fallback] if fallback else []
    todo = [c for c in cells if store is None or store.load(c) is None]
    with contextlib.ExitStack() as stack:
        checkpoints: dict[str, bytes] = {}
        if plan.mode is DeepTraining.BENCHMARK and todo:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(
                prefix="fusionlab-regime-")))
            for name, p in plans.items():
                def prep(done: int, total: int, what: str, _name: str = name) -> None:
                    progress(0, len(todo), f"{_name}: {what}")

                _prepare_model(p, resolve_preset(plan.preset), SweepKind(plan.x), plan.seed,
                               NoiseTarget(plan.noise_target), tmp, prep, name)
                if p.checkpoint is not None:
                    checkpoints[name] = Path(p.checkpoint).read_bytes()
                if p.error:
                    notes.append(f"{name} {p.status}: {p.error}")
        for p in plans.values():
            p.note = _deep_note(plan, p)
        tasks = [_CellTask(c, tuple(e for e in entries if e is not None), plans, checkpoints,
                           workers if backend == "serial" else 1) for c in cells]
        results = run_stored(run_regime_cell, tasks, backend=backend, address=address,
                             workers=workers if backend == "ray" else None, progress=progress,
                             store=store, noun="cells", task_progress=True)
    d = summarise_regime(results, plan)
    # how the deep methods were planned when their cells ran (a resumed run prepares nothing)
    d["deep_methods"] = (_plan_facts(plans) if todo or not results
                         else results[0].get("deep_plans") or _plan_facts(plans))
    d["run"] = {"backend": backend, "wall_time_s": time.perf_counter() - t0,
                "cells_reused": sum(1 for r in results if r.get("reused")),
                "notes": notes + [n for r in results for n in r.get("notes", [])]}
    return d


def _protocol_budget(protocol: Mapping[str, Any]) -> str:
    """A stored map's deep training budget in words: '60 s', '20 epochs' or both."""
    return _budget_words(protocol.get("deep_epochs"), protocol.get("deep_budget_s"))


def _deep_note(plan: RegimePlan, p: _DeepPlan) -> str:
    if plan.mode is DeepTraining.PER_VALUE:
        cap = _budget_words(p.epochs, p.budget_s)
        return (f"retrained on each cell's training part, at most {cap} of training "
                "per cell (DeepConfig.time_budget_s, max_epochs; early stopping on the cell's "
                "validation "
                "part may end it sooner)")
    source = p.info.get("source", "the benchmark's network")
    ck = p.info.get("checkpoint")
    return ("pretrained, NOT retrained: the benchmark's network ("
            f"{source}{': ' + Path(ck).name if ck else ''}; trained on the benchmark preset's "
            f"training part, seed {plan.seed}) applied unchanged in every cell; it never saw "
            "the cells' conditions")


# ----------------------------------------------------------------------------------------------
# summary
# ----------------------------------------------------------------------------------------------
def cell_decision(table: UnitTable, candidates: Sequence[str], metric: str, *,
                  alpha: float = 0.05) -> dict[str, Any] | None:
    """Winner and margin on ``metric`` among ``candidates`` (see the module docstring).

    The winner has the lowest pooled RMSE on ``table``; the margin is
    :func:`evaluation.units.paired` of the runner-up against the winner (ratio runner-up /
    winner, above 1 when the winner is better per recording). ``verdict``: ``"winner"`` (the
    paired test separates them in the winner's favour: significant), ``"tie"``, or
    ``"runner-up"`` (the paired test favours the runner-up although its pooled RMSE is higher:
    not significant either). None when no candidate has the metric."""
    pooled = {n: pooled_rmse(table, n, metric) for n in candidates if n in table.methods}
    ranked = sorted((v, n) for n, v in pooled.items() if v is not None)
    if not ranked:
        return None
    winner = ranked[0][1]
    out: dict[str, Any] = {"winner": winner, "winner_rmse": ranked[0][0], "runner_up": None,
                           "runner_up_rmse": None, "margin": None, "verdict": "alone",
                           "significant": False}
    if len(ranked) > 1:
        runner = ranked[1][1]
        pc = paired(table, runner, metric, winner, alpha=alpha)
        verdict = "tie" if pc is None else {"A": "runner-up", "B": "winner", "tie": "tie"}[
            pc.verdict]
        out.update(runner_up=runner, runner_up_rmse=ranked[1][0],
                   margin=None if pc is None else pc.to_dict(), verdict=verdict,
                   significant=verdict == "winner")
    return out


def _cell_summary(r: Mapping[str, Any]) -> dict[str, Any]:
    c = r["cell"]
    out: dict[str, Any] = {"x_value": c["x_value"], "y_value": c["y_value"],
                           "label": f"{c['x']} {_shown(c['x'], c['x_value'])}, "
                                    f"{c['y']} {_shown(c['y'], c['y_value'])}",
                           "reused": bool(r.get("reused")), "wall_time_s": r["wall_time_s"],
                           "dataset": r["dataset"], "evo_tracked": r.get("evo_tracked"),
                           "mag_valid": r.get("mag_valid"),
                           "test_frames": int(sum(r.get("n_frames", {}).values())),
                           "methods": {}, "decisions": {}}
    if "deep_in_training_lab" in r:
        out["deep_in_training_lab"] = r["deep_in_training_lab"]
    tables = {k: UnitTable.from_dict(t) for k, t in r["units"].items()}
    for name, m in r["methods"].items():
        row = dict(m)
        for view, table in tables.items():
            row[view] = {k: interval_dict(pooled_interval(table, name, k)) for k in _REPORTED}
        out["methods"][name] = row
    common = tables.get("common")
    candidates = [n for n, m in r["methods"].items()
                  if m["status"] in ("ok", "partial") and (m.get("coverage") or 0) >= MIN_COVERAGE]
    for metric in WINNER_METRICS:
        out["decisions"][metric] = (None if common is None else
                                    cell_decision(common, candidates, metric))
    out["candidates"] = candidates
    out["units"] = r["units"]
    return out


def summarise_regime(results: Sequence[Mapping[str, Any]], plan: RegimePlan
                     ) -> dict[str, Any]:
    """The map's results.json (without ``run``): the factors, the protocol, every cell's summary
    (methods' pooled RMSE with intervals, the decisions, its unit tables), in grid order."""
    from ..scoring import json_clean

    fx, fy = FACTORS[SweepKind(plan.x)], FACTORS[SweepKind(plan.y)]
    p = resolve_preset(plan.preset)

    def factor(f: Any, kind: str, values: Sequence[float]) -> dict[str, Any]:
        return {"kind": kind, "label": f.label, "unit": f.unit, "display_unit": f.display_unit,
                "display_scale": f.display_scale, "description": f.description,
                "values": list(values), "values_display": [f.display(v) for v in values]}

    return json_clean({
        "format": REGIME_FORMAT, "version": REGIME_VERSION,
        "x": factor(fx, plan.x, plan.x_values), "y": factor(fy, plan.y, plan.y_values),
        "methods": list(plan.methods),
        "protocol": {
            "preset": {"name": p.name, "description": p.description},
            "seed": plan.seed, "recording_seed": recording_seed(plan.seed), "split": SPLIT,
            "noise_target": plan.noise_target,
            "classical": "calibrated on each cell's training part (the harness's protocol)",
            "deep_training": plan.deep_training, "deep_budget_s": plan.deep_budget_s,
            "deep_epochs": plan.deep_epochs,
            "frames": "common: the frames every method covering >= 90 % of the test frames "
                      "marks valid",
            "candidates": f"methods with coverage >= {MIN_COVERAGE:g} (the claims' rule)",
            "margin": "paired ratio runner-up / winner: geometric mean over the test "
                      "recordings, 95 % bootstrap interval, Wilcoxon signed-rank at 5 %"},
        "cells": [_cell_summary(r) for r in results],
    })


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------
def _margin_text(dec: Mapping[str, Any] | None, unit: str) -> str:
    if dec is None:
        return "–"
    head = f"**{dec['winner']}** {dec['winner_rmse']:.3g} {unit}"
    if dec["runner_up"] is None:
        return head + " (no rival)"
    m = dec["margin"]
    ratio = "" if m is None else f"x{format_interval(m['ratio'], '.2f')}, p {m['p_value']:.2g}"
    if dec["significant"]:
        return f"{head}; {ratio} over {dec['runner_up']}"
    return (f"tie: {head} / {dec['runner_up']} {dec['runner_up_rmse']:.3g} {unit} ({ratio}"
            + (", the paired test favours the runner-up" if dec["verdict"] == "runner-up"
               else "") + ")")


def _grid(d: Mapping[str, Any]) -> dict[tuple[float, float], Mapping[str, Any]]:
    return {(c["x_value"], c["y_value"]): c for c in d["cells"]}


def render_regime(d: Mapping[str, Any], figure: str | None, command: str) -> str:
    """The map's report.md from its results.json dict."""
    x, y, pr = d["x"], d["y"], d["protocol"]
    grid = _grid(d)
    run = d.get("run", {})
    wall = run.get("wall_time_s")
    lines = [f"# Regime map: {x['label']} x {y['label']}", "",
             f"Written by `{command}`" + (f" in {wall:.0f} s" if wall else "")
             + f" ({run.get('backend', '?')} backend; {run.get('cells_reused', 0)} of "
             f"{len(d['cells'])} cells reused from the cell store; the cells took "
             f"{sum(c['wall_time_s'] for c in d['cells']):.0f} s when they ran).", "",
             f"Preset `{pr['preset']['name']}` ({pr['preset']['description']}), seed "
             f"{pr['seed']} (the lab), recordings from seed {pr['recording_seed']}: the same "
             f"motions in every cell; split `{pr['split']}`. Each cell re-simulates the preset "
             "with both factors set:", "",
             f"- x: **{x['kind']}** ({x['display_unit']}) at "
             f"{', '.join(f'{v:g}' for v in x['values_display'])}: {x['description']};",
             f"- y: **{y['kind']}** ({y['display_unit']}) at "
             f"{', '.join(f'{v:g}' for v in y['values_display'])}: {y['description']}.", "",
             f"Classical methods: {pr['classical']}."]
    for name, facts in (d.get("deep_methods") or {}).items():
        budget = (f"; budget {_protocol_budget(pr)}"
                  if pr["deep_training"] == "per-value" or facts.get("source") == "trained now"
                  else "")
        lines += ["", f"Deep method `{name}` ({pr['deep_training']}{budget}): {facts['note']}."]
    lines += ["", "Per cell, on the common frames (those every method covering >= 90 % of the "
                  "test frames marks valid): the **winner** has the lowest pooled RMSE among "
                  "the methods covering >= 90 % of the test frames; the **margin** is the "
                  "runner-up's RMSE over the winner's, paired recording by recording (geometric "
                  "mean of the per-recording ratios, 95 % bootstrap interval; p: two-sided "
                  "Wilcoxon signed-rank). A cell is a **tie** when that test does not separate "
                  "the two at 5 %."]
    if figure:
        lines += ["", f"![winner per cell]({figure})"]
    for metric, (what, unit) in WINNER_METRICS.items():
        lines += ["", f"## Winner in {what}", "",
                  f"| {y['kind']} \\ {x['kind']} | "
                  + " | ".join(f"{v:g}" for v in x["values_display"]) + " |",
                  "|---|" + "---|" * len(x["values"])]
        # the largest y on top, as in the figure
        for yv, ys in reversed(list(zip(y["values"], y["values_display"], strict=True))):
            row = [_margin_text(grid[(xv, yv)]["decisions"].get(metric), unit)
                   if (xv, yv) in grid else "not run" for xv in x["values"]]
            lines.append(f"| {ys:g} | " + " | ".join(row) + " |")
    lines += ["", "## Every method per cell", "",
              "Pooled RMSE on the common frames with its 95 % interval over the test "
              "recordings; coverage: share of the test frames the method estimates.", "",
              f"| {x['kind']} | {y['kind']} | EVO tracked (all recordings) | method | T mm | "
              "R deg | D deg | coverage | status |", "|---|---|---|---|---|---|---|---|---|"]
    for c in d["cells"]:
        xs, ys = _shown(x["kind"], c["x_value"]), _shown(y["kind"], c["y_value"])
        tracked = "–" if c.get("evo_tracked") is None else f"{100 * c['evo_tracked']:.0f} %"
        for name, m in c["methods"].items():
            cm = m.get("common") or {}
            cov = "–" if m.get("coverage") is None else f"{100 * m['coverage']:.1f} %"
            lines.append(f"| {xs} | {ys} | {tracked} | {name} | "
                         f"{format_interval(cm.get('translation_mm'))} | "
                         f"{format_interval(cm.get('rotation_deg'))} | "
                         f"{format_interval(cm.get('direction_deg'))} | {cov} | {m['status']}"
                         + (f" ({m['error']})" if m.get("error") else "") + " |")
    deep = [(c, n, m) for c in d["cells"] for n, m in c["methods"].items()
            if m.get("group") == "deep"]
    if deep:
        mode = (f"Mode `per-value`, budget {_protocol_budget(pr)} of training per cell."
                if pr["deep_training"] == "per-value" else
                "Mode `pretrained`: the network was trained in no cell (its lab: whether the "
                "cell's data are simulated in the lab it was trained in).")
        lines += ["", "## Deep training per cell", "", mode, "",
                  f"| {x['kind']} | {y['kind']} | method | epochs run | best epoch | training s "
                  "| s / epoch | stopped by | in its training lab |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c, name, m in deep:
            t = m.get("training") or {}
            lab = c.get("deep_in_training_lab")
            lines.append(
                f"| {_shown(x['kind'], c['x_value'])} | {_shown(y['kind'], c['y_value'])} | "
                f"{name} | {t.get('epochs_run', '–')} | {t.get('best_epoch', '–')} | "
                f"{_num(t.get('train_seconds'))} | {_num(t.get('seconds_per_epoch'), '.1f')} | "
                f"{_stopped_by(name, t, pr)} | "
                f"{'– (trained on the cell)' if lab is None else ('yes' if lab else 'no')} |")
    notes = (d.get("run") or {}).get("notes") or []
    if notes:
        lines += ["", "## Notes", "", *[f"- {n}" for n in notes]]
    lines += ["", "## Cells", "", f"| {x['kind']} | {y['kind']} | dataset fingerprint | wall s | "
                                  "reused |", "|---|---|---|---|---|"]
    for c in d["cells"]:
        lines.append(f"| {_shown(x['kind'], c['x_value'])} | {_shown(y['kind'], c['y_value'])} "
                     f"| `{c['dataset']['fingerprint']}` | {c['wall_time_s']:.0f} | "
                     f"{'yes' if c['reused'] else 'no'} |")
    lines += ["", "All numbers, and every cell's unit tables: `results.json`.", ""]
    return "\n".join(lines)


def _num(v: Any, spec: str = ".0f") -> str:
    return "–" if v is None else f"{v:{spec}}"


def _stopped_by(name: str, t: Mapping[str, Any], protocol: Mapping[str, Any]) -> str:
    """What ended a deep method's training: early stopping, the epoch limit or the budget."""
    if not t:
        return "–"
    if protocol["deep_training"] != "per-value":
        return "(pretrained)"
    if t.get("stopped_early"):
        return "early stopping"
    from deep.variants import VARIANTS

    v = VARIANTS.get(name)
    if v is not None and t.get("epochs_run") is not None and t["epochs_run"] >= v.config.max_epochs:
        return "epoch limit"
    return "time budget"


def plot_regime(d: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """A heatmap per metric of :data:`WINNER_METRICS`: each cell coloured by its winner
    (:func:`evaluation.plots.method_styles`), annotated with the winner's RMSE and the margin;
    pale, with "tie", where the paired test does not separate winner and runner-up."""
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch, Rectangle

    from ..plots import method_styles

    x, y = d["x"], d["y"]
    styles = method_styles(list(d["methods"]))
    grid = _grid(d)
    nx, ny = len(x["values"]), len(y["values"])
    fig = Figure(figsize=(max(9.0, 3.3 * nx + 2.0), 2.0 + 1.25 * ny), dpi=110,
                 layout="constrained")
    winners: set[str] = set()
    for k, (metric, (what, unit)) in enumerate(WINNER_METRICS.items()):
        ax = fig.add_subplot(1, len(WINNER_METRICS), k + 1)
        for i, xv in enumerate(x["values"]):
            for j, yv in enumerate(y["values"]):
                c = grid.get((xv, yv))
                dec = None if c is None else c["decisions"].get(metric)
                if dec is None:
                    ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor="#dddddd"))
                    ax.text(i, j, "not run" if c is None else "no winner", ha="center",
                            va="center", fontsize=8)
                    continue
                winners.add(dec["winner"])
                base = styles[dec["winner"]].color
                face = base if dec["significant"] else _pale(base)
                ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor=face,
                                       edgecolor="white", lw=2))
                text = [dec["winner"], f"{dec['winner_rmse']:.3g} {unit}"]
                m = dec["margin"]
                if m is not None:
                    r = m["ratio"]
                    ratio = f"x{r['value']:.2f} [{r['low']:.2f}, {r['high']:.2f}]"
                    text.append(ratio if dec["significant"] else f"tie ({ratio})")
                    text.append(f"vs {dec['runner_up']}")
                dark = sum(to_rgb(face)) / 3.0 < 0.55
                ax.text(i, j, "\n".join(text), ha="center", va="center", fontsize=7.5,
                        color="white" if dark else "black")
        ax.set_xlim(-0.5, nx - 0.5)
        ax.set_ylim(-0.5, ny - 0.5)
        ax.set_xticks(range(nx), [f"{v:g}" for v in x["values_display"]])
        ax.set_yticks(range(ny), [f"{v:g}" for v in y["values_display"]])
        ax.set_xlabel(f"{x['label']} ({x['display_unit']})")
        ax.set_ylabel(f"{y['label']} ({y['display_unit']})")
        ax.set_title(f"winner in {what}", fontsize=10)
    handles = [Patch(facecolor=styles[n].color, label=n) for n in d["methods"] if n in winners]
    handles.append(Patch(facecolor="#eeeeee", label="pale: tie (paired Wilcoxon test, 5 %); "
                                                    "x: runner-up / winner, 95 % interval"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 6),
               fontsize=9, frameon=False)
    pr = d["protocol"]
    deep = ""
    if d.get("deep_methods"):
        deep = ("; deep methods retrained per cell, <= "
                f"{_protocol_budget(pr)} of training each"
                if pr["deep_training"] == "per-value" else
                "; deep methods pretrained (the benchmark's network, not retrained)")
    fig.suptitle(f"Regime map on {pr['preset']['name']} (seed {pr['seed']}): pooled RMSE of "
                 f"the winner on the common frames{deep}", fontsize=11)
    out = Path(path)
    fig.savefig(out, format="png", dpi=110)
    return out


def _pale(color: str, amount: float = 0.6) -> tuple[float, float, float]:
    """``color`` mixed with white (a tie's cell)."""
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(color)
    return (r + (1 - r) * amount, g + (1 - g) * amount, b + (1 - b) * amount)


def check_regime_target(out: str | os.PathLike[str], *, force: bool) -> None:
    """Raise the ConfigError :func:`write_regime_report` would raise, before a long run."""
    from fusionlab.io.atomic import check_publish_target

    check_publish_target(out, kind="regime", force=force)


def write_regime_report(d: Mapping[str, Any], out_dir: str | os.PathLike[str], *,
                        force: bool = False, figure: bool = True,
                        command: str = "fusionlab regime") -> Path:
    """``results.json``, ``regime.png`` and ``report.md``, published atomically
    (:func:`fusionlab.io.atomic.publish_directory`: an existing folder must be a previous regime
    report, replaced only with ``force``). Returns the report's path."""
    from ..publish import publish_report

    d = {**d, "command": command}
    return publish_report(out_dir, d, kind="regime", force=force, plot=plot_regime,
                          figure="regime.png" if figure else None,
                          render=lambda fig: render_regime(d, fig, command))
