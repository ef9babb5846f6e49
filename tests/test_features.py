"""Feature extraction and the hloc-layout features.h5."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest

from limloc.errors import LimlocError
from limloc.features import (
    EXTRACTORS,
    FeatureConfig,
    Features,
    extract_features,
    register_extractor,
    root_sift,
)
from limloc.mapio import list_h5_names, read_features_h5, write_features_h5


def textured_image(w=320, h=240, seed=0) -> np.ndarray:
    """(H, W, 3) uint8 blob texture: plenty of SIFT keypoints."""
    rng = np.random.default_rng(seed)
    small = rng.random((h // 8, w // 8, 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def random_features(n, d=8, size=(64, 48), seed=0) -> Features:
    rng = np.random.default_rng(seed)
    return Features(
        (rng.random((n, 2)) * [size[0] - 1, size[1] - 1]).astype(np.float32),
        rng.random((n, d)).astype(np.float32),
        rng.random(n).astype(np.float32),
        size,
    )


def test_sift_on_texture():
    img = textured_image()
    f = extract_features(img, FeatureConfig(max_keypoints=300))
    assert 100 <= len(f) <= 300
    assert f.keypoints.dtype == np.float32 and f.keypoints.shape == (len(f), 2)
    assert f.descriptors.dtype == np.float32 and f.descriptors.shape == (len(f), 128)
    assert f.scores.dtype == np.float32
    assert f.image_size == (320, 240)
    # Strongest first, and inside the image in the centre-at-integer convention.
    assert (np.diff(f.scores) <= 0).all()
    assert (f.keypoints >= -0.5).all() and (f.keypoints < [319.5, 239.5]).all()
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert (f.descriptors >= 0).all()


def test_max_keypoints_keeps_strongest():
    img = textured_image(seed=1)
    full = extract_features(img, FeatureConfig(max_keypoints=100000))
    top = extract_features(img, FeatureConfig(max_keypoints=50))
    assert len(top) == 50 < len(full)
    assert top.scores.min() >= np.sort(full.scores)[-50]


def test_grayscale_and_rgb_agree():
    img = textured_image(seed=2)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    a = extract_features(img, FeatureConfig(max_keypoints=200))
    b = extract_features(gray, FeatureConfig(max_keypoints=200))
    np.testing.assert_array_equal(a.keypoints, b.keypoints)


def test_plain_sift_descriptors_not_normalised():
    f = extract_features(textured_image(), FeatureConfig(max_keypoints=50, root_sift=False))
    assert f.descriptors.max() > 1.0


def test_zero_keypoints_gives_empty_shapes():
    f = extract_features(np.full((60, 80), 128, np.uint8))
    assert len(f) == 0
    assert f.keypoints.shape == (0, 2) and f.keypoints.dtype == np.float32
    assert f.descriptors.shape == (0, 128) and f.scores.shape == (0,)
    assert f.image_size == (80, 60)


def test_root_sift_rows_unit_norm():
    rng = np.random.default_rng(0)
    d = rng.random((20, 128)).astype(np.float32) * 200
    r = root_sift(d)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-6)
    assert (root_sift(np.zeros((2, 128))) == 0).all()


def test_bad_inputs():
    with pytest.raises(LimlocError, match="uint8"):
        extract_features(np.zeros((10, 10), np.float32))
    with pytest.raises(LimlocError, match="shape"):
        extract_features(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(LimlocError, match="unknown feature extractor"):
        FeatureConfig(name="nope")
    with pytest.raises(LimlocError, match="max_keypoints"):
        FeatureConfig(max_keypoints=0)
    with pytest.raises(LimlocError, match="descriptors"):
        Features(np.zeros((3, 2)), np.zeros((2, 4)), np.zeros(3), (4, 4))


def test_registry_accepts_new_extractors():
    @register_extractor("_grid_test")
    def grid(image, config):
        h, w = image.shape[:2]
        kp = np.stack(np.meshgrid(np.arange(0, w, 4), np.arange(0, h, 4)), -1).reshape(-1, 2)
        return Features(kp, np.ones((len(kp), 4)), np.arange(len(kp))[::-1], (w, h))

    try:
        f = extract_features(np.zeros((16, 16), np.uint8), FeatureConfig(name="_grid_test", max_keypoints=5))
        assert len(f) == 5 and f.keypoints.dtype == np.float32
        np.testing.assert_array_equal(f.keypoints[0], [0, 0])
    finally:
        EXTRACTORS.pop("_grid_test")


def test_h5_round_trip_exact(tmp_path):
    feats = {
        "a.png": random_features(30, seed=1),
        "seq/b/c.jpg": random_features(7, seed=2),
        "empty.png": Features(np.zeros((0, 2)), np.zeros((0, 8)), np.zeros(0), (64, 48)),
    }
    path = tmp_path / "features.h5"
    write_features_h5(path, feats)
    assert list_h5_names(path) == sorted(feats)
    back = read_features_h5(path)
    assert set(back) == set(feats)
    for name, f in feats.items():
        g = back[name]
        np.testing.assert_array_equal(g.keypoints, f.keypoints)
        np.testing.assert_array_equal(g.descriptors, f.descriptors)
        np.testing.assert_array_equal(g.scores, f.scores)
        assert g.image_size == f.image_size
        assert g.keypoints.dtype == np.float32
    sub = read_features_h5(path, ["seq/b/c.jpg"])
    assert list(sub) == ["seq/b/c.jpg"]


def test_h5_on_disk_layout(tmp_path):
    f = random_features(30, d=8)
    path = tmp_path / "features.h5"
    write_features_h5(path, {"dir/x.png": f})
    with h5py.File(path, "r") as h:
        assert isinstance(h["dir"], h5py.Group)  # '/' nests groups, as in hloc
        g = h["dir/x.png"]
        assert g["keypoints"].dtype == np.float32 and g["keypoints"].shape == (30, 2)
        assert g["descriptors"].dtype == np.float32 and g["descriptors"].shape == (8, 30)
        assert g["scores"].shape == (30,)
        np.testing.assert_array_equal(g["image_size"][()], [64, 48])
        np.testing.assert_array_equal(g["descriptors"][()], f.descriptors.T)


def test_h5_reads_float16_keypoints_as_float32(tmp_path):
    path = tmp_path / "half.h5"
    with h5py.File(path, "w") as h:
        g = h.create_group("a.png")
        g["keypoints"] = np.array([[1.5, 2.0]], np.float16)
        g["descriptors"] = np.ones((4, 1), np.float16)
        g["scores"] = np.ones(1, np.float16)
        g["image_size"] = np.array([10, 10])
    f = read_features_h5(path)["a.png"]
    assert f.keypoints.dtype == np.float32 and f.descriptors.dtype == np.float32
    np.testing.assert_array_equal(f.keypoints, [[1.5, 2.0]])


def test_h5_errors(tmp_path):
    with pytest.raises(LimlocError, match="not found"):
        read_features_h5(tmp_path / "missing.h5")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"this is not hdf5" * 10)
    with pytest.raises(LimlocError, match="bad.h5"):
        read_features_h5(bad)
    path = tmp_path / "f.h5"
    write_features_h5(path, {"a.png": random_features(3)})
    with pytest.raises(LimlocError, match="no features"):
        read_features_h5(path, ["b.png"])
    with h5py.File(path, "a") as h:
        del h["a.png/descriptors"]
        h["a.png/descriptors"] = np.zeros((8, 5), np.float32)
    with pytest.raises(LimlocError, match="descriptors"):
        read_features_h5(path)


@pytest.mark.parametrize("scale", (1.5, 0.7))
def test_sift_keypoints_follow_the_pixel_centre_convention_under_zoom(demo_dataset, scale):
    """A constant convention offset b shows between an image and its resize as (1/s - 1) b once
    the resized keypoints are mapped back through pixel centres; OpenCV's own SIFT has b = +0.25 px
    in both axes (halved upsampled octave), which extract_sift removes."""
    from scipy.spatial import cKDTree

    from limloc.features import FeatureConfig, extract_features

    cfg = FeatureConfig(max_keypoints=1500)
    offs = []
    for name in ("ref_003.jpg", "ref_014.jpg"):
        img = cv2.imread(str(demo_dataset / "reference" / "images" / name), cv2.IMREAD_GRAYSCALE)
        h, w = img.shape
        w2, h2 = round(w * scale), round(h * scale)
        k = extract_features(img, cfg).keypoints.astype(np.float64)
        kz = extract_features(cv2.resize(img, (w2, h2), interpolation=cv2.INTER_LINEAR), cfg).keypoints
        back = (kz.astype(np.float64) + 0.5) / [w2 / w, h2 / h] - 0.5
        d, i = cKDTree(back).query(k)
        ok = d < 1.5
        assert ok.mean() > 0.2
        offs.append(back[i[ok]] - k[ok])
    b = np.median(np.concatenate(offs), axis=0) / (1.0 / scale - 1.0)
    assert np.all(np.abs(b) < 0.06), b
