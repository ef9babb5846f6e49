"""Import an E57 file (terrestrial laser scans and their photos) into the native format.

Read with ``pye57`` (its libE57Format bindings). What is used:

- ``data3D``: every scan's points (cartesian or spherical, invalid points dropped, colours kept
  when the scan has them) placed in the file's frame by the scan's pose, fused on a voxel grid
  (one mean point and colour per voxel) relative to a local origin by the first scan. A file with more
  than one scan needs a pose on each: scans in their own frames cannot be combined.
- ``images2D`` with a ``pinholeRepresentation`` (a JPEG or PNG blob, image size, focal length and
  pixel size in metres, principal point in pixels from the image corner as COLMAP counts it):
  reference images, named ``<image name>.jpg|png``, with the image's pose. E57 gives the pose of
  the camera frame in the file frame; the camera frame's axes are ``--camera-axes opencv`` (x
  right, y down, z toward the scene, the default) or ``opengl`` (x right, y up, looking along -z),
  as exporters differ. Spherical, cylindrical and visual-reference images are skipped with a
  warning naming them. ``--query-every N`` makes every Nth pinhole image a query (its pose is
  kept as ground truth).
- Photos kept outside the file: ``--images DIR --poses POSES.json``, POSES.json mapping each
  image name (relative to DIR) to its camera (``model``, ``width``, ``height``, ``params`` as in
  intrinsics.json) and ``world_from_cam`` (as in extrinsics.json).

Ignored: intensity, row/column indices, sensor metadata, the file's coordinate metadata.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera, Pose
from ..cloud import save_cloud
from ..dataset import DatasetWriter, check_image_name, link_or_copy, parse_camera, parse_pose, read_json
from ..errors import LimlocError
from ..geometry import local_origin
from ..images import image_size, read_image
from .rgbd import VoxelGrid

CAMERA_AXES = {
    # camera frame of the file -> ours (x right, y down, z toward the scene)
    "opencv": np.eye(3),
    "opengl": np.diag([1.0, -1.0, -1.0]),
}
IMAGE_BLOBS = (("jpegImage", ".jpg"), ("pngImage", ".png"))
OTHER_REPRESENTATIONS = ("sphericalRepresentation", "cylindricalRepresentation", "visualReferenceRepresentation")


@dataclass(frozen=True)
class E57ImportConfig:
    """voxel: fused cloud's voxel (m). query_every: every Nth image is a query (0: none).
    camera_axes: the axes of the file's camera frames (``opencv`` or ``opengl``)."""

    voxel: float = 0.01
    query_every: int = 0
    camera_axes: str = "opencv"

    def __post_init__(self):
        if not (self.voxel > 0 and np.isfinite(self.voxel)):
            raise LimlocError(f"voxel must be a positive number of metres, got {self.voxel}")
        if int(self.query_every) != self.query_every or self.query_every < 0:
            raise LimlocError(f"query_every must be a non-negative integer, got {self.query_every}")
        if self.camera_axes not in CAMERA_AXES:
            raise LimlocError(f"camera_axes must be one of {', '.join(CAMERA_AXES)}, got {self.camera_axes!r}")


def _open(path: Path):
    import pye57

    if not path.is_file():
        raise LimlocError(f"{path}: E57 file not found")
    try:
        return pye57.E57(str(path))
    except Exception as e:  # libE57 raises its own exception types with long texts
        raise LimlocError(f"{path}: not a readable E57 file ({_first_line(e)})") from e


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:160] if text else e.__class__.__name__


def _value(node, name: str, where: str, kind=float):
    if not node.isDefined(name):
        raise LimlocError(f"{where}: has no {name}")
    try:
        v = kind(node[name].value())
    except Exception as e:
        raise LimlocError(f"{where}: unreadable {name} ({_first_line(e)})") from e
    if kind is float and not np.isfinite(v):
        raise LimlocError(f"{where}: {name} is not finite")
    return v


def _pose_node(node, where: str) -> Pose | None:
    """The node's pose (local -> file frame) as a Pose of that transform, None without one."""
    if not node.isDefined("pose"):
        return None
    pose = node["pose"]
    q = np.array([1.0, 0, 0, 0])
    t = np.zeros(3)
    if pose.isDefined("rotation"):
        q = np.array([_value(pose["rotation"], k, f"{where} pose rotation") for k in "wxyz"])
    if pose.isDefined("translation"):
        t = np.array([_value(pose["translation"], k, f"{where} pose translation") for k in "xyz"])
    if np.linalg.norm(q) < 1e-9:
        raise LimlocError(f"{where}: pose rotation is a zero quaternion")
    return Pose.from_qvec_wxyz(q, t)


def scan_points(e57, path: Path):
    """Yield (pose or None, xyz (n, 3) float64 in the file's frame, rgb (n, 3) uint8 or None) for
    each scan of an open E57 file, placed by its pose (needed when there are several)."""
    n = e57.scan_count
    if n == 0:
        raise LimlocError(f"{path}: the E57 file has no scans (data3D is empty)")
    for i in range(n):
        where = f"{path}: scan {i}"
        header = e57.get_header(i)
        pose = _pose_node(header.node, where)
        if pose is None and n > 1:
            raise LimlocError(f"{where} has no pose; the {n} scans cannot be placed in one frame")
        try:
            data = e57.read_scan(i, colors=True, ignore_missing_fields=True, transform=False)
        except Exception as e:
            raise LimlocError(f"{where}: unreadable points ({_first_line(e)})") from e
        if "cartesianX" in data:
            xyz = np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1)
        elif "sphericalRange" in data:
            r, az, el = data["sphericalRange"], data["sphericalAzimuth"], data["sphericalElevation"]
            xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
        else:
            raise LimlocError(f"{where}: points have neither cartesian nor spherical coordinates")
        xyz = np.asarray(xyz, dtype=np.float64)
        ok = np.isfinite(xyz).all(axis=1)
        xyz = xyz[ok]
        if pose is not None:  # the scan's pose maps its local frame into the file's
            xyz = xyz @ pose.R.T + pose.t
        rgb = None
        if all(k in data for k in ("colorRed", "colorGreen", "colorBlue")):
            c = np.stack([data["colorRed"], data["colorGreen"], data["colorBlue"]], axis=1)[ok].astype(np.float64)
            if c.size and c.max() > 255:
                c = c * 255.0 / c.max()
            rgb = np.clip(np.rint(c), 0, 255).astype(np.uint8)
        yield pose, xyz, rgb


def read_scans(path: str | os.PathLike):
    """(xyz, rgb or None) of each scan of the E57 file at ``path`` (:func:`scan_points`)."""
    path = Path(path)
    e57 = _open(path)
    try:
        for _, xyz, rgb in scan_points(e57, path):
            yield xyz, rgb
    finally:
        e57.close()


def _scans(e57, path: Path, grid: VoxelGrid) -> tuple[dict, np.ndarray]:
    """Read every scan into the grid, relative to a local origin by the first scan; returns
    (stats, that origin)."""
    points, colored, origin = 0, 0, None
    for pose, xyz, rgb in scan_points(e57, path):
        if origin is None:  # the first scan's position fixes the fusion's local origin
            origin = local_origin(pose.t[None] if pose is not None else np.zeros((1, 3)))
        colored += rgb is not None
        grid.add(xyz - origin, rgb if rgb is not None else np.zeros((len(xyz), 3), np.uint8))
        points += len(xyz)
    return {"scans": e57.scan_count, "scan_points": points, "colored_scans": colored}, origin


def _images(e57, path: Path, axes: np.ndarray) -> tuple[list, list[str]]:
    """(name, camera, cam_from_world, bytes) of every pinhole image, and the skipped names."""
    root = e57.root
    if not root.isDefined("images2D"):
        return [], []
    images = root["images2D"]
    out, skipped, names = [], [], set()
    for i in range(images.childCount()):
        node = images[i]
        label = node["name"].value() if node.isDefined("name") else f"image {i}"
        where = f"{path}: image {i} ({label!r})"
        if not node.isDefined("pinholeRepresentation"):
            kind = next((k for k in OTHER_REPRESENTATIONS if node.isDefined(k)), "no representation")
            skipped.append(f"{label} ({kind})")
            continue
        rep = node["pinholeRepresentation"]
        blob = next(((k, ext) for k, ext in IMAGE_BLOBS if rep.isDefined(k)), None)
        if blob is None:
            raise LimlocError(f"{where}: pinhole image has neither a jpegImage nor a pngImage")
        w, h = (_value(rep, k, where, int) for k in ("imageWidth", "imageHeight"))
        f, pw, ph = (_value(rep, k, where) for k in ("focalLength", "pixelWidth", "pixelHeight"))
        cx, cy = (_value(rep, k, where) for k in ("principalPointX", "principalPointY"))
        if pw <= 0 or ph <= 0 or f <= 0:
            raise LimlocError(f"{where}: focalLength and pixel sizes must be positive")
        try:
            cam = Camera("PINHOLE", w, h, (f / pw, f / ph, cx, cy))
        except LimlocError as e:
            raise LimlocError(f"{where}: {e}") from e
        pose = _pose_node(node, where)
        if pose is None:
            raise LimlocError(f"{where} has no pose")
        # pose: file_from_camera (E57 axes); ours: cam_from_world with our axes.
        world_from_cam = np.eye(4)
        world_from_cam[:3, :3] = pose.R @ axes.T
        world_from_cam[:3, 3] = pose.t
        name = f"{label}{blob[1]}"
        check_image_name(name, Path(where))
        if name in names:
            raise LimlocError(f"{where}: another image is also named {label!r}")
        names.add(name)
        try:
            data = bytes(rep[blob[0]].read_buffer())
        except Exception as e:
            raise LimlocError(f"{where}: unreadable {blob[0]} ({_first_line(e)})") from e
        out.append((name, cam, Pose.from_world_from_cam(world_from_cam), data))
    return out, skipped


def _check_photo(name: str, data: bytes, cam: Camera, path: Path) -> None:
    """A full decode of an embedded photo: a truncated blob is an error here, not in build-map."""
    read_image(data, expect_size=cam.size, against="its pinholeRepresentation", what=f"{path}: image {name!r}")


def _separate_images(images_dir: Path, poses_path: Path) -> list:
    if not images_dir.is_dir():
        raise LimlocError(f"{images_dir}: image directory not found")
    entries = read_json(poses_path, "a JSON object keyed by image name")
    out = []
    for name, entry in sorted(entries.items()):
        where = f"{poses_path}: {name!r}"
        check_image_name(name, poses_path)
        if not isinstance(entry, dict):
            raise LimlocError(f"{where}: expected an object with model, width, height, params, world_from_cam")
        cam = parse_camera({k: entry.get(k) for k in ("model", "width", "height", "params")}, where)
        pose = parse_pose({"world_from_cam": entry.get("world_from_cam")}, where)
        src = images_dir / name
        image_size(src, cam.size, against=str(poses_path))
        out.append((name, cam, pose, src))
    if not out:
        raise LimlocError(f"{poses_path}: no images")
    return out


def import_e57(
    e57_path: str | os.PathLike,
    out: str | os.PathLike,
    config: E57ImportConfig = E57ImportConfig(),
    images_dir: str | os.PathLike | None = None,
    poses: str | os.PathLike | None = None,
    overwrite: bool = False,
) -> dict:
    """Convert an E57 file (+ optional separate photos) into a native dataset at ``out``.

    Returns the stats written to ``out/import.json``; nothing is left at ``out`` on an error.
    """
    t0 = time.perf_counter()
    path = Path(e57_path)
    if (images_dir is None) != (poses is None):
        raise LimlocError("--images and --poses go together")
    e57 = _open(path)
    try:
        grid = VoxelGrid(config.voxel)
        stats, origin = _scans(e57, path, grid)
        if images_dir is None:
            embedded, skipped = _images(e57, path, CAMERA_AXES[config.camera_axes])
            for name, cam, _, data in embedded:
                _check_photo(name, data, cam, path)
            views = embedded
        else:
            skipped = []
            views = _separate_images(Path(images_dir), Path(poses))
    finally:
        e57.close()
    if not views:
        raise LimlocError(f"{path}: no pinhole images (skipped: {', '.join(skipped) or 'none'}); "
                          "pass --images DIR --poses FILE for photos kept outside the file")
    for s in skipped:
        print(f"warning: {path}: skipped image {s}: limloc imports pinhole images only", file=sys.stderr)
    xyz, rgb = grid.points()
    xyz = xyz + origin
    if len(xyz) < 4:
        raise LimlocError(f"{path}: the scans give {len(xyz)} points")
    has_color = stats["colored_scans"] == stats["scans"]
    k = int(config.query_every)
    splits = ["query" if k and (i % k == k - 1) else "reference" for i in range(len(views))]
    if "reference" not in splits:
        raise LimlocError(f"query_every={k} leaves no reference images")

    with DatasetWriter(out, overwrite=overwrite) as writer:
        for split, (name, cam, pose, src) in zip(splits, views):
            dst = writer.image_path(split, name)
            if isinstance(src, bytes):
                dst.write_bytes(src)
            else:
                link_or_copy(src, dst)
            writer.add_view(split, name, cam, pose)
        save_cloud(writer.cloud_path(), xyz, rgb if has_color else None)
        stats.update({
            "references": splits.count("reference"),
            "queries": splits.count("query"),
            "skipped_images": skipped,
            "cloud_points": int(len(xyz)),
            "camera_axes": config.camera_axes,
        })
        meta = {"importer": "e57",
                "source": {"e57": str(path.resolve()),
                           "images": None if images_dir is None else str(Path(images_dir).resolve()),
                           "poses": None if poses is None else str(Path(poses).resolve())},
                "config": {k: getattr(config, k) for k in config.__dataclass_fields__}, **stats}
        (writer.tmp / "import.json").write_text(json.dumps(meta, indent=1))
        writer.commit()
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    return stats
