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
(docs/conventions.md, "Self-calibration"); ``graph-batch-selfcal-registered`` (group
``classical-registered``) also anchors its training recordings at their first poses, which
registers the array in W, and is left out of the claims' comparisons. The tightly coupled
fusers (``ekf-tight``, ``graph-batch-tight``, group ``classical-tight``) update on the 64 raw
Hall readings
(docs/conventions.md, "Tightly coupled fusion"); they are *opt-in*: named with ``--methods``,
never in the default method list (:func:`method_names`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError
from .fuser import Fuser

__all__ = ["MethodSpec", "METHODS", "method_names", "make_method", "resolve",
           "UNCALIBRATED_SUFFIX", "UNANCHORED_SUFFIX", "UNANCHORED_GROUP", "SELFCAL_GROUP",
           "REGISTERED_GROUP", "TIGHT_GROUP"]

UNCALIBRATED_SUFFIX = "-uncalibrated"
UNANCHORED_SUFFIX = "-unanchored"
UNANCHORED_GROUP = "classical-unanchored"
#: The self-calibrating classical fusers (``-selfcal``): no calibration step, no ground truth;
#: the classical side of the claims' "no calibration" comparison
SELFCAL_GROUP = "classical-selfcal"
#: A self-calibrating fuser that also reads one ground-truth pose per training recording (the
#: array's registration in W from the anchors): reported beside the others, never the claims'
#: "no calibration" side nor their calibrated one
REGISTERED_GROUP = "classical-registered"
#: The tightly coupled classical fusers: their magnetic update is on the raw Hall readings
TIGHT_GROUP = "classical-tight"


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
    #: whether ``fusionlab compare`` runs it when no methods are named (False: only by name)
    in_default: bool = True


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
        MethodSpec("graph-batch-selfcal-registered", "baselines.graph:GraphBatchSelfCalRegistered",
                   "graph-batch-selfcal with the array's registration in W estimated too, from "
                   "each training recording anchored at its first pose (one ground-truth pose "
                   "per training recording, the anchor every test recording gets)",
                   group=REGISTERED_GROUP),
        MethodSpec("ekf-tight", "baselines.tight:EKFTight",
                   "error-state EKF updating on the 64 raw Hall readings (dipole plus octupole, "
                   "array calibration fitted on training data)", True, group=TIGHT_GROUP,
                   in_default=False),
        MethodSpec("graph-batch-tight", "baselines.tight:GraphBatchTight",
                   "GTSAM batch smoother with one custom factor per magnetic sample on its 64 raw "
                   "readings, from the ekf-tight estimate", True, group=TIGHT_GROUP,
                   in_default=False),
        MethodSpec("endo-vmfusenet", "deep.fuser:EndoVMFuseNet",
                   "the paper's multi-rate LSTM network (PyTorch), given the initial pose every "
                   "method gets", group="deep"),
        MethodSpec("endo-vmfusenet-anchored", "deep.fuser:EndoVMFuseNetAnchored",
                   "the network beyond the paper: anchored at the initial pose, magnetic skip, "
                   "per-camera extrinsics learnt in the network", group="deep"),
        MethodSpec("endo-vmfusenet-unanchored", "deep.fuser:EndoVMFuseNetUnanchored",
                   "the paper's network without the initial pose (sensitivity variant)",
                   group="deep"),
        MethodSpec("endo-vmfusenet-hall", "deep.fuser:EndoVMFuseNetHall",
                   "the paper's network (as endo-vmfusenet) reading the 64 raw Hall readings in "
                   "place of the solver's pose", group="deep", in_default=False),
    )
}


def method_names(*, include_uncalibrated: bool = True, include_unanchored: bool = True,
                 default_only: bool = False) -> list[str]:
    """Every registry name, calibrated modes first, then uncalibrated, then unanchored;
    ``default_only``: those ``fusionlab compare`` runs when none are named
    (:attr:`MethodSpec.in_default`)."""
    specs = {n: s for n, s in METHODS.items() if s.in_default or not default_only}
    names = list(specs)
    if include_uncalibrated:
        names += [n + UNCALIBRATED_SUFFIX for n, s in specs.items() if s.has_uncalibrated]
    if include_unanchored:
        names += [n + UNANCHORED_SUFFIX for n, s in specs.items() if s.has_unanchored]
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
        raise ConfigError(f"unknown method '{name}'; known: "
                          f"{', '.join(method_names())}")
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
