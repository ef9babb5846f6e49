"""Loading and validating the native dataset format, and the CLI's error contract."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.cli import main
from limloc.cloud import load_cloud, save_cloud
from limloc.dataset import DatasetWriter, load_dataset, summary
from limloc.errors import LimlocError

CAM = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))


def make_dataset(root: Path, n_ref: int = 3, n_query: int = 2, depth: bool = True) -> Path:
    rng = np.random.default_rng(0)
    with DatasetWriter(root) as w:
        for split, n in (("reference", n_ref), ("query", n_query)):
            for i in range(n):
                name = f"seq/img{i:02d}.png"
                img = rng.integers(0, 255, (CAM.height, CAM.width, 3), dtype=np.uint8)
                cv2.imwrite(str(w.image_path(split, name)), img)
                pose = Pose(np.eye(3), [0.1 * i, 0, 0])
                w.add_view(split, name, CAM, pose)
                if depth:
                    w.write_depth(split, name, np.full((CAM.height, CAM.width), 2.0, np.float32))
        save_cloud(w.cloud_path(), rng.normal(size=(100, 3)) + [0, 0, 3], rng.integers(0, 255, (100, 3)))
        w.commit()
    return root


def edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_load_valid_dataset(tmp_path):
    ds = load_dataset(make_dataset(tmp_path / "ds"), load_points=True)
    assert len(ds.references) == 3 and len(ds.queries) == 2
    assert ds.references[0].name == "seq/img00.png"
    assert ds.has_depth and ds.has_query_gt
    assert len(ds.cloud) == 100 and ds.cloud.rgb is not None
    np.testing.assert_allclose(ds.references[2].pose.center, [-0.2, 0, 0], atol=1e-12)
    d = ds.references[0].load_depth()
    assert d.dtype == np.float32 and np.allclose(d, 2.0)
    s = summary(ds)
    assert s["reference_images"] == 3 and s["cloud_points"] == 100 and s["camera_models"] == ["PINHOLE"]


def test_writer_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        with DatasetWriter(out) as w:
            w.add_view("reference", "a.png", CAM, Pose.identity())
            raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_writer_refuses_existing_output(tmp_path):
    out = make_dataset(tmp_path / "ds")
    with pytest.raises(LimlocError, match="exists"):
        DatasetWriter(out)


BAD_CASES = {
    "missing intrinsics": (lambda r: (r / "reference/intrinsics.json").unlink(), "intrinsics.json: file not found"),
    "malformed json": (lambda r: (r / "reference/extrinsics.json").write_text("{ nope"), "malformed JSON"),
    "truncated json": (
        lambda r: (r / "reference/intrinsics.json").write_text((r / "reference/intrinsics.json").read_text()[:40]),
        "malformed JSON",
    ),
    "json not an object": (lambda r: (r / "reference/intrinsics.json").write_text("[1, 2]"), "expected a JSON object"),
    "unknown model": (
        lambda r: edit_json(r / "reference/intrinsics.json", lambda d: d["seq/img00.png"].update(model="FOO")),
        "unknown camera model 'FOO'",
    ),
    "wrong param count": (
        lambda r: edit_json(r / "reference/intrinsics.json", lambda d: d["seq/img00.png"].update(params=[1, 2])),
        "needs 4 params",
    ),
    "missing field": (
        lambda r: edit_json(r / "reference/intrinsics.json", lambda d: d["seq/img01.png"].pop("width")),
        "missing field 'width'",
    ),
    "image absent": (lambda r: (r / "reference/images/seq/img01.png").unlink(), "img01.png: image listed in intrinsics.json is missing"),
    "image size mismatch": (
        lambda r: edit_json(r / "reference/intrinsics.json", lambda d: d["seq/img00.png"].update(width=65)),
        "image is 64x48 but intrinsics.json says 65x48",
    ),
    "pose missing": (
        lambda r: edit_json(r / "reference/extrinsics.json", lambda d: d.pop("seq/img02.png")),
        "no pose for image 'seq/img02.png'",
    ),
    "non-orthonormal pose": (
        lambda r: edit_json(
            r / "reference/extrinsics.json",
            lambda d: d["seq/img00.png"].update(world_from_cam=[[1.1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ),
        "rotation is not orthonormal",
    ),
    "reflection pose": (
        lambda r: edit_json(
            r / "reference/extrinsics.json",
            lambda d: d["seq/img00.png"].update(world_from_cam=[[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ),
        "rotation is not orthonormal",
    ),
    "nan pose": (
        lambda r: edit_json(
            r / "reference/extrinsics.json",
            lambda d: d["seq/img00.png"].update(world_from_cam=[[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ),
        "NaN or infinite",
    ),
    "pose shape": (
        lambda r: edit_json(r / "reference/extrinsics.json", lambda d: d["seq/img00.png"].update(world_from_cam=[[1, 0, 0]])),
        "expected 4x4",
    ),
    "pose without intrinsics": (
        lambda r: edit_json(r / "reference/extrinsics.json", lambda d: d.update({"ghost.png": d["seq/img00.png"]})),
        "'ghost.png' has a pose but no intrinsics",
    ),
    "no cloud": (lambda r: (r / "pointcloud.ply").unlink(), "no pointcloud.ply"),
    "corrupt image": (lambda r: (r / "reference/images/seq/img00.png").write_bytes(b"not a png"), "unreadable image"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_is_one_line_error(tmp_path, case):
    root = make_dataset(tmp_path / "ds")
    corrupt, message = BAD_CASES[case]
    corrupt(root)
    with pytest.raises(LimlocError) as err:
        load_dataset(root, load_points=True)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((3, 3)), "need at least 4"),
        (np.array([[0, 0, 0], [1, 1, 1], [np.nan, 0, 0], [2, 2, 2], [3, 3, 3.0]]), "NaN or infinite"),
        (np.array([[0, 0, 0], [1, 1, 1], [np.inf, 0, 0], [2, 2, 2], [3, 3, 3.0]]), "NaN or infinite"),
    ],
)
def test_bad_clouds(tmp_path, points, message):
    import open3d as o3d

    path = tmp_path / "c.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    with pytest.raises(LimlocError, match=message):
        load_cloud(path)


def test_ply_colours_read_back_as_written(tmp_path):
    """uint8 colours come back as they are; float ones in [0, 1] are scaled, rounded and clipped."""
    from limloc.cloud import read_ply

    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(64, 3))
    rgb = rng.integers(0, 256, (64, 3)).astype(np.uint8)
    save_cloud(tmp_path / "c.ply", xyz, rgb)
    got_xyz, got_rgb = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(got_xyz, xyz)
    assert got_rgb.dtype == np.uint8 and got_rgb.flags.c_contiguous
    np.testing.assert_array_equal(got_rgb, rgb)
    floats = rng.random((64, 3))
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 64\nproperty double x\nproperty double y\n"
              "property double z\nproperty float red\nproperty float green\nproperty float blue\nend_header\n")
    rows = np.empty(64, [("xyz", "<f8", 3), ("rgb", "<f4", 3)])
    rows["xyz"], rows["rgb"] = xyz, floats
    (tmp_path / "f.ply").write_bytes(header.encode() + rows.tobytes())
    _, got = read_ply(tmp_path / "f.ply")
    np.testing.assert_array_equal(got, np.round((floats.astype(np.float32) * 255.0).astype(np.float64)).astype(np.uint8))


def test_cloud_formats(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(50, 3))
    save_cloud(tmp_path / "a.ply", xyz)
    np.testing.assert_allclose(load_cloud(tmp_path / "a.ply").xyz, xyz)
    with pytest.raises(LimlocError, match="unsupported cloud format"):
        (tmp_path / "a.xyz").write_text("1 2 3\n")
        load_cloud(tmp_path / "a.xyz")
    with pytest.raises(LimlocError, match="not found"):
        load_cloud(tmp_path / "missing.ply")


def test_las_cloud(tmp_path):
    import laspy

    xyz = np.random.default_rng(0).uniform(-5, 5, size=(40, 3))
    las = laspy.create(point_format=2)
    las.header.scales = [0.0001] * 3
    las.x, las.y, las.z = xyz.T
    las.write(str(tmp_path / "c.las"))
    np.testing.assert_allclose(load_cloud(tmp_path / "c.las").xyz, xyz, atol=1e-4)


def test_query_without_ground_truth(tmp_path):
    root = make_dataset(tmp_path / "ds")
    (root / "query/extrinsics.json").unlink()
    ds = load_dataset(root)
    assert len(ds.queries) == 2 and all(q.pose is None for q in ds.queries)
    assert not ds.has_query_gt


def test_cli_info_and_exit_code(tmp_path, capsys):
    root = make_dataset(tmp_path / "ds")
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "reference images 3" in out and "cloud points     100" in out
    (root / "reference/intrinsics.json").write_text("{")
    assert main(["info", str(root)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "malformed JSON" in err and "\n" not in err


def test_cli_subprocess_has_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "limloc.cli", "info", str(tmp_path / "nope")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "dataset directory not found" in r.stderr


def test_depth_maps_read_as_opencv_decodes_them(tmp_path):
    """16-bit depth (PNG, big-endian TIFF) comes out as OpenCV decodes the file, all 16 bits; a 32-bit
    integer image is refused as not 16 bits."""
    import cv2
    from PIL import Image

    from limloc.images import read_depth_png

    depth = np.random.default_rng(3).integers(0, 65536, (37, 53)).astype(np.uint16)
    depth[0, :3] = (0, 255, 65535)
    png = tmp_path / "d.png"
    cv2.imwrite(str(png), depth)
    tif = tmp_path / "d.tif"
    Image.frombytes("I;16B", (53, 37), depth.astype(">u2").tobytes()).save(tif)
    assert Image.open(tif).mode == "I;16B"
    for path in (png, tif):
        got = read_depth_png(path, expect_size=(53, 37))
        assert got.dtype == np.uint16 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, cv2.imread(str(path), cv2.IMREAD_ANYDEPTH))
        np.testing.assert_array_equal(got, depth)
    wide = tmp_path / "d32.tif"
    Image.fromarray(depth.astype(np.int32) + 70000).save(wide)
    with pytest.raises(LimlocError, match="d32.tif: unreadable depth map"):
        read_depth_png(wide)
