"""One filter, frame by frame: the engine shared by the batch and the streaming form.

:class:`_Engine` takes one camera frame at a time (EVO's body pose in V, or None) with the
magnetic samples released at it and returns the filter state: the EVO front-end
(:func:`baselines.filters.motion.advance_motion`), the core's predict, the compensated samples
(:mod:`baselines.measurement`) through chi-square gating with recovery, replays across skipped
outlier frames and bridged tracking losses, delayed samples and the take-back of a stuck output.
baselines/filters/__init__.py describes the filter.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fusionlab.geometry import Pose
from fusionlab.lie import so3_exp, so3_log, tangent_basis

from .._filterpy_adapter import GaussianStep, ensure_pd
from ..calibration.types import Calibration, NoiseModel
from ..common import GuardConfig, MagGuard
from ..measurement import MagSample, RawMag, compensate
from .config import FilterConfig
from .cores import FilterState, _Core
from .motion import EvoSpan, Motion, MotionKind, MotionState, StepNoiseFn, advance_motion

_I3 = np.eye(3)
_POSE = (np.arange(6), np.arange(6))  #: the diagonal of the pose block of P


@dataclass
class _Counters:
    mag_accepted: int = 0
    mag_rejected: int = 0
    mag_recoveries: int = 0
    mag_dropped_late: int = 0
    mag_numerical: int = 0
    pd_repairs: int = 0
    evo_frames: int = 0
    velocity_frames: int = 0
    evo_outliers: int = 0
    replays: int = 0
    bridges: int = 0
    bridges_rejected: int = 0
    mag_axis_flips: int = 0
    mag_delayed: int = 0
    mag_taken_back: int = 0
    nis_sum: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        n = d.pop("nis_sum")
        d["mean_nis_accepted"] = n / self.mag_accepted if self.mag_accepted else math.nan
        return d


def _finite(step: GaussianStep) -> bool:
    return math.isfinite(step.nis + float(step.dx.sum()) + float(step.P.sum()))


class _Engine:
    """Processes camera frames with the magnetic samples released at them; holds the current
    (front-end, filter) state, each step a pure function of the previous one.

    The samples of one frame are applied as one stacked update (the same posterior as applying
    them one after the other, in the linear case) when each passes its own gate; otherwise they
    are applied one by one, each gated against the state the previous one left.
    """

    def __init__(self, core: _Core, cfg: FilterConfig, calib: Calibration,
                 initial_pose: Pose | None) -> None:
        self.core, self.cfg = core, cfg
        self.p_BM = np.asarray(calib.p_BM_m, dtype=np.float64)
        self.m_B = np.asarray(calib.m_B, dtype=np.float64)
        nm: NoiseModel = calib.noise
        se = cfg.evo_noise_scale
        qr, qt = (se * nm.evo_rot_rad) ** 2, (se * nm.evo_trans_m) ** 2
        self.q_evo = np.array([qr, qr, qr, qt, qt, qt])
        #: an accepted EVO increment's variances from its own step (None: ``q_evo`` per frame)
        self.step_q: StepNoiseFn | None = None
        self.var_pos = (cfg.mag_pos_noise_scale * nm.mag_pos_m) ** 2
        self.var_axis = (cfg.mag_axis_noise_scale * nm.mag_axis_rad) ** 2
        self.gate = cfg.gate_threshold()
        self._tilt = _I3 - np.outer(self.m_B, self.m_B)  #: projector normal to m_B (body)
        self.ms = MotionState()
        self.fs: FilterState | None = None
        rr, rt = cfg.reloc_rot_sigma_rad ** 2, cfg.reloc_trans_sigma_m ** 2
        self.reloc = np.array([rr, rr, rr, rt, rt, rt])
        self.gate_bridge = float(chi2.ppf(cfg.bridge_gate_probability, 5))
        self._bridge_T = np.zeros((5, 6))  # error [dtheta, dp] -> [tilt (2), dp]
        self._bridge_T[:2, :3] = tangent_basis(self.m_B)
        self._bridge_T[2:, 3:] = _I3
        self._bridge_noise = np.diag([self.var_axis] * 3 + [self.var_pos] * 3)
        self.snap: FilterState | None = None  #: state at the last accepted EVO frame
        self.snap_t = 0.0
        #: per frame since the snapshot: its time, its samples and its delayed samples
        self.hist: list[tuple[float, list[RawMag], list[RawMag]]] = []
        self.initial_pose = initial_pose
        self.counters = _Counters()
        self.guard = MagGuard(self.p_BM, nm.mag_pos_m, GuardConfig(enabled=cfg.mag_guard))
        #: (t, dead-reckoned R, p, accumulated process noise) per frame, for delayed samples:
        #: the motions applied, composed (no updates), so that relative motions between two
        #: frames do not change when later samples correct the state
        self.past: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray, FilterState]] = \
            deque()
        self._dr_R, self._dr_p = _I3.copy(), np.zeros(3)
        self._snap_dr = (_I3.copy(), np.zeros(3))
        self._qsum = np.zeros(6)
        self._snap_q = self._replay_q = self._qsum  #: the noise at the snapshot; after a replay
        self._t_now = 0.0
        self._rej_t0: float | None = None
        self._cos_axis = math.cos(cfg.max_axis_residual_rad)

    # -- public step -------------------------------------------------------------------------
    def frame(self, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None,
              mags: Sequence[RawMag], *, new_map: bool = False) -> FilterState | None:
        """One frame at camera time t: EVO motion, predict, then the samples ``(t_cam, p_W,
        m_W)`` with ``t_cam <= t`` in time order. Returns the filter state (None: not started).
        ``new_map``: EVO starts a new map at this frame (no bridge into it).

        When EVO's increment spans more than this frame (skipped outlier frames, or a tracking
        loss bridged by the increment across it), the frames since the last accepted EVO frame
        are re-filtered from its saved state with that increment: the poses already reported
        stay as they were (causal), the state from now on has EVO's rotation (roll) back.
        """
        t_prev = self.ms.t
        self._t_now = t
        self.guard.frame(t, R_VB, p_VB, new_map=new_map)
        mags = self.guard.samples(mags)
        if self.guard.new_stuck is not None:
            self._take_back(self.guard.new_stuck)
            self.guard.new_stuck = None
        delayed = [m for m in mags if t - m[0] > self.cfg.max_mag_lag_s]
        if delayed:
            mags = [m for m in mags if t - m[0] <= self.cfg.max_mag_lag_s]
        self.ms, motion = advance_motion(self.ms, t, R_VB, p_VB, self.cfg, self.q_evo,
                                         new_map=new_map, step_q=self.step_q)
        if motion.kind is not MotionKind.NONE:  # the dead-reckoned chain of the motions
            self._dr_p = self._dr_p + self._dr_R @ motion.dp
            self._dr_R = self._dr_R @ motion.dR
        c = self.counters
        if motion.kind is MotionKind.EVO:
            c.evo_frames += 1
        elif motion.kind is MotionKind.VELOCITY:
            c.velocity_frames += 1
            c.evo_outliers += motion.outlier
        span = motion.span
        replay = (span is not None and self.snap is not None and self.fs is not None
                  and (not span.bridge or self.cfg.bridge_losses)
                  and t - self.snap_t <= self.cfg.max_bridge_s
                  and abs(span.t_ref - self.snap_t) < 1e-12)
        replayed = False
        if replay and not span.bridge:
            fs, replayed = self._replay(span, t, mags, delayed), True
            c.replays += 1
            if motion.kind is MotionKind.VELOCITY:  # a dropout: the chain follows EVO's span
                sR, sp = self._snap_dr
                self._dr_R, self._dr_p = sR @ span.dR, sp + sR @ span.dp
        else:
            fs = self._causal(motion, t, t_prev, mags)
            if replay and span.bridge:
                if self._bridge_consistent(fs, span):
                    fs, replayed = self._replay(span, t, mags, delayed), True
                    c.bridges += 1
                    sR, sp = self._snap_dr  # the motion since the snapshot is EVO's span now
                    self._dr_R, self._dr_p = sR @ span.dR, sp + sR @ span.dp
                else:
                    c.bridges_rejected += 1
        if delayed and not replayed:  # a replay applied them at their own times
            if fs is not None:
                fs = self._delayed(fs, t, delayed)
            else:
                c.mag_dropped_late += len(delayed)
        if fs is not None:  # once per frame: P symmetric positive-definite, repaired if not
            fs = self._ensure_pd(fs)
        self._qsum = self._replay_q if replayed else self._qsum + motion.q
        # the state at the last accepted EVO frame, and what came after it, for a replay
        if fs is not None and self.ms.ref_i == self.ms.i - 1:
            self.snap, self.snap_t, self.hist = fs, t, []
            self._snap_dr, self._snap_q = (self._dr_R, self._dr_p), self._qsum
        elif self.snap is not None:
            self.hist.append((t, list(mags), list(delayed)))
            if t - self.snap_t > self.cfg.max_bridge_s:
                self.snap, self.hist = None, []
        self.fs = fs
        if fs is not None:
            self.past.append((t, self._dr_R, self._dr_p, self._qsum, fs))
            keep = max(self.cfg.max_delay_s, self.cfg.stuck_takeback_s) + 0.1
            while self.past and self.past[0][0] < t - keep:
                self.past.popleft()
        return fs

    def _ensure_pd(self, fs: FilterState) -> FilterState:
        """``fs`` with ``P`` repaired (counted) when it is not positive-definite."""
        P, repaired = ensure_pd(fs.P)
        if repaired:
            self.counters.pd_repairs += 1
            fs = FilterState(fs.R, fs.p, P, fs.n_rejected, fs.rejected, fs.cal)
        return fs

    def _take_back(self, t_on: float) -> None:
        """The magnetic output was stuck since ``t_on`` (found now): go back to the state of the
        last frame before it (within ``stuck_takeback_s``) and move it by the motion applied
        since (the dead-reckoned chain), its covariance grown by the process noise since; the
        poses already reported stay (causal)."""
        past = self.past
        k = next((j for j in range(len(past) - 1, -1, -1) if past[j][0] < t_on), None)
        if k is None or self.fs is None or len(past) - 1 == k:
            return
        _, Rk, pk, qk, fk = past[k]
        D_R = Rk.T @ self._dr_R
        D_p = Rk.T @ (self._dr_p - pk)
        P = fk.P.copy()  # the process noise of the pose since then
        P[_POSE, _POSE] += np.maximum(self._qsum - qk, 0.0)
        self.fs = FilterState(fk.R @ D_R, fk.p + fk.R @ D_p, 0.5 * (P + P.T), cal=fk.cal)
        if self.snap is not None and self.snap_t >= t_on:
            self.snap, self.hist = None, []  # the saved state used stuck samples
        else:  # a replay (bridge) from the saved state goes on without the stuck samples
            self.hist = [(tj, [m for m in ms if m[0] < t_on], [m for m in ls if m[0] < t_on])
                         for tj, ms, ls in self.hist]
        self.counters.mag_taken_back += 1

    def _delayed(self, fs: FilterState, t: float, mags: Sequence[RawMag],
                 ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> FilterState:
        """Samples older than ``max_mag_lag_s``: the pose at the sample's time is ``T_s =
        T_now Dinv``, ``Dinv`` the inverse of the motion the filter applied since then (its
        dead-reckoned chain, interpolated between two past frames; no updates in it, so a
        correction of the current state moves the prediction of every later sample too):
        lever ``t_Dinv + R_Dinv p_BM``, axis ``R_Dinv m_B``, and the process noise accumulated
        since then added to the sample's noise. ``ref``: ``fs`` is an earlier state, at
        ``t``, whose chain and noise these are (:meth:`_since`)."""
        for item in mags:
            t_s = item[0]
            since = None if self._too_late(t, t_s) else self._since(t_s, ref)
            if since is None:
                self.counters.mag_dropped_late += 1
                continue
            R_D, t_D, dq = since
            s = self._delayed_sample(fs, item, R_D, t_D, (float(dq[3]), float(dq[0])))
            self.counters.mag_delayed += 1
            fs = self._measure(fs, s)
        return fs

    def _too_late(self, t: float, t_s: float) -> bool:
        """A sample of time ``t_s`` is too old to apply at ``t``: beyond ``max_delay_s``, or
        before the oldest frame kept."""
        return (t - t_s > self.cfg.max_delay_s or not self.past
                or t_s < self.past[0][0])

    def _since(self, t_s: float,
               ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The body's pose at ``t_s`` (a past frame's time or between two) seen from the
        current state, ``(R_D, t_D)``, through the dead-reckoned chain interpolated between the
        two past frames around it, and the process noise accumulated since; None before the
        oldest frame kept. ``ref``: the chain and noise ``(R, p, q)`` of an earlier state to
        see it from instead (a replay's saved state)."""
        past = self.past
        if not past or t_s < past[0][0]:
            return None
        dr_R, dr_p, qsum = (self._dr_R, self._dr_p, self._qsum) if ref is None else ref
        k = next((j for j in range(len(past) - 1, -1, -1) if past[j][0] <= t_s), 0)
        ta, Ra, pa, qa, _ = past[k]
        if k + 1 < len(past):
            tb, Rb, pb, qb, _ = past[k + 1]
            a = (t_s - ta) / (tb - ta) if tb > ta else 0.0
            R_s = Ra @ so3_exp(a * so3_log(Ra.T @ Rb))
            p_s, q_s = pa + a * (pb - pa), qa + a * (qb - qa)
        else:
            R_s, p_s, q_s = Ra, pa, qa
        R_D = dr_R.T @ R_s
        t_D = dr_R.T @ (p_s - dr_p)
        return R_D, t_D, np.maximum(qsum - q_s, 0.0)

    def _delayed_sample(self, fs: FilterState, item: RawMag, R_D: np.ndarray,
                        t_D: np.ndarray, extra: tuple[float, float]) -> MagSample:
        """A delayed sample seen from the current frame through the motion ``D = (R_D, t_D)``
        from its time: lever ``t_D + R_D p_BM``, axis ``R_D m_B``."""
        return self._make_sample(item, t_D + R_D @ self.p_BM, R_D @ self.m_B, extra)

    def _make_sample(self, item: RawMag, lever: np.ndarray, axis: np.ndarray,
                     extra: tuple[float, float]) -> MagSample:
        """The sample ``item = (t_cam, p_W, m_W, ...)`` with its compensated lever arm and axis
        (a raw-reading engine keeps what follows ``m_W``, :mod:`baselines.tight`)."""
        return MagSample(item[1], item[2], lever, axis, extra)

    def _causal(self, motion: Motion, t: float, t_prev: float | None,
                mags: Sequence[RawMag]) -> FilterState | None:
        """The ordinary step: predict with the frame's motion, update with its samples."""
        fs = self.fs
        if fs is None and self.initial_pose is not None:
            fs = self._init_pose(self.initial_pose)
        elif fs is not None and motion.kind is not MotionKind.NONE:
            fs = self.core.predict(fs, motion)
        dt = 0.0 if t_prev is None else t - t_prev
        samples = self._samples(motion, t, dt, mags, fs=fs)
        if fs is None and samples:  # no initial pose: start from the newest sample
            return self._init_mag(samples[-1])
        return self._update(fs, samples) if samples else fs

    def _timely(self, t: float, dt: float, mags: Sequence[RawMag]
                ) -> Iterator[tuple[RawMag, float]]:
        """The frame's samples still usable at ``t`` (a later one is counted and dropped), each
        with ``beta``, how far back from ``t`` it lies as a fraction of the frame interval."""
        for item in mags:
            lag = t - item[0]
            if lag > self.cfg.max_mag_lag_s:
                self.counters.mag_dropped_late += 1
                continue
            yield item, (lag / dt if dt > 0 else 0.0)

    def _samples(self, motion: Motion, t: float, dt: float,
                 mags: Sequence[RawMag],
                 bridge: tuple[float, float] | None = None,
                 fs: FilterState | None = None) -> list[MagSample]:
        """Compensated samples of one frame (late ones dropped). ``bridge = (t_a, t_b)``: the
        samples lie on an interpolated path across a tracking loss, whose uncertainty (a
        Brownian bridge, ``var = q (t - t_a)(t_b - t) / (t_b - t_a)``) is added to their noise.
        ``fs``: the state they will update (a self-calibrating engine reads its calibration).
        """
        out: list[MagSample] = []
        for item, beta in self._timely(t, dt, mags):
            lever, axis = compensate(None if motion.kind is MotionKind.NONE else motion, beta,
                                     self.p_BM, self.m_B)
            out.append(self._make_sample(item, lever, axis,
                                         self._extra_var(motion, item[0], beta, dt, bridge)))
        return out

    def _extra_var(self, motion: Motion, t_s: float, beta: float, dt: float,
                   bridge: tuple[float, float] | None) -> tuple[float, float]:
        """A compensated sample's extra variances (position, axis): the frame's process noise
        over the fraction ``beta`` it is compensated by, and across a bridged loss the Brownian
        bridge's."""
        vp, va = (beta * float(motion.q[3]), beta * float(motion.q[0])) if dt > 0 else (0, 0)
        if bridge is not None:
            t_a, t_b = bridge
            u = min(max(t_s - t_a, 0.0), t_b - t_a)
            v = u * (t_b - t_a - u) / (t_b - t_a)
            vp += self.cfg.loss_trans_sigma_m_sqrt_s ** 2 * v
            va += self.cfg.loss_rot_sigma_rad_sqrt_s ** 2 * v
        return vp, va

    def _replay(self, span: EvoSpan, t: float, mags: Sequence[RawMag],
                late: Sequence[RawMag] = ()) -> FilterState:
        """Re-filter from the saved state at ``span.t_ref`` to t, the motion being ``span``
        split at the frame times with a constant body twist (the pieces compose to it exactly:
        piece j = ``(Exp(dtau phi), Exp(-tau_prev phi) dtau dp)``).

        The delayed samples that arrived since the saved state (``late`` at this frame) are
        applied at their own times: one from before it through the motion since (as
        :meth:`_delayed` does, seen from the saved state), one inside the span with the piece
        it falls in. The past frames' dead-reckoned chain, noise and states (:attr:`past`)
        inside the span become the replay's, so that a later delayed sample from inside it is
        seen through EVO's span and not through the motion it replaced; :attr:`_replay_q` is
        the noise accumulated at t."""
        assert self.snap is not None
        fs = self.snap
        t_a, T = span.t_ref, t - span.t_ref
        reloc = self.reloc if span.bridge else 0.0
        bridge = (t_a, t) if span.bridge else None
        R_c, p_c = self._snap_dr
        q_c = self._snap_q
        at = {e[0]: i for i, e in enumerate(self.past) if e[0] > t_a}
        late_all = sorted((m for *_, ls in self.hist for m in ls), key=lambda m: m[0])
        late_all += sorted(late, key=lambda m: m[0])
        saved, self.counters = self.counters, _Counters()  # replayed samples are not recounted
        try:
            before = [m for m in late_all if m[0] <= t_a]
            inside = [m for m in late_all if m[0] > t_a]
            if before:
                fs = self._delayed(fs, t_a, before, (R_c, p_c, q_c))
            tau_prev, t_prev = 0.0, t_a
            for t_j, mags_j, _ in [*self.hist, (t, mags, ())]:
                self._t_now = t_j
                tau = (t_j - t_a) / T
                dtau = tau - tau_prev
                dp = so3_exp(-tau_prev * span.phi) @ (dtau * span.dp)
                piece = Motion(so3_exp(dtau * span.phi), dp, dtau * span.phi,
                               self.q_evo + reloc * dtau, MotionKind.EVO)
                fs = self.core.predict(fs, piece)
                mine = [m for m in inside if t_prev < m[0] <= t_j]
                samples = self._samples(piece, t_j, t_j - t_prev, [*mags_j, *mine], bridge, fs)
                if samples:
                    fs = self._update(fs, samples)
                p_c, R_c, q_c = p_c + R_c @ piece.dp, R_c @ piece.dR, q_c + piece.q
                if t_j in at:
                    self.past[at[t_j]] = (t_j, R_c, p_c, q_c, fs)
                tau_prev, t_prev = tau, t_j
        finally:
            self.counters = saved
        self._replay_q = q_c
        # this frame's delayed samples are counted as :meth:`_delayed` counts them
        old = sum(1 for m in late if m[0] <= t_a and self._too_late(t_a, m[0]))
        self.counters.mag_dropped_late += old
        self.counters.mag_delayed += len(late) - old
        return fs

    def _bridge_consistent(self, fs: FilterState | None, span: EvoSpan) -> bool:
        """Is EVO's increment across the loss consistent with the filter? The pose it predicts
        from the saved state, ``T_ref dT``, against the current one: NIS of the tilt and
        position error with ``Sigma = P_now + P_ref + reloc + R_mag`` (both poses, the
        relocalization error, one magnetic sample's noise) against the bridge gate."""
        assert self.snap is not None
        if fs is None:
            return False
        dR, dp = self.core.body_motion(self.snap, span.dR, span.dp)
        R_pred = self.snap.R @ dR
        p_pred = self.snap.p + self.snap.R @ dp
        T = self._bridge_T
        e = T @ np.concatenate([so3_log(fs.R.T @ R_pred), p_pred - fs.p])
        S = T @ (fs.P[:6, :6] + self.snap.P[:6, :6] + np.diag(self.reloc)
                 + self._bridge_noise) @ T.T
        try:
            nis = float(e @ np.linalg.solve(S, e))
        except np.linalg.LinAlgError:
            return False
        return nis <= self.gate_bridge

    # -- initialisation ----------------------------------------------------------------------
    def _init_pose(self, pose: Pose) -> FilterState:
        P = np.diag([self.cfg.init_rot_sigma_rad ** 2] * 3 + [self.cfg.init_pos_sigma_m ** 2] * 3)
        return FilterState(pose.rotation.as_matrix(), np.array(pose.translation, float), P)

    def _init_mag(self, s: MagSample) -> FilterState:
        """R: the minimal rotation taking b onto z_m; p = z_p - R l; roll variance about m_B."""
        rot, _ = Rotation.align_vectors(s.z_m[None, :], s.axis[None, :])
        R = rot.as_matrix()
        m = self.m_B
        tilt, roll = self.var_axis, self.cfg.init_roll_sigma_rad ** 2
        P = np.zeros((6, 6))
        P[:3, :3] = tilt * (_I3 - np.outer(m, m)) + roll * np.outer(m, m)
        P[3:, 3:] = self.var_pos * _I3
        return FilterState(R, s.z_p - R @ s.lever, P)

    # -- gated updates with recovery ---------------------------------------------------------
    def _noise(self, s: MagSample) -> list[float]:
        """Diagonal of one sample's measurement noise R (5 or 3 values)."""
        vp, va = self.var_pos + s.extra_var[0], self.var_axis + s.extra_var[1]
        return [vp, vp, vp, va, va] if self.cfg.use_mag_axis else [vp, vp, vp]

    def _update(self, fs: FilterState, samples: list[MagSample]) -> FilterState:
        """The frame's samples: jointly when each surely passes its gate, else one by one.

        "Surely": ``y_j^T R_j^-1 y_j <= gate`` bounds the sample's NIS from above
        (``S_jj = H_j P H_j^T + R_j >= R_j``), so no sample the one-by-one path would reject is
        ever accepted jointly; a sample near the gate takes the exact one-by-one path.
        """
        if len(samples) == 1:
            return self._measure(fs, samples[0])
        r = np.array([v for s in samples for v in self._noise(s)])
        step = self.core.propose(fs, samples, r)
        bound = (step.y * step.y / r).reshape(len(samples), -1).sum(axis=1)
        if _finite(step) and bool(np.all(bound <= self.gate)):
            c = self.counters
            c.mag_accepted += len(samples)
            c.nis_sum += step.nis
            return self.core.inject(FilterState(fs.R, fs.p, fs.P, cal=fs.cal), step.dx,
                                    step.P)
        for s in samples:
            fs = self._measure(fs, s)
        return fs

    def _measure(self, fs: FilterState, s: MagSample) -> FilterState:
        """One sample, chi-square gated; recovery after agreeing consecutive rejections."""
        c = self.counters
        if self._flipped(fs, s):
            c.mag_axis_flips += 1  # a flipped axis: rejected, and no evidence for a recovery
            c.mag_rejected += 1
            return fs
        r = np.array(self._noise(s))
        step = self.core.propose(fs, (s,), r)
        if not _finite(step):
            c.mag_numerical += 1
            return fs
        if step.nis <= self._gate(step):
            c.mag_accepted += 1
            c.nis_sum += step.nis
            self._rej_t0 = None
            return self.core.inject(FilterState(fs.R, fs.p, fs.P, cal=fs.cal), step.dx,
                                    step.P)
        c.mag_rejected += 1
        K = self.cfg.recovery_count
        rejected = (fs.rejected + (self._evidence(fs, s, step),))[-K:]
        n_rej = fs.n_rejected + 1
        if fs.n_rejected == 0 or self._rej_t0 is None:
            self._rej_t0 = self._t_now
        if (n_rej >= K and self._t_now - self._rej_t0 >= self.cfg.recovery_min_s
                and self._agree(rejected, r)):
            # the filter is wrong, not the sensor: inflate P by the mean innovation (position;
            # tilt only, as the axis says nothing about roll about m_B), then apply the sample
            y_mean = np.mean(rejected, axis=0)
            P = fs.P.copy()
            P[3:6, 3:6] += float(y_mean[:3] @ y_mean[:3]) * _I3
            if self.cfg.use_mag_axis:
                P[:3, :3] += float(y_mean[3:] @ y_mean[3:]) * self._tilt
            inflated = FilterState(fs.R, fs.p, P, cal=fs.cal)
            step = self.core.propose(inflated, (s,), r)
            if _finite(step):
                c.mag_recoveries += 1
                self._rej_t0 = None
                return self.core.inject(inflated, step.dx, step.P)
            c.mag_numerical += 1
        return FilterState(fs.R, fs.p, fs.P, n_rej, rejected, fs.cal)

    def _flipped(self, fs: FilterState, s: MagSample) -> bool:
        """The sample's axis is farther than ``max_axis_residual_rad`` from the predicted one."""
        return self.cfg.use_mag_axis and float(s.z_m @ (fs.R @ s.axis)) < self._cos_axis

    def _gate(self, step: GaussianStep) -> float:
        """The NIS a sample's step must not exceed (the chi-square gate of its dof)."""
        return self.gate

    def _evidence(self, fs: FilterState, s: MagSample, step: GaussianStep) -> np.ndarray:
        """What a rejected sample says against the filter, in the 5-DoF innovation's layout
        (position, then axis chart): :meth:`_agree` and the recovery's inflation read it."""
        return step.y

    def _agree(self, ys: tuple[np.ndarray, ...], r: np.ndarray) -> bool:
        """Consecutive rejected innovations agree: each within the gate of their mean under R."""
        Y = np.asarray(ys)
        d = Y - Y.mean(axis=0)
        return bool(np.all(np.sum(d * d / r, axis=1) <= self.gate))
