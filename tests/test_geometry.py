"""Geometry helpers: group laws, alignment, interpolation (cross-checked against matrices)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fusionlab.geometry import (
    Pose,
    align_kabsch,
    align_umeyama,
    interpolate_poses,
)

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def random_pose(rng: np.random.Generator, n: int | None = None) -> Pose:
    if n is None:
        return Pose(rng.normal(size=3), Rotation.random(random_state=rng))
    return Pose(rng.normal(size=(n, 3)), Rotation.random(n, random_state=rng))


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_composition_is_associative_and_matches_matrices(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b, c = (random_pose(rng, 5) for _ in range(3))
    left = ((a @ b) @ c).as_matrix()
    right = (a @ (b @ c)).as_matrix()
    np.testing.assert_allclose(left, right, atol=1e-12)
    np.testing.assert_allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_inverse_gives_identity(seed: int) -> None:
    p = random_pose(np.random.default_rng(seed), 4)
    np.testing.assert_allclose((p @ p.inv()).as_matrix(), np.tile(np.eye(4), (4, 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(p.inv().as_matrix(), np.linalg.inv(p.as_matrix()), atol=1e-12)


def test_apply_matches_matrix() -> None:
    rng = np.random.default_rng(1)
    p = random_pose(rng)
    x = rng.normal(size=(7, 3))
    expected = (p.as_matrix() @ np.c_[x, np.ones(7)].T).T[:, :3]
    np.testing.assert_allclose(p.apply(x), expected, atol=1e-12)


def test_pose_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError):
        Pose(np.zeros(4), Rotation.identity())
    with pytest.raises(ValueError):
        Pose(np.zeros((3, 3)), Rotation.identity(2))


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_kabsch_recovers_a_rigid_transform(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = random_pose(rng)
    src = rng.normal(size=(30, 3))
    est = align_kabsch(src, truth.apply(src))
    np.testing.assert_allclose(est.as_matrix(), truth.as_matrix(), atol=1e-9)
    # Alignment is idempotent: aligning the aligned points gives the identity.
    again = align_kabsch(est.apply(src), truth.apply(src))
    np.testing.assert_allclose(again.as_matrix(), np.eye(4), atol=1e-9)


def test_umeyama_recovers_scale() -> None:
    rng = np.random.default_rng(3)
    truth = random_pose(rng)
    src = rng.normal(size=(40, 3))
    est, s = align_umeyama(src, 1.7 * truth.rotation.apply(src) + truth.translation)
    assert s == pytest.approx(1.7, rel=1e-10)
    np.testing.assert_allclose(est.rotation.as_matrix(), truth.rotation.as_matrix(), atol=1e-9)


def test_interpolation_hits_samples_and_midpoints() -> None:
    t = np.array([0.0, 1.0, 2.0])
    rots = Rotation.from_rotvec([[0, 0, 0], [0, 0, 0.5], [0, 0, 1.0]])
    poses = Pose(np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0.0]]), rots)
    out = interpolate_poses(t, poses, np.array([0.0, 0.5, 1.5, 2.0, 5.0]))
    np.testing.assert_allclose(out.translation[:, 0], [0, 0.5, 2.0, 3.0, 3.0])
    np.testing.assert_allclose(out.rotation.as_rotvec()[:, 2], [0, 0.25, 0.75, 1.0, 1.0],
                               atol=1e-12)
