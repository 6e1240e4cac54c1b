"""``graph-isam2``: the graph solved incrementally by iSAM2, causally; :meth:`GraphISAM2.stream`
gives the same run one measurement at a time (:mod:`baselines.graph.stream`)."""

from __future__ import annotations

import numpy as np

from fusionlab.errors import MethodError
from fusionlab.fuser import Estimate
from fusionlab.geometry import Pose
from fusionlab.types import Recording

from ..calibration import clock_for
from ..calibration.types import ClockModel
from .consistency import consistent_frames
from .engine import _Isam2Engine
from .fuser import _GraphFuser, _trajectory
from .inputs import _first, _frames
from .stream import GraphISAM2Stream


class GraphISAM2(_GraphFuser):
    """``graph-isam2``: the same graph solved incrementally by iSAM2, causally.

    At frame i the factors of frame i (EVO or bridge into X(i), the magnetic samples up to t_i)
    are added and the newest pose X(i) is recorded; earlier outputs are never revised. Without an
    ``initial_pose``, frames before the first magnetic sample are held back and output once the
    solver starts, marked invalid. :meth:`stream` gives the same run one measurement at a time.
    """

    name = "graph-isam2"
    causal = True

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        inp, prep = self._inputs(recording)
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first")
        engine = _Isam2Engine(self.config, self.calibration, initial_pose)
        n = len(inp)
        R = np.zeros((n, 3, 3))
        p = np.zeros((n, 3))
        valid = np.ones(n, bool)
        start = 0
        if initial_pose is None:  # the solver starts at the first frame with a magnetic sample
            start = int(inp.mag_release.min()) if len(inp.mag_release) else n
            if start >= n:
                raise MethodError("no initial pose and no magnetic sample to start from",
                                  recording=recording.name)
            valid[:start] = False
        first = _first(inp)
        for fr in _frames(inp):
            pose = engine.add_frame(fr, first)
            R[fr.i] = pose.rotation().matrix()
            p[fr.i] = pose.translation()
        traj = _trajectory(inp.t, R, p, self.name, recording.name)
        info = self._info(inp, prep)
        consistent = consistent_frames(inp, R, p, self.config, self.calibration)
        info["n_inconsistent"] = int((valid & ~consistent).sum())
        info["failed_updates"] = engine.failed_updates
        info["mag_factors_taken_back"] = engine.taken_back
        valid &= consistent
        ms = np.asarray(engine.update_s[start:]) * 1e3
        cpu = np.asarray(engine.update_cpu_s[start:]) * 1e3
        info.update(update_ms_mean=float(ms.mean()), update_ms_p99=float(np.percentile(ms, 99)),
                    update_ms_max=float(ms.max()), update_cpu_ms_mean=float(cpu.mean()),
                    update_cpu_ms_p99=float(np.percentile(cpu, 99)), n_held_frames=start)
        if self.config.isam2_smoothed_updates > 0:
            Rs, ps = engine.smoothed(self.config.isam2_smoothed_updates)
            info["smoothed"] = _trajectory(inp.t, Rs, ps, self.name + "-smoothed",
                                           recording.name)
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6, info=info)

    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None, clock: ClockModel | None = None) -> GraphISAM2Stream:
        """A streaming form: push ``evo`` and ``mag`` measurements in time order.

        The camera (hand-eye, EVO scale) and the magnetic clock come from ``recording`` (its
        ``meta.camera`` and ``baselines.calibration.clock_for``) or are given; without either,
        the camera is unknown (identity hand-eye, unit scale) and the clock raw.
        """
        if not self._fitted or self.calibration is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first")
        if recording is not None:
            camera = recording.meta.camera if camera is None else camera
            clock = clock_for(self.calibration, recording) if clock is None else clock
        return GraphISAM2Stream(self.config, self.calibration, initial_pose=initial_pose,
                                camera=camera or "", clock=clock or ClockModel())
