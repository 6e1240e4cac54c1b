"""The calibration a classical method estimated, against the simulator's truth.

A fitted method that exposes a :class:`~baselines.calibration.types.Calibration` as its
``calibration`` attribute (the classical fusers do) is checked here: hand-eye ``T_BC`` and EVO
scale per camera, array pose ``T_WS``, magnet lever arm ``p_BM`` and axis ``m_B``, and the clock
of every test recording (``baselines.calibration.clock_for``: fitted on the training part of
the same recording, or estimated online from the recording's own streams).

Errors (all against :class:`~fusionlab.types.Truth`):

- rotation: angle of ``R_true^T R_est`` (deg); translation: ``|t_est - t_true|`` (mm);
- scale: ``100 (s_est / s_true - 1)`` (%); lever arm ``|p_est - p_true|`` (mm);
  axis: angle between ``m_est`` and ``m_true`` (deg);
- clock: offset ``t0_est - t0_true`` (ms), drift ``d_est - d_true`` (ppm), and the largest error
  of the mapped magnetic time ``t0 + (1 + d) t`` over the recording's frames (ms).

A self-calibrating method (``ekf-selfcal``, ``graph-batch-selfcal``) fits no calibration: each
of its estimates carries the calibration it estimated on that recording, over time
(``info["selfcal"]``, :mod:`baselines.filters.selfcal`). :func:`selfcal_errors` gives the same
errors along that history (with the filter's 1-sigma, :func:`selfcal_sigmas`), and
:func:`check_selfcal` the final ones per test recording, their rms and worst over recordings, and
the design values' errors beside them.

The raw-reading fusers' array calibration (``baselines.tight.fit_array``: per-sensor position,
tilt, gain, offset and the nuisance subspace) against the array the dataset was simulated with
(:func:`lab_array_truth`, re-drawn from the preset and seed): :func:`array_errors`,
:func:`nuisance_cosines`, :func:`model_error_T`, all together for a preset's training part in
:func:`benchmark_array_calibration` (``python -m evaluation.calibration_check array``).

The same errors of a calibration's own fit: :func:`calibration_report` gives its estimated values
and, with the recordings it was fitted on, their errors (its clocks are theirs). How well a clock
can be known is set by the data: the simulator's magnetic errors vary in time (0.05-1 Hz), which
a time shift partly mimics; :func:`clock_oracle_error` measures that limit (the clock fit with
the true spatial calibration), and :func:`benchmark_calibration` sets both side by side on a
preset's training split. ``python -m evaluation.calibration_check [split]`` prints it for the
benchmark preset.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from baselines.calibration import (
    Calibration,
    CalibrationConfig,
    CalibrationError,
    ClockModel,
    calibrate,
    fit_clock_to_ground_truth,
)
from fusionlab.geometry import Pose, angle_between
from fusionlab.types import Recording, Truth

__all__ = ["CalibrationCheck", "check_calibration", "check_learnt_extrinsics", "hand_eye_errors",
           "hand_eye_worst", "pose_errors", "CalibrationReport", "calibration_report",
           "clock_oracle_error", "benchmark_calibration", "SELFCAL_ERRORS", "selfcal_errors",
           "selfcal_sigmas", "check_selfcal", "lab_array_truth", "array_errors",
           "nuisance_cosines", "model_error_T", "benchmark_array_calibration"]


def pose_errors(est: Pose, true: Pose) -> dict[str, float]:
    """Rotation (deg) and translation (mm) error of one estimated rigid transform."""
    return {
        "rot_deg": float(np.degrees((true.rotation.inv() * est.rotation).magnitude())),
        "trans_mm": float(1e3 * np.linalg.norm(np.asarray(est.translation)
                                               - np.asarray(true.translation))),
    }


def hand_eye_errors(T_BC: Pose, scale: float, truth: Truth) -> dict[str, float]:
    """One camera's hand-eye rotation (deg) and translation (mm) errors and its EVO scale error
    (%) against the truth."""
    e = pose_errors(T_BC, truth.T_BC)
    e["scale_pct"] = float(100.0 * (float(scale) / truth.evo_scale - 1.0))
    return e


def hand_eye_worst(hand_eye: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """The largest of each :func:`hand_eye_errors` figure over cameras."""
    return {"T_BC_rot_deg": max(v["rot_deg"] for v in hand_eye.values()),
            "T_BC_trans_mm": max(v["trans_mm"] for v in hand_eye.values()),
            "evo_scale_pct": max(abs(v["scale_pct"]) for v in hand_eye.values())}


@dataclass(frozen=True)
class CalibrationCheck:
    """Errors of one calibration; ``worst`` gathers the largest of each kind."""

    hand_eye: Mapping[str, Mapping[str, float]]  #: camera -> rot_deg, trans_mm, scale_pct
    T_WS: Mapping[str, float]
    p_BM_mm: float
    m_B_deg: float
    clocks: Mapping[str, Mapping[str, float]]  #: test recording -> offset_ms, drift_ppm, ...

    @property
    def worst(self) -> dict[str, float]:
        out: dict[str, float] = {"T_WS_rot_deg": self.T_WS["rot_deg"],
                                 "T_WS_trans_mm": self.T_WS["trans_mm"],
                                 "p_BM_mm": self.p_BM_mm, "m_B_deg": self.m_B_deg}
        if self.hand_eye:
            out.update(hand_eye_worst(self.hand_eye))
        if self.clocks:
            out["clock_offset_ms"] = max(abs(v["offset_ms"]) for v in self.clocks.values())
            out["clock_map_ms"] = max(v["max_map_ms"] for v in self.clocks.values())
            out["clock_drift_ppm"] = max(abs(v["drift_ppm"]) for v in self.clocks.values())
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"hand_eye": {k: dict(v) for k, v in self.hand_eye.items()},
                "T_WS": dict(self.T_WS), "p_BM_mm": self.p_BM_mm, "m_B_deg": self.m_B_deg,
                "clocks": {k: dict(v) for k, v in self.clocks.items()}, "worst": self.worst}


def _map_errors(clock: ClockModel, truth: Truth, t: np.ndarray) -> np.ndarray:
    """|error| of the mapped magnetic time ``t0 + (1 + d) t`` at camera times ``t`` (s)."""
    return np.abs(clock.cam_to_mag(t) - (truth.clock_offset_s + (1.0 + truth.clock_drift) * t))


def _clock_errors(clock: ClockModel, rec: Recording) -> dict[str, float]:
    assert rec.truth is not None
    tr = rec.truth
    t = rec.frame_times
    return {
        "offset_ms": 1e3 * (clock.offset_s - tr.clock_offset_s),
        "drift_ppm": 1e6 * (clock.drift - tr.clock_drift),
        "max_map_ms": float(1e3 * np.max(_map_errors(clock, tr, t))) if len(t) else 0.0,
    }


def check_calibration(calibration: Calibration, test_recordings: Mapping[str, Recording],
                      test_clocks: Mapping[str, ClockModel] | None = None
                      ) -> CalibrationCheck | None:
    """Errors of ``calibration`` against the truth carried by ``test_recordings``.

    ``test_clocks`` are the clocks the method used on each test recording (from
    ``clock_for(calibration, recording.stripped())``); recordings without one are skipped. None when
    no recording carries truth (real data).
    """
    recs = [r for r in test_recordings.values() if r.truth is not None]
    if not recs:
        return None
    hand_eye: dict[str, dict[str, float]] = {}
    for r in recs:
        cam = r.meta.camera
        assert r.truth is not None
        if cam in calibration.T_BC and cam not in hand_eye:
            hand_eye[cam] = hand_eye_errors(calibration.T_BC[cam], calibration.scale(cam),
                                            r.truth)
    tr0 = recs[0].truth
    assert tr0 is not None
    clocks = {}
    for r in recs:
        if test_clocks is not None and r.name in test_clocks:
            clocks[r.name] = _clock_errors(test_clocks[r.name], r)
    return CalibrationCheck(
        hand_eye=hand_eye,
        T_WS=pose_errors(calibration.T_WS, tr0.T_WS),
        p_BM_mm=float(1e3 * np.linalg.norm(calibration.p_BM_m - tr0.p_BM_m)),
        m_B_deg=float(np.degrees(angle_between(calibration.m_B, tr0.m_B))),
        clocks=clocks,
    )


def check_learnt_extrinsics(extrinsics: Mapping[str, Mapping[str, Any]],
                            test_recordings: Mapping[str, Recording]) -> dict[str, Any] | None:
    """Errors of the hand-eye transforms and EVO scales a network learnt (``{camera: {"T_BC":
    Pose, "evo_scale": s}}``, :meth:`deep.fuser.EndoVMFuseNet.learnt_extrinsics`) against the
    truth of the test recordings' cameras, with the same errors for the identity the network
    starts from. None without truth or without a learnt camera among the test recordings."""
    cams: dict[str, dict[str, float]] = {}
    start: dict[str, dict[str, float]] = {}
    identity = Pose(np.zeros(3), Rotation.identity())
    for r in test_recordings.values():
        cam = r.meta.camera
        if r.truth is None or cam not in extrinsics or cam in cams:
            continue
        cams[cam] = hand_eye_errors(extrinsics[cam]["T_BC"], extrinsics[cam]["evo_scale"],
                                    r.truth)
        start[cam] = hand_eye_errors(identity, 1.0, r.truth)
    if not cams:
        return None
    return {"hand_eye": cams, "worst": hand_eye_worst(cams),
            "identity_worst": hand_eye_worst(start)}


# --- a self-calibrating method's estimates ------------------------------------------------------
#: The errors of a self-calibration, in display units, as :attr:`CalibrationCheck.worst` names
#: them: hand-eye rotation (deg) and lever (mm), EVO scale (%), array rotation (deg) and
#: translation (mm), lever arm (mm), axis (deg), clock offset (ms; signed per recording).
SELFCAL_ERRORS = ("T_BC_rot_deg", "T_BC_trans_mm", "evo_scale_pct", "T_WS_rot_deg",
                  "T_WS_trans_mm", "p_BM_mm", "m_B_deg", "clock_offset_ms")


def selfcal_errors(history: Mapping[str, Any], truth: Truth) -> dict[str, np.ndarray]:
    """The errors (:data:`SELFCAL_ERRORS`) of a self-calibration's history (an estimate's
    ``info["selfcal"]``, or its ``reference``) against the truth, one value per recorded frame;
    rotations: angle of ``R_true^T R_est``, translations ``|t_est - t_true|``, scale
    ``100 (s_est / s_true - 1)``, offset ``t0_est - t0_true``."""
    R_bc = Rotation.from_rotvec(np.asarray(history["T_BC_rotvec"]))
    R_ws = Rotation.from_rotvec(np.asarray(history["T_WS_rotvec"]))
    m = np.asarray(history["m_B"])
    return {
        "T_BC_rot_deg": np.degrees((truth.T_BC.rotation.inv() * R_bc).magnitude()),
        "T_BC_trans_mm": 1e3 * np.linalg.norm(np.asarray(history["T_BC_t"])
                                              - truth.T_BC.translation, axis=1),
        "evo_scale_pct": 100.0 * (np.asarray(history["scale"]) / truth.evo_scale - 1.0),
        "T_WS_rot_deg": np.degrees((truth.T_WS.rotation.inv() * R_ws).magnitude()),
        "T_WS_trans_mm": 1e3 * np.linalg.norm(np.asarray(history["T_WS_t"])
                                              - truth.T_WS.translation, axis=1),
        "p_BM_mm": 1e3 * np.linalg.norm(np.asarray(history["p_BM"]) - truth.p_BM_m, axis=1),
        "m_B_deg": np.degrees(angle_between(m, np.broadcast_to(truth.m_B, m.shape))),
        "clock_offset_ms": 1e3 * (np.asarray(history["offset_s"]) - truth.clock_offset_s),
    }


def selfcal_sigmas(history: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The filter's 1-sigma of each :data:`SELFCAL_ERRORS` quantity per recorded frame: the
    root sum of squares of its error states' sigmas (the rms of the error's magnitude, for a
    vector), in the same units; the scale's relative (%)."""
    sig = np.asarray(history["sigma"])
    sl = history["state_slices"]

    def rss(block: str, k: float) -> np.ndarray:
        a, b = sl[block]
        return k * np.sqrt(np.sum(np.square(sig[:, a:b]), axis=1))

    deg = math.degrees(1.0)
    return {"T_BC_rot_deg": rss("T_BC_rot", deg), "T_BC_trans_mm": rss("T_BC_trans", 1e3),
            "evo_scale_pct": rss("scale", 100.0), "T_WS_rot_deg": rss("T_WS_rot", deg),
            "T_WS_trans_mm": rss("T_WS_trans", 1e3), "p_BM_mm": rss("p_BM", 1e3),
            "m_B_deg": rss("m_B", deg), "clock_offset_ms": rss("clock_offset", 1e3)}


def check_selfcal(histories: Mapping[str, Mapping[str, Any]],
                  test_recordings: Mapping[str, Recording]) -> dict[str, Any] | None:
    """The final errors of a self-calibrating method on each test recording (its estimates'
    ``info["selfcal"]`` by recording), against the truth the recordings carry.

    Returns ``recordings`` (per recording: the final errors, signed scale and offset), ``rms``
    and ``worst`` (largest absolute) over the recordings, ``design_rms`` and ``design_worst``
    (the same for the reference, the design values the method started from), ``final_sigma_rms``
    (its own 1-sigma, rms over recordings) and ``self_calibrated``; None without truth.
    """
    per: dict[str, dict[str, float]] = {}
    start: dict[str, dict[str, float]] = {}
    sig: dict[str, dict[str, float]] = {}
    for name, h in histories.items():
        rec = test_recordings.get(name)
        if rec is None or rec.truth is None or not len(h.get("t", ())):
            continue
        per[name] = {k: float(v[-1]) for k, v in selfcal_errors(h, rec.truth).items()}
        if "reference" in h:
            start[name] = {k: float(v[0]) for k, v in
                           selfcal_errors(h["reference"], rec.truth).items()}
        if "sigma" in h:
            sig[name] = {k: float(v[-1]) for k, v in selfcal_sigmas(h).items()}
    if not per:
        return None

    def rms(d: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
        return {k: float(np.sqrt(np.mean([v[k] ** 2 for v in d.values()])))
                for k in SELFCAL_ERRORS} if d else {}

    def worst(d: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
        return {k: float(max(abs(v[k]) for v in d.values())) for k in SELFCAL_ERRORS} if d \
            else {}

    return {"self_calibrated": True, "n_recordings": len(per), "recordings": per,
            "rms": rms(per), "worst": worst(per), "design_rms": rms(start),
            "design_worst": worst(start), "final_sigma_rms": rms(sig)}


# --- a calibration's own fit: its estimates, and its errors on the recordings it was fitted on --
def _estimates(calib: Calibration) -> dict[str, Any]:
    """The estimated values in display units (mm, deg, ms, ppm)."""
    return {
        "hand_eye": {c: {"t_mm": (1e3 * T.translation).tolist(),
                         "rotvec_deg": np.degrees(T.rotation.as_rotvec()).tolist(),
                         "scale": calib.scale(c)} for c, T in calib.T_BC.items()},
        "T_WS": {"t_mm": (1e3 * calib.T_WS.translation).tolist(),
                 "rotvec_deg": np.degrees(calib.T_WS.rotation.as_rotvec()).tolist()},
        "p_BM_mm": (1e3 * calib.p_BM_m).tolist(), "m_B": calib.m_B.tolist(),
        "clocks": {k: {"offset_ms": 1e3 * c.offset_s, "drift_ppm": 1e6 * c.drift}
                   for k, c in calib.clocks.items()},
        "noise": calib.noise.to_dict(),
    }


@dataclass(frozen=True)
class CalibrationReport:
    """Estimated values, and their errors against the simulator's truth where it is known."""

    estimates: dict[str, Any]
    check: CalibrationCheck | None = None  #: None without truth

    @property
    def errors(self) -> dict[str, Any]:
        """:meth:`CalibrationCheck.to_dict` without ``worst``; empty without truth."""
        if self.check is None:
            return {}
        return {k: v for k, v in self.check.to_dict().items() if k != "worst"}

    def to_dict(self) -> dict[str, Any]:
        return {"estimates": self.estimates, "errors": self.errors}

    def worst(self) -> dict[str, float]:
        """The largest error of each kind (:attr:`CalibrationCheck.worst`); empty without truth."""
        return {} if self.check is None else self.check.worst

    def to_text(self) -> str:
        lines = ["calibration"]
        est, errors = self.estimates, self.errors
        for cam, v in est.get("hand_eye", {}).items():
            err = errors.get("hand_eye", {}).get(cam)
            s = (f"  T_BC[{cam}]: t = {np.round(np.array(v['t_mm']), 3).tolist()} mm, "
                 f"scale = {v['scale']:.4f}")
            if err:
                s += (f"   error: {err['rot_deg']:.3f} deg, {err['trans_mm']:.3f} mm, "
                      f"scale {err['scale_pct']:+.3f} %")
            lines.append(s)
        if "T_WS" in est:
            s = f"  T_WS: t = {np.round(np.array(est['T_WS']['t_mm']), 3).tolist()} mm"
            if "T_WS" in errors:
                s += (f"   error: {errors['T_WS']['rot_deg']:.3f} deg, "
                      f"{errors['T_WS']['trans_mm']:.3f} mm")
            lines.append(s)
            s = (f"  p_BM = {np.round(np.array(est['p_BM_mm']), 3).tolist()} mm, "
                 f"m_B = {np.round(np.array(est['m_B']), 4).tolist()}")
            if "p_BM_mm" in errors:
                s += f"   error: {errors['p_BM_mm']:.3f} mm, {errors['m_B_deg']:.3f} deg"
            lines.append(s)
        for name, v in est.get("clocks", {}).items():
            s = f"  clock[{name}]: t0 = {v['offset_ms']:.2f} ms, drift = {v['drift_ppm']:.1f} ppm"
            err = errors.get("clocks", {}).get(name)
            if err:
                s += (f"   error: t0 {err['offset_ms']:+.2f} ms, drift {err['drift_ppm']:+.1f} "
                      f"ppm, max map {err['max_map_ms']:.2f} ms")
            lines.append(s)
        if "noise" in est:
            n = est["noise"]
            lines.append(f"  noise: EVO {1e3 * n['evo_trans_m']:.4f} mm, "
                         f"{math.degrees(n['evo_rot_rad']):.4f} deg per frame; magnetic "
                         f"{1e3 * n['mag_pos_m']:.3f} mm, {math.degrees(n['mag_axis_rad']):.3f} "
                         "deg")
        w = self.worst()
        if w:
            lines.append("  worst: " + ", ".join(f"{k} {v:.3f}" for k, v in w.items()))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_text()


def calibration_report(calib: Calibration,
                       truth: Iterable[Recording] | Mapping[str, Recording] | None = None,
                       ) -> CalibrationReport:
    """Estimated values of ``calib``; with recordings carrying ``truth``, their errors too.

    The errors are :func:`check_calibration`'s, with ``calib``'s own clocks for the recordings
    it was fitted on. A given recording without truth raises
    :class:`~baselines.calibration.config.CalibrationError`.
    """
    if truth is None:
        return CalibrationReport(_estimates(calib))
    recs: dict[str, Recording] = {}
    for r in (truth.values() if isinstance(truth, Mapping) else truth):
        if r.truth is None:
            raise CalibrationError("recording has no truth to compare with", recording=r.name)
        recs[r.name] = r
    return CalibrationReport(_estimates(calib), check_calibration(calib, recs, calib.clocks))


def clock_oracle_error(recording: Recording, config: CalibrationConfig | None = None,
                       ) -> tuple[float, float]:
    """What the data allow: the clock fit with the *true* ``T_WS``, ``p_BM`` and ``m_B``
    (:func:`baselines.calibration.fit_clock_to_ground_truth`, from the true clock).

    Returns its errors against the true clock (offset in s, largest mapping error over the
    recording's frames in s). Magnetic errors that vary with time (the actuation-coil residual of
    the simulator, 0.05-1 Hz) shift the best-fitting offset as much as a clock error would, so no
    method fitting motion to magnetic data gets closer than this on that recording.
    """
    tr = recording.truth
    if tr is None or recording.gt is None:
        raise CalibrationError("clock_oracle_error needs gt and truth", recording=recording.name)
    clock = fit_clock_to_ground_truth(recording, tr.T_WS, tr.p_BM_m, tr.m_B,
                                      ClockModel(tr.clock_offset_s, tr.clock_drift), config)
    err = _map_errors(clock, tr, np.asarray(recording.frame_times))
    return clock.offset_s - tr.clock_offset_s, float(err.max())


def benchmark_calibration(split: str = "paper", seed: int = 0, preset: str = "benchmark",
                          config: CalibrationConfig | None = None,
                          ) -> tuple[CalibrationReport, dict[str, dict[str, Any]]]:
    """Calibrate on a preset's training split and compare with the simulator's truth.

    Returns the report and, per training recording, its trajectory kind, clock error, the
    oracle's clock error (:func:`clock_oracle_error`) and the position error the clock error
    causes (rms speed times the mapping error, mm).
    """
    from fusionlab.sim.presets import simulate_preset

    ds = simulate_preset(preset, seed=seed)
    train = ds.parts(split, "train")
    rep = calibration_report(calibrate(train, config), train)
    clocks: dict[str, dict[str, Any]] = {}
    for r in train:
        e = rep.errors["clocks"][r.name]
        o_err, _ = clock_oracle_error(r, config)
        v = np.linalg.norm(np.diff(r.gt.positions_m, axis=0), axis=1) / np.diff(r.gt.t)
        clocks[r.name] = {"kind": r.meta.trajectory_kind, "offset_ms": e["offset_ms"],
                          "oracle_offset_ms": 1e3 * o_err,
                          "position_mm": float(np.sqrt(np.mean(v**2)) * e["max_map_ms"])}
    return rep, clocks


# --- the raw-reading array calibration (baselines/tight) ----------------------------------------
def lab_array_truth(preset: str = "benchmark", seed: int = 0, lab: int = 0) -> tuple[Any, Any]:
    """``(ArrayCalibration, LabSetup)`` of the array a preset's dataset was simulated with: the
    as-built sensors (positions, axes, gains, offsets) at the true array pose, the true lever
    arm and axis (``fusionlab.sim.simulate.draw_lab``, which the dataset's seed and preset
    determine; the recordings' ``truth`` does not carry the sensors)."""
    from baselines.tight import ArrayCalibration
    from fusionlab.sim import PRESETS
    from fusionlab.sim.simulate import draw_lab

    setup = draw_lab(PRESETS[preset].config, seed, lab)
    a = setup.array
    truth = ArrayCalibration.from_array(setup.T_WS, a.true_positions_S, a.true_axes_S, a.gains,
                                        a.offsets_T, PRESETS[preset].config.magnetic.array.noise_T,
                                        p_BM_m=setup.p_BM_m, m_B=setup.m_B)
    return truth, setup


def array_errors(fit: Any, truth: Any) -> dict[str, float]:
    """Errors of an array calibration (``baselines.tight.ArrayCalibration``) against the true
    array: per sensor in each array's own frame (its rigid fit to the design grid; gains
    relative to their mean): position (mm, rms over sensors of the 3-D error), tilt (deg, rms
    angle of the sensitive axis), gain (%, rms), offset (uT, rms); the same positions in W
    (mm, no frame fitted); and the common parts: mean gain (%), array pose (mm, deg), lever arm
    (mm), axis (deg)."""
    f, t = fit.in_array_frame(), truth.in_array_frame()
    gf, gt = f["gains"], t["gains"]
    cos = np.clip(np.sum(f["axes_S"] * t["axes_S"], axis=1), -1.0, 1.0)
    Tf, Tt = fit.T_WS, truth.T_WS
    return {
        "position_mm": 1e3 * float(np.sqrt(np.mean(np.sum(
            (f["positions_S"] - t["positions_S"]) ** 2, axis=1)))),
        "position_W_mm": 1e3 * float(np.sqrt(np.mean(np.sum(
            (fit.positions_W - truth.positions_W) ** 2, axis=1)))),
        "tilt_deg": float(np.degrees(np.sqrt(np.mean(np.arccos(cos) ** 2)))),
        "gain_pct": 100.0 * float(np.sqrt(np.mean((gf / gf.mean() - gt / gt.mean()) ** 2))),
        "offset_uT": 1e6 * float(np.sqrt(np.mean((fit.offsets_T - truth.offsets_T) ** 2))),
        "mean_gain_pct": 100.0 * float(gf.mean() / gt.mean() - 1.0),
        **{"T_WS_" + k: v for k, v in pose_errors(Tf, Tt).items()},
        "p_BM_mm": 1e3 * float(np.linalg.norm(fit.p_BM_m - truth.p_BM_m)),
        "m_B_deg": float(np.degrees(angle_between(fit.m_B, truth.m_B))),
    }


def nuisance_cosines(fit: Any, setup: Any) -> np.ndarray:
    """Principal cosines between the fitted nuisance subspace and the column space of the coil
    residual ``G_true - G_model`` (1: contained)."""
    a = setup.array
    Q = np.linalg.qr(a.coil_gain_true_T_per_A - a.coil_gain_model_T_per_A)[0]
    if fit.nuisance.shape[1] == 0:
        return np.zeros(Q.shape[1])
    return np.linalg.svd(Q.T @ fit.nuisance, compute_uv=False)


def model_error_T(arr: Any, truth: Any, recordings: Iterable[Recording]) -> float:
    """rms (T) of ``arr``'s predicted readings against the true array's (same ring model; noise
    and nuisance left out) at the magnet poses of ``recordings`` (their ground truth at the
    true clock, with each array's own lever arm and axis)."""
    from baselines.calibration.streams import _GtInterp
    from baselines.tight import HallModel

    sq, n_all = 0.0, 0
    for rec in recordings:
        tr = rec.truth
        assert tr is not None and rec.gt is not None
        t_cam = (np.asarray(rec.mag.t) - tr.clock_offset_s) / (1.0 + tr.clock_drift)
        gt = _GtInterp(rec)
        P, rot = gt(t_cam[(t_cam > gt.t0) & (t_cam < gt.t1)])
        R = rot.as_matrix()
        n = len(P)

        def h(a: Any, R: np.ndarray = R, P: np.ndarray = P, n: int = n) -> np.ndarray:
            return HallModel(a).predict(R, P, np.tile(a.p_BM_m, (n, 1)), np.tile(a.m_B, (n, 1)))

        sq += float(np.sum((h(arr) - h(truth)) ** 2))
        n_all += h(truth).size
    return math.sqrt(sq / max(n_all, 1))


def benchmark_array_calibration(split: str = "paper", seed: int = 0, preset: str = "benchmark",
                                dataset: Any = None) -> dict[str, Any]:
    """The array calibration of ``ekf-tight`` fitted on a preset's training part against the
    simulated array: :func:`array_errors` of the fit and of the design array (what it starts
    from, at the 5-DoF calibration's array pose), the nuisance subspace against the coil
    residual's, the fit's residual, and the model error of each on the test parts' poses."""
    from baselines.tight import ArrayCalibration, fit_array
    from fusionlab.sim.presets import simulate_preset

    ds = dataset if dataset is not None else simulate_preset(preset, seed=seed)
    train = ds.parts(split, "train")
    test = ds.parts(split, "test")
    calib = calibrate(train)
    fit = fit_array(train, calib)
    truth, setup = lab_array_truth(preset, seed)
    design = ArrayCalibration.nominal(calib.T_WS, calib.p_BM_m, calib.m_B)
    loose = {"p_BM_mm": 1e3 * float(np.linalg.norm(calib.p_BM_m - truth.p_BM_m)),
             "m_B_deg": float(np.degrees(angle_between(calib.m_B, truth.m_B))),
             **{"T_WS_" + k: v for k, v in pose_errors(calib.T_WS, truth.T_WS).items()}}
    return {"fit": array_errors(fit, truth), "design": array_errors(design, truth),
            "loose": loose, "nuisance_dim": int(fit.nuisance.shape[1]),
            "nuisance_cosines": nuisance_cosines(fit, setup).tolist(),
            "white_rms_uT": fit.report["white_rms_uT"], "samples": fit.report["samples"],
            "model_error_uT": {"fit": 1e6 * model_error_T(fit, truth, test),
                               "design": 1e6 * model_error_T(design, truth, test)},
            "build_tolerance": {"position_mm_per_axis": 0.3, "tilt_deg_per_axis": 2.0,
                                "gain_pct": 1.0, "offset_uT": 1.5}}


if __name__ == "__main__":  # pragma: no cover - a thin script
    import sys
    import time

    t_start = time.perf_counter()
    if sys.argv[1:2] == ["array"]:  # the raw-reading array calibration
        import json

        print(json.dumps(benchmark_array_calibration(*(sys.argv[2:3] or ["paper"])), indent=1))
        raise SystemExit(0)
    rep, clocks = benchmark_calibration(*(sys.argv[1:2] or ["paper"]))
    print(rep.to_text())
    print("clock errors (ms) against the truth and what the data allow (oracle), by kind:")
    for name, c in clocks.items():
        print(f"  {name}: {c['kind']:5s} offset {c['offset_ms']:+7.2f} ms, oracle "
              f"{c['oracle_offset_ms']:+7.2f} ms, as position {c['position_mm']:.3f} mm")
    off = np.array([abs(c["offset_ms"]) for c in clocks.values()])
    ora = np.array([abs(c["oracle_offset_ms"]) for c in clocks.values()])
    print(f"  |offset| median {np.median(off):.1f} ms (oracle {np.median(ora):.1f} ms), "
          f"within 5 ms: {int((off <= 5).sum())}/{len(off)} (oracle {int((ora <= 5).sum())})")
    print(f"({time.perf_counter() - t_start:.1f} s)")
