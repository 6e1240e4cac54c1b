"""Small, honest test methods for the harness's own tests (never registered).

These are real estimators, only crude ones: nothing here reads ground truth at test time (the
harness strips it), so they exercise the harness exactly as the registered methods do, without
depending on methods being written elsewhere. They live in a module (not in a test file) so that
worker processes started with ``spawn`` can import them by name.

- :class:`DeadReckoning`: EVO chained from ``initial_pose`` with the nominal hand-eye (identity)
  and unit scale; frames after a tracking loss keep the last pose and are marked invalid until
  tracking resumes, then the chain continues from there (the relocalization jump is skipped).
- :class:`MagneticNominal`: 5-DoF magnetic samples mapped into W with an array pose whose
  translation is fitted on the training recordings (rotation nominal: identity), raw clocks,
  interpolated at the camera frames. Exposes its :class:`~baselines.calibration.types.Calibration`
  as ``calibration``, like the classical methods do.
- :class:`Failing`: raises in ``fit`` or in ``estimate`` (on every recording, or one).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from baselines.calibration.types import Calibration
from fusionlab.fuser import Estimate, FitContext, Fuser
from fusionlab.geometry import Pose, axis_to_rotation
from fusionlab.types import Recording, Trajectory

__all__ = ["DeadReckoning", "MagneticNominal", "Failing", "DeliberateFailure"]

#: Camera frames further than this (s) from any valid magnetic sample are marked invalid.
_MAG_MAX_GAP_S = 0.1


class DeliberateFailure(RuntimeError):
    """What :class:`Failing` raises."""


class DeadReckoning(Fuser):
    """EVO increments chained from the initial pose (nominal hand-eye, unit scale)."""

    name = "test-dead-reckoning"

    def __init__(self, config: Any = None) -> None:
        super().__init__(config)
        self.n_validation: int | None = None

    def fit(self, train: Sequence[Recording], *, validation: Sequence[Recording] | None = None
            ) -> DeadReckoning:
        """Nothing to learn; remembers how many validation recordings it was given."""
        self.n_validation = None if validation is None else len(validation)
        return super().fit(train)

    def fit_with(self, train: Sequence[Recording], validation: Sequence[Recording], *,
                 context: FitContext | None = None) -> DeadReckoning:
        """As the harness fits it: with the split's validation part (which it only counts)."""
        return self.fit(train, validation=validation)

    def _fit(self, train: list[Recording]) -> None:
        pass

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        evo = recording.evo
        n = len(evo)
        T_VC = evo.poses()
        start = initial_pose if initial_pose is not None else Pose.identity()
        pos = np.zeros((n, 3))
        rot = [start.rotation] * n
        valid = np.zeros(n, dtype=bool)
        current = start
        prev_ok = False
        for k in range(n):
            ok = bool(evo.valid[k])
            if ok and prev_ok:
                current = current @ (T_VC[k - 1].inv() @ T_VC[k])  # T_WB(k) = T_WB(k-1) dT
            pos[k] = current.translation
            rot[k] = current.rotation
            valid[k] = ok
            prev_ok = ok
        traj = Trajectory.from_poses(recording.frame_times, Pose(pos, Rotation.concatenate(rot)),
                                     name=self.name, recording=recording.name)
        return Estimate(self.name, recording.name, traj, valid, 0.0, 6,
                        info={"n_validation": self.n_validation})


class MagneticNominal(Fuser):
    """Magnetic position and axis in W through a fitted array translation; raw clocks; 5-DoF."""

    name = "test-magnetic-nominal"

    def __init__(self, config: Any = None) -> None:
        super().__init__(config)
        self.calibration: Calibration | None = None

    def _fit(self, train: list[Recording]) -> None:
        # t_WS = mean(p_WB(t) - p_S(t)) over valid samples (lever arm nominal: 0), raw clocks
        diffs = []
        for r in train:
            assert r.gt is not None
            ok = r.mag.valid & (r.mag.t >= r.gt.t[0]) & (r.mag.t <= r.gt.t[-1])
            p_gt = np.column_stack([np.interp(r.mag.t[ok], r.gt.t, r.gt.positions_m[:, i])
                                    for i in range(3)])
            diffs.append(p_gt - r.mag.values[ok, :3])
        t_WS = np.concatenate(diffs).mean(axis=0) if diffs else np.zeros(3)
        self.calibration = Calibration(T_WS=Pose(t_WS, Rotation.identity()),
                                       estimate_unseen_clock=False)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        assert self.calibration is not None
        mag = recording.mag
        t = recording.frame_times
        ok = mag.valid
        valid = np.zeros(len(t), dtype=bool)
        pos = np.zeros((len(t), 3))
        axes = np.tile([0.0, 0.0, 1.0], (len(t), 1))
        if ok.sum() >= 2:
            tm = mag.t[ok]
            vals = mag.values[ok]
            p_W = self.calibration.T_WS.apply(vals[:, :3])
            a_W = self.calibration.T_WS.rotation.apply(np.array(vals[:, 3:6]))
            pos = np.column_stack([np.interp(t, tm, p_W[:, i]) for i in range(3)])
            axes = np.column_stack([np.interp(t, tm, a_W[:, i]) for i in range(3)])
            axes /= np.linalg.norm(axes, axis=1, keepdims=True)
            j = np.clip(np.searchsorted(tm, t), 1, len(tm) - 1)
            gap = np.minimum(np.abs(t - tm[j - 1]), np.abs(tm[j] - t))
            valid = gap <= _MAG_MAX_GAP_S
        traj = Trajectory(t, pos, axis_to_rotation(axes).as_quat(), name=self.name,
                          recording=recording.name)
        return Estimate(self.name, recording.name, traj, valid, 0.0, 5, axes_W=axes)


class Failing(Fuser):
    """A method that raises :class:`DeliberateFailure` in ``fit`` or ``estimate``.

    ``stage`` is ``"fit"`` or ``"estimate"``; with ``recording`` set, only that recording fails.
    """

    name = "test-failing"

    def __init__(self, config: Any = None, *, stage: str = "fit",
                 recording: str | None = None) -> None:
        super().__init__(config)
        if stage not in ("fit", "estimate"):
            raise ValueError(f"stage must be 'fit' or 'estimate', got {stage!r}")
        self.stage = stage
        self.recording = recording
        self._inner = DeadReckoning()

    def _fit(self, train: list[Recording]) -> None:
        if self.stage == "fit":
            raise DeliberateFailure("deliberate failure in fit")
        self._inner.fit(train)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        if self.recording is None or self.recording == recording.name:
            raise DeliberateFailure(f"deliberate failure in estimate on {recording.name}")
        est = self._inner._estimate(recording, initial_pose)
        return Estimate(self.name, est.recording, est.trajectory, est.valid, 0.0, 6)
