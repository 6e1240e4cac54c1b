"""The multi-seed study: every method on several dataset seeds, claims decided with statistics.

One **cell** is (preset, dataset seed, split): it simulates the preset at that seed (or loads it
from the cache, :func:`evaluation.datasets.cached_preset`; for the ``unseen-lab`` split the preset
with its recordings once more in another lab, whose training part is the preset's own, so the deep
methods' cached checkpoints are the paper split's), runs :func:`evaluation.harness.compare` on the
methods in its own process, and returns the comparison reduced to its unit tables
(:mod:`evaluation.units`: per-recording sums on the common frames and on each method's own frames, a
few kB). :func:`run_cell` is a pure function of the cell, so the two ways of running the grid give
identical results (a test):

- ``backend="ray"``: one Ray task per cell (``ray.init()`` on this machine by default, or
  ``address`` for a running cluster whose nodes have fusionlab installed). Each task holds one
  dataset, never the grid; the grid's results are the small tables.
- ``backend="serial"``: a loop in this process (tests, and machines without Ray).

Both are :func:`evaluation.engine.run_tasks`'s, which the sweeps use too.

:func:`summarise` joins the cells' tables (:func:`evaluation.units.concat`) and gives per method
the pooled RMSE with its 95 % cluster-bootstrap interval (dataset seeds, then recordings,
resampled), the paired comparisons behind the claims (Wilcoxon signed-rank over recording x seed
units, rank-biserial effect size, win counts) and the claims table itself
(:func:`evaluation.claims.evaluate_claims` with the joined table).

Seeds (docs/conventions.md, "Seeds and final data"): :data:`DEVELOPMENT_SEEDS` are the seeds any
design choice may look at (their validation parts); :data:`FINAL_SEEDS` are the seeds no choice
has looked at: only ``fusionlab study --seeds final`` reads them, and no test, sweep, checkpoint or
default does (a test checks the shipped checkpoints and the test suite's sources).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

from fusionlab.errors import ConfigError
from fusionlab.progress import ProgressFn, noop_progress

from .claims import ClaimResult, MethodScores, evaluate_claims
from .engine import BACKENDS, check_backend, run_tasks
from .stats import Interval
from .units import FRAME_SETS, UnitTable, concat, length_interval, paired, pooled_interval

__all__ = ["DEVELOPMENT_SEEDS", "FINAL_SEEDS", "STUDY_FORMAT", "StudyCell", "StudyResult",
           "CellStore", "StoredCell", "run_stored", "interval_dict", "format_interval",
           "parse_seeds", "run_cell", "run_grid", "summarise", "write_study_report",
           "check_study_target", "BACKENDS", "STUDY_SPLITS"]

STUDY_FORMAT = "fusionlab-study"
STUDY_VERSION = 1
#: Seeds a design choice may look at (seed 0 is the reference benchmark).
DEVELOPMENT_SEEDS = (0, 1, 2, 3, 4)
#: Seeds no design choice has looked at: the final evaluation's, and only its.
FINAL_SEEDS = (1000, 1001, 1002, 1003, 1004)
_METRICS = ("translation_mm", "rotation_deg", "direction_deg", "roll_deg")


def parse_seeds(text: str) -> tuple[int, ...]:
    """``final``, ``development``, or seeds separated by commas (``a-b`` a range)."""
    t = text.strip().lower()
    if t == "final":
        return FINAL_SEEDS
    if t in ("development", "dev"):
        return DEVELOPMENT_SEEDS
    out: list[int] = []
    try:
        for part in (p.strip() for p in t.split(",")):
            if not part:
                continue
            if "-" in part[1:]:
                lo, hi = part.split("-", 1) if not part.startswith("-") else (part, "")
                out.extend(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise ConfigError(f"--seeds must be 'final', 'development' or integers separated by "
                          f"commas (a-b for a range), got '{text}'") from None
    if not out or any(s < 0 for s in out) or len(set(out)) != len(out):
        raise ConfigError(f"--seeds must name distinct seeds >= 0, got '{text}'")
    return tuple(out)


#: The protocols a study runs (docs/conventions.md, "Splits"); ``unseen-lab`` tests on the same
#: recordings simulated in another lab.
STUDY_SPLITS = ("paper", "unseen-stomach", "unseen-lab")


@dataclass(frozen=True)
class StudyCell:
    """One task of the grid: ``methods`` on ``split`` of ``preset`` simulated at ``seed``."""

    preset: str
    seed: int
    split: str
    methods: tuple[str, ...]
    deep: str = "auto"  #: :class:`evaluation.results.DeepPolicy` value
    #: the deep methods' training seed (:attr:`deep.config.DeepConfig.seed`); a cell with a
    #: seed other than 0 runs the deep methods only and enters the training-seed table
    train_seed: int = 0
    #: the preset scaled by recording each pair this many times (``cached_preset(takes=)``)
    takes: int = 1
    #: the learning curves' sizes whose splits the dataset carries (``cached_preset(scaling=)``)
    scaling: tuple[float, ...] = ()
    #: options of the deep methods' configs for this cell (run-only ones such as the epoch
    #: budget: :mod:`evaluation.scaling`), as (name, value) pairs
    deep_options: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        extra = f" (training seed {self.train_seed})" if self.train_seed else ""
        return f"{self.preset} seed {self.seed} {self.split}{extra}"

    def key_fields(self) -> dict[str, Any]:
        """The cell as stored: the fields added later are left out at their defaults, so a
        store written before they existed is still found."""
        d = asdict(self)
        for name, default in (("takes", 1), ("scaling", ()), ("deep_options", ())):
            if d[name] == default:
                del d[name]
        return json.loads(json.dumps(d))  # tuples as lists

    @classmethod
    def from_fields(cls, d: Mapping[str, Any]) -> StudyCell:
        """The cell of :meth:`key_fields` (or of ``asdict``) again."""
        d = dict(d)
        d["methods"] = tuple(d["methods"])
        d["scaling"] = tuple(float(x) for x in d.get("scaling", ()))
        d["deep_options"] = tuple((str(k), v) for k, v in d.get("deep_options", ()))
        return cls(**d)


def run_cell(cell: StudyCell) -> dict[str, Any]:
    """Run one cell (in this process) and return its JSON-ready summary."""
    import resource

    from .datasets import cached_preset
    from .harness import compare
    from .results import CompareOptions, DeepPolicy

    t0 = time.perf_counter()
    cached = cached_preset(cell.preset, cell.seed, takes=cell.takes, scaling=cell.scaling,
                           unseen_lab=cell.split == "unseen-lab")
    result = compare(cached.path, _entries(cell), cell.split, workers=1,
                     options=CompareOptions(deep=DeepPolicy(cell.deep)))
    return {
        "cell": cell.key_fields(),
        **comparison_record(result),
        "wall_time_s": time.perf_counter() - t0,
        # the largest resident size of the process that ran it, this cell or one before it
        # (Linux reports KiB)
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def comparison_record(result: Any) -> dict[str, Any]:
    """What a stored cell keeps of a :class:`evaluation.results.ComparisonResult`: the dataset's
    fingerprint, each method's status (and training record), the test recordings' frame counts
    and the unit tables (JSON-ready)."""
    return {
        "fingerprint": result.dataset.get("fingerprint"),
        "methods": {m.name: {"status": m.status.value, "error": m.error, "group": m.group,
                             "calibrated": m.calibrated, "fit_time_s": m.fit_time_s,
                             **({"training": dict(m.training)} if m.training else {})}
                    for m in result.methods},
        "n_frames": {rec: len(r.frame_times) for rec, r in result.recordings.items()},
        "units": {k: t.to_dict() for k, t in result.unit_tables().items()},
    }


def _entries(cell: StudyCell) -> list[Any]:
    """The cell's methods: registry names, the deep ones built with the cell's training seed."""
    from fusionlab.registry import group_of, make_method

    from .harness import MethodEntry

    if not cell.train_seed and not cell.deep_options:
        return list(cell.methods)
    options = {**dict(cell.deep_options), **({"seed": cell.train_seed} if cell.train_seed else {})}
    out: list[Any] = []
    for name in cell.methods:
        if group_of(name) == "deep":
            fuser = make_method(name, options)
            out.append(MethodEntry.from_fuser(fuser, name, group="deep"))
        elif not cell.train_seed:
            out.append(name)
    if not any(isinstance(e, MethodEntry) for e in out):
        raise ConfigError("a training-seed cell needs a deep method")
    return out


class StoredCell(Protocol):
    """What :class:`CellStore` and :func:`run_stored` need of a cell: its stored identity (a
    JSON-ready mapping; a ``preset`` and ``seed`` in it name the file) and a label."""

    @property
    def label(self) -> str: ...

    def key_fields(self) -> dict[str, Any]: ...


class CellStore:
    """Finished cells on disk, so that a grid that stops (interrupted, out of time) resumes
    where it was: running the same command again reuses every stored cell and runs the rest.

    One JSON file per cell, named by a hash of the cell's :meth:`~StoredCell.key_fields` (a
    study's: preset, seed, split, methods, deep policy, training seed; a regime map's, its two
    factors' values too), written atomically when the cell finishes. Any cell with
    ``key_fields()`` is stored (:class:`StoredCell`); its result is a JSON-ready mapping whose
    ``"cell"`` is those fields. A stored cell is a result of the code that ran it: after
    changing a method, remove the folder (or pass another) so that nothing stale is reused.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)

    def _path(self, key: Mapping[str, Any]) -> Path:
        import hashlib

        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
        stem = f"{key['preset']}-seed{key['seed']}" if "preset" in key and "seed" in key \
            else "cell"
        return self.directory / f"{stem}-{digest[:16]}.json"

    def path(self, cell: StoredCell) -> Path:
        return self._path(cell.key_fields())

    def load(self, cell: StoredCell) -> dict[str, Any] | None:
        p = self.path(cell)
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            return None
        same = d.get("cell") == cell.key_fields()
        return d if same else None

    def save(self, result: Mapping[str, Any]) -> None:
        from fusionlab.io.atomic import atomic_write

        self.directory.mkdir(parents=True, exist_ok=True)
        with atomic_write(self._path(result["cell"])) as tmp:
            tmp.write_text(json.dumps(result, allow_nan=False))


C = TypeVar("C", bound=StoredCell)


def run_stored(fn: Callable[..., dict[str, Any]], cells: Sequence[C], *, backend: str = "ray",
               address: str | None = None, workers: int | None = None,
               progress: ProgressFn = noop_progress, store: CellStore | None = None,
               noun: str = "cells", task_progress: bool = False) -> list[dict[str, Any]]:
    """``fn`` on every cell through :func:`evaluation.engine.run_tasks`; results in the order
    of ``cells`` whatever the backend. With ``store``, cells it holds are reused (marked
    ``"reused"``) and every finished cell is stored as soon as it finishes. ``fn`` returns the
    cell's JSON-ready result with ``"cell": cell.key_fields()``."""
    check_backend(backend, address=address, workers=workers)
    if not cells:
        raise ConfigError(f"there are no {noun} to run")
    done: dict[int, dict[str, Any]] = {}
    if store is not None:
        for i, c in enumerate(cells):
            r = store.load(c)
            if r is not None:
                done[i] = {**r, "reused": True}
        if done:
            progress(0, len(cells), f"{len(done)} of {len(cells)} {noun} reused from "
                                    f"{store.directory}")
    todo = [c for i, c in enumerate(cells) if i not in done]

    def on_done(r: dict[str, Any]) -> None:
        if store is not None:
            store.save(r)

    if todo:
        ran = run_tasks(fn, todo, backend=backend, address=address, workers=workers,
                        progress=progress, label=lambda c: c.label, noun=noun,
                        on_done=on_done, task_progress=task_progress)
        it = iter(ran)
        for i in range(len(cells)):
            if i not in done:
                done[i] = next(it)
    return [done[i] for i in range(len(cells))]


def run_grid(cells: Sequence[StudyCell], *, backend: str = "ray", address: str | None = None,
             workers: int | None = None, progress: ProgressFn = noop_progress,
             store: CellStore | None = None) -> list[dict[str, Any]]:
    """Run every cell (:func:`run_cell`); results in the order of ``cells`` whatever the
    backend. With ``store``, cells it holds are reused and every finished cell is stored as soon
    as it finishes (:func:`run_stored`)."""
    check_backend(backend, address=address, workers=workers)
    if not cells:
        raise ConfigError("the study has no cells")
    return run_stored(run_cell, cells, backend=backend, address=address, workers=workers,
                      progress=progress, store=store)


# ----------------------------------------------------------------------------------------------
# summary
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class StudyResult:
    """The joined tables, per-method intervals, the pairwise tests and the claims."""

    cells: tuple[Mapping[str, Any], ...]
    tables: Mapping[str, UnitTable]
    methods: Mapping[str, Mapping[str, Any]]
    comparisons: tuple[Mapping[str, Any], ...]
    claims: tuple[ClaimResult, ...]
    final: bool
    wall_time_s: float = math.nan
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: deep methods retrained with other training seeds on one dataset seed (own frames)
    training_seeds: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        from .scoring import json_clean

        seeds = sorted({int(c["cell"]["seed"]) for c in self.cells})
        return json_clean({
            "format": STUDY_FORMAT, "version": STUDY_VERSION,
            "seeds": seeds, "final": self.final,
            "splits": sorted({c["cell"]["split"] for c in self.cells}),
            "preset": self.cells[0]["cell"]["preset"] if self.cells else None,
            "wall_time_s": self.wall_time_s, "notes": list(self.notes),
            "methods": dict(self.methods),
            "comparisons": list(self.comparisons),
            "claims": [c.to_dict() for c in self.claims],
            "training_seeds": dict(self.training_seeds),
            "cells": [{k: v for k, v in c.items() if k != "units"} for c in self.cells],
            "units": {k: t.to_dict() for k, t in self.tables.items()},
        })


def interval_dict(iv: Interval | None) -> dict[str, Any] | None:
    """An interval as JSON (None stays None)."""
    return None if iv is None else iv.to_dict()


def _method_summary(tables: Mapping[str, UnitTable], name: str, n_frames: float
                    ) -> dict[str, Any]:
    common, own = tables["common"], tables["own"]
    s = own.methods[name]
    d: dict[str, Any] = {"group": s.group, "calibrated": s.calibrated, "dof": s.dof,
                         "coverage": float(s.n.sum()) / n_frames if n_frames else None,
                         "common_frames": int(common.methods[name].n.sum())
                         if name in common.methods else 0}
    for view, table in (("common", common), ("own", own)):
        d[view] = {m: interval_dict(pooled_interval(table, name, m)) for m in _METRICS}
        d[view]["at_length"] = {
            m: [interval_dict(length_interval(table, name, m, j))
                for j in range(len(table.lengths_m))] for m in ("translation_mm", "rotation_deg")}
    return d


def _scores_for_claims(methods: Mapping[str, Any]) -> list[MethodScores]:
    out = []
    for name, m in methods.items():
        out.append(MethodScores(name, m["group"], m["calibrated"], "ok", m["dof"],
                                coverage=m["coverage"]))
    return out


#: The pairs every study reports (beside the claims' own): each fused method against each sensor.
def _pairs(names: Sequence[str]) -> list[tuple[str, str, str]]:
    fused = [n for n in names if n not in ("evo-only", "magnetic-only")]
    out = []
    for n in fused:
        if "evo-only" in names:
            out += [(n, "evo-only", "translation_mm"), (n, "evo-only", "rotation_deg")]
        if "magnetic-only" in names:
            out += [(n, "magnetic-only", "translation_mm"),
                    (n, "magnetic-only", "direction_deg")]
    return out


def summarise(cells: Sequence[Mapping[str, Any]], *, final: bool = False,
              wall_time_s: float = math.nan) -> StudyResult:
    """Join the cells' tables and decide (see the module docstring)."""
    if not cells:
        raise ConfigError("no cells to summarise")
    all_cells = list(cells)
    cells = [c for c in all_cells if not c["cell"].get("train_seed")]
    if not cells:
        raise ConfigError("no cell with the default training seed to summarise")
    # the tracked: sets join where every cell has them (cells written before them lack them)
    keys = list(FRAME_SETS) + [k for k in cells[0]["units"] if k not in FRAME_SETS
                               and all(k in c["units"] for c in cells)]
    tables = {k: concat([UnitTable.from_dict(c["units"][k]) for c in cells]) for k in keys}
    n_frames = float(sum(sum(c["n_frames"].values()) for c in cells))
    names = list(tables["own"].methods)
    methods = {n: _method_summary(tables, n, n_frames) for n in names}
    notes = []
    for c in cells:
        for n, m in c["methods"].items():
            if m["status"] not in ("ok", "partial"):
                notes.append(f"{c['cell']['preset']} seed {c['cell']['seed']} "
                             f"{c['cell']['split']}: {n} {m['status']}"
                             + (f" ({m['error']})" if m.get("error") else ""))
    comparisons = []
    for a, b, metric in _pairs(names):
        pc = paired(tables["common"], a, metric, b, metric)
        if pc is not None:
            comparisons.append({"a": a, "b": b, "metric": metric, **pc.to_dict()})
    claims = evaluate_claims(_scores_for_claims(methods), units=tables["common"], tracked=tables)
    return StudyResult(tuple(all_cells), tables, methods, tuple(comparisons), tuple(claims),
                       final, wall_time_s, tuple(notes), _training_seeds(all_cells))


def _training_seeds(cells: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per deep method, per dataset seed that has training-seed cells: the pooled RMSE (own
    frames, 95 % interval over its recordings) of each training seed, and their spread."""
    by_seed: dict[int, list[Mapping[str, Any]]] = {}
    for c in cells:
        by_seed.setdefault(int(c["cell"]["seed"]), []).append(c)
    out: dict[str, Any] = {}
    for seed, group in by_seed.items():
        if not any(c["cell"].get("train_seed") for c in group):
            continue
        for c in sorted(group, key=lambda c: int(c["cell"].get("train_seed") or 0)):
            table = UnitTable.from_dict(c["units"]["own"])
            ts = int(c["cell"].get("train_seed") or 0)
            for name, m in c["methods"].items():
                if m["group"] != "deep" or name not in table.methods:
                    continue
                row = out.setdefault(name, {}).setdefault(str(seed), {"train_seeds": {}})
                row["train_seeds"][str(ts)] = {
                    k: interval_dict(pooled_interval(table, name, k))
                    for k in ("translation_mm", "rotation_deg")}
    for rows in out.values():
        for row in rows.values():
            for k in ("translation_mm", "rotation_deg"):
                vals = [v[k]["value"] for v in row["train_seeds"].values() if v.get(k)]
                if vals:
                    row[k] = {"min": min(vals), "max": max(vals),
                              "mean": sum(vals) / len(vals), "n": len(vals)}
    return out


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------
def format_interval(d: Mapping[str, Any] | None, spec: str = ".3g") -> str:
    """An interval's dict (:func:`interval_dict`) as ``value [low, high]``; a dash for none."""
    if not d or d.get("value") is None:
        return "–"
    return f"{d['value']:{spec}} [{d['low']:{spec}}, {d['high']:{spec}}]"


def render_markdown(d: Mapping[str, Any], figure: str | None, command: str) -> str:
    """The study's report.md from its results.json dict."""
    from .claims import RULES_TEXT

    seeds = ", ".join(str(s) for s in d["seeds"])
    n_units = len(d["units"]["common"]["units"])
    kind = ("**final** seeds (no design choice has looked at them)" if d["final"]
            else "development seeds")
    lines = [
        "# Multi-seed study", "",
        f"Preset `{d['preset']}`, split(s) {', '.join(d['splits'])}, dataset seeds {seeds}: "
        f"{kind}; {n_units} test recordings in all (recording x seed units); written by "
        f"`{command}`" + (f" in {d['wall_time_s']:.0f} s." if d.get("wall_time_s") else "."),
        "",
        "Every value is the pooled RMSE with its 95 % interval (cluster bootstrap: dataset "
        "seeds, then recordings, resampled). The headline scores every method on the **common "
        "frames** (those every method with coverage >= 90 % marks valid); the second table "
        "scores each method on its own valid frames.", "",
        "## Common frames", "",
        "| method | T mm | R deg | D deg | roll deg | coverage |", "|---|---|---|---|---|---|"]
    for name, m in d["methods"].items():
        c = m["common"]
        cov = "–" if m["coverage"] is None else f"{100 * m['coverage']:.1f} %"
        cols = [format_interval(c[k]) for k in _METRICS]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {cov} |")
    lines += ["", "## Own valid frames", "", "| method | T mm | R deg | D deg |",
              "|---|---|---|---|"]
    for name, m in d["methods"].items():
        o = m["own"]
        cols = [format_interval(o[k]) for k in _METRICS[:3]]
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    lengths = d["units"]["common"]["lengths_m"]
    lines += ["", "## Error against path length (common frames; mean sub-trajectory RMSE)", "",
              "| method | " + " | ".join(f"T@{100 * L:g}cm mm" for L in lengths) + " |",
              "|---|" + "---|" * len(lengths)]
    for name, m in d["methods"].items():
        row = m["common"]["at_length"]["translation_mm"]
        lines.append(f"| {name} | " + " | ".join(format_interval(x) for x in row) + " |")
    lines += ["", "## Paired comparisons (common frames)", "",
              "Per unit (recording x seed): RMSE of A / RMSE of B. *ratio*: geometric mean with "
              "its 95 % paired-bootstrap interval; *wins*: units where A is lower; *p*: two-sided "
              "Wilcoxon signed-rank test; *r*: rank-biserial effect size (+1: A lower on every "
              "unit).", "",
              "| A | B | metric | ratio A/B | wins A | p | r | verdict |",
              "|---|---|---|---|---|---|---|---|"]
    for c in d["comparisons"]:
        verdict = {"A": f"{c['a']} better", "B": f"{c['b']} better", "tie": "no difference"}
        ratio = format_interval(c["ratio"], ".2f")
        lines.append(f"| {c['a']} | {c['b']} | {c['metric']} | {ratio} | "
                     f"{c['wins_a']}/{c['n_units']} | {c['p_value']:.2g} | {c['effect']:+.2f} | "
                     f"{verdict[c['verdict']]} |")
    lines += ["", "## Claims", "", RULES_TEXT, "", "| claim | verdict | checks |", "|---|---|---|"]
    marks = {True: "✓", False: "✗", None: "?"}
    for c in d["claims"]:
        checks = "<br>".join(f"{marks[k['passed']]} {k['what']}: {k['numbers']}"
                             for k in c["checks"])
        lines.append(f"| {c['id']} {c['claim']} | **{c['verdict']}** | {checks} |")
    if d.get("training_seeds"):
        lines += ["", "## Training seeds (deep methods retrained on one dataset seed)", "",
                  "Own valid frames; each value with its 95 % interval over the recordings.", "",
                  "| method | dataset seed | training seed: T mm / R deg | spread of T mm |",
                  "|---|---|---|---|"]
        for name, rows in d["training_seeds"].items():
            for seed, row in rows.items():
                per = "; ".join(f"{ts}: {format_interval(v.get('translation_mm'))} / "
                                f"{format_interval(v.get('rotation_deg'))}"
                                for ts, v in row["train_seeds"].items())
                t = row.get("translation_mm")
                spread = "–" if not t else f"{t['min']:.3g}-{t['max']:.3g} (n = {t['n']})"
                lines.append(f"| {name} | {seed} | {per} | {spread} |")
    if figure:
        lines += ["", f"![pooled RMSE with 95 % intervals]({figure})", ""]
    if d["notes"]:
        lines += ["", "## Notes", "", *[f"- {n}" for n in d["notes"]]]
    lines += ["", "## Cells", "",
              "| preset | seed | split | training seed | fingerprint | wall s |",
              "|---|---|---|---|---|---|"]
    for c in d["cells"]:
        cell = c["cell"]
        lines.append(f"| {cell['preset']} | {cell['seed']} | {cell['split']} | "
                     f"{cell.get('train_seed') or 0} | `{c['fingerprint']}` | "
                     f"{c['wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def plot_study(d: Mapping[str, Any], path: Path) -> None:
    """Pooled T and R RMSE per method with 95 % error bars (common frames)."""
    from .plots import plot_intervals

    rows = [(n, {k: m["common"][k] for k in ("translation_mm", "rotation_deg")})
            for n, m in d["methods"].items()]
    seeds = ", ".join(str(s) for s in d["seeds"])
    plot_intervals(rows, path, f"{d['preset']}, dataset seeds {seeds}: pooled RMSE on the common "
                               "frames, 95 % intervals over seeds and recordings")


def check_study_target(out: str | os.PathLike[str], *, force: bool) -> None:
    """Raise the ConfigError :func:`write_study_report` would raise, before a long run."""
    from fusionlab.io.atomic import check_publish_target

    check_publish_target(out, kind="study", force=force)


def write_study_report(result: StudyResult, out_dir: str | os.PathLike[str], *,
                       force: bool = False, figure: bool = True,
                       command: str = "fusionlab study") -> Path:
    """``results.json``, ``report.md`` and ``study.png``, published atomically
    (:func:`fusionlab.io.atomic.publish_directory`: an existing folder must be a previous study
    report, replaced only with ``force``)."""
    from .publish import publish_report

    d = result.to_dict()
    return publish_report(out_dir, d, kind="study", force=force, plot=plot_study,
                          figure="study.png" if figure else None,
                          render=lambda fig: render_markdown(d, fig, command))


def run_study(cells: Sequence[StudyCell], *, backend: str = "ray", address: str | None = None,
              workers: int | None = None, progress: ProgressFn = noop_progress,
              on_cell: Callable[[Mapping[str, Any]], None] | None = None,
              store: CellStore | None = None) -> StudyResult:
    """:func:`run_grid` then :func:`summarise`; ``final`` when every seed is a final seed."""
    t0 = time.perf_counter()
    results = run_grid(cells, backend=backend, address=address, workers=workers,
                       progress=progress, store=store)
    if on_cell is not None:
        for r in results:
            on_cell(r)
    final = all(c.seed in FINAL_SEEDS for c in cells)
    return summarise(results, final=final, wall_time_s=time.perf_counter() - t0)
