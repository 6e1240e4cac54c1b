"""What the network sees: per-sample features of the raw streams, batch and incremental.

No calibrated value enters here (what calibration the network has, it learns from its training
targets, the motion-capture ground truth). Each feature is a function of one raw stream (and,
in anchor mode, of ``initial_pose``), computed over a *sequence*: the samples the network sees
since its hidden state was zero (a training window, a test recording).

EVO (camera clock, one row per frame): EVO's origin V differs in every recording, so its pose
enters as frame-to-frame relative motion ``T_rel = T_VC(p)^-1 T_VC(i)`` from the last tracked frame
``p < i`` (translation in C_p, Euler vector), with flags: tracked, has a relative motion, the
relative motion spans a tracking loss (a relocalization jump hides in it), has a previous frame;
and ``log dt`` to the previous frame and to ``p``.

Magnetic (its own clock, one row per sample): position and unit axis in S as measured, a
validity flag, has-a-previous-sample, ``log dt`` to the previous sample (a dropped sample shows as
a doubled interval). With the raw readings as the magnetic input (:class:`~deep.config.MagInput`
``HALL``, :func:`hall_layout`) the position and axis are replaced by the K readings (T), each
with a flag of its own: a reading is *usable* when it is finite and below the saturation level
(:func:`hall_usable`), so a dead, NaN or saturated sensor is masked alone and the other sensors
of its sample still count; ``valid`` then says that at least one reading is usable.

Anchor modes (:class:`~deep.config.AnchorMode`, per frame): the anchor pose, the anchor composed
with EVO's motion since its first tracked frame of the sequence, ``T_anchor T_C0Ct`` (the body
pose if the hand-eye transform were the identity), and ``log(1 + t - t_anchor)``, how stale the
anchor is (so the network can trust EVO near the anchor and the magnetic stream far from it);
positions in m, rotations as the 6-D representation (continuous).

NaN policy: invalid samples carry NaN or garbage in the raw streams; here every value that is not
backed by its flag is set to 0 and the flag says so. :class:`~deep.model.FeatureNorm` normalises
gated columns only and writes exactly 0 elsewhere, so an invalid sample never poisons the network.

The incremental classes (:class:`EvoFeatureState`, :class:`MagFeatureState`,
:class:`AnchorFeatureState`) compute the same rows one sample at a time for streaming; a test
checks that they agree with the batch functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.geometry import Pose

from .config import RotationRep

__all__ = [
    "Column",
    "EVO_LAYOUT",
    "MAG_LAYOUT",
    "ANCHOR_LAYOUT",
    "hall_layout",
    "hall_usable",
    "evo_features",
    "mag_features",
    "hall_features",
    "anchor_features",
    "anchor_base",
    "EvoFeatureState",
    "MagFeatureState",
    "HallFeatureState",
    "AnchorFeatureState",
    "rotation_to_target",
    "target_to_rotation",
    "row_to_rotation",
    "rot6d",
    "rot6d_of_matrices",
]


@dataclass(frozen=True)
class Column:
    """One input column: its name, how it is normalised, and which flag column gates it.

    ``kind``: ``value`` (standardised by mean / std), ``logdt`` (shifted by the median, scale 1:
    ``log(dt / dt_median)``), ``flag`` (0 / 1, as is). ``gate`` names the flag column that says the
    value is real; ``None`` means always.
    """

    name: str
    kind: str
    gate: str | None = None


def _layout(*cols: Column) -> tuple[Column, ...]:
    names = [c.name for c in cols]
    for c in cols:
        if c.gate is not None and c.gate not in names:
            raise ValueError(f"column '{c.name}' gated by unknown column '{c.gate}'")
    return cols


EVO_LAYOUT: tuple[Column, ...] = _layout(
    *(Column(n, "value", "has_rel") for n in ("dtx", "dty", "dtz")),
    *(Column(n, "value", "has_rel") for n in ("drx", "dry", "drz")),
    Column("valid", "flag"),
    Column("has_rel", "flag"),
    Column("gap", "flag"),
    Column("has_prev", "flag"),
    Column("logdt_prev", "logdt", "has_prev"),
    Column("logdt_rel", "logdt", "has_rel"),
)

MAG_LAYOUT: tuple[Column, ...] = _layout(
    *(Column(n, "value", "valid") for n in ("px", "py", "pz", "mx", "my", "mz")),
    Column("valid", "flag"),
    Column("has_prev", "flag"),
    Column("logdt_prev", "logdt", "has_prev"),
)



def hall_layout(n_sensors: int) -> tuple[Column, ...]:
    """The magnetic layout of the raw-reading input (:class:`~deep.config.MagInput` ``HALL``):
    the ``n_sensors`` readings ``b00, b01, ...`` (T), each gated by its own usability flag
    ``ok00, ok01, ...``, then those flags, ``valid`` (at least one usable reading),
    ``has_prev`` and ``logdt_prev`` as in :data:`MAG_LAYOUT`."""
    if n_sensors < 1:
        raise ValueError(f"a Hall layout needs at least one sensor, got {n_sensors}")
    return _layout(
        *(Column(f"b{k:02d}", "value", f"ok{k:02d}") for k in range(n_sensors)),
        *(Column(f"ok{k:02d}", "flag") for k in range(n_sensors)),
        Column("valid", "flag"),
        Column("has_prev", "flag"),
        Column("logdt_prev", "logdt", "has_prev"),
    )


ANCHOR_LAYOUT: tuple[Column, ...] = _layout(
    *(Column(f"anchor_{n}", "value") for n in ("x", "y", "z")),
    *(Column(f"anchor_r{k}", "value") for k in range(6)),
    *(Column(f"comp_{n}", "value", "has_cum") for n in ("x", "y", "z")),
    *(Column(f"comp_r{k}", "value", "has_cum") for k in range(6)),
    Column("has_cum", "flag"),
    Column("log_since_anchor", "value"),  # log(1 + (t - t_anchor) / 1 s): how stale the anchor is
    *(Column(f"rel_{n}", "value", "has_cum") for n in ("x", "y", "z")),  # t_C0Ct, in C0
)
#: columns of ANCHOR_LAYOUT that residual mode's linear warm start reads (EVO displacement since
#: the anchor, in the anchor's own frame: scale and hand-eye errors are linear in it)
ANCHOR_REL_COLUMNS = (20, 21, 22)

_IDENTITY7 = np.array([0, 0, 0, 0, 0, 0, 1.0])


def _log(dt: np.ndarray | float) -> np.ndarray | float:
    return np.log(np.maximum(dt, 1e-9))


# ------------------------------------------------------------------------------------------------
# rotations: the 6-D representation and the regression targets
# ------------------------------------------------------------------------------------------------


def rot6d(rot: Rotation) -> np.ndarray:
    """First two columns of R, (N, 6) as ``[R[:,0], R[:,1]]`` (Zhou et al. 2019)."""
    return rot6d_of_matrices(rot.as_matrix().reshape(-1, 3, 3))


def rot6d_of_matrices(m: np.ndarray) -> np.ndarray:
    """:func:`rot6d` of rotation matrices (..., 3, 3) -> (..., 6), without building a
    ``Rotation`` (the single-frame streaming path)."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rotation_to_target(rot: Rotation, rep: RotationRep) -> np.ndarray:
    """Regression target of R_WB in the chosen representation, (N, rep.dim)."""
    if rep is RotationRep.EULER_VECTOR:
        return rot.as_rotvec().reshape(-1, 3)
    if rep is RotationRep.QUATERNION:
        return rot.as_quat(canonical=True).reshape(-1, 4)
    return rot6d(rot)


def target_to_rotation(raw: np.ndarray, rep: RotationRep) -> tuple[Rotation, np.ndarray]:
    """Decode network outputs into rotations; also a mask of rows that decoded cleanly.

    Rows that are not finite or degenerate (zero quaternion, parallel 6-D columns) decode as the
    identity and are flagged False.
    """
    raw = np.asarray(raw, dtype=np.float64).reshape(len(raw), rep.dim)
    ok = np.isfinite(raw).all(axis=1)
    raw = np.where(ok[:, None], raw, 0.0)
    if rep is RotationRep.EULER_VECTOR:
        return Rotation.from_rotvec(raw), ok
    if rep is RotationRep.QUATERNION:
        norm = np.linalg.norm(raw, axis=1)
        ok &= norm > 1e-6
        q = np.where(ok[:, None], raw, _IDENTITY7[3:])
        return Rotation.from_quat(q), ok
    a1, a2 = raw[:, :3], raw[:, 3:]
    n1 = np.sqrt((a1 * a1).sum(axis=1))
    b1 = a1 / np.maximum(n1, 1e-12)[:, None]
    a2p = a2 - (b1 * a2).sum(axis=1, keepdims=True) * b1
    n2 = np.sqrt((a2p * a2p).sum(axis=1))
    ok &= (n1 > 1e-6) & (n2 > 1e-6)
    b2 = a2p / np.maximum(n2, 1e-12)[:, None]
    m = np.empty((len(raw), 3, 3))
    m[:, :, 0], m[:, :, 1] = b1, b2
    # b3 = b1 x b2 (np.cross costs more than these three lines on one row)
    m[:, 0, 2] = b1[:, 1] * b2[:, 2] - b1[:, 2] * b2[:, 1]
    m[:, 1, 2] = b1[:, 2] * b2[:, 0] - b1[:, 0] * b2[:, 2]
    m[:, 2, 2] = b1[:, 0] * b2[:, 1] - b1[:, 1] * b2[:, 0]
    if not ok.all():
        m[~ok] = np.eye(3)
    return Rotation.from_matrix(m, assume_valid=True), ok  # orthonormal by construction


def row_to_rotation(raw: np.ndarray, rep: RotationRep) -> Rotation | None:
    """:func:`target_to_rotation` of one output row (the streaming path), None where the row
    does not decode. The same tests and the same construction, on Python floats: a single row
    pays more for array calls than for the arithmetic."""
    v = np.asarray(raw, dtype=np.float64).reshape(rep.dim).tolist()
    if not all(map(math.isfinite, v)):
        return None
    if rep is RotationRep.EULER_VECTOR:
        return Rotation.from_rotvec(v)
    if rep is RotationRep.QUATERNION:
        return Rotation.from_quat(v) if math.sqrt(sum(x * x for x in v)) > 1e-6 else None
    a1, a2 = v[:3], v[3:]
    n1 = math.sqrt(a1[0] * a1[0] + a1[1] * a1[1] + a1[2] * a1[2])
    b1 = [x / max(n1, 1e-12) for x in a1]
    d = b1[0] * a2[0] + b1[1] * a2[1] + b1[2] * a2[2]
    a2p = [x - d * y for x, y in zip(a2, b1, strict=True)]
    n2 = math.sqrt(a2p[0] * a2p[0] + a2p[1] * a2p[1] + a2p[2] * a2p[2])
    if not (n1 > 1e-6 and n2 > 1e-6):
        return None
    b2 = [x / max(n2, 1e-12) for x in a2p]
    b3 = [b1[1] * b2[2] - b1[2] * b2[1], b1[2] * b2[0] - b1[0] * b2[2],
          b1[0] * b2[1] - b1[1] * b2[0]]
    m = np.array([b1, b2, b3]).T  # columns b1, b2, b3
    return Rotation.from_matrix(m, assume_valid=True)


# ------------------------------------------------------------------------------------------------
# batch features over one sequence
# ------------------------------------------------------------------------------------------------


def _pose_rows(values: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, Rotation]:
    v = values[rows]
    return v[:, :3], Rotation.from_quat(v[:, 3:7])


def evo_features(t: np.ndarray, values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """EVO features of one sequence, (N, len(EVO_LAYOUT)) float64, all finite."""
    n = len(t)
    out = np.zeros((n, len(EVO_LAYOUT)))
    if n == 0:
        return out
    valid = np.asarray(valid, dtype=bool)
    idx = np.arange(n)
    last_upto = np.maximum.accumulate(np.where(valid, idx, -1))
    prev_valid = np.concatenate([[-1], last_upto[:-1]])
    has_rel = valid & (prev_valid >= 0)
    gap = has_rel & (prev_valid != idx - 1)
    rows = np.flatnonzero(has_rel)
    if len(rows):
        p_i, r_i = _pose_rows(values, rows)
        p_p, r_p = _pose_rows(values, prev_valid[rows])
        r_p_inv = r_p.inv()
        out[rows, 0:3] = r_p_inv.apply(p_i - p_p)  # R_p^T (t_i - t_p)
        out[rows, 3:6] = (r_p_inv * r_i).as_rotvec()  # Log(R_p^T R_i)
        out[rows, 11] = _log(t[rows] - t[prev_valid[rows]])
    out[:, 6] = valid
    out[:, 7] = has_rel
    out[:, 8] = gap
    out[1:, 9] = 1.0
    out[1:, 10] = _log(np.diff(t))
    return out


def mag_features(t: np.ndarray, values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Magnetic features of one sequence, (M, len(MAG_LAYOUT)) float64, all finite."""
    m = len(t)
    out = np.zeros((m, len(MAG_LAYOUT)))
    if m == 0:
        return out
    valid = np.asarray(valid, dtype=bool)
    out[:, 0:6] = np.where(valid[:, None], np.nan_to_num(values[:, :6]), 0.0)
    out[:, 6] = valid
    out[1:, 7] = 1.0
    out[1:, 8] = _log(np.diff(t))
    return out


def hall_usable(values: np.ndarray, valid: np.ndarray | bool, full_scale_T: float) -> np.ndarray:
    """Which raw readings of (M, K) samples (or one (K,) sample) the network may read: finite
    and of magnitude below ``full_scale_T`` (a saturated sensor reads its rail, a broken
    converter garbage). The stream's flag says every reading of a sample is finite
    (``fusionlab.sim.simulate``, ``fusionlab.io.recordings``): a sample flagged invalid that
    has a missing reading keeps its other readings; one flagged invalid although every reading
    is there is invalid for another reason, and none of its readings is used."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    with np.errstate(invalid="ignore"):
        ok = finite & (np.abs(v) < full_scale_T)
    keep = np.asarray(np.asarray(valid, dtype=bool) | ~finite.all(axis=-1))
    return ok & keep[..., None]


def hall_features(t: np.ndarray, values: np.ndarray, valid: np.ndarray,
                  full_scale_T: float) -> np.ndarray:
    """Raw-reading features of one sequence, (M, len(hall_layout(K))) float64, all finite:
    the usable readings (0 where masked), their flags, ``valid``, ``has_prev``, ``log dt``."""
    m = len(t)
    k = np.asarray(values).shape[1] if np.ndim(values) == 2 else 0
    out = np.zeros((m, 2 * k + 3))
    if m == 0:
        return out
    ok = hall_usable(values, valid, full_scale_T)
    out[:, :k] = np.where(ok, np.nan_to_num(np.asarray(values, dtype=np.float64)), 0.0)
    out[:, k:2 * k] = ok
    out[:, 2 * k] = ok.any(axis=1)
    out[1:, 2 * k + 1] = 1.0
    out[1:, 2 * k + 2] = _log(np.diff(t))
    return out


def anchor_features(t: np.ndarray, values: np.ndarray, valid: np.ndarray,
                    anchor: Pose) -> np.ndarray:
    """Anchor-mode features of one sequence, (N, len(ANCHOR_LAYOUT)) float64 (the anchor is
    the pose at the sequence's first frame ``t[0]``)."""
    n = len(values)
    out = np.zeros((n, len(ANCHOR_LAYOUT)))
    if n:
        out[:, 19] = np.log1p(np.asarray(t) - t[0])
    out[:, 0:3] = anchor.translation
    out[:, 3:9] = rot6d(anchor.rotation)
    valid = np.asarray(valid, dtype=bool)
    rows = np.flatnonzero(valid)
    if len(rows):
        p0, r0 = _pose_rows(values, rows[:1])
        p_i, r_i = _pose_rows(values, rows)
        r0_inv = r0.inv()
        t_rel = r0_inv.apply(p_i - p0)  # T_C0Ct = T_VC0^-1 T_VCt
        r_rel = r0_inv * r_i
        out[rows, 9:12] = anchor.rotation.apply(t_rel) + anchor.translation
        out[rows, 12:18] = rot6d(anchor.rotation * r_rel)
        out[rows, 18] = 1.0
        out[rows, 20:23] = t_rel
    return out


def anchor_base(values: np.ndarray, valid: np.ndarray, anchor: Pose,
                rep: RotationRep) -> np.ndarray:
    """Residual-mode base per frame, (N, 3 + rep.dim + 12): the anchor composed with EVO's
    motion since its first tracked frame, held through tracking losses (the anchor itself before
    the first tracked frame), rotation in the output representation; then the anchor's rotation
    matrix (row-major), the frame in which the translation correction is expressed, and the
    anchor's translation (with the matrix, what maps EVO's motion through learnt per-camera
    extrinsics: ``config.camera_extrinsics``)."""
    n = len(values)
    valid = np.asarray(valid, dtype=bool)
    pos = np.tile(np.asarray(anchor.translation, dtype=np.float64), (n, 1))
    rot = [anchor.rotation] * n
    rows = np.flatnonzero(valid)
    if len(rows):
        p0, r0 = _pose_rows(values, rows[:1])
        p_i, r_i = _pose_rows(values, rows)
        r0_inv = r0.inv()
        comp_p = anchor.rotation.apply(r0_inv.apply(p_i - p0)) + anchor.translation
        comp_r = anchor.rotation * (r0_inv * r_i)
        src = np.maximum.accumulate(np.where(valid, np.arange(n), -1))  # last tracked frame
        k = np.searchsorted(rows, src[src >= 0])
        pos[src >= 0] = comp_p[k]
        rot_all = Rotation.concatenate([anchor.rotation] * n).as_quat()
        rot_all[src >= 0] = comp_r[k].as_quat()
        rot = Rotation.from_quat(rot_all)
    else:
        rot = Rotation.concatenate(rot)
    r_anchor = np.tile(anchor.rotation.as_matrix().reshape(1, 9), (n, 1))
    p_anchor = np.tile(np.asarray(anchor.translation, dtype=np.float64).reshape(1, 3), (n, 1))
    return np.concatenate([pos, rotation_to_target(rot, rep), r_anchor, p_anchor], axis=1)


# ------------------------------------------------------------------------------------------------
# incremental features (streaming): the same rows, one sample at a time
# ------------------------------------------------------------------------------------------------


def _unit_quat(q: np.ndarray) -> tuple[float, float, float, float]:
    """A quaternion (x, y, z, w) normalised, as Python floats (``Rotation.from_quat`` does the
    same normalisation; on one frame, float arithmetic costs less than a ``Rotation``)."""
    x, y, z, w = (float(v) for v in q[:4])
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def _quat_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    """The rotation matrix (3, 3) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _relative_rotvec(p: tuple[float, float, float, float],
                     q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """``Log(R_p^T R_q)`` of unit quaternions p, q (x, y, z, w): the Euler vector of
    ``conj(p) q``, with ``Rotation.as_rotvec``'s formula (canonical sign, ``2 atan2(|v|, w)``
    and its Taylor series below 1e-3 rad), so that it agrees with the batch path to rounding."""
    px, py, pz, pw = -p[0], -p[1], -p[2], p[3]
    qx, qy, qz, qw = q
    w = pw * qw - (px * qx + py * qy + pz * qz)
    x = pw * qx + qw * px + (py * qz - pz * qy)
    y = pw * qy + qw * py + (pz * qx - px * qz)
    z = pw * qz + qw * pz + (px * qy - py * qx)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    return scale * x, scale * y, scale * z


class EvoFeatureState:
    """Computes :func:`evo_features` rows one frame at a time (quaternion arithmetic on floats:
    a frame pays more for a ``Rotation``'s construction than for the arithmetic)."""

    def __init__(self) -> None:
        self._t_prev: float | None = None
        #: t, position, unit quaternion and rotation matrix of the last tracked frame
        self._last: tuple[float, np.ndarray, tuple[float, float, float, float],
                          np.ndarray] | None = None
        self._last_index = -1
        self._index = -1

    def step(self, t: float, values: np.ndarray, valid: bool) -> np.ndarray:
        self._index += 1
        row = np.zeros(len(EVO_LAYOUT))
        if valid:
            p_i = np.asarray(values[:3], dtype=np.float64)
            q_i = _unit_quat(values[3:7])
            if self._last is not None:
                t_p, p_p, q_p, m_p = self._last
                row[0:3] = (p_i - p_p) @ m_p  # R_p^T (t_i - t_p)
                row[3:6] = _relative_rotvec(q_p, q_i)
                row[7] = 1.0
                row[8] = float(self._last_index != self._index - 1)
                row[11] = math.log(max(t - t_p, 1e-9))
            row[6] = 1.0
            self._last = (t, p_i, q_i, _quat_matrix(q_i))
            self._last_index = self._index
        if self._t_prev is not None:
            row[9] = 1.0
            row[10] = math.log(max(t - self._t_prev, 1e-9))
        self._t_prev = t
        return row


class MagFeatureState:
    """Computes :func:`mag_features` rows one sample at a time."""

    def __init__(self) -> None:
        self._t_prev: float | None = None

    def step(self, t: float, values: np.ndarray, valid: bool) -> np.ndarray:
        row = np.zeros(len(MAG_LAYOUT))
        if valid:
            v = np.asarray(values[:6], dtype=np.float64)
            # nan_to_num, which costs more than the check, only where a value needs it
            row[0:6] = v if all(map(math.isfinite, v.tolist())) else np.nan_to_num(v)
            row[6] = 1.0
        if self._t_prev is not None:
            row[7] = 1.0
            row[8] = _log(t - self._t_prev)
        self._t_prev = t
        return row


class HallFeatureState:
    """Computes :func:`hall_features` rows one sample at a time. A sample of the wrong length
    (which the batch path never sees: a stream's values have one width) is a sample without
    usable readings."""

    def __init__(self, n_sensors: int, full_scale_T: float) -> None:
        self._k = int(n_sensors)
        self._full_scale = float(full_scale_T)
        self._t_prev: float | None = None

    def step(self, t: float, values: np.ndarray, valid: bool) -> np.ndarray:
        k = self._k
        row = np.zeros(2 * k + 3)
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape == (k,):
            ok = hall_usable(v, bool(valid), self._full_scale)
            row[:k] = np.where(ok, np.nan_to_num(v), 0.0)
            row[k:2 * k] = ok
            row[2 * k] = float(ok.any())
        if self._t_prev is not None:
            row[2 * k + 1] = 1.0
            row[2 * k + 2] = _log(t - self._t_prev)
        self._t_prev = t
        return row


class AnchorFeatureState:
    """Computes :func:`anchor_features` (and :func:`anchor_base`) rows one frame at a time."""

    def __init__(self, anchor: Pose, rep: RotationRep | None = None,
                 extrinsics: tuple[np.ndarray, np.ndarray, float] | None = None) -> None:
        """``extrinsics``: ``(R_BC, t_BC, s)`` of a network with learnt per-camera extrinsics;
        :attr:`base` is then already mapped through them (what
        :meth:`deep.model.EndoVMFuseNetModel.calibrate_base` does to the batch base), in
        float64 numpy, which on one frame costs a fraction of the tensor ops."""
        self._anchor = anchor
        self._rep = rep
        if extrinsics is not None and rep is not RotationRep.SIX_D:
            raise ValueError("learnt extrinsics need the 6-D base")
        self._ext = None if extrinsics is None else (
            np.asarray(extrinsics[0], np.float64).reshape(3, 3),
            np.asarray(extrinsics[1], np.float64).reshape(3), float(extrinsics[2]))
        self._row0 = np.zeros(len(ANCHOR_LAYOUT))
        self._row0[0:3] = anchor.translation
        self._row0[3:9] = rot6d(anchor.rotation)[0]
        # per frame this runs on 3 x 3 matrices in numpy (scipy's per-call overhead is what a
        # single frame pays for); the batch path composes the same rotations with scipy
        self._a_m = anchor.rotation.as_matrix().reshape(3, 3)
        self._a_t = np.asarray(anchor.translation, dtype=np.float64).reshape(3)
        self._ref: tuple[np.ndarray, np.ndarray] | None = None  # p0, R0^T
        self._t0: float | None = None
        # the base row's constant tail: the anchor's rotation matrix and translation
        self._anchor_tail = np.concatenate([self._a_m.reshape(9), self._a_t])
        self._base = None if rep is None else self._base_row(self._a_t, self._a_m)

    def _base_row(self, p: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        assert self._rep is not None
        if self._rep is RotationRep.SIX_D:
            rot = rot6d_of_matrices(r_m)
        else:
            rot = rotation_to_target(Rotation.from_matrix(r_m), self._rep)[0]
        return np.concatenate([p, rot, self._anchor_tail])

    def step(self, t: float, values: np.ndarray, valid: bool) -> np.ndarray:
        """The anchor-feature row of this frame (and, with ``rep``, updates :attr:`base`)."""
        row = self._row0.copy()
        if self._t0 is None:
            self._t0 = t
        row[19] = np.log1p(t - self._t0)
        if valid:
            p_i = np.asarray(values[:3], dtype=np.float64)
            r_i = _quat_matrix(_unit_quat(values[3:7]))
            if self._ref is None:
                self._ref = (p_i, r_i.T)
            p0, r0_inv = self._ref
            t_rel = r0_inv @ (p_i - p0)
            r_rel = r0_inv @ r_i  # T_C0Ct's rotation
            comp_p = self._a_m @ t_rel + self._a_t
            comp_r = self._a_m @ r_rel
            row[9:12] = comp_p
            row[12:18] = rot6d_of_matrices(comp_r)
            row[18] = 1.0
            row[20:23] = t_rel
            if self._rep is not None:
                if self._ext is not None:  # T_W B0 T_BC T_C0Ct(t / s) T_CB
                    r_bc, t_bc, scale = self._ext
                    r_b = r_bc @ r_rel @ r_bc.T
                    t_b = r_bc @ t_rel / scale + t_bc - r_b @ t_bc
                    comp_p, comp_r = self._a_m @ t_b + self._a_t, self._a_m @ r_b
                self._base = self._base_row(comp_p, comp_r)
        return row

    @property
    def base(self) -> np.ndarray | None:
        """The residual-mode base row of the last frame stepped."""
        return self._base
