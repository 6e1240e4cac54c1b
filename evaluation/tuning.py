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
and the final seeds judge the two (``fusionlab study --seeds final``).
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
           "check_tuning_target", "require_optuna"]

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


def validation_error(fuser: Any, recordings: Sequence[Any]) -> tuple[float, float]:
    """Pooled translation (mm) and rotation (deg) RMSE of a fitted fuser over the valid frames
    of ``recordings`` (validation parts), each run from its first ground-truth pose."""
    from fusionlab.geometry import Pose

    from .scoring import NOMINAL_M_B, frame_errors

    sq_t = sq_r = 0.0
    n_t = n_r = 0
    for rec in recordings:
        start = Pose(rec.gt.positions_m[0], rec.gt.rotations[0])
        est = fuser.estimate(rec.stripped(), initial_pose=start)
        m_B = rec.truth.m_B if rec.truth is not None else NOMINAL_M_B
        fe = frame_errors(est, rec.gt, m_B)
        t = fe.translation_mm[np.isfinite(fe.translation_mm)]
        sq_t += float(np.sum(t * t))
        n_t += t.size
        if fe.rotation_deg is not None:
            r = fe.rotation_deg[np.isfinite(fe.rotation_deg)]
            sq_r += float(np.sum(r * r))
            n_r += r.size
    if n_t == 0:
        raise ConfigError("no valid validation frame to score")
    return math.sqrt(sq_t / n_t), (math.sqrt(sq_r / n_r) if n_r else math.nan)


def _value(t_mm: float, r_deg: float, weight: float) -> float:
    return t_mm + weight * (0.0 if math.isnan(r_deg) else r_deg)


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


def _deep_objective(method: str, plan: TunePlan, parts: _Parts, optuna: Any
                    ) -> Callable[[Any], float]:
    from fusionlab.registry import make_method

    def objective(trial: Any) -> float:
        params = suggest(trial, DEEP_SPACE)
        fuser = make_method(method, {**params, "max_epochs": plan.epochs,
                                     "patience": plan.patience, "seed": 0})

        def on_epoch(log: Any) -> None:
            trial.report(_value(log.val_trans_rmse_mm, log.val_rot_rmse_deg,
                                plan.rotation_weight), log.epoch)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at epoch {log.epoch}")

        fuser.fit_split(parts.train, parts.validation, dataset_fingerprint=parts.fingerprint,
                        generator=parts.generator, callback=on_epoch, threads=1)
        info = fuser.training_info()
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
        return _value(t, r, plan.rotation_weight)

    return objective


def _registered_score(method: str, plan: TunePlan, parts: _Parts) -> dict[str, Any]:
    """The registered configuration scored the same way (a deep method: trained with the same
    budget as a trial)."""
    from fusionlab.registry import group_of, make_method

    if group_of(method) == "deep":
        fuser = make_method(method, {"max_epochs": plan.epochs, "patience": plan.patience,
                                     "seed": 0})
        fuser.fit_split(parts.train, parts.validation, dataset_fingerprint=parts.fingerprint,
                        generator=parts.generator, threads=1)
        info = fuser.training_info()
        t, r = float(info["val_trans_rmse_mm"]), float(info["val_rot_rmse_deg"])
    else:
        t, r = validation_error(make_method(method).fit(parts.train), parts.validation)
    return {"val_trans_rmse_mm": t, "val_rot_rmse_deg": r,
            "value": _value(t, r, plan.rotation_weight)}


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
        name = f"{method}-{key}" + (f"-e{plan.epochs}p{plan.patience}" if deep else "")
        storage = JournalStorage(JournalFileBackend(str(journal_dir / f"{name}.jsonl")))
        study = optuna.create_study(
            study_name=name, storage=storage, load_if_exists=True, direction="minimize",
            sampler=optuna.samplers.TPESampler(seed=plan.sampler_seed),
            pruner=optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=5))
        done = sum(t.state in finished for t in study.trials)
        todo = max(0, plan.trials - done)
        objective = (_deep_objective(method, plan, parts, optuna) if deep
                     else _classical_objective(method, plan, parts, space))

        def report(st: Any, trial: Any, method: str = method) -> None:
            n = sum(t.state in finished for t in st.trials)
            best = st.best_value if any(t.state == optuna.trial.TrialState.COMPLETE
                                        for t in st.trials) else math.nan
            progress(n, plan.trials, f"{method}: trial {trial.number} {trial.state.name.lower()}"
                                     f" (best {best:.3g})")

        progress(done, plan.trials, f"{method}: {done} trials done, {todo} to run")
        if todo:
            # the cap counts every process's finished trials (a shared journal)
            cap = optuna.study.MaxTrialsCallback(plan.trials, states=finished)
            study.optimize(objective, n_trials=todo, callbacks=[report, cap],
                           catch=(ValueError,))
        out["methods"][method] = _summary(study, optuna, space)
        out["methods"][method]["registered"] = _registered_value(
            study, method, plan, parts, journal_dir / f"{name}.registered.lock", progress)
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _summary(study: Any, optuna: Any, space: Space) -> dict[str, Any]:
    trials = []
    for t in study.trials:
        trials.append({"number": t.number, "state": t.state.name.lower(), "value": t.value,
                       "params": t.params, "user_attrs": t.user_attrs,
                       "seconds": (t.duration.total_seconds() if t.duration else None)})
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = min(complete, key=lambda t: t.value) if complete else None
    return {"space": {k: list(v) if not isinstance(v, tuple) else
                      [x if not isinstance(x, tuple) else list(x) for x in v]
                      for k, v in space.items()},
            "n_trials": len(trials), "n_complete": len(complete),
            "n_pruned": sum(t["state"] == "pruned" for t in trials),
            "best": None if best is None else {"number": best.number, "value": best.value,
                                               "params": best.params,
                                               "user_attrs": best.user_attrs},
            "trials": trials}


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
    lines += ["| method | trials (complete / pruned) | registered config: value (T mm, R deg) "
              "| best trial: value (T mm, R deg) | best parameters |", "|---|---|---|---|---|"]
    for name, m in d["methods"].items():
        reg = m["registered"]
        b = m["best"]
        best = "–" if b is None else (
            f"{b['value']:.3g} ({b['user_attrs'].get('val_trans_rmse_mm', math.nan):.3g}, "
            f"{b['user_attrs'].get('val_rot_rmse_deg', math.nan):.3g})")
        params = "–" if b is None else ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in b["params"].items())
        lines.append(f"| {name} | {m['n_trials']} ({m['n_complete']} / {m['n_pruned']}) | "
                     f"{reg['value']:.3g} ({reg['val_trans_rmse_mm']:.3g}, "
                     f"{reg['val_rot_rmse_deg']:.3g}) | {best} | {params} |")
    lines += ["", "The registered configurations are not changed by this report: adopting a "
              "best configuration is a change of the variant's config in code (and, for a deep "
              "method, of its shipped checkpoint), judged on the final seeds.", ""]
    return "\n".join(lines)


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
        xs = [t["number"] for t in m["trials"] if t["state"] == "complete"]
        ys = [t["value"] for t in m["trials"] if t["state"] == "complete"]
        ax.plot(xs, ys, "o", ms=4, label="trial")
        if ys:
            ax.plot(xs, np.minimum.accumulate(ys), "-", label="best so far")
        ax.axhline(m["registered"]["value"], color="k", ls="--", lw=1, label="registered")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("trial")
        ax.set_ylabel("validation T mm + w R deg")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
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
