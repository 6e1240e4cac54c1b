"""Stream preprocessing shared by the classical methods: EVO into body increments, magnetic
samples into W on the camera clock. One place, so every filter and graph sees the same inputs.

EVO (pose of C in V, translation scaled by the unknown ``s``) becomes body poses in V:
``T_VB(i) = T_VC(i) T_BC^-1`` with ``t_VC / s``, and increments ``dT_i = T_VB(i-1)^-1 T_VB(i)``.
An increment is usable only when both of its frames are valid and neither follows a tracking
loss (the relocalization jump hides in the increment across the gap).

Magnetic samples (``p_S``, ``m_S``) become ``p_WM = T_WS p_S`` and ``m_W = R_WS m_S`` at camera
times ``t_cam = clock.mag_to_cam(t_mag)``. The measurement model of both is
``p_WM = p_WB + R_WB p_BM`` and ``m_W = R_WB m_B``.

Sensor faults are screened here for every classical fuser alike, in the batch and the streaming
forms: :func:`usable_mask` / :func:`clean_sample` (samples no sensor can produce, and exact
repeats of the previous sample: a frozen or stuck output), :class:`EvoTrack` (EVO increments
beyond the capsule's physical limits: unflagged relocalization jumps and wrong matches) and
:class:`MagGuard` (a magnetic output stuck while EVO says the capsule moves; magnetic clock
jumps, re-locked online against EVO).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionlab.errors import MethodError
from fusionlab.fuser import (
    MAX_ABS_POSITION,
    UNIT_NORM_TOL,
    Fuser,
    Measurement,
    replay,
    sample_time,
    screen_measurement,
)
from fusionlab.types import Recording, Stream

from .calibration import clock_for
from .calibration.types import Calibration, ClockModel
from .evo_body import BodyIncrements, evo_body_increments, evo_body_poses_V

__all__ = ["BodyIncrements", "MagMeasurements", "evo_body_poses_V", "evo_body_increments",
           "mag_measurements_W", "prepare", "Prepared", "recording_measurements",
           "CalibratedFuser", "SampleLimits", "clean_sample", "usable_mask", "RepeatFilter",
           "MagGuard", "GuardConfig", "increment_plausible", "EvoTrack", "rotation_angle",
           "screened_mag", "gap_continuous"]


@dataclass(frozen=True, eq=False)
class MagMeasurements:
    """Magnetic samples mapped into W and onto the camera clock."""

    t_cam: np.ndarray  #: (M,) camera-clock times
    p_WM: np.ndarray  #: (M, 3) magnet centre in W (m)
    m_W: np.ndarray  #: (M, 3) unit magnet axis in W
    valid: np.ndarray  #: (M,)


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything a classical fuser consumes for one recording."""

    evo: BodyIncrements
    mag: MagMeasurements
    calibration: Calibration
    clock: ClockModel


def mag_measurements_W(mag: Stream, calib: Calibration, clock: ClockModel) -> MagMeasurements:
    v = mag.values
    valid = mag.valid.copy()
    p_S = np.where(valid[:, None], v[:, :3], 0.0)
    m_S = np.where(valid[:, None], v[:, 3:6], [0.0, 0.0, 1.0])
    p_W = calib.T_WS.apply(p_S)
    m_W = calib.T_WS.rotation.apply(m_S)
    m_W /= np.linalg.norm(m_W, axis=1, keepdims=True)
    return MagMeasurements(clock.mag_to_cam(mag.t), p_W, m_W, valid)


def prepare(recording: Recording, calib: Calibration,
            limits: SampleLimits | None = None) -> Prepared:
    """EVO increments and magnetic measurements of one recording under one calibration.

    Samples that no sensor can produce are treated as invalid first (:func:`usable_mask`):
    implausible values, and a sample that exactly repeats the one before it (a frozen or
    stuck output: a live sensor's noise never repeats bit for bit)."""
    limits = limits or SampleLimits()
    evo_s = _masked(recording.evo, usable_mask(recording.evo, "evo", limits))
    mag_s = _masked(recording.mag, usable_mask(recording.mag, "mag", limits))
    cam = recording.meta.camera
    evo = evo_body_increments(evo_s, calib.hand_eye(cam), calib.scale(cam))
    clock = clock_for(calib, recording)
    return Prepared(evo, mag_measurements_W(mag_s, calib, clock), calib, clock)


# --- sample sanity (every path, batch and streaming) ------------------------------------------
@dataclass(frozen=True)
class SampleLimits:
    """What a sample must satisfy to be used at all (else it is skipped and counted): the
    streaming rule of :func:`fusionlab.fuser.screen_measurement`, for the batch forms too.

    ``max_mag_range_m``, ``max_evo_range_m``: largest plausible |position| (the core's
    ``MAX_ABS_POSITION``); ``unit_tol``: quaternions and axes must have unit norm within this
    (``UNIT_NORM_TOL``); ``repeats``: a sample equal to the one before it in every value is a
    frozen or stuck output, not a measurement (a live sensor's noise never repeats bit for
    bit)."""

    max_mag_range_m: float = MAX_ABS_POSITION["mag"]
    max_evo_range_m: float = MAX_ABS_POSITION["evo"]
    unit_tol: float = UNIT_NORM_TOL
    repeats: bool = True


def clean_sample(stream: str, values: np.ndarray) -> np.ndarray | None:
    """A streamed *valid* sample's values as :func:`fusionlab.fuser.screen_measurement` makes
    them safe (``evo``: 7 values, ``mag``: 6; unit vectors renormalized), or None when the
    sample cannot be used (wrong length, non-finite, zero quaternion or axis, absurd
    position)."""
    screened, _ = screen_measurement(Measurement(stream, 0.0, values, True))
    if not screened.valid:
        return None
    return np.array(screened.values, dtype=np.float64).reshape(-1)


def screened_mag(repeats: RepeatFilter, m: Measurement) -> tuple[int, float, np.ndarray | None]:
    """A streamed magnetic sample as the classical streams consume it: ``(skipped, t_mag,
    values)``; ``values`` is None when the sample is not to be used, and ``skipped`` (0 or 1)
    counts it as a bad sample (corrupt values, a bit-identical repeat, a non-finite
    timestamp); a sample flagged invalid is simply not used."""
    repeated = repeats.repeats("mag", m.values)
    if not m.valid:
        return 0, math.nan, None
    v = clean_sample("mag", m.values)
    t_mag = sample_time(m)
    if v is None or repeated or not math.isfinite(t_mag):
        return 1, t_mag, None
    return 0, t_mag, v


def screened_frame(repeats: RepeatFilter, m: Measurement, t_last: float | None, *,
                   index: int | None = None) -> tuple[int, float, np.ndarray | None]:
    """A streamed EVO frame as the classical streams consume it: ``(skipped, t, values)``.

    ``t`` NaN: a frame without a usable time (skipped; nothing to report it at). A time not
    after ``t_last`` (the previous frame's) is a :class:`MethodError` naming it. ``values`` is
    None for an untracked frame: flagged invalid, or (skipped) corrupt or a bit-identical
    repeat of the frame before."""
    t = sample_time(m)
    if not math.isfinite(t):
        return 1, math.nan, None
    if t_last is not None and not t > t_last:
        raise MethodError(f"evo sample at t = {t!r} s is not after the previous frame",
                          stream="evo", index=index)
    repeated = repeats.repeats("evo", m.values)
    v = clean_sample("evo", m.values) if m.valid else None
    if m.valid and (v is None or repeated):
        return 1, t, None  # a bad or frozen sample: this frame is untracked
    return 0, t, v


def usable_mask(stream: Stream, kind: str, limits: SampleLimits | None = None) -> np.ndarray:
    """Valid samples of a recording's ``evo`` or ``mag`` stream that :func:`clean_sample`
    accepts and that do not repeat the sample before them exactly (vectorized)."""
    limits = limits or SampleLimits()
    v = stream.values
    ok = stream.valid.copy()
    rng = limits.max_evo_range_m if kind == "evo" else limits.max_mag_range_m
    n = 7 if kind == "evo" else 6
    if v.shape[1] < n:
        return np.zeros(len(stream), bool)
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(v[:, :n]).all(axis=1)
        ok &= np.linalg.norm(np.where(ok[:, None], v[:, :3], 0.0), axis=1) <= rng
        unit = np.linalg.norm(np.where(ok[:, None], v[:, 3:n], 1.0), axis=1)
        ok &= np.abs(unit - 1.0) <= limits.unit_tol
    if limits.repeats and len(v) > 1:
        same = np.all(v[1:, :n] == v[:-1, :n], axis=1)
        ok[1:] &= ~same
    return ok


def _masked(stream: Stream, ok: np.ndarray) -> Stream:
    if np.array_equal(ok, stream.valid):
        return stream
    return stream.with_(valid=ok)


class RepeatFilter:
    """The streaming form of the repeat rule of :func:`usable_mask`: remembers the previous
    sample of each stream (valid or not) and says whether a new one repeats it exactly."""

    def __init__(self, limits: SampleLimits | None = None) -> None:
        self.limits = limits or SampleLimits()
        self._last: dict[str, np.ndarray | None] = {}

    def repeats(self, stream: str, values: Any) -> bool:
        try:
            v = np.array(values, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            v = None
        n = 7 if stream == "evo" else 6
        prev = self._last.get(stream)
        self._last[stream] = v
        if not self.limits.repeats or v is None or prev is None:
            return False
        if v.shape[0] < n or prev.shape[0] < n:
            return False
        return bool(np.all(v[:n] == prev[:n]))


def recording_measurements(recording: Recording, clock: ClockModel | None = None
                           ) -> list[Measurement]:
    """The recording replayed as measurements (:func:`fusionlab.fuser.replay`), magnetic samples
    placed by ``clock.mag_to_cam`` (raw time when no clock is given)."""
    return replay(recording, (clock or ClockModel()).mag_to_cam)


class CalibratedFuser(Fuser):
    """A fused classical method in either mode: calibrated (fitted), uncalibrated, or injected.

    ``calibrated=True`` runs :func:`baselines.calibration.calibrate` in ``fit``;
    ``calibrated=False`` uses :meth:`Calibration.nominal` and needs no training data;
    ``calibration=`` injects a calibration (no fitting needed, e.g. the simulator's truth in
    tests). ``config`` is the subclass's parsed config.
    """

    def __init__(self, config: object, *, calibrated: bool = True,
                 calibration: Calibration | None = None) -> None:
        super().__init__(config)
        self.calibrated = bool(calibrated)
        self.calibration: Calibration | None = calibration
        self._injected = calibration is not None
        if calibration is not None:
            self._fitted = True  # an injected calibration needs no training data
        elif not self.calibrated:
            self.calibration = Calibration.nominal()
            self._fitted = True  # the uncalibrated mode learns nothing

    def _fit(self, train: list[Recording]) -> None:
        if self._injected or not self.calibrated:
            return
        from .calibration import calibrate  # imported only when fitting

        self.calibration = calibrate(train)


# --- EVO jumps --------------------------------------------------------------------------------
#: Fastest plausible capsule motion: 0.1 m/s and 90 deg/s; an EVO increment beyond it (plus one
#: relocalization error) is a jump. The speed is 3x the fastest in the benchmark's ground truth
#: (35-39 mm/s on seeds 0-2); the turn rate is *not* above it: the ground truth turns at up to
#: 108-119 deg/s (0.09-0.18 % of its frames beyond 90), whose real increments the loose fusers
#: refuse and bridge. ``graph-batch-tight`` takes 180 deg/s (``GraphTightConfig``); the loose
#: fusers keep 90 so that the committed benchmark stays as measured.
MAX_SPEED_M_S = 0.1
MAX_RATE_RAD_S = math.radians(90.0)


def increment_plausible(rotvec: np.ndarray, trans: np.ndarray, dt: float | np.ndarray,
                        max_speed_m_s: float = MAX_SPEED_M_S,
                        max_rate_rad_s: float = MAX_RATE_RAD_S,
                        margin_m: float = 0.0, margin_rad: float = 0.0) -> np.ndarray:
    """Whether body increments (rotation vector, translation; one or (N, 3)) over ``dt`` s are
    within the capsule's physical limits (an unflagged EVO relocalization jump is not)."""
    rv = np.atleast_2d(np.asarray(rotvec, dtype=np.float64))
    tr = np.atleast_2d(np.asarray(trans, dtype=np.float64))
    dt = np.asarray(dt, dtype=np.float64)
    ok = ((np.linalg.norm(tr, axis=1) <= max_speed_m_s * dt + margin_m)
          & (np.linalg.norm(rv, axis=1) <= max_rate_rad_s * dt + margin_rad))
    return ok


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    return math.acos(max(-1.0, min(1.0, (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0) / 2.0)))


def _log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (scipy)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


# --- continuity across a short gap --------------------------------------------------------
#: A gap of at most this many untracked frames may be a mere dropout (no relocalization): see
#: :func:`gap_continuous`.
CONTINUITY_MAX_GAP_FRAMES = 2
#: Continuity tolerances per frame interval the span covers: EVO's increment across a gap may
#: deviate from the constant body twist of the last increment before it by at most 0.35 deg
#: and 0.2 mm per interval. Chosen on the benchmark's *training* parts (EVO with frames
#: dropped at random, spans across 1-2 frames): 91 % (1 frame) and 86 % (2 frames) of the
#: dropouts pass, while 0.1 % and 1 % pass once a relocalization error of the simulator's
#: cameras (0.8-2 deg, 0.6-1.2 mm per axis) is added.
CONTINUITY_ROT_RAD = math.radians(0.35)
CONTINUITY_TRANS_M = 0.2e-3


def gap_continuous(rate_rad_s: np.ndarray | None, rate_m_s: np.ndarray | None,
                   dR: np.ndarray, dp: np.ndarray, span_s: float, gap_frames: int, *,
                   max_gap_frames: int = CONTINUITY_MAX_GAP_FRAMES,
                   rot_rad: float = CONTINUITY_ROT_RAD, trans_m: float = CONTINUITY_TRANS_M
                   ) -> bool:
    """Whether EVO's increment ``(dR, dp)`` across ``gap_frames`` untracked frames (over
    ``span_s`` s) continues the body twist of the last increment before the gap (``rate_rad_s``,
    ``rate_m_s``; body frame): then the gap is a dropout of frames, not a loss after which EVO
    relocalized with an error, and the increment is as good as EVO's increments (its noise over
    the frames spanned, no relocalization error).

    The test: ``|Log dR - omega T| <= rot_rad (g + 1)`` and ``|dp - v T| <= trans_m (g + 1)``
    (``g + 1`` frame intervals), for ``1 <= g <= max_gap_frames``; without a rate (no tracked
    increment right before the gap) it fails. A relocalization error smaller than the
    tolerances may pass: it is then a small error with EVO's confidence, at most the tolerance.
    """
    if rate_rad_s is None or rate_m_s is None or not 1 <= gap_frames <= max_gap_frames:
        return False
    n = gap_frames + 1
    er = _log_so3(np.asarray(dR, dtype=np.float64)) - np.asarray(rate_rad_s) * span_s
    et = np.asarray(dp, dtype=np.float64) - np.asarray(rate_m_s) * span_s
    return bool(math.sqrt(float(er @ er)) <= rot_rad * n
                and math.sqrt(float(et @ et)) <= trans_m * n)


class EvoTrack:
    """Sorts EVO frames, one at a time, into a trusted chain: unflagged jumps and wrong matches
    are kept out of it.

    The *anchor* is the last trusted frame. A new tracked frame is trusted when EVO's increment
    from the anchor is physically plausible (:func:`increment_plausible` over the time since
    the anchor, plus 5 relocalization sigmas when EVO lost track in between). Otherwise it is
    a *suspect*: a one-frame wrong match (the next frame returns to the chain: the increment
    from the anchor across it is plausible again) or a jump EVO keeps (after ``max_suspects``
    suspects in a row the chain restarts at the current frame: a new segment, EVO's frame has
    changed). After a tracking loss an implausible first frame starts a new segment at once.

    A frame at which EVO starts a new map (``new_map``: docs/conventions.md, "EVO maps") starts
    a new segment at once, whatever its pose: EVO's frame V changed there, so no increment or
    span reaches into it.

    :meth:`step` returns ``(increment_ok, span)``: whether the plain increment from the
    previous frame may be used, and, when the frame links back to an anchor older than the
    previous frame (across a loss or a wrong match), ``(a, dR, dp, lost)``: the anchor's frame
    index, EVO's increment from it and whether EVO may have relocalized in between (``lost``:
    its increment then carries a relocalization error). A gap of a few untracked frames whose
    increment continues the body twist before it (:func:`gap_continuous`) is a dropout, not a
    relocalization: ``lost`` is False. ``segment`` numbers the chains; ``trusted`` says whether
    the last frame joined the chain; ``n_dropouts`` counts the gaps found continuous.
    """

    def __init__(self, *, max_speed_m_s: float = MAX_SPEED_M_S,
                 max_rate_rad_s: float = MAX_RATE_RAD_S, reloc_trans_m: float = 1.5e-3,
                 reloc_rot_rad: float = math.radians(2.0), max_span_s: float = 10.0,
                 max_suspects: int = 3, continuity: bool = True) -> None:
        self.max_speed, self.max_rate = max_speed_m_s, max_rate_rad_s
        self.margin_m = 5.0 * math.sqrt(3.0) * reloc_trans_m
        self.margin_rad = 5.0 * math.sqrt(3.0) * reloc_rot_rad
        self.max_span_s, self.max_suspects = max_span_s, max_suspects
        self.continuity = continuity
        #: the last trusted increment into the anchor, (dR, dp, dt), or None after a loss
        self._last_inc: tuple[np.ndarray, np.ndarray, float] | None = None
        self._anchor: tuple[int, float, np.ndarray, np.ndarray] | None = None
        self._prev: tuple[int, float, np.ndarray, np.ndarray] | None = None
        self._lost = False
        self._suspects = 0
        self._i = -1
        self.segment = 0
        self.trusted = False
        self.n_jumps = 0  #: frames kept out of the chain (wrong matches, jumps)
        self.n_dropouts = 0  #: gaps whose increment continues the motion (no relocalization)

    def _plausible(self, a: tuple[int, float, np.ndarray, np.ndarray], t: float,
                   R: np.ndarray, p: np.ndarray, lost: bool
                   ) -> tuple[bool, np.ndarray, np.ndarray]:
        _, ta, Ra, pa = a
        dR = Ra.T @ R
        dp = Ra.T @ (p - pa)
        dt = t - ta
        m_t, m_r = (self.margin_m, self.margin_rad) if lost else (0.0, 0.0)
        ok = (dt <= self.max_span_s
              and math.sqrt(float(dp @ dp)) <= self.max_speed * dt + m_t
              and rotation_angle(dR) <= self.max_rate * dt + m_r)
        return ok, dR, dp

    def step(self, t: float, R: np.ndarray | None, p: np.ndarray | None, *,
             new_map: bool = False
             ) -> tuple[bool, tuple[int, np.ndarray, np.ndarray, bool] | None]:
        self._i += 1
        i = self._i
        if R is None or p is None:
            self._lost = self._lost or self._anchor is not None
            self._prev = None
            self.trusted = False
            return False, None
        cur = (i, float(t), np.asarray(R, dtype=np.float64), np.asarray(p, dtype=np.float64))
        prev, self._prev = self._prev, cur
        a = self._anchor
        if a is None or new_map:  # the first tracked frame, or a new map: a new segment
            self._anchor, self._lost, self._suspects = cur, False, 0
            self._last_inc = None
            self.segment += 1
            self.trusted = True
            return False, None
        ok, dR, dp = self._plausible(a, t, cur[2], cur[3], self._lost)
        if ok:
            lost = self._lost
            if lost and self.continuity and self._dropout(a, cur, dR, dp):
                lost = False
                self.n_dropouts += 1
            span = None if a[0] == i - 1 else (a[0], dR, dp, lost)
            # the increment into the new anchor, for the next gap's continuity test
            self._last_inc = None if lost else (dR, dp, float(t) - a[1])
            self._anchor, self._lost, self._suspects = cur, False, 0
            self.trusted = True
            return a[0] == i - 1, span
        self.n_jumps += 1
        if self._lost:  # relocalized elsewhere: a new chain starts here
            self._anchor, self._lost, self._suspects = cur, False, 0
            self._last_inc = None
            self.segment += 1
            self.trusted = True
            return False, None
        self._suspects += 1
        inc_ok = False
        if prev is not None and prev[0] == i - 1 and prev[0] != a[0]:
            inc_ok = self._plausible(prev, t, cur[2], cur[3], False)[0]
        if self._suspects >= self.max_suspects:  # EVO keeps the jump: restart the chain here
            self._anchor, self._suspects = cur, 0
            self._last_inc = None
            self.segment += 1
            self.trusted = True
        else:
            self.trusted = False
        return inc_ok, None

    def _dropout(self, a: tuple[int, float, np.ndarray, np.ndarray],
                 cur: tuple[int, float, np.ndarray, np.ndarray], dR: np.ndarray,
                 dp: np.ndarray) -> bool:
        """Does the increment from the anchor across the gap continue the last increment's
        body twist (:func:`gap_continuous`)?"""
        if self._last_inc is None:
            return False
        R0, p0, dt0 = self._last_inc
        if not dt0 > 0:
            return False
        return gap_continuous(_log_so3(R0) / dt0, p0 / dt0, dR, dp, cur[1] - a[1],
                              cur[0] - a[0] - 1)


# --- the magnetic guard: stuck outputs, clock jumps -------------------------------------------
@dataclass(frozen=True)
class GuardConfig:
    """Options of :class:`MagGuard` (distances in m, times in s).

    Stuck output: the magnet's displacement over ``stuck_lags_s`` as the magnetic samples show
    it (means over ``average_s``) against EVO's (the magnet's path in EVO's frame through the
    calibrated hand-eye and lever arm; distances need no frame alignment). Judged only when
    EVO moved the magnet by at least ``stuck_min_motion_m`` (3 mm: about 7 sigma of the
    difference of two 10-sample means at the benchmark's 1 mm noise); below ``stuck_ratio``
    of EVO's displacement the sensor is stuck (its samples are dropped until it moves again:
    above ``moving_ratio``). The run is taken to have started at the earliest sample that stays
    within ``stuck_radius_m`` of the stuck value, going back until ``stuck_onset_run`` (3)
    consecutive samples lie outside it: a stuck output with 0.5 mm noise puts about one sample
    in a hundred beyond 2 mm of its mean (the mean itself is noisy), so a single one must not
    end the run (on the benchmark's training parts with mag-stuck-noisy injected, 2 of 20
    onsets came out more than 0.2 s late with the first outside sample ending the run, 0 with
    three). Chosen on the benchmark's *training* parts: 0.1 % of the clean samples dropped, a
    stuck output with 0.5 mm noise found within 1-2 s (40-100 samples).

    Clock jump: a step between consecutive magnetic timestamps above ``clock_gap_s`` is either
    a dropout (samples lost) or the clock jumping by the step less one period (nothing lost).
    The samples after it are tested against both, by their distances to the samples of the
    ``clock_anchor_s`` before the step compared with EVO's (a sequential likelihood ratio,
    ``clock_llr``, after at least ``clock_min_samples``), and held back until one wins (at most
    ``clock_decide_s``, then the likelier one); the test goes on for ``clock_monitor_s`` and may
    still switch. ``sigma_m``: the magnetic position noise of the test (None: the
    calibration's). A fuser with a sharper test of its own (:attr:`MagGuard.judge`: the raw
    readings' misfit under both times, ``ekf-tight``) feeds the same likelihood ratio with it,
    each sample's term capped at ``clock_llr / clock_min_samples``, so that no fewer than
    ``clock_min_samples`` samples decide, and no monitor follows a verdict it made (the
    fuser's state has then taken the samples at the decided times); a sample it cannot judge
    is weighed by the distances, and a verdict they made is monitored by them."""

    enabled: bool = True
    stuck_lags_s: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)
    stuck_min_motion_m: float = 3.0e-3
    stuck_ratio: float = 0.25
    stuck_radius_m: float = 2.0e-3
    stuck_onset_run: int = 3
    moving_ratio: float = 0.6
    average_s: float = 0.2
    stuck_every: int = 5
    clock_gap_s: float = 0.1
    clock_anchor_s: float = 2.0
    clock_min_samples: int = 5
    clock_decide_s: float = 1.0
    clock_monitor_s: float = 5.0
    clock_llr: float = 16.0
    history_s: float = 10.0
    sigma_m: float | None = None


#: a fuser's clock test for :class:`MagGuard` (:attr:`MagGuard.judge`)
ClockJudge = Callable[[tuple[Any, ...], float, float], "tuple[float, float] | None"]


class _Window:
    """The guard's received samples' corrected times and positions as arrays, mirroring its
    history (appended at the end, dropped from the front), so that its windows are masks, not
    Python loops. The times are not assumed monotonic: a clock verdict moves them."""

    def __init__(self, capacity: int = 512) -> None:
        self._t = np.empty(capacity)
        self._p = np.empty((capacity, 3))
        self._a = self._b = 0  # the live rows [a, b)

    def append(self, t: float, p: np.ndarray) -> None:
        if self._b == len(self._t):  # full: keep the live rows, at least double the room
            n = self._b - self._a
            cap = max(len(self._t), 2 * n)
            t2, p2 = np.empty(cap), np.empty((cap, 3))
            t2[:n], p2[:n] = self._t[self._a:self._b], self._p[self._a:self._b]
            self._t, self._p, self._a, self._b = t2, p2, 0, n
        self._t[self._b] = t
        self._p[self._b] = p
        self._b += 1

    def popleft(self) -> None:
        self._a += 1

    def newest_first(self) -> tuple[np.ndarray, np.ndarray]:
        """The live times and positions, newest first (views)."""
        return self._t[self._a:self._b][::-1], self._p[self._a:self._b][::-1]


class MagGuard:
    """Screens magnetic samples against EVO, causally, one camera frame at a time.

    Call :meth:`frame` for every camera frame (EVO's body pose in V, None when not tracked),
    then :meth:`samples` with the magnetic samples released at that frame ``(t_cam, p_W,
    m_W)``; it returns the samples to use, each ``(t_cam, p_W, m_W)`` with ``t_cam``
    corrected for a detected clock jump (such a sample then lies in the past: a delayed
    measurement). Both use only data up to the frame. The same object serves the batch and
    the streaming forms of every classical fuser, so both see the same samples.
    """

    def __init__(self, p_BM: np.ndarray, sigma_m: float, config: GuardConfig | None = None
                 ) -> None:
        from collections import deque

        self.cfg = config or GuardConfig()
        self.p_BM = np.asarray(p_BM, dtype=np.float64)
        self.sigma = float(self.cfg.sigma_m or sigma_m)
        self._evo_t: deque[float] = deque()
        self._evo_p: deque[np.ndarray] = deque()
        self._evo_seg: deque[int] = deque()
        self._track = EvoTrack()
        self._mag: deque[tuple[float, float, np.ndarray, bool]] = deque()  # t_base, t, p, used
        self._win = _Window()  #: ``_mag``'s corrected times and positions as arrays
        self._periods: deque[float] = deque(maxlen=25)
        self._t_last: float | None = None
        self.offset = 0.0  #: correction subtracted from the camera-clock times (s)
        self.stuck = False
        #: (onset, detection) camera times of each stuck run found; ``new_stuck``: the onset of
        #: a run found at the last call, for the fuser to take back what it used since
        self.stuck_runs: list[tuple[float, float]] = []
        self.new_stuck: float | None = None
        self._test: dict[str, Any] | None = None
        #: every clock test so far, its final verdict included (:meth:`hindsight_offsets`)
        self._tests: list[dict[str, Any]] = []
        self._n = 0
        self.counters = {"stuck_dropped": 0, "clock_held": 0, "clock_jumps": 0,
                         "clock_tests": 0, "clock_reversals": 0}
        #: a fuser's own clock test (None: the distances to EVO's path): given a sample
        #: ``(t_cam, p_W, ...)`` and its camera times under "dropout" and under "jump", its two
        #: costs (a -2 log-likelihood each, up to one constant), or None where it cannot tell
        self.judge: ClockJudge | None = None

    # -- EVO ---------------------------------------------------------------------------------
    def frame(self, t: float, R_VB: np.ndarray | None, p_VB: np.ndarray | None, *,
              new_map: bool = False) -> None:
        if not self.cfg.enabled:
            return
        self._track.step(t, R_VB, p_VB, new_map=new_map)
        if not self._track.trusted or R_VB is None or p_VB is None:
            return
        self._evo_t.append(t)
        self._evo_p.append(p_VB + R_VB @ self.p_BM)
        self._evo_seg.append(self._track.segment)
        while self._evo_t and self._evo_t[0] < t - self.cfg.history_s:
            self._evo_t.popleft()
            self._evo_p.popleft()
            self._evo_seg.popleft()

    def _evo_at(self, t: float) -> np.ndarray | None:
        """EVO's magnet position at t in the current segment (linear between frames)."""
        ts = self._evo_t
        if not ts or self._evo_seg[-1] != self._track.segment:
            return None
        import bisect

        k = bisect.bisect_left(ts, t)
        if k >= len(ts):
            return self._evo_p[-1] if t - ts[-1] < 1e-9 else None
        if ts[k] == t:
            return self._evo_p[k] if self._evo_seg[k] == self._track.segment else None
        if k == 0 or self._evo_seg[k - 1] != self._track.segment:
            return None
        a = (t - ts[k - 1]) / (ts[k] - ts[k - 1])
        return (1.0 - a) * self._evo_p[k - 1] + a * self._evo_p[k]

    # -- samples -------------------------------------------------------------------------------
    def samples(self, mags: Sequence[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
        """The samples released at a frame, each ``(t_cam, p_W, ...)`` (anything after ``p_W``
        is passed through): those to use now, ``(corrected t_cam, p_W, ...)``. A sample held
        back during a clock test is returned later, at the frame the test decides, with the
        decided time (a delayed measurement); a stuck one never."""
        if not self.cfg.enabled or not mags:
            return list(mags)
        out: list[tuple[Any, ...]] = []
        for item in mags:
            out.extend(self._sample(item))
        return out

    def _sample(self, item: tuple[Any, ...]) -> list[tuple[Any, ...]]:
        cfg = self.cfg
        t_base = float(item[0])
        p = np.asarray(item[1], dtype=np.float64)
        out: list[tuple[Any, ...]] = []
        if self._t_last is not None:
            step = t_base - self._t_last
            if step > cfg.clock_gap_s:
                out += self._start_test(t_base, step)
            elif step > 0:
                self._periods.append(step)
        self._t_last = t_base if self._t_last is None else max(self._t_last, t_base)
        held = False
        if self._test is not None:
            held, released = self._update_test(t_base, p, item)
            out += released
        t = t_base - self.offset
        used = not held
        if used:
            self._n += 1
            if self._n % max(1, cfg.stuck_every) == 0 or self.stuck:
                self._check_stuck(t, p)
            if self.stuck:
                used = False
                self.counters["stuck_dropped"] += 1
        self._mag.append((t_base, t, p, used))
        self._win.append(t, p)
        while self._mag and self._mag[0][1] < t - cfg.history_s:
            self._mag.popleft()
            self._win.popleft()
        if used:
            out.append((t, *item[1:]))
        return out

    # -- stuck output ----------------------------------------------------------------------------
    def _mean_p(self, t: float) -> np.ndarray | None:
        """Mean position of the received samples within average_s before t (corrected times)."""
        h = self.cfg.average_s
        ts, ps = self._win.newest_first()
        pts = ps[(t - h - 1e-9 <= ts) & (ts <= t + 1e-9)]
        return np.mean(pts, axis=0) if len(pts) else None

    def _check_stuck(self, t: float, p: np.ndarray) -> None:
        cfg = self.cfg
        h = cfg.average_s
        e_now = self._evo_at(t - h / 2)
        if e_now is None:
            return
        ts, ps = self._win.newest_first()
        m_now = np.mean(np.concatenate([ps[t - h <= ts], p[None, :]]), axis=0)
        for lag in cfg.stuck_lags_s:
            e_then = self._evo_at(t - lag - h / 2)
            if e_then is None:
                continue
            d_evo = float(np.linalg.norm(e_now - e_then))
            if d_evo < cfg.stuck_min_motion_m:
                continue
            m_then = self._mean_p(t - lag)
            if m_then is None:
                continue
            d_mag = float(np.linalg.norm(m_now - m_then))
            if d_mag < cfg.stuck_ratio * d_evo:
                if not self.stuck:
                    self._onset(t, m_now)
                self.stuck = True
                return
            if d_mag > cfg.moving_ratio * d_evo:
                self.stuck = False
                return

    def _onset(self, t: float, m_now: np.ndarray) -> None:
        """When the output got stuck: the earliest received sample of the run that stays
        within ``stuck_radius_m`` of the stuck value, the run ending (going back in time) at
        ``stuck_onset_run`` consecutive samples outside it (a single noisy sample of a stuck
        output does not end it). The samples since then were used before the detection;
        :attr:`stuck_runs` and :attr:`new_stuck` tell the fuser."""
        r2 = self.cfg.stuck_radius_m ** 2
        need = max(1, int(self.cfg.stuck_onset_run))
        t_on = t
        outside = 0
        for _, ts, q, _ in reversed(self._mag):
            d = q - m_now
            if float(d @ d) > r2:
                outside += 1
                if outside >= need:
                    break
                continue
            outside = 0
            t_on = ts
        self.stuck_runs.append((t_on, t))
        self.new_stuck = t_on

    # -- clock jumps -----------------------------------------------------------------------------
    def _release(self, T: dict[str, Any]) -> list[tuple[Any, ...]]:
        out = [(tb - self.offset, *it[1:]) for tb, it in T["held"]]
        T["held"] = []
        return out

    def _start_test(self, t_base: float, step: float) -> list[tuple[Any, ...]]:
        """A new step in the timestamps: a new test (samples held by a running one are
        released, with its current verdict)."""
        out: list[tuple[Any, ...]] = []
        if self._test is not None and not self._test["decided"]:
            T = self._test
            T["decided"] = True
            self._set_jump(T, T["llr"] >= self.cfg.clock_llr / 4.0)
            out = self._release(T)
        period = float(np.median(self._periods)) if self._periods else 0.02
        t_gap = self._t_last - self.offset if self._t_last is not None else t_base
        anchors = [(ts, p) for _, ts, p, used in self._mag
                   if used and t_gap - self.cfg.clock_anchor_s <= ts <= t_gap]
        self.counters["clock_tests"] += 1
        self._test = {"delta": step - period, "t_gap": t_base, "anchors": anchors,
                      "llr": 0.0, "n": 0, "decided": False, "jumped": False, "held": [],
                      "judged": False}
        self._tests.append(self._test)
        return out

    def _update_test(self, t_base: float, p: np.ndarray, item: tuple[Any, ...]
                     ) -> tuple[bool, list[tuple[Any, ...]]]:
        """Feed one sample to the running test: (hold it back?, samples released now)."""
        cfg, T = self.cfg, self._test
        assert T is not None
        # times of this sample under "dropout" (the offset before the step) and "jump"
        base_off = self.offset - (T["delta"] if T["jumped"] else 0.0)
        if T["decided"] and T["judged"]:
            # a fuser's own test decides once: after it, its state has taken the samples at
            # the decided times, and the two misfits no longer weigh the hypotheses alike
            if t_base - T["t_gap"] >= cfg.clock_monitor_s:
                self._test = None
            return False, []
        # the fuser's own test while the verdict is open; a verdict the guard's test made
        # (the judge could not tell) is monitored by the guard's test alone
        costs = None if self.judge is None or T["decided"] else self.judge(
            item, t_base - base_off, t_base - base_off - T["delta"])
        r = list(costs) if costs is not None else self._distance_misfits(T, t_base, p,
                                                                          base_off)
        if costs is not None:
            T["judged"] = True
            cap = cfg.clock_llr / max(cfg.clock_min_samples, 1)
            T["llr"] += min(max(0.5 * (costs[0] - costs[1]), -cap), cap)
            T["n"] += 1
        elif r:
            T["llr"] += (r[0] - r[1]) / (2.0 * 2.0 * self.sigma ** 2)
            T["n"] += 1
        elapsed = t_base - T["t_gap"]
        if not r and not T["anchors"]:
            elapsed = math.inf  # nothing to test against: keep the clock
        if not T["decided"]:
            lim = cfg.clock_llr
            sure = T["n"] >= cfg.clock_min_samples and abs(T["llr"]) >= lim
            if sure or elapsed >= cfg.clock_decide_s:
                T["decided"] = True
                self._set_jump(T, T["llr"] >= (lim if sure else lim / 4.0))
                return False, self._release(T)
            T["held"].append((t_base, item))
            self.counters["clock_held"] += 1
            return True, []
        # decided: monitor, switch on strong contrary evidence
        if T["jumped"] and T["llr"] <= -cfg.clock_llr:
            self._set_jump(T, False)
            self.counters["clock_reversals"] += 1
        elif not T["jumped"] and T["llr"] >= cfg.clock_llr:
            self._set_jump(T, True)
            self.counters["clock_reversals"] += 1
        if elapsed >= cfg.clock_monitor_s:
            self._test = None
        return False, []

    def _distance_misfits(self, T: dict[str, Any], t_base: float, p: np.ndarray,
                          base_off: float) -> list[float]:
        """The guard's own test of one sample: under "dropout" (offset ``base_off``) and
        "jump", the mean square difference between its distances to the anchors and EVO's
        over the same times; empty where EVO or fewer than 5 anchors cannot say."""
        anchors = [(a, self._evo_at(ta)) for ta, a in T["anchors"]]
        anchors = [(a, ea) for a, ea in anchors if ea is not None]
        if len(anchors) < 5:
            return []
        r = []
        for off in (base_off, base_off + T["delta"]):
            e = self._evo_at(t_base - off)
            if e is None:
                return []
            d = [np.linalg.norm(p - a) - np.linalg.norm(e - ea) for a, ea in anchors]
            r.append(float(np.mean(np.square(d))))
        return r

    def hindsight_offsets(self, t_base: np.ndarray, flip: Collection[int] = ()) -> np.ndarray:
        """(n,) the clock correction of samples at camera-clock times ``t_base`` (uncorrected)
        with hindsight: every clock test's *final* verdict applied to all the samples after its
        step. What a smoother uses: causally, the samples between a first verdict and its
        reversal keep the first (on the benchmark's training part ``s2-cam1``, development
        seed 0, a 0.36 s dropout first taken for a jump put 4.5 s of samples 0.34 s early:
        5 deg of axis error in ``graph-batch-tight`` until the monitor reversed it); the
        smoother's samples get the verdict the test ended with. ``t_used = t_base - offset``,
        as :meth:`samples` corrects them. ``flip``: the indices (in :attr:`clock_tests`' order)
        of tests whose final verdict is taken reversed (a smoother weighing both)."""
        t_base = np.asarray(t_base, dtype=np.float64)
        off = np.zeros(t_base.shape)
        for i, T in enumerate(self._tests):
            if T["jumped"] != (i in flip):
                off[t_base >= T["t_gap"]] += T["delta"]
        return off

    @property
    def clock_tests(self) -> list[tuple[float, float, bool]]:
        """Every clock test so far: ``(t_gap, delta, jumped)``, its step's camera-clock time
        (uncorrected), the jump it weighed (s) and its final verdict."""
        return [(float(T["t_gap"]), float(T["delta"]), bool(T["jumped"])) for T in self._tests]

    def _set_jump(self, T: dict[str, Any], jumped: bool) -> None:
        if jumped == T["jumped"]:
            return
        self.offset += T["delta"] if jumped else -T["delta"]
        T["jumped"] = jumped
        self.counters["clock_jumps"] += 1 if jumped else -1
