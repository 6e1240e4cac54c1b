"""``graph-batch-selfcal``: the whole factor graph with the calibration as variables, the lab's
fixed calibration estimated from the training recordings' streams.

The calibration of :mod:`baselines.filters.selfcal`, as variables shared by every factor
(docs/conventions.md, "Self-calibration"): the hand-eye correction ``C = T_B B0`` and ``f = s0 /
s`` in every EVO factor, the array correction ``A: W0 -> W``, the lever arm ``p_BM``, the axis
chart ``u_m`` and the clock offset in every magnetic factor. The factors and the solver are
:mod:`baselines.graph.calgraph` (every factor of a kind at once, Levenberg-Marquardt on sparse
normal equations).

Two stages, neither with ground truth:

1. **The lab, from the training streams** (:func:`fit_lab`, in ``fit``; ``lab=True``, the
   default). The hand-eye and scale of each camera, the lever arm and the axis are the same in
   every recording of a lab, and so is each recording's clock: one graph over every training
   recording (each started by the causal ``ekf-selfcal`` without an anchor, a loose prior on
   its first pose from its first magnetic sample as ``graph-batch-unanchored``'s) estimates
   them from the design priors, with each recording's clock offset. The array pose is not a
   variable there: without an anchor W is a gauge the streams cannot fix, and it stays at its
   design prior. The result is a mean and a joint covariance (the Schur complement of the
   calibration at the solution).

   ``lab_anchors`` (``graph-batch-selfcal-registered``): each training recording is anchored at
   its first pose, as every test recording is (one ground-truth pose per training recording,
   nothing else of the ground truth), so W is no longer a gauge and the array pose ``T_WS``
   becomes one more variable of the lab, estimated from every training recording at once. That
   is the one quantity no stream observes (``reports/selfcal-gap/``: with the array pose at the
   truth graph-batch-selfcal comes within 1.1x of graph-batch, with everything else left to the
   streams): the array's registration in the tracker's frame, here taken from the anchors a lab
   records anyway rather than from a calibration against the tracker's full trajectory.
2. **Each test recording** starts from that: the causal ``ekf-selfcal`` with the lab's mean and
   covariance as its initial calibration (the clock offset the recording's training part gave,
   its variance widened by the drift over the time between), then the graph over the recording
   with the lab's Gaussian as the calibration's prior and the anchor on the first pose; a
   camera or recording the training part did not hold falls back to the design prior for its
   part. ``lab=False``: every test recording alone from the design values (the strict online
   reading, as ``ekf-selfcal``).

The clock: samples are attached at the causal offset and the offset variable refines it
linearly; when it moves by more than :data:`REASSOCIATE_S` the samples are attached again at
the new offset and the graph solved once more. The reported 1-sigma of each calibration variable
is from its marginal covariance.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionlab.errors import ConfigError, MethodError
from fusionlab.fuser import Estimate, Fuser
from fusionlab.geometry import Pose
from fusionlab.lie import hat_batch, so3_exp_batch, so3_log_batch, tangent_basis
from fusionlab.options import config_from
from fusionlab.types import Recording

from ..calibration.types import Calibration, ClockModel, NoiseModel
from ..common import GuardConfig, prepare
from ..filters.selfcal import (
    CalPriorState,
    CalState,
    EKFSelfCal,
    SelfCalConfig,
    SelfCalRun,
    reference_history,
)
from .calgraph import (
    Between,
    CalPrior,
    CalValues,
    Magnetic,
    PosePrior,
    RecordingGraph,
    Solution,
    solve,
)
from .config import GraphConfig, LossBridge, MagAssociation, RobustKernel
from .consistency import consistent_frames
from .factors import _Factors
from .fuser import _trajectory
from .inputs import GraphInputs, _first, graph_inputs

__all__ = ["GraphSelfCalConfig", "GraphBatchSelfCal", "GraphBatchSelfCalRegistered",
           "LabCalibration", "fit_lab",
           "REASSOCIATE_S"]

_I3 = np.eye(3)
#: a clock correction larger than this (s) attaches the samples again and solves once more
REASSOCIATE_S = 0.01
#: rms of the simulator's drift draw, uniform in +-50 ppm (``ClockParams.drift_max`` of
#: fusionlab/sim/clock.py): what widens a training part's clock offset carried to a later part of
#: the same recording
DRIFT_RMS = 50e-6 / math.sqrt(3.0)


@dataclass(frozen=True)
class GraphSelfCalConfig(GraphConfig):
    """Options of ``graph-batch-selfcal``: the graph's (:class:`GraphConfig`, the sigma
    multipliers here its own), ``filter``, the options of the causal start and of the design
    priors (:class:`SelfCalConfig`, a mapping of its fields or an instance), ``lab`` (estimate
    the lab's calibration from the training streams first; module docstring) and
    ``reassociations`` (attach the samples again at most this many times).

    The multipliers were chosen on held-out 1000-frame windows of development seed 1's
    training parts (docs/conventions.md, "Self-calibration": the procedure,
    ``tools/tune-selfcal``, its long window): 1.5 / 3 / 3.5, the best of 12 grid points."""

    evo_sigma_scale: float = 1.5
    mag_pos_sigma_scale: float = 3.0
    mag_axis_sigma_scale: float = 3.5
    #: tighter than ``graph-batch``'s 1e-4: what only the priors fix (the B frame's gauge,
    #: docs/conventions.md) moves the cost by less than 1e-4 of it
    lm_relative_tol: float = 1.0e-6
    filter: Any = None
    lab: bool = True
    #: anchor the lab's training recordings at their first poses and estimate the array pose
    #: there (module docstring; ``graph-batch-selfcal-registered``)
    lab_anchors: bool = False
    reassociations: int = 1
    #: the magnetic guard's clock-jump test (off: it compares the samples with EVO's magnet
    #: through the calibration, and under the design values and an unknown clock offset it
    #: takes a dropout for a jump and shifts every later sample; the offset is a variable here)
    mag_clock_test: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "filter", SelfCalConfig.from_any(self.filter))
        if self.association is not MagAssociation.NEXT_FRAME:
            raise ConfigError("graph-batch-selfcal attaches each sample to its next frame "
                              "(association next-frame)")
        if self.reassociations < 0:
            raise ConfigError("GraphSelfCalConfig.reassociations must be >= 0")
        if self.lab_anchors and not self.lab:
            raise ConfigError("GraphSelfCalConfig.lab_anchors anchors the lab's training "
                              "recordings: it needs lab=True")

    @classmethod
    def from_any(cls, config: Any) -> GraphSelfCalConfig:  # noqa: D102
        return config_from(cls, config, "GraphSelfCalConfig")

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["filter"] = self.filter.to_dict()
        return d


# --- one recording's graph ----------------------------------------------------------------------
def _compensations(inp: GraphInputs, start: CalState, t0: np.ndarray
                   ) -> tuple[np.ndarray, ...]:
    """Per magnetic factor (next-frame association): ``R_D``, ``t_D`` of the motion from the
    sample to its frame, and the rates ``r_p, r_a`` of the magnet at the sample (body axes of
    the frame), from the frame's increment mapped through the calibration ``start`` (the
    filter's map, :meth:`baselines.filters.selfcal._SelfCalCore.convert`)."""
    K = len(inp.mag_frame)
    R_D = np.tile(_I3, (K, 1, 1))
    t_D, r_p, r_a = np.zeros((K, 3)), np.zeros((K, 3)), np.zeros((K, 3))
    k = inp.mag_frame
    ok = (k > 0) & inp.inc_valid[k]
    if not ok.any():
        return R_D, t_D, r_p, r_a
    kk = k[ok]
    dt = inp.t[kk] - inp.t[kk - 1]
    phi0 = inp.inc_rotvec[kk]
    dR0 = so3_exp_batch(phi0)
    lever = t0 - np.einsum("kij,j->ki", dR0, t0)
    dp0s = start.f * inp.inc_trans_m[kk] + (1.0 - start.f) * lever
    RX, tX = start.R_X, start.t_X
    dR = RX @ dR0 @ RX.T
    dp = dp0s @ RX.T + tX - dR @ tX
    phi = phi0 @ RX.T
    back = 1.0 - (inp.mag_t[ok] - inp.t[kk - 1]) / dt
    R_D[ok] = so3_exp_batch(-back[:, None] * phi)
    t_D[ok] = -back[:, None] * np.einsum("kji,kj->ki", dR, dp)
    Om = hat_batch(phi / dt[:, None])
    r_p[ok] = np.einsum("kij,kj->ki", R_D[ok], dp / dt[:, None] + Om @ start.p_BM)
    r_a[ok] = np.einsum("kij,kj->ki", R_D[ok], Om @ start.m_B)
    return R_D, t_D, r_p, r_a


def _recording_graph(inp: GraphInputs, f: _Factors, R: np.ndarray, p: np.ndarray,
                     start: CalState, t0: np.ndarray, offset: float, prior: PosePrior | None,
                     camera: int = 0) -> RecordingGraph:
    """The factors of one recording (as ``graph-batch``'s, through the calibration): EVO's
    increments and its spans across losses (Huber), bridges where neither, the magnetic
    samples attached at ``offset``; initial poses ``R``, ``p``."""
    cfg = f.config
    n = len(inp)
    spans = inp.spans or (None,) * n
    inc = {"a": [], "b": [], "rv": [], "tr": [], "s": []}
    spn = {"a": [], "b": [], "rv": [], "tr": [], "s": []}
    brg = {"a": [], "b": [], "rv": [], "tr": [], "s": []}
    last: int | None = None
    evo_s = f.evo_sigmas
    for i in range(1, n):
        sp_ = spans[i]
        if sp_ is not None:
            d, s = spn, f.span_sigmas(sp_, max(i - sp_[0], 1))
            a, rv, tr = sp_[0], sp_[1], sp_[2]
        elif inp.inc_valid[i]:
            d, s, a, rv, tr = inc, evo_s, i - 1, inp.inc_rotvec[i], inp.inc_trans_m[i]
        else:
            d, a = brg, i - 1
            s = f.bridge_sigmas(float(inp.t[i] - inp.t[i - 1]))
            if cfg.bridge is LossBridge.LAST_INCREMENT and last is not None:
                rv, tr = inp.inc_rotvec[last], inp.inc_trans_m[last]
            else:
                rv, tr = np.zeros(3), np.zeros(3)
        d["a"].append(a)
        d["b"].append(i)
        d["rv"].append(rv)
        d["tr"].append(tr)
        d["s"].append((s[0],) * 3 + (s[1],) * 3)
        if inp.inc_valid[i]:
            last = i

    def between(d: dict[str, list[Any]], kernel: RobustKernel, calibrated: bool) -> Between:
        if not d["a"]:
            return Between.empty(calibrated)
        return Between(np.array(d["a"]), np.array(d["b"]), so3_exp_batch(np.array(d["rv"])),
                       np.array(d["tr"], dtype=np.float64), np.array(d["s"]), kernel,
                       cfg.robust_k, calibrated)

    R_D, t_D, r_p, r_a = _compensations(inp, start, t0)
    mag = Magnetic(np.asarray(inp.mag_frame, int), inp.mag_p_W, inp.mag_m_W, R_D, t_D, r_p, r_a,
                   float(offset), np.array([f.sig_pos] * 3 + [f.sig_axis] * 2), cfg.robust,
                   cfg.robust_k)
    return RecordingGraph(
        np.asarray(R, dtype=np.float64), np.asarray(p, dtype=np.float64), camera, t0,
        between(inc, cfg.robust if cfg.robust_evo else RobustKernel.NONE, True),
        between(spn, f.span_kernel, True), between(brg, RobustKernel.NONE, False), mag, prior)


def _pose_prior(f: _Factors, initial_pose: Pose | None, inp: GraphInputs) -> PosePrior:
    """``graph-batch``'s prior on the first pose: tight at the anchor, else loose from the
    first magnetic sample (:meth:`baselines.graph.factors._Factors.prior`)."""
    factor, _ = f.prior(initial_pose, _first(inp))
    T = factor.prior()
    return PosePrior(0, T.rotation().matrix(), np.asarray(T.translation(), dtype=np.float64),
                     factor.noiseModel().covariance())


def _values(states: list[CalState], offsets: list[float], ref: Calibration) -> CalValues:
    """The calibration values of cameras ``states`` (hand-eye, scale: per state) and the lab
    (array, lever, axis: the first state's), with one offset per recording."""
    s0 = states[0]
    m0 = np.asarray(ref.m_B, dtype=np.float64)
    return CalValues(np.array([s.R_X for s in states]), np.array([s.t_X for s in states]),
                     np.array([s.f for s in states]), s0.W.copy(), s0.w.copy(), s0.p_BM.copy(),
                     s0.u_m.copy(), np.array(offsets, dtype=np.float64), m0, tangent_basis(m0))


def _state(v: CalValues, camera: int = 0, recording: int = 0) -> CalState:
    m, J = v.axis()
    return CalState(v.R_X[camera], v.t_X[camera], float(v.f[camera]), v.W, v.w, v.p_BM, v.u, m,
                    J, float(v.offset[recording]))


def _design_prior(ref: Calibration, cfg: SelfCalConfig, n_cameras: int, n_recordings: int,
                  hold_array: bool = False) -> CalPrior:
    """The design priors (:meth:`SelfCalConfig.prior_variances`) over a lab's calibration, at
    the reference; ``hold_array``: the array pose is held (not a variable)."""
    var = cfg.prior_variances()
    ref0 = CalState.reference(ref.p_BM_m, ref.m_B)
    mean = _values([ref0] * n_cameras, [0.0] * n_recordings, ref)
    d = np.concatenate([np.tile(var[0:7], n_cameras),
                        np.zeros(6) if hold_array else var[7:13], var[13:18],
                        np.full(n_recordings, var[18])])
    return CalPrior(mean, np.diag(d))


# --- the lab ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LabCalibration:
    """What the training streams gave (:func:`fit_lab`): the calibration ``values`` (per camera
    of ``cameras``, the lab's, one clock offset per recording of ``recordings``) and their joint
    covariance ``cov`` (:class:`~baselines.graph.calgraph.CalValues`' global order; the array
    pose's rows zero unless ``array_fitted``: it was held at the design value), each
    recording's mid time ``t_mid`` (s, camera clock), ``info`` (cost, iterations, seconds) and
    ``array_fitted`` (the training recordings were anchored and the array pose estimated:
    ``lab_anchors``)."""

    cameras: tuple[str, ...]
    recordings: tuple[str, ...]
    values: CalValues
    cov: np.ndarray
    t_mid: np.ndarray
    info: dict[str, Any]
    array_fitted: bool = False

    def prior_for(self, recording: str, camera: str, t_mid: float, ref: Calibration,
                  cfg: SelfCalConfig) -> CalPriorState:
        """The prior of one recording (the filter's 19-vector): the lab's mean and covariance
        for its camera, lever arm, axis and (when the training part held the recording) clock
        offset, its variance widened by the drift over the time since (:data:`DRIFT_RMS`), and
        the array pose when :attr:`array_fitted`; the design priors for what the lab did not
        estimate."""
        var = cfg.prior_variances()
        ref0 = CalState.reference(ref.p_BM_m, ref.m_B)
        cov = np.diag(var)
        v = self.values
        c = self.cameras.index(camera) if camera in self.cameras else None
        r = self.recordings.index(recording) if recording in self.recordings else None
        C = v.n_cameras
        # the 19 local slots and where each comes from in the lab's global vector
        src = np.full(19, -1)
        if c is not None:
            src[0:7] = np.arange(7 * c, 7 * c + 7)
        if self.array_fitted:
            src[7:13] = np.arange(7 * C, 7 * C + 6)
        src[13:18] = np.arange(7 * C + 6, 7 * C + 11)
        if r is not None:
            src[18] = 7 * C + 11 + r
        have = src >= 0
        cov[np.ix_(have, have)] = self.cov[np.ix_(src[have], src[have])]
        if r is not None:
            cov[18, 18] += (DRIFT_RMS * (t_mid - float(self.t_mid[r]))) ** 2
        m, J = v.axis()
        state = CalState(
            v.R_X[c] if c is not None else ref0.R_X, v.t_X[c] if c is not None else ref0.t_X,
            float(v.f[c]) if c is not None else 1.0,
            v.W.copy() if self.array_fitted else ref0.W,
            v.w.copy() if self.array_fitted else ref0.w, v.p_BM.copy(), v.u.copy(),
            m, J, float(v.offset[r]) if r is not None else 0.0)
        return CalPriorState(state, 0.5 * (cov + cov.T))

    def to_dict(self) -> dict[str, Any]:
        v = self.values
        return {"cameras": list(self.cameras), "recordings": list(self.recordings),
                "scale_f": v.f.tolist(), "p_BM": v.p_BM.tolist(), "u_m": v.u.tolist(),
                "offset_s": v.offset.tolist(), "array_fitted": self.array_fitted,
                **({"array_rotvec": so3_log_batch(v.W[None])[0].tolist(),
                    "array_translation_m": v.w.tolist()} if self.array_fitted else {}),
                "sigma": np.sqrt(np.maximum(np.diag(self.cov), 0.0)).tolist(), **self.info}


def fit_lab(train: list[Recording], fuser: GraphBatchSelfCal) -> LabCalibration:
    """The lab's calibration from the training recordings' streams (module docstring, stage 1):
    no ground truth (each recording is stripped first), no anchor; with ``lab_anchors`` each
    recording's first ground-truth pose, and nothing else of it, anchors its graph (as the
    harness anchors a test recording) and the array pose is estimated too."""
    t_start = time.perf_counter()
    cfg = fuser.config
    anchors = [_anchor(r) if cfg.lab_anchors else None for r in train]
    recs = [r.stripped() for r in train]
    if not recs:
        raise MethodError("graph-batch-selfcal: no training recordings to estimate the lab from")
    cameras = tuple(sorted({r.meta.camera for r in recs}))
    graphs, inputs, offsets, starts = [], [], [], []
    for rec, anchor in zip(recs, anchors, strict=True):
        st = fuser._bare_start(rec, None)
        rg, inp = fuser._graph(rec, st, 0.0, anchor, cameras.index(rec.meta.camera))
        graphs.append(rg)
        inputs.append(inp)
        offsets.append(0.0)
        starts.append(st)
    ref = starts[0].reference
    ref0 = CalState.reference(ref.p_BM_m, ref.m_B)
    cal0 = _values([ref0] * len(cameras), offsets, ref)
    prior = _design_prior(ref, cfg.filter, len(cameras), len(recs),
                          hold_array=not cfg.lab_anchors)
    sol = solve(graphs, cal0, prior, max_iterations=int(cfg.lm_max_iterations),
                relative_tol=float(cfg.lm_relative_tol))
    iterations = [sol.iterations]
    for _ in range(cfg.reassociations + 1):  # from the raw clock: one round more
        moved = [r for r in range(len(recs))
                 if abs(float(sol.cal.offset[r]) - offsets[r]) > REASSOCIATE_S]
        if not moved:
            break
        for r in moved:
            st = dataclasses.replace(starts[r], R=sol.R[r], p=sol.p[r],
                                     cal=_state(sol.cal, graphs[r].camera, r))
            offsets[r] = float(sol.cal.offset[r])
            graphs[r], inputs[r] = fuser._graph(recs[r], st, offsets[r], anchors[r],
                                                graphs[r].camera)
        graphs = [dataclasses.replace(g, R=sol.R[r], p=sol.p[r]) if r not in moved else g
                  for r, g in enumerate(graphs)]
        sol = solve(graphs, sol.cal, prior, max_iterations=int(cfg.lm_max_iterations),
                    relative_tol=float(cfg.lm_relative_tol))
        iterations.append(sol.iterations)
    t_mid = np.array([0.5 * (float(i.t[0]) + float(i.t[-1])) for i in inputs])
    info = {"lm_iterations": iterations, "lm_final_cost": sol.cost,
            "n_frames": int(sum(len(g) for g in graphs)),
            "n_mag_factors": int(sum(len(g.mag) for g in graphs)),
            "seconds": time.perf_counter() - t_start}
    return LabCalibration(cameras, tuple(r.name for r in recs), sol.cal, sol.cov, t_mid, info,
                          array_fitted=cfg.lab_anchors)


def _anchor(recording: Recording) -> Pose:
    """A training recording's first ground-truth pose: the anchor the harness gives a test
    recording (``evaluation.harness``), and all ``lab_anchors`` reads of the ground truth."""
    if recording.gt is None:
        raise MethodError(f"graph-batch-selfcal-registered: the training recording "
                          f"'{recording.name}' has no ground truth to anchor it")
    return recording.gt.poses[0]


# --- the fuser ---------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Start:
    """Where a recording's graph starts: initial poses ``R``, ``p`` (None: the complementary
    start of :func:`_initial_poses`), the calibration ``cal``, the ``reference`` calibration,
    ``camera``, reference ``clock``, the ``skipped`` samples and the history's fixed parts
    (``history``: the causal filter's history, or the reference rows alone)."""

    R: np.ndarray | None
    p: np.ndarray | None
    cal: CalState
    reference: Calibration
    camera: str
    clock: ClockModel
    skipped: int
    history: dict[str, Any]

    @classmethod
    def from_run(cls, run: SelfCalRun) -> _Start:
        fs = run.engine.fs
        if fs is None:
            raise MethodError("the causal start never began (no initial pose, no magnetic "
                              "sample)")
        return cls(run.R, run.p, fs.cal, run.reference, run.camera, run.clock, run.skipped,
                   run.history)


def _initial_poses(inp: GraphInputs, f: _Factors, start: CalState, t0: np.ndarray,
                   initial_pose: Pose | None) -> tuple[np.ndarray, np.ndarray]:
    """``graph-batch``'s causal complementary start (:meth:`GraphBatch.build`): the body
    increments (EVO's through the calibration ``start``; across a loss the span at a constant
    twist, else the bridge's guess) from the prior pose, each frame pulled toward its magnetic
    samples."""
    import gtsam

    from .batch import GraphBatch

    cfg = f.config
    n = len(inp)
    _, pose = f.prior(initial_pose, _first(inp))
    by_frame: list[list[int]] = [[] for _ in range(n)]
    for j, k in enumerate(inp.mag_frame.tolist()):
        by_frame[k].append(j)

    def body(rv: np.ndarray, tr: np.ndarray) -> gtsam.Pose3:
        dR0 = so3_exp_batch(np.asarray(rv, dtype=np.float64)[None])[0]
        lever = t0 - dR0 @ t0
        dp0s = start.f * np.asarray(tr, dtype=np.float64) + (1.0 - start.f) * lever
        dR = start.R_X @ dR0 @ start.R_X.T
        return gtsam.Pose3(gtsam.Rot3(dR), start.R_X @ dp0s + start.t_X - dR @ start.t_X)

    spans = inp.spans or (None,) * n
    along: dict[int, gtsam.Pose3] = {}
    for b, sp_ in enumerate(spans):
        if sp_ is not None:
            step = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(body(sp_[1], sp_[2])) / (b - sp_[0]))
            along.update({j: step for j in range(sp_[0] + 1, b + 1)})
    poses = [GraphBatch._pull(pose, inp, by_frame[0], cfg.init_gain_lost)]
    last: int | None = None
    for i in range(1, n):
        if i in along:
            dT = along[i]
        elif inp.inc_valid[i]:
            dT = body(inp.inc_rotvec[i], inp.inc_trans_m[i])
        elif cfg.bridge is LossBridge.LAST_INCREMENT and last is not None:
            dT = body(inp.inc_rotvec[last], inp.inc_trans_m[last])
        else:
            dT = gtsam.Pose3()
        if inp.inc_valid[i]:
            last = i
        pose = poses[-1].compose(dT)
        if by_frame[i]:
            tracked = bool(inp.inc_valid[i]) or spans[i] is not None
            pose = GraphBatch._pull(pose, inp, by_frame[i],
                                    cfg.init_gain_tracked if tracked else cfg.init_gain_lost,
                                    tracked)
        poses.append(pose)
    R = np.array([q.rotation().matrix() for q in poses])
    p = np.array([np.asarray(q.translation(), dtype=np.float64) for q in poses])
    return R, p


def _body_increments(inp: GraphInputs, start: CalState, t0: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame the body increment into it (``dR`` (n, 3, 3), ``dp`` (n, 3)) and whether it is
    known (``ok``): EVO's through the calibration ``start``, across a loss the span's at a
    constant twist; unknown where neither (a bridge)."""
    import gtsam

    def body(rv: np.ndarray, tr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dR0 = so3_exp_batch(np.atleast_2d(rv))
        lever = t0 - np.einsum("kij,j->ki", dR0, t0)
        dp0s = start.f * np.atleast_2d(tr) + (1.0 - start.f) * lever
        dR = start.R_X @ dR0 @ start.R_X.T
        return dR, dp0s @ start.R_X.T + start.t_X - dR @ start.t_X

    dR, dp = body(inp.inc_rotvec, inp.inc_trans_m)
    ok = inp.inc_valid.copy()
    ok[0] = False
    for b, sp_ in enumerate(inp.spans or ()):
        if sp_ is None:
            continue
        a = sp_[0]
        R1, p1 = body(sp_[1], sp_[2])
        step = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R1[0]), p1[0]))
                                  / (b - a))
        dR[a + 1:b + 1] = step.rotation().matrix()
        dp[a + 1:b + 1] = np.asarray(step.translation())
        ok[a + 1:b + 1] = True
    return dR, dp, ok


def _unanchored_poses(inp: GraphInputs, start: CalState, t0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Initial poses without an anchor: EVO's dead reckoning through ``start`` (no motion
    across a loss without a span, as the bridges assume), turned onto the measured magnet axes
    (Wahba's problem, ``scipy Rotation.align_vectors``: the axis history fixes the orientation
    once the axis turns, docs/conventions.md), each stretch between bridges moved onto the
    measured positions (its median offset)."""
    from scipy.spatial.transform import Rotation

    n = len(inp)
    dR, dp, ok = _body_increments(inp, start, t0)
    R = np.tile(_I3, (n, 1, 1))
    p = np.zeros((n, 3))
    for i in range(1, n):
        if ok[i]:
            R[i] = R[i - 1] @ dR[i]
            p[i] = p[i - 1] + R[i - 1] @ dp[i]
        else:
            R[i], p[i] = R[i - 1], p[i - 1]
    k = inp.mag_frame
    if not len(k):
        return R, p
    a = np.einsum("kij,kj->ki", R[k], inp.axis_B)
    Q = Rotation.align_vectors(inp.mag_m_W, a)[0].as_matrix() if len(k) >= 2 else _I3
    R = Q @ R
    p = p @ Q.T
    seg = np.cumsum(~ok)  # a new stretch at every frame without a known increment
    lev = np.einsum("kij,kj->ki", R[k], inp.lever_B)
    off = inp.mag_p_W - lev - p[k]
    for s_ in np.unique(seg[k]):
        p[seg == s_] += np.median(off[seg[k] == s_], axis=0)
    return R, p


class GraphBatchSelfCal(Fuser):
    """``graph-batch-selfcal`` (module docstring): no calibration step against ground truth;
    ``fit`` measures the sensors' noise from the training streams, as ``ekf-selfcal``'s, and
    (``lab``) estimates the lab's calibration from them.

    ``GraphBatchSelfCal().fit(train).estimate(rec.stripped(), initial_pose=T0)``;
    ``reference=`` and ``noise=`` as :class:`~baselines.filters.selfcal.EKFSelfCal`'s.
    """

    name = "graph-batch-selfcal"
    causal = False

    def __init__(self, config: GraphSelfCalConfig | Mapping[str, Any] | None = None, *,
                 reference: Calibration | None = None, noise: NoiseModel | None = None) -> None:
        super().__init__(GraphSelfCalConfig.from_any(config))
        self.calibrated = False
        self.calibration = None  # the estimates carry their own (info["selfcal"])
        self._filter = EKFSelfCal(self.config.filter, reference=reference, noise=noise)
        self._fitted = self._filter._fitted and not self.config.lab
        self.lab: LabCalibration | None = None

    @property
    def reference(self) -> Calibration:
        return self._filter.reference

    @property
    def noise(self) -> NoiseModel | None:
        return self._filter.noise

    def _fit(self, train: list[Recording]) -> None:
        self._filter.fit(train)
        if self.config.lab:
            self.lab = fit_lab(train, self)

    def _graph(self, recording: Recording, start: _Start, offset: float,
               initial_pose: Pose | None, camera: int = 0
               ) -> tuple[RecordingGraph, GraphInputs]:
        """One recording's graph with its samples attached at the clock ``offset`` (the
        filter's ``delta``, s), compensated through ``start.cal``, initial poses from
        ``start`` (or the complementary start)."""
        cfg = self.config
        if cfg.smoother_bridge_speed_m_s is not None:
            cfg = dataclasses.replace(cfg, bridge_speed_m_s=cfg.smoother_bridge_speed_m_s)
        ref = start.reference
        clock0 = start.clock
        clock = ClockModel(clock0.offset_s + (1.0 + clock0.drift) * offset, clock0.drift)
        calib = ref.with_(clocks={**ref.clocks, recording.name: clock})
        guard = None if cfg.mag_clock_test else GuardConfig(clock_gap_s=math.inf)
        inp = graph_inputs(prepare(recording, calib), cfg, hindsight=True, guard=guard)
        t0 = np.asarray(ref.hand_eye(start.camera).translation, dtype=np.float64)
        f = _Factors(cfg, calib)
        if (start.R is None or start.p is None) and initial_pose is None:
            R, p = _unanchored_poses(inp, start.cal, t0)
        elif start.R is None or start.p is None:
            R, p = _initial_poses(inp, f, start.cal, t0, initial_pose)
        else:
            R, p = start.R, start.p
        rg = _recording_graph(inp, f, R, p, start.cal, t0, offset,
                              _pose_prior(f, initial_pose, inp), camera)
        return rg, inp

    def _bare_start(self, recording: Recording, prior: CalPriorState | None) -> _Start:
        """A start without a causal run: the calibration at ``prior``'s mean (default: the
        reference, the design priors), no poses yet (the complementary or the unanchored
        start)."""
        ref = self._filter._reference_for(recording)
        if prior is None:
            prior = CalPriorState(CalState.reference(ref.p_BM_m, ref.m_B),
                                  np.diag(self.config.filter.prior_variances()))
        prep = prepare(recording, ref)
        skipped = int((recording.evo.valid & ~prep.evo.frame_valid).sum()
                      + (recording.mag.valid & ~prep.mag.valid).sum())
        cam = recording.meta.camera
        hist = reference_history(ref, cam, prep.clock, np.sqrt(np.diag(prior.cov)))
        return _Start(None, None, prior.state, ref, cam, prep.clock, skipped, hist)

    def _lab_start(self, recording: Recording) -> tuple[_Start, CalPriorState] | None:
        """The start from the lab (no causal run): its mean for the recording, no poses yet."""
        if self.lab is None:
            return None
        ref = self._filter._reference_for(recording)
        t = recording.frame_times
        prior = self.lab.prior_for(recording.name, recording.meta.camera,
                                   0.5 * (float(t[0]) + float(t[-1])), ref, self.config.filter)
        return self._bare_start(recording, prior), prior

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        lab = self._lab_start(recording)
        if lab is None:
            start = _Start.from_run(self._filter.run(recording, initial_pose))
            prior = _design_prior(start.reference, self.config.filter, 1, 1)
        else:
            start, ps = lab
            prior = CalPrior(_values([ps.state], [ps.state.offset], start.reference), ps.cov)
        ref = start.reference
        offset = start.cal.offset
        info: dict[str, Any] = {"start_offset_s": start.clock.offset_s + offset,
                                "lab_prior": lab is not None}
        cal = _values([start.cal], [offset], ref)
        sol: Solution | None = None
        for attempt in range(self.config.reassociations + 1):
            rg, inp = self._graph(recording, start, offset, initial_pose)
            sol = solve([rg], cal, prior, max_iterations=int(self.config.lm_max_iterations),
                        relative_tol=float(self.config.lm_relative_tol))
            info[f"lm_final_error_{attempt}"] = sol.cost
            info[f"lm_iterations_{attempt}"] = sol.iterations
            step = float(sol.cal.offset[0]) - offset
            if abs(step) <= REASSOCIATE_S or attempt == self.config.reassociations:
                break
            offset = float(sol.cal.offset[0])
            cal = sol.cal
            start = dataclasses.replace(start, R=sol.R[0], p=sol.p[0], cal=_state(sol.cal))
        assert sol is not None
        final = _state(sol.cal)
        R, p = sol.R[0], sol.p[0]
        traj = _trajectory(inp.t, R, p, self.name, recording.name)
        sigma = np.sqrt(np.maximum(np.diag(sol.cov), 0.0))
        history = _history(final, start, sigma, float(inp.t[-1]))
        valid = self._valid(inp, R, p, final, ref)
        info.update({"self_calibrated": True, "calibrated": False, "n_frames": len(inp),
                     "n_mag_factors": len(inp.mag_frame), "clock_offset_s":
                     float(history["offset_s"][-1]), "n_inconsistent": int((~valid).sum()),
                     "skipped": start.skipped, "selfcal": history,
                     "config": self.config.to_dict()})
        if self.lab is not None:
            info["lab"] = self.lab.to_dict()
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)

    def _valid(self, inp: GraphInputs, R: np.ndarray, p: np.ndarray, cal: CalState,
               ref: Calibration) -> np.ndarray:
        """``graph-batch``'s consistency check, with the samples mapped into W and the lever
        arm and axis as estimated (moved as the reference's were: within one frame's motion,
        a sub-millimetre difference)."""
        if not len(inp.mag_frame):
            return np.ones(len(inp), bool)
        W, w = cal.W, cal.w
        corr = dataclasses.replace(
            inp, mag_p_W=inp.mag_p_W @ W.T + w, mag_m_W=inp.mag_m_W @ W.T,
            lever_B=inp.lever_B + (cal.p_BM - np.asarray(ref.p_BM_m)),
            axis_B=inp.axis_B + (cal.m_B - np.asarray(ref.m_B)))
        return consistent_frames(corr, R, p, self.config, ref.with_(noise=self.noise))


def _history(cal: CalState, start: _Start, sigma: np.ndarray | None, t_end: float
             ) -> dict[str, Any]:
    """The graph's calibration in the form of the filter's history: one row (the final,
    batch estimate), the fixed parts (reference, prior sigma, slices) and the causal filter's
    history beside it (``causal``) when it started from one."""
    from scipy.spatial.transform import Rotation

    ref = start.reference
    T0 = ref.hand_eye(start.camera)
    R0, t0 = T0.rotation.as_matrix(), np.asarray(T0.translation)
    S0 = ref.T_WS
    clock = start.clock
    h = {
        "camera": start.camera, "t": np.array([t_end]),
        "T_BC_rotvec": Rotation.from_matrix(cal.R_X @ R0).as_rotvec()[None],
        "T_BC_t": (cal.R_X @ t0 + cal.t_X)[None],
        "scale": np.array([ref.scale(start.camera) / cal.f]),
        "T_WS_rotvec": Rotation.from_matrix(cal.W @ S0.rotation.as_matrix()).as_rotvec()[None],
        "T_WS_t": (cal.W @ np.asarray(S0.translation) + cal.w)[None],
        "p_BM": cal.p_BM[None], "m_B": cal.m_B[None],
        "offset_s": np.array([clock.offset_s + (1.0 + clock.drift) * cal.offset]),
        "drift": clock.drift, "reference": start.history.get("reference"),
        "prior_sigma": start.history.get("prior_sigma"),
        "state_slices": start.history.get("state_slices"),
    }
    if "t" in start.history:  # a causal filter's history
        h["causal"] = start.history
    if sigma is not None:
        h["sigma"] = sigma[None]
    return h


class GraphBatchSelfCalRegistered(GraphBatchSelfCal):
    """``graph-batch-selfcal-registered``: ``graph-batch-selfcal`` with ``lab_anchors`` (module
    docstring): the lab's training recordings anchored at their first poses, so that the lab's
    calibration includes the array's registration in W. It reads one ground-truth pose per
    training recording, so it is not in the ``classical-selfcal`` group that the claims'
    "no calibration" comparison takes its classical side from (docs/conventions.md,
    "Self-calibration"). A mapping config overrides single options of it."""

    name = "graph-batch-selfcal-registered"

    def __init__(self, config: GraphSelfCalConfig | Mapping[str, Any] | None = None, *,
                 reference: Calibration | None = None, noise: NoiseModel | None = None) -> None:
        if not isinstance(config, GraphSelfCalConfig):
            config = {"lab_anchors": True, **dict(config or {})}
        super().__init__(config, reference=reference, noise=noise)
