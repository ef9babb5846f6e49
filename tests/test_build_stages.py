"""The build's per-image stages reuse the cull's output: same counts, same results."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.stages import (
    GT_TOL,
    GT_TOL_LOOSE,
    BuildConfig,
    frustum_counts,
    run_reference,
    visibility_counts,
)
from limloc.dataset import load_dataset
from limloc.features import FeatureConfig
from limloc.visibility import VisibilityConfig, visibility_and_frustum

CONFIG = BuildConfig(features=FeatureConfig(max_keypoints=150))


@pytest.fixture(scope="module")
def demo(demo_dataset):
    return load_dataset(demo_dataset)


@pytest.mark.parametrize("mode", ["shell-hpr", "zbuffer"])
def test_frustum_counts_equal_visibility_counts(demo, mode):
    view = next(v for v in demo.references if v.depth_path is not None)
    depth = view.load_depth()
    vis, fr = visibility_and_frustum(demo.cloud.xyz, view.camera, view.pose, VisibilityConfig(mode=mode))
    pts = view.pose.transform(demo.cloud.xyz[vis.frustum_idx])
    uv, _ = view.camera.project(pts)
    got = frustum_counts(fr, vis.visible, depth, (GT_TOL, GT_TOL_LOOSE))
    assert got == [visibility_counts(pts, uv, vis.visible, depth, t) for t in (GT_TOL, GT_TOL_LOOSE)]
    assert got[0][0] > 0


def test_stages_without_shelled_points_give_the_same_result(demo):
    view = demo.references[0]
    sa = run_reference(view, demo.cloud.xyz, CONFIG)
    sb = run_reference(view, demo.cloud.xyz, CONFIG, keep_shelled=False)
    (a, vis_a, vimg_a), (b, vis_b, vimg_b) = ((s.result(), s.visibility, s.vimg) for s in (sa, sb))
    assert vis_a.shelled is not None and vis_b.shelled is None
    np.testing.assert_array_equal(vis_a.visible_idx, vis_b.visible_idx)
    np.testing.assert_array_equal(a.point_idx, b.point_idx)
    np.testing.assert_array_equal(vimg_a.index, vimg_b.index)
    assert a.vis_counts == b.vis_counts
