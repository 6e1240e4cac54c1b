"""The ``fusionlab`` command line: thin over library functions.

Every command parses its options, calls one library function, prints and saves. Heavy modules
(torch, gtsam, filterpy, matplotlib, the simulator) are imported inside the command that needs
them, so ``fusionlab --help`` starts fast. A :class:`FusionlabError` becomes one line on stderr
and exit code 2 (never a traceback for bad input).
"""

from __future__ import annotations

import json
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from fusionlab.errors import FusionlabError, FusionlabWarning

__all__ = ["app", "main"]

app = typer.Typer(
    name="fusionlab",
    help="Deep vs classical visual-magnetic fusion for capsule robots (Endo-VMFuseNet, tested).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output HDF5 file.")],
    preset: Annotated[str, typer.Option(help="Preset: benchmark, smoke or realistic.")
                      ] = "benchmark",
    seed: Annotated[int, typer.Option(help="Seed of every random draw.")] = 0,
    trajectory: Annotated[
        Path | None,
        typer.Option(help="Simulate sensors along this ground truth (TUM, or EndoSLAM-style "
                          "CSV; the format is read from the content)."),
    ] = None,
    format: Annotated[
        str, typer.Option("--format", help="Format of --trajectory: auto, tum or csv.")
    ] = "auto",
    unit: Annotated[
        str | None, typer.Option(help="Position unit of --trajectory: m, cm or mm (default: m "
                                      "for TUM, mm for CSV).")
    ] = None,
    time_unit: Annotated[
        str | None, typer.Option(help="Timestamp unit of --trajectory: s, ms, us or ns "
                                      "(default s, checked for plausibility).")
    ] = None,
    axes: Annotated[
        str | None, typer.Option(help="Axes of --trajectory: unity (left-handed, y up) or three "
                                      "signed axes of the file that become x, y, z (x,z,y).")
    ] = None,
    delimiter: Annotated[
        str | None, typer.Option(help="CSV delimiter (default: found from the header).")
    ] = None,
    duplicates: Annotated[
        str, typer.Option(help="Duplicated timestamps: first (keep the first pose, warn) or "
                               "error.")
    ] = "first",
    scale: Annotated[
        str, typer.Option(help="Scale the trajectory's shape by this factor, or 'fit' (the "
                               "largest factor up to 1 that fits the array's workspace).")
    ] = "1",
    camera: Annotated[int, typer.Option(help="Camera profile (0-3) for --trajectory.")] = 0,
    stomach: Annotated[int, typer.Option(help="Stomach (0-4) for --trajectory.")] = 0,
    takes: Annotated[int, typer.Option(
        help="Record every (stomach, camera) pair this many times in the same lab: the preset "
             "at TAKES x its frames.")] = 1,
    unseen_lab: Annotated[bool, typer.Option(
        help="Also the preset's recordings in another lab, and the unseen-lab split that tests "
             "on them.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Simulate a dataset (EVO + magnetic streams with ground truth) and write it as HDF5."""
    from fusionlab.errors import ConfigError
    from fusionlab.io import save_dataset
    from fusionlab.progress import progress_bar
    from fusionlab.sim import simulate_from_trajectory, simulate_preset

    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    if takes < 1:
        raise ConfigError(f"--takes must be >= 1, got {takes}")
    if takes != 1 and trajectory is not None:
        raise ConfigError("--takes scales a preset; it cannot be used with --trajectory")
    if unseen_lab and trajectory is not None:
        raise ConfigError("--unseen-lab is a preset's split; it cannot be used with --trajectory")
    if trajectory is None:
        given = [f"--{n.replace('_', '-')}" for n, v in (
            ("format", format != "auto"), ("unit", unit is not None),
            ("time_unit", time_unit is not None), ("axes", axes is not None),
            ("delimiter", delimiter is not None), ("duplicates", duplicates != "first"),
            ("scale", scale != "1")) if v]
        if given:
            raise ConfigError(f"{', '.join(given)} apply to --trajectory, which is not given")
    with progress_bar("simulate", disable=quiet) as bar:
        if trajectory is not None:
            dataset = simulate_from_trajectory(
                trajectory, seed=seed, unit=unit, camera=camera, stomach=stomach, progress=bar,
                format=format, time_unit=time_unit, axes=axes, delimiter=delimiter,
                duplicates=duplicates, scale=scale)
        else:
            dataset = simulate_preset(preset, seed=seed, progress=bar, takes=takes,
                                      unseen_lab=unseen_lab)
    save_dataset(dataset, out)
    s = dataset.summary()
    typer.echo(f"wrote {out}: {len(s['recordings'])} recordings, {s['frames']} camera frames, "
               f"fingerprint {s['fingerprint']}")


@app.command()
def info(
    path: Annotated[Path, typer.Argument(help="A fusionlab HDF5 dataset.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Summarize a dataset: recordings, rates, frames, split sizes."""
    from fusionlab.io import load_dataset

    s = load_dataset(path).summary()
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    typer.echo(f"dataset {s['name']}  fingerprint {s['fingerprint']}  "
               f"{len(s['recordings'])} recordings  {s['frames']} camera frames")
    cw = max([len(r["camera"]) for r in s["recordings"]] + [6]) + 2
    header = (f"{'recording':<16}{'stomach':>8}  {'camera':<{cw}}{'kind':<10}{'cam Hz':>7}"
              f"{'frames':>8}{'evo ok':>8}{'mag':>7}{'mag ok':>8}{'mag Hz':>7}{'dur s':>8}")
    typer.echo(header)
    for r in s["recordings"]:
        typer.echo(f"{r['name']:<16}{r['stomach']:>8}  {r['camera']:<{cw}}{r['kind']:<10}"
                   f"{r['camera_rate_hz']:>7.1f}{r['frames']:>8}{r['evo_valid']:>8}"
                   f"{r['mag_samples']:>7}{r['mag_valid']:>8}{r['mag_rate_hz']:>7.1f}"
                   f"{r['duration_s']:>8.1f}")
    for name, sizes in s["splits"].items():
        typer.echo(f"split {name}: train {sizes['train']}, validation {sizes['validation']}, "
                   f"test {sizes['test']} frames")


@app.command()
def methods() -> None:
    """List the registered methods."""
    from fusionlab.registry import METHODS, UNANCHORED_SUFFIX, UNCALIBRATED_SUFFIX

    width = max(len(name) for name in METHODS)
    for name, spec in METHODS.items():
        also = [name + suffix for suffix, has in ((UNCALIBRATED_SUFFIX, spec.has_uncalibrated),
                                                  (UNANCHORED_SUFFIX, spec.has_unanchored)) if has]
        modes = f" (also {', '.join(also)})" if also else ""
        by_name = "" if spec.in_default else " [compare runs it only by name]"
        typer.echo(f"{name:<{width}}  {spec.description}{modes}{by_name}")


@app.command()
def bench(
    quick: Annotated[bool, typer.Option(help="Smaller inputs: a fast smoke run.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the figures as JSON.")] = None,
    only: Annotated[str | None, typer.Option(help="Comma-separated components to run.")] = None,
) -> None:
    """Speed benchmark: every component's throughput, with ratios against simple references."""
    from evaluation.bench import run_bench

    run_bench(quick=quick, out=out, components=only.split(",") if only else None)


def _register_package_commands() -> None:
    """Commands whose code lives in other packages' ``cli`` modules.

    Those modules import only typer and the standard library at module level (their heavy
    imports happen inside the command), so registering them keeps ``--help`` fast.
    """
    import importlib

    for module_name, commands in (
        ("fusionlab_cli.train", {"train": "train_command"}),
        ("fusionlab_cli.compare", {"compare": "compare_command"}),
        ("fusionlab_cli.evaluate", {"evaluate": "evaluate_command"}),
        ("fusionlab_cli.sweep", {"sweep": "sweep_command"}),
        ("fusionlab_cli.regime", {"regime": "regime_command"}),
        ("fusionlab_cli.faults", {"faults": "faults_command"}),
        ("fusionlab_cli.study", {"study": "study_command"}),
        ("fusionlab_cli.scaling", {"scaling": "scaling_command"}),
        ("fusionlab_cli.tune", {"tune": "tune_command"}),
        ("fusionlab_cli.importer", {"import": "import_command"}),
    ):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name != module_name:
                raise
            continue
        for command, attr in commands.items():
            fn = getattr(module, attr, None)
            if fn is not None:
                app.command(command)(fn)


_register_package_commands()


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app; every error is one line on stderr, never a traceback.

    Exit codes: 0 on success, also for ``--help`` and for ``fusionlab`` with no arguments
    (which prints the help on stdout, on every click version); 2 for a :class:`FusionlabError`,
    a missing or unreadable file, and every command-line usage error (missing or extra
    argument, unknown option, bad option value), printed as one line
    ``fusionlab <command>: error: <message>``; 130 when interrupted. A
    :class:`~fusionlab.errors.FusionlabWarning` (input read, but not as it stands) is one line
    ``fusionlab: warning: <message>`` on stderr.

    Click errors are recognised by the name ``ClickException`` in the exception's class
    hierarchy, not by importing click: typer >= 0.26 vendors click as ``typer._click`` and no
    longer installs ``click``; older typer raises ``click``'s own classes.
    """

    def one_line(text: object) -> str:
        return " ".join(str(text).split())

    with warnings.catch_warnings():
        # a FusionlabWarning (input read, but not as it stands) is one line on stderr
        warnings.simplefilter("always", FusionlabWarning)
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
            if issubclass(category, FusionlabWarning):
                typer.echo(f"fusionlab: warning: {one_line(message)}", err=True)
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        return _run(argv, one_line)


def _run(argv: list[str] | None, one_line: Callable[[object], str]) -> int:
    """:func:`main` without the warnings' set-up."""
    try:
        rv = app(args=argv, prog_name="fusionlab", standalone_mode=False)
    except FusionlabError as e:
        typer.echo(f"fusionlab: error: {one_line(e)}", err=True)
        return 2
    except OSError as e:
        # A path the user named (missing, a directory, not readable or writable, ...).
        path_errors = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)
        if e.filename is None and not isinstance(e, path_errors):
            raise
        where = f"file '{e.filename}': " if e.filename else ""
        typer.echo(f"fusionlab: error: {where}{one_line(e.strerror or e)}", err=True)
        return 2
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("fusionlab: interrupted", err=True)
        return 130
    except typer.Exit as e:
        return int(e.exit_code or 0)
    except Exception as e:
        if "ClickException" not in [c.__name__ for c in type(e).__mro__]:
            raise
        if type(e).__name__ == "NoArgsIsHelpError":
            # click >= 8.2 raises this for ``no_args_is_help``; its message is the help text,
            # empty when typer's rich help has already printed it. Older click printed the help
            # and exited 0: do the same on every version.
            text = e.format_message()
            if text:
                typer.echo(text)
            return 0
        where = getattr(getattr(e, "ctx", None), "command_path", None) or "fusionlab"
        typer.echo(f"{where}: error: {one_line(e.format_message())}", err=True)
        return 2
    # Without standalone mode, typer returns the code of an ``Exit`` instead of raising it
    # (newer typer turns Ctrl-C into ``Exit(130)``); the commands themselves return None.
    if isinstance(rv, int) and not isinstance(rv, bool) and rv != 0:
        if rv == 130:
            typer.echo("fusionlab: interrupted", err=True)
        return rv
    return 0


if __name__ == "__main__":
    sys.exit(main())

