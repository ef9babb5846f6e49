"""The RGB-D importer on the real 7-Scenes data: split counts, and the fused cloud lies in the
poses' frame (checked by z-buffering it into held-out query frames against their own depth).

Measured on this data (benchmarks/import_fusion.py, all 50 queries). Default options (TSDF,
5 mm voxels, 2.5 cm truncation): pooled median |dz| 1.3 cm (0.8-1.8 cm per query), signed
median +0.5 cm, about 1.9M points. ``fusion="points"`` (1 cm voxel averages of every depth
pixel): 3.7 cm (2.3-5.2 cm per query), signed -1.1 cm; its surfaces are several cm thick because
depth of frames far apart disagrees (Kinect v1 noise and quantisation, about 1 cm at 2 m, and
drift between KinectFusion poses), while a cloud fused from a query's immediate neighbours agrees
to about 8 mm. A convention error (pose inverted, pixel grid misplaced by a few pixels) gives
decimetres.
"""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.dataset import load_dataset
from limloc.importers.rgbd import (
    INTRINSICS_FILE,
    VoxelGrid,
    backproject,
    find_frames,
    pixel_rays,
    read_depth_mm,
    read_intrinsics,
    read_pose,
)

pytestmark = pytest.mark.realdata


def zbuffer(xyz: np.ndarray, camera: Camera, pose: Pose) -> np.ndarray:
    """(H, W) camera-z of the nearest cloud point per pixel, 0 where none projects."""
    from limloc.virtual_image import render_virtual_image

    return render_virtual_image(xyz, np.arange(len(xyz)), camera, pose).depth.astype(np.float64)


def depth_residuals(xyz: np.ndarray, camera: Camera, pose: Pose, depth: np.ndarray) -> np.ndarray:
    """(K,) rendered minus measured depth (metres) where both exist."""
    zb = zbuffer(xyz, camera, pose)
    both = (zb > 0) & (depth > 0)
    return zb[both] - depth[both]


def test_split_counts_and_ground_truth(realdata_dataset):
    ds = load_dataset(realdata_dataset)
    assert 45 <= len(ds.queries) <= 55
    assert 100 <= len(ds.references) <= 115
    assert ds.has_depth and all(q.depth_path is not None for q in ds.queries)
    assert ds.has_query_gt
    assert not {q.name for q in ds.queries} & {r.name for r in ds.references}
    assert {v.camera.model for v in ds.references + ds.queries} == {"PINHOLE"}
    # 7-Scenes' K (cx = 320, cy = 240, pixel centres at integers) in COLMAP's convention.
    assert ds.references[0].camera.params == (585.0, 585.0, 320.5, 240.5)
    assert 0.05 < (ds.queries[0].load_depth() > 0).mean() <= 1


def test_fused_cloud_agrees_with_held_out_query_depth(realdata_dataset):
    ds = load_dataset(realdata_dataset, load_points=True)
    xyz = ds.cloud.xyz
    assert 200_000 < len(xyz) < 5_000_000
    queries = ds.queries[::10]
    res = [depth_residuals(xyz, q.camera, q.pose, q.load_depth()) for q in queries]
    for q, r in zip(queries, res):
        assert len(r) > 50_000, f"{q.name}: cloud covers only {len(r)} pixels"
        assert np.median(np.abs(r)) < 0.03, f"{q.name}: median |dz| {np.median(np.abs(r)):.3f} m"
    pooled = np.concatenate(res)
    assert np.median(np.abs(pooled)) < 0.03
    assert abs(np.median(pooled)) < 0.01
    # The check discriminates: the same cloud under an inverted pose misses by decimetres.
    q = queries[0]
    wrong = depth_residuals(xyz, q.camera, q.pose.inverse(), q.load_depth())
    assert len(wrong) == 0 or np.median(np.abs(wrong)) > 0.2


def test_neighbour_fusion_is_centimetre_consistent(realdata_raw):
    """Conventions pinned tightly on real data: a cloud fused from a frame's close neighbours
    (never from the frame itself) reproduces that frame's depth to about a centimetre."""
    frames = find_frames(realdata_raw)
    camera = read_intrinsics(realdata_raw / INTRINSICS_FILE, 640, 480)
    rays = pixel_rays(camera)
    for centre in (55, 255, 455):
        grid = VoxelGrid(0.01)
        for i in (centre - 2, centre - 1, centre + 1, centre + 2):
            depth = read_depth_mm(frames[i].depth_path, camera.size)
            xyz, _ = backproject(depth, rays, read_pose(frames[i].pose_path), 4.0)
            grid.add(xyz, np.zeros((len(xyz), 3), np.uint8))
        xyz, _ = grid.points()
        f = frames[centre]
        depth = read_depth_mm(f.depth_path, camera.size) / 1000.0
        r = depth_residuals(xyz, camera, read_pose(f.pose_path), depth)
        assert len(r) > 50_000
        assert np.median(np.abs(r)) < 0.015, f"{f.name}: median |dz| {np.median(np.abs(r)):.4f} m"
