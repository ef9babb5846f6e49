"""The default build on the embedded demo scene against its exact geometry.

Measured on every third reference (9 of 26) with :mod:`limloc.synthetic`:

* hidden points: frustum points projecting into the image that a ray cast from the camera finds
  behind a surface (``true_visible_mask``), split by what hides them: another object (the
  occluder: a box in front of a wall or of another box; :func:`limloc.synthetic.occluding_boxes`)
  or their own box (back and side faces just around a corner). Counted is the fraction absent
  from the virtual image, i.e. never used for lifting.
* lifted points against the surface each keypoint's ray really hits: ``surface_1mm``, within
  1 mm of that surface's plane; ``point_1mm``, within 1 mm of the hit point itself (the lift
  refines points onto their rays, :func:`limloc.lift.refine_on_surface`; a cloud point alone is a
  few millimetres to a centimetre beside the ray on this 1.9 cm cloud).

Measured with the defaults: 99.4 % of the points behind another object and 98.1 % of all hidden
points absent; 99.0 % of lifted points within 1 mm of the surface's plane, 98.9 % within 1 mm of
the true point. What is left sits on silhouettes, where the true edge lies somewhere between the
last point of the front surface and the first of the one behind.
"""

from __future__ import annotations

import numpy as np
import pytest

from limloc.stages import BuildConfig, resolve_spacing, run_reference
from limloc.dataset import load_dataset
from limloc.synthetic import (
    load_scene,
    occluding_boxes,
    point_boxes,
    ray_hit_points,
    ray_surface_distance,
    true_visible_mask,
)


@pytest.fixture(scope="module")
def measured(demo_dataset):
    ds = load_dataset(demo_dataset)
    scene = load_scene(demo_dataset / "scene.json")
    xyz = ds.cloud.xyz
    cfg = BuildConfig()
    spacing = resolve_spacing(xyz, cfg.virtual_image)
    n = dict(hidden=0, absent=0, behind=0, behind_absent=0, lifted=0, keypoints=0)
    surf, point = [], []
    for view in ds.references[::3]:
        st = run_reference(view, xyz, cfg, with_ground_truth=False, spacing=spacing)
        r, vis, vimg = st.result(), st.visibility, st.vimg
        hit = r.point_idx >= 0
        kp = r.features.keypoints[hit]
        lifted = r.points(xyz)
        n["keypoints"] += len(hit)
        n["lifted"] += int(hit.sum())
        surf.append(ray_surface_distance(scene, view.camera, view.pose, kp, lifted))
        point.append(np.linalg.norm(lifted - ray_hit_points(scene, view.camera, view.pose, kp), axis=1))
        # The build's own visibility and virtual image: which frustum points can a keypoint take?
        fx = xyz[vis.frustum_idx]
        uv, ok = view.camera.project(view.pose.transform(fx))
        inside = ok & view.camera.in_image(np.nan_to_num(uv, nan=-1e9))
        hidden = inside & ~true_visible_mask(scene, fx, view.camera, view.pose)
        used = np.isin(vis.frustum_idx, vimg.index[vimg.index >= 0])
        behind = np.zeros(len(hidden), bool)
        behind[hidden] = point_boxes(scene, fx[hidden]) != occluding_boxes(scene, fx[hidden], view.camera, view.pose)
        n["hidden"] += int(hidden.sum())
        n["absent"] += int((hidden & ~used).sum())
        n["behind"] += int(behind.sum())
        n["behind_absent"] += int((behind & ~used).sum())
    surf, point = np.concatenate(surf), np.concatenate(point)
    return {"lift_ratio": n["lifted"] / n["keypoints"], "hidden": n["hidden"], "behind": n["behind"],
            "hidden_absent": n["absent"] / n["hidden"], "behind_absent": n["behind_absent"] / n["behind"],
            "surface_1mm": float((surf < 0.001).mean()), "point_1mm": float((point < 0.001).mean())}


def test_lift_ratio(measured):
    assert measured["lift_ratio"] >= 0.99, measured


def test_points_behind_an_occluder_stay_out_of_the_virtual_image(measured):
    """The issue's target: >= 99 % of the points hidden behind the occluder removed."""
    assert measured["behind"] > 10000
    assert measured["behind_absent"] >= 0.99, measured
    # Self-occluded faces included (points a few centimetres around a box's own edge).
    assert measured["hidden_absent"] >= 0.975, measured


def test_lifted_points_on_the_true_surface(measured):
    assert measured["surface_1mm"] >= 0.99, measured
    assert measured["point_1mm"] >= 0.985, measured  # cloud points alone: about 1 %


@pytest.mark.xfail(reason="open: about 1 % of lifted keypoints sit on silhouettes, where a sampled "
                   "cloud cannot tell which surface the ray hits (measured 98.9 %)", strict=False)
def test_every_lifted_point_within_1mm_of_the_true_point(measured):
    assert measured["point_1mm"] >= 0.99, measured
