"""The incremental engine: one frame at a time into an iSAM2 problem, the newest pose after each
update (shared by :class:`baselines.graph.isam2.GraphISAM2` and its streaming form)."""

from __future__ import annotations

import math
import time
from collections import deque

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from fusionlab.errors import MethodError
from fusionlab.geometry import Pose

from ..calibration.types import Calibration
from ..common import GuardConfig
from .association import _MagFactor
from .config import GraphConfig
from .factors import _Factors, _pose3, _poses_from_values
from .inputs import _Frame


class _Isam2Engine:
    """Adds one frame at a time to an iSAM2 problem; returns the newest pose after each update."""

    def __init__(self, config: GraphConfig, calib: Calibration, initial_pose: Pose | None) -> None:
        self.config = config
        self.factors = _Factors(config, calib)
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()  # per tangent dimension: (rotation, translation)
        thresholds.insert(("x", np.array([config.isam2_relinearize_rot_rad] * 3
                                         + [config.isam2_relinearize_trans_m] * 3)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = int(config.isam2_relinearize_skip)
        params.enablePartialRelinearizationCheck = bool(config.isam2_partial_relinearization_check)
        self.isam = gtsam.ISAM2(params)
        self.initial_pose = initial_pose
        self.n = 0  #: frames added so far
        self._last_pose: gtsam.Pose3 | None = None
        self._last_inc: _Frame | None = None
        self._poses: dict[int, gtsam.Pose3] = {}  #: recent outputs (the guess after a loss)
        #: (sample time, iSAM2 factor indices) of the magnetic factors added, in order, for a
        #: take-back (kept for the guard's history: a stuck run starts within it)
        self._mag_index: deque[tuple[float, list[int]]] = deque()
        self._t_newest = -math.inf
        self._history_s = GuardConfig().history_s
        self.failed_updates = 0
        self.taken_back = 0  #: magnetic factors removed after a stuck run was found
        self.update_s: list[float] = []  #: wall time of each add_frame (s)
        #: CPU time of each add_frame (s): on a shared machine, free of time-slice preemption
        self.update_cpu_s: list[float] = []

    def add_frame(self, fr: _Frame, first_mag: _MagFactor | None = None) -> gtsam.Pose3:
        """Frame ``fr.i`` (= the number of frames so far) and its released magnetic factors."""
        t0, c0 = time.perf_counter(), time.thread_time()
        if fr.i != self.n:
            raise MethodError(f"frame {fr.i} added out of order (expected {self.n})")
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        span = None
        if fr.i > 0 and fr.span is not None and fr.span[0] in self._poses:
            span = self.factors.span(fr)
        if fr.i == 0:
            factor, guess = self.factors.prior(self.initial_pose, first_mag)
        elif span is not None:
            # EVO's increment from the last trusted frame ties this frame, the bridges across
            # the loss do not (their free roll would leak into it)
            factor = span
            guess = self._poses[fr.span[0]].compose(_pose3(fr.span[1], fr.span[2]))
        else:
            factor, dT = self.factors.odometry(fr, self._last_inc)
            guess = self._last_pose.compose(dT)
            if fr.inc_valid:
                self._last_inc = fr
        graph.add(factor)
        values.insert(X(fr.i), guess)
        sizes = []
        for f in fr.mag:
            n0 = graph.size()
            self.factors.add_magnetic(graph, f)
            sizes.append(graph.size() - n0)
        remove = self._take_back(fr.takeback) if fr.takeback is not None else []
        try:
            result = self.isam.update(graph, values, remove)
        except RuntimeError:  # an indeterminate system: this frame without its magnetic data
            self.failed_updates += 1
            graph = gtsam.NonlinearFactorGraph()
            graph.add(factor)
            self.isam.update(graph, values, remove)
        else:
            idx = list(result.getNewFactorsIndices())[1:]
            for f, k in zip(fr.mag, sizes, strict=True):
                self._mag_index.append((f.t, idx[:k]))
                idx = idx[k:]
            for f in fr.mag:
                if math.isfinite(f.t):
                    self._t_newest = max(self._t_newest, f.t)
            horizon = self._t_newest - self._history_s
            while self._mag_index and not self._mag_index[0][0] >= horizon:
                self._mag_index.popleft()
        pose = self.isam.calculateEstimatePose3(X(fr.i))
        self._poses[fr.i] = pose
        self._poses.pop(fr.i - int(self.config.max_span_s * 200) - 1, None)
        self._last_pose = pose
        self.n += 1
        self.update_s.append(time.perf_counter() - t0)
        self.update_cpu_s.append(time.thread_time() - c0)
        return pose

    def _take_back(self, t_on: float) -> list[int]:
        """Indices of the magnetic factors of samples at or after ``t_on`` (a stuck run found
        now: the stuck samples used before the detection), forgotten here once removed."""
        keep: deque[tuple[float, list[int]]] = deque()
        out: list[int] = []
        for t_s, idx in self._mag_index:
            if t_s >= t_on:
                out += idx
            else:
                keep.append((t_s, idx))
        self._mag_index = keep
        self.taken_back += len(out)
        return out

    def smoothed(self, extra_updates: int) -> tuple[np.ndarray, np.ndarray]:
        """The whole trajectory after ``extra_updates`` more iSAM2 iterations (not causal)."""
        for _ in range(extra_updates):
            self.isam.update()
        # full back-substitution: calculateEstimate() leaves deltas below the wildfire threshold
        return _poses_from_values(self.isam.calculateBestEstimate(), self.n)
