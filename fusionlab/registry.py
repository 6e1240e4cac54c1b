"""Method registry: names mapped to lazily imported classes.

Importing this module imports no estimator (nor torch, gtsam or filterpy): a method's module is
imported only when the method is made. Classical fused methods come in two modes; the plain name
is calibrated and the suffix ``-uncalibrated`` gives identity extrinsics, nominal lever arm and
axis, and raw clocks (docs/architecture.md, section 5). The suffix ``-unanchored`` (calibrated
mode) runs a method without the initial pose the protocol grants every method
(:attr:`fusionlab.fuser.Fuser.anchored`): a sensitivity variant in group
``classical-unanchored``, which the claims never pick as "the best classical fuser". The
self-calibrating fusers (``ekf-selfcal``, ``graph-batch-selfcal``, group ``classical-selfcal``)
have no modes: they fit no calibration and estimate it with the pose from the design values
(docs/conventions.md, "Self-calibration").
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError
from .fuser import Fuser

__all__ = ["MethodSpec", "METHODS", "method_names", "make_method", "resolve",
           "UNCALIBRATED_SUFFIX", "UNANCHORED_SUFFIX", "UNANCHORED_GROUP", "SELFCAL_GROUP"]

UNCALIBRATED_SUFFIX = "-uncalibrated"
UNANCHORED_SUFFIX = "-unanchored"
UNANCHORED_GROUP = "classical-unanchored"
#: The self-calibrating classical fusers (``-selfcal``): no calibration step, no ground truth;
#: the classical side of the claims' "no calibration" comparison
SELFCAL_GROUP = "classical-selfcal"


@dataclass(frozen=True)
class MethodSpec:
    """Where a method lives and whether it has an uncalibrated mode."""

    name: str
    target: str  #: "module:Class"
    description: str
    has_uncalibrated: bool = False
    group: str = "classical"
    #: whether the registry offers ``<name>-unanchored`` (run without the initial pose)
    has_unanchored: bool = False


METHODS: dict[str, MethodSpec] = {
    s.name: s
    for s in (
        MethodSpec("evo-only", "baselines.single:EvoOnly",
                   "EVO through the calibrated hand-eye transform, anchored at the first pose",
                   group="single-sensor"),
        MethodSpec("magnetic-only", "baselines.single:MagneticOnly",
                   "5-DoF magnetic localization mapped into W (direction only)",
                   group="single-sensor"),
        MethodSpec("ekf", "baselines.filters:EKF", "error-state EKF on SE(3) (filterpy)", True,
                   has_unanchored=True),
        MethodSpec("ukf", "baselines.filters:UKF", "manifold-aware UKF on SE(3) (filterpy)", True),
        MethodSpec("graph-batch", "baselines.graph:GraphBatch",
                   "GTSAM factor graph, Levenberg-Marquardt batch smoother", True,
                   has_unanchored=True),
        MethodSpec("graph-isam2", "baselines.graph:GraphISAM2",
                   "GTSAM factor graph, causal iSAM2", True, has_unanchored=True),
        MethodSpec("ekf-selfcal", "baselines.filters:EKFSelfCal",
                   "error-state EKF estimating hand-eye, scale, array pose, lever arm, axis and "
                   "clock offset online from the design values (no calibration, no ground truth)",
                   group=SELFCAL_GROUP),
        MethodSpec("graph-batch-selfcal", "baselines.graph:GraphBatchSelfCal",
                   "factor graph with the calibration as variables: the lab's hand-eye, scale, "
                   "lever arm, axis and clocks from the training recordings' streams, then "
                   "refined with the pose on each recording (no calibration step, no ground "
                   "truth)", group=SELFCAL_GROUP),
        MethodSpec("endo-vmfusenet", "deep.fuser:EndoVMFuseNet",
                   "the paper's multi-rate LSTM network (PyTorch), given the initial pose every "
                   "method gets", group="deep"),
        MethodSpec("endo-vmfusenet-anchored", "deep.fuser:EndoVMFuseNetAnchored",
                   "the network beyond the paper: anchored at the initial pose, magnetic skip, "
                   "per-camera extrinsics learnt in the network", group="deep"),
        MethodSpec("endo-vmfusenet-unanchored", "deep.fuser:EndoVMFuseNetUnanchored",
                   "the paper's network without the initial pose (sensitivity variant)",
                   group="deep"),
    )
}


def method_names(*, include_uncalibrated: bool = True, include_unanchored: bool = True
                 ) -> list[str]:
    """Every registry name, calibrated modes first, then uncalibrated, then unanchored."""
    names = list(METHODS)
    if include_uncalibrated:
        names += [n + UNCALIBRATED_SUFFIX for n, s in METHODS.items() if s.has_uncalibrated]
    if include_unanchored:
        names += [n + UNANCHORED_SUFFIX for n, s in METHODS.items() if s.has_unanchored]
    return names


def resolve(name: str) -> tuple[MethodSpec, bool]:
    """(spec, calibrated) for a registry name, or a ConfigError listing the known names."""
    spec, calibrated, _ = resolve_mode(name)
    return spec, calibrated


def resolve_mode(name: str) -> tuple[MethodSpec, bool, bool]:
    """(spec, calibrated, anchored) for a registry name, or a ConfigError naming the known."""
    base, calibrated, anchored = name, True, True
    if name in METHODS:  # a registered name that happens to end in a suffix is itself
        return METHODS[name], True, True
    if name.endswith(UNCALIBRATED_SUFFIX):
        base, calibrated = name[: -len(UNCALIBRATED_SUFFIX)], False
    elif name.endswith(UNANCHORED_SUFFIX):
        base, anchored = name[: -len(UNANCHORED_SUFFIX)], False
    spec = METHODS.get(base)
    if spec is None or (not calibrated and not spec.has_uncalibrated) or \
            (not anchored and not spec.has_unanchored):
        raise ConfigError(f"unknown method '{name}'; known: {', '.join(method_names())}")
    return spec, calibrated, anchored


def group_of(name: str) -> str:
    """The report group of a registry name (``classical-unanchored`` for the unanchored modes)."""
    spec, _, anchored = resolve_mode(name)
    return spec.group if anchored else UNANCHORED_GROUP


def make_method(name: str, config: Any = None, **kwargs: Any) -> Fuser:
    """Instantiate a method by registry name (imports its module now, not before)."""
    spec, calibrated, anchored = resolve_mode(name)
    module_name, cls_name = spec.target.split(":")
    module = importlib.import_module(module_name)
    cls = getattr(module, cls_name)
    if spec.has_uncalibrated:
        kwargs.setdefault("calibrated", calibrated)
    fuser = cls(config, **kwargs)
    fuser.name = name
    if not anchored:
        fuser.anchored = False
    return fuser
