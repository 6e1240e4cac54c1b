"""``fusionlab train``: train Endo-VMFuseNet on a preset (or a dataset file) and save a checkpoint.

Thin: it loads or simulates the data, calls :func:`deep.train.train_model` with a progress bar
(rich) that prints every epoch's training and validation loss, and saves the checkpoint after every
epoch (``--resume`` continues an interrupted run from it). Importing this module imports neither
torch nor the simulator; the command does, when it runs.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["train_command", "DEFAULT_SPLIT"]

DEFAULT_SPLIT = "paper"
#: options that override one setting of the chosen variant when given: CLI name -> config field
_OVERRIDES = {"rotation": "rotation", "anchor": "anchor", "head_skip": "head_skip",
              "mag_to_core": "mag_to_core", "camera_extrinsics": "camera_extrinsics",
              "base_input": "base_input", "base_loss": "base_loss",
              "sequence_windows": "chunks_per_sequence", "epochs": "max_epochs"}


def _load(preset: str, dataset: Path | None, seed: int) -> Any:
    if dataset is not None:
        from fusionlab.io import load_dataset

        return load_dataset(dataset)
    from fusionlab.sim import simulate_preset

    return simulate_preset(preset, seed=seed)


def _command_line(**kw: Any) -> str:
    """The command that reproduces a run (what the checkpoint records)."""
    args = ["fusionlab", "train"]
    if kw["dataset"] is not None:
        args += ["--dataset", str(kw["dataset"])]
    else:
        args += ["--preset", kw["preset"]]
    defaults = {"variant": "paper", "epochs": None, "seed": 0, "split": DEFAULT_SPLIT,
                **dict.fromkeys(_OVERRIDES), "time_budget": None, "hidden": 200,
                "threads": None}  # the order of the flags in the recorded command
    for key, default in defaults.items():
        value = kw[key]
        if value == default:
            continue
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            args += [flag if value else "--no-" + key.replace("_", "-")]
        else:
            args += [flag, str(value)]
    args += ["--out", str(kw["out"])]
    return shlex.join(args)


def train_command(
    preset: Annotated[str, typer.Option(help="simulated preset: benchmark or smoke")] = "benchmark",
    epochs: Annotated[int | None, typer.Option(help="maximum epochs (default: 200)")] = None,
    out: Annotated[Path | None, typer.Option(
        help="checkpoint path (default: endo-vmfusenet-<preset>.pt)")] = None,
    resume: Annotated[bool, typer.Option(help="continue the interrupted run saved at --out")
                      ] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda")] = "auto",
    seed: Annotated[int, typer.Option(help="seed of the simulation and of training")] = 0,
    dataset: Annotated[Path | None, typer.Option(
        help="train on this HDF5 dataset instead of simulating --preset")] = None,
    split: Annotated[str, typer.Option(help="split whose train/validation parts are used")
                     ] = DEFAULT_SPLIT,
    variant: Annotated[str, typer.Option(
        help="paper (the paper's configuration) or anchored (endo-vmfusenet-anchored: "
             "deep.config.ANCHORED_CONFIG); the options below override single settings")
                       ] = "paper",
    rotation: Annotated[str | None, typer.Option(
        help="euler-vector (paper), quaternion or 6d")] = None,
    anchor: Annotated[str | None, typer.Option(
        help="none (paper), input, residual or residual-rotation (use initial_pose)")] = None,
    head_skip: Annotated[bool | None, typer.Option(
        help="linear skip of the inputs into the head")] = None,
    mag_to_core: Annotated[bool | None, typer.Option(
        help="the core LSTM also reads the magnetic sample")] = None,
    camera_extrinsics: Annotated[bool | None, typer.Option(
        help="learn a hand-eye transform and EVO scale per camera (residual anchor modes)")
                                 ] = None,
    base_input: Annotated[bool | None, typer.Option(
        help="the base position (anchored EVO) enters the core LSTM and head skip "
             "(anchor residual-rotation)")] = None,
    base_loss: Annotated[float | None, typer.Option(
        help="weight of the auxiliary loss on the calibrated base pose (camera extrinsics)")
                         ] = None,
    sequence_windows: Annotated[int | None, typer.Option(
        help="100-frame windows per training sequence (state carried across them)")] = None,
    time_budget: Annotated[float | None, typer.Option(
        help="stop after this many seconds of training")] = None,
    hidden: Annotated[int, typer.Option(help="hidden units of each LSTM (paper: 200)")] = 200,
    threads: Annotated[int | None, typer.Option(
        help="torch CPU threads (default: 2 on idle cores, else 1)")] = None,
    plot: Annotated[bool, typer.Option(
        help="also write the training curve next to the checkpoint (<out>.png)")] = True,
) -> None:
    """Train Endo-VMFuseNet and save a checkpoint (state dict, config, beta, statistics,
    dataset fingerprint)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from deep.config import ANCHORED_CONFIG, DeepConfig, resolve_device
    from deep.train import EpochLog, train_model
    from fusionlab.errors import ConfigError
    from fusionlab.provenance import generator_identity

    device = resolve_device(device)  # a bad device fails before minutes of simulation
    variants = {"paper": DeepConfig(), "anchored": ANCHORED_CONFIG}
    if variant not in variants:
        raise ConfigError(f"unknown --variant '{variant}' (paper or anchored)")
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")

    out = out or Path(f"endo-vmfusenet-{preset if dataset is None else dataset.stem}.pt")
    console = Console(stderr=True)
    kw = dict(preset=preset, epochs=epochs, out=out, seed=seed, dataset=dataset, split=split,
              variant=variant, rotation=rotation, anchor=anchor, head_skip=head_skip,
              mag_to_core=mag_to_core, camera_extrinsics=camera_extrinsics, base_input=base_input,
              base_loss=base_loss, sequence_windows=sequence_windows, time_budget=time_budget,
              hidden=hidden, threads=threads)
    config = variants[variant].with_(
        hidden_size=hidden, seed=seed, time_budget_s=time_budget, num_threads=threads,
        **{field: kw[opt] for opt, field in _OVERRIDES.items() if kw[opt] is not None})
    console.print(f"loading {'dataset ' + str(dataset) if dataset else 'preset ' + preset} ...")
    ds = _load(preset, dataset, seed)
    train, val = ds.parts(split, "train"), ds.parts(split, "validation")
    fingerprint = ds.fingerprint()
    console.print(f"dataset '{ds.name}' fingerprint {fingerprint}: {len(train)} training parts "
                  f"({sum(len(r) for r in train)} frames), {len(val)} validation parts")
    info = {"command": _command_line(**kw), "preset": preset if dataset is None else None,
            "dataset_file": str(dataset) if dataset else None, "split": split, "seed": seed}

    with Progress(TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.description}"),
                  console=console,
                  transient=False) as progress:
        task = progress.add_task("", total=config.max_epochs)

        def on_epoch(log: EpochLog) -> None:
            mark = "*" if log.improved else " "
            progress.console.print(
                f"epoch {log.epoch:3d}{mark} train loss {log.train_loss:.5f}  "
                f"val loss {log.val_loss:.5f}  val {log.val_trans_rmse_mm:6.3f} mm "
                f"{log.val_rot_rmse_deg:6.2f} deg  beta {log.beta:.4g}  lr {log.lr:.1e}  "
                f"{log.seconds:.1f} s")
            progress.update(task, completed=log.epoch,
                            description=f"val {log.val_trans_rmse_mm:.3f} mm")

        result = train_model(train, val, config, device=device, callback=on_epoch,
                             checkpoint_path=out, resume=resume,
                             dataset_fingerprint=fingerprint, info=info,
                             generator=generator_identity(ds.attrs))
    why = "early stopping" if result.stopped_early else (
        "time budget" if result.info.get("stopped_by_time_budget") else "epoch limit")
    console.print(f"done ({why}): best epoch {result.best_epoch}, validation "
                  f"{result.info['val_trans_rmse_mm']:.3f} mm / "
                  f"{result.info['val_rot_rmse_deg']:.2f} deg, "
                  f"beta {result.beta:.4g}, {result.train_seconds:.0f} s "
                  f"({result.seconds_per_epoch:.1f} s/epoch)")
    if plot:
        from deep.plots import plot_checkpoint

        console.print(f"training curve: {plot_checkpoint(out)}")
    typer.echo(str(out))
