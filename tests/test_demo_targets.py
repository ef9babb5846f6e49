"""The default build on the embedded demo scene against its exact geometry.

The demo cloud is a jittered 1.9 cm grid: at 2-3 m a point every 3-5 px, so an exact-pixel virtual
image has holes through which hidden points show. With the default (splatted) virtual image,
measured here on a few references with :mod:`limloc.synthetic`:

* hidden points: frustum points projecting into the image that a ray cast from the camera finds
  behind another surface (``true_visible_mask``); the fraction absent from the virtual image, i.e.
  never used for lifting (the visibility step alone removes about 70 % of them);
* surface error: a lifted keypoint is right when its point lies within 1 mm of the plane of the
  surface that the keypoint's ray hits (``ray_surface_distance``).

The issue's targets are 99 % for both; the defaults reach about 97-99 % (benchmarks/splat_sweep.py
has the full-scene numbers), so the strict targets are recorded as expected failures.
"""

from __future__ import annotations

import numpy as np
import pytest

from limloc.build import BuildConfig, process_reference_image, render_for_build, resolve_spacing
from limloc.dataset import load_dataset
from limloc.synthetic import load_scene, ray_surface_distance, true_visible_mask
from limloc.visibility import compute_visibility

NAMES = ["ref_004.jpg", "ref_012.jpg", "ref_021.jpg"]


@pytest.fixture(scope="module")
def measured(demo_dataset):
    ds = load_dataset(demo_dataset)
    scene = load_scene(demo_dataset / "scene.json")
    xyz = ds.cloud.xyz
    cfg = BuildConfig()
    spacing = resolve_spacing(xyz, cfg.virtual_image)
    hidden = absent = lifted = keypoints = 0
    surf = []
    for name in NAMES:
        view = ds.reference(name)
        r = process_reference_image(view, xyz, cfg, with_ground_truth=False, spacing=spacing)
        hit = r.point_idx >= 0
        keypoints += len(hit)
        lifted += int(hit.sum())
        surf.append(ray_surface_distance(scene, view.camera, view.pose, r.features.keypoints[hit], xyz[r.point_idx[hit]]))
        # The same visibility and virtual image as the build, to see which points it uses.
        vis = compute_visibility(xyz, view.camera, view.pose, cfg.visibility)
        vimg = render_for_build(xyz, vis.visible_idx, view.camera, view.pose, cfg.virtual_image, spacing)
        fx = xyz[vis.frustum_idx]
        uv, ok = view.camera.project(view.pose.transform(fx))
        inside = ok & view.camera.in_image(np.nan_to_num(uv, nan=-1e9))
        h = inside & ~true_visible_mask(scene, fx, view.camera, view.pose)
        used = np.isin(vis.frustum_idx, vimg.index[vimg.index >= 0])
        hidden += int(h.sum())
        absent += int((h & ~used).sum())
    surf = np.concatenate(surf)
    return {"lift_ratio": lifted / keypoints, "hidden_absent": absent / hidden, "hidden": hidden,
            "surface_1mm": float((surf < 0.001).mean())}


def test_lift_ratio(measured):
    assert measured["lift_ratio"] >= 0.95, measured


def test_hidden_points_kept_out_of_the_virtual_image(measured):
    assert measured["hidden"] > 1000
    assert measured["hidden_absent"] >= 0.95, measured


def test_lifted_points_on_the_true_surface(measured):
    assert measured["surface_1mm"] >= 0.97, measured  # exact-pixel rendering: ~0.93


@pytest.mark.xfail(reason="open: the defaults keep ~1-3 % of hidden points (back faces within depth_band, "
                   "points just inside silhouettes) and lift ~1 % of keypoints off their surface at edges",
                   strict=False)
def test_issue_targets_99_percent(measured):
    assert measured["hidden_absent"] >= 0.99 and measured["surface_1mm"] >= 0.99, measured
