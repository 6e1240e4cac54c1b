"""Method registry: names mapped to lazily imported classes.

Importing this module imports no estimator (nor torch, gtsam or filterpy): a method's module is
imported only when the method is made. Classical fused methods come in two modes; the plain name
is calibrated and the suffix ``-uncalibrated`` gives identity extrinsics, nominal lever arm and
axis, and raw clocks (docs/architecture.md, section 5).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError
from .fuser import Fuser

__all__ = ["MethodSpec", "METHODS", "method_names", "make_method", "UNCALIBRATED_SUFFIX"]

UNCALIBRATED_SUFFIX = "-uncalibrated"


@dataclass(frozen=True)
class MethodSpec:
    """Where a method lives and whether it has an uncalibrated mode."""

    name: str
    target: str  #: "module:Class"
    description: str
    has_uncalibrated: bool = False
    group: str = "classical"


METHODS: dict[str, MethodSpec] = {
    s.name: s
    for s in (
        MethodSpec("evo-only", "baselines.single:EvoOnly",
                   "EVO through the calibrated hand-eye transform, anchored at the first pose",
                   group="single-sensor"),
        MethodSpec("magnetic-only", "baselines.single:MagneticOnly",
                   "5-DoF magnetic localization mapped into W (direction only)",
                   group="single-sensor"),
        MethodSpec("ekf", "baselines.filters:EKF", "error-state EKF on SE(3) (filterpy)", True),
        MethodSpec("ukf", "baselines.filters:UKF", "manifold-aware UKF on SE(3) (filterpy)", True),
        MethodSpec("graph-batch", "baselines.graph:GraphBatch",
                   "GTSAM factor graph, Levenberg-Marquardt batch smoother", True),
        MethodSpec("graph-isam2", "baselines.graph:GraphISAM2",
                   "GTSAM factor graph, causal iSAM2", True),
        MethodSpec("endo-vmfusenet", "deep.fuser:EndoVMFuseNet",
                   "the paper's multi-rate LSTM network (PyTorch)", group="deep"),
        MethodSpec("endo-vmfusenet-anchored", "deep.fuser:EndoVMFuseNetAnchored",
                   "the network beyond the paper: anchored at the initial pose, magnetic skip, "
                   "per-camera extrinsics learnt in the network", group="deep"),
    )
}


def method_names(*, include_uncalibrated: bool = True) -> list[str]:
    """Every registry name, calibrated modes first, in a stable order."""
    names = list(METHODS)
    if include_uncalibrated:
        names += [n + UNCALIBRATED_SUFFIX for n, s in METHODS.items() if s.has_uncalibrated]
    return names


def resolve(name: str) -> tuple[MethodSpec, bool]:
    """(spec, calibrated) for a registry name, or a ConfigError listing the known names."""
    base, calibrated = name, True
    if name.endswith(UNCALIBRATED_SUFFIX):
        base, calibrated = name[: -len(UNCALIBRATED_SUFFIX)], False
    spec = METHODS.get(base)
    if spec is None or (not calibrated and not spec.has_uncalibrated):
        raise ConfigError(f"unknown method '{name}'; known: {', '.join(method_names())}")
    return spec, calibrated


def make_method(name: str, config: Any = None, **kwargs: Any) -> Fuser:
    """Instantiate a method by registry name (imports its module now, not before)."""
    spec, calibrated = resolve(name)
    module_name, cls_name = spec.target.split(":")
    module = importlib.import_module(module_name)
    cls = getattr(module, cls_name)
    if spec.has_uncalibrated:
        kwargs.setdefault("calibrated", calibrated)
    fuser = cls(config, **kwargs)
    fuser.name = name
    return fuser
