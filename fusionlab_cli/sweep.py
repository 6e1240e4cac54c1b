"""``fusionlab sweep offset|calibration|noise|evo-losses|evo-drift|tails|mag-axis``: thin over
:func:`evaluation.sweeps.run_sweep`.

Only typer and the standard library are imported at module level (``fusionlab --help`` stays
fast); the command imports the library when it runs. Bad input raises a
:class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .engine import Address, backend_option, check_engine_options

__all__ = ["sweep_command", "parse_values", "DEFAULT_OUT_ROOT"]

DEFAULT_OUT_ROOT = Path("reports/sweeps")


def parse_values(text: str | None, kind: str) -> list[float] | None:
    """``"0,50,100"`` in the kind's display unit (ms, deg/mm, factor) -> library units."""
    from evaluation.sweeps import FACTORS, SweepKind
    from fusionlab.errors import ConfigError

    if kind not in {k.value for k in SweepKind}:
        raise ConfigError(f"unknown sweep kind {kind!r}; known: "
                          f"{', '.join(k.value for k in SweepKind)}")
    if text is None:
        return None
    spec = FACTORS[SweepKind(kind)]
    try:
        shown = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--values must be numbers ({spec.display_unit}) separated by commas, "
                          f"got {text!r}") from None
    if not shown:
        raise ConfigError(f"--values is empty; give numbers in {spec.display_unit}")
    return [v / spec.display_scale for v in shown]


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def sweep_command(
    kind: Annotated[str, typer.Argument(
        help="What to vary: offset, calibration, noise, or (on --preset realistic) evo-losses, "
             "evo-drift, tails, mag-axis.")],
    values: Annotated[
        str | None,
        typer.Option("--values", help="Values separated by commas: offset in ms (default "
                                      "0,50,100,150,200), calibration misalignment in deg and "
                                      "mm at once (0,2.5,5,7.5,10), noise as a factor "
                                      "(0.5,1,2,3,4), evo-losses (0.25,0.5,1,2,4), evo-drift "
                                      "(0.5,1,2,3,4) and mag-axis (0,0.5,1,1.5,2) as factors, "
                                      "tails in degrees of freedom (0: Gaussian; 0,3,5,10,30)."),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option("--methods", help="Registry names separated by commas (default: evo-only, "
                                       "magnetic-only, ekf, graph-batch in both modes, "
                                       "endo-vmfusenet, and for offset and noise "
                                       "endo-vmfusenet-anchored)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output folder (default reports/sweeps/<kind>)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the lab set-up and the recordings.")] = 0,
    backend: backend_option("swept value", "ray when Ray is installed, else serial (with a "
                                           "note)") = None,
    address: Address = None,
    workers: Annotated[
        int | None, typer.Option(help="Values at once on the local Ray (default: the cores); "
                                      "with --backend serial, compare's worker processes "
                                      "(default: 2, or 1 on one core).")
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Data per value: sweep-small (default), sweep-tiny, smoke or "
                               "benchmark.")
    ] = "sweep-small",
    noise_target: Annotated[
        str, typer.Option(help="Noise sweep: scale both sensors, hall or evo.")
    ] = "both",
    deep_training: Annotated[
        str | None,
        typer.Option(help="Deep method: 'benchmark' (the benchmark's network, evaluated at "
                          "every value; default for offset and noise), 'once' (trained on this "
                          "sweep's nominal data) or 'per-value' (retrained at every value: the "
                          "calibration sweep's only mode, the realism factors' default)."),
    ] = None,
    deep_budget: Annotated[
        float | None,
        typer.Option(help="Training-time cap of the deep method in s (default 300 benchmark, "
                          "120 once, 60 per value)."),
    ] = None,
    deep_epochs: Annotated[
        int | None,
        typer.Option(help="Epoch cap of each deep training (early stopping still applies); "
                          "alone it replaces the time cap, so that a value's network does not "
                          "depend on the machine's load."),
    ] = None,
    deep_checkpoint: Annotated[
        Path | None,
        typer.Option(help="Evaluate this Endo-VMFuseNet checkpoint at every value (trained in "
                          "the same lab, i.e. with the same seed)."),
    ] = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="Refresh an existing sweep report given by --out: only the "
                                     "files fusionlab wrote there are replaced, any other file "
                                     "stays. Without --out the default folder "
                                     "reports/sweeps/<kind> is refreshed without it; a folder "
                                     "that is not a fusionlab sweep report is always refused."),
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Re-simulate with one factor varied, run the methods, plot RMSE against it, save JSON."""
    from evaluation.report import LEGACY_FORMATS
    from evaluation.sweeps import (
        FACTORS,
        SweepOptions,
        check_values,
        resolve_preset,
        run_sweep,
        write_sweep,
    )
    from fusionlab.io.atomic import check_publish_target
    from fusionlab.progress import progress_bar
    from fusionlab_cli.compare import parse_methods

    check_engine_options(backend, address, workers)
    vals = check_values(kind, parse_values(values, kind))
    names = parse_methods(methods)
    resolve_preset(preset)
    options = SweepOptions(noise_target=noise_target, deep_training=deep_training,
                           deep_budget_s=deep_budget, deep_epochs=deep_epochs,
                           deep_checkpoint=deep_checkpoint)
    out_dir = out if out is not None else DEFAULT_OUT_ROOT / kind
    # the default folder is the tool's own reference report: refreshed without --force
    force = force or out is None
    protect = [deep_checkpoint] if deep_checkpoint is not None else []
    # refuse before the (long) run rather than after it; write_sweep checks again
    check_publish_target(out_dir, kind="sweep", force=force, legacy_formats=LEGACY_FORMATS,
                         protect=protect)
    with progress_bar(f"sweep {kind}", disable=quiet) as bar:
        result = run_sweep(kind, vals, names, preset=preset, seed=seed, out_dir=None,
                           backend=backend, address=address, workers=workers, progress=bar,
                           options=options)
        result = write_sweep(result, out_dir, force=force, protect=protect)
    spec = FACTORS[result.kind]
    shown = [f"{spec.display(v):g}" for v in result.values]
    width = max([len(m) for m in result.methods] + [6]) + 2
    for metric, title in (("translation_mm", "T RMSE mm"), ("rotation_deg", "R RMSE deg"),
                          ("direction_deg", "D RMSE deg")):
        typer.echo(f"{title} at {spec.label} ({spec.display_unit}):")
        typer.echo(f"{'method':<{width}}" + "".join(f"{s:>9}" for s in shown))
        for m, row in result.series(metric).items():
            typer.echo(f"{m:<{width}}" + "".join(f"{_fmt(v):>9}" for v in row))
    for m, st in result.statuses().items():
        bad = [f"{shown[i]}: {s}" for i, s in enumerate(st) if s != "ok"]
        if bad:
            err = next((e for e in result.errors()[m] if e), "")
            typer.echo(f"{m}: {', '.join(bad)}" + (f" ({err})" if err else ""))
    for cid, verdicts in result.claims_by_value().items():
        typer.echo(f"{cid} by value: " + ", ".join(f"{s} {v}" for s, v in
                                                   zip(shown, verdicts, strict=True)))
    c4 = result.c4()
    if c4 is not None:
        typer.echo(f"C4 by this sweep: {c4.verdict.value}")
        for c in c4.checks:
            typer.echo(f"  {c.what}: {c.numbers}")
        for n in c4.notes:
            typer.echo(f"  {n}")
    for n in result.notes:
        typer.echo(f"note: {n}")
    typer.echo(f"wrote {result.files.get('json')} and {result.files.get('figure')} in "
               f"{result.wall_time_s:.0f} s")
