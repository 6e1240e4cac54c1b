"""The physical simulator: trajectories, EVO, magnetic localization, clocks, presets.

Importing this package is cheap; the heavy parts (magpylib) load with the modules that use them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["simulate_preset", "simulate_from_trajectory", "PRESETS", "SimConfig", "SIM_VERSION"]

if TYPE_CHECKING:
    from .presets import PRESETS, simulate_from_trajectory, simulate_preset
    from .simulate import SIM_VERSION, SimConfig


def __getattr__(name: str) -> Any:
    if name in ("simulate_preset", "simulate_from_trajectory", "PRESETS"):
        from . import presets

        return getattr(presets, name)
    if name in ("SimConfig", "SIM_VERSION"):
        from . import simulate

        return getattr(simulate, name)
    raise AttributeError(name)
