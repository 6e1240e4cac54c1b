"""A matched tuning budget (``fusionlab tune``): Optuna searches on the validation parts only.

Every method gets the **same number of trials** on the **same validation parts** of one split
(the paper split of a development seed by default), and no trial ever sees a test part:

- a **deep method**'s trial trains the network with the trial's hyperparameters (hidden size,
  core LSTM layers, window length, learning rate, dropout, weight decay, beta:
  :data:`DEEP_SPACE`) on the
  training part, early-stopped on the validation part as every training is; its value is the
  kept epoch's validation error. Optuna's median pruner stops a trial whose validation error
  at an epoch is worse than the median of the earlier trials at that epoch (after 4 complete
  trials and 5 epochs), so the budget goes to promising configurations;
- a **classical fuser**'s trial sets its noise multipliers and robust kernel
  (:data:`FILTER_SPACE`, :data:`GRAPH_SPACE`) on top of the calibration fitted once on the
  training part (calibration is not a hyperparameter; its fit uses the training ground truth
  as ``fusionlab compare``'s does), and its value is the fuser's error on the validation parts,
  each run from its first ground-truth pose as the test parts are.

The value is one number: translation RMSE (mm) + ``rotation_weight`` (mm per degree, 1 by
default: a degree weighed as a millimetre, the scale of both errors here) x rotation RMSE (deg),
over the validation frames. The sampler is Optuna's TPE, seeded. Trials are kept in an Optuna
journal file (JSON lines, no pickle), so the same command resumes a search and runs only the
trials still missing; several processes given the same journal share one search (each stops
when the study holds ``trials`` finished trials, and the registered configuration's value is
computed once, by whichever process takes its lock, and kept in the study).

What this does not do: it does not change the registered configurations. Adopting a tuned one
means changing the variant's config in code and retraining its shipped checkpoint; the report
gives the best configuration and its validation value beside the registered configuration's,
and, with ``--judge-final``, the final seeds judge the two (:func:`run_judge`: the only look at
the final seeds, after the choice).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusionlab.errors import ConfigError
from fusionlab.progress import ProgressFn, noop_progress

__all__ = ["TUNING_FORMAT", "DEEP_SPACE", "FILTER_SPACE", "GRAPH_SPACE", "TunePlan",
           "validation_error", "suggest", "run_tuning", "write_tuning_report",
           "check_tuning_target", "require_optuna", "JudgeCell", "TUNED_SUFFIX", "judge_cells",
           "run_judge_cell", "judge_summary", "run_judge", "development_checks", "confirm",
           "select", "confirmation_verdict", "recording_errors", "recording_values",
           "pooled_error", "roll_recovery",
           "ROLL_CHECKED", "CHECK_FAILED"]

TUNING_FORMAT = "fusionlab-tuning"
TUNING_VERSION = 1
OPTUNA_INSTALL = 'pip install -c constraints.txt -e ".[tune]"'

#: A search space: parameter -> ("log", low, high) | ("float", low, high) | ("choice", values)
Space = Mapping[str, tuple[Any, ...]]

DEEP_SPACE: Space = {
    "hidden_size": ("choice", (64, 128, 200, 256)),
    "core_layers": ("choice", (1, 2)),
    "window_frames": ("choice", (50, 100, 200)),
    "lr": ("log", 1e-4, 3e-3),
    "dropout": ("float", 0.0, 0.4),
    "weight_decay": ("log", 1e-8, 1e-3),
    # None is the paper's rule (beta from the epoch's mean errors); else a fixed weight
    "beta": ("choice", (None, 0.01, 0.03, 0.1, 0.3)),
}
FILTER_SPACE: Space = {
    "evo_noise_scale": ("log", 0.3, 10.0),
    "mag_pos_noise_scale": ("log", 0.5, 10.0),
    "mag_axis_noise_scale": ("log", 0.5, 10.0),
    "gate_probability": ("choice", (0.99, 0.999, 0.9999)),
}
GRAPH_SPACE: Space = {
    "evo_sigma_scale": ("log", 0.3, 10.0),
    "mag_pos_sigma_scale": ("log", 0.5, 10.0),
    "mag_axis_sigma_scale": ("log", 0.5, 10.0),
    "robust_k": ("log", 0.5, 5.0),
}


def require_optuna() -> Any:
    """The ``optuna`` module, or the ConfigError that names the extra to install."""
    try:
        import optuna
    except ModuleNotFoundError:
        raise ConfigError(f"tuning needs Optuna, which is not installed: {OPTUNA_INSTALL}"
                          ) from None
    return optuna


def suggest(trial: Any, space: Space) -> dict[str, Any]:
    """The trial's values of every parameter of ``space``."""
    out: dict[str, Any] = {}
    for name, spec in space.items():
        kind = spec[0]
        if kind == "log":
            out[name] = trial.suggest_float(name, spec[1], spec[2], log=True)
        elif kind == "float":
            out[name] = trial.suggest_float(name, spec[1], spec[2])
        elif kind == "choice":
            out[name] = trial.suggest_categorical(name, list(spec[1]))
        else:
            raise ValueError(f"unknown kind {kind!r} of parameter {name}")
    return out


def space_of(method: str) -> Space:
    """The search space of a registry method (by its group and configuration class)."""
    from fusionlab.registry import group_of, make_method

    if group_of(method) == "deep":
        return DEEP_SPACE
    config = make_method(method).config
    kind = type(config).__name__
    if kind == "FilterConfig":
        return FILTER_SPACE
    if kind == "GraphConfig":
        return GRAPH_SPACE
    raise ConfigError(f"no search space for '{method}' ({kind}); tunable: the deep methods, "
                      "the filters (ekf, ukf) and the factor graphs (graph-*)")


@dataclass(frozen=True)
class TunePlan:
    """What ``fusionlab tune`` runs."""

    methods: tuple[str, ...] = ("endo-vmfusenet-anchored", "ekf", "graph-batch")
    trials: int = 20
    preset: str = "benchmark"
    seed: int = 0
    split: str = "paper"
    #: a deep trial's epoch budget and early-stopping patience
    epochs: int = 25
    patience: int = 8
    rotation_weight: float = 1.0  #: mm per degree in the value
    sampler_seed: int = 0
    #: a classical trial must pass the development checks (:func:`development_checks`)
    checks: bool = True
    #: the development datasets (preset, seed) whose validation parts confirm a candidate
    #: (empty: adopt on the search's value alone) and the one-sided Wilcoxon level of that
    #: confirmation (:func:`confirm`)
    confirm_on: tuple[tuple[str, int], ...] = (("benchmark", 1), ("realistic", 0))
    alpha: float = 0.05

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ConfigError(f"--trials must be >= 1, got {self.trials}")
        if self.epochs < 1 or self.patience < 1:
            raise ConfigError("--epochs and --patience must be >= 1")
        if not (self.rotation_weight >= 0 and math.isfinite(self.rotation_weight)):
            raise ConfigError(f"--rotation-weight must be >= 0, got {self.rotation_weight}")
        if not self.methods:
            raise ConfigError("nothing to tune: give --methods")
        from .study import FINAL_SEEDS

        if self.seed in FINAL_SEEDS:
            raise ConfigError(f"seed {self.seed} is a final seed: no design choice may look at "
                              "it (tune on a development seed)")
        object.__setattr__(self, "confirm_on", tuple((str(p), int(s))
                                                     for p, s in self.confirm_on))
        for preset, seed in self.confirm_on:
            if seed in FINAL_SEEDS:
                raise ConfigError(f"--confirm-on {preset}:{seed}: a final seed; confirm on "
                                  "development seeds")
            if (preset, seed) == (self.preset, self.seed):
                raise ConfigError(f"--confirm-on {preset}:{seed} is the search's own dataset "
                                  "(the confirmation is on data the search did not choose on)")
        if not 0.0 < self.alpha < 1.0:
            raise ConfigError(f"--alpha must be in (0, 1), got {self.alpha}")


def recording_errors(fuser: Any, recordings: Sequence[Any]) -> np.ndarray:
    """(n, 4) per recording: the sums of squared translation (mm^2) and rotation (deg^2)
    errors over its valid frames and their counts (``sq_t, n_t, sq_r, n_r``) of a fitted
    fuser run on each (a validation part) from its first ground-truth pose."""
    from .scoring import NOMINAL_M_B, frame_errors

    rows = []
    for rec in recordings:
        start = rec.gt.poses[0]
        est = fuser.estimate(rec.stripped(), initial_pose=start)
        m_B = rec.truth.m_B if rec.truth is not None else NOMINAL_M_B
        fe = frame_errors(est, rec.gt, m_B)
        t = fe.translation_mm[np.isfinite(fe.translation_mm)]
        r = (np.zeros(0) if fe.rotation_deg is None
             else fe.rotation_deg[np.isfinite(fe.rotation_deg)])
        rows.append((float(np.sum(t * t)), t.size, float(np.sum(r * r)), r.size))
    return np.array(rows, dtype=float).reshape(-1, 4)


def pooled_error(sums: np.ndarray) -> tuple[float, float]:
    """Pooled translation (mm) and rotation (deg) RMSE of :func:`recording_errors` rows."""
    sq_t, n_t, sq_r, n_r = np.sum(sums, axis=0) if len(sums) else (0.0, 0, 0.0, 0)
    if n_t == 0:
        raise ConfigError("no valid validation frame to score")
    return math.sqrt(sq_t / n_t), (math.sqrt(sq_r / n_r) if n_r else math.nan)


def validation_error(fuser: Any, recordings: Sequence[Any]) -> tuple[float, float]:
    """Pooled translation (mm) and rotation (deg) RMSE of a fitted fuser over the valid frames
    of ``recordings`` (validation parts), each run from its first ground-truth pose."""
    return pooled_error(recording_errors(fuser, recordings))


def recording_values(sums: np.ndarray, weight: float) -> np.ndarray:
    """Each recording's value ``T rms + w R rms`` (its own frames) from
    :func:`recording_errors` rows; NaN where it has no valid frame."""
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.sqrt(sums[:, 0] / sums[:, 1])
        r = np.where(sums[:, 3] > 0, np.sqrt(sums[:, 2] / np.maximum(sums[:, 3], 1)), 0.0)
    return t + weight * r


def _value(t_mm: float, r_deg: float, weight: float) -> float:
    return t_mm + weight * (0.0 if math.isnan(r_deg) else r_deg)


# ----------------------------------------------------------------------------------------------
# the development checks a classical trial must pass, and the confirmation of a candidate
# ----------------------------------------------------------------------------------------------
#: a tuned method -> the registry method that shares its configuration and whose recovery of roll
#: without an anchor is checked (``tests/test_units_study.py``): the filters' defaults are one
#: ``FilterConfig``, so adopting a tuned ``ekf`` changes ``ekf-unanchored`` too
ROLL_CHECKED: Mapping[str, str] = {"ekf": "ekf-unanchored"}
#: the unanchored filter's roll RMSE over the second half of each smoke test part, mean (deg)
ROLL_LATE_MAX_DEG = 10.0
#: a check that could not run (an exception, NaN, coverage under 90 %): its constraint value
CHECK_FAILED = 1.0e3


def roll_recovery(result: Any, method: str) -> tuple[list[float], list[float]]:
    """Per test recording of a ``compare`` result: ``method``'s roll RMSE (deg) over the whole
    part and over its second half."""
    whole, late = [], []
    for sc in result.method(method).scores.values():
        r = sc.errors.roll_deg
        whole.append(float(np.sqrt(np.nanmean(r ** 2))))
        late.append(float(np.sqrt(np.nanmean(r[len(r) // 2:] ** 2))))
    return whole, late


def development_checks(method: str, params: Mapping[str, Any]) -> dict[str, float]:
    """The checks a classical configuration (``params`` over the registered one) must pass to
    be chosen, on the smoke preset's seed 0 (development data the suite checks the registered
    configurations on; no benchmark part, no final seed). Each is a margin, <= 0 passed (the
    form of Optuna's constraints):

    - the fault grid of ``tests/test_faults.py`` (:data:`evaluation.faults.SMOKE_FAULTS`): each
      fault runs without an exception or NaN at over 90 % coverage (else
      :data:`CHECK_FAILED`); where :data:`evaluation.faults.SMOKE_RATIOS` holds the method, its
      translation ratio stays under the registered one's plus the margin, and its RMSE under
      the healthy sensor's alone;
    - a filter's unanchored sibling (:data:`ROLL_CHECKED`) with the same options recovers roll
      (``tests/test_units_study.py``): the late half's roll RMSE below the whole part's on every
      smoke test part, under :data:`ROLL_LATE_MAX_DEG` on average, the whole over twice it."""
    from fusionlab.registry import group_of, make_method

    from .datasets import cached_preset
    from .faults import SMOKE_FAULTS, SMOKE_MARGIN, SMOKE_RATIOS, run_faults
    from .harness import MethodEntry, compare

    cached = cached_preset("smoke", 0)
    grid = run_faults(cached.dataset, ("evo-only", "magnetic-only", method), SMOKE_FAULTS,
                      workers=1, configs={method: dict(params)})
    out: dict[str, float] = {}
    for fault in SMOKE_FAULTS:
        c = grid.cell(fault, method)
        ratio = c.get("translation_ratio")
        if (c.get("status") != "ok" or c.get("n_exceptions") or c.get("n_nan")
                or not (c.get("coverage") or 0.0) > 0.9 or ratio is None
                or not math.isfinite(ratio)):
            out[f"{fault}: runs"] = CHECK_FAILED
            continue
        bound = SMOKE_RATIOS.get((method, fault))
        if bound is not None:
            out[f"{fault}: ratio"] = ratio - (bound + SMOKE_MARGIN)
            healthy = c.get("healthy_translation_rmse_mm")
            if healthy is not None:
                out[f"{fault}: mm over the healthy sensor"] = c["translation_rmse_mm"] - healthy
    sibling = ROLL_CHECKED.get(method)
    if sibling is not None:
        entry = MethodEntry.from_fuser(make_method(sibling, dict(params)), sibling,
                                       group=group_of(sibling))
        whole, late = roll_recovery(compare(cached.path, [entry], workers=1), sibling)
        out[f"{sibling}: late roll deg over {ROLL_LATE_MAX_DEG:g}"] = (
            float(np.mean(late)) - ROLL_LATE_MAX_DEG)
        out[f"{sibling}: late minus whole roll deg"] = max(b - a for a, b in zip(whole, late,
                                                                                 strict=True))
        out[f"{sibling}: twice late minus whole roll deg"] = (2.0 * float(np.mean(late))
                                                              - float(np.mean(whole)))
    return out


def _passes(checks: Mapping[str, float] | None) -> bool:
    return checks is not None and all(v <= 0.0 for v in checks.values())


class _Parts:
    """The split's training and validation parts of the cached preset, read once."""

    def __init__(self, plan: TunePlan, progress: ProgressFn) -> None:
        from fusionlab.provenance import generator_identity

        from .datasets import cached_preset

        cached = cached_preset(plan.preset, plan.seed, progress=progress)
        ds = cached.dataset
        ds.split(plan.split)  # unknown split: ConfigError now
        self.fingerprint = ds.fingerprint()
        self.generator = generator_identity(ds.attrs)
        self.train = ds.parts(plan.split, "train")
        self.validation = ds.parts(plan.split, "validation")


def _train_deep(method: str, options: Mapping[str, Any], plan: TunePlan, parts: _Parts,
                callback: Callable[[Any], None] | None = None) -> Any:
    """A deep method with ``options`` over its registered configuration, trained as every trial
    is (``plan``'s epoch budget and patience, training seed 0, one thread) on ``parts``'
    training part, early-stopped on its validation part."""
    from fusionlab.registry import make_method

    fuser = make_method(method, {**options, "max_epochs": plan.epochs,
                                 "patience": plan.patience, "seed": 0})
    fuser.fit_split(parts.train, parts.validation, dataset_fingerprint=parts.fingerprint,
                    generator=parts.generator, callback=callback, threads=1)
    return fuser


def _scored(t_mm: float, r_deg: float, weight: float) -> dict[str, float]:
    """A configuration's validation record: its T and R RMSE and its value."""
    return {"val_trans_rmse_mm": t_mm, "val_rot_rmse_deg": r_deg,
            "value": _value(t_mm, r_deg, weight)}


def _deep_objective(method: str, plan: TunePlan, parts: _Parts, optuna: Any
                    ) -> Callable[[Any], float]:
    def objective(trial: Any) -> float:
        params = suggest(trial, DEEP_SPACE)

        def on_epoch(log: Any) -> None:
            trial.report(_value(log.val_trans_rmse_mm, log.val_rot_rmse_deg,
                                plan.rotation_weight), log.epoch)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at epoch {log.epoch}")

        info = _train_deep(method, params, plan, parts, callback=on_epoch).training_info()
        trial.set_user_attr("val_trans_rmse_mm", info.get("val_trans_rmse_mm"))
        trial.set_user_attr("val_rot_rmse_deg", info.get("val_rot_rmse_deg"))
        trial.set_user_attr("epochs_run", info.get("epochs_run"))
        trial.set_user_attr("train_seconds", info.get("train_seconds"))
        return _value(info["val_trans_rmse_mm"], info["val_rot_rmse_deg"], plan.rotation_weight)

    return objective


def _classical_objective(method: str, plan: TunePlan, parts: _Parts, space: Space
                         ) -> Callable[[Any], float]:
    from fusionlab.registry import make_method

    base = make_method(method).fit(parts.train)  # the calibration: fitted once

    def objective(trial: Any) -> float:
        params = suggest(trial, space)
        fuser = make_method(method, params, calibration=base.calibration)
        t0 = time.perf_counter()
        t, r = validation_error(fuser, parts.validation)
        trial.set_user_attr("val_trans_rmse_mm", t)
        trial.set_user_attr("val_rot_rmse_deg", r)
        trial.set_user_attr("seconds", time.perf_counter() - t0)
        if plan.checks:
            checks = development_checks(method, params)
            trial.set_user_attr("checks", checks)
            for k, v in checks.items():  # what the sampler reads (Optuna >= 5)
                trial.set_constraint(k, float(v))
        return _value(t, r, plan.rotation_weight)

    return objective


def _registered_score(method: str, plan: TunePlan, parts: _Parts) -> dict[str, Any]:
    """The registered configuration scored the same way (a deep method: trained with the same
    budget as a trial)."""
    from fusionlab.registry import group_of, make_method

    if group_of(method) == "deep":
        info = _train_deep(method, {}, plan, parts).training_info()
        t, r = float(info["val_trans_rmse_mm"]), float(info["val_rot_rmse_deg"])
    else:
        t, r = validation_error(make_method(method).fit(parts.train), parts.validation)
    out: dict[str, Any] = _scored(t, r, plan.rotation_weight)
    if plan.checks and group_of(method) != "deep":
        out["checks"] = development_checks(method, {})
    return out


def _registered_value(study: Any, method: str, plan: TunePlan, parts: _Parts,
                      lock: Path, progress: ProgressFn) -> dict[str, Any]:
    """:func:`_registered_score`, computed once per study: kept in its user attributes, and
    while one process computes it (holding ``lock``, its pid inside) the others wait for it."""
    poll_s = 5.0
    while True:
        got = study.user_attrs.get("registered")
        if got is not None:
            return dict(got)
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                holder = int(lock.read_text() or "0")
                os.kill(holder, 0)  # alive: wait for it
            except (ValueError, ProcessLookupError, FileNotFoundError):
                lock.unlink(missing_ok=True)  # its holder died: take it over
                continue
            except PermissionError:
                pass
            progress(0, 1, f"{method}: waiting for another process's registered value")
            time.sleep(poll_s)
            continue
        try:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            progress(0, 1, f"{method}: the registered configuration")
            got = _registered_score(method, plan, parts)
            study.set_user_attr("registered", got)
            return got
        finally:
            lock.unlink(missing_ok=True)


def run_tuning(plan: TunePlan, journal_dir: str | os.PathLike[str], *,
               progress: ProgressFn = noop_progress) -> dict[str, Any]:
    """Run (or resume) every method's search; the summary of all their trials."""
    optuna = require_optuna()
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    journal_dir = Path(journal_dir)
    journal_dir.mkdir(parents=True, exist_ok=True)
    spaces = {m: space_of(m) for m in plan.methods}  # unknown methods: ConfigError now
    t0 = time.perf_counter()
    parts = _Parts(plan, progress)
    out: dict[str, Any] = {"format": TUNING_FORMAT, "version": TUNING_VERSION,
                           "plan": json.loads(json.dumps(asdict(plan))), "methods": {}}
    key = f"{plan.preset}-seed{plan.seed}-{plan.split}-w{plan.rotation_weight:g}"
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    for method in plan.methods:
        space = spaces[method]
        deep = space is DEEP_SPACE
        checked = plan.checks and not deep
        name = f"{method}-{key}" + (f"-e{plan.epochs}p{plan.patience}" if deep else "") + (
            "-checked" if checked else "")
        storage = JournalStorage(JournalFileBackend(str(journal_dir / f"{name}.jsonl")))
        study = optuna.create_study(
            study_name=name, storage=storage, load_if_exists=True, direction="minimize",
            sampler=optuna.samplers.TPESampler(seed=plan.sampler_seed),
            pruner=optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=5))
        done = sum(t.state in finished for t in study.trials)
        todo = max(0, plan.trials - done)
        objective = (_deep_objective(method, plan, parts, optuna) if deep
                     else _classical_objective(method, plan, parts, space))

        def report(st: Any, trial: Any, method: str = method, checked: bool = checked
                   ) -> None:
            n = sum(t.state in finished for t in st.trials)
            values = [t.value for t in st.trials
                      if t.state == optuna.trial.TrialState.COMPLETE
                      and (not checked or _passes(t.user_attrs.get("checks")))]
            best = min(values) if values else math.nan
            progress(n, plan.trials, f"{method}: trial {trial.number} {trial.state.name.lower()}"
                                     f" (best {best:.3g})")

        progress(done, plan.trials, f"{method}: {done} trials done, {todo} to run")
        if todo:
            # the cap counts every process's finished trials (a shared journal)
            cap = optuna.study.MaxTrialsCallback(plan.trials, states=finished)
            study.optimize(objective, n_trials=todo, callbacks=[report, cap],
                           catch=(ValueError,))
        summary = _summary(study, optuna, space, checked)
        summary["registered"] = _registered_value(
            study, method, plan, parts, journal_dir / f"{name}.registered.lock", progress)
        summary["selection"] = select(method, summary, plan, progress,
                                      cache=_StudyCache(study, "confirmations"))
        out["methods"][method] = summary
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _confirm_one(method: str, params: Mapping[str, Any], plan: TunePlan, preset: str,
                 seed: int, progress: ProgressFn) -> tuple[np.ndarray, np.ndarray]:
    """The registered and the candidate configuration's :func:`recording_errors` on the
    validation parts of ``preset`` at ``seed``, each fitted on its training part as a trial is
    (a classical one: one calibration, the registered fit's; a deep one: both trained with the
    trials' budget)."""
    from fusionlab.registry import group_of, make_method

    cplan = TunePlan(**{**asdict(plan), "preset": preset, "seed": seed, "methods": (method,),
                        "confirm_on": ()})
    parts = _Parts(cplan, progress)
    progress(0, 1, f"{method}: confirming on {preset} seed {seed}")
    if group_of(method) == "deep":
        fusers = [_train_deep(method, opts, plan, parts) for opts in ({}, dict(params))]
    else:
        base = make_method(method).fit(parts.train)
        fusers = [base, make_method(method, dict(params), calibration=base.calibration)]
    reg, cand = (recording_errors(f, parts.validation) for f in fusers)
    return reg, cand


def confirm(method: str, params: Mapping[str, Any], plan: TunePlan,
            progress: ProgressFn = noop_progress) -> dict[str, Any]:
    """The candidate ``params`` against the registered configuration on the validation parts
    of every dataset of ``plan.confirm_on`` (development data the search did not choose on):
    each dataset's pooled value, and each validation recording's value, paired. Confirmed when
    the candidate's pooled value is lower on **every** dataset and the one-sided Wilcoxon
    signed-rank test over all their recordings of ``log(candidate / registered)`` (a ratio, so
    that a preset with larger errors does not outweigh another) gives p < ``plan.alpha``."""
    w = plan.rotation_weight
    per: list[dict[str, Any]] = []
    logs: list[np.ndarray] = []
    for preset, seed in plan.confirm_on:
        reg, cand = _confirm_one(method, params, plan, preset, seed, progress)
        v_reg, v_cand = recording_values(reg, w), recording_values(cand, w)
        ok = np.isfinite(v_reg) & np.isfinite(v_cand) & (v_reg > 0) & (v_cand > 0)
        logs.append(np.log(v_cand[ok] / v_reg[ok]))
        row: dict[str, Any] = {"preset": preset, "seed": seed, "n_recordings": int(ok.sum())}
        for label, sums in (("registered", reg), ("candidate", cand)):
            row[label] = _scored(*pooled_error(sums), w)
        row["better"] = row["candidate"]["value"] < row["registered"]["value"]
        per.append(row)
    return confirmation_verdict(per, logs, plan.alpha)


def confirmation_verdict(datasets: Sequence[Mapping[str, Any]], log_ratios: Sequence[Any],
                         alpha: float) -> dict[str, Any]:
    """:func:`confirm`'s verdict from its per-dataset rows (each with ``better``: the candidate
    lower pooled there) and each dataset's per-recording ``log(candidate / registered)``:
    confirmed when better on every dataset and the one-sided Wilcoxon signed-rank test over
    all the recordings gives p < ``alpha``."""
    from scipy.stats import wilcoxon

    d = np.concatenate([np.asarray(x, dtype=float) for x in log_ratios]) if len(log_ratios) \
        else np.zeros(0)
    d = d[np.isfinite(d)]
    p = float(wilcoxon(d, alternative="less").pvalue) if np.any(d != 0.0) else 1.0
    return {"datasets": list(datasets), "n_recordings": int(d.size),
            "recordings_better": int(np.sum(d < 0.0)), "wilcoxon_p_less": p,
            "median_ratio": float(np.exp(np.median(d))) if d.size else math.nan,
            "confirmed": bool(datasets and all(r["better"] for r in datasets) and p < alpha)}


class _StudyCache:
    """A dict kept in one user attribute of an Optuna study (a confirmation trains networks:
    a resumed search reads it instead of training them again)."""

    def __init__(self, study: Any, attr: str) -> None:
        self.study, self.attr = study, attr

    def get(self, key: str) -> Any:
        return (self.study.user_attrs.get(self.attr) or {}).get(key)

    def put(self, key: str, value: Any) -> None:
        d = dict(self.study.user_attrs.get(self.attr) or {})
        d[key] = value
        self.study.set_user_attr(self.attr, d)


def select(method: str, summary: Mapping[str, Any], plan: TunePlan,
           progress: ProgressFn = noop_progress, cache: Any = None) -> dict[str, Any]:
    """The search's choice (docs/conventions.md, "Tuned configurations"): the candidate is the
    best complete trial (a classical one: of those that pass the development checks); it
    replaces the registered configuration only when it is better on the search's validation
    parts and :func:`confirm` confirms it on ``plan.confirm_on``; otherwise the registered
    configuration is the choice. ``adopt``: the candidate is the choice and differs from the
    registered configuration."""
    from fusionlab.registry import make_method

    reg = summary["registered"]
    best = summary["best"]
    out: dict[str, Any] = {"alpha": plan.alpha,
                           "confirm_on": [list(x) for x in plan.confirm_on],
                           "registered_passes": (None if "checks" not in reg
                                                 else _passes(reg["checks"])),
                           "confirmation": None}
    if best is None:
        return {**out, "choice": "registered", "adopt": False,
                "reason": "no complete trial passes the development checks"}
    out["candidate"] = best["number"]
    registered = make_method(method).config
    if make_method(method, dict(best["params"])).config == registered:
        return {**out, "choice": "registered", "adopt": False,
                "reason": "the candidate is the registered configuration"}
    if not best["value"] < reg["value"]:
        return {**out, "choice": "registered", "adopt": False,
                "reason": "the candidate is not better on the search's validation parts"}
    if not plan.confirm_on:
        return {**out, "choice": "candidate", "adopt": True,
                "reason": "better on the search's validation parts (no confirmation asked)"}
    key = json.dumps({"params": best["params"], "registered": registered.to_dict(),
                      "on": plan.confirm_on, "epochs": plan.epochs, "patience": plan.patience,
                      "w": plan.rotation_weight, "alpha": plan.alpha}, sort_keys=True,
                     default=str)
    c = cache.get(key) if cache is not None else None
    if c is None:
        c = confirm(method, best["params"], plan, progress)
        if cache is not None:
            cache.put(key, c)
    out["confirmation"] = c
    where = ", ".join(f"{r['preset']}:{r['seed']}" for r in c["datasets"])
    if c["confirmed"]:
        return {**out, "choice": "candidate", "adopt": True,
                "reason": f"confirmed on {where} (one-sided Wilcoxon p "
                          f"{c['wilcoxon_p_less']:.2g} < {plan.alpha:g})"}
    worse = [f"{r['preset']}:{r['seed']}" for r in c["datasets"] if not r["better"]]
    return {**out, "choice": "registered", "adopt": False,
            "reason": f"not confirmed on {where} (one-sided Wilcoxon p "
                      f"{c['wilcoxon_p_less']:.2g}"
                      + (f"; not better on {', '.join(worse)}" if worse else "") + ")"}


def _summary(study: Any, optuna: Any, space: Space, checked: bool = False) -> dict[str, Any]:
    trials = []
    for t in study.trials:
        trials.append({"number": t.number, "state": t.state.name.lower(), "value": t.value,
                       "params": t.params, "user_attrs": t.user_attrs,
                       "seconds": (t.duration.total_seconds() if t.duration else None)})
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    eligible = [t for t in complete if _passes(t.user_attrs.get("checks"))] if checked \
        else complete
    best = min(eligible, key=lambda t: t.value) if eligible else None
    best_any = min(complete, key=lambda t: t.value) if complete else None
    return {"space": {k: list(v) if not isinstance(v, tuple) else
                      [x if not isinstance(x, tuple) else list(x) for x in v]
                      for k, v in space.items()},
            "n_trials": len(trials), "n_complete": len(complete),
            "n_pruned": sum(t["state"] == "pruned" for t in trials),
            "checked": checked, "n_passing": len(eligible) if checked else None,
            "best": None if best is None else {"number": best.number, "value": best.value,
                                               "params": best.params,
                                               "user_attrs": best.user_attrs},
            "best_any": None if best_any is None else {"number": best_any.number,
                                                       "value": best_any.value},
            "trials": trials}


# ----------------------------------------------------------------------------------------------
# the final seeds judge the best configurations against the registered ones
# ----------------------------------------------------------------------------------------------
#: the name a tuned configuration runs under beside its registered one
TUNED_SUFFIX = "-tuned"


@dataclass(frozen=True)
class JudgeCell:
    """One task of :func:`judge_final`: ``method`` with the search's best ``params`` (and, with
    ``registered``, its registered configuration beside it) on ``split`` of ``preset`` at
    ``seed``. A stored cell (:class:`evaluation.study.CellStore`)."""

    preset: str
    seed: int
    split: str
    method: str
    params: tuple[tuple[str, Any], ...]
    registered: bool = True

    @property
    def label(self) -> str:
        return f"{self.method} on {self.preset} seed {self.seed} {self.split}"

    def key_fields(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))


def run_judge_cell(cell: JudgeCell) -> dict[str, Any]:
    """Fit and score the cell's configurations on its dataset's split (``compare`` with the
    deep methods trained, or read from the checkpoint cache, as a study's cells are)."""
    from fusionlab.registry import group_of, make_method, resolve

    from .datasets import cached_preset
    from .harness import MethodEntry, compare
    from .results import CompareOptions, DeepPolicy
    from .study import comparison_record

    t0 = time.perf_counter()
    spec, calibrated = resolve(cell.method)
    group = group_of(cell.method)
    mode = calibrated if spec.has_uncalibrated else None
    tuned = make_method(cell.method, dict(cell.params))
    entries = [MethodEntry.from_fuser(tuned, cell.method + TUNED_SUFFIX, group=group,
                                      calibrated=mode)]
    if cell.registered:
        entries.append(MethodEntry.from_registry(cell.method))
    cached = cached_preset(cell.preset, cell.seed)
    result = compare(cached.path, entries, cell.split, workers=1,
                     options=CompareOptions(deep=DeepPolicy.AUTO))
    return {"cell": cell.key_fields(), **comparison_record(result),
            "wall_time_s": time.perf_counter() - t0}


def judge_cells(d: Mapping[str, Any], seeds: Sequence[int], *,
                skip_registered: Sequence[str] = ()) -> list[JudgeCell]:
    """One cell per (tuned method with a best trial, seed); ``skip_registered``: methods whose
    registered configuration is not run again (its numbers come from an earlier study)."""
    plan = d["plan"]
    cells = []
    for name, m in d["methods"].items():
        if m.get("best") is None:
            continue
        params = tuple(sorted(m["best"]["params"].items()))
        for seed in seeds:
            cells.append(JudgeCell(plan["preset"], int(seed), plan["split"], name, params,
                                   registered=name not in skip_registered))
    return cells


def judge_summary(results: Sequence[Mapping[str, Any]], *,
                  earlier: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Per method: the registered and the tuned configuration's pooled RMSE (own frames, 95 %
    cluster-bootstrap interval over seeds and recordings) and the paired ratio tuned /
    registered with its Wilcoxon test. A method whose registered configuration was not run
    takes it from ``earlier`` (a study's ``results.json`` on the same seeds: its ``own`` units,
    the datasets' fingerprints checked)."""
    from .study import interval_dict
    from .units import UnitTable, align, concat, paired, pooled_interval

    by_method: dict[str, list[Mapping[str, Any]]] = {}
    for r in results:
        by_method.setdefault(r["cell"]["method"], []).append(r)
    out: dict[str, Any] = {}
    for name, rs in by_method.items():
        tuned = name + TUNED_SUFFIX
        own = concat([UnitTable.from_dict(r["units"]["own"]) for r in rs])
        source = "this run"
        if not all(r["cell"]["registered"] for r in rs):
            if earlier is None or name not in earlier.get("units", {}).get("own", {}).get(
                    "methods", {}):
                raise ConfigError(f"the registered {name} was not run and no earlier study "
                                  "holds it")
            prints = {int(c["cell"]["seed"]): c.get("fingerprint")
                      for c in earlier.get("cells", []) if not c["cell"].get("train_seed")}
            for r in rs:
                seed = int(r["cell"]["seed"])
                if prints.get(seed) != r.get("fingerprint"):
                    raise ConfigError(f"seed {seed}: the earlier study's dataset "
                                      f"{prints.get(seed)} is not this run's "
                                      f"{r.get('fingerprint')}")
            own = align([own, UnitTable.from_dict(earlier["units"]["own"])])
            source = "earlier study"
        row: dict[str, Any] = {"registered_from": source,
                               "seeds": sorted({int(r["cell"]["seed"]) for r in rs})}
        for metric in ("translation_mm", "rotation_deg"):
            pc = paired(own, tuned, metric, name)
            row[metric] = {"registered": interval_dict(pooled_interval(own, name, metric)),
                           "tuned": interval_dict(pooled_interval(own, tuned, metric)),
                           "paired": None if pc is None else pc.to_dict()}
        row["training"] = {r["cell"]["seed"]: r["methods"].get(tuned, {}).get("training")
                           for r in rs if r["methods"].get(tuned, {}).get("training")}
        out[name] = row
    return out


def run_judge(d: Mapping[str, Any], seeds: Sequence[int], *, backend: str = "ray",
              workers: int | None = None, store_dir: str | os.PathLike[str] | None = None,
              reuse: Sequence[str] = (), earlier: Mapping[str, Any] | None = None,
              progress: ProgressFn = noop_progress) -> dict[str, Any]:
    """:func:`judge_cells` on ``seeds``, run as a study's cells are (Ray or serial; stored in
    ``store_dir`` and resumed from it), then :func:`judge_summary`. ``reuse``: methods whose
    registered configuration is read from ``earlier`` instead of being run again."""
    from .study import CellStore, run_stored

    if reuse and earlier is None:
        raise ConfigError("reusing registered results needs the earlier study's results.json")
    cells = judge_cells(d, seeds, skip_registered=reuse)
    if not cells:
        raise ConfigError("no method of the search has a complete trial to judge")
    t0 = time.perf_counter()
    results = run_stored(run_judge_cell, cells, backend=backend, workers=workers,
                         progress=progress, noun="judge cells",
                         store=CellStore(store_dir) if store_dir is not None else None)
    return {"seeds": sorted({int(s) for s in seeds}), "reused": sorted(reuse),
            "methods": judge_summary(results, earlier=earlier),
            "wall_time_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------
def render_tuning(d: Mapping[str, Any], figure: str | None, command: str) -> str:
    plan = d["plan"]
    lines = ["# Matched tuning budget", "",
             f"Preset `{plan['preset']}`, dataset seed {plan['seed']} (a development seed), "
             f"split `{plan['split']}`: every method searched with **{plan['trials']} trials** "
             "of Optuna's seeded TPE sampler on the **validation parts only** (no test part is "
             "read). Value: translation RMSE (mm) + "
             f"{plan['rotation_weight']:g} mm/deg x rotation RMSE (deg) over the validation "
             f"frames. Deep trials train at most {plan['epochs']} epochs (patience "
             f"{plan['patience']}), median-pruned. Written by `{command}`"
             + (f" in {d['wall_time_s']:.0f} s" if d.get("wall_time_s") else "") + ".", ""]
    if figure:
        lines += [f"![trial values]({figure})", ""]
    if plan.get("checks"):
        lines += ["A classical trial must also pass the **development checks** on the smoke "
                  "preset (`evaluation.tuning.development_checks`: the fault grid of "
                  "`tests/test_faults.py` within the registered ratios' margin, and a filter's "
                  "unanchored sibling recovering roll); its best trial among those that pass is "
                  "the candidate. The sampler is told the checks as constraints.", ""]
    lines += ["| method | trials (complete / pruned) | registered config when searched: value "
              "(T mm, R deg) | candidate (best trial"
              + (" passing the checks" if plan.get("checks") else "")
              + "): value (T mm, R deg) | its parameters |",
              "|---|---|---|---|---|"]
    for name, m in d["methods"].items():
        reg = m["registered"]
        b = m["best"]
        best = "–" if b is None else (
            f"{b['value']:.3g} ({b['user_attrs'].get('val_trans_rmse_mm', math.nan):.3g}, "
            f"{b['user_attrs'].get('val_rot_rmse_deg', math.nan):.3g})")
        params = "–" if b is None else ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in b["params"].items())
        if m.get("checked"):
            best = (f"trial {b['number']}: " if b is not None else "") + best + (
                f"; {m['n_passing']} of {m['n_complete']} pass the checks")
            if m.get("best_any") and (b is None or m["best_any"]["number"] != b["number"]):
                best += f" (best of all: trial {m['best_any']['number']}, " \
                        f"{m['best_any']['value']:.3g})"
        lines.append(f"| {name} | {m['n_trials']} ({m['n_complete']} / {m['n_pruned']}) | "
                     f"{reg['value']:.3g} ({reg['val_trans_rmse_mm']:.3g}, "
                     f"{reg['val_rot_rmse_deg']:.3g}) | {best} | {params} |")
    lines += ["", "The registered configuration's value is kept in the search's journal from "
              "when the search ran (a later change of the registered configuration does not "
              "rewrite it). This report changes no configuration: adopting a best one is a "
              "change in code (a fuser's config defaults, or a deep variant's config and its "
              "shipped checkpoint).", ""]
    if any("selection" in m for m in d["methods"].values()):
        lines += _render_selection(d)
    final = d.get("final")
    if final:
        lines += _render_judge(final)
    return "\n".join(lines)


def _render_selection(d: Mapping[str, Any]) -> list[str]:
    plan = d["plan"]
    on = ", ".join(f"`{p}` seed {s_}" for p, s_ in plan.get("confirm_on") or ())
    lines = ["## The choice", "",
             "The candidate replaces the registered configuration only when it is better on "
             "the search's validation parts **and** "
             + (f"on the validation parts of {on} (development data the search did not choose "
                "on): better pooled on each, and per validation recording, paired, a one-sided "
                "Wilcoxon signed-rank test of log(candidate / registered) over all of them "
                f"at p < {plan.get('alpha', 0.05):g}" if on else "(no confirmation asked)")
             + "; otherwise the registered configuration is the search's choice "
             "(docs/conventions.md, \"Tuned configurations\").", "",
             "| method | registered passes the checks | confirmation: registered -> candidate "
             "value per dataset; recordings better / n, median ratio, p | choice | why |",
             "|---|---|---|---|---|"]
    for name, m in d["methods"].items():
        sel = m.get("selection")
        if not sel:
            continue
        rp = sel.get("registered_passes")
        c = sel.get("confirmation")
        conf = "–" if not c else ("; ".join(
            f"{r['preset']}:{r['seed']} {r['registered']['value']:.4g} -> "
            f"{r['candidate']['value']:.4g}" for r in c["datasets"])
            + f"; {c['recordings_better']} / {c['n_recordings']}, "
              f"{c['median_ratio']:.3f}, p {c['wilcoxon_p_less']:.2g}")
        lines.append(f"| {name} | {'–' if rp is None else ('yes' if rp else '**no**')} | "
                     f"{conf} | {sel['choice']} | {sel['reason']} |")
    failed = {n: [k for k, v in m["registered"].get("checks", {}).items() if v > 0]
              for n, m in d["methods"].items()}
    for n, keys in failed.items():
        if keys:
            lines += ["", f"The registered {n} fails: " + "; ".join(keys) + "."]
    return lines + [""]


def _render_judge(final: Mapping[str, Any]) -> list[str]:
    def iv(x: Mapping[str, Any] | None) -> str:
        return "–" if not x else f"{x['value']:.3g} [{x['low']:.3g}, {x['high']:.3g}]"

    seeds = ", ".join(str(s) for s in final["seeds"])
    lines = ["## The final seeds judge", "",
             f"Each best configuration (a deep one trained with the registered epoch budget and "
             f"patience, not the trials') against the registered one on the test parts of the "
             f"final seeds {seeds}, every method on its own valid frames; pooled RMSE with the "
             "95 % cluster-bootstrap interval (seeds, then recordings), and the paired ratio "
             "tuned / registered per recording with its two-sided Wilcoxon p. "
             + (f"The registered {', '.join(final['reused'])} is read from an earlier study on "
                "the same datasets (fingerprints checked), not run again. " if final["reused"]
                else "")
             + f"{final['wall_time_s']:.0f} s.", "",
             "| method | T mm registered | T mm tuned | T ratio (p) | R deg registered "
             "| R deg tuned | R ratio (p) |", "|---|---|---|---|---|---|---|"]
    for name, m in final["methods"].items():
        cols = []
        for metric in ("translation_mm", "rotation_deg"):
            x = m[metric]
            pc = x["paired"]
            ratio = "–" if pc is None else (f"{pc['ratio']['value']:.2f} [{pc['ratio']['low']:.2f}"
                                            f", {pc['ratio']['high']:.2f}] ({pc['p_value']:.2g})")
            cols += [iv(x["registered"]), iv(x["tuned"]), ratio]
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    return lines + [""]


def plot_tuning(d: Mapping[str, Any], path: Path) -> None:
    """Per method: each complete trial's value and the best so far, the registered config's
    value as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(d["methods"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        m = d["methods"][name]
        done = [t for t in m["trials"] if t["state"] == "complete"]
        ok = [t for t in done if not m.get("checked") or _passes(t["user_attrs"].get("checks"))]
        bad = [t for t in done if t not in ok]
        xs, ys = [t["number"] for t in ok], [t["value"] for t in ok]
        ax.plot(xs, ys, "o", ms=4, label="trial" + (" passing the checks" if bad else ""))
        if bad:
            ax.plot([t["number"] for t in bad], [t["value"] for t in bad], "x", ms=5,
                    color="tab:red", label="fails the checks")
        if ys:
            ax.plot(xs, np.minimum.accumulate(ys), "-", label="best so far")
        ax.axhline(m["registered"]["value"], color="k", ls="--", lw=1, label="registered")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("trial")
        ax.set_ylabel("validation T mm + w R deg")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_tuning_target(out: str | os.PathLike[str], *, force: bool) -> None:
    from fusionlab.io.atomic import check_publish_target

    check_publish_target(out, kind="tuning", force=force)


def write_tuning_report(d: Mapping[str, Any], out_dir: str | os.PathLike[str], *,
                        force: bool = False, command: str = "fusionlab tune") -> Path:
    """``results.json``, ``report.md`` and ``trials.png``, published atomically."""
    from .publish import publish_report

    return publish_report(out_dir, d, kind="tuning", force=force, clean=True, plot=plot_tuning,
                          figure="trials.png", render=lambda fig: render_tuning(d, fig, command))
