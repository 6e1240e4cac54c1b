"""``graph-batch``: the whole factor graph solved by Levenberg-Marquardt (a smoother), from a
causal complementary initial estimate."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from fusionlab.errors import MethodError
from fusionlab.fuser import Estimate
from fusionlab.geometry import Pose
from fusionlab.lie import rotation_about
from fusionlab.types import Recording

from .consistency import consistent_frames
from .factors import _Factors, _pose3, _poses_from_values
from .fuser import _GraphFuser, _trajectory
from .inputs import GraphInputs, _first, _Frame, _mag_factors


def _odometry_factors(f: _Factors, inp: GraphInputs
                      ) -> Iterator[tuple[_Frame, gtsam.NonlinearFactor, gtsam.Pose3]]:
    """Per frame i >= 1: its record, the factor into it from the frame before (EVO's increment,
    or the bridge of a loss) or from the last trusted frame (the span across a loss or a wrong
    match), and the motion an initial guess follows into it (across a loss, the span's at a
    constant body twist)."""
    n = len(inp)
    last: _Frame | None = None
    dt = np.concatenate([[0.0], np.diff(inp.t)])
    spans = inp.spans or (None,) * n
    # the initial guess across a loss follows its span at a constant body twist (the
    # factors are iSAM2's: bridges inside, the span alone into the loss's last frame)
    along: dict[int, gtsam.Pose3] = {}
    for b, sp in enumerate(spans):
        if sp is not None:
            a = sp[0]
            step = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(_pose3(sp[1], sp[2])) / (b - a))
            along.update({j: step for j in range(a + 1, b + 1)})
    for i in range(1, n):
        fr = _Frame(i, float(dt[i]), inp.inc_rotvec[i], inp.inc_trans_m[i],
                    bool(inp.inc_valid[i]), (), spans[i])
        factor, dT = f.odometry(fr, last)
        if fr.span is not None:  # no bridge into it: the bridges' free roll would leak in
            factor = f.span(fr)
        if fr.inc_valid:
            last = fr
        yield fr, factor, along.get(i, dT)


class GraphBatch(_GraphFuser):
    """``graph-batch``: the whole factor graph, solved by Levenberg-Marquardt (a smoother).

    ``GraphBatch(config, calibrated=True).fit(train).estimate(rec.stripped(), initial_pose=T0)``;
    pass ``calibration=`` to use a given :class:`Calibration` without fitting.
    """

    name = "graph-batch"
    causal = False
    _hindsight = True

    def build(self, inp: GraphInputs, initial_pose: Pose | None
              ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The full graph and its initial values: the causal complementary estimate of
        :attr:`GraphConfig.causal_init` (EVO increments or spans, pulled toward the magnetic
        samples), or EVO dead reckoning from the prior pose."""
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first")
        cfg = self.config
        if cfg.smoother_bridge_speed_m_s is not None:
            cfg = dataclasses.replace(cfg, bridge_speed_m_s=cfg.smoother_bridge_speed_m_s)
        f = _Factors(cfg, self.calibration)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        prior, pose = f.prior(initial_pose, _first(inp))
        graph.add(prior)
        n = len(inp)
        by_frame: list[list[int]] = [[] for _ in range(n)]
        if cfg.causal_init:
            for j, fr_j in enumerate(inp.mag_frame.tolist()):
                by_frame[fr_j].append(j)
        poses: list[gtsam.Pose3] = [self._pull(pose, inp, by_frame[0], cfg.init_gain_lost)
                                    if cfg.causal_init else pose]
        for fr, factor, step in _odometry_factors(f, inp):
            graph.add(factor)
            pose = poses[-1].compose(step)
            if cfg.causal_init and by_frame[fr.i]:
                tracked = fr.inc_valid or fr.span is not None
                pose = self._pull(pose, inp, by_frame[fr.i],
                                  cfg.init_gain_tracked if tracked else cfg.init_gain_lost,
                                  tracked)
            poses.append(pose)
        for i, pose_i in enumerate(poses):
            values.insert(X(i), pose_i)
        for m in _mag_factors(inp, range(len(inp.mag_frame))):
            f.add_magnetic(graph, m)
        return graph, values

    @staticmethod
    def _pull(pose: gtsam.Pose3, inp: GraphInputs, idx: list[int], gain: float,
              tracked: bool = False) -> gtsam.Pose3:
        """A pose pulled toward its frame's magnetic samples by ``gain`` (a complementary
        filter step): position by the position residual, tilt by the axis residual. Samples
        with a flipped axis (more than 90 deg off) are ignored, and, while EVO tracks, those
        more than 30 mm off."""
        R = pose.rotation().matrix()
        p = np.array(pose.translation(), dtype=np.float64)
        for j in idx:
            a = R @ inp.axis_B[j]
            m = inp.mag_m_W[j]
            cos = float(a @ m)
            err = inp.mag_p_W[j] - (p + R @ inp.lever_B[j])
            if cos < 0.0 or (tracked and float(err @ err) > 0.03 ** 2):
                continue
            p = p + gain * err
            c = np.array([a[1] * m[2] - a[2] * m[1], a[2] * m[0] - a[0] * m[2],
                          a[0] * m[1] - a[1] * m[0]])
            sn = math.sqrt(float(c @ c))
            if sn > 1e-12:
                R = rotation_about(c / sn, gain * math.atan2(sn, cos)) @ R
        return gtsam.Pose3(gtsam.Rot3(R), p)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        inp, prep = self._inputs(recording)
        graph, values = self.build(inp, initial_pose)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(self.config.lm_max_iterations))
        params.setRelativeErrorTol(float(self.config.lm_relative_tol))
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = opt.optimize()
        R, p = _poses_from_values(result, len(inp))
        traj = _trajectory(inp.t, R, p, self.name, recording.name)
        info = self._info(inp, prep)
        info.update(lm_iterations=int(opt.iterations()), initial_error=float(graph.error(values)),
                    final_error=float(graph.error(result)))
        valid = consistent_frames(inp, R, p, self.config, self.calibration)
        info["n_inconsistent"] = int((~valid).sum())
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)
