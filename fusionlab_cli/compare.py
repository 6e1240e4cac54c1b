"""``fusionlab compare`` and ``fusionlab evaluate``: thin commands over the evaluation library.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast); every command imports what it needs when it runs.
Bad input raises a :class:`~fusionlab.errors.FusionlabError`, which the CLI prints as one line
with exit code 2.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["compare_command", "evaluate_command", "parse_methods", "parse_lengths", "name_width"]

DEFAULT_OUT = Path("reports/benchmark")
QUICK_OUT = Path("reports/smoke")
#: Where ``fusionlab sweep offset`` writes by default: claim C4 reads it when it is there.
DEFAULT_OFFSET_SWEEP = Path("reports/sweeps/offset")


def parse_methods(text: str | None) -> list[str] | None:
    """``"ekf, ukf"`` -> ``["ekf", "ukf"]``, each checked against the registry (None: all)."""
    from fusionlab.errors import ConfigError
    from fusionlab.registry import resolve

    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ConfigError("--methods is empty; give registry names separated by commas")
    for n in names:
        resolve(n)  # ConfigError naming the known methods
    return names


def parse_lengths(text: str | None) -> tuple[float, ...] | None:
    """``"0.01,0.05"`` -> lengths in metres (positive, finite)."""
    import math

    from fusionlab.errors import ConfigError

    if text is None:
        return None
    try:
        out = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ConfigError(f"--lengths must be numbers (m) separated by commas, got {text!r}"
                          ) from None
    if not out or not all(math.isfinite(x) and x > 0 for x in out):
        raise ConfigError(f"--lengths must be positive lengths in metres, got {text!r}")
    return out


def name_width(names: Iterable[str]) -> int:
    """The summary table's method column: 28 characters, wider for a longer name (two spaces
    always part it from the status)."""
    return max([28, *(len(n) + 2 for n in names)])


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "-" if x is None or x != x else format(x, spec)


def compare_command(
    dataset: Annotated[
        Path | None,
        typer.Option("--dataset", help="A fusionlab HDF5 dataset (default: the simulated "
                                       "benchmark, generated once and cached)."),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option("--methods", help="Registry names separated by commas (default: every "
                                       "method, classical ones in both modes, but those "
                                       "run only by name: `fusionlab methods`)."),
    ] = None,
    split: Annotated[str, typer.Option(
        help="Protocol: paper, unseen-stomach or unseen-lab (the simulated preset with its "
             "recordings once more in another lab, cached apart; tested there without "
             "retraining or recalibration).")] = "paper",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Report folder (default reports/benchmark; "
                                         "reports/smoke with --quick)."),
    ] = None,
    deep: Annotated[
        str,
        typer.Option("--deep", help="The deep methods: auto (a shipped or cached checkpoint that "
                                    "fits the data, else train now and cache it), checkpoint "
                                    "(never train: without a fitting checkpoint they are "
                                    "'unavailable'), retrain (always train now)."),
    ] = "auto",
    retrain: Annotated[
        bool, typer.Option(help="Short for --deep retrain.")
    ] = False,
    workers: Annotated[
        int | None, typer.Option(help="Worker processes (default: 2, or 1 on one core).")
    ] = None,
    quick: Annotated[
        bool, typer.Option(help="The small smoke preset instead of the benchmark (seconds).")
    ] = False,
    preset: Annotated[
        str | None, typer.Option(help="The simulated preset: benchmark (default), smoke (as "
                                      "--quick) or realistic.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated dataset.")] = 0,
    takes: Annotated[int, typer.Option(
        help="The simulated preset at TAKES x its frames: every (stomach, camera) pair recorded "
             "TAKES times in the same lab (cached apart).")] = 1,
    offset_sweep: Annotated[
        Path | None,
        typer.Option(help="Results of `fusionlab sweep offset` for claim C4 (default: "
                          "reports/sweeps/offset when it exists, for the default benchmark "
                          "only)."),
    ] = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="Refresh an existing report given by --out: only the files "
                                     "fusionlab wrote there are replaced, any other file stays. "
                                     "Without --out the default folder (reports/benchmark, "
                                     "reports/smoke) is refreshed without it; a folder that is "
                                     "not a fusionlab report is always refused."),
    ] = False,
    bound: Annotated[bool, typer.Option(
        help="The Cramér-Rao bound of each test part (raw Hall readings and EVO at the "
             "simulator's truth) beside the methods; simulated data only, a few seconds "
             "for the benchmark.")] = True,
    bound_calibration: Annotated[str, typer.Option(
        "--bound-calibration",
        help="known: the bound with the calibration known (the default); trained: also the "
             "bound of the protocol the tight fusers face, the array calibration unknown and "
             "calibrated on the training part (its Fisher information at the true poses) and "
             "the coil residual unknown per sample (results.json bound.calibration_trained; "
             "about 6x the known bound's CPU time).")] = "known",
    bound_filtering: Annotated[int | None, typer.Option(
        "--bound-filtering", metavar="STRIDE",
        help="Also the filtering bound, the limit of a causal method (each frame given the "
             "measurements up to it), at every STRIDE-th frame, with the calibration of "
             "--bound-calibration (results.json bound.filtering; about frames / (2 STRIDE) "
             "times that bound's cost).")] = None,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Fit and run every method on a split, score them, write the report (Markdown, JSON, PNG)."""
    from evaluation.datasets import cached_preset
    from evaluation.harness import CompareOptions, DeepPolicy, compare
    from evaluation.report import LEGACY_FORMATS, write_report
    from evaluation.results import BOUND_CALIBRATIONS
    from fusionlab.errors import ConfigError
    from fusionlab.io.atomic import check_publish_target
    from fusionlab.progress import progress_bar

    names = parse_methods(methods)
    try:
        policy = DeepPolicy(deep)
    except ValueError:
        raise ConfigError(f"--deep must be auto, checkpoint or retrain, got {deep!r}") from None
    if retrain and policy is DeepPolicy.CHECKPOINT:
        raise ConfigError("--retrain and --deep checkpoint exclude each other")
    if bound_calibration not in BOUND_CALIBRATIONS:  # before the run, not after it
        raise ConfigError(f"--bound-calibration must be {' or '.join(BOUND_CALIBRATIONS)}, "
                          f"got {bound_calibration!r}")
    if bound_filtering is not None and bound_filtering < 1:
        raise ConfigError(f"--bound-filtering must be >= 1, got {bound_filtering}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    if takes < 1:
        raise ConfigError(f"--takes must be >= 1, got {takes}")
    if dataset is not None and quick:
        raise ConfigError("--quick and --dataset exclude each other")
    if preset is not None and (quick or dataset is not None):
        raise ConfigError("--preset excludes --quick and --dataset")
    if preset is not None:
        from fusionlab.sim import PRESETS

        if preset not in PRESETS:
            raise ConfigError(f"unknown preset '{preset}'; known: {', '.join(PRESETS)}")
    if dataset is not None and takes != 1:
        raise ConfigError("--takes scales the simulated preset; it cannot be used with --dataset")
    default_out = QUICK_OUT if quick else DEFAULT_OUT
    if preset is not None and preset != "benchmark":
        default_out = Path("reports") / preset
    if split == "unseen-lab" and dataset is None:  # never the preset's own report folder
        default_out = default_out.with_name(default_out.name + "-unseen-lab")
    out_dir = out if out is not None else default_out
    # the default folder is the tool's own reference report: refreshed without --force
    force = force or out is None
    # refuse a bad --out before minutes of work, not after (write_report checks again)
    check_publish_target(out_dir, kind="comparison", force=force, legacy_formats=LEGACY_FORMATS,
                         protect=[dataset] if dataset is not None else [])
    if dataset is None:
        preset = preset or ("smoke" if quick else "benchmark")
        unseen_lab = split == "unseen-lab"
        with progress_bar(f"dataset {preset}", disable=quiet) as bar:
            cached = cached_preset(preset, seed, progress=bar, takes=takes,
                                   unseen_lab=unseen_lab)
        data: Path = cached.path
        typer.echo(f"dataset: {cached.path} ({'generated' if cached.generated else 'cached'}, "
                   f"fingerprint {cached.dataset.fingerprint()})", err=True)
    else:
        data = dataset
    sweep = None
    sweep_path = offset_sweep
    # the committed sweep was run on the default benchmark (seed 0, one take): it decides C4 for
    # that dataset only; another dataset's C4 needs its own sweep (--offset-sweep)
    default_data = (dataset is None and not quick and preset in (None, "benchmark") and seed == 0
                    and takes == 1 and split != "unseen-lab")
    if sweep_path is None and default_data and (DEFAULT_OFFSET_SWEEP / "results.json").exists():
        sweep_path = DEFAULT_OFFSET_SWEEP
    if sweep_path is not None:
        from evaluation.sweeps import read_offset_sweep

        sweep = read_offset_sweep(sweep_path)
    options = CompareOptions(deep=DeepPolicy.RETRAIN if retrain else policy, bound=bound,
                             bound_calibration=bound_calibration,
                             bound_filtering_stride=bound_filtering)
    with progress_bar("compare", disable=quiet) as bar:
        result = compare(data, names, split, workers=workers, progress=bar, options=options)
        bar(1, 1, "writing the report")
        write_report(result, out_dir, offset_sweep=sweep, force=force)
    w = name_width(m.name for m in result.methods)
    header = (f"{'method':<{w}}{'status':<13}{'T mm':>9}{'R deg':>9}{'D deg':>9}{'cover':>8}"
              f"{'frames/s':>11}")
    typer.echo(header)
    for m in result.methods:
        p = m.pooled
        if p is None:
            typer.echo(f"{m.name:<{w}}{m.status.value:<13}  {m.error or ''}")
            continue
        typer.echo(f"{m.name:<{w}}{m.status.value:<13}{_fmt(p.translation_mm.rmse):>9}"
                   f"{_fmt(p.rotation_deg.rmse if p.rotation_deg else None):>9}"
                   f"{_fmt(p.direction_deg.rmse):>9}{_fmt(100 * p.coverage, '.1f'):>7}%"
                   f"{_fmt(p.frames_per_s, '.0f'):>11}")
    b = result.bound or {}
    for label, bb in (("bound (CRB, all test frames)", b),
                      ("  calibrated on the training part", b.get("calibration_trained")),
                      ("  causal (filtering), its frames", b.get("filtering"))):
        if not bb:
            continue
        if bb.get("status") == "ok":
            fused = bb["all"]["fused"]
            typer.echo(f"{label:<{w + 13}}"
                       + "".join(f"{_fmt((fused.get(k) or {}).get('value')):>9}"
                                 for k in ("translation_mm", "rotation_deg", "direction_deg"))
                       + f"   ({bb['time_s']:.1f} s)")
        else:
            typer.echo(f"{label.strip()}: {bb.get('status')}: {bb.get('reason')}")
    with open(out_dir / "results.json", encoding="utf-8") as f:
        claims = json.load(f)["claims"]
    for c in claims:
        typer.echo(f"{c['id']}: {c['verdict']:<14} {c['claim']}")
    if sweep_path is not None:
        typer.echo(f"claim C4 used the offset sweep in {sweep_path}")
    typer.echo(f"wrote {out_dir / 'report.md'} in {result.wall_time_s:.1f} s")


def evaluate_command(
    estimate: Annotated[Path, typer.Argument(help="Estimated trajectory (TUM).")],
    ground_truth: Annotated[Path, typer.Argument(help="Ground-truth trajectory (TUM).")],
    max_diff: Annotated[
        float, typer.Option("--max-diff", help="Largest timestamp difference (s) of a pair.")
    ] = 0.01,
    lengths: Annotated[
        str | None,
        typer.Option(help="Sub-trajectory lengths (m) for error against length, e.g. "
                          "0.01,0.05,0.1."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Translational, rotational and direction errors of any TUM estimate against ground truth."""
    import math

    from evaluation.tum_eval import evaluate_tum_pair
    from fusionlab.errors import ConfigError

    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise ConfigError(f"--max-diff must be a finite number >= 0, got {max_diff}")
    result = evaluate_tum_pair(estimate, ground_truth, max_diff_s=max_diff,
                               lengths_m=parse_lengths(lengths))
    if as_json:
        typer.echo(json.dumps(result.to_dict(), indent=2, allow_nan=False))
    else:
        typer.echo(result.to_text())
