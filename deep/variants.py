"""The registered Endo-VMFuseNet variants: one record per deep registry entry.

A variant is what the registry name (:mod:`fusionlab.registry`, group ``deep``), ``fusionlab
train --variant``, the shipped checkpoint under ``deep/checkpoints`` and the Fuser class
(:mod:`deep.fuser`) all mean by it: its :class:`~deep.config.DeepConfig` and the file trained
for it. :func:`deep.provider.obtain` turns a variant into a fitted method. Importing this module
imports no torch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from fusionlab.errors import ConfigError

from .config import ANCHORED_CONFIG, HALL_CONFIG, PAPER_CONFIG, UNANCHORED_CONFIG, DeepConfig

__all__ = ["DeepVariant", "PAPER", "ANCHORED", "UNANCHORED", "HALL", "VARIANTS", "variant"]


@dataclass(frozen=True)
class DeepVariant:
    """One registered network: names, configuration and shipped checkpoint."""

    name: str  #: the registry name
    key: str  #: the name ``fusionlab train --variant`` takes
    config: DeepConfig
    shipped: str  #: the file under ``deep/checkpoints`` trained for it on the benchmark
    summary: str  #: what it is, in a few words (``fusionlab train --help``)

    @property
    def anchored(self) -> bool:
        """Whether the network uses the initial pose (docs/conventions.md, "The one piece of
        ground truth a method gets")."""
        return self.config.anchor.uses_anchor

    def with_(self, **changes: Any) -> DeepVariant:
        """The same variant with options of its config changed (run-only ones, such as a time
        budget or the thread count, keep it the model its shipped checkpoint is)."""
        return replace(self, config=self.config.with_(**changes))


#: The paper's configuration, given the initial pose every method gets: it decides the claims.
PAPER = DeepVariant("endo-vmfusenet", "paper", PAPER_CONFIG, "benchmark-paper.pt",
                    "the paper's configuration, with the initial pose every method gets (EVO "
                    "composed onto it, the network's output a correction)")
#: Beyond the paper: :data:`deep.config.ANCHORED_CONFIG`.
ANCHORED = DeepVariant("endo-vmfusenet-anchored", "anchored", ANCHORED_CONFIG,
                       "benchmark-anchored.pt",
                       "endo-vmfusenet-anchored: deep.config.ANCHORED_CONFIG")
#: The paper's network without the initial pose: absolute pose from the raw streams alone.
UNANCHORED = DeepVariant("endo-vmfusenet-unanchored", "unanchored", UNANCHORED_CONFIG,
                         "benchmark.pt",
                         "the paper's network without the initial pose (sensitivity variant)")
#: The paper's configuration with the raw Hall readings in place of the solver's pose
#: (:data:`deep.config.HALL_CONFIG`): does the network need the solver?
HALL = DeepVariant("endo-vmfusenet-hall", "hall", HALL_CONFIG, "benchmark-hall.pt",
                   "the paper's configuration with the 64 raw Hall readings in place of the "
                   "solver's pose")

#: Every variant by registry name, in the registry's order.
VARIANTS: dict[str, DeepVariant] = {v.name: v for v in (PAPER, ANCHORED, UNANCHORED, HALL)}


def variant(name: str) -> DeepVariant:
    """The variant of a registry name or of a ``--variant`` key, or a ConfigError naming the
    known ones."""
    for v in VARIANTS.values():
        if name in (v.name, v.key):
            return v
    known = ", ".join(f"{v.key} ({v.name})" for v in VARIANTS.values())
    raise ConfigError(f"unknown Endo-VMFuseNet variant '{name}'; known: {known}")
