"""The bad-input catalogue at the command line: exit 2, one ``error: ...`` line naming the file,
no traceback, nothing written. Degenerate but loadable data (duplicate or planar clouds, cameras at
a point or outside the cloud, an image without keypoints) gives a defined result instead.

Every case runs on a copy of one tiny rendered dataset (3 references, 2 queries, 160x120).
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from limloc import checks
from limloc.camera import Camera
from limloc.cli import main
from limloc.mapio import MAP_FORMAT_VERSION
from limloc.synthetic import look_at, make_room_scene, write_scene_dataset

CAM = Camera("PINHOLE", 160, 120, (125.0, 125.0, 80.0, 60.0))
REF0 = "ref_000.jpg"


def make_tiny_dataset(out: Path) -> Path:
    """A rendered room (textured, so SIFT finds keypoints) with a 6 cm cloud."""
    scene = make_room_scene(seed=3, mezzanine=False, clutter=False)
    refs = [look_at([1.2, 1.0 + 0.25 * i, 1.5], [3.0, 2.0 + 0.3 * i, 1.0]) for i in range(3)]
    queries = [look_at([1.25, 1.2, 1.45], [3.0, 2.3, 1.05]), look_at([1.3, 1.5, 1.5], [3.0, 2.6, 1.0])]
    return write_scene_dataset(out, scene, refs, queries, CAM, cloud_spacing=0.06, supersample=1)


@pytest.fixture
def ds(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "ds"))


# ---------------------------------------------------------------------------- corruptions


def edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def set_pose(r: Path, matrix, split: str = "reference", name: str = REF0) -> None:
    edit_json(r / split / "extrinsics.json", lambda d: d[name].update(world_from_cam=matrix))


def set_pose_text(r: Path, literal: str) -> None:
    """A pose written as raw JSON text (for literals json.dumps cannot produce)."""
    path = r / "reference" / "extrinsics.json"
    data = json.loads(path.read_text())
    data[REF0] = {"world_from_cam": "@POSE@"}
    path.write_text(json.dumps(data).replace('"@POSE@"', literal))


def write_ply(path: Path, xyz: np.ndarray) -> None:
    """A binary PLY of any points, NaN and inf included (save_cloud refuses those)."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}", "property double x",
              "property double y", "property double z", "end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode() + np.asarray(xyz, "<f8").tobytes())


def cloud_xyz(r: Path) -> np.ndarray:
    from limloc.cloud import load_cloud

    return load_cloud(r / "pointcloud.ply").xyz


def tiled(r: Path, corrupt=None) -> None:
    """The dataset's cloud as a tile store (pointcloud.tiles in place of pointcloud.ply), then
    ``corrupt(store)``."""
    from limloc.tiles import write_store

    write_store([r / "pointcloud.ply"], r / "pointcloud.tiles", tile_size=1.0)
    (r / "pointcloud.ply").unlink()
    if corrupt is not None:
        corrupt(r / "pointcloud.tiles")


def first_tile(store: Path, suffix: str = ".xyz") -> Path:
    return sorted(store.glob(f"*{suffix}"))[0]


def move_a_point_out(store: Path) -> None:
    f = first_tile(store)
    xyz = np.fromfile(f, "<f8").reshape(-1, 3)
    xyz[0] += 5.0  # five tiles away, outside the bounds index.json records
    xyz.tofile(f)


def nan_in_a_tile(store: Path) -> None:
    f = first_tile(store)
    xyz = np.fromfile(f, "<f8").reshape(-1, 3)
    xyz[len(xyz) // 2, 1] = np.nan  # inside the row order: the tile's bounds alone see it
    xyz.tofile(f)


def replace_image(r: Path, img: np.ndarray, name: str = REF0) -> None:
    # PNG bytes under the .jpg name: both readers sniff the content, not the suffix.
    ok, buf = cv2.imencode(".png", img)
    assert ok
    (r / "reference" / "images" / name).write_bytes(buf.tobytes())


def png_header_only(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)) + chunk(b"IEND", b"")


def long_name(r: Path) -> None:
    for f in ("intrinsics.json", "extrinsics.json"):
        edit_json(r / "reference" / f, lambda d: d.update({"x" * 300 + ".jpg": d[REF0]}))


def _unreadable(r: Path) -> None:
    # Running as root defeats chmod 000; a read that fails with EIO is the same failure.
    p = r / "reference" / "intrinsics.json"
    p.unlink()
    p.symlink_to("/proc/self/mem")


def bug(reason: str, raises: type[BaseException]):
    """A known bug: the named exception escapes instead of a LimlocError (strict: un-xfail when fixed)."""
    return pytest.mark.xfail(strict=True, raises=raises, reason=reason)


def truncate_file(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def write_pil(path: Path, image, **save) -> None:
    image.save(path, format="JPEG", **save)


def sixteen_bit_image(r: Path) -> None:
    ok, buf = cv2.imencode(".png", np.full((CAM.height, CAM.width, 3), 40_000, np.uint16))
    assert ok
    (r / "reference" / "images" / REF0).write_bytes(buf.tobytes())


def cmyk_image(r: Path) -> None:
    from PIL import Image

    write_pil(r / "reference" / "images" / REF0, Image.new("CMYK", CAM.size, (10, 20, 30, 0)))


def exif_rotated_image(r: Path) -> None:
    from PIL import Image

    path = r / "reference" / "images" / REF0
    with Image.open(path) as im:
        rgb = im.convert("RGB")
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    write_pil(path, rgb, exif=exif)


def write_depth(r: Path, depth: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", depth)
    assert ok
    (r / "reference" / "depth" / (REF0 + ".png")).write_bytes(buf.tobytes())


# check id (limloc.checks.CHECKS): the corruption of a copy of the tiny dataset that it catches.
CORRUPT = {
    "intrinsics-missing": lambda r: (r / "reference/intrinsics.json").unlink(),
    "intrinsics-directory": lambda r: ((r / "reference/intrinsics.json").unlink(), (r / "reference/intrinsics.json").mkdir()),
    "intrinsics-unreadable": _unreadable,
    "intrinsics-binary": lambda r: (r / "reference/intrinsics.json").write_bytes(b"\xff\xfe\x00\x81garbage"),
    "intrinsics-truncated": lambda r: truncate_file(r / "reference/intrinsics.json", 0.1),
    "extrinsics-malformed": lambda r: (r / "reference/extrinsics.json").write_text("{ nope"),
    "query-intrinsics-truncated": lambda r: truncate_file(r / "query/intrinsics.json", 0.1),
    "image-name-too-long": long_name,
    "camera-model-unknown": lambda r: edit_json(r / "reference/intrinsics.json", lambda d: d[REF0].update(model="FISHEYE_9000")),
    "camera-params-not-numbers": lambda r: edit_json(r / "reference/intrinsics.json",
                                                     lambda d: d[REF0].update(params=["a", None, 1, 2])),
    "camera-params-huge": lambda r: (r / "reference/intrinsics.json").write_text(
        (r / "reference/intrinsics.json").read_text().replace("125.0", "1" + "0" * 400, 1)),
    "pose-not-orthonormal": lambda r: set_pose(r, [[1.2, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1], [0, 0, 0, 1]]),
    "pose-nan": lambda r: set_pose(r, [[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
    "pose-infinite": lambda r: set_pose(r, [[1, 0, 0, float("inf")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
    "pose-strings": lambda r: set_pose(r, [["a"] * 4] * 4),
    "pose-huge": lambda r: set_pose_text(r, "[[1, 0, 0, 1%s], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]" % ("0" * 400)),
    "query-pose-not-orthonormal": lambda r: set_pose(r, [[2, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1], [0, 0, 0, 1]],
                                                     "query", "query_000.jpg"),
    "image-missing": lambda r: (r / "reference/images" / REF0).unlink(),
    "image-wrong-size": lambda r: replace_image(r, np.full((60, 80, 3), 128, np.uint8)),
    "image-not-an-image": lambda r: (r / "reference/images" / REF0).write_bytes(b"not an image"),
    "image-200-mpx": lambda r: (r / "reference/images" / REF0).write_bytes(png_header_only(20000, 10000)),
    "image-16-bit": sixteen_bit_image,
    "image-cmyk": cmyk_image,
    "image-exif-rotated": exif_rotated_image,
    "image-truncated": lambda r: truncate_file(r / "reference/images" / REF0),
    "query-image-truncated": lambda r: truncate_file(r / "query/images/query_000.jpg"),
    "depth-truncated": lambda r: truncate_file(r / "reference/depth" / (REF0 + ".png")),
    "depth-8-bit": lambda r: write_depth(r, np.full((CAM.height, CAM.width), 20, np.uint8)),
    "depth-wrong-size": lambda r: write_depth(r, np.full((12, 16), 2000, np.uint16)),
    "cloud-missing": lambda r: (r / "pointcloud.ply").unlink(),
    "cloud-garbage": lambda r: (r / "pointcloud.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01"),
    "cloud-truncated": lambda r: (r / "pointcloud.ply").write_bytes((r / "pointcloud.ply").read_bytes()[:2000]),
    "cloud-nan": lambda r: write_ply(r / "pointcloud.ply", np.r_[cloud_xyz(r), [[np.nan, 0, 0]]]),
    "cloud-infinite": lambda r: write_ply(r / "pointcloud.ply", np.r_[cloud_xyz(r), [[0, np.inf, 0]]]),
    "cloud-empty": lambda r: write_ply(r / "pointcloud.ply", np.zeros((0, 3))),
    "cloud-single-point": lambda r: write_ply(r / "pointcloud.ply", np.array([[3.0, 2.0, 1.0]])),
    "tiles-index-malformed": lambda r: tiled(r, lambda s: truncate_file(s / "index.json", 0.3)),
    "tiles-index-points": lambda r: tiled(r, lambda s: edit_json(s / "index.json", lambda d: d.update(points=7))),
    "tiles-tile-missing": lambda r: tiled(r, lambda s: first_tile(s).unlink()),
    "tiles-tile-truncated": lambda r: tiled(r, lambda s: truncate_file(first_tile(s), 0.7)),
    "tiles-outside": lambda r: tiled(r, move_a_point_out),
    "tiles-nan": lambda r: tiled(r, nan_in_a_tile),
    "tiles-index-spacing": lambda r: tiled(r, lambda s: edit_json(s / "index.json", lambda d: d.update(spacing="abc"))),
    "tiles-index-count": lambda r: tiled(r, lambda s: edit_json(s / "index.json",
                                                                lambda d: d["tiles"][0].update(count=d["tiles"][0]["count"] + 0.5))),
    "tiles-few-points": lambda r: (write_ply(r / "pointcloud.ply", np.array([[3.0, 2.0, 1.0], [3.5, 2.0, 1.0],
                                                                             [3.0, 2.5, 1.0]])), tiled(r)),
    "cloud-and-tiles": lambda r: (tiled(r), write_ply(r / "pointcloud.ply", np.array([[3.0, 2.0, 1.0]] * 5))),
}


def test_every_check_has_its_bad_input_and_the_docs_list_them():
    assert set(CORRUPT) == {c.id for c in checks.CHECKS}
    doc = (Path(__file__).resolve().parents[1] / "docs" / "input-checks.md").read_text()
    assert checks.markdown_tables() in doc, "docs/input-checks.md: regenerate its tables (python -m limloc.checks)"


def listing(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def assert_fails_cleanly(argv: list[str], capfd, out: Path, expect: str, run=main) -> str:
    """Exit 2, exactly one stderr line 'error: ...' containing expect, and out left absent."""
    before = listing(out.parent)
    rc = run(argv)
    captured = capfd.readouterr()
    err_lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert rc == 2, captured
    assert "Traceback" not in captured.err
    assert len(err_lines) == 1, err_lines
    assert err_lines[0].startswith("error: ") and expect in err_lines[0], err_lines[0]
    assert not out.exists()
    # No temporary sibling (".map.partial", ".out.json.tmp123") left behind either.
    assert listing(out.parent) == before
    return err_lines[0]


def argv_for(command: str, ds: Path, work: Path, map_dir: Path | None) -> tuple[list[str], Path]:
    """The command line of ``command`` reading dataset ``ds`` (and the map), and its output."""
    out = {"info": None, "validate": None, "view": None, "build-map": "map", "reduce": "reduce.json",
           "triangulate": "tri", "localize": "loc", "evaluate": "ev", "qa": "qa", "refine-poses": "rp"}[command]
    out = work / (out or "none")
    argv = {
        "info": ["info", str(ds)],
        "validate": ["validate", str(ds), "--no-visibility"],
        "build-map": ["build-map", str(ds), str(out), "--quiet"],
        "reduce": ["reduce", str(ds), str(out), "--quiet"],
        "triangulate": ["triangulate", str(ds), str(out), "--quiet"],
        "localize": ["localize", str(map_dir), str(ds), str(out), "--quiet"],
        "evaluate": ["evaluate", str(ds), str(out), "--methods", "limloc", "--max-keypoints", "300", "--quiet"],
        "qa": ["qa", str(map_dir), str(ds), str(out), "--quiet"],
        "refine-poses": ["refine-poses", str(ds), str(out), "--quiet"],
        "view": ["view", str(ds), "--map", str(map_dir), "--port", str(free_port()), "--cache-dir", str(work / "cache")],
    }[command]
    return argv, out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_bounded(argv: list[str], timeout: float = 120.0) -> int:
    """main(argv), failing the test instead of hanging when a command that should refuse its input
    starts serving (the viewer) or runs on."""
    import threading

    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(argv)), daemon=True)
    t.start()
    t.join(timeout)
    assert rc, f"{argv[0]} did not refuse its input within {timeout:.0f} s"
    return rc[0]


@pytest.mark.parametrize("check, command", [pytest.param(c, cmd, id=f"{cmd}-{c.id}") for c, cmd in checks.pairs()])
def test_bad_dataset(check, command, ds, pristine_map, tmp_path, capfd):
    CORRUPT[check.id](ds)
    work = tmp_path / "work"
    work.mkdir()
    argv, out = argv_for(command, ds, work, pristine_map)
    assert_fails_cleanly(argv, capfd, out, check.message, run=run_bounded if command == "view" else main)


def test_subprocess_has_no_traceback(ds, tmp_path):
    """The same contract through the installed entry point (process-level stderr)."""
    edit_json(ds / "reference/intrinsics.json", lambda d: d[REF0].update(model="NOPE"))
    r = subprocess.run([sys.executable, "-m", "limloc.cli", "build-map", str(ds), str(tmp_path / "m"), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == [lines[0]] and lines[0].startswith("error: ") and "unknown camera model 'NOPE'" in lines[0]
    assert not (tmp_path / "m").exists() and not (tmp_path / ".m.partial").exists()


# ---------------------------------------------------------------------------- degenerate data


def dup_cloud(r: Path) -> None:
    xyz = cloud_xyz(r)
    write_ply(r / "pointcloud.ply", np.r_[xyz, xyz[::3]])


def planar_cloud(r: Path) -> None:
    g = np.arange(0.0, 6.0, 0.05)
    x, y = np.meshgrid(g, g[g < 4.0])
    write_ply(r / "pointcloud.ply", np.c_[x.ravel(), y.ravel(), np.zeros(x.size)])


def collinear_cloud(r: Path) -> None:
    t = np.linspace(0, 1, 400)
    write_ply(r / "pointcloud.ply", np.c_[1.2 + 1.8 * t, 1.0 + t, 1.5 - 0.5 * t] + [0.5, 0.3, 0.0] * t[:, None])


def point_at_camera(r: Path) -> None:
    centre = np.array(json.loads((r / "reference/extrinsics.json").read_text())[REF0]["world_from_cam"])[:3, 3]
    write_ply(r / "pointcloud.ply", np.r_[cloud_xyz(r), [centre]])


def camera_outside(r: Path) -> None:
    m = np.array(json.loads((r / "reference/extrinsics.json").read_text())[REF0]["world_from_cam"])
    m[:3, 3] += [500.0, 0, 0]
    set_pose(r, m.tolist())


def cloud_behind(r: Path) -> None:
    # Outside the room's west wall, facing further west: the whole cloud is behind it.
    set_pose(r, look_at([-1.0, 2.0, 1.5], [-3.0, 2.0, 1.5]).world_from_cam().tolist())


def grey_image(r: Path) -> None:
    replace_image(r, np.full((CAM.height, CAM.width, 3), 128, np.uint8))


# name: (corruption, validate warning fragment)
DEGENERATE = {
    "duplicate points": (dup_cloud, "exact duplicates"),
    "planar cloud": (planar_cloud, "planar"),
    "collinear cloud": (collinear_cloud, "collinear"),
    "point at a camera centre": (point_at_camera, "of the camera centre"),
    "camera outside the cloud": (camera_outside, "outside the cloud's bounding box"),
    "cloud behind the camera": (cloud_behind, "behind the camera"),
    "uniform grey image": (grey_image, "image is uniform"),
}


@pytest.mark.parametrize("case", sorted(DEGENERATE))
def test_degenerate_data_builds_a_valid_map(case, ds, tmp_path, capfd):
    from limloc.mapio import load_map
    from limloc.validate import validate_dataset

    corrupt, warning = DEGENERATE[case]
    corrupt(ds)
    report = validate_dataset(ds)
    assert report.errors == [], report.errors
    assert any(warning in w for w in report.warnings), report.warnings
    assert main(["info", str(ds)]) == 0
    out = tmp_path / "map"
    rc = main(["build-map", str(ds), str(out), "--quiet", "--max-keypoints", "300"])
    captured = capfd.readouterr()
    assert rc == 0, captured.err
    assert "Traceback" not in captured.err
    rmap = load_map(out)  # validates the points2D / keypoints invariant
    stats = json.loads((out / "stats.json").read_text())
    assert set(stats["images"]) == set(rmap.names) == {"ref_000.jpg", "ref_001.jpg", "ref_002.jpg"}
    s0 = stats["images"][REF0]
    assert 0 <= s0["lifted"] <= s0["keypoints"] and 0 <= s0["visible_points"] <= s0["frustum_points"]
    if case == "uniform grey image":
        assert s0["keypoints"] == 0 and s0["lifted"] == 0
        assert len(rmap.point3d_ids(REF0)) == 0
        assert stats["images"]["ref_001.jpg"]["keypoints"] > 0
    if case in ("camera outside the cloud", "cloud behind the camera"):
        assert s0["frustum_points"] == 0 and s0["lifted"] == 0


def test_reduce_with_a_keypointless_image(ds, tmp_path, capfd):
    grey_image(ds)
    out = tmp_path / "reduce.json"
    rc = main(["reduce", str(ds), str(out)])
    captured = capfd.readouterr()
    assert rc == 0 and "Traceback" not in captured.err, captured.err
    report = json.loads(out.read_text())
    assert report["images"] == 3


# ---------------------------------------------------------------------------- corrupt maps


def _truncate(p: Path, keep: float = 0.5) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


def _drop_group(m: Path) -> None:
    import h5py

    with h5py.File(m / "features.h5", "a") as f:
        del f[REF0]


def _fewer_keypoints(m: Path) -> None:
    import h5py

    with h5py.File(m / "features.h5", "a") as f:
        g = f[REF0]
        kp, desc, sc = g["keypoints"][()], g["descriptors"][()], g["scores"][()]
        for k in ("keypoints", "descriptors", "scores"):
            del g[k]
        g["keypoints"], g["descriptors"], g["scores"] = kp[:-1], desc[:, :-1], sc[:-1]


def _nan_keypoints(m: Path) -> None:
    import h5py

    with h5py.File(m / "features.h5", "a") as f:
        f[REF0]["keypoints"][0, 0] = np.nan


def _other_dataset_map(m: Path) -> None:
    """The map of another dataset: its references renamed (model and features)."""
    import h5py
    import pycolmap

    rec = pycolmap.Reconstruction(str(m / "sfm"))
    for image in rec.images.values():
        image.name = "other_" + image.name
    rec.write_binary(str(m / "sfm"))
    with h5py.File(m / "features.h5", "a") as f:
        for name in list(f.keys()):
            f.move(name, "other_" + name)


# check id (limloc.checks.MAP_CHECKS): the corruption of a copy of the tiny dataset's map.
CORRUPT_MAP = {
    "map-missing": lambda m: shutil.rmtree(m),
    "map-features-missing": lambda m: (m / "features.h5").unlink(),
    "map-features-garbage": lambda m: (m / "features.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64),
    "map-features-truncated": lambda m: _truncate(m / "features.h5"),
    "map-features-image-missing": _drop_group,
    "map-features-count": _fewer_keypoints,
    "map-features-nan": _nan_keypoints,
    "map-sfm-missing": lambda m: shutil.rmtree(m / "sfm"),
    "map-sfm-empty": lambda m: [p.unlink() for p in (m / "sfm").iterdir()],
    "map-images-truncated": lambda m: _truncate(m / "sfm/images.bin"),
    "map-points-truncated": lambda m: _truncate(m / "sfm/points3D.bin", 0.7),
    "map-cameras-garbage": lambda m: (m / "sfm/cameras.bin").write_bytes(b"\xff" * 37),
    "map-images-padded": lambda m: (m / "sfm/images.bin").write_bytes((m / "sfm/images.bin").read_bytes() + b"\0" * 5),
    "map-stats-malformed": lambda m: (m / "stats.json").write_text("{"),
    "map-stats-extractor": lambda m: edit_json(m / "stats.json", lambda d: d["config"]["features"].update(name="nope")),
    "map-stats-features-type": lambda m: edit_json(m / "stats.json", lambda d: d["config"].update(features=[])),
    "map-stats-newer": lambda m: edit_json(m / "stats.json", lambda d: d.update(format_version=MAP_FORMAT_VERSION + 1)),
    "map-stats-version-type": lambda m: edit_json(m / "stats.json", lambda d: d.update(format_version="1")),
    "map-stats-max-keypoints": lambda m: edit_json(m / "stats.json",
                                                   lambda d: d["config"]["features"].update(max_keypoints=None)),
    "map-other-dataset": _other_dataset_map,
}


def test_every_map_check_has_its_bad_input():
    assert set(CORRUPT_MAP) == {c.id for c in checks.MAP_CHECKS}


def _qa_json(q: Path, edit) -> None:
    d = json.loads((q / "qa.json").read_text())
    edit(d)
    (q / "qa.json").write_text(json.dumps(d))


def _drop_scored(d: dict) -> None:
    n = d["worst"].pop()
    del d["images"][n]


def _residuals(q: Path, edit) -> None:
    with np.load(q / "residuals.npz") as z:
        arrays = {k: z[k].copy() for k in z.files}
    edit(arrays)
    np.savez(q / "residuals.npz", **arrays)


def _nan_arrow(a: dict) -> None:
    a["keypoints"] = np.vstack([a["keypoints"], [[np.nan, 1.0]]]).astype(np.float32)
    a["vectors"] = np.vstack([a["vectors"], [[0.0, 0.0]]]).astype(np.float32)
    a["offsets"][-1] += 1


def _unscored_arrows(a: dict) -> None:
    a["names"] = np.append(a["names"], "not-a-reference.jpg")
    a["offsets"] = np.append(a["offsets"], a["offsets"][-1])


CORRUPT_QA = {
    "qa-missing": lambda q: shutil.rmtree(q),
    "qa-json-missing": lambda q: (q / "qa.json").unlink(),
    "qa-json-malformed": lambda q: _truncate(q / "qa.json"),
    "qa-json-not-a-report": lambda q: _qa_json(q, lambda d: d.pop("images")),
    "qa-json-score": lambda q: _qa_json(q, lambda d: [e.update(consistency_px="1 px") for e in d["images"].values()]),
    "qa-other-map": lambda q: _qa_json(q, _drop_scored),
    "qa-residuals-missing": lambda q: (q / "residuals.npz").unlink(),
    "qa-residuals-truncated": lambda q: _truncate(q / "residuals.npz"),
    "qa-residuals-offsets": lambda q: _residuals(q, lambda a: a.update(offsets=a["offsets"][::-1].copy())),
    "qa-residuals-nan": lambda q: _residuals(q, _nan_arrow),
    "qa-residuals-unscored": lambda q: _residuals(q, _unscored_arrows),
}


def test_every_qa_check_has_a_case():
    assert set(CORRUPT_QA) == {c.id for c in checks.QA_CHECKS}


@pytest.fixture(scope="module")
def pristine_qa(pristine, pristine_map, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tinyqa") / "qa"
    assert main(["qa", str(pristine_map), str(pristine), str(out), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("check, command", [pytest.param(c, cmd, id=f"{cmd}-{c.id}")
                                            for c, cmd in checks.pairs(checks.QA_CHECKS)])
def test_corrupt_qa(check, command, pristine, pristine_map, pristine_qa, tmp_path, capfd):
    q = Path(shutil.copytree(pristine_qa, tmp_path / "qa"))
    CORRUPT_QA[check.id](q)
    work = tmp_path / "work"
    work.mkdir()
    argv = ["view", str(pristine), "--map", str(pristine_map), "--qa", str(q), "--port", str(free_port()),
            "--cache-dir", str(work / "cache")]
    assert_fails_cleanly(argv, capfd, work / "none", check.message, run=run_bounded)


def map_argv(command: str, m: Path, ds: Path, work: Path) -> tuple[list[str], Path]:
    out = work / ("loc" if command == "localize" else "qa" if command == "qa" else "none")
    return {
        "localize": ["localize", str(m), str(ds), str(out), "--quiet"],
        "qa": ["qa", str(m), str(ds), str(out), "--quiet"],
        "view": ["view", str(ds), "--map", str(m), "--port", str(free_port()), "--cache-dir", str(work / "cache")],
    }[command], out


@pytest.mark.parametrize("check, command", [pytest.param(c, cmd, id=f"{cmd}-{c.id}")
                                            for c, cmd in checks.pairs(checks.MAP_CHECKS)])
def test_corrupt_map(check, command, pristine, pristine_map, tmp_path, capfd):
    m = Path(shutil.copytree(pristine_map, tmp_path / "map"))
    CORRUPT_MAP[check.id](m)
    work = tmp_path / "work"
    work.mkdir()
    argv, out = map_argv(command, m, pristine, work)
    assert_fails_cleanly(argv, capfd, out, check.message, run=run_bounded if command == "view" else main)


def test_localize_without_queries(ds, pristine_map, tmp_path, capfd):
    shutil.rmtree(ds / "query")
    work = tmp_path / "work"
    work.mkdir()
    assert_fails_cleanly(["localize", str(pristine_map), str(ds), str(work / "loc")], capfd, work / "loc",
                         "no query images")


def test_localize_refuses_a_map_of_another_dataset(ds, pristine_map, tmp_path, capfd):
    """The map's images must be the dataset's references, with the same cameras."""
    # The same images, another camera for one of them: a map of another capture of the scene.
    edit_json(ds / "reference" / "intrinsics.json",
              lambda d: d[REF0].update(params=[d[REF0]["params"][0] * 1.01, *d[REF0]["params"][1:]]))
    work = tmp_path / "work"
    work.mkdir()
    assert_fails_cleanly(["localize", str(pristine_map), str(ds), str(work / "loc")], capfd, work / "loc",
                         "the map and the dataset do not belong together")


def test_localize_on_the_pristine_map(pristine, pristine_map, tmp_path, capfd):
    """The baseline the corrupt-map cases depart from: it works."""
    assert json.loads((pristine_map / "stats.json").read_text())["format_version"] == MAP_FORMAT_VERSION
    rc = main(["localize", str(pristine_map), str(pristine), str(tmp_path / "loc")])
    assert rc == 0, capfd.readouterr().err
    assert (tmp_path / "loc" / "results.txt").is_file()


@pytest.mark.parametrize("flags, expect", [
    (["--depth-confidence", "0.9"], "depth_confidence (--depth-confidence) is a setting of the learned matchers"),
    (["--width-confidence", "1.5"], "width_confidence must be -1 (off) or in (0, 1), got 1.5"),
])
@pytest.mark.parametrize("command", ["localize", "evaluate"])
def test_lightglue_settings_for_sift_features(command, flags, expect, pristine, pristine_map, tmp_path, capfd):
    """Early stopping or pruning asked of a run whose matcher is nearest neighbour: an error, not a no-op."""
    out = tmp_path / "out"
    argv = (["localize", str(pristine_map), str(pristine), str(out)] if command == "localize"
            else ["evaluate", str(pristine), str(out), "--methods", "limloc", "--quiet"]) + flags
    assert_fails_cleanly(argv, capfd, out, expect)
