"""The data model: :class:`Stream`, :class:`Trajectory`, :class:`Recording`, :class:`Dataset`.

Every object is immutable (frozen dataclasses holding read-only arrays) and validated at
construction: an object that exists is valid. Validation errors are :class:`ValidationError` and
name the recording, stream and first bad index. Slicing and transforming return new objects.

Conventions (docs/conventions.md): SI units; quaternions scalar-last ``[x, y, z, w]``; timestamps
in seconds on the stream's own clock (camera clock for ``evo`` and ``gt``, the magnetic system's
clock for ``mag`` and ``hall``).

Arrays are read-only views. scipy 1.17's ``Rotation.apply`` and ``Rotation.from_rotvec`` refuse
read-only buffers ("buffer source array is read-only"): pass ``np.array(x)`` (a copy) to them, or
use :class:`fusionlab.geometry.Pose`, which does.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ConfigError, ValidationError
from .geometry import Pose

__all__ = [
    "Stream",
    "Trajectory",
    "RecordingMeta",
    "Truth",
    "Recording",
    "SplitPart",
    "Split",
    "Dataset",
    "RecordingSource",
    "OPTIONAL_RAW_STREAMS",
    "EVO_COLUMNS",
    "MAG_COLUMNS",
    "MAG_QUALITY_COLUMNS",
    "StreamSpec",
    "STREAM_SPECS",
    "STREAM_DOFS",
    "MAX_CLOCK_DRIFT",
    "check_stream_contract",
    "EVO_MAP_ORIGIN_TOL",
    "is_evo_map_origin",
    "evo_map_starts",
    "chain_evo_maps",
    "EvoMapChain",
]

#: Columns of the ``evo`` stream: pose of C in V (translation in m, quaternion xyzw).
EVO_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
#: A pose of the ``evo`` stream within this of the identity (translation in m, quaternion
#: components) is a map's origin (docs/conventions.md, "EVO maps").
EVO_MAP_ORIGIN_TOL = 1e-12


def is_evo_map_origin(values: np.ndarray) -> np.ndarray | bool:
    """Whether EVO poses (7 values, or (N, 7)) are the identity: the origin of a map."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = ((np.abs(v[..., :6]) <= EVO_MAP_ORIGIN_TOL).all(axis=-1)
              & (np.abs(np.abs(v[..., 6]) - 1.0) <= EVO_MAP_ORIGIN_TOL))
    return bool(ok) if ok.ndim == 0 else ok


def evo_map_starts(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N,) the frames where EVO starts a new map: tracked, after an untracked frame, at the
    identity pose (docs/conventions.md, "EVO maps"). The first frame starts the first map but
    is not counted: nothing before it to break from."""
    valid = np.asarray(valid, dtype=bool)
    out = np.zeros(valid.size, dtype=bool)
    if valid.size > 1:
        out[1:] = valid[1:] & ~valid[:-1] & is_evo_map_origin(np.asarray(values)[1:])
    return out


def chain_evo_maps(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """EVO poses (N, 7) with every new map expressed in the first map's frame, each new map
    placed where the last tracked frame before it left the camera (the motion over the loss is
    unknown, so it is taken as none): ``T_V0C(i) = T_V0C(p) T_VkC(i)`` for frame ``i`` of the
    map ``k`` that starts after frame ``p``. Without new maps the same array is returned."""
    values = np.asarray(values)
    starts = np.flatnonzero(evo_map_starts(values, valid))
    if not len(starts):
        return values
    valid = np.asarray(valid, dtype=bool)
    out = np.array(values, dtype=np.float64)
    ends = np.r_[starts[1:], len(out)]
    for s, e in zip(starts, ends, strict=True):
        p = int(np.flatnonzero(valid[:s])[-1]) if valid[:s].any() else None
        if p is None:
            continue
        rows = np.flatnonzero(valid[s:e]) + s
        R0, t0 = Rotation.from_quat(out[p, 3:7]), out[p, :3].copy()
        out[rows, :3] = R0.apply(out[rows, :3]) + t0
        out[rows, 3:7] = (R0 * Rotation.from_quat(out[rows, 3:7])).as_quat()
    return out


class EvoMapChain:
    """:func:`chain_evo_maps` one frame at a time (streaming): feed every EVO frame in order."""

    def __init__(self) -> None:
        self._last: tuple[np.ndarray, Rotation] | None = None  #: last tracked pose, chained
        self._offset: tuple[np.ndarray, Rotation] | None = None  #: the current map's placement
        self._lost = False

    def step(self, values: np.ndarray, valid: bool) -> np.ndarray:
        """The frame's 7 values, chained (untracked frames are returned as they are)."""
        if not valid:
            self._lost = self._lost or self._last is not None
            return values
        v = np.array(values, dtype=np.float64)  # a copy: scipy refuses read-only buffers
        if self._lost and self._last is not None and is_evo_map_origin(v):
            self._offset = self._last
        self._lost = False
        if self._offset is not None:
            t0, R0 = self._offset
            r = Rotation.from_quat(v[3:7])
            v = np.r_[R0.apply(v[:3]) + t0, (R0 * r).as_quat()]
        self._last = (np.array(v[:3]), Rotation.from_quat(v[3:7]))
        return v


#: Columns of the ``mag`` stream: magnet position in S (m) and unit magnet axis in S.
MAG_COLUMNS = ("px", "py", "pz", "mx", "my", "mz")
#: Columns of the ``mag_quality`` stream: the solver's residual rms (T) and LM iterations.
MAG_QUALITY_COLUMNS = ("residual_rms_T", "iterations")

_UNIT_TOL = 1e-6

#: The degrees of freedom a stream may observe: 0 (raw readings, diagnostics), 5 (magnetic
#: localization: position and axis), 6 (a full pose).
STREAM_DOFS = (0, 5, 6)
#: Largest |clock drift| of a :class:`Truth` (1 %: the simulator's own bound; real crystals
#: drift by ppm).
MAX_CLOCK_DRIFT = 1e-2


@dataclass(frozen=True)
class StreamSpec:
    """What a documented stream is (docs/conventions.md, "Streams of a recording")."""

    columns: tuple[str, ...]  #: exact column names (``hall``: none, one raw reading per sensor)
    dof: int


#: The documented streams: a :class:`Stream` of one of these names must have exactly these
#: columns; a stream read from (or written to) a dataset file also exactly this ``dof``.
STREAM_SPECS: Mapping[str, StreamSpec] = MappingProxyType({
    "evo": StreamSpec(EVO_COLUMNS, 6),
    "mag": StreamSpec(MAG_COLUMNS, 5),
    "mag_quality": StreamSpec(MAG_QUALITY_COLUMNS, 0),
    "hall": StreamSpec((), 0),
})


def _show(value: Any) -> str:
    """A value as a message shows it: numpy scalars as plain Python numbers, at most 60 chars."""
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, np.ndarray):
        value = value.tolist()
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_real(x: Any) -> bool:
    """A real number (Python or numpy), not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _is_int(x: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool | np.bool_)


def _frozen_array(a: Any, dtype=np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype)  # always a copy: callers cannot mutate our data afterwards
    arr.setflags(write=False)
    return arr


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_time(t: np.ndarray, *, recording: str | None, stream: str | None) -> None:
    if t.ndim != 1:
        raise ValidationError(f"timestamps must be 1-D, got shape {t.shape}",
                              recording=recording, stream=stream)
    bad = ~np.isfinite(t)
    if bad.any():
        raise ValidationError("timestamp is not finite", recording=recording, stream=stream,
                              index=_first(bad))
    if len(t) > 1:
        d = np.diff(t)
        if (d <= 0).any():
            i = _first(d <= 0) + 1
            what = "duplicate timestamp" if d[i - 1] == 0 else "timestamps not increasing"
            raise ValidationError(f"{what} ({float(t[i - 1])!r} then {float(t[i])!r})",
                                  recording=recording, stream=stream, index=i)


@dataclass(frozen=True, eq=False)
class Stream:
    """One sensor's samples on its own clock.

    ``t`` (N,) strictly increasing seconds; ``values`` (N, D); ``valid`` (N,) bool. Invalid samples
    may hold NaN; valid ones never do. ``dof`` is the degrees of freedom the stream observes
    (6 for EVO, 5 for magnetic localization, 0 for raw readings; one of :data:`STREAM_DOFS`).
    ``rate_hz`` is finite and >= 0 (0: not stated; a stream in a dataset file states it, see
    :func:`check_stream_contract`). The documented streams (:data:`STREAM_SPECS`: ``evo``,
    ``mag``, ``mag_quality``, ``hall``) must carry exactly their documented ``columns``, so the
    unit checks of quaternion and axis columns always run on them.
    """

    name: str
    t: np.ndarray
    values: np.ndarray
    valid: np.ndarray
    frame: str = ""
    units: str = ""
    rate_hz: float = 0.0
    dof: int = 0
    columns: tuple[str, ...] = ()
    recording: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        rec, name = self.recording, self.name
        self._check_scalars()
        t = _frozen_array(self.t)
        values = _frozen_array(self.values)
        if values.ndim == 1:
            values = _frozen_array(values[:, None])
        valid = _frozen_array(self.valid, dtype=bool)
        _check_time(t, recording=rec, stream=name)
        if values.ndim != 2 or values.shape[0] != t.shape[0]:
            raise ValidationError(
                f"values must have shape (N, D) with N = {len(t)} timestamps, got {values.shape}",
                recording=rec, stream=name)
        if valid.shape != t.shape:
            raise ValidationError(f"valid mask must have shape {t.shape}, got {valid.shape}",
                                  recording=rec, stream=name)
        if self.columns and len(self.columns) != values.shape[1]:
            raise ValidationError(
                f"{len(self.columns)} column names for {values.shape[1]} value columns",
                recording=rec, stream=name)
        bad = valid & ~np.isfinite(values).all(axis=1)
        if bad.any():
            raise ValidationError("valid sample holds a non-finite value",
                                  recording=rec, stream=name, index=_first(bad))
        self._check_units_vectors(values, valid)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "columns", tuple(self.columns))
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "dof", int(self.dof))

    def _check_scalars(self) -> None:
        """rate_hz, dof and columns: types, ranges, and the documented columns of known streams."""
        loc = {"recording": self.recording, "stream": self.name}
        rate = self.rate_hz
        if not (_is_real(rate) and math.isfinite(rate) and rate >= 0):
            raise ValidationError(f"rate_hz must be a finite number >= 0 (0: not stated), got "
                                  f"{_show(rate)}", **loc)
        if not (_is_int(self.dof) and int(self.dof) in STREAM_DOFS):
            raise ValidationError(f"dof must be one of {', '.join(map(str, STREAM_DOFS))} (raw "
                                  f"readings, magnetic localization, pose), got {_show(self.dof)}",
                                  **loc)
        cols = self.columns
        if isinstance(cols, str) or not all(isinstance(c, str) for c in cols):
            raise ValidationError(f"columns must be a sequence of names, got {_show(cols)}", **loc)
        spec = STREAM_SPECS.get(self.name)
        if spec is not None and tuple(cols) != spec.columns:
            raise ValidationError(f"columns must be {list(spec.columns)} (the documented "
                                  f"'{self.name}' stream), got {list(cols)}", **loc)

    def _check_units_vectors(self, values: np.ndarray, valid: np.ndarray) -> None:
        """Quaternion and axis columns of valid samples must have unit norm."""
        cols = self.columns
        for group in (("qx", "qy", "qz", "qw"), ("mx", "my", "mz")):
            if all(c in cols for c in group):
                idx = [cols.index(c) for c in group]
                norm = np.linalg.norm(values[:, idx], axis=1)
                bad = valid & (np.abs(norm - 1.0) > _UNIT_TOL)
                if bad.any():
                    i = _first(bad)
                    raise ValidationError(
                        f"{'quaternion' if len(group) == 4 else 'axis'} is not unit "
                        f"(norm {norm[i]:.6g})",
                        recording=self.recording, stream=self.name, index=i)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.columns.index(name)]

    def with_(self, **changes: Any) -> Stream:
        """A copy with fields replaced (validated again)."""
        return replace(self, **changes)

    def select(self, mask_or_index: np.ndarray) -> Stream:
        return replace(self, t=self.t[mask_or_index], values=self.values[mask_or_index],
                       valid=self.valid[mask_or_index])

    def slice_time(self, t_start: float, t_end: float) -> Stream:
        """Samples with ``t_start <= t < t_end`` (on this stream's own clock)."""
        i0, i1 = np.searchsorted(self.t, [t_start, t_end], side="left")
        return self.select(slice(int(i0), int(i1)))

    def slice_index(self, i0: int, i1: int) -> Stream:
        return self.select(slice(i0, i1))

    def poses(self) -> Pose:
        """For pose streams (EVO): the samples as a batch of poses (invalid rows as identity)."""
        if tuple(self.columns[:7]) != EVO_COLUMNS:
            raise ValidationError("stream has no pose columns", recording=self.recording,
                                  stream=self.name)
        v = np.where(self.valid[:, None], self.values[:, :7], [0, 0, 0, 0, 0, 0, 1.0])
        return Pose(v[:, :3], Rotation.from_quat(v[:, 3:7]))


def check_stream_contract(stream: Stream) -> None:
    """What a stream stored in a dataset file must be beyond any :class:`Stream`.

    Its rate is stated (``rate_hz > 0``), and a documented stream (:data:`STREAM_SPECS`) has
    exactly its documented ``dof``. The reader and the writer of :mod:`fusionlab.io.hdf5` call
    it on every stream; :class:`ValidationError` names the recording and stream.
    """
    loc = {"recording": stream.recording, "stream": stream.name}
    if not stream.rate_hz > 0:
        raise ValidationError(f"rate_hz must be > 0, got {_show(stream.rate_hz)}", **loc)
    spec = STREAM_SPECS.get(stream.name)
    if spec is not None and stream.dof != spec.dof:
        raise ValidationError(f"dof must be {spec.dof} for the '{stream.name}' stream, got "
                              f"{stream.dof}", **loc)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses of one frame in another (ground truth: B in W) at timestamps on the camera clock."""

    t: np.ndarray
    positions_m: np.ndarray
    quats_xyzw: np.ndarray
    covariances: np.ndarray | None = None
    name: str = "trajectory"
    recording: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        rec, name = self.recording, self.name
        t = _frozen_array(self.t)
        p = _frozen_array(self.positions_m)
        q = _frozen_array(self.quats_xyzw)
        _check_time(t, recording=rec, stream=name)
        if p.shape != (len(t), 3):
            raise ValidationError(f"positions must have shape ({len(t)}, 3), got {p.shape}",
                                  recording=rec, stream=name)
        if q.shape != (len(t), 4):
            raise ValidationError(f"quaternions must have shape ({len(t)}, 4), got {q.shape}",
                                  recording=rec, stream=name)
        for arr, what in ((p, "position"), (q, "quaternion")):
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                raise ValidationError(f"{what} is not finite", recording=rec, stream=name,
                                      index=_first(bad))
        norm = np.linalg.norm(q, axis=1)
        bad = np.abs(norm - 1.0) > _UNIT_TOL
        if bad.any():
            i = _first(bad)
            raise ValidationError(f"quaternion is not unit (norm {norm[i]:.6g})",
                                  recording=rec, stream=name, index=i)
        if self.covariances is not None:
            c = _frozen_array(self.covariances)
            if c.shape != (len(t), 6, 6):
                raise ValidationError(f"covariances must have shape ({len(t)}, 6, 6)",
                                      recording=rec, stream=name)
            object.__setattr__(self, "covariances", c)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "positions_m", p)
        object.__setattr__(self, "quats_xyzw", q)

    @classmethod
    def from_poses(cls, t: np.ndarray, poses: Pose, **kw: Any) -> Trajectory:
        return cls(t, poses.translation, poses.rotation.as_quat(canonical=False), **kw)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def rotations(self) -> Rotation:
        return Rotation.from_quat(self.quats_xyzw)

    @property
    def poses(self) -> Pose:
        return Pose(self.positions_m, self.rotations)

    def select(self, index: Any) -> Trajectory:
        cov = None if self.covariances is None else self.covariances[index]
        return replace(self, t=self.t[index], positions_m=self.positions_m[index],
                       quats_xyzw=self.quats_xyzw[index], covariances=cov)

    def slice_time(self, t_start: float, t_end: float) -> Trajectory:
        i0, i1 = np.searchsorted(self.t, [t_start, t_end], side="left")
        return self.select(slice(int(i0), int(i1)))

    def slice_index(self, i0: int, i1: int) -> Trajectory:
        return self.select(slice(i0, i1))

    def transformed(self, T_left: Pose | None = None, T_right: Pose | None = None) -> Trajectory:
        """``T_left @ T_i @ T_right`` for every pose (e.g. change of world or body frame)."""
        poses = self.poses
        if T_left is not None:
            poses = _broadcast(T_left, len(self)) @ poses
        if T_right is not None:
            poses = poses @ _broadcast(T_right, len(self))
        return replace(self, positions_m=poses.translation,
                       quats_xyzw=poses.rotation.as_quat(canonical=False), covariances=None)

    def path_length_m(self) -> np.ndarray:
        """Cumulative path length (m) from the first pose, (N,)."""
        steps = np.linalg.norm(np.diff(self.positions_m, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])


def _broadcast(T: Pose, n: int) -> Pose:
    if not T.single:
        return T
    return Pose(np.tile(T.translation, (n, 1)), Rotation.concatenate([T.rotation] * n))


@dataclass(frozen=True)
class RecordingMeta:
    """What a recording is: which stomach, which camera, which trajectory class, which seed.

    Validated: ``stomach`` an integer >= 0 (1-based; 0: unknown), ``camera``,
    ``trajectory_kind`` and ``source`` strings, ``camera_rate_hz`` a finite number >= 0 (0: not
    stated), ``seed`` None or an integer >= 0. Anything else is a :class:`ValidationError`.
    """

    stomach: int = 0
    camera: str = ""
    trajectory_kind: str = ""
    camera_rate_hz: float = 0.0
    seed: int | None = None
    source: str = "sim"

    def __post_init__(self) -> None:
        def bad(what: str, value: Any) -> ValidationError:
            return ValidationError(f"meta: {what}, got {_show(value)}")

        if not (_is_int(self.stomach) and self.stomach >= 0):
            raise bad("stomach must be an integer >= 0", self.stomach)
        for key in ("camera", "trajectory_kind", "source"):
            if not isinstance(getattr(self, key), str):
                raise bad(f"{key} must be a string", getattr(self, key))
        rate = self.camera_rate_hz
        if not (_is_real(rate) and math.isfinite(rate) and rate >= 0):
            raise bad("camera_rate_hz must be a finite number >= 0", rate)
        if self.seed is not None and not (_is_int(self.seed) and self.seed >= 0):
            raise bad("seed must be null or an integer >= 0", self.seed)
        # plain Python types, so numpy scalars cannot break JSON or the fingerprint
        object.__setattr__(self, "stomach", int(self.stomach))
        object.__setattr__(self, "camera", str(self.camera))
        object.__setattr__(self, "trajectory_kind", str(self.trajectory_kind))
        object.__setattr__(self, "camera_rate_hz", float(self.camera_rate_hz))
        object.__setattr__(self, "seed", None if self.seed is None else int(self.seed))
        object.__setattr__(self, "source", str(self.source))

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RecordingMeta:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True, eq=False)
class Truth:
    """The simulator's true calibration of one recording: for tests and diagnostics only.

    Methods never see it (the harness strips it). Translations in m, quaternions xyzw.

    Validated as physically consistent (:class:`ValidationError` otherwise): the three poses
    single and finite, ``p_BM_m`` a finite 3-vector, ``m_B`` a unit 3-vector, ``evo_scale`` and
    ``magnet_moment_Am2`` finite and > 0, ``clock_offset_s`` finite, ``|clock_drift| <``
    :data:`MAX_CLOCK_DRIFT`. :meth:`from_dict` also requires unit quaternions (it does not
    normalise them) and plain numbers.
    """

    T_BC: Pose  #: camera in body (hand-eye)
    T_WS: Pose  #: sensor array in world
    T_WV: Pose  #: EVO origin V in world (the camera pose at the first EVO frame)
    p_BM_m: np.ndarray  #: magnet centre in B
    m_B: np.ndarray  #: unit magnet axis in B
    evo_scale: float  #: EVO translation scale error (EVO = scale * true)
    clock_offset_s: float  #: t_mag = offset + (1 + drift) * t_cam
    clock_drift: float
    magnet_moment_Am2: float
    #: the magnet's geometric axis in B, where its magnetization ``m_B`` deviates from it (the
    #: ``realistic`` preset); None: the same as ``m_B``
    magnet_geometric_axis_B: np.ndarray | None = None

    def __post_init__(self) -> None:
        def bad(what: str) -> ValidationError:
            return ValidationError(f"truth: {what}")

        for key in ("T_BC", "T_WS", "T_WV"):
            pose = getattr(self, key)
            if not isinstance(pose, Pose) or not pose.single:
                raise bad(f"{key} must be a single pose")
            if not (np.isfinite(pose.translation).all()
                    and np.isfinite(pose.rotation.as_quat()).all()):
                raise bad(f"{key} is not finite")
        try:
            p_BM = _frozen_array(self.p_BM_m)
            m_B = _frozen_array(self.m_B)
        except (TypeError, ValueError):
            raise bad(f"p_BM_m and m_B must be 3-vectors of numbers, got {_show(self.p_BM_m)} "
                      f"and {_show(self.m_B)}") from None
        if p_BM.shape != (3,) or not np.isfinite(p_BM).all():
            raise bad(f"p_BM_m must be a finite 3-vector, got {_show(p_BM)}")
        if m_B.shape != (3,) or not np.isfinite(m_B).all():
            raise bad(f"m_B must be a finite 3-vector, got {_show(m_B)}")
        norm = float(np.linalg.norm(m_B))
        if abs(norm - 1.0) > _UNIT_TOL:
            raise bad(f"magnet axis m_B is not unit (norm {norm:.6g})")
        for key, positive in (("evo_scale", True), ("magnet_moment_Am2", True),
                              ("clock_offset_s", False), ("clock_drift", False)):
            x = getattr(self, key)
            if not (_is_real(x) and math.isfinite(x)):
                raise bad(f"{key} must be a finite number, got {_show(x)}")
            if positive and not x > 0:
                raise bad(f"{key} must be > 0, got {_show(x)}")
        if not abs(self.clock_drift) < MAX_CLOCK_DRIFT:
            raise bad(f"|clock_drift| must be < {MAX_CLOCK_DRIFT:g}, got {_show(self.clock_drift)}")
        object.__setattr__(self, "p_BM_m", p_BM)
        object.__setattr__(self, "m_B", m_B)
        if self.magnet_geometric_axis_B is not None:
            try:
                g = _frozen_array(self.magnet_geometric_axis_B)
            except (TypeError, ValueError):
                raise bad("magnet_geometric_axis_B must be a 3-vector of numbers") from None
            if g.shape != (3,) or not np.isfinite(g).all() or abs(
                    float(np.linalg.norm(g)) - 1.0) > _UNIT_TOL:
                raise bad(f"magnet_geometric_axis_B must be a unit 3-vector, got {_show(g)}")
            object.__setattr__(self, "magnet_geometric_axis_B", g)

    @property
    def geometric_axis_B(self) -> np.ndarray:
        """The magnet's geometric axis in B (``m_B`` unless the two differ)."""
        return self.m_B if self.magnet_geometric_axis_B is None else self.magnet_geometric_axis_B

    def mag_to_cam(self, t_mag: np.ndarray) -> np.ndarray:
        """The true camera-clock time of magnetic timestamps: t_cam = (t_mag - t0) / (1 + d)."""
        return (np.asarray(t_mag) - self.clock_offset_s) / (1.0 + self.clock_drift)

    def to_dict(self) -> dict[str, Any]:
        def pose(p: Pose) -> dict[str, list[float]]:
            return {"t": p.translation.tolist(), "q_xyzw": p.quat_xyzw().tolist()}

        out = {
            "T_BC": pose(self.T_BC), "T_WS": pose(self.T_WS), "T_WV": pose(self.T_WV),
            "p_BM_m": self.p_BM_m.tolist(), "m_B": self.m_B.tolist(),
            "evo_scale": self.evo_scale, "clock_offset_s": self.clock_offset_s,
            "clock_drift": self.clock_drift, "magnet_moment_Am2": self.magnet_moment_Am2,
        }
        if self.magnet_geometric_axis_B is not None:  # optional: absent in the benchmark
            out["magnet_geometric_axis_B"] = self.magnet_geometric_axis_B.tolist()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Truth:
        """The inverse of :meth:`to_dict`; every entry must be there (but the optional
        ``magnet_geometric_axis_B``), numbers plain numbers."""
        def get(x: Any, key: str, where: str = "") -> Any:
            if not isinstance(x, Mapping) or key not in x:
                raise ValidationError(f"truth: no '{where}{key}'")
            return x[key]

        def vector(x: Any, n: int, what: str) -> np.ndarray:
            ok = isinstance(x, list | tuple | np.ndarray) and len(x) == n and all(
                _is_real(v) for v in x)
            if not ok:
                raise ValidationError(f"truth: {what} must be a list of {n} numbers, got "
                                      f"{_show(x)}")
            return np.array(x, dtype=np.float64)

        def number(key: str) -> float:
            x = get(d, key)
            if not _is_real(x):
                raise ValidationError(f"truth: {key} must be a number, got {_show(x)}")
            return float(x)

        def pose(key: str) -> Pose:
            x = get(d, key)
            t = vector(get(x, "t", f"{key}."), 3, f"{key}.t")
            q = vector(get(x, "q_xyzw", f"{key}."), 4, f"{key}.q_xyzw")
            if not (np.isfinite(t).all() and np.isfinite(q).all()):
                raise ValidationError(f"truth: {key} is not finite")
            norm = float(np.linalg.norm(q))
            if abs(norm - 1.0) > _UNIT_TOL:
                raise ValidationError(f"truth: {key} rotation is not a unit quaternion "
                                      f"(norm {norm:.6g})")
            return Pose.from_quat(t, q)

        return cls(
            T_BC=pose("T_BC"), T_WS=pose("T_WS"), T_WV=pose("T_WV"),
            p_BM_m=vector(get(d, "p_BM_m"), 3, "p_BM_m"), m_B=vector(get(d, "m_B"), 3, "m_B"),
            evo_scale=number("evo_scale"), clock_offset_s=number("clock_offset_s"),
            clock_drift=number("clock_drift"), magnet_moment_Am2=number("magnet_moment_Am2"),
            magnet_geometric_axis_B=(None if d.get("magnet_geometric_axis_B") is None else vector(
                d["magnet_geometric_axis_B"], 3, "magnet_geometric_axis_B")),
        )


#: Streams every recording must have.
REQUIRED_STREAMS = ("evo", "mag")
#: The optional streams no fuser of the loose coupling reads: the raw Hall readings (64 per
#: magnetic sample, about 80 % of a recording's bytes). A reader that does not need them skips
#: them (:meth:`Dataset.recording`).
OPTIONAL_RAW_STREAMS = ("hall",)


@dataclass(frozen=True, eq=False)
class Recording:
    """One run of the capsule: sensor streams, optional ground truth, metadata, optional truth."""

    name: str
    streams: Mapping[str, Stream]
    gt: Trajectory | None = None
    meta: RecordingMeta = field(default_factory=RecordingMeta)
    truth: Truth | None = None

    def __post_init__(self) -> None:
        for s in REQUIRED_STREAMS:
            if s not in self.streams:
                raise ValidationError("required stream is missing", recording=self.name,
                                      stream=s)
        for key, s in self.streams.items():
            if key != s.name:
                raise ValidationError(f"stream stored under key '{key}' is named '{s.name}'",
                                      recording=self.name, stream=key)
        if "hall" in self.streams:
            hall, mag = self.streams["hall"], self.streams["mag"]
            if len(hall) != len(mag) or not np.array_equal(hall.t, mag.t):
                raise ValidationError("hall timestamps must equal mag timestamps",
                                      recording=self.name, stream="hall")
        if self.gt is not None and self.gt.recording != self.name:
            object.__setattr__(self, "gt", replace(self.gt, recording=self.name))
        streams = {}
        for key, s in self.streams.items():
            streams[key] = s if s.recording == self.name else replace(s, recording=self.name)
        object.__setattr__(self, "streams", MappingProxyType(streams))

    @property
    def evo(self) -> Stream:
        return self.streams["evo"]

    @property
    def mag(self) -> Stream:
        return self.streams["mag"]

    @property
    def frame_times(self) -> np.ndarray:
        """Camera-frame timestamps (the EVO stream's clock): where every estimate is reported."""
        return self.evo.t

    def __len__(self) -> int:
        return len(self.evo)

    def hash_arrays(self, h: Any) -> None:
        """Feed every stream's arrays (by stream name) and the ground truth into hash ``h``."""
        for key in sorted(self.streams):
            s = self.streams[key]
            for a in (s.t, s.values, s.valid):
                h.update(np.ascontiguousarray(a).tobytes())
        if self.gt is not None:
            for a in (self.gt.t, self.gt.positions_m, self.gt.quats_xyzw):
                h.update(np.ascontiguousarray(a).tobytes())

    def stripped(self) -> Recording:
        """The recording as a method sees it at test time: no ``gt``, no ``truth``."""
        return replace(self, gt=None, truth=None)

    def without_streams(self, names: Collection[str]) -> Recording:
        """The recording without the streams in ``names`` (a required one is refused)."""
        if any(k in REQUIRED_STREAMS for k in names):
            raise ConfigError(f"the streams {', '.join(REQUIRED_STREAMS)} cannot be dropped",
                              recording=self.name)
        return replace(self, streams={k: v for k, v in self.streams.items() if k not in names})

    def slice_time(self, t_start: float, t_end: float) -> Recording:
        """Every stream (each on its own clock) and gt restricted to ``t_start <= t < t_end``.

        The magnetic streams are cut by their raw timestamps: the true clock offset is unknown
        to anyone slicing real data, so that is what a lab would do too.
        """
        streams = {k: s.slice_time(t_start, t_end) for k, s in self.streams.items()}
        gt = None if self.gt is None else self.gt.slice_time(t_start, t_end)
        return replace(self, streams=streams, gt=gt)

    def slice_frames(self, i0: int, i1: int | None = None) -> Recording:
        """Camera frames ``i0 <= i < i1`` and the other streams over the same time span."""
        t = self.frame_times
        n = len(t)
        i1 = n if i1 is None else i1
        if not (0 <= i0 < i1 <= n):
            raise ConfigError(f"frame range [{i0}, {i1}) outside [0, {n})", recording=self.name)
        t_end = t[i1] if i1 < n else np.inf
        return self.slice_time(float(t[i0]), float(t_end))


@dataclass(frozen=True)
class SplitPart:
    """A time range ``[t_start, t_end)`` (camera clock) of one recording."""

    recording: str
    t_start: float
    t_end: float

    def __post_init__(self) -> None:
        # floats, so that to_dict -> JSON -> from_dict (and the fingerprint) round-trips exactly
        object.__setattr__(self, "t_start", float(self.t_start))
        object.__setattr__(self, "t_end", float(self.t_end))

    def to_dict(self) -> dict[str, Any]:
        return {"recording": self.recording, "t_start": self.t_start, "t_end": self.t_end}


@dataclass(frozen=True)
class Split:
    """A named protocol: train, validation and test parts."""

    name: str
    train: tuple[SplitPart, ...]
    validation: tuple[SplitPart, ...]
    test: tuple[SplitPart, ...]
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "description": self.description,
            **{k: [p.to_dict() for p in getattr(self, k)] for k in ("train", "validation", "test")},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Split:
        def parts(xs: Iterable[Mapping[str, Any]]) -> tuple[SplitPart, ...]:
            return tuple(SplitPart(str(x["recording"]), float(x["t_start"]), float(x["t_end"]))
                         for x in xs)

        return cls(str(d["name"]), parts(d["train"]), parts(d["validation"]), parts(d["test"]),
                   str(d.get("description", "")))


class RecordingSource(Mapping[str, "Recording"]):
    """Recordings read when asked for, one at a time (e.g. from a dataset file,
    :func:`fusionlab.io.open_dataset`): a :class:`Dataset` built on a source holds none of them
    in memory, so what a reader keeps is bounded by the recordings it holds itself.

    A subclass gives the names and implements :meth:`load`; ``source[name]`` is
    ``source.load(name)``. :meth:`load` checks that what it read is named ``name``.
    ``fingerprint`` is the content hash the source vouches for (verified when it was opened),
    or None.
    """

    def __init__(self, names: Iterable[str], fingerprint: str | None = None) -> None:
        self._names = tuple(names)
        self._set = frozenset(self._names)
        if len(self._set) != len(self._names):
            raise ValidationError("recording names repeat")
        self.fingerprint = fingerprint

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._set

    def __getitem__(self, name: str) -> Recording:
        if name not in self._set:
            raise KeyError(name)
        return self.load(name)

    def load(self, name: str, skip_streams: Collection[str] = ()) -> Recording:
        """Read recording ``name``; the optional streams in ``skip_streams`` are not read."""
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class Dataset:
    """Named recordings plus splits (train / validation / test as recording-and-time ranges).

    Every split part names a recording of the dataset and a non-empty range. The three parts of
    a split are disjoint in time on each recording: a training (or validation) range that
    overlaps a test range, or a training range that overlaps a validation range, would score a
    method on data it was fitted or tuned on. Such a leak is refused (:class:`ValidationError`
    naming the split, the recording and both ranges), not warned about: a report computed on a
    leaking split is wrong, and a warning is easily lost in a long run's output.

    ``recordings`` is a mapping (or an iterable) of recordings held in memory, or a
    :class:`RecordingSource` that reads each when asked for: then nothing is held, every access
    reads, and :meth:`parts` / :meth:`iter_parts` read what they return.
    """

    name: str
    recordings: Mapping[str, Recording]
    splits: Mapping[str, Split] = field(default_factory=dict)
    attrs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lazy = isinstance(self.recordings, RecordingSource)
        recs: Mapping[str, Recording]
        if lazy:
            recs = self.recordings  # names only: the source checks each recording it reads
        else:
            recs = dict(self.recordings) if isinstance(self.recordings, Mapping) else {
                r.name: r for r in self.recordings}
            for key, r in recs.items():
                if key != r.name:
                    raise ValidationError(f"recording stored under key '{key}' is named "
                                          f"'{r.name}'", recording=key)
        for split in self.splits.values():
            for part in split.train + split.validation + split.test:
                if part.recording not in recs:
                    raise ValidationError(f"split '{split.name}' names an unknown recording",
                                          recording=part.recording)
                if not part.t_start < part.t_end:
                    raise ValidationError(f"split '{split.name}' has an empty time range",
                                          recording=part.recording)
            _check_no_leak(split)
        object.__setattr__(self, "recordings", recs if lazy else MappingProxyType(dict(recs)))
        object.__setattr__(self, "splits", MappingProxyType(dict(self.splits)))
        object.__setattr__(self, "attrs", MappingProxyType(dict(self.attrs)))

    def __len__(self) -> int:
        return len(self.recordings)

    def __getitem__(self, name: str) -> Recording:
        try:
            return self.recordings[name]
        except KeyError:
            raise ConfigError(f"no recording '{name}' in dataset '{self.name}'") from None

    def split(self, name: str) -> Split:
        if name not in self.splits:
            raise ConfigError(f"unknown split '{name}'; this dataset has "
                              f"{', '.join(sorted(self.splits)) or 'none'}")
        return self.splits[name]

    def parts(self, split: str, part: str, *,
              skip_streams: Collection[str] = ()) -> list[Recording]:
        """The recordings of one part ('train', 'validation' or 'test') of a split, sliced,
        without the optional streams in ``skip_streams`` (e.g. ``("hall",)`` for a method that
        does not read the raw readings; a source does not even read them)."""
        return list(self.iter_parts(split, part, skip_streams=skip_streams))

    def iter_parts(self, split: str, part: str, *,
                   skip_streams: Collection[str] = ()) -> Iterator[Recording]:
        """:meth:`parts` one at a time: on a :class:`RecordingSource` each is read when the
        iteration reaches it, so a loop that drops each before the next holds one."""
        if part not in ("train", "validation", "test"):
            raise ConfigError(f"unknown split part '{part}' (train, validation or test)")
        for p in getattr(self.split(split), part):
            yield self.recording(p.recording, skip_streams=skip_streams).slice_time(
                p.t_start, p.t_end)

    def recording(self, name: str, *, skip_streams: Collection[str] = ()) -> Recording:
        """Recording ``name`` without the optional streams in ``skip_streams``."""
        if name not in self.recordings:
            raise ConfigError(f"no recording '{name}' in dataset '{self.name}'")
        if isinstance(self.recordings, RecordingSource):
            return self.recordings.load(name, skip_streams)
        r = self.recordings[name]
        if not skip_streams or not any(k in r.streams for k in skip_streams):
            return r
        return r.without_streams(skip_streams)

    def fingerprint(self) -> str:
        """A content hash of every array and attribute: identical data, identical fingerprint.

        On a :class:`RecordingSource` that vouches for its content (``source.fingerprint``),
        that hash; else computed, reading one recording at a time."""
        if isinstance(self.recordings, RecordingSource) and self.recordings.fingerprint:
            return self.recordings.fingerprint
        return self.content_fingerprint()

    def content_fingerprint(self) -> str:
        """:meth:`fingerprint`, always computed from the content."""
        h = hashlib.sha256()
        h.update(self.name.encode())
        rows: dict[str, tuple[dict[str, Any], np.ndarray]] = {}
        for name in sorted(self.recordings):
            r = self.recordings[name]
            h.update(name.encode())
            h.update(json.dumps(r.meta.to_dict(), sort_keys=True).encode())
            r.hash_arrays(h)
            rows[name] = _summary_row(r)
        h.update(json.dumps({k: s.to_dict() for k, s in sorted(self.splits.items())},
                            sort_keys=True).encode())
        # what summary() needs, kept from this read (a file-backed dataset is not read again)
        object.__setattr__(self, "_summary_rows", rows)
        return h.hexdigest()[:16]

    def summary(self) -> dict[str, Any]:
        """Recordings, rates, frames and split sizes (what ``fusionlab info`` prints); each
        recording is read once (the raw readings not at all), or not at all when
        :meth:`content_fingerprint` has read them already."""
        rows = getattr(self, "_summary_rows", None)
        if rows is None or set(rows) != set(self.recordings):
            rows = {name: _summary_row(self.recording(name, skip_streams=OPTIONAL_RAW_STREAMS))
                    for name in self.recordings}
        recs = [rows[name][0] for name in self.recordings]
        frame_times = {name: rows[name][1] for name in self.recordings}
        splits = {}
        for s in self.splits.values():
            sizes = {}
            for part in ("train", "validation", "test"):
                n = 0
                for p in getattr(s, part):
                    t = frame_times[p.recording]
                    n += int(np.count_nonzero((t >= p.t_start) & (t < p.t_end)))
                sizes[part] = n
            splits[s.name] = sizes
        return {"name": self.name, "fingerprint": self.fingerprint(), "recordings": recs,
                "splits": splits, "frames": sum(x["frames"] for x in recs)}


def _summary_row(r: Recording) -> tuple[dict[str, Any], np.ndarray]:
    """One recording's line of :meth:`Dataset.summary`, and its frame times."""
    return ({"name": r.name, "stomach": r.meta.stomach, "camera": r.meta.camera,
             "kind": r.meta.trajectory_kind, "camera_rate_hz": r.evo.rate_hz,
             "frames": len(r.evo), "evo_valid": r.evo.n_valid,
             "mag_samples": len(r.mag), "mag_valid": r.mag.n_valid,
             "mag_rate_hz": r.mag.rate_hz,
             "duration_s": float(r.evo.t[-1] - r.evo.t[0]) if len(r.evo) else 0.0},
            r.frame_times)


def _check_no_leak(split: Split) -> None:
    """Refuse a split whose parts overlap in time on one recording (see :class:`Dataset`)."""
    by_rec: dict[str, list[tuple[str, SplitPart]]] = {}
    for role in ("train", "validation", "test"):
        for part in getattr(split, role):
            by_rec.setdefault(part.recording, []).append((role, part))
    for rec, parts in by_rec.items():
        for i, (role_a, a) in enumerate(parts):
            for role_b, b in parts[i + 1:]:
                if role_a != role_b and a.t_start < b.t_end and b.t_start < a.t_end:
                    raise ValidationError(
                        f"split '{split.name}' leaks: its {role_a} part [{a.t_start!r}, "
                        f"{a.t_end!r}) overlaps its {role_b} part [{b.t_start!r}, {b.t_end!r}) "
                        "(camera clock, s)", recording=rec)


def concat_streams(parts: Sequence[Stream]) -> Stream:
    """Concatenate time-ordered pieces of one stream (inverse of slicing)."""
    if not parts:
        raise ValueError("nothing to concatenate")
    first = parts[0]
    return replace(first, t=np.concatenate([p.t for p in parts]),
                   values=np.concatenate([p.values for p in parts]),
                   valid=np.concatenate([p.valid for p in parts]))
