"""``fusionlab tune``: the matched tuning budget, thin over :mod:`evaluation.tuning`.

Registered by :mod:`fusionlab_cli.app`. Only typer and the standard library are imported here at
module level (``fusionlab --help`` stays fast). Bad input raises a
:class:`~fusionlab.errors.ConfigError`, which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["tune_command", "DEFAULT_OUT"]

DEFAULT_OUT = Path("reports/tuning")


def tune_command(
    methods: Annotated[
        str, typer.Option(help="Methods to tune, comma-separated (deep methods, filters, "
                               "factor graphs); each gets the same number of trials.")
    ] = "endo-vmfusenet-anchored,ekf,graph-batch",
    trials: Annotated[int, typer.Option(help="Trials per method (the matched budget).")] = 20,
    preset: Annotated[str, typer.Option(help="Simulated preset.")] = "benchmark",
    seed: Annotated[int, typer.Option(help="Dataset seed (a development seed; final seeds are "
                                           "refused).")] = 0,
    split: Annotated[str, typer.Option(help="Split whose training and validation parts are "
                                            "used (never its test part).")] = "paper",
    epochs: Annotated[int, typer.Option(help="A deep trial's epoch budget.")] = 25,
    patience: Annotated[int, typer.Option(help="A deep trial's early-stopping patience.")] = 8,
    rotation_weight: Annotated[
        float, typer.Option(help="mm per degree in the value T + w R.")
    ] = 1.0,
    sampler_seed: Annotated[int, typer.Option(help="Seed of the TPE sampler.")] = 0,
    checks: Annotated[
        bool, typer.Option(help="A classical trial must pass the development checks on the "
                                "smoke preset (the fault grid, a filter's unanchored roll) to "
                                "be the candidate; the sampler gets them as constraints.")
    ] = True,
    confirm_on: Annotated[
        str, typer.Option(help="Development datasets PRESET:SEED, comma-separated, whose "
                               "validation parts must confirm a candidate before it replaces "
                               "the registered configuration ('' : no confirmation).")
    ] = "benchmark:1,realistic:0",
    alpha: Annotated[
        float, typer.Option(help="Level of the confirmation's one-sided Wilcoxon test.")
    ] = 0.05,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder (results.json, report.md, "
                                               "trials.png).")
    ] = DEFAULT_OUT,
    journal_dir: Annotated[
        Path | None, typer.Option(help="Where the Optuna journals are kept, so that the same "
                                       "command resumes (default: <cache>/tuning).")
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Refresh an existing tuning report there (only its own "
                                "files).")
    ] = False,
    judge_final: Annotated[
        bool, typer.Option(help="After the search, judge each best configuration against the "
                                "registered one on the final seeds' test parts (the only "
                                "look at them; stored and resumed in <journal-dir>/judge).")
    ] = False,
    judge_reuse: Annotated[
        str, typer.Option(help="Methods whose registered configuration is read from "
                               "--judge-earlier instead of being run again, comma-separated.")
    ] = "",
    judge_earlier: Annotated[
        Path | None, typer.Option(help="An earlier final-seed study's results.json (for "
                                       "--judge-reuse).")
    ] = None,
    backend: Annotated[str, typer.Option(help="The judge's backend: ray or serial.")] = "ray",
    workers: Annotated[int | None, typer.Option(help="The judge's worker processes.")] = None,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Matched tuning budget: the same number of Optuna trials per method on the validation
    parts only; the best configuration beside the registered one."""
    from evaluation import tuning as TU
    from fusionlab.errors import ConfigError
    from fusionlab.paths import cache_dir
    from fusionlab.progress import progress_bar
    from fusionlab.sim import PRESETS

    from .compare import parse_methods

    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}'; known: {', '.join(PRESETS)}")
    plan = TU.TunePlan(methods=tuple(parse_methods(methods) or ()), trials=trials,
                       preset=preset, seed=seed, split=split, epochs=epochs, patience=patience,
                       rotation_weight=rotation_weight, sampler_seed=sampler_seed,
                       checks=checks, confirm_on=_datasets(confirm_on), alpha=alpha)
    reuse = tuple(parse_methods(judge_reuse) or ()) if judge_reuse else ()
    earlier = None
    if judge_earlier is not None:
        import json

        try:
            earlier = json.loads(Path(judge_earlier).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"--judge-earlier {judge_earlier}: not a readable results.json "
                              f"({e})") from None
    if reuse and not judge_final:
        raise ConfigError("--judge-reuse needs --judge-final")
    TU.require_optuna()
    TU.check_tuning_target(out, force=force)
    journal = journal_dir if journal_dir is not None else cache_dir() / "tuning"
    with progress_bar("tune", disable=quiet) as bar:
        d = TU.run_tuning(plan, journal, progress=bar)
        if judge_final:
            from evaluation.study import FINAL_SEEDS

            d["final"] = TU.run_judge(d, FINAL_SEEDS, backend=backend, workers=workers,
                                      store_dir=Path(journal) / "judge", reuse=reuse,
                                      earlier=earlier, progress=bar)
    report = TU.write_tuning_report(d, out, force=force,
                                    command="fusionlab tune " + " ".join(_argv()))
    for name, m in d["methods"].items():
        b = m["best"]
        best = "none complete" if b is None else f"candidate {b['value']:.3g}"
        sel = m.get("selection") or {}
        typer.echo(f"{name:<26} registered {m['registered']['value']:.3g}, {best} "
                   f"({m['n_complete']} complete, {m['n_pruned']} pruned): "
                   f"{sel.get('choice', '?')} ({sel.get('reason', '')})")
    typer.echo(f"wrote {report} in {d['wall_time_s']:.0f} s")


def _datasets(text: str) -> tuple[tuple[str, int], ...]:
    """``preset:seed,...`` as pairs; a ConfigError naming the bad item."""
    from fusionlab.errors import ConfigError
    from fusionlab.sim import PRESETS

    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        preset, _, seed = item.partition(":")
        if preset not in PRESETS or not seed.strip().lstrip("-").isdigit():
            raise ConfigError(f"--confirm-on: '{item}' is not PRESET:SEED with a known preset "
                              f"({', '.join(PRESETS)})")
        out.append((preset, int(seed)))
    return tuple(out)


def _argv() -> list[str]:
    import sys

    args = sys.argv[1:]
    return args[1:] if args and args[0] == "tune" else args
