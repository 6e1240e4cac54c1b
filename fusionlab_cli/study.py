"""``fusionlab study``: the multi-seed study, thin over :mod:`evaluation.study`.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast); the command imports the library when it runs.
Bad input raises a :class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line
with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .engine import Address, backend_option, check_engine_options

__all__ = ["study_command", "DEFAULT_OUT", "DEFAULT_METHODS"]

DEFAULT_OUT = Path("reports/study")
#: What the study compares by default: the sensors, every classical fuser (calibrated), the
#: deep methods (trained per dataset seed unless a checkpoint fits).
DEFAULT_METHODS = ("evo-only", "magnetic-only", "ekf", "ukf", "graph-batch", "graph-isam2",
                   "endo-vmfusenet", "endo-vmfusenet-anchored")


def study_command(
    seeds: Annotated[
        str, typer.Option(help="Dataset seeds: 'final' (1000-1004: no design choice has "
                               "looked at them), 'development' (0-4), or integers separated "
                               "by commas, a-b for a range.")
    ] = "development",
    preset: Annotated[str, typer.Option(help="Simulated preset of every cell.")] = "benchmark",
    splits: Annotated[
        str, typer.Option(help="Protocols separated by commas (paper, unseen-stomach).")
    ] = "paper",
    methods: Annotated[
        str | None,
        typer.Option(help="Registry names separated by commas (default: the sensors, the "
                          "calibrated classical fusers and both deep methods).")
    ] = None,
    deep: Annotated[
        str, typer.Option(help="The deep methods in each cell: auto, checkpoint or retrain "
                               "(as in compare).")
    ] = "auto",
    train_seeds: Annotated[
        str, typer.Option(help="Training seeds of the deep methods on the FIRST dataset seed "
                               "(comma-separated; seed 0 is the main grid's, the others add "
                               "deep-only cells to the training-seed table).")
    ] = "0",
    train_seed_methods: Annotated[
        str | None, typer.Option(help="The deep methods --train-seeds retrains (default: every "
                                      "deep method in --methods).")
    ] = None,
    backend: backend_option("cell", "ray when Ray is installed, else serial") = None,
    address: Address = None,
    workers: Annotated[
        int | None, typer.Option(help="Cells at once on the local Ray (default: the cores).")
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder (results.json, report.md, "
                                               "study.png).")
    ] = DEFAULT_OUT,
    cells_dir: Annotated[
        Path | None, typer.Option(help="Where finished cells are kept, so that the same command "
                                       "run again resumes (default: <cache>/study-cells).")
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Refresh an existing study report there (only its own files).")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Multi-seed study: every method on several dataset seeds; pooled RMSE with 95 % intervals,
    paired tests over recordings x seeds, and the claims decided on them."""
    from evaluation import study as S
    from evaluation.results import DeepPolicy
    from fusionlab.errors import ConfigError
    from fusionlab.progress import progress_bar
    from fusionlab.sim import PRESETS

    from .compare import parse_methods

    seed_list = S.parse_seeds(seeds)
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}'; known: {', '.join(PRESETS)}")
    split_list = [s.strip() for s in splits.split(",") if s.strip()]
    if not split_list:
        raise ConfigError("--splits is empty; give protocol names separated by commas")
    for s in split_list:
        if s not in ("paper", "unseen-stomach"):
            raise ConfigError(f"unknown split '{s}'; known: paper, unseen-stomach")
    names = parse_methods(methods) or list(DEFAULT_METHODS)
    try:
        policy = DeepPolicy(deep)
    except ValueError:
        raise ConfigError(f"--deep must be one of {', '.join(p.value for p in DeepPolicy)}, "
                          f"got '{deep}'") from None
    check_engine_options(backend, address, workers)
    from evaluation.engine import resolve_backend

    backend, fallback = resolve_backend(backend, address)
    if fallback:
        typer.echo(f"note: {fallback}", err=True)
    S.check_study_target(out, force=force)
    extra = [t for t in S.parse_seeds(train_seeds) if t != 0]
    cells = [S.StudyCell(preset, sd, sp, tuple(names), policy.value)
             for sd in seed_list for sp in split_list]
    if extra:
        from fusionlab.registry import group_of

        deep_names = tuple(n for n in (parse_methods(train_seed_methods) or names)
                           if group_of(n) == "deep")
        if not deep_names:
            raise ConfigError("--train-seeds needs a deep method (--methods, "
                              "--train-seed-methods)")
        # the long cells first: they train, and Ray starts them before the quick ones
        cells = [S.StudyCell(preset, seed_list[0], sp, deep_names, policy.value, t)
                 for sp in split_list for t in extra] + cells
    from fusionlab.paths import cache_dir

    store = S.CellStore(cells_dir if cells_dir is not None else cache_dir() / "study-cells")
    with progress_bar("study", disable=quiet) as bar:
        result = S.run_study(cells, backend=backend, address=address, workers=workers,
                             progress=bar, store=store)
    report = S.write_study_report(result, out, force=force,
                                  command="fusionlab study " + " ".join(_argv()))
    for name, m in result.methods.items():
        t = m["common"]["translation_mm"]
        if t:
            typer.echo(f"{name:<26} T {t['value']:.3g} mm [{t['low']:.3g}, {t['high']:.3g}]")
    for c in result.claims:
        typer.echo(f"{c.id}: {c.verdict.value}")
    typer.echo(f"wrote {report} in {result.wall_time_s:.0f} s")


def _argv() -> list[str]:
    import sys

    args = sys.argv[1:]
    return args[1:] if args and args[0] == "study" else args
