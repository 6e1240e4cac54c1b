"""``fusionlab regime``: the regime map, thin over :mod:`evaluation.sweeps.regime`.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast). Bad input raises a
:class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .engine import Address, backend_option, check_engine_options

__all__ = ["regime_command", "DEFAULT_OUT"]

DEFAULT_OUT = Path("reports/regime")
_KINDS = "evo-drift, evo-losses, tails, mag-axis, offset, noise or calibration"


def regime_command(
    x: Annotated[str, typer.Option("--x", help=f"The factor along x: {_KINDS}.")],
    y: Annotated[str, typer.Option("--y", help="The factor along y (another one).")],
    x_values: Annotated[
        str | None, typer.Option(help="Values of x separated by commas, in the factor's unit "
                                      "as fusionlab sweep takes them (default: its sweep's).")
    ] = None,
    y_values: Annotated[
        str | None, typer.Option(help="Values of y separated by commas (default: its sweep's).")
    ] = None,
    methods: Annotated[
        str | None, typer.Option(help="Registry names separated by commas (default: evo-only, "
                                      "magnetic-only, ekf, graph-batch, "
                                      "endo-vmfusenet-anchored).")
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Data per cell: a simulator preset (benchmark, realistic, "
                               "smoke) or a sweep preset (sweep-small, sweep-tiny).")
    ] = "benchmark",
    seed: Annotated[int, typer.Option(help="Seed of the lab set-up and the recordings.")] = 0,
    deep_training: Annotated[
        str, typer.Option(help="per-value: every deep method retrained on each cell's "
                               "training part within --deep-budget; pretrained: the "
                               "benchmark's network applied unchanged (cheap, never retrained).")
    ] = "per-value",
    deep_budget: Annotated[
        float | None, typer.Option(help="Training-time cap per cell of each deep method, in s "
                                        "(default 60 per value; pretrained: 300, only if no "
                                        "shipped checkpoint fits).")
    ] = None,
    deep_epochs: Annotated[
        int | None, typer.Option(help="Epoch cap of each deep training (early stopping still "
                                      "applies); alone it replaces the time cap, so that a "
                                      "cell's network does not depend on the machine's load.")
    ] = None,
    noise_target: Annotated[
        str, typer.Option(help="A noise factor scales both sensors, hall or evo.")
    ] = "both",
    backend: backend_option("cell", "ray when Ray is installed, else serial") = None,
    address: Address = None,
    workers: Annotated[
        int | None, typer.Option(help="Cells at once on the local Ray (default: the cores); "
                                      "with --backend serial, compare's worker processes "
                                      "inside each cell (default: 2, or 1 on one core).")
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder (results.json, report.md, "
                                               "regime.png).")
    ] = DEFAULT_OUT,
    cells_dir: Annotated[
        Path | None, typer.Option(help="Where finished cells are kept, so that the same command "
                                       "run again resumes (default: <cache>/regime-cells).")
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Refresh an existing regime report there (only its own "
                                "files).")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Regime map: two factors varied together; in each cell the methods' RMSE with 95 %
    intervals, the winner in translation and rotation and its paired margin, as a figure."""
    from evaluation.engine import resolve_backend
    from evaluation.study import CellStore
    from evaluation.sweeps import DEFAULT_REGIME_METHODS, RegimePlan, run_regime
    from evaluation.sweeps.regime import WINNER_METRICS, check_regime_target, write_regime_report
    from fusionlab.paths import cache_dir
    from fusionlab.progress import progress_bar

    from .compare import parse_methods
    from .sweep import parse_values

    names = parse_methods(methods)
    plan = RegimePlan(x, tuple(parse_values(x_values, x) or ()) or None,  # type: ignore[arg-type]
                      y, tuple(parse_values(y_values, y) or ()) or None,  # type: ignore[arg-type]
                      tuple(names) if names else DEFAULT_REGIME_METHODS, preset, seed,
                      deep_training, deep_budget, noise_target, deep_epochs).checked()
    check_engine_options(backend, address, workers)
    chosen, note = resolve_backend(backend, address)
    if note:
        typer.echo(f"note: {note}", err=True)
    check_regime_target(out, force=force)
    store = CellStore(cells_dir if cells_dir is not None else cache_dir() / "regime-cells")
    with progress_bar("regime", disable=quiet) as bar:
        d = run_regime(plan, backend=chosen, address=address, workers=workers, progress=bar,
                       store=store)
    report = write_regime_report(d, out, force=force,
                                 command=_command(plan, chosen, workers, out))
    for c in d["cells"]:
        for metric, (what, unit) in WINNER_METRICS.items():
            dec = c["decisions"].get(metric)
            if dec is None:
                continue
            m = dec["margin"]
            margin = "" if m is None else (f" x{m['ratio']['value']:.2f} over "
                                           f"{dec['runner_up']}"
                                           + ("" if dec["significant"] else " (tie)"))
            typer.echo(f"{c['label']}: {what} "
                       f"{dec['winner']} {dec['winner_rmse']:.3g} {unit}{margin}")
    for n in d["run"]["notes"]:
        typer.echo(f"note: {n}")
    typer.echo(f"wrote {report} in {d['run']['wall_time_s']:.0f} s")


def _command(plan, backend: str, workers: int | None, out: Path) -> str:  # noqa: ANN001
    """The command that reproduces the map, every choice spelled out (defaults resolved)."""
    from evaluation.sweeps import FACTORS, SweepKind

    def shown(kind: str, values: tuple[float, ...]) -> str:
        f = FACTORS[SweepKind(kind)]
        return ",".join(f"{f.display(v):g}" for v in values)

    parts = ["fusionlab regime", f"--x {plan.x}", f"--y {plan.y}",
             f"--x-values {shown(plan.x, plan.x_values)}",
             f"--y-values {shown(plan.y, plan.y_values)}", f"--methods {','.join(plan.methods)}",
             f"--preset {plan.preset}", f"--seed {plan.seed}",
             f"--deep-training {plan.deep_training}", f"--deep-budget {plan.deep_budget_s:g}"]
    if plan.noise_target != "both":
        parts.append(f"--noise-target {plan.noise_target}")
    parts.append(f"--backend {backend}")
    if workers is not None:
        parts.append(f"--workers {workers}")
    parts.append(f"--out {out}")
    return " ".join(parts)
