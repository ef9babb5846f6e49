"""The RGB-D importer on small generated sequences with exactly known geometry."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from limloc.camera import Pose
from limloc.cli import main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.importers import RgbdImportConfig, import_rgbd
from limloc.importers.rgbd import (
    ROLE_OTHER,
    ROLE_QUERY,
    ROLE_REFERENCE,
    VoxelGrid,
    split_roles,
    voxel_keys,
)

W, H = 64, 48
# OpenCV convention (pixel centres at integers), as in 7-Scenes' camera-intrinsics.txt.
K = np.array([[50.0, 0, 31.0], [0, 52.0, 23.0], [0, 0, 1]])
WALL_Z = 2.0  # world plane z = 2 seen by every fused frame
COLOR = (200, 50, 10)  # RGB


def world_from_cam(x: float, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """(4, 4) camera at (x, 0, 0) looking along +z, turned by yaw (about y) and pitch (about x)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("yx", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    T[:3, 3] = [x, 0.1 * x, 0.0]
    return T


def pixel_grid() -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:H, 0:W]
    return u.ravel().astype(float), v.ravel().astype(float)


def plane_depth(T_wc: np.ndarray, plane_z: float) -> np.ndarray:
    """(H, W) camera-z depth of the world plane z = plane_z, computed with K directly."""
    u, v = pixel_grid()
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=1)
    dirs = rays @ T_wc[:3, :3].T
    s = (plane_z - T_wc[2, 3]) / dirs[:, 2]
    return np.where(s > 0, s, 0.0).reshape(H, W)


def exact_points(T_wc: np.ndarray, depth_mm: np.ndarray, max_depth: float = 4.0) -> np.ndarray:
    """World points of a depth map, back-projected with K (independently of the importer)."""
    u, v = pixel_grid()
    z = depth_mm.ravel() / 1000.0
    ok = (z > 0) & (z <= max_depth)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)[ok]
    return cam @ T_wc[:3, :3].T + T_wc[:3, 3]


def write_frame(folder: Path, index: int, T_wc: np.ndarray, depth_m: np.ndarray, color=COLOR, ext="png") -> np.ndarray:
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"frame-{index:06d}"
    img = np.empty((H, W, 3), np.uint8)
    img[:] = color
    cv2.imwrite(f"{stem}.color.{ext}", img[:, :, ::-1])
    mm = np.rint(depth_m * 1000).astype(np.uint16)
    cv2.imwrite(f"{stem}.depth.png", mm)
    np.savetxt(f"{stem}.pose.txt", T_wc)
    return mm


def write_intrinsics(folder: Path, k: np.ndarray = K) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / "camera-intrinsics.txt", k)


def make_sequence(folder: Path, n: int = 10, markers: dict[int, float] | None = None) -> dict[int, np.ndarray]:
    """n frames seeing the wall; ``markers`` maps frame positions to another plane's z instead.
    Returns the written uint16 depth per position."""
    write_intrinsics(folder)
    depths = {}
    for i in range(n):
        T = world_from_cam(0.1 * i, yaw_deg=-25 + 50 * i / max(n - 1, 1), pitch_deg=10 * (i % 3 - 1))
        z = (markers or {}).get(i, WALL_Z)
        depths[i] = write_frame(folder, 2 * i, T, plane_depth(T, z))
    return depths


def no_output(out: Path) -> bool:
    return not out.exists() and not any(out.parent.glob(f".{out.name}*"))


# ---------------------------------------------------------------------------- pure helpers


def test_split_roles_counts_and_offset():
    roles = split_roles(500, 10, 4)
    q = np.flatnonzero(roles == ROLE_QUERY)
    assert len(q) == 50 and (q % 10 == 5).all()
    assert (roles == ROLE_REFERENCE).sum() == 113
    assert (roles == ROLE_OTHER).sum() == 500 - 50 - 113
    # Every query lies strictly between two references.
    refs = np.flatnonzero(roles == ROLE_REFERENCE)
    assert all(refs.min() < i < refs.max() for i in q)
    assert not (split_roles(7, 0, 1) == ROLE_QUERY).any()
    assert (split_roles(7, 0, 1) == ROLE_REFERENCE).all()


def test_voxel_grid_merging_matches_one_shot():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-1, 1, (5000, 3))
    rgb = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    one = VoxelGrid(0.2)
    one.add(xyz, rgb)
    chunked = VoxelGrid(0.2, merge_rows=50)
    for a in range(0, 5000, 300):
        chunked.add(xyz[a : a + 300], rgb[a : a + 300])
    (p1, c1), (p2, c2) = one.points(), chunked.points()
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    np.testing.assert_array_equal(c1, c2)
    # One point per voxel, each inside its own voxel, equal to the mean of its members.
    keys = voxel_keys(p1, 0.2)
    assert len(np.unique(keys)) == len(p1)
    inv = np.searchsorted(keys, voxel_keys(xyz, 0.2))
    np.testing.assert_allclose(p1[inv[0]], xyz[inv == inv[0]].mean(axis=0))
    # min_samples keeps exactly the voxels with that many members.
    counts = np.bincount(inv, minlength=len(p1))
    kept, _ = one.points(min_samples=3)
    np.testing.assert_allclose(kept, p1[counts >= 3])


def test_config_validation():
    for bad in (dict(query_every=1), dict(query_every=-2), dict(reference_every=0), dict(voxel=0.0),
                dict(max_depth=float("nan")), dict(min_samples=0), dict(fusion="mesh"), dict(trunc_voxels=1.0),
                dict(trunc_voxels=float("inf")), dict(min_weight=0.5), dict(min_weight=float("nan"))):
        with pytest.raises(LimlocError):
            RgbdImportConfig(**bad)
    # The voxel defaults per fusion; an explicit one is kept.
    assert (RgbdImportConfig().fusion, RgbdImportConfig().voxel) == ("tsdf", 0.005)
    assert RgbdImportConfig(fusion="points").voxel == 0.01
    assert RgbdImportConfig(fusion="points", voxel=0.02).voxel == 0.02


# ---------------------------------------------------------------------------- import


def test_fused_points_are_exact_back_projections(tmp_path):
    """One frame, voxels much smaller than the pixel footprint: every depth pixel becomes one
    point, at the position back-projected with K in OpenCV convention and the file's pose."""
    src = tmp_path / "src"
    write_intrinsics(src)
    T = world_from_cam(0.3, yaw_deg=35, pitch_deg=-20)
    mm = write_frame(src, 0, T, plane_depth(T, WALL_Z))
    # Two frames total: with query_every=0 both are references and both are fused.
    T2 = world_from_cam(-0.2, yaw_deg=-30, pitch_deg=15)
    mm2 = write_frame(src, 2, T2, plane_depth(T2, WALL_Z))
    out = tmp_path / "ds"
    stats = import_rgbd(src, out, RgbdImportConfig(query_every=0, reference_every=1, voxel=1e-4, fusion="points"))
    assert stats["references"] == 2 and stats["queries"] == 0
    cloud = load_dataset(out).cloud
    expected = np.concatenate([exact_points(T, mm), exact_points(T2, mm2)])
    assert len(cloud) == len(expected)
    dist, _ = cKDTree(expected).query(cloud.xyz)
    assert dist.max() < 1e-6
    # And the geometry: all on the wall (the only error is the 1 mm depth quantisation).
    assert np.abs(cloud.xyz[:, 2] - WALL_Z).max() < 1e-3
    np.testing.assert_array_equal(np.unique(cloud.rgb, axis=0), [COLOR])


def test_split_fusion_and_ground_truth_depth(tmp_path):
    # 10 frames, query_every=5 -> queries at positions 2 and 7; the other 8 alternate
    # reference / fused-only. Queries and one fused-only frame see marker planes instead.
    src = tmp_path / "src"
    depths = make_sequence(src, 10, markers={2: 3.0, 7: 3.0, 4: 2.5})
    out = tmp_path / "ds"
    stats = import_rgbd(src, out, RgbdImportConfig(query_every=5, reference_every=2, voxel=0.01, fusion="points"))
    ds = load_dataset(out, load_points=True)
    names = lambda views: sorted(v.name for v in views)  # noqa: E731
    assert names(ds.queries) == ["frame-000004.color.png", "frame-000014.color.png"]
    assert names(ds.references) == [f"frame-{2 * i:06d}.color.png" for i in (0, 3, 5, 8)]
    assert stats["fused_frames"] == 8 and stats["frames"] == 10
    z = ds.cloud.xyz[:, 2]
    assert (np.abs(z - WALL_Z) < 1e-3).sum() > 100
    assert (np.abs(z - 2.5) < 1e-3).sum() > 100, "a fused-only frame must reach the cloud"
    assert not (np.abs(z - 3.0) < 0.1).any(), "a query's depth leaked into the cloud"
    assert (np.abs(z - WALL_Z) < 1e-3).sum() + (np.abs(z - 2.5) < 1e-3).sum() == len(z)
    # Ground-truth depth maps are copied bit for bit; poses are the files' poses.
    for v in ds.references + ds.queries:
        i = int(v.name[6:12]) // 2
        got = cv2.imread(str(v.depth_path), cv2.IMREAD_ANYDEPTH)
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, depths[i])
        T = np.loadtxt(src / v.name.replace(".color.png", ".pose.txt"))
        np.testing.assert_allclose(v.pose.matrix(), Pose.from_world_from_cam(T).matrix(), atol=1e-9)
        assert v.camera.model == "PINHOLE"
        assert v.camera.params == (50.0, 52.0, 31.5, 23.5)
        assert v.load_image().shape == (H, W, 3)
    meta = json.loads((out / "import.json").read_text())
    assert meta["importer"] == "rgbd" and meta["options"]["query_every"] == 5


def test_tsdf_cloud_lies_on_the_known_geometry(tmp_path):
    """Tilted, overlapping views of the wall: the TSDF zero crossing lies on it, about one point
    per voxel, with its colour. Measured: median |z - wall| 0.1 mm, max 6 mm (edges of single
    views, where the 4 cm pixel footprint makes depth a staircase); a principal point off by
    half a pixel (Open3D reads pixels by truncation) gives 0.9 mm and 11 mm."""
    src = tmp_path / "src"
    write_intrinsics(src)
    views = [(0.3, 12, -8), (-0.2, -12, 8), (0.0, 3, 10), (0.1, -5, -10)]
    for i, (x, yaw, pitch) in enumerate(views):
        T = world_from_cam(x, yaw_deg=yaw, pitch_deg=pitch)
        write_frame(src, 2 * i, T, plane_depth(T, WALL_Z))
    voxel = 0.02
    out = tmp_path / "ds"
    config = RgbdImportConfig(query_every=0, reference_every=1, voxel=voxel, fusion="tsdf", min_weight=1.0)
    stats = import_rgbd(src, out, config)
    cloud = load_dataset(out).cloud
    assert stats["cloud_points"] == len(cloud) > 10_000
    err = np.abs(cloud.xyz[:, 2] - WALL_Z)
    assert np.median(err) < 3e-4
    assert err.max() < 0.4 * voxel
    spacing, _ = cKDTree(cloud.xyz).query(cloud.xyz, k=2)
    assert np.median(spacing[:, 1]) <= voxel
    np.testing.assert_array_equal(np.unique(cloud.rgb, axis=0), [COLOR])
    # min_weight counts frames: four keeps the part every view saw, five nothing.
    all_four = import_rgbd(src, tmp_path / "ds4", replace(config, min_weight=4.0))["cloud_points"]
    assert 1000 < all_four < len(cloud) / 2
    assert np.abs(load_dataset(tmp_path / "ds4").cloud.xyz[:, 2] - WALL_Z).max() < 0.25 * voxel
    with pytest.raises(LimlocError, match="fused cloud has 0 points"):
        import_rgbd(src, tmp_path / "ds5", replace(config, min_weight=5.0))
    assert no_output(tmp_path / "ds5")


def test_tsdf_fuses_non_query_frames_only(tmp_path):
    # As test_split_fusion_and_ground_truth_depth: queries see a plane at z = 3, one fused-only
    # frame one at z = 2.5, the rest the wall. min_weight=1 keeps single-frame surfaces.
    src = tmp_path / "src"
    make_sequence(src, 10, markers={2: 3.0, 7: 3.0, 4: 2.5})
    out = tmp_path / "ds"
    voxel = 0.02
    config = RgbdImportConfig(query_every=5, reference_every=2, voxel=voxel, fusion="tsdf", min_weight=1.0)
    stats = import_rgbd(src, out, config)
    assert stats["fused_frames"] == 8
    z = load_dataset(out).cloud.xyz[:, 2]
    on_wall, on_marker = np.abs(z - WALL_Z) < voxel, np.abs(z - 2.5) < voxel
    assert on_wall.sum() > 500 and on_marker.sum() > 100, "a fused-only frame must reach the cloud"
    assert not (np.abs(z - 3.0) < 0.2).any(), "a query's depth leaked into the cloud"
    assert (on_wall | on_marker).all()
    assert json.loads((out / "import.json").read_text())["options"]["fusion"] == "tsdf"


def test_max_depth_and_invalid_depth(tmp_path):
    src = tmp_path / "src"
    write_intrinsics(src)
    T = world_from_cam(0.0, 0.0)
    d = plane_depth(T, WALL_Z)
    d[:, : W // 2] = 5.0  # left half beyond max_depth
    mm = write_frame(src, 0, T, d)
    raw = mm.copy()
    raw[0, -1] = 65535  # 7-Scenes' "no measurement"
    cv2.imwrite(str(src / "frame-000000.depth.png"), raw)
    out = tmp_path / "ds"
    import_rgbd(src, out, RgbdImportConfig(query_every=0, reference_every=1, voxel=1e-4, max_depth=4.0,
                                           fusion="points"))
    ds = load_dataset(out, load_points=True)
    assert len(ds.cloud) == H * (W - W // 2) - 1
    assert np.abs(ds.cloud.xyz[:, 2] - WALL_Z).max() < 1e-3
    gt = cv2.imread(str(ds.references[0].depth_path), cv2.IMREAD_ANYDEPTH)
    assert gt[0, -1] == 0 and gt[0, 0] == 5000


def test_sequence_subfolders_and_invalid_poses(tmp_path):
    src = tmp_path / "src"
    make_sequence(src / "seq-01", 4)
    make_sequence(src / "seq-02", 4)
    (src / "seq-01" / "camera-intrinsics.txt").unlink()
    (src / "seq-02" / "camera-intrinsics.txt").rename(src / "camera-intrinsics.txt")
    k2 = K.copy()
    k2[0, 0] = 60.0
    write_intrinsics(src / "seq-02", k2)  # a sequence's own file wins over the root's
    np.savetxt(src / "seq-02" / "frame-000006.pose.txt", np.full((4, 4), np.inf))
    out = tmp_path / "ds"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # Point fusion: seq-02's depth was written with seq-01's K, so its surfaces disagree.
        stats = import_rgbd(src, out, RgbdImportConfig(query_every=2, reference_every=1, fusion="points"))
    assert stats["skipped_invalid_pose"] == 1
    assert any("1 frame(s)" in str(w.message) for w in caught)
    ds = load_dataset(out)
    # Per sequence, positions 1 and 3 are queries.
    assert sorted(q.name for q in ds.queries) == [
        "seq-01/frame-000002.color.png", "seq-01/frame-000006.color.png", "seq-02/frame-000002.color.png",
    ]
    assert {v.name for v in ds.references} == {
        "seq-01/frame-000000.color.png", "seq-01/frame-000004.color.png",
        "seq-02/frame-000000.color.png", "seq-02/frame-000004.color.png",
    }
    assert ds.reference("seq-01/frame-000000.color.png").camera.params[0] == 50.0
    assert ds.reference("seq-02/frame-000000.color.png").camera.params[0] == 60.0


def test_cli_import_and_overwrite(tmp_path, capsys):
    src = tmp_path / "src"
    make_sequence(src, 6)
    out = tmp_path / "ds"
    args = ["import", "rgbd", str(src), str(out), "--query-every", "3", "--reference-every", "1"]
    assert main(args) == 0
    assert "4 references, 2 queries" in capsys.readouterr().out
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(args[:4] + ["--query-every", "0", "--overwrite"]) == 0
    assert len(load_dataset(out).queries) == 0
    tsdf = args + ["--fusion", "tsdf", "--voxel", "0.02", "--trunc-voxels", "3", "--min-weight", "2", "--overwrite"]
    assert main(tsdf) == 0
    options = json.loads((out / "import.json").read_text())["options"]
    assert (options["fusion"], options["trunc_voxels"], options["min_weight"]) == ("tsdf", 3.0, 2.0)
    with pytest.raises(SystemExit):
        main(args + ["--fusion", "mesh", "--overwrite"])


# ---------------------------------------------------------------------------- bad input


def _write_text(path: Path, text: str) -> None:
    path.write_text(text)


BAD_INPUTS = {
    "missing depth": (lambda s: (s / "frame-000004.depth.png").unlink(), "depth map missing"),
    "missing pose": (lambda s: (s / "frame-000004.pose.txt").unlink(), "pose file missing"),
    "short pose": (lambda s: _write_text(s / "frame-000004.pose.txt", "1 0 0\n0 1 0\n"), "expected 4x4"),
    "text in pose": (lambda s: _write_text(s / "frame-000004.pose.txt", "a " * 16), "non-numeric"),
    "non-orthonormal pose": (
        lambda s: np.savetxt(s / "frame-000004.pose.txt", np.diag([1.0, 2.0, 1.0, 1.0])), "not orthonormal"),
    "reflection pose": (
        lambda s: np.savetxt(s / "frame-000004.pose.txt", np.diag([1.0, 1.0, -1.0, 1.0])), "not orthonormal"),
    "missing intrinsics": (lambda s: (s / "camera-intrinsics.txt").unlink(), "intrinsics file not found"),
    "malformed intrinsics": (lambda s: _write_text(s / "camera-intrinsics.txt", "585 0 320"), "expected 3x3"),
    "skewed intrinsics": (lambda s: np.savetxt(s / "camera-intrinsics.txt", [[50, 1, 31], [0, 52, 23], [0, 0, 1]]),
                          "skew"),
    "depth size": (lambda s: cv2.imwrite(str(s / "frame-000004.depth.png"), np.ones((10, 10), np.uint16)),
                   "depth map is 10x10"),
    "depth dtype": (lambda s: cv2.imwrite(str(s / "frame-000004.depth.png"), np.ones((H, W), np.uint8)), "uint16"),
    "image size": (lambda s: cv2.imwrite(str(s / "frame-000008.color.png"), np.zeros((10, 10, 3), np.uint8)),
                   "image is 10x10"),
    "all poses invalid": (
        lambda s: [np.savetxt(p, np.full((4, 4), np.nan)) for p in s.glob("*.pose.txt")], "invalid"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_and_leaves_nothing(tmp_path, case):
    src = tmp_path / "src"
    make_sequence(src, 6)
    spoil, message = BAD_INPUTS[case]
    spoil(src)
    out = tmp_path / "ds"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(LimlocError, match=message) as e:
            import_rgbd(src, out, RgbdImportConfig(query_every=3, reference_every=1))
    assert "\n" not in str(e.value)
    assert str(src) in str(e.value)
    assert no_output(out)


def test_missing_dir_and_no_frames(tmp_path, capsys):
    out = tmp_path / "ds"
    with pytest.raises(LimlocError, match="not found"):
        import_rgbd(tmp_path / "nope", out)
    (tmp_path / "empty").mkdir()
    with pytest.raises(LimlocError, match="no frames found"):
        import_rgbd(tmp_path / "empty", out)
    assert main(["import", "rgbd", str(tmp_path / "empty"), str(out)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert no_output(out)
