"""Virtual image rendering: pixel placement, z-buffering, pixel-centre convention."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.errors import LimlocError
from limloc.virtual_image import render_virtual_image

# fx = fy = 100, principal point (50.5, 40.5) in COLMAP's convention = (50, 40) in ours.
CAM = Camera("PINHOLE", 100, 80, (100.0, 100.0, 50.5, 40.5))
FISHEYE = Camera("OPENCV_FISHEYE", 100, 80, (40.0, 40.0, 50.5, 40.5, 0.1, -0.02, 0.0, 0.0))


def _at_pixel(u: float, v: float, z: float = 2.0) -> np.ndarray:
    """The camera-frame point that CAM projects to (u, v) at depth z."""
    return np.array([(u - 50.0) * z / 100.0, (v - 40.0) * z / 100.0, z])


def test_known_point_lands_at_its_pixel():
    xyz = np.stack([_at_pixel(10.0, 20.0), _at_pixel(70.0, 5.0, 3.0)])
    vimg = render_virtual_image(xyz, np.array([0, 1]), CAM, Pose.identity())
    assert vimg.index.shape == (80, 100) and vimg.index.dtype == np.int64
    assert vimg.depth.dtype == np.float32
    assert vimg.index[20, 10] == 0 and vimg.index[5, 70] == 1
    assert vimg.depth[20, 10] == pytest.approx(2.0) and vimg.depth[5, 70] == pytest.approx(3.0)
    assert (vimg.index >= 0).sum() == 2 and (vimg.depth > 0).sum() == 2


@pytest.mark.parametrize("u,col", [(10.0, 10), (10.49, 10), (10.51, 11), (9.51, 10)])
def test_pixel_centre_convention(u, col):
    vimg = render_virtual_image(_at_pixel(u, 20.0)[None], np.array([0]), CAM, Pose.identity())
    assert np.argwhere(vimg.index == 0).tolist() == [[20, col]]


def test_nearer_point_wins_in_any_order():
    xyz = np.stack([_at_pixel(30.2, 30.1, 4.0), _at_pixel(29.8, 29.9, 2.0), _at_pixel(30.0, 30.0, 3.0)])
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        vimg = render_virtual_image(xyz, np.array(order), CAM, Pose.identity())
        assert vimg.index[30, 30] == 1 and vimg.depth[30, 30] == pytest.approx(2.0)


def test_equal_depth_tie_is_deterministic():
    xyz = np.stack([_at_pixel(30.2, 30.0), _at_pixel(29.8, 30.0)])
    a = render_virtual_image(xyz, np.array([0, 1]), CAM, Pose.identity())
    b = render_virtual_image(xyz, np.array([1, 0]), CAM, Pose.identity())
    assert a.index[30, 30] == b.index[30, 30] == 0


def test_only_listed_points_are_drawn_and_outside_ones_dropped():
    xyz = np.stack([_at_pixel(10, 10), _at_pixel(20, 20), _at_pixel(-3, 10), [0.0, 0.0, -1.0]])
    vimg = render_virtual_image(xyz, np.array([1, 2, 3]), CAM, Pose.identity())
    assert sorted(vimg.index[vimg.index >= 0].tolist()) == [1]
    empty = render_virtual_image(xyz, np.zeros(0, np.int64), CAM, Pose.identity())
    assert (empty.index == -1).all() and (empty.depth == 0).all()


def test_pose_is_cam_from_world():
    world = np.array([[1.0, 2.0, 3.0]])
    pose = Pose(np.eye(3), -world[0] + _at_pixel(60.0, 30.0))  # moves the point to (60, 30)
    vimg = render_virtual_image(world, np.array([0]), CAM, pose)
    assert vimg.index[30, 60] == 0


def test_fisheye_uses_the_model():
    p = np.array([[0.9, -0.5, 1.0]])  # far off-axis, where distortion matters
    uv, ok = FISHEYE.project(p)
    assert ok[0]
    col, row = np.floor(uv[0] + 0.5).astype(int)
    vimg = render_virtual_image(p, np.array([0]), FISHEYE, Pose.identity())
    assert vimg.index[row, col] == 0
    # A pinhole with the same K would put it elsewhere.
    pin = Camera("PINHOLE", 100, 80, FISHEYE.params[:4])
    uvp, _ = pin.project(p)
    assert np.abs(uvp - uv).max() > 2


def test_bad_indices_raise():
    xyz = np.zeros((3, 3)) + [0, 0, 1.0]
    with pytest.raises(LimlocError, match="out of range"):
        render_virtual_image(xyz, np.array([3]), CAM, Pose.identity())
    with pytest.raises(LimlocError, match="integer"):
        render_virtual_image(xyz, np.array([0.5]), CAM, Pose.identity())
    with pytest.raises(LimlocError, match="NaN"):
        render_virtual_image(np.array([[np.nan, 0, 1.0]]), np.array([0]), CAM, Pose.identity())
