"""The run of a sweep: per value, simulate the data, run the methods, score them, judge claims.

:func:`run_sweep` is the package's entry point (see :mod:`evaluation.sweeps`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError
from fusionlab.options import parse_enum
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.sim.presets import Preset
from fusionlab.types import Dataset

from ..engine import check_backend, require_ray, resolve_backend, run_tasks
from .data import SPLIT, recording_seed, resolve_preset, simulate_sweep_dataset, truth_summary
from .deep_plan import (
    _checkpoint_facts,
    _deep_entry,
    _DeepPlan,
    _plan_deep,
    _plan_facts,
    _prepare_model,
)
from .factors import (
    FACTORS,
    NoiseTarget,
    SweepKind,
    check_factor_acts,
    check_seed,
    check_values,
)
from .io import write_sweep
from .model import SweepPoint, SweepResult
from .options import DEEP_METHOD, DeepTraining, SweepOptions, _deep_names, default_methods

if TYPE_CHECKING:
    from ..harness import ComparisonResult, MethodEntry

__all__ = ["run_sweep"]


def _entries(methods: Sequence[Any] | None, kind: SweepKind = SweepKind.OFFSET,
             ) -> tuple[list[MethodEntry | None], list[str]]:
    """Harness entries per method (None for a registry deep method: planned, :class:`_DeepPlan`)."""
    from ..harness import RESERVED_NAMES, MethodEntry

    given = list(default_methods(kind) if methods is None else methods)
    deep = _deep_names()
    if not given:
        raise ConfigError("no methods to sweep")
    entries: list[MethodEntry | None] = []
    names: list[str] = []
    for m in given:
        if isinstance(m, str) and m in deep:
            entries.append(None)
            names.append(m)
            continue
        e = MethodEntry.coerce(m)  # ConfigError for an unknown registry name
        if not e.name or "/" in e.name or e.name in RESERVED_NAMES:
            raise ConfigError(f"'{e.name}' cannot be a method name")
        entries.append(e)
        names.append(e.name)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"method(s) listed twice: {', '.join(dup)}")
    return entries, names


def _slim(method: dict[str, Any]) -> dict[str, Any]:
    """A method's results.json entry without what a sweep does not need (errors against length,
    the full estimated calibration; its errors against the truth stay: ``calibration_check``)."""
    out = {k: v for k, v in method.items() if k != "calibration"}
    if isinstance(out.get("pooled"), dict):
        out["pooled"] = {k: v for k, v in out["pooled"].items() if k != "errors_vs_length"}
    out["recordings"] = [{k: v for k, v in r.items() if k != "errors_vs_length"}
                         for r in out.get("recordings") or []]
    return out


def _point(value: float, ds: Dataset, result: ComparisonResult | None, names: Sequence[str],
           plans: Mapping[str, _DeepPlan], wall_s: float) -> SweepPoint:
    from ..claims import evaluate_claims, scores_from_methods
    from ..units import UnitTable

    by_name: dict[str, dict[str, Any]] = {}
    tables: dict[str, UnitTable] = {}
    if result is not None:
        d = result.to_dict(claims=())
        by_name = {m["name"]: _slim(m) for m in d["methods"]}
        # the claims on the per-recording tables, as compare and study decide them: paired
        # tests over the recordings, and a sensor below the coverage rule (EVO on `realistic`)
        # judged on the frames it tracks
        tables = {k: UnitTable.from_dict(t) for k, t in d["units"].items()}
    for name, plan in plans.items():
        m = by_name.get(name)
        if m is None:  # no model to evaluate (missing package or failed training)
            m = {"name": name, "group": "deep", "calibrated": None,
                 "status": plan.status or "failed", "error": plan.error, "pooled": None,
                 "recordings": [], "calibration": None, "calibration_check": None, "notes": []}
        m = {**m, "group": "deep", "notes": [*m.get("notes", []), f"sweep: {plan.note}"]}
        by_name[name] = m
    methods = tuple(by_name[n] for n in names)
    scores = scores_from_methods(list(methods))
    claims = tuple(evaluate_claims(scores, units=tables.get("common"), tracked=tables))
    s = ds.summary()
    dataset = {"name": ds.name, "fingerprint": s["fingerprint"], "frames": s["frames"],
               "n_recordings": len(s["recordings"]), "splits": s["splits"],
               "attrs": dict(ds.attrs)}
    return SweepPoint(value, dataset, truth_summary(ds), {n: scores[n] for n in names},
                      methods, claims, wall_s)


def _scaled(progress: ProgressFn, base: int, units: int, total: int, prefix: str | None
            ) -> ProgressFn:
    """A part's progress as the sweep's: its fraction done spread over ``units`` steps after
    ``base`` of ``total``; its text after ``prefix``."""

    def f(done: int, n: int, what: str) -> None:
        frac = done / n if n else 0.0
        progress(base + min(units, int(round(units * frac))), total,
                 what if prefix is None else f"{prefix}: {what}")

    return f


@dataclass(frozen=True)
class _ValueTask:
    """One value of a sweep as a task of :func:`evaluation.engine.run_tasks`: everything that
    value's run needs (its data are simulated in the task from the preset and the seed)."""

    kind: SweepKind
    value: float
    preset: Preset
    seed: int
    noise_target: NoiseTarget
    #: the classical (and custom) methods' harness entries
    entries: tuple[MethodEntry, ...]
    names: tuple[str, ...]
    plans: Mapping[str, _DeepPlan]
    #: per deep method trained once (or given): its checkpoint's bytes, so that a task on
    #: another node of a cluster finds the model every value evaluates
    checkpoints: Mapping[str, bytes]
    workers: int | None  #: compare's worker processes inside the task
    label: str


def _run_methods(ds: Dataset, entries: Sequence[MethodEntry], plans: Mapping[str, _DeepPlan],
                 checkpoints: Mapping[str, bytes], workers: int | None, label: str,
                 progress: ProgressFn = noop_progress
                 ) -> tuple[ComparisonResult | None, list[str]]:
    """The methods on one simulated dataset, as a sweep value or a regime cell runs them
    (compare on the ``paper`` split; a deep method trained per value trains here, one trained
    once arrives as its checkpoint's bytes). None when there is nothing to run."""
    from ..harness import CompareOptions, DeepPolicy, compare

    with tempfile.TemporaryDirectory(prefix="fusionlab-sweep-value-") as tmp:
        deep_entries = []
        for name, plan in plans.items():
            data = checkpoints.get(name)
            if data is not None:
                path = Path(tmp) / f"{name}.pt"
                path.write_bytes(data)
                plan = replace(plan, checkpoint=path)
            entry = _deep_entry(plan, name)
            if entry is not None:
                deep_entries.append(entry)
        # the deep methods first: the longest tasks start first in the pool
        run = deep_entries + list(entries)
        if not run:
            return None, []
        result = compare(ds, run, SPLIT, workers=workers, progress=progress,
                         options=CompareOptions(deep=DeepPolicy.RETRAIN))
    return result, [f"{label}: {n}" for n in result.notes]


def _run_value(task: _ValueTask, progress: ProgressFn = noop_progress
               ) -> tuple[SweepPoint, list[str]]:
    """One value: simulate its data, run the methods on them (a deep method trained per value
    trains here), score and judge. Returns the point and its notes."""
    t0 = time.perf_counter()
    progress(0, 1, "simulate")
    ds = simulate_sweep_dataset(task.kind, task.value, preset=task.preset, seed=task.seed,
                                noise_target=task.noise_target)
    result, notes = _run_methods(ds, task.entries, task.plans, task.checkpoints, task.workers,
                                 task.label, progress)
    point = _point(task.value, ds, result, task.names, task.plans, time.perf_counter() - t0)
    return point, notes


def _label(task: _ValueTask) -> str:
    return task.label


def run_sweep(
    kind: SweepKind | str,
    values: Sequence[float] | None = None,
    methods: Sequence[Any] | None = None,
    preset: str | Preset = "sweep-small",
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    backend: str | None = None,
    address: str | None = None,
    workers: int | None = None,
    progress: ProgressFn = noop_progress,
    options: SweepOptions | None = None,
) -> SweepResult:
    """Run a sweep (see :mod:`evaluation.sweeps`) and, with ``out_dir``, write its folder.

    ``values`` in library units (offset: s; calibration: level in deg and mm; noise: factor;
    default :attr:`FactorSpec.defaults`). ``methods``: registry names, Fusers or harness
    ``MethodEntry`` objects (default :data:`DEFAULT_METHODS`). Bad arguments raise
    :class:`~fusionlab.errors.ConfigError` before anything runs; a method that is missing or
    fails is reported at that value and the others run.

    Every value is one task of :func:`evaluation.engine.run_tasks` (its data simulated, its
    methods run, a deep method trained per value trained, all inside the task). ``backend``:
    ``"ray"`` (one Ray task per value on a local Ray with ``workers`` CPUs, default the cores,
    or on the cluster at ``address``; compare runs in-process inside each task), ``"serial"``
    (the values one after the other here; ``workers`` is then compare's worker processes,
    default :func:`evaluation.harness.default_workers`), or None: ray when Ray is installed,
    else serial with a note. Both give the same results.
    """
    t_start = time.perf_counter()
    kind = parse_enum(SweepKind, kind, "sweep kind")
    vals = check_values(kind, values)
    spec = resolve_preset(preset)
    seed = check_seed(seed)
    options = options or SweepOptions()
    check_factor_acts(kind, vals, spec.config, spec.name, noise_target=options.noise_target)
    backend, fallback = resolve_backend(backend, address)
    check_backend(backend, address=address, workers=workers)
    if backend == "ray":
        require_ray()  # before any training: the ConfigError that names the extra
    entries, names = _entries(methods, kind)
    base_plan = _plan_deep(kind, options, spec, seed)  # checks the options even if deep is not run
    # one plan per deep method; a given checkpoint is the paper configuration's
    plans = {n: replace(base_plan, info={},
                        checkpoint=base_plan.checkpoint if n == DEEP_METHOD else None)
             for n, e in zip(names, entries, strict=True) if e is None}
    one_model = base_plan.mode is not DeepTraining.PER_VALUE
    train_units = len(plans) if one_model else 0
    total = train_units + len(vals)
    notes: list[str] = [fallback] if fallback else []
    progress(0, total, f"{kind.value} sweep")

    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fusionlab-sweep-")))
        for k, (name, plan) in enumerate(plans.items()):
            if one_model and plan.checkpoint is None:
                _prepare_model(plan, spec, kind, seed, options.noise_target, tmp,
                               _scaled(progress, k, 1, total, name), name)
            elif one_model:  # a checkpoint given by the caller
                with contextlib.suppress(ImportError):
                    plan.info.update(_checkpoint_facts(plan.checkpoint))
            if plan.info.get("checkpoint_in_progress"):
                notes.append(f"{name}: the checkpoint {plan.info.get('checkpoint')} is still "
                             f"being trained ({plan.info.get('checkpoint_epochs')} epochs so far)")
            if plan.error:
                notes.append(f"{name} {plan.status}: {plan.error}")
        checkpoints = {name: Path(plan.checkpoint).read_bytes() for name, plan in plans.items()
                       if one_model and plan.checkpoint is not None}
        tasks = [_ValueTask(kind, v, spec, seed, options.noise_target,
                            tuple(e for e in entries if e is not None), tuple(names), plans,
                            checkpoints, workers if backend == "serial" else 1,
                            f"{FACTORS[kind].display(v):g} {FACTORS[kind].display_unit}")
                 for v in vals]
        ran = run_tasks(_run_value, tasks, backend=backend, address=address,
                        workers=workers if backend == "ray" else None,
                        progress=_scaled(progress, train_units, len(vals), total, None),
                        label=_label, noun="values", task_progress=True)
    points = []
    for point, value_notes in ran:
        points.append(point)
        notes += value_notes

    f = FACTORS[kind]
    deep_facts = _plan_facts(plans)
    protocol: dict[str, Any] = {
        "kind": kind.value, "factor": f.description, "split": SPLIT,
        "preset": {"name": spec.name, "stomachs": list(spec.stomachs),
                   "cameras": list(spec.cameras), "n_frames": spec.n_frames,
                   "test_fraction": spec.test_fraction,
                   "validation_fraction": spec.validation_fraction,
                   "description": spec.description},
        "seed": seed, "recording_seed": recording_seed(seed),
        "classical": "calibrated on each value's training part (the harness's protocol)",
        # the paper configuration's (or the first deep method's), and every deep method's
        "deep": deep_facts.get(DEEP_METHOD, next(iter(deep_facts.values()), None)),
        "deep_methods": deep_facts,
    }
    if kind is SweepKind.NOISE:
        protocol["noise_target"] = options.noise_target.value
    result = SweepResult(kind, vals, tuple(names), tuple(points), protocol,
                         time.perf_counter() - t_start, tuple(notes), backend=backend)
    if out_dir is not None:
        progress(total, total, "writing")
        result = write_sweep(result, out_dir)
    return result
