"""Rigid-body geometry on top of :class:`scipy.spatial.transform.Rotation`.

A :class:`Pose` is ``T_AB``: it maps coordinates in frame B into frame A, ``x_A = R x_B + t``.
It holds one pose or a batch of N poses (``translation`` of shape (3,) or (N, 3), ``rotation`` a
single or stacked ``Rotation``). Poses are immutable; every operation returns a new one. No
quaternion algebra is written here: composition, inversion and interpolation are scipy's. Kernels
on raw rotation matrices and vectors (Exp/Log, the angle between vectors, the rotation taking z
onto an axis, tangent bases and charts on the unit sphere) live in :mod:`fusionlab.lie`; the two
used with poses are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .lie import angle_between, axis_to_rotation

__all__ = [
    "Pose",
    "interpolate_poses",
    "align_kabsch",
    "align_umeyama",
    "angle_between",
    "rotation_angle",
    "axis_to_rotation",
]


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform ``T_AB`` (or a batch of them)."""

    translation: np.ndarray
    rotation: Rotation

    def __post_init__(self) -> None:
        t = np.array(self.translation, dtype=np.float64)
        if t.shape[-1:] != (3,) or t.ndim > 2:
            raise ValueError(f"Pose translation must have shape (3,) or (N, 3), got {t.shape}")
        single = self.rotation.single
        if single != (t.ndim == 1) or (not single and len(self.rotation) != len(t)):
            raise ValueError("Pose translation and rotation must both be single or of equal length")
        t.setflags(write=False)
        object.__setattr__(self, "translation", t)

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def identity(cls, n: int | None = None) -> Pose:
        if n is None:
            return cls(np.zeros(3), Rotation.identity())
        return cls(np.zeros((n, 3)), Rotation.identity(n))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        return cls(T[..., :3, 3], Rotation.from_matrix(T[..., :3, :3]))

    @classmethod
    def from_quat(cls, translation: np.ndarray, quat_xyzw: np.ndarray) -> Pose:
        return cls(np.asarray(translation, dtype=np.float64), Rotation.from_quat(quat_xyzw))

    # --- properties ---------------------------------------------------------------------------
    @property
    def single(self) -> bool:
        return self.rotation.single

    def __len__(self) -> int:
        if self.single:
            raise TypeError("a single Pose has no length")
        return len(self.rotation)

    def __getitem__(self, index) -> Pose:
        if self.single:
            raise TypeError("a single Pose cannot be indexed")
        return Pose(self.translation[index], self.rotation[index])

    def as_matrix(self) -> np.ndarray:
        R = self.rotation.as_matrix()
        T = np.zeros(R.shape[:-2] + (4, 4))
        T[..., :3, :3] = R
        T[..., :3, 3] = self.translation
        T[..., 3, 3] = 1.0
        return T

    def quat_xyzw(self) -> np.ndarray:
        return self.rotation.as_quat(canonical=False)

    # --- group operations ---------------------------------------------------------------------
    def __matmul__(self, other: Pose) -> Pose:
        """Composition ``T_AC = T_AB @ T_BC``: t = R_AB t_BC + t_AB, R = R_AB R_BC."""
        return Pose(
            self.rotation.apply(np.array(other.translation)) + self.translation,
            self.rotation * other.rotation,
        )

    def inv(self) -> Pose:
        """Inverse ``T_BA``: R' = R^T, t' = -R^T t."""
        r_inv = self.rotation.inv()
        return Pose(-r_inv.apply(np.array(self.translation)), r_inv)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points from B into A: x_A = R x_B + t."""
        return self.rotation.apply(np.array(points, dtype=np.float64)) + self.translation

    def relative_to(self, other: Pose) -> Pose:
        """``other^-1 @ self``: this pose expressed in the frame of ``other``."""
        return other.inv() @ self

    def log_error(self, other: Pose) -> tuple[np.ndarray, np.ndarray]:
        """Translation difference (m) and rotation angle (rad) of ``other^-1 self`` (on SE(3))."""
        d = self.relative_to(other)
        return self.translation - other.translation, d.rotation.magnitude()


def interpolate_poses(t_src: np.ndarray, poses: Pose, t_query: np.ndarray) -> Pose:
    """Interpolate a batch of poses at ``t_query``: linear in translation, slerp in rotation.

    Queries outside ``[t_src[0], t_src[-1]]`` are clamped to the end poses.
    """
    t_src = np.asarray(t_src, dtype=np.float64)
    t_q = np.clip(np.asarray(t_query, dtype=np.float64), t_src[0], t_src[-1])
    if len(t_src) == 1:
        n = len(t_q)
        return Pose(np.repeat(poses.translation[:1], n, axis=0), poses.rotation[[0] * n])
    trans = np.column_stack([np.interp(t_q, t_src, poses.translation[:, k]) for k in range(3)])
    rot = Slerp(t_src, poses.rotation)(t_q)
    return Pose(trans, rot)


def align_kabsch(src: np.ndarray, dst: np.ndarray) -> Pose:
    """Rigid transform T minimising sum |dst - T src|^2 (Kabsch, via ``Rotation.align_vectors``)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    rot, _ = Rotation.align_vectors(dst - mu_d, src - mu_s)
    return Pose(mu_d - rot.apply(mu_s), rot)


def align_umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[Pose, float]:
    """Similarity (T, s) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    rot, _ = Rotation.align_vectors(b, a)
    # s = sum <b_i, R a_i> / sum |a_i|^2  (Umeyama eq. 42 with the optimal R)
    s = float(np.sum(b * rot.apply(a)) / np.sum(a * a))
    return Pose(mu_d - s * rot.apply(mu_s), rot), s


def rotation_angle(rot: Rotation) -> np.ndarray:
    """Geodesic angle (rad) of a rotation, in [0, pi]."""
    return rot.magnitude()
