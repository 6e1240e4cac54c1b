"""EVO's per-frame noise as it grows with the step, per camera: ``sigma = floor + frac |step|``.

A visual odometry's error per frame is not one constant. A still camera jitters by a floor
(pixel noise), and a moving one errs in proportion to how far the image moved (the flow's
relative error): the odometry noise models of robot_localization's ``twist`` covariance and of
wheel odometry (error per metre travelled) have the same form. One pooled sigma, which is what
:func:`~baselines.calibration.hand_eye.evo_noise_levels` gives, over-trusts the fast steps and
under-trusts the slow ones, and it is the same for a good camera and a poor one.

:func:`fit_evo_step_noise` fits, per camera and for rotation and translation apart, the floor
and the fraction by maximum likelihood of the per-frame residuals against the ground truth
(``dT_gt^-1 dT_evo`` in the body frame, each axis ``N(0, sigma^2)``), trimmed at
``trim_sigma`` (the wrong matches and relocalizations are not noise) and refitted until the
trimmed set stops changing; the step is the *measured* increment's norm, which is what a fuser
knows at run time. A camera with fewer than ``min_steps`` residuals, or one unseen in training,
gets the fit pooled over all cameras.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize

from fusionlab.geometry import Pose
from fusionlab.types import Recording

from .hand_eye import increment_errors
from .robust import _MAD_TO_SIGMA

__all__ = ["StepNoise", "EvoStepNoise", "fit_evo_step_noise", "DriftWalk", "EvoDrift",
           "fit_evo_drift", "fit_evo_models", "image_travel"]


@dataclass(frozen=True)
class StepNoise:
    """One component's per-axis sigma, ``floor + frac * step`` (step: the increment's norm, m
    or rad), fitted on ``n`` residual steps of which the fraction ``trimmed`` was left out."""

    floor: float
    frac: float
    n: int = 0
    trimmed: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.floor) and self.floor > 0.0
                and math.isfinite(self.frac) and self.frac >= 0.0):
            raise ValueError(f"StepNoise: floor > 0 and frac >= 0, got {self.floor!r}, "
                             f"{self.frac!r}")

    def sigma(self, step: np.ndarray) -> np.ndarray:
        return self.floor + self.frac * np.asarray(step, dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {"floor": self.floor, "frac": self.frac, "n": self.n, "trimmed": self.trimmed}


@dataclass(frozen=True)
class EvoStepNoise:
    """Per camera: the rotation (rad) and translation (m) :class:`StepNoise` of EVO's
    per-frame body increments; ``pooled`` for a camera it has no fit of."""

    rot: Mapping[str, StepNoise]
    trans: Mapping[str, StepNoise]
    pooled: tuple[StepNoise, StepNoise]  #: (rotation, translation) over every camera
    config: Mapping[str, Any] = field(default_factory=dict)

    def sigmas(self, camera: str, rotvec: np.ndarray, trans_m: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Per increment (rows of ``rotvec`` (n, 3) and ``trans_m`` (n, 3), the measured body
        increments): the per-axis 1-sigma of its rotation (rad) and translation (m)."""
        r = self.rot.get(camera, self.pooled[0])
        t = self.trans.get(camera, self.pooled[1])
        return (r.sigma(np.linalg.norm(np.asarray(rotvec, dtype=np.float64), axis=1)),
                t.sigma(np.linalg.norm(np.asarray(trans_m, dtype=np.float64), axis=1)))

    def to_dict(self) -> dict[str, Any]:
        return {"rot": {c: s.to_dict() for c, s in self.rot.items()},
                "trans": {c: s.to_dict() for c, s in self.trans.items()},
                "pooled": {"rot": self.pooled[0].to_dict(), "trans": self.pooled[1].to_dict()},
                "config": dict(self.config)}


def _fit_component(e: np.ndarray, step: np.ndarray, trim_sigma: float, max_rounds: int
                   ) -> StepNoise:
    """Trimmed maximum likelihood of ``e`` (n, 3), each axis ``N(0, (a + b step)^2)``, over
    log a and log b (both positive)."""
    e = np.asarray(e, dtype=np.float64)
    step = np.asarray(step, dtype=np.float64)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(step)
    e, step = e[ok], step[ok]
    n = len(e)
    e2 = (e * e).sum(axis=1)
    # the first trim against the pooled robust sigma, wide (a fast step's noise is a few
    # times the median's, a wrong match a hundred times); each round starts afresh (at a
    # fraction near zero the gradient in log b vanishes: a start there would stay)
    pooled = _MAD_TO_SIGMA * float(np.median(np.abs(e))) + 1e-15
    keep = (np.abs(e) <= 10.0 * pooled).all(axis=1)
    x = np.zeros(2)
    for _ in range(max_rounds):
        ee, ss = e2[keep], step[keep]
        x0 = np.log([pooled, max(pooled / max(float(np.median(ss)), 1e-12), 1e-6)])

        def nll(x: np.ndarray, ee: np.ndarray = ee, ss: np.ndarray = ss
                ) -> tuple[float, np.ndarray]:
            a, b = math.exp(x[0]), math.exp(x[1])
            sig = a + b * ss
            f = float(np.sum(3.0 * np.log(sig) + 0.5 * ee / sig ** 2))
            d = 3.0 / sig - ee / sig ** 3  # d f / d sig
            return f, np.array([float(np.sum(d)) * a, float(np.sum(d * ss)) * b])

        x = minimize(nll, x0, jac=True, method="L-BFGS-B",
                     bounds=[(-40.0, 5.0), (-30.0, 5.0)]).x
        sig = math.exp(x[0]) + math.exp(x[1]) * step
        new = (np.abs(e) <= trim_sigma * sig[:, None]).all(axis=1)
        if np.array_equal(new, keep):
            break
        keep = new
    return StepNoise(float(math.exp(x[0])), float(math.exp(x[1])), n,
                     float(1.0 - keep.mean()) if n else 0.0)


Errors = Sequence[tuple[str, Pose, Pose]]  #: what :func:`increment_errors` yields, kept


def fit_evo_step_noise(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                       scale: Mapping[str, float], *, trim_sigma: float = 5.0,
                       min_steps: int = 200, max_rounds: int = 6,
                       errors: Errors | None = None) -> EvoStepNoise:
    """The module's fit on training ``recordings`` (ground truth at the camera frames) through
    the hand-eye ``T_BC`` and EVO ``scale`` of each camera (``errors``: their
    :func:`increment_errors`, when already computed). Raises ``ValueError`` when no recording
    has a tracked step."""
    by_cam: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
    if errors is None:
        errors = list(increment_errors(recordings, T_BC, scale))
    for cam, err, meas in errors:
        by_cam.setdefault(cam, []).append((err.rotation.as_rotvec(), err.translation,
                                           np.linalg.norm(meas.rotation.as_rotvec(), axis=1),
                                           np.linalg.norm(meas.translation, axis=1)))
    if not by_cam:
        raise ValueError("fit_evo_step_noise: no tracked EVO step in the training recordings")

    def stack(parts: list[tuple[np.ndarray, ...]]) -> list[np.ndarray]:
        return [np.concatenate([p[i] for p in parts]) for i in range(4)]

    def fit(parts: list[tuple[np.ndarray, ...]]) -> tuple[StepNoise, StepNoise]:
        er, et, sr, st = stack(parts)
        return (_fit_component(er, sr, trim_sigma, max_rounds),
                _fit_component(et, st, trim_sigma, max_rounds))

    pooled = fit([p for parts in by_cam.values() for p in parts])
    rot: dict[str, StepNoise] = {}
    trans: dict[str, StepNoise] = {}
    for cam, parts in sorted(by_cam.items()):
        if sum(len(p[0]) for p in parts) >= min_steps:
            rot[cam], trans[cam] = fit(parts)
    return EvoStepNoise(rot, trans, pooled, {"trim_sigma": trim_sigma, "min_steps": min_steps})


# ---- EVO's drift: a slowly wandering bias per metre of image travel -------------------------


def image_travel(rotvec: np.ndarray, trans_m: np.ndarray, depth_m: float) -> np.ndarray:
    """(n,) how far the image moved in each increment: ``|dp| + depth |dtheta|`` (a turn by
    ``dtheta`` sweeps the view over a wall ``depth`` away as far as a shift by ``depth
    dtheta``), m."""
    return (np.linalg.norm(np.asarray(trans_m, dtype=np.float64), axis=1)
            + depth_m * np.linalg.norm(np.asarray(rotvec, dtype=np.float64), axis=1))


@dataclass(frozen=True)
class DriftWalk:
    """A bias per metre of image travel (m/m, per axis): its spread at a recording's start
    (``prior``) and its random walk (``walk``, per sqrt(m) of travel)."""

    prior: float
    walk: float

    def to_dict(self) -> dict[str, float]:
        return {"prior": self.prior, "walk": self.walk}


@dataclass(frozen=True)
class EvoDrift:
    """Per camera: EVO's translation drift, ``l_k b_k`` added to increment ``k`` (``l_k`` its
    image travel, :func:`image_travel` at ``depth_m``; ``b`` per axis a random walk in the
    travel, :class:`DriftWalk`); ``pooled`` for a camera it has no fit of."""

    trans: Mapping[str, DriftWalk]
    pooled: DriftWalk
    depth_m: float
    config: Mapping[str, Any] = field(default_factory=dict)

    def of(self, camera: str) -> DriftWalk:
        return self.trans.get(camera, self.pooled)

    def to_dict(self) -> dict[str, Any]:
        return {"trans": {c: w.to_dict() for c, w in self.trans.items()},
                "pooled": self.pooled.to_dict(), "depth_m": self.depth_m,
                "config": dict(self.config)}


def _windows(e: np.ndarray, lt: np.ndarray, var: np.ndarray, window: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per window of ``window`` consecutive steps: the least-squares bias ``b`` of
    ``e = l b + noise`` (3,), its noise variance per axis, and the window's travel."""
    n = len(e) // window
    b, v, L = [], [], []
    for w in range(n):
        s = slice(w * window, (w + 1) * window)
        ll = lt[s]
        den = float(np.sum(ll * ll))
        if den <= 0.0:
            continue
        b.append((ll[:, None] * e[s]).sum(axis=0) / den)
        v.append(float(np.sum(ll * ll * var[s])) / den ** 2)
        L.append(float(np.sum(ll)))
    return np.array(b).reshape(-1, 3), np.array(v), np.array(L)


def _drift_component(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], window: int
                     ) -> DriftWalk:
    """Moments of the windows' biases: their mean square less their noise is the spread,
    the mean square of consecutive windows' difference less both noises, per metre of the
    travel between the windows' centres, the walk."""
    sq, noise, dsq, dnoise, dl = [], [], [], [], []
    for e, lt, var in parts:
        b, v, L = _windows(e, lt, var, window)
        if not len(b):
            continue
        sq.append((b * b).mean(axis=1))
        noise.append(v)
        if len(b) > 1:
            dsq.append(((b[1:] - b[:-1]) ** 2).mean(axis=1))
            dnoise.append(v[1:] + v[:-1])
            dl.append(0.5 * (L[1:] + L[:-1]))
    if not sq:
        return DriftWalk(1e-3, 1e-3)
    prior2 = float(np.mean(np.concatenate(sq)) - np.mean(np.concatenate(noise)))
    walk2 = 0.0
    if dsq:
        walk2 = float((np.sum(np.concatenate(dsq)) - np.sum(np.concatenate(dnoise)))
                      / np.sum(np.concatenate(dl)))
    # a floor: a bias the data cannot tell from zero still gets a little room to move
    floor = 1e-6
    return DriftWalk(math.sqrt(max(prior2, floor ** 2)), math.sqrt(max(walk2, floor ** 2)))


def fit_evo_drift(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                  scale: Mapping[str, float], steps: EvoStepNoise, *, depth_m: float = 0.03,
                  window: int = 100, trim_sigma: float = 5.0, min_windows: int = 4,
                  errors: Errors | None = None) -> EvoDrift:
    """EVO's translation drift per camera from the per-frame residuals against the ground
    truth (those of :func:`fit_evo_step_noise`, whose fit ``steps`` gives each step's noise):
    in windows of ``window`` tracked steps, the bias per metre of travel by least squares;
    over the windows, its spread and its walk by moments (:func:`_drift_component`). Steps
    whose residual lies beyond ``trim_sigma`` of the step noise (wrong matches) are left out.
    ``depth_m``: the distance to the wall that turns a rotation into image travel (30 mm: an
    insufflated stomach's wall lies 20-40 mm from the capsule). ``errors``: as for
    :func:`fit_evo_step_noise`."""
    by_cam: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    if errors is None:
        errors = list(increment_errors(recordings, T_BC, scale))
    for cam, err, meas in errors:
        rv, tr = meas.rotation.as_rotvec(), meas.translation
        sr, st = steps.sigmas(cam, rv, tr)
        er, et = err.rotation.as_rotvec(), err.translation
        ok = ((np.abs(er) <= trim_sigma * sr[:, None]).all(axis=1)
              & (np.abs(et) <= trim_sigma * st[:, None]).all(axis=1))
        lt = image_travel(rv, tr, depth_m)
        by_cam.setdefault(cam, []).append((et[ok], lt[ok], st[ok] ** 2))
    if not by_cam:
        raise ValueError("fit_evo_drift: no tracked EVO step in the training recordings")
    pooled = _drift_component([p for parts in by_cam.values() for p in parts], window)
    trans = {cam: _drift_component(parts, window) for cam, parts in sorted(by_cam.items())
             if sum(len(p[0]) // window for p in parts) >= min_windows}
    return EvoDrift(trans, pooled, depth_m, {"window": window, "trim_sigma": trim_sigma})


def fit_evo_models(recordings: Sequence[Recording], T_BC: Mapping[str, Pose],
                   scale: Mapping[str, float], *, steps: EvoStepNoise | None = None,
                   drift: bool = True) -> tuple[EvoStepNoise, EvoDrift | None]:
    """EVO's per-step noise (:func:`fit_evo_step_noise`; ``steps`` when already given) and,
    with ``drift``, its drift (:func:`fit_evo_drift`, at that noise), from one pass of the
    per-frame residuals against the ground truth shared by both fits."""
    errors = list(increment_errors(recordings, T_BC, scale))
    if steps is None:
        steps = fit_evo_step_noise(recordings, T_BC, scale, errors=errors)
    return steps, (fit_evo_drift(recordings, T_BC, scale, steps, errors=errors) if drift
                   else None)
