"""Keypoint fates: one vocabulary, decided in one function, counted in stats.json, listed in the README."""

from __future__ import annotations

import json

import numpy as np
import pytest

from limloc.build import build_map
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.fates import (BY_KEY, FATE_EDGE, FATE_LIFTED, FATE_NO_POINT, FATE_OFF_RAY, FATE_OUTSIDE, FATE_REFINED,
                          FATE_REMOVED,
                          FATES, LIFTED_IDS, fate_counts, keypoint_fates, legend_markdown, near_occupied, near_points,
                          occupancy)
from limloc.features import FeatureConfig
from limloc.lift import LIFT_AMBIGUOUS, LIFT_DIRECT, LIFT_NEAREST, LIFT_NONE, LIFT_OFF_RAY, LiftConfig
from limloc.stages import BuildConfig
from limloc.virtual_image import VirtualImageConfig
from limloc.visibility import VisibilityConfig

SIZE = (40, 30)


def test_table_is_stable_and_unique():
    assert [f.id for f in FATES] == list(range(len(FATES)))
    assert len({f.key for f in FATES}) == len({f.color for f in FATES}) == len(FATES)
    assert set(BY_KEY) == {"lifted", "lifted-refined", "no-point", "removed-by-visibility", "depth-edge",
                           "outside-image", "off-ray"}
    assert set(LIFTED_IDS) == {FATE_LIFTED.id, FATE_REFINED.id}


def test_each_fate_from_its_cause():
    kp = np.array([[5, 5], [10, 10], [20, 20], [30, 5], [15, 25], [-3, 5], [np.nan, 3], [39.4, 29.4]], np.float32)
    idx = np.array([7, 8, -1, -1, -1, 9, -1, -1])
    reason = np.array([LIFT_DIRECT, LIFT_NEAREST, LIFT_AMBIGUOUS, LIFT_NONE, LIFT_NONE, LIFT_DIRECT, LIFT_NONE,
                       LIFT_NONE], np.uint8)
    refined = np.array([True, False, False, False, False, True, False, False])
    # A removed point 1.5 px from keypoint 3 and one 4 px from keypoint 4; one beside keypoint 2 too
    # (an ambiguous keypoint stays depth-edge).
    removed = occupancy(np.array([31.5, 15.0, 20.0]), np.array([5.0, 21.0, 21.0]), SIZE)
    f = keypoint_fates(kp, idx, reason, refined, removed, SIZE, max_px=2.5)
    assert f.tolist() == [FATE_REFINED.id, FATE_LIFTED.id, FATE_EDGE.id, FATE_REMOVED.id, FATE_NO_POINT.id,
                          FATE_OUTSIDE.id, FATE_OUTSIDE.id, FATE_NO_POINT.id]
    # A keypoint left unlifted as off its ray is off-ray, even beside a removed point.
    off = reason.copy()
    off[3] = LIFT_OFF_RAY
    assert keypoint_fates(kp, idx, off, refined, removed, SIZE, max_px=2.5)[3] == FATE_OFF_RAY.id
    # A wider lift radius reaches the second removed point.
    assert keypoint_fates(kp, idx, reason, refined, removed, SIZE, max_px=4.0)[4] == FATE_REMOVED.id
    # Without refinement nothing is lifted-refined; without removed points nothing is removed.
    assert FATE_REFINED.id not in keypoint_fates(kp, idx, reason, None, removed, SIZE, 2.5)
    assert FATE_REMOVED.id not in keypoint_fates(kp, idx, reason, refined, np.zeros((30, 40), bool), SIZE, 2.5)


def test_near_points_measures_to_pixel_centres():
    kp = np.array([[10.3, 10.0]])
    # The point's pixel centre is (12, 10): 1.7 px away whatever its sub-pixel position.
    for u in (11.6, 12.0, 12.4):
        assert near_points(kp, np.array([[u, 10.0]]), SIZE, 1.75)[0]
        assert not near_points(kp, np.array([[u, 10.0]]), SIZE, 1.65)[0]
    assert not near_points(kp, np.array([[100.0, 10.0], [np.nan, 1.0]]), SIZE, 50.0)[0]  # outside / NaN ignored


def test_counts_and_errors():
    assert fate_counts(np.array([0, 0, 3], np.uint8)) == {f.key: (2 if f.id == 0 else 1 if f.id == 3 else 0)
                                                            for f in FATES}
    with pytest.raises(LimlocError, match="unknown fate"):
        fate_counts(np.array([len(FATES)]))
    with pytest.raises(LimlocError, match="keypoints"):
        keypoint_fates(np.zeros((2, 2)), np.zeros(3, np.int64), np.zeros(2, np.uint8), None, np.zeros((30, 40), bool),
                       SIZE, 1.0)


def test_readme_legend_is_the_table(repo_root):
    text = (repo_root / "README.md").read_text()
    block = text.split("<!-- fates:begin -->\n", 1)[1].split("\n<!-- fates:end -->", 1)[0]
    assert block == legend_markdown()


@pytest.fixture(scope="module")
def demo(demo_dataset):
    return load_dataset(demo_dataset)


NAMES = 3


@pytest.mark.parametrize("mode", ["shell-hpr", "none"])
def test_stats_count_fates_per_image(demo, tmp_path, mode):
    """stats.json's fates add up per image and agree with the lift; only visibility removes points."""
    names = [v.name for v in demo.references[:NAMES]]
    # Exact pixels, a tight lift radius and a strong HPR leave keypoints unlifted for each cause.
    cfg = BuildConfig(visibility=VisibilityConfig(mode=mode, hpr_exponent=1.0),
                      virtual_image=VirtualImageConfig(splat=False), lift=LiftConfig(max_px=1.0),
                      features=FeatureConfig(max_keypoints=600))
    stats = build_map(demo, tmp_path / "map", cfg, progress=False, names=names)
    assert json.loads((tmp_path / "map" / "stats.json").read_text())["fates"] == stats["fates"]
    for n in names:
        e = stats["images"][n]
        fates = e["fates"]
        assert list(fates) == [f.key for f in FATES]
        assert sum(fates.values()) == e["keypoints"]
        assert fates["lifted"] + fates["lifted-refined"] == e["lifted"]
        assert fates["lifted-refined"] > 0  # the default config refines onto planes
    totals = stats["fates"]
    assert sum(totals.values()) == stats["totals"]["keypoints"]
    assert totals["depth-edge"] == stats["lift_reasons"]["ambiguous"]
    assert totals["no-point"] > 0
    if mode == "none":
        assert totals["removed-by-visibility"] == 0
    else:
        assert totals["removed-by-visibility"] > 0


def test_build_map_max_off_ray_flag(pristine, tmp_path):
    from limloc.cli import main

    out = tmp_path / "map"
    assert main(["build-map", str(pristine), str(out), "--quiet", "--max-keypoints", "300", "--max-off-ray", "2"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["lift"]["max_off_ray"] == 2.0
    assert set(stats["fates"]) == set(BY_KEY) and "off-ray" in stats["lift_reasons"]


def test_occupancy_is_the_pixel_of_each_point():
    """occupancy(u, v) marks pixel floor(x + 0.5) of every finite point inside the image (the
    pixel convention of limloc.virtual_image.pixel_of), for the selected points only."""
    from limloc.virtual_image import pixel_of

    rng = np.random.default_rng(3)
    uv = rng.uniform(-3, 43, (5000, 2))
    # Pixel borders on both sides, non-finite and huge values.
    edge = np.array([[-0.5, 0.0], [-0.5000001, 3.0], [39.4999999, 29.4999999], [39.5, 2.0], [2.0, 29.5],
                     [np.nan, 1.0], [1.0, np.inf], [1e300, 1.0], [-1e300, -1e300], [0.4999999, -0.5]])
    uv = np.vstack([uv, edge])
    select = rng.random(len(uv)) < 0.7
    select[-len(edge):] = True
    want = np.zeros((SIZE[1], SIZE[0]), bool)
    sel = uv[select]
    ok = np.isfinite(sel).all(axis=1)
    pix = pixel_of(sel[ok].clip(-10, 100))
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < SIZE[0]) & (pix[:, 1] >= 0) & (pix[:, 1] < SIZE[1])
    want[pix[inside, 1], pix[inside, 0]] = True
    got = occupancy(uv[:, 0], uv[:, 1], SIZE, select)
    np.testing.assert_array_equal(got, want)
    assert got[0, 0] and got[29, 39] and not got[:, 40:].any()
    # The occupancy stands for the points themselves.
    kp = rng.uniform(0, 39, (300, 2))
    np.testing.assert_array_equal(near_occupied(kp, got, 1.5), near_points(kp, uv[select], SIZE, 1.5))
