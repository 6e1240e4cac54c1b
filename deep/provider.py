"""Where a deep method's weights come from: one provider (docs/conventions.md, "Deep checkpoints").

:func:`obtain` gives a fitted Endo-VMFuseNet for a variant (:mod:`deep.variants`), a registry
name or an unfitted instance, and training data:

1. unless the policy is ``RETRAIN``, a checkpoint that fits them: shipped under
   ``deep/checkpoints`` or cached by an earlier run (:func:`checkpoint_dirs`), trained with a
   compatible configuration on these recordings, decided by :func:`match_checkpoint`: the
   exact content hash (:func:`deep.data.recordings_fingerprint`) or, failing that, the same
   generator (when both sides know it) and content equal within
   :data:`fusionlab.provenance.RTOL` (a dependency that rounds differently changes the bytes,
   not the data);
2. else, when the policy allows it (``AUTO``, ``RETRAIN``), training now
   (:meth:`deep.fuser.EndoVMFuseNet.fit_split`: early stopping on the validation part,
   progress per epoch) and, under ``AUTO``, caching the checkpoint for the next run
   (:func:`fusionlab.paths.checkpoint_cache_dir`). ``RETRAIN`` does not cache: a checkpoint's
   identity leaves out the run-only options (epochs, time budget), so a retrain under a short
   budget would otherwise replace a fully trained cached network that the next ``AUTO`` run
   then takes for it;
3. else (``CHECKPOINT``) an :class:`~fusionlab.errors.UnavailableError` saying why no
   checkpoint fits.

What it did goes to ``note`` (the lines a report lists under the method); what it is doing to
``progress``. :meth:`deep.fuser.EndoVMFuseNet.fit_with`, the harness's one way of fitting a
method, calls it with the harness's :class:`fusionlab.fuser.FitContext`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusionlab.errors import CheckpointError, ConfigError, MethodError, UnavailableError
from fusionlab.fuser import DeepPolicy, Fuser
from fusionlab.progress import Activity
from fusionlab.types import Recording

from .checkpoint import SHIPPED_DIR, read_checkpoint
from .config import DeepConfig
from .data import carve_validation, recordings_fingerprint
from .variants import DeepVariant, variant

__all__ = ["obtain", "CheckpointMatch", "checkpoint_dirs", "find_checkpoint",
           "find_shipped_checkpoint", "match_checkpoint"]

# Options that do not change what a trained model computes: a shipped model trained with other
# values of these is still the model a config asks for.
_RUN_ONLY = {"max_epochs", "time_budget_s", "num_threads", "patience", "lr_patience", "keep_best",
             "val_context"}


def _compatible(a: DeepConfig, b: DeepConfig) -> bool:
    da, db = a.to_dict(), b.to_dict()
    return all(da[k] == db[k] for k in da if k not in _RUN_ONLY)


@dataclass(frozen=True)
class CheckpointMatch:
    """Whether one checkpoint fits the training data at hand, how, and in words why (not)."""

    path: Path
    matches: bool
    how: str  #: "fingerprint" (identical bytes), "tolerance" (same data within RTOL) or ""
    reason: str

    def describe(self) -> str:
        return f"{self.path.name}: {self.reason}"


def checkpoint_dirs() -> list[Path]:
    """Where :func:`find_checkpoint` looks: the shipped checkpoints, then compare's cache."""
    from fusionlab.paths import checkpoint_cache_dir

    return [SHIPPED_DIR, checkpoint_cache_dir()]


class _TrainingData:
    """The training recordings a checkpoint is matched against, with what matching computes
    from them (their content hash, their signatures as given and as each ``val_fraction``
    carves them) computed once, however many checkpoints are compared."""

    def __init__(self, recordings: Sequence[Recording]) -> None:
        self.recordings = list(recordings)
        self._fingerprint: str | None = None
        self._signatures: dict[float | None, dict[str, Any] | None] = {}

    @property
    def fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = recordings_fingerprint(self.recordings)
        return self._fingerprint

    def signature(self, val_fraction: float | None = None) -> dict[str, Any] | None:
        """Signature of the recordings as given (None), or of the training part that carving
        ``val_fraction`` leaves (None when they are too short to carve)."""
        from fusionlab.provenance import content_signature

        if val_fraction not in self._signatures:
            recs: list[Recording] | None = self.recordings
            if val_fraction is not None:
                try:
                    recs = carve_validation(self.recordings, val_fraction)[0]
                except MethodError:
                    recs = None
            self._signatures[val_fraction] = None if recs is None else content_signature(recs)
        return self._signatures[val_fraction]


def match_checkpoint(path: Path | str,
                     train: Sequence[Recording] | _TrainingData | None = None, *,
                     generator: Mapping[str, Any] | None = None,
                     config: DeepConfig | None = None,
                     dataset_fingerprint: str | None = None) -> CheckpointMatch:
    """Does the checkpoint at ``path`` fit ``train`` (and ``config``)? See the module docstring.

    ``train`` is the training part as given to ``fit_split`` or, as ``fit`` gets it, the training
    and validation parts together (then the checkpoint's ``val_fraction`` is carved off first,
    as training would). ``generator`` is the dataset's
    :func:`fusionlab.provenance.generator_identity` (None: decide on the content alone).
    """
    from fusionlab.provenance import compare_signatures, describe_generator, generator_mismatch

    path = Path(path)
    try:
        p = read_checkpoint(path)
        ck_config = DeepConfig.from_dict(p["config"])
    except (CheckpointError, ConfigError, KeyError, TypeError) as e:
        return CheckpointMatch(path, False, "", f"unreadable ({e})")
    if config is not None and not _compatible(ck_config, config):
        return CheckpointMatch(path, False, "", "trained with another configuration")
    if dataset_fingerprint is not None and p.get("dataset_fingerprint") == dataset_fingerprint:
        return CheckpointMatch(path, True, "fingerprint", "trained on this dataset (identical)")
    if train is None:
        return CheckpointMatch(path, False, "", "trained on another dataset")
    data = train if isinstance(train, _TrainingData) else _TrainingData(train)
    if data.fingerprint in (p.get("train_fingerprint"), p.get("train_val_fingerprint")):
        return CheckpointMatch(path, True, "fingerprint",
                               "trained on these recordings (identical bytes)")
    td = p.get("training_data")
    if not isinstance(td, Mapping) or not isinstance(td.get("train"), Mapping):
        return CheckpointMatch(path, False, "", "trained on other recordings (an older "
                                                "checkpoint without a record of its data)")
    stored_gen = td.get("generator")
    differs = generator_mismatch(stored_gen, generator)
    if differs is not None:
        return CheckpointMatch(path, False, "", f"trained on data of another generator "
                                                f"({differs})")
    candidates = [data.signature(), data.signature(ck_config.val_fraction)]
    diffs = [compare_signatures(td["train"], c) for c in candidates if c is not None]
    best = min(diffs, key=lambda d: (d.structural is not None, d.max_rel))
    origin = (f"same generator, {describe_generator(stored_gen)}" if stored_gen and generator
              else "generator unknown on one side")
    if best.within_tolerance:
        return CheckpointMatch(path, True, "tolerance", f"{origin}; content {best.describe()}")
    return CheckpointMatch(path, False, "", f"{origin}, but the content {best.describe()}")


def find_checkpoint(train: Sequence[Recording] | None = None, *,
                    generator: Mapping[str, Any] | None = None,
                    config: DeepConfig | None = None,
                    dataset_fingerprint: str | None = None,
                    directories: Sequence[Path] | None = None,
                    ) -> tuple[Path | None, list[CheckpointMatch]]:
    """The first checkpoint (by directory, then file name) that fits, and every verdict.

    ``directories`` defaults to :func:`checkpoint_dirs`; with ``config``, only a checkpoint of a
    compatible config fits (without, any config: pass ``DeepConfig()`` for the default model).
    A checkpoint that fits by identical bytes wins over one that fits within tolerance.
    """
    verdicts: list[CheckpointMatch] = []
    data = None if train is None else _TrainingData(train)  # hashed once for every file
    for d in checkpoint_dirs() if directories is None else directories:
        d = Path(d)
        if not d.is_dir():
            continue
        for path in sorted(d.glob("*.pt")):
            verdicts.append(match_checkpoint(path, data, generator=generator, config=config,
                                             dataset_fingerprint=dataset_fingerprint))
    fits = [v for v in verdicts if v.matches]
    exact = [v for v in fits if v.how == "fingerprint"]
    chosen = (exact or fits or [None])[0]
    return (None if chosen is None else chosen.path), verdicts


def find_shipped_checkpoint(train: Sequence[Recording] | None = None, *,
                            dataset_fingerprint: str | None = None,
                            config: DeepConfig | None = None,
                            generator: Mapping[str, Any] | None = None) -> Path | None:
    """A committed checkpoint trained on these recordings (or this dataset), if any.

    :func:`find_checkpoint` over ``deep/checkpoints`` only: the training recordings given are
    the checkpoint's training part, or its training and validation parts together, by identical
    bytes or within tolerance (:func:`match_checkpoint`); or ``dataset_fingerprint`` equals the
    checkpoint's.
    """
    path, _ = find_checkpoint(train, generator=generator, config=config,
                              dataset_fingerprint=dataset_fingerprint,
                              directories=[SHIPPED_DIR])
    return path


def _ignore(text: str) -> None:
    """Where progress and notes go when nobody listens."""


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


def _shown_path(path: Path) -> str:
    """A path as a report shows it: relative to the working directory when inside it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _unfitted(method: str | DeepVariant | Fuser) -> Any:
    """The Endo-VMFuseNet to fit: the instance given, or a new one of the variant (made by
    the registry, as every method is)."""
    if isinstance(method, Fuser):
        return method
    from fusionlab.registry import make_method

    v = variant(method) if isinstance(method, str) else method
    return make_method(v.name, v.config)


def obtain(method: str | DeepVariant | Fuser, train: Sequence[Recording],
           validation: Sequence[Recording], policy: DeepPolicy = DeepPolicy.AUTO, *,
           dataset_fingerprint: str | None = None,
           generator: Mapping[str, Any] | None = None,
           threads: int | None = None,
           name: str | None = None,
           progress: Callable[[str], None] = _ignore,
           note: Callable[[str], None] = _ignore,
           directories: Sequence[Path] | None = None,
           cache: bool = True) -> Any:
    """A fitted Endo-VMFuseNet for ``train`` / ``validation`` under ``policy`` (module
    docstring); raises :class:`~fusionlab.errors.UnavailableError` when no checkpoint fits and
    the policy forbids training.

    ``method``: a variant, its registry name or ``--variant`` key (a new instance of its
    config), or an unfitted :class:`deep.fuser.EndoVMFuseNet` (fitted in place; its
    ``checkpoint`` option is not consulted). ``dataset_fingerprint`` and ``generator``
    (:func:`fusionlab.provenance.generator_identity`) describe the dataset: the checkpoint
    records them, matching uses the generator. ``threads`` overrides the config's torch
    threads for training; ``name`` (default: the method's) heads the progress lines and names
    the cached file. ``directories`` are where to look (default :func:`checkpoint_dirs`);
    ``cache`` False keeps a model trained under ``AUTO`` out of the cache.
    """
    fuser = _unfitted(method)
    name = name or fuser.name
    config = fuser.deep_config
    if policy is not DeepPolicy.RETRAIN:
        path, verdicts = find_checkpoint(train, generator=generator, config=config,
                                         directories=directories)
        if path is not None:
            how = next(v for v in verdicts if v.path == path)
            note(f"uses the checkpoint {_shown_path(path)} ({how.reason})")
            return fuser.load(path)
        why = "; ".join(v.describe() for v in verdicts
                        if v.reason != "trained with another configuration")
        why = why or "no checkpoint of this configuration"
        if policy is DeepPolicy.CHECKPOINT:
            raise UnavailableError(
                f"no checkpoint fits this split's training part (dataset "
                f"{dataset_fingerprint}: {why}); compare without --deep checkpoint trains it "
                "now, or run `fusionlab train`")
        note(f"no checkpoint fits ({why})")
    t0 = time.perf_counter()
    note("trained now on the split's training part")
    max_epochs = config.max_epochs

    def on_epoch(log: Any) -> None:
        per = (time.perf_counter() - t0) / max(log.epoch, 1)
        left_s = per * (max_epochs - log.epoch)
        progress(Activity(f"{name}: training epoch {log.epoch}/{max_epochs} "
                          f"(val {log.val_trans_rmse_mm:.2f} mm, {per:.1f} s/epoch, at most "
                          f"{_minutes(left_s)} left, less if it stops early)", left_s=left_s))

    progress(f"{name}: training")
    fuser.fit_split(train, validation, dataset_fingerprint=dataset_fingerprint,
                    generator=generator, callback=on_epoch, threads=threads)
    ck = fuser.checkpoint
    info = (ck.info if ck is not None else None) or {}
    note(f"trained in {time.perf_counter() - t0:.0f} s "
         f"({info.get('epochs_run', '?')} epochs, best {info.get('best_epoch', '?')})")
    if policy is DeepPolicy.AUTO and cache:
        from fusionlab.paths import checkpoint_cache_dir
        from fusionlab.provenance import config_hash

        # the training run hashed its training part already: the checkpoint records it
        train_fp = ck.train_fingerprint if ck is not None else None
        target = checkpoint_cache_dir() / (f"{name}-{config_hash(config.to_dict())[:8]}-"
                                           f"{train_fp or 'unknown'}.pt")
        try:
            fuser.save(target)
            note(f"cached as {_shown_path(target)} for the next run")
        except OSError as e:  # an unwritable cache costs the next run the training, no more
            note(f"could not cache the checkpoint ({e.strerror or e})")
    return fuser
