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


def test_config_of_an_older_map_reads_as_it_was_built():
    d = BuildConfig().to_dict()
    assert BuildConfig.from_dict(d) == BuildConfig()
    # A map written before a setting existed was built without it: one spacing, no growing.
    for section, key in [("virtual_image", "spacing_mode"), ("lift", "refine_grow"), ("lift", "refine_min_spread")]:
        del d[section][key]
    old = BuildConfig.from_dict(d)
    assert old.virtual_image.spacing_mode == "cloud"
    assert old.lift.refine_grow == 0 and old.lift.refine_min_spread == 0.0
    # Sections that are not there at all take today's defaults.
    assert BuildConfig.from_dict({}) == BuildConfig()


def test_per_point_spacing_is_resolved_once_and_recorded(demo, tmp_path):
    from limloc.stages import resolve_config, spacing_summary

    config, spacing, estimated = resolve_config(CONFIG, demo.cloud.xyz)
    assert estimated and spacing.shape == (len(demo.cloud),) and spacing.dtype == np.float64
    assert spacing.min() == pytest.approx(config.virtual_image.spacing)
    summary = spacing_summary(config.virtual_image, spacing, estimated)
    assert summary["spacing"] == config.virtual_image.spacing and summary["spacing_mode"] == "local"
    q = summary["local_spacing"]
    assert q["median_m"] <= q["p90_m"] <= q["p99_m"] <= q["max_m"]
    # The demo's cloud is of even density (surface borders aside): no point is raised.
    assert summary["local_spacing"]["raised"] == 0.0 and (spacing == config.virtual_image.spacing).all()
    # A tiled build's per-point file, read block by block, gives the same figures to the bit.
    raised = spacing.copy()
    raised[::7] *= np.linspace(1.0, 3.0, len(raised[::7]))
    path = tmp_path / "spacing.npy"
    np.save(path, raised)
    n = len(raised)
    from_file = spacing_summary(config.virtual_image, str(path), estimated, [slice(0, n // 3), slice(n // 3, n)])
    in_memory = spacing_summary(config.virtual_image, raised, estimated)
    assert from_file == in_memory and in_memory["local_spacing"]["raised"] > 0
    assert in_memory["local_spacing"]["p90_m"] == np.percentile(raised, 90)
    from limloc.virtual_image import VirtualImageConfig

    one = BuildConfig(virtual_image=VirtualImageConfig(spacing_mode="cloud"))
    _, single, _ = resolve_config(one, demo.cloud.xyz)
    assert single == config.virtual_image.spacing
    assert "local_spacing" not in spacing_summary(one.virtual_image, single, True)


def test_the_last_clouds_spacing_is_resolved_once(demo):
    """A second resolve_config of the same array (a build after a refinement) takes the first's
    spacing; another array, changed coordinates or another spacing config resolve anew."""
    from limloc.stages import resolve_config
    from limloc.virtual_image import VirtualImageConfig, local_spacing

    xyz = np.array(demo.cloud.xyz)
    config, spacing, estimated = resolve_config(CONFIG, xyz)
    again = resolve_config(CONFIG, xyz)
    assert again[0] == config and again[1] is spacing and again[2] == estimated
    assert not spacing.flags.writeable
    copy = xyz.copy()
    assert resolve_config(CONFIG, copy)[1] is not spacing
    # The memo follows the last array: the first resolves anew, then is remembered again.
    first = resolve_config(CONFIG, xyz)[1]
    assert first is not spacing and np.array_equal(first, spacing)
    xyz[:100] *= 3.0  # edited in place: the sums differ
    moved = resolve_config(CONFIG, xyz)[1]
    assert moved is not first
    np.testing.assert_array_equal(moved, local_spacing(xyz, resolve_config(CONFIG, xyz)[0].virtual_image.spacing))
    other = BuildConfig(virtual_image=VirtualImageConfig(spacing_mode="cloud"))
    assert np.ndim(resolve_config(other, xyz)[1]) == 0
