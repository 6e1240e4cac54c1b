"""Endo-VMFuseNet (Turan et al.): the deep multi-rate LSTM fuser of EVO and magnetic localization.

Public API (imported lazily: ``import deep`` imports no torch):

- :class:`~deep.fuser.EndoVMFuseNet` — the ``endo-vmfusenet`` method (``fit``, ``fit_split``,
  ``estimate``, ``estimate_many``, ``stream``, ``learnt_extrinsics``, ``from_checkpoint``,
  ``save``); :class:`~deep.fuser.EndoVMFuseNetAnchored` — ``endo-vmfusenet-anchored``
  (:data:`~deep.config.ANCHORED_CONFIG`); :class:`~deep.fuser.EndoVMFuseNetHall` —
  ``endo-vmfusenet-hall`` (:data:`~deep.config.HALL_CONFIG`: the raw Hall readings in place of
  the solver's pose).
- :data:`~deep.variants.VARIANTS`, :class:`~deep.variants.DeepVariant`,
  :func:`~deep.variants.variant` — the registered networks (registry name, ``--variant`` key,
  config, shipped checkpoint).
- :func:`~deep.provider.obtain` — the one provider of a deep method's weights (a checkpoint that
  fits, else training now, else :class:`~fusionlab.errors.UnavailableError`);
  :func:`~deep.provider.find_checkpoint`, :func:`~deep.provider.find_shipped_checkpoint`.
- :class:`~deep.config.DeepConfig`, :class:`~deep.config.RotationRep`,
  :class:`~deep.config.AnchorMode`, :class:`~deep.config.MagInput`,
  :class:`~deep.config.HallScale` — options.
- :func:`~deep.train.train_model` -> :class:`~deep.train.TrainResult` — training;
  ``fusionlab train`` (``fusionlab_cli.train``) calls it; data-parallel inside a process group
  (:mod:`deep.distributed`: torchrun, ``fusionlab train --nproc``).
- :func:`~deep.checkpoint.save_checkpoint`, :func:`~deep.checkpoint.load_checkpoint`.
- :func:`~deep.infer.predict_recordings`, :class:`~deep.infer.DeepStream` — inference.
- :func:`~deep.bench.bench_deep` — speed (and accuracy) figures.

Modules: ``config`` (options), ``variants`` (the registered networks), ``features`` (what the
network sees), ``model`` (the network), ``data`` (windows, batches, normalisation), ``train``,
``distributed`` (data-parallel training), ``checkpoint``, ``provider`` (checkpoint matching,
:func:`~deep.provider.obtain`), ``infer`` (batch and streaming; the step cell is ``model``'s),
``fuser``, ``bench``, ``testing`` (tiny hand-made recordings for tests).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = [
    "EndoVMFuseNet",
    "obtain",
    "find_checkpoint",
    "find_shipped_checkpoint",
    "DeepVariant",
    "VARIANTS",
    "variant",
    "DeepConfig",
    "RotationRep",
    "AnchorMode",
    "MagInput",
    "HallScale",
    "train_model",
    "TrainResult",
    "save_checkpoint",
    "load_checkpoint",
    "predict_recordings",
    "DeepStream",
    "bench_deep",
]

_WHERE = {
    "EndoVMFuseNet": "fuser",
    "obtain": "provider", "find_checkpoint": "provider", "find_shipped_checkpoint": "provider",
    "DeepVariant": "variants", "VARIANTS": "variants", "variant": "variants",
    "DeepConfig": "config", "RotationRep": "config", "AnchorMode": "config",
    "MagInput": "config", "HallScale": "config",
    "train_model": "train", "TrainResult": "train",
    "save_checkpoint": "checkpoint", "load_checkpoint": "checkpoint",
    "predict_recordings": "infer", "DeepStream": "infer",
    "bench_deep": "bench",
}

if TYPE_CHECKING:
    from .bench import bench_deep
    from .checkpoint import load_checkpoint, save_checkpoint
    from .config import AnchorMode, DeepConfig, HallScale, MagInput, RotationRep
    from .fuser import EndoVMFuseNet
    from .infer import DeepStream, predict_recordings
    from .provider import find_checkpoint, find_shipped_checkpoint, obtain
    from .train import TrainResult, train_model
    from .variants import VARIANTS, DeepVariant, variant


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module 'deep' has no attribute '{name}'")
