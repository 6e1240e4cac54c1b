"""``fusionlab faults``: the fault-injection benchmark, thin over :mod:`evaluation.faults`.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast); the command imports the library when it runs.
Bad input raises a :class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line
with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["faults_command", "DEFAULT_OUT"]

DEFAULT_OUT = Path("reports/faults")


def _names(text: str | None, what: str) -> list[str] | None:
    from fusionlab.errors import ConfigError

    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ConfigError(f"--{what} is empty; give names separated by commas")
    return names


def _fmt(x: object, spec: str = ".2f") -> str:
    if not isinstance(x, int | float) or x != x:
        return "-"
    return format(x, spec)


def faults_command(
    preset: Annotated[
        str, typer.Option(help="Simulated preset (generated once and cached): smoke (default, "
                               "fast) or benchmark (the real study).")
    ] = "smoke",
    dataset: Annotated[
        Path | None,
        typer.Option("--dataset", help="A fusionlab HDF5 dataset instead of a preset."),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option("--methods", help="Registry names separated by commas (default: evo-only, "
                                       "magnetic-only, ekf, ukf, graph-batch, graph-isam2)."),
    ] = None,
    faults: Annotated[
        str | None,
        typer.Option("--faults", help="Fault names separated by commas (default: all; "
                                      "`--list` shows them)."),
    ] = None,
    split: Annotated[str, typer.Option(help="Protocol: paper or unseen-stomach.")] = "paper",
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder (results.json, report.md, "
                                               "faults.png). An existing folder must be a "
                                               "previous fault report.")
    ] = DEFAULT_OUT,
    seed: Annotated[int, typer.Option(help="Seed of the preset and of the faults.")] = 0,
    workers: Annotated[
        int | None, typer.Option(help="Worker processes (default: 2, or 1 on one core).")
    ] = None,
    stream_recordings: Annotated[
        int, typer.Option(help="Test parts each streaming fault runs on.")
    ] = 2,
    list_faults: Annotated[
        bool, typer.Option("--list", help="List the faults and exit.")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Fault injection: each sensor fault in the test parts, every method's RMSE against its
    clean run, NaN and exceptions, and the healthy single sensor for comparison."""
    from evaluation import faults as F
    from fusionlab.errors import ConfigError
    from fusionlab.progress import progress_bar

    if list_faults:
        for f in F.FAULTS.values():
            kind = "streaming" if f.streaming else "recording"
            typer.echo(f"{f.name:<22} {f.sensor:<4} {kind:<10} {f.description}")
        return
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if stream_recordings < 1:
        raise ConfigError(f"--stream-recordings must be >= 1, got {stream_recordings}")
    names = _names(methods, "methods")
    if names is not None:
        from fusionlab.registry import resolve

        for n in names:
            resolve(n)  # ConfigError naming the known methods
    fault_list = _names(faults, "faults")
    F.parse_faults(fault_list)  # unknown fault: ConfigError before anything runs
    F.check_fault_target(out)
    if dataset is not None:
        from fusionlab.io import load_dataset

        data = load_dataset(dataset)
        info = {"name": data.name, "fingerprint": data.fingerprint(), "path": str(dataset)}
    else:
        from evaluation.datasets import cached_preset

        with progress_bar(f"dataset {preset}", disable=quiet) as bar:
            cached = cached_preset(preset, seed, progress=bar)
        data = cached.dataset
        info = {"name": data.name, "fingerprint": data.fingerprint(), "preset": preset,
                "path": str(cached.path)}
        typer.echo(f"dataset: {cached.path} ({'generated' if cached.generated else 'cached'}, "
                   f"fingerprint {info['fingerprint']})", err=True)
    with progress_bar("faults", disable=quiet) as bar:
        result = F.run_faults(data, names, fault_list, split, seed=seed, workers=workers,
                              stream_recordings=stream_recordings, progress=bar,
                              dataset_info=info)
    report = F.write_fault_report(result, out)
    shown = list(result.methods)
    typer.echo(f"{'fault':<22}" + "".join(f"{m[:15]:>16}" for m in shown))
    for f in result.faults:
        row = result.cells.get(f.name, {})
        cells = []
        for m in shown:
            c = row.get(m, {})
            if c.get("status") in ("n/a", "unavailable"):
                cells.append(f"{c['status']:>16}")
                continue
            text = _fmt(c.get("translation_ratio")) + "x"
            if c.get("reference_translation_ratio") is not None:
                text += "/" + _fmt(c["reference_translation_ratio"])
            if c.get("n_nan") or c.get("n_exceptions"):
                text += "!"
            if c.get("fused") and c.get("passed") is False:
                text += "*"
            cells.append(f"{text:>16}")
        typer.echo(f"{f.name:<22}" + "".join(cells))
    counts = F.aim_counts(result.to_dict())
    typer.echo(f"translation RMSE ratio fault / clean, then flagged reference / clean (a perfect "
               f"detector); '!' NaN or exception, '*' misses the attainable aim. Of "
               f"{counts['fused_cells']} fused cells, {counts['miss_plain_aim']} miss the plain "
               f"aim (<= {F.RATIO_AIM}x) and {counts['miss_attainable_aim']} the attainable aim "
               f"(<= max({F.RATIO_AIM}x, {F.REFERENCE_SLACK} x reference))")
    typer.echo(f"wrote {report} in {result.wall_time_s:.1f} s")
