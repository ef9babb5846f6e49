"""Lifting keypoints through virtual images."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.errors import LimlocError
from limloc.lift import (
    LIFT_AMBIGUOUS,
    LIFT_DIRECT,
    LIFT_NEAREST,
    LIFT_NONE,
    LiftConfig,
    depth_edge_risk,
    lift_keypoints,
)
from limloc.virtual_image import VirtualImage, render_virtual_image

OFF = LiftConfig(max_px=1.5, edge_mode="off")
EDGE = dict(edge_radius_px=2.0, edge_abs_tol=0.05, edge_rel_tol=0.03)


def _vimg(points: dict[tuple[int, int], tuple[int, float]], h: int = 20, w: int = 30) -> VirtualImage:
    """Virtual image from {(col, row): (cloud index, depth)}."""
    index = np.full((h, w), -1, np.int64)
    depth = np.zeros((h, w), np.float32)
    for (c, r), (i, z) in points.items():
        index[r, c] = i
        depth[r, c] = z
    return VirtualImage(index, depth)


def test_direct_nearest_none():
    vimg = _vimg({(10, 5): (7, 2.0), (20, 5): (8, 2.0)})
    kp = np.array(
        [
            [10.3, 4.8],  # inside pixel (10, 5)
            [21.2, 5.9],  # empty pixel; (20, 5) centre at 1.56 px > 1.5
            [21.0, 5.5],  # empty pixel (21, 6); (20, 5) centre at 1.12 px
            [15.0, 5.0],  # nothing within 1.5 px
            [-5.0, 3.0],  # outside the image
        ],
        np.float32,
    )
    lift = lift_keypoints(kp, vimg, OFF)
    assert lift.point_idx.dtype == np.int64 and lift.reason.dtype == np.uint8
    assert lift.point_idx.tolist() == [7, -1, 8, -1, -1]
    assert lift.reason.tolist() == [LIFT_DIRECT, LIFT_NONE, LIFT_NEAREST, LIFT_NONE, LIFT_NONE]
    assert lift.ratio == pytest.approx(0.4)


def test_nearest_takes_the_closest_pixel_centre():
    vimg = _vimg({(9, 5): (1, 2.0), (11, 5): (2, 2.0)})
    lift = lift_keypoints(np.array([[10.4, 5.0], [9.6, 5.0]], np.float32), vimg, OFF)
    assert lift.point_idx.tolist() == [2, 1]
    assert (lift.reason == LIFT_NEAREST).all()


def test_max_px_controls_the_search():
    vimg = _vimg({(10, 5): (3, 2.0)})
    kp = np.array([[12.0, 5.0]], np.float32)
    assert lift_keypoints(kp, vimg, LiftConfig(max_px=1.5, edge_mode="off")).point_idx[0] == -1
    assert lift_keypoints(kp, vimg, LiftConfig(max_px=2.0, edge_mode="off")).point_idx[0] == 3
    # max_px = 0: own pixel only.
    assert lift_keypoints(np.array([[10.4, 5.4]], np.float32), vimg, LiftConfig(max_px=0)).point_idx[0] == 3


def _edge_image():
    """Left half (cols < 15) a near surface at 1 m, right half a far one at 3 m, all occupied."""
    pts = {}
    for r in range(20):
        for c in range(30):
            pts[(c, r)] = (r * 30 + c, 1.0 if c < 15 else 3.0)
    return _vimg(pts)


def test_edge_modes():
    vimg = _edge_image()
    # Disc of radius 2 px = 13 pixels. On the first far column: 4 near, 9 far pixels.
    on_edge = np.array([[15.0, 10.0]], np.float32)
    # Two columns into the near side: 12 near pixels, 1 far.
    near_side = np.array([[13.0, 10.0]], np.float32)
    flat = np.array([[25.0, 10.0]], np.float32)
    kp = np.vstack([on_edge, near_side, flat])
    off = lift_keypoints(kp, vimg, OFF)
    assert off.point_idx.tolist() == [10 * 30 + 15, 10 * 30 + 13, 10 * 30 + 25]
    rej = lift_keypoints(kp, vimg, LiftConfig(edge_mode="reject", **EDGE))
    assert rej.reason.tolist() == [LIFT_AMBIGUOUS, LIFT_AMBIGUOUS, LIFT_DIRECT]
    assert rej.point_idx.tolist() == [-1, -1, 10 * 30 + 25]
    nearer = lift_keypoints(kp, vimg, LiftConfig(edge_mode="nearer", **EDGE))
    assert vimg.depth.ravel()[nearer.point_idx[0]] == pytest.approx(1.0)
    assert nearer.point_idx[1:].tolist() == [10 * 30 + 13, 10 * 30 + 25]
    # Majority keeps each keypoint's own pixel: both sit on their neighbourhood's main surface.
    maj = lift_keypoints(kp, vimg, LiftConfig(edge_mode="majority", **EDGE))
    assert maj.point_idx.tolist() == off.point_idx.tolist()
    assert maj.reason.tolist() == [LIFT_DIRECT] * 3


def test_depth_edge_risk():
    """At risk: lifted, with a depth discontinuity (a jump above the tolerance) among the pixels around it."""
    vimg = _edge_image()
    cfg = LiftConfig(**EDGE)
    # Within 2 px of the far side / two columns in / far from the edge / unlifted / on the far side by the edge.
    kp = np.array([[14.0, 10.0], [12.0, 10.0], [5.0, 10.0], [14.0, 10.0], [16.0, 10.0]], np.float32)
    z = np.array([1.0, 1.0, 1.0, np.nan, 3.0])
    assert depth_edge_risk(kp, z, vimg, cfg).tolist() == [True, False, False, False, True]
    # A lifted depth off the whole neighbourhood (a point from another surface) is at risk anywhere.
    assert depth_edge_risk(kp[2:3], np.array([1.2]), vimg, cfg).tolist() == [True]
    # Within the tolerance: not at risk.
    assert depth_edge_risk(kp[2:3], np.array([1.04]), vimg, cfg).tolist() == [False]
    # A slanted surface (3 cm deeper per column: 24 cm across the neighbourhood) is no edge.
    slant = _vimg({(c, r): (r * 30 + c, 1.0 + 0.03 * c) for r in range(20) for c in range(30)})
    assert depth_edge_risk(np.array([[10.0, 10.0]]), np.array([1.3]), slant, cfg).tolist() == [False]
    with pytest.raises(LimlocError, match="2 keypoints but 1 depths"):
        depth_edge_risk(kp[:2], z[:1], vimg, cfg)


def test_majority_rejects_a_minority_surface():
    # A single far pixel inside a near surface: a keypoint on it is left unlifted.
    pts = {(c, r): (r * 30 + c, 1.0) for r in range(20) for c in range(30)}
    pts[(10, 10)] = (999, 3.0)
    lift = lift_keypoints(np.array([[10.0, 10.0], [20.0, 10.0]], np.float32), _vimg(pts), LiftConfig(edge_mode="majority", **EDGE))
    assert lift.point_idx.tolist() == [-1, 10 * 30 + 20]
    assert lift.reason.tolist() == [LIFT_AMBIGUOUS, LIFT_DIRECT]


def test_median_moves_off_a_minority_surface():
    pts = {(c, r): (r * 30 + c, 1.0) for r in range(20) for c in range(30)}
    pts[(10, 10)] = (999, 3.0)  # a leaked far point inside a near surface
    kp = np.array([[10.2, 10.0], [13.0, 10.0], [20.0, 10.0]], np.float32)
    lift = lift_keypoints(kp, _vimg(pts), LiftConfig(edge_mode="median", **EDGE))
    # Moved to the closest near-surface pixel (11, 10); others untouched.
    assert lift.point_idx.tolist() == [10 * 30 + 11, 10 * 30 + 13, 10 * 30 + 20]
    assert lift.reason.tolist() == [LIFT_NEAREST, LIFT_DIRECT, LIFT_DIRECT]
    # On a straight edge the keypoint stays on the side that holds most of its neighbourhood.
    vimg = _edge_image()
    lift = lift_keypoints(np.array([[15.0, 10.0], [14.0, 10.0]], np.float32), vimg, LiftConfig(edge_mode="median", **EDGE))
    assert vimg.depth.ravel()[lift.point_idx].tolist() == [3.0, 1.0]


def test_default_config_lifts_across_holes():
    """The default reaches 2.5 px, so sparse virtual images still lift."""
    vimg = _vimg({(10, 5): (3, 2.0)})
    assert lift_keypoints(np.array([[12.0, 6.0]], np.float32), vimg).point_idx.tolist() == [3]


def test_fisheye_camera_lift():
    cam = Camera("OPENCV_FISHEYE", 64, 48, (30.0, 30.0, 32.0, 24.0, 0.1, -0.02, 0.0, 0.0))
    xyz = np.array([[0.8, -0.4, 1.0], [-0.5, 0.3, 1.2]])
    uv, ok = cam.project(xyz)
    assert ok.all()
    vimg = render_virtual_image(xyz, np.arange(2), cam, Pose.identity())
    lift = lift_keypoints((uv + [0.3, -0.2]).astype(np.float32), vimg, LiftConfig())
    assert lift.point_idx.tolist() == [0, 1]


def test_bad_input():
    vimg = _vimg({})
    with pytest.raises(LimlocError, match="shape"):
        lift_keypoints(np.zeros((3, 3), np.float32), vimg)
    with pytest.raises(LimlocError, match="NaN"):
        lift_keypoints(np.array([[np.nan, 1.0]], np.float32), vimg)
    with pytest.raises(LimlocError):
        LiftConfig(max_px=-1)
    with pytest.raises(LimlocError):
        LiftConfig(edge_mode="vote")
    empty = lift_keypoints(np.zeros((0, 2), np.float32), vimg)
    assert empty.point_idx.shape == (0,) and empty.ratio == 0.0


def test_lifted_reason_always_has_a_point(demo_dataset):
    """On real images, every keypoint marked lifted has a point, and every point a lifted reason."""
    from limloc.build import BuildConfig, process_reference_image
    from limloc.dataset import load_dataset
    from limloc.lift import LIFT_DIRECT, LIFT_NEAREST

    ds = load_dataset(demo_dataset)
    r = process_reference_image(ds.references[0], ds.cloud.xyz, BuildConfig(), with_ground_truth=False)
    lifted_reason = np.isin(r.reason, [LIFT_DIRECT, LIFT_NEAREST])
    np.testing.assert_array_equal(lifted_reason, r.point_idx >= 0)


# ---------------------------------------------------------------------------- refinement

SPACING = 0.02


def _plane_scene(normal=(0.0, 0.0, 1.0), depth=2.0, seed=0):
    """A jittered SPACING grid on the plane n.x = depth (camera = world frame), its exact-pixel
    virtual image in a 200x150 camera with f = 200, and that camera."""
    cam = Camera("PINHOLE", 200, 150, (200.0, 200.0, 100.0, 75.0))
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    g = np.arange(-60, 61) * SPACING
    s, t = (x.ravel() for x in np.meshgrid(g, g))
    rng = np.random.default_rng(seed)
    s, t = s + rng.uniform(-0.3, 0.3, s.shape) * SPACING, t + rng.uniform(-0.3, 0.3, t.shape) * SPACING
    xyz = n * depth + s[:, None] * a + t[:, None] * b
    xyz = xyz[xyz[:, 2] > 0.2]
    return xyz, cam, render_virtual_image(xyz, np.arange(len(xyz)), cam, Pose.identity())


def test_refine_puts_points_on_the_plane_along_the_ray():
    from limloc.lift import refine_on_surface

    xyz, cam, vimg = _plane_scene(normal=(0.3, -0.2, 1.0))
    kp = np.array([[100.3, 70.6], [60.2, 40.9], [140.7, 100.1]], np.float32)
    lift = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off"))
    assert (lift.point_idx >= 0).all()
    ref = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), SPACING, LiftConfig())
    assert ref.refined.all()
    n = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    np.testing.assert_allclose(ref.xyz @ n, 2.0, atol=1e-9)  # on the plane
    uv, _ = cam.project(ref.xyz)
    np.testing.assert_allclose(uv, kp, atol=1e-6)  # on the keypoint's ray (integer = pixel centre)
    # The cloud points themselves are off the ray by a fraction of the spacing.
    uv0, _ = cam.project(xyz[lift.point_idx])
    assert np.abs(uv0 - kp).max() > 0.05
    # A spacing per point that is the same everywhere is the one spacing.
    same = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), np.full(len(xyz), SPACING),
                             LiftConfig())
    np.testing.assert_array_equal(same.xyz, ref.xyz)
    # Per point, each keypoint's neighbourhood is its own point's: one too small to hold a plane fails alone.
    tiny = np.full(len(xyz), SPACING)
    tiny[lift.point_idx[1]] = SPACING / 100
    alone = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), tiny,
                              LiftConfig(refine_grow=0))
    assert alone.refined.tolist() == [True, False, True]
    with pytest.raises(LimlocError, match="shape"):
        refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), tiny[:-1], LiftConfig())


def test_refine_keeps_cloud_points_where_no_plane_fits():
    from limloc.lift import refine_on_surface

    xyz, cam, vimg = _plane_scene()
    kp = np.array([[100.0 + 7 * i, 75.0 + 3 * i] for i in range(8)] + [[20.0, 20.0]], np.float32)
    idx = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off")).point_idx
    # Clutter: the last keypoint's neighbourhood is scattered in depth, no plane through it.
    rough = xyz.copy()
    near = np.flatnonzero(np.linalg.norm(rough - rough[idx[-1]], axis=1) < 4 * SPACING)
    rough[near, 2] += np.random.default_rng(1).uniform(-1.5, 1.5, len(near)) * SPACING
    ref = refine_on_surface(kp, idx, vimg, rough, cam, Pose.identity(), SPACING, LiftConfig())
    assert ref.refined.tolist() == [True] * 8 + [False]
    np.testing.assert_array_equal(ref.xyz[-1], rough[idx[-1]])
    np.testing.assert_allclose(ref.xyz[:8, 2], 2.0, atol=1e-9)
    # "none" keeps every cloud point; unlifted keypoints stay NaN.
    none = refine_on_surface(kp[:2], np.array([idx[0], -1]), vimg, xyz, cam, Pose.identity(), SPACING,
                             LiftConfig(refine="none"))
    np.testing.assert_array_equal(none.xyz[0], xyz[idx[0]])
    assert np.isnan(none.xyz[1]).all() and not none.refined.any()


def test_refine_finds_the_face_at_a_crease():
    """At a 90-degree crease the plane through most neighbours is the chosen point's own face,
    not a blend of both faces."""
    from limloc.lift import refine_on_surface

    xyz, cam, vimg = _plane_scene()
    kp = np.array([[100.0 + 7 * i, 75.0 + 3 * i] for i in range(8)], np.float32)
    idx = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off")).point_idx
    # Fold the plane at x = x0 + 1.2 spacings beyond the first keypoint's point: a wall going back.
    x0 = xyz[idx[0], 0] + 1.2 * SPACING
    bent = xyz.copy()
    far = bent[:, 0] > x0
    bent[far, 2] += bent[far, 0] - x0
    ref = refine_on_surface(kp, idx, vimg, bent, cam, Pose.identity(), SPACING, LiftConfig())
    assert ref.refined[0]
    np.testing.assert_allclose(ref.xyz[0, 2], 2.0, atol=1e-9)  # on its own face (z = 2)


def test_refine_rejects_grazing_rays():
    from limloc.lift import refine_on_surface

    # A plane seen nearly edge-on: |cos| between the rays and the normal below the bound.
    n = np.array([1.0, 0.0, 0.05]) / np.linalg.norm([1.0, 0.0, 0.05])
    xyz, cam, vimg = _plane_scene(normal=n, depth=2.0 * n[2])  # through (0, 0, 2)
    occupied = np.argwhere(vimg.index >= 0)
    r, c = occupied[np.argmin(np.hypot(occupied[:, 0] - 75, occupied[:, 1] - 100))]
    kp = np.array([[c + 0.2, r - 0.1]], np.float32)
    idx = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off")).point_idx
    assert idx[0] >= 0
    ray = cam.unproject(kp)[0]
    assert abs(ray @ n) / np.linalg.norm(ray) < 0.2
    ref = refine_on_surface(kp, idx, vimg, xyz, cam, Pose.identity(), SPACING, LiftConfig())
    assert not ref.refined.any()
    loose = refine_on_surface(kp, idx, vimg, xyz, cam, Pose.identity(), SPACING, LiftConfig(refine_min_incidence=0.01))
    assert loose.refined.all()


def test_refine_bad_input():
    from limloc.lift import refine_on_surface

    xyz, cam, vimg = _plane_scene()
    with pytest.raises(LimlocError, match="2 keypoints but 1"):
        refine_on_surface(np.zeros((2, 2)), np.zeros(1, np.int64), vimg, xyz, cam, Pose.identity(), SPACING)
    with pytest.raises(LimlocError, match="spacing"):
        refine_on_surface(np.zeros((1, 2)), np.zeros(1, np.int64), vimg, xyz, cam, Pose.identity(), 0.0)
    for bad in (dict(refine="mesh"), dict(refine_neighbors=2), dict(refine_neighbors=True),
                dict(refine_radius=0.0), dict(refine_max_curvature=0.5), dict(refine_min_incidence=0.0)):
        with pytest.raises(LimlocError, match="refine"):
            LiftConfig(**bad)


def test_refine_grows_the_neighbourhood_of_ring_lines():
    """A LiDAR's rings on a wall: lines of dense points far apart. Within the default radius a
    keypoint's neighbours are one line (no plane, or any plane through it); growing the radius
    until the neighbours span a patch puts every point on the wall, on its ray."""
    from limloc.lift import refine_on_surface

    cam = Camera("PINHOLE", 160, 120, (150.0, 150.0, 80.0, 60.0))
    depth, gap, step = 3.0, 0.12, 0.005  # rings 12 cm apart, points every 5 mm along them
    x = np.arange(-1.8, 1.8, step)
    rings = np.arange(-1.2, 1.2, gap)
    X, Y = np.meshgrid(x, rings)
    xyz = np.stack([X.ravel(), Y.ravel(), np.full(X.size, depth)], axis=1)
    vimg = render_virtual_image(xyz, np.arange(len(xyz)), cam, Pose.identity(), spacing=step)
    kp = np.random.default_rng(0).uniform([10, 10], [150, 110], (200, 2)).astype(np.float32)
    lift = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off"))
    hit = lift.point_idx >= 0
    assert hit.mean() > 0.3
    plain = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), step,
                              LiftConfig(refine_grow=0, refine_min_spread=0.05))
    grown = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), step,
                              LiftConfig(refine_grow=4, refine_min_spread=0.05))
    assert plain.refined[hit].mean() < 0.2
    assert grown.refined[hit].all()
    np.testing.assert_allclose(grown.xyz[hit, 2], depth, atol=1e-9)
    uv, _ = cam.project(grown.xyz[hit])
    np.testing.assert_allclose(uv, kp[hit], atol=1e-6)
    # The defaults grow.
    default = refine_on_surface(kp, lift.point_idx, vimg, xyz, cam, Pose.identity(), step, LiftConfig())
    assert default.refined[hit].all()
    with pytest.raises(LimlocError, match="refine_grow"):
        LiftConfig(refine_grow=9)
    with pytest.raises(LimlocError, match="refine_min_spread"):
        LiftConfig(refine_min_spread=2.0)


def test_an_unrefined_point_off_the_ray_is_dropped():
    from limloc.lift import LIFT_OFF_RAY, Lift, Refinement, drop_off_ray

    cam = Camera("PINHOLE", 160, 120, (150.0, 150.0, 80.0, 60.0))
    kp = np.array([[80.0, 60.0], [40.0, 30.0], [100.0, 90.0], [10.0, 10.0]], np.float32)
    rays = cam.unproject(kp.astype(np.float64))
    xyz = rays * 3.0
    xyz[1] += [0.05, 0.0, 0.0]  # 5 cm beside its ray, unrefined: dropped
    xyz[2] += [0.05, 0.0, 0.0]  # the same, but refined onto a surface: kept
    xyz[3] += [0.01, 0.0, 0.0]  # 1 cm beside, within 2 spacings of 1 cm: kept
    lift = Lift(np.array([0, 1, 2, 3]), np.zeros(4, np.uint8))
    ref = Refinement(xyz, np.array([False, False, True, False]))
    # max_px 0.25: the lift's own pixel reach at 3 m is 0.5 cm, below two spacings.
    cfg = LiftConfig(max_off_ray=2.0, max_px=0.25)
    out_lift, out_ref = drop_off_ray(kp, lift, ref, cam, Pose.identity(), 0.01, cfg)
    assert out_lift.point_idx.tolist() == [0, -1, 2, 3]
    assert out_lift.reason[1] == LIFT_OFF_RAY and np.isnan(out_ref.xyz[1]).all()
    np.testing.assert_array_equal(out_ref.xyz[[0, 2, 3]], xyz[[0, 2, 3]])
    assert lift.point_idx[1] == 1  # the inputs are not modified
    same = drop_off_ray(kp, lift, ref, cam, Pose.identity(), 0.01, LiftConfig())  # off by default
    assert same[0] is lift and same[1] is ref
    # Within the lift's pixel reach (2.5 px at 3 m and f = 150: 5 cm) a point is not off its ray.
    wide = drop_off_ray(kp, lift, ref, cam, Pose.identity(), 0.01, LiftConfig(max_off_ray=2.0, max_px=2.5))
    assert wide[0].point_idx.tolist() == [0, 1, 2, 3]
    # With a spacing per point, each point's own: point 1 lies where the cloud is 4 cm sparse.
    per_point = np.array([0.01, 0.04, 0.01, 0.01])
    local = drop_off_ray(kp, lift, ref, cam, Pose.identity(), per_point, cfg)
    assert local[0].point_idx.tolist() == [0, 1, 2, 3]
    per_point[3] = 0.004
    local = drop_off_ray(kp, lift, ref, cam, Pose.identity(), per_point, cfg)
    assert local[0].point_idx.tolist() == [0, 1, 2, -1]
    with pytest.raises(LimlocError, match="max_off_ray"):
        LiftConfig(max_off_ray=-1.0)


def _two_depth_scene(seed=0):
    """A wall at 3 m with a box of jittered points at 1.2-1.6 m in front of it, off the image centre,
    seen by a 160x120 camera (f = 150) turned a little (world = camera frame but for the pose), its
    splatted virtual image, the pose and the spacing."""
    rng = np.random.default_rng(seed)
    cam = Camera("PINHOLE", 160, 120, (150.0, 150.0, 80.0, 60.0))
    step = 0.01
    g = np.arange(-2.0, 2.0, step)
    X, Y = (a.ravel() for a in np.meshgrid(g, g[: len(g) * 3 // 4]))
    wall = np.stack([X, Y, np.full(X.size, 3.0)], axis=1)
    box = rng.uniform([-0.9, -0.3, 1.2], [-0.4, 0.3, 1.6], (20000, 3))
    xyz = np.vstack([wall, box]) + rng.uniform(-0.2, 0.2, (len(wall) + len(box), 3)) * step
    pose = Pose(_yaw(0.15), np.array([0.1, -0.05, 0.2]))
    vimg = render_virtual_image(xyz, np.arange(len(xyz)), cam, pose, spacing=step)
    return xyz, cam, pose, vimg, step


def _yaw(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_drawn_near_holds_every_drawn_point_within_the_radius():
    """The refinement's candidates around each chosen point: every point the virtual image draws
    within the radius of it (brute force over the whole image), near and far, at the image's
    borders and off its centre; far fewer than all drawn points."""
    from limloc import lift

    xyz, cam, pose, vimg, step = _two_depth_scene()
    drawn = np.unique(vimg.index[vimg.index >= 0])
    cam_pts = pose.transform(xyz[drawn])
    rng = np.random.default_rng(1)
    chosen = rng.choice(len(drawn), 40, replace=False)
    chosen = np.r_[chosen, np.argmin(cam_pts[:, 0]), np.argmax(cam_pts[:, 1]), np.argmin(cam_pts[:, 2])]
    p0 = cam_pts[chosen]
    radius = rng.uniform(1, 8, len(p0)) * step
    got = lift._drawn_near(vimg, cam, p0, radius, len(xyz))
    assert got.dtype == np.int64 and np.all(np.diff(got) > 0)
    for i in range(len(p0)):
        within = drawn[np.linalg.norm(cam_pts - p0[i], axis=1) <= radius[i]]
        assert len(within) >= 1 and np.isin(within, got).all(), i
    assert len(got) < 0.8 * len(drawn)
    assert len(lift._drawn_near(vimg, cam, p0[:0], radius[:0], len(xyz))) == 0


def test_the_refinement_near_the_keypoints_is_the_one_over_every_drawn_point(monkeypatch):
    """The k-d tree over the windows' points finds the neighbourhoods the whole virtual image gives
    (nearest-pixel lifts whose point is pixels from the keypoint, grown neighbourhoods, two depths)."""
    from limloc import lift
    from limloc.lift import refine_on_surface

    xyz, cam, pose, vimg, step = _two_depth_scene(2)
    kp = np.random.default_rng(3).uniform([2, 2], [158, 118], (120, 2)).astype(np.float32)
    lifted = lift_keypoints(kp, vimg, LiftConfig(max_px=4.0, edge_mode="off"))
    assert (lifted.reason == LIFT_NEAREST).sum() >= 1 and (lifted.point_idx >= 0).mean() > 0.8
    cfg = LiftConfig(refine_grow=2)
    near = refine_on_surface(kp, lifted.point_idx, vimg, xyz, cam, pose, step, cfg)
    assert near.refined.mean() > 0.5  # the wall (the box is a cloud of points, no plane)
    every = np.unique(vimg.index[vimg.index >= 0])
    monkeypatch.setattr(lift, "_drawn_near", lambda *args: every)
    whole = refine_on_surface(kp, lifted.point_idx, vimg, xyz, cam, pose, step, cfg)
    np.testing.assert_array_equal(near.xyz, whole.xyz)
    np.testing.assert_array_equal(near.refined, whole.refined)
