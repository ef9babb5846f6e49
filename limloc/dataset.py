"""The native dataset format: load, validate and write.

Layout (modelled on a NavVis-style export)::

    DATASET/
      pointcloud.ply                 registered cloud, world frame, metres (.pcd/.las/.laz/.e57 accepted,
                                     or a tile store pointcloud.tiles/: limloc.tiles)
      reference/images/...           image name = path relative to images/
      reference/intrinsics.json      {"<name>": {"model", "width", "height", "params"}}
      reference/extrinsics.json      {"<name>": {"world_from_cam": 4x4 row-major}}
      reference/depth/<name>.png     optional uint16 depth in millimetres (ground truth only)
      query/...                      same; extrinsics.json (ground truth) optional

Intrinsics use COLMAP's parameter order and pixel convention (see limloc.camera). Poses are
converted to ``cam_from_world`` here, once.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_directory, check_output, replace_directory
from .camera import Camera, Pose
from .cloud import CLOUD_SUFFIXES, Cloud, load_cloud
from .errors import LimlocError
from .images import image_size, read_depth_png, read_image
from .tiles import open_store, store_summary

ORTHONORMAL_TOL = 1e-3
SPLITS = ("reference", "query")


@dataclass(frozen=True)
class View:
    """One image of the dataset. ``pose`` is cam_from_world (None for a query without GT)."""

    name: str
    image_path: Path
    camera: Camera
    pose: Pose | None
    depth_path: Path | None = None

    def load_image(self, grayscale: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 RGB, or (H, W) uint8 when grayscale, after every check of
        :func:`limloc.images.read_image` (size against the camera included)."""
        return read_image(self.image_path, grayscale, self.camera.size)

    def load_depth(self) -> np.ndarray | None:
        """(H, W) float32 depth in metres, 0 where unknown; None without a depth map."""
        if self.depth_path is None:
            return None
        return read_depth(self.depth_path, self.camera.size)


@dataclass(frozen=True)
class Dataset:
    root: Path
    cloud_path: Path
    references: tuple[View, ...]
    queries: tuple[View, ...] = ()
    _cloud: list = field(default_factory=list, repr=False, compare=False)

    @property
    def cloud(self) -> Cloud:
        """The registered cloud, loaded once on first use."""
        if not self._cloud:
            self._cloud.append(load_cloud(self.cloud_path))
        return self._cloud[0]

    def reference(self, name: str) -> View:
        for v in self.references:
            if v.name == name:
                return v
        raise LimlocError(f"{self.root}: no reference image named {name!r}")

    @property
    def has_query_gt(self) -> bool:
        return bool(self.queries) and all(q.pose is not None for q in self.queries)

    @property
    def has_depth(self) -> bool:
        return bool(self.references) and all(v.depth_path is not None for v in self.references)


def file_stamp(path) -> list | None:
    """[path, size, modification time] of a file, for a resumed run's key (None: no file); of a
    tile store, its index's (rewritten with every store)."""
    if path is None:
        return None
    if os.path.isdir(path):
        path = os.path.join(path, "index.json")
    st = os.stat(path)
    return [os.fspath(path), st.st_size, st.st_mtime_ns]


def view_stamps(views) -> list:
    """What identifies views for a resumed run: names, cameras, poses, and each image's and depth
    map's :func:`file_stamp` (a changed file is another run's input)."""
    return [[v.name, v.camera.to_json(), None if v.pose is None else v.pose.matrix().tolist(),
             file_stamp(v.image_path), file_stamp(v.depth_path)] for v in views]


def read_depth(path: Path, expect_size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 metres of a dataset depth map (uint16 millimetres PNG), of the image's (W, H)."""
    return read_depth_png(path, expect_size).astype(np.float32) / 1000.0


def read_json(path: Path, what: str = "a JSON object keyed by image name") -> dict:
    """A JSON object from a file; LimlocError naming the file when it is missing, unreadable,
    malformed or not an object (``what`` says what was expected)."""
    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise LimlocError(f"{path}: malformed JSON (not UTF-8 text)") from e
    except OSError as e:
        raise LimlocError(f"{path}: unreadable file ({e.strerror or e})") from e
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LimlocError(f"{path}: malformed JSON ({e})") from e
    if not isinstance(data, dict):
        raise LimlocError(f"{path}: expected {what}")
    return data


def parse_camera(entry, where: str) -> Camera:
    if not isinstance(entry, dict):
        raise LimlocError(f"{where}: expected an object with model, width, height, params")
    for key in ("model", "width", "height", "params"):
        if key not in entry:
            raise LimlocError(f"{where}: missing field {key!r}")
    params = entry["params"]
    if not isinstance(params, list) or not all(isinstance(p, (int, float)) for p in params):
        raise LimlocError(f"{where}.params: expected a list of numbers")
    for key in ("width", "height"):
        if not isinstance(entry[key], int) or isinstance(entry[key], bool):
            raise LimlocError(f"{where}.{key}: expected an integer, got {entry[key]!r}")
    try:
        return Camera(str(entry["model"]), entry["width"], entry["height"], tuple(params))
    except LimlocError as e:
        raise LimlocError(f"{where}: {e}") from e


def parse_pose(entry, where: str) -> Pose:
    if not isinstance(entry, dict) or "world_from_cam" not in entry:
        raise LimlocError(f"{where}: missing field 'world_from_cam'")
    try:
        T = np.array(entry["world_from_cam"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise LimlocError(f"{where}.world_from_cam: expected a 4x4 list of numbers") from e
    if T.shape != (4, 4):
        raise LimlocError(f"{where}.world_from_cam: expected 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise LimlocError(f"{where}.world_from_cam: contains NaN or infinite values")
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise LimlocError(f"{where}.world_from_cam: rotation is not orthonormal (error {err:.2g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise LimlocError(f"{where}.world_from_cam: last row must be [0, 0, 0, 1]")
    # Re-orthonormalise within tolerance so downstream maths is exact.
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    return Pose.from_world_from_cam(T)


def check_image_name(name: str, where: Path) -> None:
    """Image names are relative paths inside images/: no absolute paths, no '..', sane lengths."""
    parts = Path(name).parts
    if (
        not name
        or Path(name).is_absolute()
        or ".." in parts
        or any(len(part.encode()) > 255 for part in parts)
    ):
        raise LimlocError(f"{where}: image name {name[:80]!r} must be a relative path inside images/")


def check_listed_image(img: Path, cam: Camera) -> None:
    """What a dataset load checks of an image without decoding it (:func:`limloc.images.image_size`)."""
    if not img.is_file():
        raise LimlocError(f"{img}: image listed in intrinsics.json is missing")
    image_size(img, cam.size)


def _load_split(root: Path, split: str, need_poses: bool, check_images: bool) -> tuple[View, ...]:
    base = root / split
    intr = read_json(base / "intrinsics.json")
    extr_path = base / "extrinsics.json"
    extr = read_json(extr_path) if (need_poses or extr_path.exists()) else {}
    views = []
    for name in sorted(intr):
        check_image_name(name, base / "intrinsics.json")
        cam = parse_camera(intr[name], f"{base / 'intrinsics.json'}[{name!r}]")
        pose = None
        if name in extr:
            pose = parse_pose(extr[name], f"{extr_path}[{name!r}]")
        elif need_poses or extr:
            raise LimlocError(f"{extr_path}: no pose for image {name!r}")
        img = base / "images" / name
        if check_images:
            check_listed_image(img, cam)
        depth = base / "depth" / (name + ".png")
        views.append(View(name, img, cam, pose, depth if depth.is_file() else None))
    for name in extr:
        if name not in intr:
            raise LimlocError(f"{extr_path}: image {name!r} has a pose but no intrinsics")
    return tuple(views)


def dataset_clouds(root: Path) -> list[Path]:
    """The clouds a dataset directory holds: ``pointcloud`` with a cloud suffix, the store
    ``pointcloud.tiles`` (one is a dataset; :func:`find_cloud` refuses more)."""
    found = [root / f"pointcloud{suffix}" for suffix in CLOUD_SUFFIXES if (root / f"pointcloud{suffix}").is_file()]
    if (root / "pointcloud.tiles").is_dir():
        found.append(root / "pointcloud.tiles")
    return found


def find_cloud(root: Path) -> Path:
    """The dataset's one cloud (:func:`dataset_clouds`)."""
    found = dataset_clouds(root)
    if len(found) > 1:  # which one a command read would be a guess (e.g. a store cut from the ply beside it)
        raise LimlocError(f"{root}: several clouds ({', '.join(p.name for p in found)}): keep one")
    if not found:
        raise LimlocError(f"{root}: no pointcloud.ply (or .pcd/.las/.laz/.e57, or a pointcloud.tiles store) found")
    return found[0]


def load_dataset(root: str | os.PathLike, check_images: bool = True, load_points: bool = False) -> Dataset:
    """Load and validate a dataset. Raises LimlocError naming the file and field at fault."""
    root = Path(root)
    if not root.is_dir():
        raise LimlocError(f"{root}: dataset directory not found")
    cloud_path = find_cloud(root)
    refs = _load_split(root, "reference", need_poses=True, check_images=check_images)
    if not refs:
        raise LimlocError(f"{root / 'reference' / 'intrinsics.json'}: no reference images")
    queries = _load_split(root, "query", False, check_images) if (root / "query").is_dir() else ()
    ds = Dataset(root, cloud_path, refs, queries)
    if load_points:
        _ = ds.cloud
    return ds


# ---------------------------------------------------------------------------- writing


def write_depth_png(path: Path, depth_m: np.ndarray) -> None:
    """A dataset depth map: (H, W) metres (0 or NaN unknown) as a uint16 millimetre PNG."""
    import cv2

    mm = np.clip(np.nan_to_num(depth_m, nan=0.0) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
    # Maximum compression: depth maps of mostly planar scenes shrink about 5x.
    if not cv2.imwrite(str(path), mm, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise LimlocError(f"{path}: could not write depth map")


def link_or_copy(src: Path, dst: Path) -> None:
    """Put ``src`` at ``dst`` (an importer's image): a hard link costs nothing for big image sets;
    across file systems, a copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


class DatasetWriter:
    """Builds a dataset in a temporary sibling directory and renames it when complete."""

    def __init__(self, out: str | os.PathLike, overwrite: bool = False):
        self.out = check_output(out, overwrite)
        self.tmp = self.out.with_name(f".{self.out.name}.partial")
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True)
        self.intr: dict[str, dict] = {s: {} for s in SPLITS}
        self.extr: dict[str, dict] = {s: {} for s in SPLITS}

    def image_path(self, split: str, name: str) -> Path:
        p = self.tmp / split / "images" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def depth_path(self, split: str, name: str) -> Path:
        p = self.tmp / split / "depth" / (name + ".png")
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def add_view(self, split: str, name: str, camera: Camera, pose: Pose | None) -> None:
        self.intr[split][name] = camera.to_json()
        if pose is not None:
            self.extr[split][name] = {"world_from_cam": pose.world_from_cam().tolist()}

    def write_depth(self, split: str, name: str, depth_m: np.ndarray) -> None:
        write_depth_png(self.depth_path(split, name), depth_m)

    def cloud_path(self) -> Path:
        return self.tmp / "pointcloud.ply"

    def commit(self) -> Path:
        for split in SPLITS:
            if not self.intr[split]:
                continue
            d = self.tmp / split
            d.mkdir(parents=True, exist_ok=True)
            (d / "intrinsics.json").write_text(json.dumps(self.intr[split], indent=1))
            if self.extr[split]:
                (d / "extrinsics.json").write_text(json.dumps(self.extr[split], indent=1))
        replace_directory(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False


def write_with_reference_poses(src: str | os.PathLike, out: str | os.PathLike, poses: dict[str, Pose],
                               extra_files: dict[str, str] | None = None, overwrite: bool = False) -> Path:
    """A dataset like ``src`` whose listed reference poses are replaced (cam_from_world).

    The JSON files are copied and ``reference/extrinsics.json`` rewritten; images, depth maps and
    the cloud are symbolic links to ``src``'s (absolute), so nothing large is copied.
    extra_files: {relative path: text} written too (a report). Written into a temporary sibling
    and renamed when complete.
    """
    src, out = Path(src).resolve(), Path(out)
    path = src / "reference" / "extrinsics.json"
    extr = read_json(path)
    unknown = sorted(set(poses) - set(extr))
    if unknown:
        raise LimlocError(f"{path}: no reference named {unknown[0]!r}")

    with atomic_directory(out, overwrite) as tmp:
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("images", "depth", "pointcloud.*"), dirs_exist_ok=True)
        for f in src.glob("pointcloud.*"):
            (tmp / f.name).symlink_to(f.resolve())
        for split in SPLITS:
            for sub in ("images", "depth"):
                if (src / split / sub).is_dir():
                    (tmp / split / sub).symlink_to((src / split / sub).resolve())
        for name, pose in poses.items():
            extr[name] = {"world_from_cam": pose.world_from_cam().tolist()}
        (tmp / "reference" / "extrinsics.json").write_text(json.dumps(extr, indent=1))
        for rel, text in (extra_files or {}).items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)
    return out


def summary(ds: Dataset) -> dict:
    """Counts, cloud size/extent, camera models, ground truth presence. A tile store's come from
    its index (checked when opened), without reading a tile."""
    store = open_store(ds.cloud_path) if ds.cloud_path.is_dir() else None
    if store is not None:
        lo = np.min([t.lo for t in store.tiles], axis=0)
        hi = np.max([t.hi for t in store.tiles], axis=0)
        points, colors = len(store), bool(store.colors)
    else:
        lo, hi = ds.cloud.extent
        points, colors = len(ds.cloud), ds.cloud.rgb is not None
    models = sorted({v.camera.model for v in ds.references + ds.queries})
    return {
        "dataset": str(ds.root),
        "reference_images": len(ds.references),
        "query_images": len(ds.queries),
        "cloud_points": points,
        "cloud_colors": colors,
        "cloud_min": [round(float(x), 4) for x in lo],
        "cloud_max": [round(float(x), 4) for x in hi],
        "cloud_extent_m": [round(float(x), 4) for x in hi - lo],
        "camera_models": models,
        "query_ground_truth": ds.has_query_gt,
        "reference_depth": ds.has_depth,
        "query_depth": bool(ds.queries) and all(q.depth_path is not None for q in ds.queries),
        "capture": capture_summary(ds.root),
        "cloud_tiles": store_summary(store) if store is not None else None,
    }


def capture_summary(root: Path) -> dict | None:
    """What an importer recorded of a capture (import.json): LiDAR sweeps, deskew, static scans,
    trajectory span and speed; None for datasets without that record."""
    path = Path(root) / "import.json"
    if not path.is_file():
        return None
    meta = read_json(path, "the importer's JSON object")
    if not {"sweeps", "trajectory", "scans"} & set(meta):
        return None
    traj = meta.get("trajectory") or {}
    return {
        "importer": meta.get("importer"),
        "sweeps": meta.get("sweeps"),
        "scans": meta.get("scans"),
        "deskew": bool(meta.get("sweeps_deskewed")),
        "depth_maps": meta.get("depth_maps"),
        "trajectory_span_s": traj.get("span_s"),
        "speed_median_m_s": traj.get("speed_median_m_s"),
        "speed_max_m_s": traj.get("speed_max_m_s"),
    }
