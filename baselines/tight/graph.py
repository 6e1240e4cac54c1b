"""``graph-batch-tight``: the batch factor graph with one factor per magnetic sample on its raw
readings.

The graph is ``graph-batch``'s (:mod:`baselines.graph`: the prior, EVO's between-factors, the
bridges and spans across tracking losses, the magnetic samples attached to their next frame with
EVO's motion compensated, the guard's take-backs with hindsight) with its magnetic position and
axis factors replaced: sample ``j`` on frame ``k`` is one ``gtsam.CustomFactor`` on ``X(k)``
whose error is its whitened readings' residual ``e_j = L^-1 (h(X(k)) - z_j)``
(:mod:`baselines.tight.model`; ``L L^T`` its readings' noise without the sensors the filter's
screen drops at the start, ``L`` one shared factor for every sample that keeps all of them),
Huber-robust on ``|e_j|`` at ``sqrt(chi2.ppf(0.999, 64))``. It starts from the loose
``graph-batch`` estimate (or ``ekf-tight``'s: ``GraphTightConfig.start``), Levenberg-Marquardt
solves it, and the readings are screened again at the solution and the graph solved again while
that screen changes (``rescreen``). Beyond ``graph-batch`` (session 15, docs/conventions.md,
"The tight graph's EVO noise" and "The background as one unknown"): each EVO increment
weighed by its own step's noise, per camera; EVO's translation drift as unknowns
(:mod:`baselines.tight.drift`); and the recording's uniform background field as one unknown
``G(0)`` that every magnetic factor shares, in place of the array's per-sample projection of
its patterns.

**Cost.** A custom factor is a Python callback per factor per linearization, and the model of
one sample (two field kernels over 64 sensors) costs as much as a thousand built-in factors.
So no factor evaluates its own model: the first callback at a new set of poses evaluates the
model of *every* sample at once (:class:`_Batch`: one vectorised call over all samples, their
Jacobians included, then one batched whitening) and each callback only looks its factor up,
valid while its own frame's pose is the one it was computed at (a factor depends on nothing
else). The Jacobian is the analytic one of the filter, in gtsam's tangent of ``Pose3``
(``T Exp(xi)``, translation in the body frame: ``d/d xi_t = d/dp R``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G, X
from scipy.stats import chi2

from fusionlab.fuser import Estimate, Fuser
from fusionlab.geometry import Pose
from fusionlab.options import config_from
from fusionlab.types import Recording

from ..calibration.evo_steps import EvoDrift, EvoStepNoise, fit_evo_models
from ..calibration.types import Calibration
from ..common import prepare
from ..graph.batch import _odometry_factors
from ..graph.config import GraphConfig, MagAssociation
from ..graph.consistency import consistent_frames
from ..graph.factors import _diag6, _Factors, _pose3, _poses_from_values
from ..graph.fuser import _trajectory
from ..graph.inputs import _first, graph_inputs, with_clock_verdicts
from .drift import DriftFactors, drift_factors
from .filter import EKFTight, TightConfig, _magnet, hall_usable
from .model import ArrayCalibration, HallModel

__all__ = ["GraphTightConfig", "GraphBatchTight", "TightGraph", "evo_spikes"]

#: Levenberg-Marquardt's damping: start, and the largest before giving up on a step
_LAMBDA0, _LAMBDA_MAX = 1e-5, 1e5
#: what :attr:`GraphTightConfig.start` may name
_STARTS = ("graph-batch", "ekf-tight")


@dataclass(frozen=True)
class GraphTightConfig(GraphConfig):
    """Options of ``graph-batch-tight``: the graph's (:class:`GraphConfig`; its magnetic
    sigma multipliers are unused: the readings' noise is the array calibration's),
    ``hall_noise_scale`` on that noise (None: the filter's; 1.0 on the benchmark's *validation*
    parts, the array fitted on the training parts, T RMSE pooled over the 20 parts 0.211 /
    0.215 / 0.222 / 0.242 mm at 1 / 1.25 / 1.5 / 2; an ``ekf-tight`` start keeps the
    filter's), ``robust_probability`` (the Huber threshold on a sample's whitened residual
    norm: ``sqrt(chi2.ppf(p, 64))``), ``spike_sigma`` (EVO's one-frame wrong matches too small
    for the physical-plausibility test, :func:`evo_spikes`), and ``filter``, the options of the
    ``ekf-tight`` start (:class:`~baselines.tight.filter.TightConfig`, a mapping of its fields
    or an instance), whose array calibration, bad-sensor screen and reading noise the graph
    shares."""

    hall_noise_scale: float | None = 1.0  #: None: the filter's
    #: the prior at a given initial pose (the protocol's: the ground truth at the first frame,
    #: which the bound takes as known): 30 um and 0.015 deg, against ``graph-batch``'s 0.1 mm
    #: and 0.05 deg. On the benchmark's validation parts (200 frames each, the array fitted on
    #: the training parts), T against the trained bound on seeds 0 / 1 / 2: 1.304 / 1.449 /
    #: 1.850x at 0.1 mm, 1.274 / 1.388 / 1.828x here, 1.277 / 1.383 / 1.828x at 10 um
    prior_trans_m: float = 3.0e-5
    prior_rot_rad: float = math.radians(0.015)
    robust_probability: float = 0.999
    filter: Any = None
    #: a one-frame EVO spike (:func:`evo_spikes`): a frame whose EVO pose leaves the midpoint of
    #: its neighbours' by more than this many EVO sigmas; None: none looked for
    spike_sigma: float | None = 20.0
    #: the span across a spike :func:`evo_spikes` found is EVO's own increment over two frames
    #: (its noise, no relocalization error: the spike's neighbours are one chain); False: as
    #: EVO's tracker judged the one-frame gap (a relocalization's error unless the increment
    #: continues the last twist, which a turning capsule's does not)
    spike_span_evo: bool = True
    #: the guard's clock tests (at most this many per recording, in order) weighed again by
    #: the whole graph: each one's verdict reversed and the graph solved again, the reversal
    #: kept when its final error (the negative log-likelihood) on the same readings of the
    #: samples both timings attach to a frame is lower by more than ``clock_llr_margin``
    #: (then solved once more with its own screen of the readings); 0: the guard's verdicts
    #: as they are
    clock_hypotheses: int = 4
    clock_llr_margin: float = 8.0
    #: each EVO increment's noise from its own step, per camera (sigma = floor + frac |step|,
    #: :mod:`baselines.calibration.evo_steps`, fitted on the training part) in place of the
    #: calibration's one pooled sigma. On the benchmark's validation parts, T against the
    #: trained bound on seeds 0 / 1 / 2: 1.274 / 1.388 / 1.828x pooled, 1.217 / 1.180 / 1.632x
    #: per step (R 1.081 / 1.274 / 1.363x -> 1.073 / 1.273 / 1.318x). A calibration given
    #: without its fit (``calibration=`` without ``evo_noise=``) keeps the pooled sigma.
    evo_step_noise: bool = True
    #: EVO's translation drift as unknowns (:mod:`baselines.tight.drift`): a bias per metre of
    #: image travel, one per ``drift_block`` frames, a random walk, its spread and walk per
    #: camera fitted on the training part (:func:`~baselines.calibration.evo_steps
    #: .fit_evo_drift`); needs ``evo_step_noise``. Validation T / R ratios on seeds 0 / 1 / 2
    #: (with the rate limit below): 1.216 / 1.181 / 1.591x and 1.063 / 1.256 / 1.261x without,
    #: 1.203 / 1.163 / 1.526x and 1.024 / 1.262 / 1.250x with it (the same at 10 frames a block)
    evo_drift: bool = True
    drift_block: int = 25
    #: EVO's fastest plausible turn (:class:`~baselines.common.EvoTrack`): 180 deg/s, not the
    #: loose fusers' 90, which the benchmark's ground truth itself exceeds (0.18 % of the
    #: frames of seed 0, up to 108 deg/s: real increments refused, the frames bridged). A wrong
    #: match (2-3 deg per axis) is left to the spike test (``spike_sigma``). Validation D ratio
    #: on seed 2: 1.490 -> 1.364x, R 1.365 -> 1.281x
    evo_max_rate_rad_s: float = math.radians(180.0)
    #: the recording's uniform background field as one unknown shared by all its samples
    #: (``G(0)``, 3 numbers, ``background_sd_T`` per component a loose prior), as the bound
    #: has it, in place of the array's per-sample near-projection of its three patterns
    #: (``ArrayCalibration.n_background``): the projection throws away, in every sample, the
    #: pose information along the patterns that hundreds of samples pin the field down with.
    #: The readings' nuisance is then the array's :attr:`~baselines.tight.model
    #: .ArrayCalibration.shared_nuisance` (the coil residual whole). On the validation parts,
    #: T / R / D against the trained bound on seeds 0 / 1 / 2: 1.203 / 1.163 / 1.526x, 1.024 /
    #: 1.262 / 1.250x, 1.115 / 1.551 / 1.356x projected; 1.099 / 1.077 / 1.230x, 0.843 / 1.155 /
    #: 1.015x, 0.882 / 1.450 / 0.888x shared
    background_unknown: bool = True
    background_sd_T: float = 1.0e-5
    #: where Levenberg-Marquardt starts: ``"graph-batch"``, the loose smoother on the 5-DoF
    #: solutions with this graph's options (its :class:`GraphConfig` fields) and calibration,
    #: or ``"ekf-tight"``, the tight filter (``filter``'s options). The tight graph's minimum
    #: is the same from either (the bench recording: the final errors 175 825.8 and 175 826.8
    #: after 3 and 4 iterations); the loose start costs 0.7 s where the filter's costs 2.8 s
    start: str = "graph-batch"
    #: the bad-sensor screen taken again at the solution (the readings predicted with its
    #: background) and the graph solved again from it, at most this many times, until the
    #: screen keeps what it kept: a start's screen judges every reading by a pose that may be
    #: a millimetre off (the loose start's), the solution's by one EVO and the readings agree on
    rescreen: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "filter", TightConfig.from_any(self.filter))
        if self.association is not MagAssociation.NEXT_FRAME:
            from fusionlab.errors import ConfigError

            raise ConfigError("graph-batch-tight attaches each sample to its next frame "
                              "(association next-frame)")
        if self.clock_hypotheses < 0 or not (math.isfinite(self.clock_llr_margin)
                                             and self.clock_llr_margin >= 0):
            from fusionlab.errors import ConfigError

            raise ConfigError("GraphTightConfig: clock_hypotheses >= 0 and clock_llr_margin "
                              f"finite and >= 0, got {self.clock_hypotheses!r}, "
                              f"{self.clock_llr_margin!r}")
        if self.start not in _STARTS or not (isinstance(self.rescreen, int)
                                             and self.rescreen >= 0):
            from fusionlab.errors import ConfigError

            raise ConfigError(f"GraphTightConfig: start one of {', '.join(_STARTS)} and "
                              f"rescreen an integer >= 0, got {self.start!r}, "
                              f"{self.rescreen!r}")
        if not (isinstance(self.drift_block, int) and self.drift_block >= 1
                and math.isfinite(self.background_sd_T) and self.background_sd_T > 0):
            from fusionlab.errors import ConfigError

            raise ConfigError("GraphTightConfig: drift_block an integer >= 1 and "
                              "background_sd_T finite and > 0, got "
                              f"{self.drift_block!r}, {self.background_sd_T!r}")

    @classmethod
    def from_any(cls, config: Any) -> GraphTightConfig:  # noqa: D102
        return config_from(cls, config, "GraphTightConfig")

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["filter"] = self.filter.to_dict()
        return d


class _Batch:
    """Every magnetic factor's whitened residual and Jacobian, evaluated all at once at the
    poses of the last :class:`gtsam.Values` seen, and looked up by each factor."""

    def __init__(self, model: HallModel, frames: np.ndarray, levers: np.ndarray,
                 axes: np.ndarray, z: np.ndarray, used: np.ndarray, weight: np.ndarray,
                 background: np.ndarray | None = None) -> None:
        self.model = model
        #: (K_sensors, 3) the readings' patterns of a uniform field (the sensitivity vectors),
        #: when the background is an unknown of the graph (``G(0)``); None: it is not
        self.Gb = background
        self.frames, self.levers, self.axes = frames, levers, axes
        self.k = model.array.n_sensors
        self.z = np.where(used, z, 0.0)
        self.used = used
        self.sqrt_w = np.sqrt(weight)
        self.L_full = model.whitener
        # one whitening for every sample that keeps all its sensors, its own for the others
        self.special = np.flatnonzero(~used.all(axis=1))
        self.L_special = np.zeros((len(self.special), self.k, self.k))
        for i, j in enumerate(self.special.tolist()):
            u = used[j]
            self.L_special[i][np.ix_(u, u)] = _inverse_factor(model.R_z[np.ix_(u, u)])
        self.R: np.ndarray | None = None  # (K, 3, 3) the poses the cache was computed at
        self.p: np.ndarray | None = None
        self.e: np.ndarray | None = None  # (K, 64) whitened residuals
        self.J: np.ndarray | None = None  # (K, 64, 6) in gtsam's Pose3 tangent
        #: (K, 64, 3) d e / d background: the residual is linear in it, so a constant
        self.Jg: np.ndarray | None = None
        if background is not None:
            Gu = np.where(used[:, :, None], background[None], 0.0)
            Jg = np.broadcast_to(self.L_full @ background, Gu.shape).copy()
            if len(self.special):
                Jg[self.special] = self.L_special @ Gu[self.special]
            self.Jg = Jg * self.sqrt_w[:, None, None]
        self.evaluations = 0
        self.seconds = 0.0

    def at(self, j: int, pose: gtsam.Pose3, values: gtsam.Values, jacobian: bool
           ) -> tuple[np.ndarray, np.ndarray | None]:
        """Factor ``j``'s whitened residual (and Jacobian) at ``pose``, evaluating every
        factor at ``values`` first when its cache was computed elsewhere."""
        t = pose.translation()
        p = self.p
        # the pose it was computed at: its translation, bit for bit (a Levenberg-Marquardt
        # step that left a pose's translation exactly as it was and turned it, or moved the
        # background alone, is not a case a dense linear solve produces; the rotation's
        # conversion, or the background's look-up, would double the cost)
        if p is None or t[0] != p[j, 0] or t[1] != p[j, 1] or t[2] != p[j, 2]:
            self._evaluate(values)
        assert self.e is not None and self.J is not None
        return self.e[j], (self.J[j] if jacobian else None)

    def _evaluate(self, values: gtsam.Values) -> None:
        """Every factor's residual and Jacobian at ``values``: the Jacobian even for an error
        alone, since Levenberg-Marquardt linearizes at the poses whose error it accepted, and
        one model pass then serves both."""
        t0 = time.perf_counter()
        a = gtsam.utilities.extractPose3(values)  # (N, 12): R row-major, t, in key order
        R = a[self.frames, :9].reshape(-1, 3, 3)
        p = a[self.frames, 9:12]
        h, H, _ = self.model.linearize(R, p, self.levers, self.axes)
        r = h - self.z
        if self.Gb is not None:
            r = r + self.Gb @ values.atVector(G(0))
        r = np.where(self.used, r, 0.0)
        e = r @ self.L_full.T
        sp = self.special
        if len(sp):
            e[sp] = (self.L_special @ r[sp][:, :, None])[:, :, 0]
        self.e = e * self.sqrt_w[:, None]
        H = np.where(self.used[:, :, None], H, 0.0)
        # gtsam's Pose3 tangent (omega, v): T Exp(xi), dp_W = R v
        Hg = np.concatenate([H[:, :, :3], H[:, :, 3:] @ R], axis=2)
        J = self.L_full @ Hg
        if len(sp):
            J[sp] = self.L_special @ Hg[sp]
        self.J = J * self.sqrt_w[:, None, None]
        self.R, self.p = R, p
        self.evaluations += 1
        self.seconds += time.perf_counter() - t0


def _inverse_factor(R: np.ndarray) -> np.ndarray:
    """``L^-1`` with ``L L^T = R`` (Cholesky): ``L^-1 r`` is white."""
    return np.linalg.inv(np.linalg.cholesky(R))


class GraphBatchTight(Fuser):
    """``graph-batch-tight`` (module docstring). ``GraphBatchTight(config, calibrated=True)
    .fit(train).estimate(rec.stripped(), initial_pose=T0)``; ``calibration=`` and ``array=``
    inject both calibrations (no fitting), ``evo_noise=`` and ``evo_drift=`` EVO's per-step
    noise and drift (:class:`~baselines.calibration.evo_steps.EvoStepNoise`,
    :class:`~baselines.calibration.evo_steps.EvoDrift`; None: the calibration's pooled sigma,
    no drift). ``fit(train)`` fits what was not injected: with both calibrations injected,
    EVO's noise and drift alone (through the injected hand-eye and scale)."""

    name = "graph-batch-tight"
    causal = False
    raw_streams = ("hall",)

    def __init__(self, config: GraphTightConfig | Mapping[str, Any] | None = None, *,
                 calibrated: bool = True, calibration: Calibration | None = None,
                 array: ArrayCalibration | None = None,
                 evo_noise: EvoStepNoise | None = None, evo_drift: EvoDrift | None = None
                 ) -> None:
        super().__init__(GraphTightConfig.from_any(config))
        self._filter = EKFTight(self.config.filter, calibrated=calibrated,
                                calibration=calibration, array=array, evo_noise=evo_noise,
                                evo_drift=evo_drift)
        self._filter.fits_evo = False  # the graph fits EVO's models for both (``_fit``)
        self.calibrated = self._filter.calibrated
        self._fitted = self._filter._fitted
        #: EVO's per-step noise (fitted on the training part when calibrated and
        #: ``evo_step_noise``); None: the calibration's pooled sigma
        self.evo_noise = evo_noise
        #: EVO's drift (fitted with :attr:`evo_noise` when ``evo_drift``); None: none modelled
        self.evo_drift = evo_drift
        self._evo_injected = (evo_noise is not None, evo_drift is not None)

    @property
    def calibration(self) -> Calibration | None:
        return self._filter.calibration

    @property
    def array(self) -> ArrayCalibration | None:
        return self._filter.array

    def _fit(self, train: list[Recording]) -> None:
        self._filter.fit(train)
        calib = self.calibration
        cfg = self.config
        if not (cfg.evo_step_noise and self.calibrated and calib is not None):
            return
        fit_drift = cfg.evo_drift and not self._evo_injected[1]
        if not self._evo_injected[0] or fit_drift:
            self.evo_noise, drift = fit_evo_models(
                train, calib.T_BC, calib.evo_scale,
                steps=self.evo_noise if self._evo_injected[0] else None, drift=fit_drift)
            if fit_drift:
                self.evo_drift = drift
        # the ekf-tight start's
        self._filter.evo_noise, self._filter.evo_drift = self.evo_noise, self.evo_drift

    def build(self, recording: Recording, initial_pose: Pose | None, *,
              flip: Collection[int] = (), prior: TightGraph | None = None,
              same_readings: bool = False, at: gtsam.Values | None = None,
              used: np.ndarray | None = None) -> TightGraph:
        """The graph of a (stripped) recording and its start (:attr:`GraphTightConfig.start`),
        the odometry factors of ``graph-batch``, one custom factor per magnetic sample.
        ``flip``: the guard's clock tests (by index) whose final verdict is taken reversed;
        ``prior``: a graph of the same recording whose start, EVO spikes, readings and pass
        over the frames (:func:`~baselines.graph.inputs.with_clock_verdicts`) this one reuses,
        and with ``same_readings`` the readings each of its samples kept (for errors to
        compare); ``at``: a solution of ``prior`` (its clock verdicts) the graph starts from
        and screens the readings at, in place of the start; ``used``: that screen, when it
        was taken already (:func:`_screen_at`)."""
        t0 = time.perf_counter()
        cfg = self.config
        array = self.array
        assert self.calibration is not None and array is not None
        # the lever arm and axis of the raw-reading fit
        calib = self.calibration.with_(p_BM_m=array.p_BM_m, m_B=array.m_B)
        if prior is not None:
            recording, spikes, start = prior.recording, prior.spikes, prior.start
        else:
            spikes: tuple[int, ...] = ()
            if cfg.spike_sigma is not None:
                recording, spikes = evo_spikes(recording,
                                               *cfg.evo_sigmas(self.calibration.noise),
                                               cfg.spike_sigma)
            start = self._start(recording, initial_pose, calib)
        t_filter = time.perf_counter() - t0 if prior is None else prior.seconds_filter
        if cfg.smoother_bridge_speed_m_s is not None:
            cfg = dataclasses.replace(cfg, bridge_speed_m_s=cfg.smoother_bridge_speed_m_s)
        if at is not None:
            assert prior is not None
            values_z, inp = prior.readings, prior.inputs
        elif prior is not None:  # the same pass over the frames, other clock verdicts
            values_z = prior.readings
            inp = with_clock_verdicts(prior.inputs, flip)
        else:
            prep = prepare(recording, calib)
            # a stuck sensor's whole run masked, its first readings too: the graph has
            # hindsight
            values_z, usable = hall_usable(recording, self.config.filter.stuck_sensor_run,
                                           hindsight=True)
            prep = dataclasses.replace(prep, mag=dataclasses.replace(
                prep.mag, valid=prep.mag.valid & usable))
            inp = graph_inputs(prep, cfg, hindsight=True, flip=flip)
        if cfg.spike_span_evo and spikes:
            inp = _spike_spans(inp, spikes)
        f = _Factors(cfg, calib)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.add(f.prior(initial_pose, _first(inp))[0])
        n = len(inp)
        if at is None:
            R0 = start.trajectory.rotations.as_matrix()
            p0 = np.asarray(start.trajectory.positions_m)
        else:
            R0, p0 = _poses_from_values(at, n)
        for i in range(n):
            values.insert(X(i), gtsam.Pose3(gtsam.Rot3(R0[i]), p0[i]))
        steps = self._evo_sigmas(recording, inp)
        drift = self.evo_drift if (steps is not None and cfg.evo_drift) else None
        plain: list[int] = []
        for fr, factor, _ in _odometry_factors(f, inp):
            if drift is not None and fr.inc_valid and fr.span is None:
                plain.append(fr.i)
                continue
            if steps is not None and fr.inc_valid and fr.span is None:  # EVO's own increment
                factor = gtsam.BetweenFactorPose3(
                    X(fr.i - 1), X(fr.i), _pose3(fr.rotvec, fr.trans),
                    f.evo_noise(_diag6(steps[0][fr.i], steps[1][fr.i])))
            graph.add(factor)
        drifts = None
        if drift is not None:  # set only with the per-step sigmas
            assert steps is not None
            drifts = drift_factors(graph, values, inp, np.array(plain, dtype=np.int64),
                                   steps[0], steps[1], drift, recording.meta.camera,
                                   cfg.drift_block, f.evo_noise(gtsam.noiseModel.Unit.Create(6)),
                                   start=at)
        fcfg = self.config.filter
        scale = fcfg.hall_noise_scale if cfg.hall_noise_scale is None else cfg.hall_noise_scale
        shared_bg = cfg.background_unknown
        model = HallModel((array.without_background() if shared_bg else array)
                          .with_(magnet=_magnet(fcfg)), scale)
        z = values_z[inp.mag_index] if len(inp.mag_index) else np.zeros((0, array.n_sensors))
        if used is None:
            used = _screen_at(model, fcfg, inp, z, R0, p0,
                              array.vectors_W if shared_bg else None, at)
        if prior is not None and same_readings:  # the prior's readings: comparable errors
            used = _same_readings(used, inp.mag_index, prior.used, prior.inputs.mag_index)
        keep = used.sum(axis=1) >= fcfg.min_sensors
        batch = _Batch(model, inp.mag_frame[keep], inp.lever_B[keep], inp.axis_B[keep],
                       z[keep], used[keep], inp.weight[keep],
                       array.vectors_W if shared_bg else None)
        if shared_bg:
            values.insert(G(0), at.atVector(G(0)) if at is not None and at.exists(G(0))
                          else np.zeros(3))
            graph.add(gtsam.PriorFactorVector(G(0), np.zeros(3), gtsam.noiseModel.Isotropic
                                              .Sigma(3, cfg.background_sd_T)))
        k = array.n_sensors
        huber = math.sqrt(float(chi2.ppf(cfg.robust_probability, k)))
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber),
                                               gtsam.noiseModel.Unit.Create(k))
        factors = [_factor(noise, batch, j, int(frame), shared_bg)
                   for j, frame in enumerate(batch.frames.tolist())]
        for fac in factors:
            graph.add(fac)
        return TightGraph(graph, values, batch, factors, inp, calib, start, keep, used,
                          t_filter, spikes, recording, tuple(sorted(flip)), values_z, drifts)

    def _start(self, recording: Recording, initial_pose: Pose | None, calib: Calibration
               ) -> Estimate:
        """The estimate the graph starts from (:attr:`GraphTightConfig.start`); ``calib``:
        the graph's calibration, the loose start's too."""
        if self.config.start == "ekf-tight":
            return self._filter._estimate(recording, initial_pose)
        from ..graph import GraphBatch

        loose = {f.name: getattr(self.config, f.name) for f in dataclasses.fields(GraphConfig)}
        return GraphBatch(loose, calibration=calib)._estimate(recording, initial_pose)

    def _evo_sigmas(self, recording: Recording, inp: Any
                    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Per frame: the 1-sigma (rotation rad, translation m) of EVO's increment into it
        from its own step (:attr:`evo_noise`), times ``evo_sigma_scale``; None: the pooled."""
        if self.evo_noise is None or not self.config.evo_step_noise:
            return None
        r, t = self.evo_noise.sigmas(recording.meta.camera, inp.inc_rotvec, inp.inc_trans_m)
        k = self.config.evo_sigma_scale
        return k * r, k * t

    def _solve(self, tg: TightGraph, initial_pose: Pose | None
               ) -> tuple[TightGraph, gtsam.Values, int, float, float, int]:
        """``tg`` solved, its readings screened again at the solution and solved again from it
        while the screen changes (at most ``rescreen`` times): ``(the graph solved last, its
        solution, iterations, the first initial error, the last final error, rescreens)``."""
        cfg = self.config
        lm = (len(tg.inputs), int(cfg.lm_max_iterations), float(cfg.lm_relative_tol))
        result, iterations, initial_error, final_error = _levenberg_marquardt(
            tg.graph, tg.values, *lm)
        screens = 0
        inp = tg.inputs
        for _ in range(cfg.rescreen):
            R, p = _poses_from_values(result, len(inp))
            used = _screen_at(tg.batch.model, self.config.filter, inp,
                              tg.readings[inp.mag_index], R, p, tg.batch.Gb, result)
            if np.array_equal(used, tg.used):
                break
            tg = self.build(tg.recording, initial_pose, flip=tg.flip, prior=tg, at=result,
                            used=used)
            result, it, _, final_error = _levenberg_marquardt(tg.graph, tg.values, *lm)
            iterations += it
            screens += 1
        return tg, result, iterations, initial_error, final_error, screens

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        tg = self.build(recording, initial_pose)
        cfg = self.config
        n = len(tg.inputs)
        t1 = time.perf_counter()
        tg, result, iterations, initial_error, final_error, screens = self._solve(
            tg, initial_pose)
        # each clock test weighed again by the whole graph: its verdict reversed, solved again,
        # kept where the readings and EVO together fit it better (a likelihood ratio)
        weighed = reversed_ = 0
        lm = (n, int(cfg.lm_max_iterations), float(cfg.lm_relative_tol))
        for i in range(min(len(tg.inputs.clock_tests), cfg.clock_hypotheses)):
            flip = set(tg.flip) ^ {i}
            alt = self.build(recording, initial_pose, flip=flip, prior=tg, same_readings=True)
            r_alt, it_alt, _, _ = _levenberg_marquardt(alt.graph, alt.values, *lm)
            weighed += 1
            iterations += it_alt
            # on the same data: the same readings of each sample, and only the samples both
            # timings attach (one that moves samples past either end drops them)
            both = np.intersect1d(tg.samples, alt.samples)
            if _error_on(alt, r_alt, both) < _error_on(tg, result, both) - cfg.clock_llr_margin:
                # the timing taken, with its own screen of the readings
                tg = self.build(recording, initial_pose, flip=flip, prior=tg)
                tg, result, it_own, initial_error, final_error, s_own = self._solve(
                    tg, initial_pose)
                iterations += it_own
                screens += s_own
                reversed_ += 1
        t_lm = time.perf_counter() - t1
        R, p = _poses_from_values(result, n)
        traj = _trajectory(tg.inputs.t, R, p, self.name, recording.name)
        valid = tg.start.valid & consistent_frames(tg.inputs, R, p, cfg, tg.calibration)
        info = {k_: v for k_, v in tg.start.info.items() if k_ != "config"}
        info.update({
            "calibrated": self.calibrated, "n_frames": n, "n_mag_factors": int(tg.keep.sum()),
            "n_evo_spikes": len(tg.spikes), "clock_tests_weighed": weighed,
            "start": cfg.start, "rescreens": screens,
            "background_T": (result.atVector(G(0)).tolist() if result.exists(G(0))
                             else None),
            "evo_step_noise": (self.evo_noise.to_dict() if self.evo_noise is not None
                               and cfg.evo_step_noise else None),
            "clock_verdicts_reversed": reversed_,
            "n_mag_unusable": int((~tg.keep).sum()),
            "hall_sensors_dropped": int((~tg.used[tg.keep]).sum()),
            "lm_iterations": iterations, "initial_error": initial_error,
            "final_error": final_error, "n_inconsistent": int((~valid).sum()),
            "seconds_filter": tg.seconds_filter, "seconds_lm": t_lm,
            "seconds_model": tg.batch.seconds, "model_evaluations": tg.batch.evaluations,
            "seconds_drift_model": tg.drift.seconds if tg.drift is not None else 0.0,
            "evo_drift": None if tg.drift is None else self.evo_drift.to_dict(),
            "config": self.config.to_dict()})
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)


def evo_spikes(recording: Recording, sigma_rot: float, sigma_trans: float, k: float
               ) -> tuple[Recording, tuple[int, ...]]:
    """``recording`` with EVO's one-frame wrong matches marked untracked, as a smoother can find
    them: frame ``i`` whose EVO pose leaves the midpoint of its two neighbours' (translation,
    and rotation by the half-way turn) by more than ``k`` sigmas (``sigma_*``: EVO's noise per
    frame; on a smooth path the deviation has sd ``sigma / sqrt(2)`` per axis). The
    physical-plausibility test of :class:`~baselines.common.EvoTrack` (0.1 m/s, 90 deg/s: 4 mm
    and 3.6 deg in a 25 Hz frame) lets the simulator's wrong matches through (2-3 mm and
    2-3 deg per axis, a hundred sigmas and more) and, being causal, may keep the spike in its
    chain and refuse the frame after it; marked untracked, the spike is a one-frame dropout
    (EVO's span from ``i - 1`` to ``i + 1``, in which it cancels, and the bridge into ``i``).
    A spike moves its neighbours' midpoints by half of itself: the frame marked is the one whose
    deviation is more than 1.5 times each neighbour's (a step EVO keeps, an unflagged jump,
    moves two midpoints alike and is not one); both its neighbours tracked, none of the three a
    map's origin. Returns the recording and the frames marked."""
    from scipy.spatial.transform import Rotation

    from fusionlab.types import is_evo_map_origin

    evo = recording.streams["evo"]
    n = len(evo.t)
    if n < 3:
        return recording, ()
    v = np.asarray(evo.values, dtype=np.float64)
    ok = np.asarray(evo.valid, dtype=bool) & ~np.asarray(is_evo_map_origin(v[:, :7]), bool)
    i = np.flatnonzero(ok[1:-1] & ok[:-2] & ok[2:]) + 1
    if not len(i):
        return recording, ()
    p = v[:, :3]
    dev_t = np.linalg.norm(p[i] - 0.5 * (p[i - 1] + p[i + 1]), axis=1)
    Ra, Ri, Rb = (Rotation.from_quat(v[j, 3:7]) for j in (i - 1, i, i + 1))
    half = Rotation.from_rotvec(0.5 * (Ra.inv() * Rb).as_rotvec())
    dev_r = np.linalg.norm(((Ra * half).inv() * Ri).as_rotvec(), axis=1)
    # a spike at j moves its neighbours' midpoints by half of it: the spike's deviation, in
    # sigmas, is twice theirs; a step EVO keeps (an unflagged relocalization jump at j) moves
    # the midpoints of j - 1 and j alike, and is left to the front-end's jump test
    z = np.zeros(n)
    z[i] = np.maximum(dev_t / sigma_trans, dev_r / sigma_rot)
    peak = (z[i] > k) & (z[i] > 1.5 * z[i - 1]) & (z[i] > 1.5 * z[i + 1])
    found = tuple(int(j) for j in i[peak])
    if not found:
        return recording, ()
    valid = np.asarray(evo.valid, dtype=bool).copy()
    valid[list(found)] = False
    vals = v.copy()
    vals[list(found)] = np.nan
    return (dataclasses.replace(recording, streams={**recording.streams,
                                                    "evo": evo.with_(values=vals, valid=valid)}),
            found)


def _spike_spans(inp: Any, spikes: tuple[int, ...]) -> Any:
    """``inp`` with the span across each spike (frame ``i - 1`` to ``i + 1``) free of the
    relocalization error, where both neighbours were tested against their own neighbours
    (EVO's increment into ``i - 1`` and out of ``i + 1``): at a recording's second frame the
    first may be the wrong match, which the midpoint test puts on the second, and so at its
    second-last."""
    spans = list(inp.spans)
    n = len(spans)
    for i in spikes:
        sp = spans[i + 1] if i + 2 < n else None
        if (sp is not None and sp[0] == i - 1 and sp[3] and bool(inp.inc_valid[i - 1])
                and bool(inp.inc_valid[i + 2])):
            spans[i + 1] = (sp[0], sp[1], sp[2], False)
    return dataclasses.replace(inp, spans=tuple(spans))


@dataclass(frozen=True, eq=False)
class TightGraph:
    """What :meth:`GraphBatchTight.build` makes: the graph, its start, the batched magnetic
    factors (``batch``, ``factors``), the inputs and calibration it was built from, the start's
    estimate, which samples got a factor (``keep``) and which readings each kept (``used``),
    how long the start took (s), the EVO spikes taken out, the recording without them, the
    clock tests it takes reversed, the readings and EVO's factors with drift."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    batch: _Batch
    factors: list[gtsam.CustomFactor]
    inputs: Any
    calibration: Calibration
    start: Estimate
    keep: np.ndarray
    used: np.ndarray
    seconds_filter: float
    spikes: tuple[int, ...] = ()  #: EVO's one-frame wrong matches taken out (:func:`evo_spikes`)
    recording: Recording | None = None  #: the recording it was built from, spikes taken out
    flip: tuple[int, ...] = ()  #: the clock tests whose verdict it takes reversed
    #: (n, K) the recording's readings as the fuser reads them (:func:`hall_usable`)
    readings: np.ndarray | None = None
    #: EVO's factors with drift (:mod:`baselines.tight.drift`), None when its drift is not
    drift: DriftFactors | None = None

    @property
    def samples(self) -> np.ndarray:
        """Each magnetic factor's sample: its index in the prepared magnetic samples."""
        return self.inputs.mag_index[self.keep]


def _same_readings(used: np.ndarray, index: np.ndarray, prior_used: np.ndarray,
                   prior_index: np.ndarray) -> np.ndarray:
    """``used`` (a graph's screen, one row per sample ``index``) with the rows of the samples
    the prior graph also has replaced by the prior's: the screen predicts each reading at the
    start's pose of the frame a sample is attached to, so another timing would drop other
    readings, and fewer readings are a smaller error whatever the timing's merit."""
    out = used.copy()
    if not len(prior_index):
        return out
    order = np.argsort(prior_index, kind="stable")
    ranked = prior_index[order]
    at = np.minimum(np.searchsorted(ranked, index), len(order) - 1)
    hit = ranked[at] == index
    out[hit] = prior_used[order[at[hit]]]
    return out


def _error_on(tg: TightGraph, values: gtsam.Values, samples: np.ndarray) -> float:
    """The graph's error at ``values`` with only the magnetic factors of ``samples`` (indices
    into the prepared samples, :attr:`TightGraph.samples`): the other factors are the same in
    every graph of one recording."""
    out = float(tg.graph.error(values))
    for j in np.flatnonzero(~np.isin(tg.samples, samples)):
        out -= float(tg.factors[j].error(values))
    return out


def _levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int,
                         max_iterations: int, relative_tol: float
                         ) -> tuple[gtsam.Values, int, float, float]:
    """gtsam's Levenberg-Marquardt (damping ``lambda I`` on every pose, lambda from 1e-5, down
    10x after a step that lowers the error, up 10x after one that does not), driven from
    Python: ``(values, iterations, initial error, final error)``.

    Why not ``gtsam.LevenbergMarquardtOptimizer``: inside gtsam's C++ optimizers every Python
    callback of a custom factor is handed a *copy* of the whole ``Values`` (the optimizer's own
    state is not a Python object), 3000 poses per callback, so three iterations over 6000
    custom factors take 11 s of CPU where ``graph.linearize`` of a Python-held ``Values`` takes
    0.07 s (tests/test_tight_graph.py: the same poses, gtsam slower). Here every linearization
    and error is of a ``Values`` Python holds."""
    err0 = err = float(graph.error(values))
    lam = _LAMBDA0
    it = 0
    unit6 = gtsam.noiseModel.Unit.Create(6)
    zeros6 = np.zeros(6)
    for it in range(1, max_iterations + 1):
        lin = graph.linearize(values)
        while True:
            damped = lin.clone()
            d = math.sqrt(lam) * np.eye(6)
            for i in range(n):
                damped.add(gtsam.JacobianFactor(X(i), d, zeros6, unit6))
            cand = values.retract(damped.optimize())
            e = float(graph.error(cand))
            if e < err:
                break
            lam *= 10.0
            if lam > _LAMBDA_MAX:
                return values, it, err0, err
        decrease = (err - e) / max(err, 1e-300)
        values, err, lam = cand, e, max(lam / 10.0, 1e-12)
        if decrease < relative_tol:
            break
    return values, it, err0, err


def _factor(noise: gtsam.noiseModel.Base, batch: _Batch, j: int, frame: int,
            background: bool = False) -> gtsam.CustomFactor:
    key = X(frame)
    if not background:
        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray] | None
                  ) -> np.ndarray:
            e, J = batch.at(j, v.atPose3(key), v, H is not None)
            if H is not None:
                H[0] = J
            return e

        return gtsam.CustomFactor(noise, [key], error)
    kg = G(0)

    def error_bg(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray] | None
                 ) -> np.ndarray:
        e, J = batch.at(j, v.atPose3(key), v, H is not None)
        if H is not None:
            assert batch.Jg is not None
            H[0], H[1] = J, batch.Jg[j]
        return e

    return gtsam.CustomFactor(noise, [key, kg], error_bg)


def _screen_at(model: HallModel, cfg: TightConfig, inp: Any, z: np.ndarray, R: np.ndarray,
               p: np.ndarray, vectors: np.ndarray | None, at: gtsam.Values | None
               ) -> np.ndarray:
    """:func:`_screen` of the graph's samples (``inp``, readings ``z``) at frame poses R, p,
    the readings predicted with the background ``at`` has solved for (``vectors``: the
    sensitivity vectors it reaches them through; None, or no ``at``: none)."""
    bg = (vectors @ at.atVector(G(0)) if vectors is not None and at is not None
          and at.exists(G(0)) else None)
    return _screen(model, cfg, R[inp.mag_frame], p[inp.mag_frame], inp.lever_B, inp.axis_B,
                   z, bg)


def _screen(model: HallModel, cfg: TightConfig, R: np.ndarray, p: np.ndarray,
            levers: np.ndarray, axes: np.ndarray, z: np.ndarray,
            background: np.ndarray | None = None) -> np.ndarray:
    """(K, 64) the readings each factor keeps: the filter's bad-sensor screen at poses R, p
    (finite, not saturated, within ``sensor_gate_sigma`` of the prediction, plus the
    readings' ``background`` (64,) where given, unless more than ``max_bad_sensor_fraction``
    are not), all at once."""
    if not len(z):
        return np.zeros(z.shape, bool)
    h = model.predict(R, p, levers, axes)
    if background is not None:
        h = h + background
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z) & (np.abs(z) <= cfg.max_abs_reading_T)
        y = np.where(ok, z - h, 0.0)
    # the start's own uncertainty is small next to a fault: the readings' noise alone
    far = ok & (y * y > cfg.sensor_gate_sigma ** 2 * model.sd ** 2)
    many = far.sum(axis=1) > cfg.max_bad_sensor_fraction * z.shape[1]
    return np.where(many[:, None], ok, ok & ~far)
