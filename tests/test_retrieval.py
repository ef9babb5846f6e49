import numpy as np
import pytest

from limloc.camera import Pose
from limloc.errors import LimlocError
from limloc.retrieval import RetrievalConfig, build_index, query, query_by_pose, vlad


def make_images(rng, n_images=6, n_desc=200, dim=32, n_parts=40):
    """Images as mixtures of 'scene parts': image i shows parts overlapping image i+1."""
    parts = rng.normal(size=(n_parts, dim))
    images = {}
    for i in range(n_images):
        own = np.arange(i * 6, i * 6 + 10) % n_parts
        idx = rng.choice(own, n_desc)
        images[f"ref{i}"] = (parts[idx] + 0.15 * rng.normal(size=(n_desc, dim))).astype(np.float32)
    return parts, images


def test_vlad_is_unit_and_empty_is_zero():
    rng = np.random.default_rng(0)
    words = rng.normal(size=(8, 16)).astype(np.float32)
    v = vlad(rng.normal(size=(50, 16)), words)
    assert v.shape == (128,) and v.dtype == np.float32
    assert abs(np.linalg.norm(v) - 1) < 1e-5
    assert not vlad(np.zeros((0, 16)), words).any()


def test_overlapping_reference_ranks_first():
    rng = np.random.default_rng(1)
    parts, refs = make_images(rng)
    index = build_index(refs, RetrievalConfig(num_words=16, sample=1000))
    for i in range(6):
        # A new view of the parts of ref i (fresh noise, fresh sample).
        own = np.arange(i * 6, i * 6 + 10) % 40
        q = (parts[rng.choice(own, 150)] + 0.15 * rng.normal(size=(150, 32))).astype(np.float32)
        top = query(index, q, k=3)
        assert top[0][0] == f"ref{i}"
        assert top[0][1] >= top[1][1] >= top[2][1]
    assert query(index, np.zeros((0, 32), np.float32)) == []
    with pytest.raises(LimlocError):
        query(index, np.zeros((5, 31), np.float32))


def test_vocabulary_too_small_raises():
    with pytest.raises(LimlocError, match="num_words"):
        build_index({"a": np.ones((3, 8), np.float32)}, RetrievalConfig(num_words=8, sample=100))


def look_at(centre, target):
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Pose(R, -R @ centre)


def test_query_by_pose_distance_and_angle():
    names = ["a", "b", "c", "d"]
    poses = [
        look_at(np.array([0.0, 0, 0]), [1, 0, 0]),
        look_at(np.array([0.3, 0, 0]), [1, 0, 0]),
        look_at(np.array([0.05, 0, 0]), [-1, 0, 0]),  # closest but facing away
        look_at(np.array([2.0, 0, 0]), [3, 0.2, 0]),
    ]
    prior = look_at(np.array([0.1, 0, 0]), [1, 0.05, 0])
    got = query_by_pose(names, poses, prior, k=10, max_angle_deg=30)
    assert [n for n, _ in got] == ["a", "b", "d"]
    assert got[0][1] == pytest.approx(0.1)
    assert [n for n, _ in query_by_pose(names, poses, prior, k=1)] == ["a"]
