"""The comparison harness: fit every method on a split's training part, run it on the test part,
score it against ground truth (docs/architecture.md, section 3).

``compare(dataset, methods, split)`` returns a :class:`ComparisonResult`; with ``out_dir`` it also
writes the report folder (``results.json``, TUM estimates, figures, ``report.md``; see
:mod:`evaluation.report`), atomically.

The protocol, for every method alike:

1. **Fit** on the split's ``train`` part (recordings with ground truth), the same call for every
   method: ``fuser.fit_with(train, validation, context=...)``
   (:meth:`fusionlab.fuser.Fuser.fit_with`). The base calls ``fit(train)``: a classical method
   calibrates there and never sees the validation part; a method that overrides ``fit_with``
   gets the split's ``validation`` part and a :class:`~fusionlab.fuser.FitContext` (the
   dataset's fingerprint and generator, the :class:`DeepPolicy`, the worker's thread count, a
   progress and a note sink). The deep methods override it with
   :func:`deep.provider.obtain`: under ``AUTO`` (the default) a shipped or cached checkpoint
   that fits this training part (identical bytes, or the same generator and content within
   tolerance) is loaded, and when none fits the method is trained now (early stopping on the
   split's validation part, progress per epoch) and cached for the next run; ``CHECKPOINT``
   never trains (no fitting checkpoint: ``unavailable``); ``RETRAIN`` always trains.
2. **Estimate** every test recording with ``gt`` and ``truth`` stripped
   (:meth:`~fusionlab.types.Recording.stripped`) and ``initial_pose`` = the ground-truth body pose
   at the first test frame (the one piece of ground truth the protocol grants every method).
3. **Score** (in the parent process) at the camera frames, no alignment: translational, rotational,
   direction and roll errors, error against trajectory length; the direction uses the simulator's
   true magnet axis ``m_B`` from ``truth`` when present (scoring may use truth, estimation may
   not), else the nominal axis z_B.

A method that cannot be built (its module is missing) or cannot be fitted here (its
``fit_with`` raises :class:`~fusionlab.errors.UnavailableError`: a deep one under
:attr:`DeepPolicy.CHECKPOINT`, asked for by the user, with no checkpoint that fits this split's
training data) is ``unavailable``; an exception in ``fit`` makes it ``failed``, one in
``estimate`` fails that recording only (``partial``). Either way the message is recorded and
the other methods run.

Methods run in worker processes (``spawn`` start method, so torch, GTSAM and the progress bar's
thread never meet a ``fork``), one task per method: a worker loads the dataset from its HDF5 file
once, fits the method and estimates every test recording. Results are gathered in the order the
methods were given, so the outcome does not depend on scheduling; ``workers=1`` runs everything in
this process. Worker processes run single-threaded BLAS/OpenMP/torch (two workers on two cores);
run times per frame are therefore one core's.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import multiprocessing
import os
import queue
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fusionlab.errors import ConfigError, UnavailableError, one_line
from fusionlab.fuser import Estimate, FitContext, Fuser
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.types import OPTIONAL_RAW_STREAMS, Dataset, Recording

from .results import (
    RESERVED_NAMES,
    RESULTS_FORMAT,
    RESULTS_VERSION,
    CompareOptions,
    ComparisonResult,
    DeepPolicy,
    MethodResult,
    MethodStatus,
)
from .scoring import NOMINAL_M_B, RecordingScore, ScoringOptions, pool_scores, score_recording

__all__ = [
    "MethodStatus",
    "DeepPolicy",
    "MethodEntry",
    "CompareOptions",
    "MethodResult",
    "ComparisonResult",
    "compare",
    "default_workers",
    "RESULTS_FORMAT",
    "RESULTS_VERSION",
    "RESERVED_NAMES",
]

#: Environment variables that pin worker processes to one thread each.
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def _registry_factory(name: str) -> Fuser:
    from fusionlab.registry import make_method

    return make_method(name)


def _copy_factory(fuser: Fuser) -> Fuser:
    return copy.deepcopy(fuser)


@dataclass(frozen=True)
class MethodEntry:
    """One method to compare: a name, how to build it, and how the report groups it.

    ``factory`` builds a fresh, unfitted :class:`Fuser`; it must be picklable (a module-level
    function or class, or a :func:`functools.partial` of one) when workers > 1. ``group`` is the
    registry's (``single-sensor``, ``classical``, ``deep``) or ``custom``; ``calibrated`` says
    which mode a classical method runs in (None where the notion does not apply).
    """

    name: str
    factory: Callable[[], Fuser]
    group: str = "custom"
    calibrated: bool | None = None

    @classmethod
    def from_registry(cls, name: str) -> MethodEntry:
        """A registry method (the name is checked now; the module is imported in the worker)."""
        from fusionlab.registry import group_of, resolve

        spec, calibrated = resolve(name)
        return cls(name, functools.partial(_registry_factory, name), group_of(name),
                   calibrated if spec.has_uncalibrated else None)

    @classmethod
    def from_fuser(cls, fuser: Fuser, name: str | None = None, *, group: str = "custom",
                   calibrated: bool | None = None) -> MethodEntry:
        """An unfitted Fuser instance (each run fits a copy of it)."""
        return cls(name or fuser.name, functools.partial(_copy_factory, fuser), group,
                   calibrated)

    @classmethod
    def coerce(cls, m: str | Fuser | MethodEntry) -> MethodEntry:
        if isinstance(m, MethodEntry):
            return m
        if isinstance(m, Fuser):
            return cls.from_fuser(m)
        if isinstance(m, str):
            return cls.from_registry(m)
        raise ConfigError(f"a method is a registry name, a Fuser or a MethodEntry, not "
                          f"{type(m).__name__}")


def default_workers() -> int:
    """Worker processes by default: 2, or 1 on a one-core machine."""
    return max(1, min(2, os.cpu_count() or 1))


# ----------------------------------------------------------------------------------------------
# what runs in a worker
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Task:
    index: int
    entry: MethodEntry
    split: str
    deep: DeepPolicy


@dataclass
class _Outcome:
    index: int
    status: MethodStatus
    error: str | None = None
    traceback: str | None = None
    fit_time_s: float | None = None
    cpu_time_s: float | None = None
    estimates: dict[str, Estimate] = field(default_factory=dict)
    recording_errors: dict[str, str] = field(default_factory=dict)
    calibration: Any = None  #: the fitted method's Calibration, if it exposes one
    #: a deep method's learnt extrinsics (``learnt_extrinsics()``), if it has any
    learnt_extrinsics: dict[str, Any] | None = None
    #: how a trained method's weights were trained (``training_info()``), if it says
    training: dict[str, Any] | None = None
    test_clocks: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


#: Per worker process: the dataset, loaded once; the progress queue.
_WORKER: dict[str, Any] = {}


def _worker_init(dataset_path: str, fingerprint: str, events: Any) -> None:
    from fusionlab.io import open_dataset

    # one thread per worker: the environment (_THREAD_ENV) covers BLAS, OpenMP and torch.
    # The dataset stays in the file: a task reads the parts it needs, one recording at a time
    # for the test parts; the parent verified the content, each read checks the stored
    # fingerprint is still that one.
    ds = open_dataset(dataset_path, verify_fingerprint=False)
    if ds.fingerprint() != fingerprint:
        raise ConfigError(f"dataset file changed while comparing (fingerprint "
                          f"{ds.fingerprint()} != {fingerprint})", file=dataset_path)
    _WORKER.update(dataset=ds, fingerprint=fingerprint, events=events)


def _worker_run(task: _Task) -> _Outcome:
    events = _WORKER.get("events")

    def emit(what: str, advance: bool = True) -> None:
        if events is not None:
            events.put((task.index, what, advance))

    return _run_method(_WORKER["dataset"], _WORKER["fingerprint"], task, emit)


def _run_method(dataset: Dataset, fingerprint: str, task: _Task,
                emit: Callable[..., None]) -> _Outcome:
    """Fit one method and estimate every test recording; never raises for the method's faults.
    ``fingerprint`` is the dataset's (computed once per run)."""
    out = _Outcome(task.index, MethodStatus.OK)
    cpu0 = time.process_time()
    try:
        return _fit_and_estimate(dataset, fingerprint, task, emit, out)
    finally:
        out.cpu_time_s = time.process_time() - cpu0


def _fit_context(dataset: Dataset, fingerprint: str, task: _Task, emit: Callable[..., None],
                 out: _Outcome) -> FitContext:
    """What a method's ``fit_with`` is told: its progress lines do not advance the bar, its
    notes go to the report."""
    from fusionlab.provenance import generator_identity

    def progress(what: str) -> None:
        emit(what, advance=False)

    # a worker process is single-threaded (_THREAD_ENV): training there uses one torch thread,
    # as the shipped checkpoints were trained (deterministic for a given thread count)
    threads = int(os.environ.get("OMP_NUM_THREADS") or 0) or None
    return FitContext(name=task.entry.name, dataset_fingerprint=fingerprint,
                      generator=generator_identity(dataset.attrs), deep=task.deep,
                      threads=threads, progress=progress, note=out.notes.append)


def _fit_and_estimate(dataset: Dataset, fingerprint: str, task: _Task,
                      emit: Callable[..., None], out: _Outcome) -> _Outcome:
    entry = task.entry
    n_test = len(dataset.split(task.split).test)
    emit(f"fit {entry.name}")
    try:
        fuser = entry.factory()
    except ModuleNotFoundError as e:
        out.status, out.error = MethodStatus.UNAVAILABLE, f"not implemented here: {one_line(e)}"
        return out
    except Exception as e:
        out.status, out.error = MethodStatus.FAILED, f"cannot build: {one_line(e)}"
        out.traceback = traceback.format_exc()
        return out
    # the optional raw streams the method does not read are not even read from the file
    skip = tuple(k for k in OPTIONAL_RAW_STREAMS if k not in fuser.raw_streams)
    try:
        train = dataset.parts(task.split, "train", skip_streams=skip)
        validation = dataset.parts(task.split, "validation", skip_streams=skip)
        t0 = time.perf_counter()
        fuser = fuser.fit_with(train, validation,
                               context=_fit_context(dataset, fingerprint, task, emit, out))
        out.fit_time_s = time.perf_counter() - t0
        del train, validation  # what the fit keeps, it keeps; the rest goes now
    except UnavailableError as e:
        out.status, out.error = MethodStatus.UNAVAILABLE, str(e)
        return out
    except Exception as e:
        out.status, out.error = MethodStatus.FAILED, f"fit: {one_line(e)}"
        out.traceback = traceback.format_exc()
        return out
    from baselines.calibration import clock_for
    from baselines.calibration.types import Calibration

    calib = getattr(fuser, "calibration", None)
    if isinstance(calib, Calibration):
        out.calibration = calib
    clock_notes: list[str] = []
    # one test recording in memory at a time: read, estimate, drop
    for rec in dataset.iter_parts(task.split, "test", skip_streams=skip):
        emit(f"{entry.name} on {rec.name}")
        try:
            if rec.gt is None:
                raise ConfigError("test recording has no ground truth", recording=rec.name)
            start = rec.gt.poses[0]
            out.estimates[rec.name] = fuser.estimate(rec.stripped(), initial_pose=start)
        except Exception as e:
            out.recording_errors[rec.name] = f"estimate: {one_line(e)}"
            if out.traceback is None:
                out.traceback = traceback.format_exc()
        if out.calibration is not None:
            try:
                out.test_clocks[rec.name] = clock_for(calib, rec.stripped())
            except Exception as e:  # a missing online clock estimator must not sink the run
                clock_notes.append(f"clock of {rec.name}: {one_line(e)}")
        del rec
    if not out.estimates:
        out.status = MethodStatus.FAILED
        out.error = next(iter(out.recording_errors.values()), "no test recordings")
    elif out.recording_errors:
        out.status = MethodStatus.PARTIAL
        out.error = f"failed on {len(out.recording_errors)} of {n_test} test recordings"
    info = getattr(fuser, "training_info", None)
    if callable(info):
        try:
            out.training = info() or None
        except Exception as e:  # a report detail must not sink the run
            out.notes.append(f"training info: {one_line(e)}")
    learnt = getattr(fuser, "learnt_extrinsics", None)
    if callable(learnt) and out.estimates:
        try:
            out.learnt_extrinsics = learnt() or None
        except Exception as e:  # a report detail must not sink the run
            out.notes.append(f"learnt extrinsics: {one_line(e)}")
    out.notes.extend(clock_notes)
    return out


# ----------------------------------------------------------------------------------------------
# the parent: scheduling, scoring, results
# ----------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned children inherit these variables: one BLAS / OpenMP thread per worker."""
    old = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update({k: "1" for k in _THREAD_ENV})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _PoolStartFailure(Exception):
    """The worker processes died before doing anything (e.g. a script without a main guard)."""


def _run_parallel(dataset_path: Path, fingerprint: str, tasks: list[_Task], workers: int,
                  on_event: Callable[[int, str, bool], None],
                  on_done: Callable[[_Outcome], None]) -> None:
    """Run ``tasks`` in a spawn pool; a worker that dies fails its method (others go on).

    The deep methods are submitted first: when one has to train it is by far the longest task,
    and starting it first keeps the other worker busy with the rest (results are gathered by
    index, so the order of submission changes nothing else).

    Raises :class:`_PoolStartFailure` if the pool breaks before any worker reported anything.
    """
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    events = ctx.Queue()
    heard = False

    def drain() -> None:
        nonlocal heard
        while True:
            try:
                index, what, advance = events.get_nowait()
            except queue.Empty:
                return
            heard = True
            on_event(index, what, advance)

    with _single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                   initargs=(str(dataset_path), fingerprint, events))
        ordered = sorted(tasks, key=lambda t: (t.entry.group != "deep", t.index))
        futures: dict[Future[_Outcome], _Task] = {pool.submit(_worker_run, t): t
                                                  for t in ordered}
    try:
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
            drain()
            for f in sorted(done, key=lambda f: futures[f].index):
                task = futures[f]
                try:
                    outcome = f.result()
                    heard = True
                except BrokenProcessPool as e:
                    if not heard:
                        raise _PoolStartFailure(one_line(e)) from e
                    outcome = _Outcome(task.index, MethodStatus.FAILED,
                                       error=f"worker process died: {one_line(e)}")
                except Exception as e:  # e.g. the worker could not load the dataset
                    outcome = _Outcome(task.index, MethodStatus.FAILED,
                                       error=f"worker process: {one_line(e)}",
                                       traceback="".join(traceback.format_exception(e)))
                on_done(outcome)
        drain()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _score(entry: MethodEntry, outcome: _Outcome, test: Mapping[str, Recording],
           scoring: ScoringOptions) -> MethodResult:
    from .calibration_check import check_calibration, check_learnt_extrinsics, check_selfcal

    scores: dict[str, RecordingScore] = {}
    errors = dict(outcome.recording_errors)
    tb = outcome.traceback
    for name, est in outcome.estimates.items():
        rec = test[name]
        assert rec.gt is not None
        m_B = rec.truth.m_B if rec.truth is not None else NOMINAL_M_B
        try:
            scores[name] = score_recording(est, rec.gt, m_B, scoring)
        except Exception as e:  # an estimate that breaks the contract fails its recording only
            errors[name] = f"scoring: {one_line(e)}"
            tb = tb or traceback.format_exc()
    status, error = outcome.status, outcome.error
    if outcome.estimates and not scores:
        status, error = MethodStatus.FAILED, next(iter(errors.values()))
    elif scores and errors and status is MethodStatus.OK:
        status = MethodStatus.PARTIAL
        error = f"failed on {len(errors)} of {len(test)} test recordings"
    pooled = None
    if scores:
        n_total = sum(len(r) for r in test.values())
        pooled = pool_scores([scores[k] for k in sorted(scores)],
                             [outcome.estimates[k].runtime_s for k in sorted(scores)],
                             n_total, scoring.lengths_m)
    calib_dict = check = None
    if outcome.calibration is not None:
        calib_dict = outcome.calibration.to_dict()
        c = check_calibration(outcome.calibration, test, outcome.test_clocks)
        check = None if c is None else c.to_dict()
    selfcal = {k: e.info["selfcal"] for k, e in outcome.estimates.items()
               if isinstance(e.info, Mapping) and isinstance(e.info.get("selfcal"), Mapping)}
    if selfcal:  # a self-calibrating method: the calibration each estimate carries
        check = check_selfcal(selfcal, test)
    return MethodResult(
        name=entry.name, group=entry.group, calibrated=entry.calibrated, status=status,
        error=error, traceback=tb, fit_time_s=outcome.fit_time_s,
        cpu_time_s=outcome.cpu_time_s,
        estimates=dict(outcome.estimates), recording_errors=errors, scores=scores,
        pooled=pooled, calibration=calib_dict, calibration_check=check,
        extrinsics_check=(None if outcome.learnt_extrinsics is None
                          else check_learnt_extrinsics(outcome.learnt_extrinsics, test)),
        training=outcome.training, notes=tuple(outcome.notes))


def _dataset_info(dataset: Dataset, path: Path | None, s: Mapping[str, Any]) -> dict[str, Any]:
    return {"name": dataset.name, "fingerprint": s["fingerprint"], "path": str(path) if path
            else None, "attrs": dict(dataset.attrs), "seed": dataset.attrs.get("seed"),
            "n_recordings": len(s["recordings"]), "frames": s["frames"],
            "recordings": s["recordings"], "splits": s["splits"]}


def _protocol(dataset: Dataset, split: str, test: Mapping[str, Recording],
              summary: Mapping[str, Any]) -> dict[str, Any]:
    sp = dataset.split(split)
    sizes = summary["splits"][split]
    truth = all(r.truth is not None for r in test.values())
    return {
        "split": split, "description": sp.description,
        "train_frames": sizes["train"], "validation_frames": sizes["validation"],
        "test_frames": sizes["test"],
        "train_recordings": sorted({p.recording for p in sp.train}),
        "test_recordings": list(test),
        "initial_pose": "ground-truth body pose at the first test frame of each recording",
        "stripped": "gt and truth removed from every test recording before estimation",
        "alignment": "none: estimates are scored as output, in W",
        "direction_axis": "simulator truth m_B" if truth else "nominal z_B (no truth)",
    }


def compare(
    dataset: Dataset | str | os.PathLike[str],
    methods: Sequence[str | Fuser | MethodEntry] | None = None,
    split: str = "paper",
    *,
    out_dir: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    progress: ProgressFn = noop_progress,
    options: CompareOptions | None = None,
) -> ComparisonResult:
    """Fit, run and score ``methods`` on ``split`` of ``dataset``; see the module docstring.

    ``dataset`` is a :class:`Dataset` or the path of its HDF5 file (workers load the file; an
    in-memory dataset is written to a temporary file first when ``workers > 1``). ``methods``
    are registry names, unfitted :class:`Fuser` instances or :class:`MethodEntry` objects
    (default: every registry method in compare's default list, both modes:
    :func:`fusionlab.registry.method_names` ``default_only``). ``workers`` defaults to
    :func:`default_workers`. With ``out_dir``, the report folder is written there atomically
    (:func:`evaluation.report.write_report`). Bad arguments (unknown split, method, duplicate
    name) raise :class:`~fusionlab.errors.ConfigError` before anything runs.
    """
    from fusionlab.io import open_dataset, save_dataset
    from fusionlab.registry import method_names

    from .diagnostics import sensor_diagnostics

    t_start = time.perf_counter()
    options = options or CompareOptions()
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    path: Path | None = None
    if not isinstance(dataset, Dataset):
        path = Path(dataset)
        # the recordings stay in the file (read one at a time, content verified now): memory
        # is bounded by what is held, the test parts (without raw readings) and the estimates
        dataset = open_dataset(path)
    dataset.split(split)  # unknown split: ConfigError now
    names = method_names(default_only=True) if methods is None else methods
    entries = [MethodEntry.coerce(m) for m in names]
    if not entries:
        raise ConfigError("no methods to compare")
    seen: set[str] = set()
    for e in entries:
        if e.name in seen:
            raise ConfigError(f"method '{e.name}' is listed twice")
        if e.name in RESERVED_NAMES or not e.name or "/" in e.name:
            raise ConfigError(f"'{e.name}' cannot be a method name")
        seen.add(e.name)
    # what scoring and the report need of the test parts; no method's raw readings
    test = {r.name: r for r in dataset.iter_parts(split, "test",
                                                  skip_streams=OPTIONAL_RAW_STREAMS)}
    if not test:
        raise ConfigError(f"split '{split}' has no test recordings")
    for r in test.values():
        if r.gt is None or not np.array_equal(r.gt.t, r.frame_times):
            raise ConfigError("test recording needs ground truth at its camera frames",
                              recording=r.name)
    tasks = [_Task(i, e, split, options.deep) for i, e in enumerate(entries)]

    total = len(tasks) * (1 + len(test))
    steps = dict.fromkeys(range(len(tasks)), 0)  # finished steps (fit + recordings) per method
    results: dict[int, MethodResult] = {}

    def on_event(index: int, what: str, advance: bool = True) -> None:
        if advance:
            steps[index] = min(steps[index] + 1, 1 + len(test))
        progress(sum(steps.values()), total, what)

    def on_done(outcome: _Outcome) -> None:
        i = outcome.index
        results[i] = _score(entries[i], outcome, test, options.scoring)
        steps[i] = 1 + len(test)
        progress(sum(steps.values()), total, f"{entries[i].name}: {results[i].status.value}")

    run_notes: list[str] = []
    progress(0, total, "starting")
    fingerprint = dataset.fingerprint()
    if workers == 1 or len(tasks) == 1:
        for task in tasks:
            on_done(_run_method(dataset, fingerprint, task,
                                functools.partial(on_event, task.index)))
    else:
        with contextlib.ExitStack() as stack:
            data_path = path
            if data_path is None:
                tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fusionlab-")))
                data_path = tmp / "dataset.h5"
                save_dataset(dataset, data_path)
            try:
                _run_parallel(data_path, fingerprint, tasks, min(workers, len(tasks)),
                              on_event, on_done)
            except _PoolStartFailure as e:
                run_notes.append(f"worker processes could not start ({e}; a script that calls "
                                 "compare() with workers > 1 needs `if __name__ == '__main__':`)"
                                 "; ran in this process instead")
                for task in tasks:
                    if task.index not in results:
                        on_done(_run_method(dataset, fingerprint, task,
                                            functools.partial(on_event, task.index)))

    summary = dataset.summary()  # kept from the verifying read when the file was opened
    result = ComparisonResult(
        dataset=_dataset_info(dataset, path, summary),
        protocol=_protocol(dataset, split, test, summary),
        methods=tuple(results[i] for i in range(len(tasks))),
        recordings=test,
        options=options,
        workers=workers,
        wall_time_s=math.nan,
        notes=tuple(run_notes),
        diagnostics=sensor_diagnostics(test.values(), cited=dataset.attrs.get("cited_figures")),
    )
    result = replace(result, bound=_bound(dataset, split, test, result, options, progress,
                                          total))
    result = _with_wall_time(result, time.perf_counter() - t_start)
    if out_dir is not None:
        from .report import write_report

        progress(total, total, "writing the report")
        write_report(result, out_dir)
        result = _with_wall_time(result, time.perf_counter() - t_start)
    return result


def _bound(dataset: Dataset, split: str, test: Mapping[str, Recording],
           result: ComparisonResult, options: CompareOptions, progress: ProgressFn,
           total: int) -> dict[str, Any]:
    """The Cramér-Rao bound on the same test frames (:mod:`evaluation.bound`), its common
    frames those of the methods' common set; a failure of it is reported, never raised."""
    if not options.bound:
        return {"status": "off", "reason": "not computed (compare --no-bound)"}
    from .bound import BOUND_METRICS, CALIBRATED_ON_TRAINING, BoundOptions, comparison_bound
    from .units import common_masks

    # each method's per-frame errors (FrameErrors: the bound's metrics by name), set against
    # the bound on its own frames (bound.methods)
    errors = {m.name: {rec: {k: getattr(sc.errors, k) for k in BOUND_METRICS
                             if getattr(sc.errors, k) is not None}
                       for rec, sc in m.scores.items()}
              for m in result.methods if m.scores}

    def guarded(**kw: Any) -> dict[str, Any]:
        t0 = time.perf_counter()
        try:
            return comparison_bound(dataset, split, test, common_masks(result), errors=errors,
                                    **kw)
        except Exception as e:  # a report detail must not sink the run
            return {"status": "failed", "reason": one_line(e),
                    "time_s": time.perf_counter() - t0}

    progress(total, total, "the Cramér-Rao bound")
    out = guarded()
    last = BoundOptions()
    if options.bound_calibration == "trained":
        progress(total, total, "the Cramér-Rao bound, the array calibrated on the training part")
        out["calibration_trained"] = guarded(options=CALIBRATED_ON_TRAINING)
        last = CALIBRATED_ON_TRAINING
    if options.bound_filtering_stride is not None:
        progress(total, total, "the filtering Cramér-Rao bound (a causal method's)")
        out["filtering"] = guarded(options=replace(
            last, filtering_stride=options.bound_filtering_stride))
    return out


def _with_wall_time(result: ComparisonResult, wall_time_s: float) -> ComparisonResult:
    return replace(result, wall_time_s=float(wall_time_s))
