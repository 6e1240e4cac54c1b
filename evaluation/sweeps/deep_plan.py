"""How the deep methods meet a sweep: the plan of each, and the model every value evaluates.

**The deep methods** (:class:`DeepTraining`; every registry name of group ``deep`` gets its own
plan, the same for each: ``endo-vmfusenet`` and, in the offset and noise sweeps' defaults,
``endo-vmfusenet-anchored``; a given :attr:`SweepOptions.deep_checkpoint` is the paper
configuration's). Classical methods are calibrated on each value's
training part by the harness (calibration is what they are designed to redo for every set-up).
Endo-VMFuseNet is

- ``BENCHMARK`` (default of the offset and noise sweeps): the benchmark's network, evaluated
  unchanged on every value's test part. That is the shipped checkpoint trained on the
  ``benchmark`` preset's training part for this seed (:func:`deep.provider.obtain` over the
  shipped folder only, the one ``fusionlab compare`` uses), or, without one, a network trained
  now on that training part
  (the benchmark dataset cached by :func:`evaluation.datasets.cached_preset`; time-capped). The
  sweep data are simulated in the benchmark's lab (checked: same seed, same set-up) with other
  motions, so the network meets the set-up it was trained in, in recordings it has never seen,
  with clock offsets (or noise) it was never told. That is the paper's claim under test: a
  network that needs no synchronization copes with the offset a recording happens to have. Its
  training recordings had offsets of 20-120 ms of either sign, so 0 and 150-200 ms lie outside
  what it saw.
- ``ONCE``: the same, but trained on this sweep's own nominal data (3600 training frames of
  ``sweep-small``: fast, and a much weaker network; for quick looks and other presets).
- ``PER_VALUE`` (the calibration sweep's only mode): trained anew on each value's training part
  (:attr:`evaluation.harness.DeepPolicy.RETRAIN`): every level is a new lab whose calibration the
  network must learn from its training data, as the classical methods calibrate on it. On
  ``sweep-small`` that is 3600 frames: early stopping ends it in about 20 s, and the network is
  data-starved (about 10 mm), so the calibration sweep measures the classical side of claim C3
  (what calibration is worth), not the network's best.

:attr:`SweepOptions.deep_checkpoint` evaluates a given checkpoint at every value instead (it must
have been trained in the same lab). Training runs with one torch thread (two workers share two
cores) and is capped by :attr:`SweepOptions.deep_budget_s` (``DeepConfig.time_budget_s``;
:data:`~evaluation.sweeps.options.DEFAULT_DEEP_BUDGET_S`), or by
:attr:`SweepOptions.deep_epochs` (``DeepConfig.max_epochs``) alone. A time cap makes the epochs a
network gets depend on the machine's load (16-32 epochs in 150 s on this project's 2-core machine
under load, 5-6 in another run); an epoch cap makes a value's network the same on any machine
(training is deterministic at one thread), which is what a sweep's comparison between values
needs. When the ``deep`` package (or torch) is missing, or training fails, the method is
reported ``unavailable`` / ``failed`` at every value, with the reason, and the others still run.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError, FusionlabError, one_line
from fusionlab.fuser import Estimate, Fuser, StreamingFuser
from fusionlab.geometry import Pose
from fusionlab.progress import ProgressFn
from fusionlab.sim.presets import PRESETS, Preset
from fusionlab.sim.variations import same_lab
from fusionlab.types import Recording

from .data import SPLIT, simulate_sweep_dataset
from .factors import NoiseTarget, SweepKind
from .options import DEEP_METHOD, DeepTraining, SweepOptions

if TYPE_CHECKING:
    from ..harness import MethodEntry

__all__ = ["PretrainedDeep"]


class PretrainedDeep(Fuser):
    """Endo-VMFuseNet loaded from a checkpoint file: ``fit`` loads it, never trains.

    How a sweep evaluates one trained network at every value. Importable by worker processes.
    """

    name = DEEP_METHOD
    causal = True

    def __init__(self, checkpoint: str | os.PathLike[str], name: str = DEEP_METHOD) -> None:
        super().__init__({"checkpoint": str(checkpoint)})
        self.checkpoint_path = Path(checkpoint)
        self.name = name
        self._model: Fuser | None = None

    def _fit(self, train: list[Recording]) -> None:
        from deep.fuser import EndoVMFuseNet

        self._model = EndoVMFuseNet.from_checkpoint(self.checkpoint_path)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        import torch

        assert self._model is not None
        before = torch.get_num_threads()
        torch.set_num_threads(1)  # as in the harness's workers, also when run in-process
        try:
            return self._model.estimate(recording, initial_pose=initial_pose)
        finally:
            torch.set_num_threads(before)

    def stream(self, *, initial_pose: Pose | None = None) -> StreamingFuser:
        assert self._model is not None
        return self._model.stream(initial_pose=initial_pose)


@dataclass
class _DeepPlan:
    """How the deep method runs in this sweep."""

    mode: DeepTraining
    budget_s: float | None  #: training-time cap (s); None: no time cap (``epochs`` is given)
    checkpoint: Path | None = None  #: BENCHMARK / ONCE: the model every value evaluates
    status: str | None = None  #: BENCHMARK / ONCE: 'unavailable' / 'failed' without a model
    error: str | None = None
    note: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    epochs: int | None = None  #: epoch cap of each training; None: the configuration's own

    def budget_text(self) -> str:
        """The training budget in words: '<= 150 s', '20 epochs' or both."""
        return (_budget_words(self.epochs, self.budget_s, at_most="<= ")
                or "the configuration's own epochs")


def _budget_words(epochs: int | None, budget_s: float | None, at_most: str = "") -> str:
    """A deep training budget in words: '20 epochs', '150 s' (``at_most`` before the seconds)
    or both; empty without either."""
    return ", ".join(([f"{epochs} epochs"] if epochs is not None else [])
                     + ([f"{at_most}{budget_s:g} s"] if budget_s is not None else []))


def _deep_run_config(plan: _DeepPlan) -> dict[str, Any]:
    """The registry's deep config with run-only changes (what a trained model computes is the
    same): the time cap, the epoch cap when one is given, and one torch thread. Two workers
    share two cores; and on a loaded 2-core machine a two-thread LSTM step was measured 80x
    slower than a one-thread one."""
    config: dict[str, Any] = {"time_budget_s": plan.budget_s, "num_threads": 1}
    if plan.epochs is not None:
        config["max_epochs"] = plan.epochs
    return config


def _checkpoint_facts(path: Path) -> dict[str, Any]:
    """What a checkpoint says about its training (epochs, whether it is still being trained)."""
    from deep.checkpoint import read_checkpoint

    try:
        p = read_checkpoint(path)
    except FusionlabError as e:
        return {"checkpoint": str(path), "checkpoint_error": one_line(e)}
    info = dict(p.get("info") or {})
    return {"checkpoint": str(path), "checkpoint_epochs": len(p.get("history") or []),
            "checkpoint_in_progress": bool(info.get("in_progress") or p.get("resume")),
            "checkpoint_command": info.get("command")}


def _check_benchmark_lab(preset: Preset, seed: int) -> Preset:
    """The benchmark preset, after checking that it draws the sweep data's lab for ``seed``."""
    bench = PRESETS["benchmark"]
    if not same_lab(bench.config, preset.config, seed):
        raise ConfigError(f"the sweep data '{preset.name}' are not simulated in the benchmark's "
                          "lab set-up (other mount, array or cameras): the benchmark's network "
                          "cannot be evaluated on them; use deep training 'once' or 'per-value'")
    return bench


def _prepare_model(plan: _DeepPlan, preset: Preset, kind: SweepKind, seed: int,
                   noise_target: NoiseTarget, directory: Path, progress: ProgressFn,
                   name: str = DEEP_METHOD) -> None:
    """BENCHMARK / ONCE: find or train the one model every value evaluates (fills ``plan``).

    Never raises for the deep method's own faults: a missing package makes it 'unavailable', an
    exception in training 'failed'.
    """
    from fusionlab.registry import make_method

    t0 = time.perf_counter()
    try:
        fuser = make_method(name, _deep_run_config(plan))
    except ModuleNotFoundError as e:
        plan.status, plan.error = "unavailable", f"not implemented here: {one_line(e)}"
        return
    except Exception as e:
        plan.status, plan.error = "failed", f"cannot build: {one_line(e)}"
        return
    try:
        from deep.checkpoint import SHIPPED_DIR
        from deep.provider import obtain
        from fusionlab.fuser import DeepPolicy

        if plan.mode is DeepTraining.BENCHMARK:
            from ..datasets import cached_preset

            progress(0, 1, "deep: the benchmark's training data")
            data = cached_preset("benchmark", seed).dataset
            train, val = data.parts(SPLIT, "train"), data.parts(SPLIT, "validation")
            plan.info = {"train_dataset": data.name, "train_fingerprint": data.fingerprint()}
            # a shipped checkpoint if one fits (content matching only), else trained now; the
            # user's cache is neither read nor written
            progress(0, 1, f"deep: a shipped checkpoint, else training ({plan.budget_text()})")
            fuser = obtain(fuser, train, val, DeepPolicy.AUTO,
                           dataset_fingerprint=data.fingerprint(), directories=[SHIPPED_DIR],
                           cache=False)
            shipped = fuser.loaded_from
            if shipped is not None:
                plan.checkpoint = Path(shipped)
                plan.note = (f"the benchmark's network (shipped checkpoint {Path(shipped).name}, "
                             "trained on the benchmark's training part, same lab), evaluated "
                             "unchanged at every value")
                plan.info.update(source="shipped checkpoint", **_checkpoint_facts(Path(shipped)))
                return
            plan.info["source"] = "trained now"
        else:
            progress(0, 1, "deep: nominal training data")
            data = simulate_sweep_dataset(kind, None, preset=preset, seed=seed,
                                          noise_target=noise_target)
            train, val = data.parts(SPLIT, "train"), data.parts(SPLIT, "validation")
            plan.info = {"train_dataset": data.name, "train_fingerprint": data.fingerprint(),
                         "source": "trained now"}
            progress(0, 1, f"deep: training ({plan.budget_text()})")
            fuser = obtain(fuser, train, val, DeepPolicy.RETRAIN,
                           dataset_fingerprint=data.fingerprint())
        path = directory / f"{name}.pt"
        fuser.save(path)
    except Exception as e:
        plan.status, plan.error = "failed", f"training: {one_line(e)}"
        return
    plan.checkpoint = path
    info = dict(getattr(getattr(fuser, "checkpoint", None), "info", None) or {})
    plan.info.update({"train_wall_s": time.perf_counter() - t0,
                      **{k: info[k] for k in ("epochs_run", "best_epoch", "seconds_per_epoch",
                                              "stopped_by_time_budget", "stopped_early",
                                              "train_frames", "val_trans_rmse_mm",
                                              "val_rot_rmse_deg") if k in info}})


def _plan_deep(kind: SweepKind, options: SweepOptions, preset: Preset, seed: int) -> _DeepPlan:
    mode = options.training_for(kind)
    if kind is SweepKind.CALIBRATION and (mode is not DeepTraining.PER_VALUE
                                          or options.deep_checkpoint is not None):
        raise ConfigError("the calibration sweep changes the lab set-up at every value: the deep "
                          "method must be trained per value (a model trained once, or a "
                          "checkpoint, knows another set-up)")
    if options.deep_checkpoint is not None:
        if mode is DeepTraining.PER_VALUE:
            raise ConfigError("deep_checkpoint is evaluated at every value: not with deep "
                              "training 'per-value'")
        if not options.deep_checkpoint.is_file():
            raise ConfigError("no such deep checkpoint file", file=str(options.deep_checkpoint))
    elif mode is DeepTraining.BENCHMARK:
        _check_benchmark_lab(preset, seed)
    plan = _DeepPlan(mode, options.budget_for(mode), checkpoint=options.deep_checkpoint,
                     epochs=options.deep_epochs)
    budget = plan.budget_text()
    if options.deep_checkpoint is not None:
        note = f"the checkpoint {options.deep_checkpoint}, evaluated unchanged at every value"
    elif mode is DeepTraining.BENCHMARK:
        note = (f"the benchmark's network, trained now on the benchmark's training part (same "
                f"lab, other recordings; {budget}), evaluated unchanged at every value")
    elif mode is DeepTraining.ONCE:
        note = (f"trained once on the nominal sweep data's training part ({budget}), "
                "evaluated unchanged at every value")
    else:
        note = f"trained on each value's training part ({budget} each)"
    plan.note = note
    return plan


def _deep_entry(plan: _DeepPlan, name: str = DEEP_METHOD) -> MethodEntry | None:
    from fusionlab.registry import make_method

    from ..harness import MethodEntry

    if plan.mode is DeepTraining.PER_VALUE:
        return MethodEntry(name, functools.partial(make_method, name, _deep_run_config(plan)),
                           group="deep")
    if plan.checkpoint is None:
        return None
    # group 'custom' keeps the harness from applying its deep policy (fit() loads, never trains);
    # the sweep records it as group 'deep' (run._point), which is how the claims find the network
    return MethodEntry(name, functools.partial(PretrainedDeep, str(plan.checkpoint), name),
                       group="custom")


def _plan_facts(plans: Mapping[str, _DeepPlan]) -> dict[str, dict[str, Any]]:
    return {n: {"training": p.mode.value, "budget_s": p.budget_s, "epochs_cap": p.epochs,
                "note": p.note, **p.info}
            for n, p in plans.items()}
