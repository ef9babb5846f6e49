"""Pin the project's pose and pixel conventions (see limloc/camera.py)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from limloc.camera import COLMAP_PIXEL_OFFSET, Camera, Pose, pose_error
from limloc.dataset import parse_pose


def random_pose(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    return Pose(Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3))


CAMERAS = [
    Camera("SIMPLE_PINHOLE", 640, 480, (500.0, 320.0, 240.0)),
    Camera("PINHOLE", 640, 480, (510.0, 490.0, 321.0, 239.0)),
    Camera("SIMPLE_RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.05)),
    Camera("RADIAL", 640, 480, (500.0, 320.0, 240.0, 0.05, -0.01)),
    Camera("OPENCV", 640, 480, (500.0, 505.0, 320.0, 240.0, 0.05, -0.01, 0.001, 0.002)),
    Camera("OPENCV_FISHEYE", 640, 480, (300.0, 300.0, 320.0, 240.0, 0.02, 0.01, 0.0, 0.0)),
    Camera("FULL_OPENCV", 640, 480, (500.0, 505.0, 320.0, 240.0, 0.05, -0.01, 0.001, 0.002, 0.001, 0.0, 0.0, 0.0)),
    Camera("FOV", 640, 480, (400.0, 400.0, 320.0, 240.0, 0.6)),
    Camera("SIMPLE_RADIAL_FISHEYE", 640, 480, (300.0, 320.0, 240.0, 0.02)),
    Camera("RADIAL_FISHEYE", 640, 480, (300.0, 320.0, 240.0, 0.02, 0.005)),
    Camera("THIN_PRISM_FISHEYE", 640, 480, (300.0, 300.0, 320.0, 240.0, 0.02, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
]


def test_every_model_is_pinned_here():
    from limloc.camera import CAMERA_MODELS

    assert {c.model for c in CAMERAS} == set(CAMERA_MODELS)
    for c in CAMERAS:
        assert c.colmap.model.name == c.model and len(c.colmap.params) == CAMERA_MODELS[c.model]


def test_world_from_cam_json_becomes_cam_from_world():
    # A camera at (1, 2, 3) looking along world +x (its +z axis is world +x).
    R_wc = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
    T = np.eye(4)
    T[:3, :3] = R_wc
    T[:3, 3] = [1, 2, 3]
    pose = parse_pose(json.loads(json.dumps({"world_from_cam": T.tolist()})), "test")
    np.testing.assert_allclose(pose.center, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pose.viewing_direction, [1, 0, 0], atol=1e-12)
    # A world point 2 m in front of the camera is at camera z = 2.
    np.testing.assert_allclose(pose.transform([[3, 2, 3]]), [[0, 0, 2]], atol=1e-12)
    np.testing.assert_allclose(pose.world_from_cam(), T, atol=1e-12)


def test_pose_matches_pycolmap_rigid3d():
    pose = random_pose(1)
    rigid = pose.to_rigid3d()
    x = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(pose.transform(x), np.array([rigid * p for p in x]), atol=1e-12)
    np.testing.assert_allclose(Pose.from_rigid3d(rigid).matrix(), pose.matrix(), atol=1e-12)
    q = pose.qvec_wxyz()
    np.testing.assert_allclose(Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix(), pose.R, atol=1e-9)


def test_pose_inverse_and_composition():
    a, b = random_pose(2), random_pose(3)
    np.testing.assert_allclose((a @ a.inverse()).matrix(), np.eye(4), atol=1e-12)
    x = np.random.default_rng(1).normal(size=(4, 3))
    np.testing.assert_allclose((a @ b).transform(x), a.transform(b.transform(x)), atol=1e-12)
    assert pose_error(a, a) == pytest.approx((0.0, 0.0), abs=1e-5)


def test_pose_arithmetic_gives_the_same_bits_for_any_memory_layout():
    """A pose's inverse, centre and compositions are summed in one fixed order, not by BLAS or
    numpy's loops, which round differently with the arrays' layout: a pose read from a file holds
    a strided view of its matrix, its copy in a build's worker a contiguous array, and ``-R.T @ t``
    came out one ulp apart. The refined points round to 1 nm from the inverse, so an ulp there
    changed a 100M-point city's map between the sequential build and its workers."""
    from limloc.camera import matmul3, matvec3

    rng = np.random.default_rng(3)
    for _ in range(100):
        R, t = Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.uniform(-200, 200, 3)
        W = np.eye(4)
        W[:3, :3], W[:3, 3] = R.T, -R.T @ t
        strided = Pose(W[:3, :3].T, t)  # the rotation as parse_pose leaves it: a view, strides (8, 32)
        assert strided.R.strides != (24, 8)
        flat = Pose(np.ascontiguousarray(R), t.copy())
        for a, b in ((strided.inverse().t, flat.inverse().t), (strided.center, flat.center),
                     ((strided @ flat.inverse()).t, (flat @ flat.inverse()).t),
                     ((strided @ flat).R, (flat @ flat).R)):
            assert a.tobytes() == b.tobytes()
    # The one arithmetic of a rigid transform: a point moved by the pose as by its rows.
    p = rng.uniform(-100, 100, 3)
    assert (matvec3(R, p) + t).tobytes() == Pose(R, t).transform(p[None])[0].tobytes()
    np.testing.assert_allclose(matmul3(R, R.T), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(Pose(R, t).inverse().t, -R.T @ t, rtol=0, atol=1e-12)


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: c.model)
def test_project_unproject_round_trip(camera):
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, camera.width - 1, 200), rng.uniform(0, camera.height - 1, 200)], 1)
    rays = camera.unproject(uv)
    depth = rng.uniform(0.5, 10, 200)[:, None]
    uv2, valid = camera.project(rays * depth)
    assert valid.all()
    np.testing.assert_allclose(uv2, uv, atol=1e-6)


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: c.model)
def test_world_point_round_trip(camera):
    pose = random_pose(4)
    uv = np.array([[100.0, 50.0], [320.0, 240.0], [600.0, 400.0]])
    depth = np.array([1.0, 2.5, 7.0])
    x_world = pose.inverse().transform(camera.unproject(uv) * depth[:, None])
    uv2, valid = camera.project(pose.transform(x_world))
    assert valid.all()
    np.testing.assert_allclose(uv2, uv, atol=1e-6)


def test_pixel_centres_at_integer_coordinates():
    # COLMAP's principal point (320, 240) of a 640x480 image is the image centre, which in our
    # convention (pixel centres at integers) lies between pixels 319 and 320.
    cam = Camera("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    uv, _ = cam.project(np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv, [[319.5, 239.5]])
    # pycolmap sees the same ray at +0.5.
    np.testing.assert_allclose(cam.colmap.img_from_cam(np.array([[0.0, 0.0, 1.0]])), uv + COLMAP_PIXEL_OFFSET)
    # The centre of pixel (0, 0) is at coordinate (0, 0): its ray leaves through the corner-offset.
    ray = cam.unproject(np.array([[0.0, 0.0]]))
    np.testing.assert_allclose(ray, [[-319.5 / 500, -239.5 / 500, 1.0]])
    # in_image: pixel boundaries are at half-integers.
    inside = cam.in_image(np.array([[-0.49, 0.0], [-0.51, 0.0], [639.49, 479.49], [639.51, 0.0]]))
    assert inside.tolist() == [True, False, True, False]
    # NaN and infinite coordinates (a point behind the camera, a failed projection) are outside,
    # with any margin: callers pass uv as it is.
    odd = np.array([[np.nan, 10.0], [10.0, np.nan], [np.inf, 10.0], [-np.inf, 10.0], [10.0, np.inf]])
    with np.errstate(all="raise"):
        assert not cam.in_image(odd).any() and not cam.in_image(odd, 1e9).any()


def test_pinhole_fast_path_agrees_with_pycolmap():
    cam = Camera("PINHOLE", 640, 480, (510.0, 490.0, 321.0, 239.0))
    p = np.random.default_rng(2).normal(size=(100, 3)) + [0, 0, 5]
    uv, valid = cam.project(p)
    np.testing.assert_allclose(uv[valid], cam.colmap.img_from_cam(p[valid]) - 0.5, atol=1e-9)


def test_points_behind_camera_are_invalid():
    for cam in CAMERAS:
        uv, valid = cam.project(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 0.0], [0.0, 0.0, 2.0]]))
        assert valid.tolist() == [False, False, True], cam.model
        assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all(), cam.model


def test_camera_from_colmap_round_trip():
    for cam in CAMERAS:
        assert Camera.from_colmap(pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=list(cam.params))) == cam


def test_pixel_index_is_the_linear_index_of_pixel_of():
    """The splatted virtual image's linear pixel indices round as pixel_of does (centres at
    integers, halves up), also on the padded canvas's shift and just outside the image."""
    from limloc.virtual_image import pixel_index, pixel_of

    rng = np.random.default_rng(5)
    uv = np.concatenate([rng.uniform(-4.5, 12.5, (500, 2)),
                         np.array([[-0.5, -0.5], [0.5, 1.5], [2.4999999999, 3.5000000001], [-3.5, 7.5]])])
    for shift, width in ((0.0, 20), (4.0, 28)):
        pix = pixel_of(uv + shift)
        np.testing.assert_array_equal(pixel_index(uv[:, 0], uv[:, 1], width, shift), pix[:, 1] * width + pix[:, 0])
