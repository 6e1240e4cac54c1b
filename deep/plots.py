"""The training curve of an Endo-VMFuseNet checkpoint (matplotlib, Agg, PNG).

:func:`plot_training_history` draws what ``fusionlab train`` prints per epoch, from the history a
checkpoint stores: training and validation loss (log scale), the validation translation and
rotation RMSE, the learning rate's halvings, and the epoch early stopping kept. ``fusionlab
train`` writes it next to the checkpoint (``<out>.png``); the shipped checkpoints have theirs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["plot_training_history", "plot_checkpoint"]


def plot_training_history(history: Sequence[Mapping[str, Any]], path: str | Path, *,
                          title: str = "Endo-VMFuseNet training",
                          best_epoch: int | None = None) -> Path:
    """Write the curve of ``history`` (the per-epoch dicts of a checkpoint) as a PNG at
    ``path`` (atomically); returns the path."""
    from matplotlib.figure import Figure

    from fusionlab.errors import ValidationError
    from fusionlab.io.atomic import atomic_write

    if not history:
        raise ValidationError("no training history to plot (an empty checkpoint history)",
                              file=str(path))
    ep = [int(h["epoch"]) for h in history]
    fig = Figure(figsize=(9.0, 6.0), dpi=110, layout="constrained")
    ax_loss, ax_err = fig.subplots(2, 1, sharex=True)
    ax_loss.plot(ep, [h["train_loss"] for h in history], color="#1f77b4", label="training loss")
    ax_loss.plot(ep, [h["val_loss"] for h in history], color="#d62728", label="validation loss")
    ax_loss.set_yscale("log")
    ax_loss.set_ylabel("loss  ||x - x*|| + beta ||q - q*||")
    lrs = [float(h["lr"]) for h in history]
    for k in range(1, len(lrs)):
        if lrs[k] < lrs[k - 1]:
            ax_loss.axvline(ep[k], color="#7f7f7f", lw=0.6, ls=":")
    ax_t = ax_err
    lines = ax_t.plot(ep, [h["val_trans_rmse_mm"] for h in history], color="#2ca02c",
                      label="validation T RMSE (mm)")
    ax_t.set_ylabel("translation RMSE (mm)", color="#2ca02c")
    ax_r = ax_err.twinx()
    lines += ax_r.plot(ep, [h["val_rot_rmse_deg"] for h in history], color="#9467bd",
                       label="validation R RMSE (deg)")
    ax_r.set_ylabel("rotation RMSE (deg)", color="#9467bd")
    ax_err.set_xlabel("epoch")
    if best_epoch is not None and best_epoch in ep:
        for ax in (ax_loss, ax_err):
            ax.axvline(best_epoch, color="#000000", lw=1.0, ls="--")
        h = history[ep.index(best_epoch)]
        ax_err.set_title(f"kept: epoch {best_epoch} (validation {h['val_trans_rmse_mm']:.3g} mm, "
                         f"{h['val_rot_rmse_deg']:.3g} deg)", fontsize=9)
    ax_loss.legend(loc="upper right", fontsize=8)
    ax_err.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    ax_loss.set_title(f"{title}\n(dotted: the learning rate halved; dashed: the epoch kept)",
                      fontsize=8)
    path = Path(path)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def plot_checkpoint(checkpoint: str | Path, path: str | Path | None = None) -> Path:
    """The training curve of a saved checkpoint (default: next to it, ``.png``)."""
    from .checkpoint import read_checkpoint

    payload = read_checkpoint(checkpoint)
    info = payload.get("info") or {}
    out = Path(path) if path is not None else Path(checkpoint).with_suffix(".png")
    name = Path(checkpoint).name
    return plot_training_history(payload.get("history") or [], out,
                                 title=f"{name}\n{info.get('command', '')}".rstrip(),
                                 best_epoch=info.get("best_epoch"))
