"""Endo-VMFuseNet checkpoints: save and load with ``torch.load(weights_only=True)``.

A checkpoint is one ``torch.save`` of plain data (tensors, numbers, strings, lists, dicts; no
pickled classes): the model's state dict (weights *and* normalisation buffers), the config as a
dict, beta, the training history, and what it was trained on: the dataset's fingerprint
(:meth:`fusionlab.types.Dataset.fingerprint`) where known, and content hashes of the training and
validation recordings (:func:`deep.data.recordings_fingerprint`), so that
:meth:`deep.fuser.EndoVMFuseNet.fit` can recognise the training set it is given. While a training
runs, a ``resume`` section holds what ``--resume`` needs (current weights, optimiser, RNG states,
counters); a finished checkpoint has none.

Loading checks the format name and version and, if asked, the fingerprint; a mismatch is a
:class:`~fusionlab.errors.CheckpointError` that says what differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from fusionlab.errors import CheckpointError, ConfigError

from .config import DeepConfig
from .model import EndoVMFuseNetModel

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "SHIPPED_DIR",
    "shipped_checkpoints",
]

CHECKPOINT_FORMAT = "fusionlab/endo-vmfusenet"
#: Bump when the state dict, the feature layout or the payload changes meaning.
CHECKPOINT_VERSION = 1
#: Where trained checkpoints ship with the package.
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"


@dataclass
class Checkpoint:
    """A loaded (or to-be-saved) model with everything needed to use and trust it."""

    model: EndoVMFuseNetModel
    config: DeepConfig
    beta: float
    dataset_fingerprint: str | None = None
    train_fingerprint: str | None = None
    validation_fingerprint: str | None = None
    train_val_fingerprint: str | None = None  #: training and validation recordings together
    history: list[dict[str, Any]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    resume: dict[str, Any] | None = None


def _payload(ck: Checkpoint) -> dict[str, Any]:
    state = {k: v.detach().cpu() for k, v in ck.model.state_dict().items()}
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": ck.config.to_dict(),
        "cameras": list(ck.model.cameras),  # rows of the per-camera extrinsics, if any
        "state_dict": state,
        "beta": float(ck.beta),
        "dataset_fingerprint": ck.dataset_fingerprint,
        "train_fingerprint": ck.train_fingerprint,
        "validation_fingerprint": ck.validation_fingerprint,
        "train_val_fingerprint": ck.train_val_fingerprint,
        "history": list(ck.history),
        "info": dict(ck.info),
        "resume": ck.resume,
    }


def save_checkpoint(path: Path | str, ck: Checkpoint) -> Path:
    """Write atomically (:func:`fusionlab.io.atomic_write`: temporary file, fsync, rename)."""
    from fusionlab.io.atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        torch.save(_payload(ck), tmp)
    return path


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """The raw payload, checked for format and version (no model built)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint file not found", file=str(path))
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ...
        raise CheckpointError(f"not a loadable checkpoint ({type(exc).__name__}: {exc})",
                              file=str(path)) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"not an Endo-VMFuseNet checkpoint (format "
                              f"{payload.get('format') if isinstance(payload, dict) else None!r})",
                              file=str(path))
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint version {payload.get('version')} but this code reads "
                              f"version {CHECKPOINT_VERSION}: retrain with `fusionlab train`",
                              file=str(path))
    return payload


def load_checkpoint(path: Path | str, *, expected_fingerprint: str | None = None,
                    device: str = "cpu") -> Checkpoint:
    """Load a checkpoint; with ``expected_fingerprint``, refuse one trained on other data."""
    payload = read_checkpoint(path)
    fp = payload.get("dataset_fingerprint")
    if expected_fingerprint is not None and fp != expected_fingerprint:
        raise CheckpointError(f"checkpoint was trained on dataset fingerprint {fp!r}, not "
                              f"{expected_fingerprint!r}: retrain with `fusionlab train`",
                              file=str(path))
    try:
        config = DeepConfig.from_dict(payload["config"])
        model = EndoVMFuseNetModel(config, cameras=[str(c) for c in payload.get("cameras", [])])
        model.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError, TypeError, ValueError, ConfigError) as exc:
        raise CheckpointError(f"checkpoint does not match the model ({exc})",
                              file=str(path)) from None
    model.to(device).eval()
    return Checkpoint(model=model, config=config, beta=float(payload["beta"]),
                      dataset_fingerprint=fp,
                      train_fingerprint=payload.get("train_fingerprint"),
                      validation_fingerprint=payload.get("validation_fingerprint"),
                      train_val_fingerprint=payload.get("train_val_fingerprint"),
                      history=list(payload.get("history") or []),
                      info=dict(payload.get("info") or {}), resume=payload.get("resume"))


def shipped_checkpoints() -> list[Path]:
    """The checkpoints committed under ``deep/checkpoints`` (sorted)."""
    return sorted(SHIPPED_DIR.glob("*.pt")) if SHIPPED_DIR.is_dir() else []
