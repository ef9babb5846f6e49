import cv2
import h5py
import numpy as np
import pytest

from limloc.errors import LimlocError
from limloc.features import FeatureConfig, extract_features
from limloc.matching import (
    MatcherConfig,
    Matches,
    match_descriptors,
    matches_to_array,
    names_to_pair,
    read_matches_h5,
    write_matches_h5,
)


def unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_mutual_nn_recovers_permutation():
    rng = np.random.default_rng(0)
    d0 = unit(rng.normal(size=(300, 32)))
    perm = rng.permutation(300)
    d1 = unit(d0[perm] + 0.01 * rng.normal(size=(300, 32)))
    m = match_descriptors(d0, d1)
    assert len(m) == 300
    # d1[j] = d0[perm[j]]  =>  d0[i] matches d1[argsort(perm)[i]]
    inv = np.argsort(perm)
    np.testing.assert_array_equal(m.pairs[:, 1], inv[m.pairs[:, 0]])
    assert m.pairs.dtype == np.int64 and m.scores.dtype == np.float32
    assert (m.scores > 0.5).all()


def test_ratio_test_rejects_ambiguous_and_chunks_agree(monkeypatch):
    rng = np.random.default_rng(1)
    d0 = unit(rng.normal(size=(50, 16)))
    # The first ten have two equally close candidates in d1.
    e = 0.01 * rng.normal(size=d0.shape)
    d1 = np.concatenate([d0 + e, d0[:10] - e[:10]])
    d1 = d1.astype(np.float32)
    m = match_descriptors(d0, d1, MatcherConfig(ratio=0.8))
    assert set(m.pairs[:, 0]) == set(range(10, 50))
    no_ratio = match_descriptors(d0, d1, MatcherConfig(ratio=None, mutual=False))
    assert len(no_ratio) == 50
    import limloc.matching as mm

    monkeypatch.setattr(mm, "CHUNK_ROWS", 7)
    m2 = match_descriptors(d0, d1, MatcherConfig(ratio=0.8))
    np.testing.assert_array_equal(m.pairs, m2.pairs)


@pytest.mark.parametrize("normalise", [True, False])
def test_matches_brute_force(normalise, monkeypatch):
    from scipy.spatial.distance import cdist

    import limloc.matching as mm

    monkeypatch.setattr(mm, "CHUNK_ROWS", 64)
    rng = np.random.default_rng(4)
    d0 = rng.random((200, 24)) * rng.uniform(0.5, 2, (200, 1))
    d1 = np.concatenate([d0[:120] + 0.05 * rng.normal(size=(120, 24)), rng.random((90, 24))])
    if normalise:
        d0, d1 = unit(d0), unit(d1)
    D = cdist(d0, d1)
    nn = D.argmin(1)
    two = np.sort(D, axis=1)[:, :2]
    keep = (D.argmin(0)[nn] == np.arange(200)) & (two[:, 0] / two[:, 1] < 0.8)
    m = match_descriptors(d0.astype(np.float32), d1.astype(np.float32))
    np.testing.assert_array_equal(m.pairs[:, 0], np.flatnonzero(keep))
    np.testing.assert_array_equal(m.pairs[:, 1], nn[keep])
    np.testing.assert_allclose(m.scores, 1 - two[keep, 0] / two[keep, 1], atol=1e-3)


def test_empty_and_bad_shapes():
    d = np.zeros((0, 8), np.float32)
    assert len(match_descriptors(d, np.ones((3, 8), np.float32))) == 0
    with pytest.raises(LimlocError):
        match_descriptors(np.ones((3, 8)), np.ones((3, 9)))
    with pytest.raises(LimlocError):
        MatcherConfig(ratio=1.5)


def textured_image(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (2, 5, 11):
        img += cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), s) * s
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def test_sift_matching_on_warped_image():
    img0 = textured_image()
    A = cv2.getRotationMatrix2D((160, 120), 12.0, 1.0)
    A[:, 2] += (9.0, -6.0)
    img1 = cv2.warpAffine(img0, A, (320, 240), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    f0 = extract_features(img0, FeatureConfig())
    f1 = extract_features(img1, FeatureConfig())
    m = match_descriptors(f0.descriptors, f1.descriptors)
    assert len(m) >= 50
    p0 = f0.keypoints[m.pairs[:, 0]].astype(np.float64)
    p1 = f1.keypoints[m.pairs[:, 1]].astype(np.float64)
    pred = p0 @ A[:, :2].T + A[:, 2]
    err = np.linalg.norm(pred - p1, axis=1)
    assert np.mean(err < 2.0) > 0.9


def test_matches_h5_layout_and_round_trip(tmp_path):
    m = Matches(np.array([[0, 4], [2, 1], [5, 0]]), np.array([0.9, 0.5, 0.25], np.float32))
    path = tmp_path / "matches.h5"
    write_matches_h5(path, {("q/a.jpg", "db/b.jpg"): (m, 6, 7)})
    with h5py.File(path, "r") as f:
        key = names_to_pair("q/a.jpg", "db/b.jpg")
        assert key == "q-a.jpg/db-b.jpg"
        g = f[key]
        assert g["matches0"].dtype == np.int16 and g["matches0"].shape == (6,)
        np.testing.assert_array_equal(g["matches0"][()], [4, -1, 1, -1, -1, 0])
        assert g["matching_scores0"].dtype == np.float16
        np.testing.assert_allclose(g["matching_scores0"][()][[0, 2, 5]], [0.9, 0.5, 0.25], atol=1e-3)
    back = read_matches_h5(path, "q/a.jpg", "db/b.jpg")
    np.testing.assert_array_equal(back.pairs, m.pairs)
    rev = read_matches_h5(path, "db/b.jpg", "q/a.jpg")
    np.testing.assert_array_equal(rev.pairs, m.pairs[:, ::-1])
    # The older flat separator is read too.
    write_matches_h5(tmp_path / "old.h5", {("a", "b"): (m, 6, 7)}, separator="_")
    with h5py.File(tmp_path / "old.h5", "r") as f:
        assert "a_b" in f
    np.testing.assert_array_equal(read_matches_h5(tmp_path / "old.h5", "a", "b").pairs, m.pairs)
    with pytest.raises(LimlocError, match="no matches"):
        read_matches_h5(path, "a", "c")


def test_matches0_widens_past_int16():
    m = Matches(np.array([[0, 40000]]), np.array([1.0], np.float32))
    m0, _ = matches_to_array(m, 2, 40001)
    assert m0.dtype == np.int32 and m0[0] == 40000
    with pytest.raises(LimlocError):
        matches_to_array(m, 2, 100)
