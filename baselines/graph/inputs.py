"""What the graph is built from: :class:`GraphInputs` from a prepared recording, and the per-frame
records the solvers consume.

:func:`graph_inputs` runs EVO's increments through :class:`baselines.common.EvoTrack` (jumps
refused, spans across tracking losses) and the magnetic samples through
:class:`baselines.common.MagGuard`, then attaches them to frames
(:func:`baselines.graph.association.associate_magnetic`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..common import EvoTrack, GuardConfig, MagGuard, Prepared
from .association import _MagFactor, associate_magnetic
from .config import GraphConfig


@dataclass(frozen=True, eq=False)
class GraphInputs:
    """Everything the graph is built from, per frame and per magnetic factor.

    Magnetic factors are listed in release order (by sample time). ``mag_frame[j]`` is the frame
    whose pose the factor constrains, ``mag_release[j]`` the frame at whose update it enters the
    iSAM2 graph (the first frame at or after the sample: ``mag_frame <= mag_release``).
    """

    t: np.ndarray  #: (N,) frame times, camera clock
    inc_rotvec: np.ndarray  #: (N, 3) body increment rotation (rotation vector), row 0 zero
    inc_trans_m: np.ndarray  #: (N, 3) body increment translation (m)
    inc_valid: np.ndarray  #: (N,) usable EVO increment into frame i
    mag_frame: np.ndarray  #: (K,) int
    mag_release: np.ndarray  #: (K,) int
    mag_p_W: np.ndarray  #: (K, 3) measured magnet centre in W
    mag_m_W: np.ndarray  #: (K, 3) measured unit magnet axis in W
    lever_B: np.ndarray  #: (K, 3) compensated lever arm l_B = t_D + R_D p_BM
    axis_B: np.ndarray  #: (K, 3) compensated body axis b_B = R_D m_B
    weight: np.ndarray  #: (K,) information weight (1, or the interpolation split)
    n_dropped: int = 0  #: valid magnetic samples outside the frames' time span
    #: per frame b: (a, rotvec, trans, lost) of EVO's increment from the last trusted frame a
    #: into b across a tracking loss (lost) or a wrong match, or None (see EvoTrack)
    spans: tuple[tuple[int, np.ndarray, np.ndarray, bool] | None, ...] = ()
    n_jumps: int = 0  #: EVO increments refused as jumps
    guard: dict[str, int] | None = None  #: the magnetic guard's counters
    n_skipped: int = 0  #: samples flagged valid that could not be used (bad values, repeats)
    #: (K,) camera time of each factor's sample (clock-jump corrected); empty: unknown
    mag_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    #: (frame, onset) of each stuck run the guard found: at that frame's update the magnetic
    #: factors of samples since the onset are taken back (removed from the iSAM2 problem)
    takebacks: tuple[tuple[int, float], ...] = ()
    #: (K,) each factor's sample: its index in the prepared magnetic samples (the raw
    #: readings' row, :mod:`baselines.tight`); empty: unknown
    mag_index: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    #: the guard's clock tests, ``(t_gap, delta, jumped)`` each
    #: (:attr:`~baselines.common.MagGuard.clock_tests`; the verdicts as applied, ``flip``'s
    #: reversed)
    clock_tests: tuple[tuple[float, float, bool], ...] = ()
    #: the pass over the frames these inputs were attached from (:func:`with_clock_verdicts`)
    causal: _CausalPass | None = dataclasses.field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.t)


def _evo_track(config: GraphConfig) -> EvoTrack:
    return EvoTrack(max_speed_m_s=config.evo_max_speed_m_s,
                    max_rate_rad_s=config.evo_max_rate_rad_s,
                    reloc_trans_m=config.reloc_trans_sigma_m,
                    reloc_rot_rad=config.reloc_rot_sigma_rad, max_span_s=config.max_span_s)


def _span_of(span: tuple[int, np.ndarray, np.ndarray, bool] | None, config: GraphConfig
             ) -> tuple[int, np.ndarray, np.ndarray, bool] | None:
    """EvoTrack's span as a factor's data: (a, rotvec, trans, lost), or None (disabled)."""
    if span is None or not config.span_losses:
        return None
    a, dR, dp, lost = span
    return a, Rotation.from_matrix(dR).as_rotvec(), np.asarray(dp, dtype=np.float64), lost


@dataclass(frozen=True, eq=False)
class _CausalPass:
    """What :func:`graph_inputs` takes from its pass over the frames, which no verdict taken in
    hindsight changes: EVO through its tracker, and the magnetic samples (``valid``, in time
    order) through the guard (None: off) with what it kept, their corrected times and release
    frames, and its take-backs."""

    prep: Prepared
    config: GraphConfig
    inc_rv: np.ndarray
    inc_t: np.ndarray
    inc_valid: np.ndarray
    spans: tuple[tuple[int, np.ndarray, np.ndarray, bool] | None, ...]
    n_jumps: int
    valid: np.ndarray
    t_base: np.ndarray
    t_used: np.ndarray
    min_release: np.ndarray
    keep: np.ndarray | None
    takebacks: tuple[tuple[int, float], ...]
    guard: MagGuard | None


def graph_inputs(prep: Prepared, config: GraphConfig, *, hindsight: bool = False,
                 guard: GuardConfig | None = None, flip: Collection[int] = ()) -> GraphInputs:
    """The graph's inputs from a prepared recording (:func:`baselines.common.prepare`): EVO
    increments (jumps refused), spans across tracking losses, and the magnetic samples as the
    guard lets them through, attached to frames (the frame order of
    :class:`~baselines.graph.stream.GraphISAM2Stream`, sample by sample, so both see the same
    graph). ``hindsight`` (the batch smoother): the samples of a stuck run used before its
    detection are dropped too, and every sample gets its clock test's final verdict
    (:meth:`~baselines.common.MagGuard.hindsight_offsets`; ``flip``: the tests, by index, whose
    verdict is taken reversed; :func:`with_clock_verdicts` for other ones without a new pass).
    ``guard``: the magnetic guard's options (default :class:`baselines.common.GuardConfig`'s)."""
    return _attached(_causal_pass(prep, config, guard), hindsight, flip)


def with_clock_verdicts(inputs: GraphInputs, flip: Collection[int]) -> GraphInputs:
    """``inputs`` (of :func:`graph_inputs` with ``hindsight``) with the clock tests ``flip``
    (by index) taken reversed instead: the same pass over the frames (EVO's tracker and the
    guard are not run again), the samples re-timed and attached again."""
    if inputs.causal is None:
        raise ValueError("inputs without their pass over the frames (not from graph_inputs)")
    return _attached(inputs.causal, True, flip)


def _causal_pass(prep: Prepared, config: GraphConfig, guard_config: GuardConfig | None
                 ) -> _CausalPass:
    evo, mag, calib = prep.evo, prep.mag, prep.calibration
    n = len(evo.t)
    inc_rv = np.where(evo.inc_valid[:, None], evo.inc.rotation.as_rotvec(), 0.0)
    inc_t = np.where(evo.inc_valid[:, None], evo.inc.translation, 0.0)
    inc_valid = evo.inc_valid.copy()
    spans: list[tuple[int, np.ndarray, np.ndarray, bool] | None] = [None] * n
    fv = evo.frame_valid
    R_V = evo.poses_V.rotation.as_matrix()
    p_V = np.asarray(evo.poses_V.translation)
    track = _evo_track(config)
    for i in range(n):
        ok, span = track.step(float(evo.t[i]), R_V[i] if fv[i] else None,
                              p_V[i] if fv[i] else None, new_map=evo.new_map(i))
        inc_valid[i] &= ok
        spans[i] = _span_of(span, config)
    inc_rv = np.where(inc_valid[:, None], inc_rv, 0.0)
    inc_t = np.where(inc_valid[:, None], inc_t, 0.0)
    valid = np.flatnonzero(mag.valid)
    valid = valid[np.argsort(mag.t_cam[valid], kind="stable")]
    t_base = mag.t_cam[valid]
    t_used = t_base.copy()
    min_release = np.searchsorted(evo.t, t_base, side="left")
    keep = None
    guard = None
    takebacks: list[tuple[int, float]] = []
    if config.mag_guard and len(valid):
        guard = MagGuard(calib.p_BM_m, calib.noise.mag_pos_m, guard_config)
        keep = np.zeros(len(valid), bool)
        bounds = np.searchsorted(min_release, np.arange(n + 1), side="left")
        for i in range(n):
            guard.frame(float(evo.t[i]), R_V[i] if fv[i] else None, p_V[i] if fv[i] else None,
                        new_map=evo.new_map(i))
            if bounds[i] == bounds[i + 1]:
                continue
            released = guard.samples([(float(t_base[q]), mag.p_WM[valid[q]], q)
                                      for q in range(bounds[i], bounds[i + 1])])
            for tq, _, q in released:
                keep[q], t_used[q], min_release[q] = True, tq, i
            if guard.new_stuck is not None:  # found stuck at frame i: take back since onset
                takebacks.append((i, float(guard.new_stuck)))
                guard.new_stuck = None
        keep[bounds[n]:] = True  # after the last frame: dropped by the association anyway
    return _CausalPass(prep, config, inc_rv, inc_t, inc_valid, tuple(spans), track.n_jumps,
                       valid, t_base, t_used, min_release, keep, tuple(takebacks), guard)


def _attached(c: _CausalPass, hindsight: bool, flip: Collection[int]) -> GraphInputs:
    """The pass's samples (with hindsight: re-timed by the clock verdicts, ``flip``'s
    reversed) attached to frames."""
    evo, mag, calib, config = c.prep.evo, c.prep.mag, c.prep.calibration, c.config
    n = len(evo.t)
    valid, t_used, min_release = c.valid, c.t_used, c.min_release
    guard_counts = None
    clock_tests: tuple[tuple[float, float, bool], ...] = ()
    if c.guard is not None and c.keep is not None:
        guard, keep = c.guard, c.keep
        if hindsight:  # a smoother: the stuck samples used before each detection go too,
            for t_on, t_det in guard.stuck_runs:
                keep = keep & ~((t_used >= t_on) & (t_used <= t_det))
            # and every sample gets its clock test's final verdict (MagGuard.hindsight_offsets)
            t_used = np.where(keep, c.t_base - guard.hindsight_offsets(c.t_base, flip), t_used)
            clock_tests = tuple((t, d, j != (i in flip))
                                for i, (t, d, j) in enumerate(guard.clock_tests))
        valid, t_used, min_release = valid[keep], t_used[keep], min_release[keep]
        guard_counts = dict(guard.counters)
    a = associate_magnetic(evo.t, c.inc_rv, c.inc_t, t_used, calib.p_BM_m, calib.m_B,
                           config.association, config.max_lead_s)
    s = valid[a["sample"]]
    release = np.maximum(a["release"], np.minimum(min_release[a["sample"]], n - 1))
    n_used = len(np.unique(a["sample"]))
    order = np.argsort(release, kind="stable")  # release order (late samples: their frame)
    return GraphInputs(
        t=evo.t, inc_rotvec=c.inc_rv, inc_trans_m=c.inc_t, inc_valid=c.inc_valid,
        mag_frame=a["frame"][order], mag_release=release[order], mag_p_W=mag.p_WM[s][order],
        mag_m_W=mag.m_W[s][order], lever_B=a["lever_B"][order], axis_B=a["axis_B"][order],
        weight=a["weight"][order], n_dropped=int(mag.valid.sum()) - n_used,
        spans=c.spans, n_jumps=c.n_jumps, guard=guard_counts,
        mag_t=t_used[a["sample"]][order], takebacks=() if hindsight else c.takebacks,
        mag_index=s[order], clock_tests=clock_tests, causal=c,
    )


@dataclass(frozen=True, eq=False)
class _Frame:
    """One frame as the incremental solver consumes it."""

    i: int
    dt: float  #: t_i - t_{i-1} (0 for the first frame)
    rotvec: np.ndarray
    trans: np.ndarray
    inc_valid: bool
    mag: tuple[_MagFactor, ...]  #: the magnetic factors released at this frame
    span: tuple[int, np.ndarray, np.ndarray, bool] | None = None  #: see GraphInputs.spans
    #: onset of a stuck run found at this frame: the factors of its samples are taken back
    takeback: float | None = None


def _mag_factors(inp: GraphInputs, idx: Sequence[int] | np.ndarray) -> tuple[_MagFactor, ...]:
    has_t = len(inp.mag_t) == len(inp.mag_frame)
    return tuple(_MagFactor(int(inp.mag_frame[j]), inp.mag_p_W[j], inp.mag_m_W[j],
                            inp.lever_B[j], inp.axis_B[j], float(inp.weight[j]),
                            float(inp.mag_t[j]) if has_t else math.nan) for j in idx)


def _frames(inp: GraphInputs) -> list[_Frame]:
    """Per frame: its increment and the magnetic factors released at it (in order)."""
    order = np.argsort(inp.mag_release, kind="stable")
    bounds = np.searchsorted(inp.mag_release[order], np.arange(len(inp) + 1))
    dt = np.concatenate([[0.0], np.diff(inp.t)])
    spans = inp.spans or (None,) * len(inp)
    takeback: dict[int, float] = {}
    for i, t_on in inp.takebacks:
        takeback[i] = min(t_on, takeback.get(i, t_on))
    return [_Frame(i, float(dt[i]), inp.inc_rotvec[i], inp.inc_trans_m[i],
                   bool(inp.inc_valid[i]) if i > 0 else False,
                   _mag_factors(inp, order[bounds[i]:bounds[i + 1]]), spans[i], takeback.get(i))
            for i in range(len(inp))]


def _first(inp: GraphInputs) -> _MagFactor | None:
    return _mag_factors(inp, [0])[0] if len(inp.mag_frame) else None
