"""Endo-VMFuseNet checkpoints: save and load with ``torch.load(weights_only=True)``.

A checkpoint is one ``torch.save`` of plain data (tensors, numbers, strings, lists, dicts; no
pickled classes): the model's state dict (weights *and* normalisation buffers), the config as a
dict, beta, the training history, and what it was trained on: the dataset's fingerprint
(:meth:`fusionlab.types.Dataset.fingerprint`) where known, and content hashes of the training and
validation recordings (:func:`deep.data.recordings_fingerprint`), so that
:func:`deep.provider.obtain` can recognise the training set it is given. While a training
runs, a ``resume`` section holds what ``--resume`` needs (current weights, optimiser, RNG states,
counters); a finished checkpoint has none.

Since version 2 a checkpoint also records its training data by what generated them, not by their
bytes (``training_data``: the generator identity of :func:`fusionlab.provenance.generator_identity`
and tolerant content signatures of the training and validation parts,
:func:`fusionlab.provenance.content_signature`), so that a change of rounding in a dependency
does not make it unusable (:func:`deep.provider.match_checkpoint`), and a ``checksum``: the SHA-256
of every other field, tensors by their bytes, verified on every load (and so on ``--resume``).
Version 1 files (no checksum, no training data) still load.

Loading checks the format name and version, the checksum and, if asked, the fingerprint; a
mismatch is a :class:`~fusionlab.errors.CheckpointError` that says what differs.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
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
    "payload_checksum",
]

CHECKPOINT_FORMAT = "fusionlab/endo-vmfusenet"
#: Bump when the state dict, the feature layout or the payload changes meaning.
CHECKPOINT_VERSION = 2
#: Versions this code reads (1: before the checksum and the training-data record).
READABLE_VERSIONS = (1, 2)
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
    #: generator identity and content signatures of the training / validation parts
    training_data: dict[str, Any] | None = None


def _digest(obj: Any, h: Any) -> None:
    """Feed a payload into ``h`` canonically: dicts by sorted key, tensors and arrays by dtype,
    shape and bytes, numbers by repr (so a load of the same file gives the same digest)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, np.ndarray):
        h.update(f"A{obj.dtype}{obj.shape}".encode())
        h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, Mapping):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(repr(str(k)).encode())
            _digest(obj[k], h)
        h.update(b"}")
    elif isinstance(obj, list | tuple):
        h.update(b"[")
        for x in obj:
            _digest(x, h)
        h.update(b"]")
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def payload_checksum(payload: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of every field of a checkpoint payload but ``checksum`` itself."""
    h = hashlib.sha256()
    _digest({k: v for k, v in payload.items() if k != "checksum"}, h)
    return h.hexdigest()


def _payload(ck: Checkpoint) -> dict[str, Any]:
    state = {k: v.detach().cpu() for k, v in ck.model.state_dict().items()}
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": ck.config.to_dict(),
        "cameras": list(ck.model.cameras),  # rows of the per-camera extrinsics, if any
        # the raw readings per magnetic sample of a network that reads them (only then, so
        # that the payload of every other network is what it was)
        **({"hall_sensors": ck.model.hall_sensors} if ck.model.hall_sensors else {}),
        "state_dict": state,
        "beta": float(ck.beta),
        "dataset_fingerprint": ck.dataset_fingerprint,
        "train_fingerprint": ck.train_fingerprint,
        "validation_fingerprint": ck.validation_fingerprint,
        "train_val_fingerprint": ck.train_val_fingerprint,
        "history": list(ck.history),
        "info": dict(ck.info),
        "resume": ck.resume,
        "training_data": ck.training_data,
    }


def save_checkpoint(path: Path | str, ck: Checkpoint) -> Path:
    """Write atomically (:func:`fusionlab.io.atomic_write`: temporary file, fsync, rename)."""
    from fusionlab.io.atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = _payload(ck)
    payload["checksum"] = payload_checksum(payload)
    with atomic_write(path) as tmp:
        torch.save(payload, tmp)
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
    version = payload.get("version")
    if type(version) is not int or version not in READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint version {version!s} but this code reads versions "
                              f"{', '.join(map(str, READABLE_VERSIONS))}: retrain with "
                              "`fusionlab train`", file=str(path))
    if version >= 2:
        stored = payload.get("checksum")
        if not isinstance(stored, str):
            raise CheckpointError("checkpoint has no checksum: the file is damaged or was not "
                                  "written by fusionlab; retrain with `fusionlab train`",
                                  file=str(path))
        if payload_checksum(payload) != stored:
            raise CheckpointError("checkpoint content does not match its checksum (the file is "
                                  "damaged or was edited): retrain with `fusionlab train`, or "
                                  "restore the file", file=str(path))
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
        model = EndoVMFuseNetModel(config, cameras=[str(c) for c in payload.get("cameras", [])],
                                   hall_sensors=int(payload.get("hall_sensors", 0)))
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
                      info=dict(payload.get("info") or {}), resume=payload.get("resume"),
                      training_data=payload.get("training_data"))


def shipped_checkpoints() -> list[Path]:
    """The checkpoints committed under ``deep/checkpoints`` (sorted)."""
    return sorted(SHIPPED_DIR.glob("*.pt")) if SHIPPED_DIR.is_dir() else []
