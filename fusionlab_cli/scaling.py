"""``fusionlab scaling``: learning curves, thin over :mod:`evaluation.scaling`.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast). Bad input raises a
:class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .engine import Address, backend_option, check_engine_options

__all__ = ["scaling_command", "DEFAULT_OUT"]

DEFAULT_OUT = Path("reports/scaling")


def scaling_command(
    sizes: Annotated[
        str, typer.Option(help="Training sizes, multiples of the paper split's training part "
                               "(below 1: 1/k of its recordings; above: whole takes).")
    ] = "0.25,1,4,16",
    preset: Annotated[str, typer.Option(help="Simulated preset (one lab).")] = "benchmark",
    seed: Annotated[int, typer.Option(help="Dataset seed (a development seed).")] = 0,
    deep_methods: Annotated[
        str, typer.Option(help="Deep methods, comma-separated.")
    ] = "endo-vmfusenet,endo-vmfusenet-anchored",
    classical: Annotated[
        str, typer.Option(help="Calibrated classical fusers drawn beside them, comma-separated "
                               "(fitted on the same training parts).")
    ] = "ekf,graph-batch",
    train_seeds: Annotated[
        str, typer.Option(help="Training seeds of the deep methods at the small sizes "
                               "(comma-separated; 0 is every size's).")
    ] = "0,1,2",
    seeded_up_to: Annotated[
        float, typer.Option(help="Sizes up to this one get every training seed; larger ones "
                                 "seed 0.")
    ] = 1.0,
    epochs: Annotated[
        int, typer.Option(help="The deep methods' epoch budget at 1x; size f gets "
                               "max(10, ceil(epochs / f)) (a budget in samples seen).")
    ] = 80,
    backend: backend_option("cell", "ray when Ray is installed, else serial") = None,
    address: Address = None,
    workers: Annotated[
        int | None, typer.Option(help="Cells at once on the local Ray (default: the cores).")
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder (results.json, report.md, "
                                               "learning_curves.png).")
    ] = DEFAULT_OUT,
    cells_dir: Annotated[
        Path | None, typer.Option(help="Where finished cells are kept, so that the same command "
                                       "run again resumes (default: <cache>/scaling-cells).")
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Refresh an existing scaling report there (only its own "
                                "files).")
    ] = False,
    report_only: Annotated[
        bool, typer.Option(help="Run nothing: write the report of the cells already finished "
                                "(a run still going, or stopped), naming the missing ones.")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Learning curves: the deep methods (and calibrated classical fusers) trained on growing
    training data of one lab, scored on one fixed test set, with 95 % intervals; the size at
    which a deep method comes within 1.2x of the best classical fuser, or its asymptote."""
    from evaluation import scaling as SC
    from evaluation.datasets import parse_sizes
    from evaluation.engine import resolve_backend
    from evaluation.study import CellStore, parse_seeds
    from fusionlab.errors import ConfigError
    from fusionlab.paths import cache_dir
    from fusionlab.progress import progress_bar
    from fusionlab.registry import group_of
    from fusionlab.sim import PRESETS

    from .compare import parse_methods

    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}'; known: {', '.join(PRESETS)}")
    deep_names = tuple(parse_methods(deep_methods) or ())
    classical_names = tuple(parse_methods(classical) or ())
    for n in deep_names:
        if group_of(n) != "deep":
            raise ConfigError(f"--deep-methods: '{n}' is not a deep method")
    for n in classical_names:
        if group_of(n) == "deep":
            raise ConfigError(f"--classical: '{n}' is a deep method (--deep-methods)")
    if epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {epochs}")
    plan = SC.ScalingPlan(preset=preset, seed=seed, sizes=parse_sizes(sizes),
                          deep_methods=deep_names, classical_methods=classical_names,
                          train_seeds=parse_seeds(train_seeds), seeded_up_to=seeded_up_to,
                          epochs=epochs)
    check_engine_options(backend, address, workers)
    chosen, note = resolve_backend(backend, address)
    if note:
        typer.echo(f"note: {note}", err=True)
    SC.check_scaling_target(out, force=force)
    store = CellStore(cells_dir if cells_dir is not None else cache_dir() / "scaling-cells")
    with progress_bar("scaling", disable=quiet) as bar:
        d = SC.run_scaling(plan, backend=chosen, address=address, workers=workers,
                           progress=bar, store=store, stored_only=report_only)
    report = SC.write_scaling_report(d, out, force=force,
                                     command="fusionlab scaling " + " ".join(_argv()))
    for row in d["sizes"]:
        for name, m in row["methods"].items():
            t = m.get("translation_mm")
            if t:
                typer.echo(f"{row['size']:>5g}x {name:<26} T {t['value']:.3g} mm "
                           f"[{t['low']:.3g}, {t['high']:.3g}]")
    typer.echo(f"wrote {report} in {d['wall_time_s']:.0f} s")


def _argv() -> list[str]:
    import sys

    args = sys.argv[1:]
    return args[1:] if args and args[0] == "scaling" else args
