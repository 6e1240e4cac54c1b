"""The :class:`Calibration` every classical method consumes, and its JSON form.

What is constant where (docs/conventions.md, "Frames"): ``T_WS`` one per dataset (one lab
set-up), ``T_BC``
and the EVO scale one per camera, ``p_BM`` and ``m_B`` one per capsule; the magnetic clock's
offset and drift change with every recording, so a calibration holds the clock of each recording
it was fitted on and a rule for recordings it has not seen (estimated from the recording's own
streams, no ground truth needed).

Three ways to get one: :func:`baselines.calibration.calibrate` (fitted on training recordings, as
a real lab would), :meth:`Calibration.nominal` (the *uncalibrated* mode: identity extrinsics,
nominal lever arm and axis, unit scale, raw clocks) and :meth:`Calibration.from_truth` (the
simulator's truth: for tests and as an oracle upper bound, never used by a registered method).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fusionlab.design import DESIGN_M_B, DESIGN_P_BM_M
from fusionlab.errors import ConfigError
from fusionlab.geometry import Pose
from fusionlab.jsonable import json_clean
from fusionlab.types import Recording, Truth

__all__ = ["ClockModel", "NoiseModel", "Calibration", "NOMINAL_M_B", "NOMINAL_P_BM_M"]

#: The capsule's design (fusionlab.design): magnet 12 mm behind the camera, axis along z_B.
NOMINAL_P_BM_M = np.array(DESIGN_P_BM_M)
NOMINAL_M_B = np.array(DESIGN_M_B)


@dataclass(frozen=True)
class ClockModel:
    """``t_mag = offset_s + (1 + drift) * t_cam``: magnetic timestamps onto the camera clock."""

    offset_s: float = 0.0
    drift: float = 0.0

    def mag_to_cam(self, t_mag: np.ndarray) -> np.ndarray:
        return (np.asarray(t_mag, dtype=np.float64) - self.offset_s) / (1.0 + self.drift)

    def cam_to_mag(self, t_cam: np.ndarray) -> np.ndarray:
        return self.offset_s + (1.0 + self.drift) * np.asarray(t_cam, dtype=np.float64)


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise levels (1-sigma) for the filters' R and Q and the graph's noise models.

    EVO: per-frame relative-motion noise in the camera frame; magnetic: position (m) and axis
    angle (rad) noise in W. Defaults are deliberately generic (what one would assume without
    fitting); :func:`baselines.calibration.calibrate` fits them from residuals.
    """

    evo_trans_m: float = 2.0e-4  #: per-frame translation increment noise
    evo_rot_rad: float = float(np.deg2rad(0.2))  #: per-frame rotation increment noise
    mag_pos_m: float = 2.0e-3  #: magnetic position noise, per axis
    mag_axis_rad: float = float(np.deg2rad(6.0))  #: magnetic axis noise, per tangent axis

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def _pose_dict(p: Pose) -> dict[str, list[float]]:
    return {"t": p.translation.tolist(), "q_xyzw": p.quat_xyzw().tolist()}


def _pose_from(d: Mapping[str, Any]) -> Pose:
    return Pose.from_quat(np.array(d["t"], dtype=float), np.array(d["q_xyzw"], dtype=float))


@dataclass(frozen=True, eq=False)
class Calibration:
    """Everything a classical fuser needs to relate EVO, magnetic data and the world frame."""

    T_WS: Pose = field(default_factory=Pose.identity)  #: sensor array in world
    T_BC: Mapping[str, Pose] = field(default_factory=dict)  #: camera name -> hand-eye
    evo_scale: Mapping[str, float] = field(default_factory=dict)  #: camera -> EVO/true scale
    p_BM_m: np.ndarray = field(default_factory=lambda: NOMINAL_P_BM_M.copy())
    m_B: np.ndarray = field(default_factory=lambda: NOMINAL_M_B.copy())
    clocks: Mapping[str, ClockModel] = field(default_factory=dict)  #: recording -> clock
    #: whether to estimate the clock of an unseen recording from its own streams
    estimate_unseen_clock: bool = True
    noise: NoiseModel = field(default_factory=NoiseModel)
    calibrated: bool = True
    report: Mapping[str, Any] = field(default_factory=dict)  #: fit diagnostics (residuals, ...)

    def __post_init__(self) -> None:
        m = np.array(self.m_B, dtype=np.float64)
        if m.shape != (3,) or not np.isfinite(m).all() or np.linalg.norm(m) < 1e-9:
            raise ConfigError(f"m_B must be a finite non-zero 3-vector, got {self.m_B!r}")
        object.__setattr__(self, "m_B", m / np.linalg.norm(m))
        object.__setattr__(self, "p_BM_m", np.array(self.p_BM_m, dtype=np.float64).reshape(3))
        for k in ("T_BC", "evo_scale", "clocks", "report"):
            object.__setattr__(self, k, dict(getattr(self, k)))

    # --- the three sources --------------------------------------------------------------------
    @classmethod
    def nominal(cls) -> Calibration:
        """The uncalibrated mode: identity extrinsics, nominal lever arm and axis, raw clocks."""
        return cls(calibrated=False, estimate_unseen_clock=False)

    @classmethod
    def from_truth(cls, recordings: list[Recording] | Mapping[str, Truth]) -> Calibration:
        """The simulator's truth (tests and oracle diagnostics only)."""
        truths: dict[str, tuple[str, Truth]] = {}
        if isinstance(recordings, Mapping):
            truths = {k: ("", v) for k, v in recordings.items()}
        else:
            for r in recordings:
                if r.truth is None:
                    raise ConfigError("recording has no truth", recording=r.name)
                truths[r.name] = (r.meta.camera, r.truth)
        if not truths:
            raise ConfigError("no truth to build a calibration from")
        first = next(iter(truths.values()))[1]
        return cls(
            T_WS=first.T_WS,
            T_BC={cam: tr.T_BC for cam, tr in truths.values()},
            evo_scale={cam: tr.evo_scale for cam, tr in truths.values()},
            p_BM_m=first.p_BM_m, m_B=first.m_B,
            clocks={name: ClockModel(tr.clock_offset_s, tr.clock_drift)
                    for name, (_, tr) in truths.items()},
            estimate_unseen_clock=False,
        )

    # --- lookups ------------------------------------------------------------------------------
    def hand_eye(self, camera: str) -> Pose:
        """``T_BC`` of a camera (identity when uncalibrated or unknown camera)."""
        return self.T_BC.get(camera, Pose.identity())

    def scale(self, camera: str) -> float:
        return float(self.evo_scale.get(camera, 1.0))

    def with_(self, **changes: Any) -> Calibration:
        return replace(self, **changes)

    # --- JSON ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "fusionlab-calibration", "version": 1,
            "calibrated": self.calibrated,
            "estimate_unseen_clock": self.estimate_unseen_clock,
            "T_WS": _pose_dict(self.T_WS),
            "T_BC": {k: _pose_dict(v) for k, v in self.T_BC.items()},
            "evo_scale": {k: float(v) for k, v in self.evo_scale.items()},
            "p_BM_m": self.p_BM_m.tolist(), "m_B": self.m_B.tolist(),
            "clocks": {k: {"offset_s": c.offset_s, "drift": c.drift}
                       for k, c in self.clocks.items()},
            "noise": self.noise.to_dict(),
            "report": json_clean(self.report),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Calibration:
        if d.get("format") != "fusionlab-calibration" or d.get("version") != 1:
            raise ConfigError("not a fusionlab calibration (version 1)")
        try:
            return cls(
                T_WS=_pose_from(d["T_WS"]),
                T_BC={k: _pose_from(v) for k, v in d["T_BC"].items()},
                evo_scale={k: float(v) for k, v in d["evo_scale"].items()},
                p_BM_m=np.array(d["p_BM_m"], dtype=float), m_B=np.array(d["m_B"], dtype=float),
                clocks={k: ClockModel(float(v["offset_s"]), float(v["drift"]))
                        for k, v in d["clocks"].items()},
                estimate_unseen_clock=bool(d["estimate_unseen_clock"]),
                noise=NoiseModel(**{k: float(v) for k, v in d["noise"].items()}),
                calibrated=bool(d["calibrated"]), report=d.get("report", {}),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"malformed calibration: {e}") from None

    def save(self, path: str | Path) -> None:
        """Write as JSON, atomically (temporary file, then rename)."""
        from fusionlab.io.atomic import atomic_write

        with atomic_write(path) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"cannot read calibration: {e}", file=str(path)) from None
        try:
            return cls.from_dict(d)
        except ConfigError as e:
            raise e.located(file=str(path)) from None
