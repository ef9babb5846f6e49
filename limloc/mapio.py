"""Reference maps in hloc's format: a COLMAP model plus a features.h5.

Layout of a map directory::

    MAP/
      sfm/            binary COLMAP model (cameras, rigs, frames, images, points3D)
      features.h5     hloc layout: one group per image name ('/' in a name nests groups)
                      keypoints (N, 2) float32, descriptors (D, N) float32, scores (N,) float32,
                      image_size (2,) = (W, H)

Invariant (checked by :func:`load_map`): image ``name`` in the model has exactly as many points2D
as ``features.h5[name]/keypoints`` has rows, in the same order, with ``xy = keypoint + 0.5``
(COLMAP's pixel convention). hloc's localization indexes ``points2D`` with keypoint indices from
the h5 file, so this is what lets it run on our maps unchanged.
"""

from __future__ import annotations

import os
import shutil
import struct
from array import array
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from .atomic import check_output, replace_directory
from .camera import COLMAP_PIXEL_OFFSET, Camera, Pose
from .errors import LimlocError
from .features import Features

FEATURES_FILE = "features.h5"
SFM_DIR = "sfm"
STATS_FILE = "stats.json"
# stats.json "format_version": what the map's files mean. Maps written before it was recorded have
# the layout of version 1. Bump it when a map's files change meaning; readers refuse newer maps.
MAP_FORMAT_VERSION = 1
# points2D xy must equal keypoint + 0.5 up to this (float32 keypoints are exact in float64).
XY_TOL = 1e-4


# ---------------------------------------------------------------------------- features.h5


def write_features_h5(path: str | os.PathLike, features: Mapping[str, Features]) -> None:
    """Write features in hloc's layout, atomically (temporary sibling file, then rename)."""
    import h5py

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for name, feats in features.items():
                if not name or name.startswith("/"):
                    raise LimlocError(f"{path}: image name {name!r} cannot be an h5 group name")
                _write_group(f, name, feats)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_group(f, name: str, feats: Features) -> None:
    grp = f.create_group(name)
    grp.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
    grp.create_dataset("descriptors", data=np.ascontiguousarray(feats.descriptors.T, np.float32))
    grp.create_dataset("scores", data=feats.scores.astype(np.float32))
    grp.create_dataset("image_size", data=np.asarray(feats.image_size, np.int64))
    # hloc reads an optional keypoint noise (px) from here; features are at full resolution.
    grp["keypoints"].attrs["uncertainty"] = 1.0


def _open_h5(path: Path):
    import h5py

    if not path.is_file():
        raise LimlocError(f"{path}: features file not found")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise LimlocError(f"{path}: not a readable HDF5 file ({e})") from e


def list_h5_names(path: str | os.PathLike) -> list[str]:
    """Sorted names of the image groups (groups holding a ``keypoints`` dataset)."""
    import h5py

    path = Path(path)
    names: list[str] = []
    with _open_h5(path) as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == "keypoints" and "/" in name:
                names.append(name.rsplit("/", 1)[0])

        try:
            f.visititems(visit)
        except (OSError, RuntimeError) as e:
            raise LimlocError(f"{path}: corrupt HDF5 file ({e})") from e
    return sorted(names)


def _read_group(f, path: Path, name: str, with_descriptors: bool = True) -> Features:
    import h5py

    where = f"{path}[{name!r}]"
    if name not in f or not isinstance(f[name], h5py.Group):
        raise LimlocError(f"{where}: no features for this image")
    grp = f[name]
    need = ("keypoints", "descriptors", "scores", "image_size") if with_descriptors else ("keypoints",)
    for key in need:
        if key not in grp:
            raise LimlocError(f"{where}: missing dataset {key!r}")
    try:
        kp = np.asarray(grp["keypoints"][()])
        if kp.ndim != 2 or kp.shape[1] != 2:
            raise LimlocError(f"{where}/keypoints: expected shape (N, 2), got {kp.shape}")
        if not np.issubdtype(kp.dtype, np.floating):
            raise LimlocError(f"{where}/keypoints: expected floats, got {kp.dtype}")
        n = len(kp)
        if with_descriptors:
            desc = np.asarray(grp["descriptors"][()])
            if desc.ndim != 2 or desc.shape[1] != n:
                raise LimlocError(f"{where}/descriptors: expected shape (D, {n}), got {desc.shape}")
            scores = np.asarray(grp["scores"][()]).reshape(-1)
            size = np.asarray(grp["image_size"][()]).reshape(-1)
        else:
            desc = np.zeros((0, n), np.float32)
            scores = np.zeros(n, np.float32)
            size = np.asarray(grp["image_size"][()]).reshape(-1) if "image_size" in grp else np.ones(2)
    except (OSError, RuntimeError, KeyError) as e:
        raise LimlocError(f"{where}: unreadable features ({e})") from e
    if len(scores) != n:
        raise LimlocError(f"{where}/scores: expected {n} values, got {len(scores)}")
    if len(size) != 2:
        raise LimlocError(f"{where}/image_size: expected (W, H), got {size.tolist()}")
    if not np.isfinite(kp).all():
        raise LimlocError(f"{where}/keypoints: contains NaN or infinite values")
    try:
        return Features(kp.astype(np.float32), desc.T, scores, tuple(int(s) for s in size))
    except LimlocError as e:
        raise LimlocError(f"{where}: {e}") from e


def read_features_h5(
    path: str | os.PathLike, names: Sequence[str] | None = None, with_descriptors: bool = True
) -> dict[str, Features]:
    """Read features (all images, or ``names``) from an hloc-layout h5 file.

    Keypoints come back float32 whatever the file stores (hloc may write float16).
    ``with_descriptors=False`` reads keypoints only (descriptors (N, 0), scores zero).
    """
    path = Path(path)
    if names is None:
        names = list_h5_names(path)
    with _open_h5(path) as f:
        return {n: _read_group(f, path, n, with_descriptors) for n in names}


def read_reference_features(path: str | os.PathLike, views: Sequence) -> dict[str, Features]:
    """Features of every view from an hloc features.h5, checked to belong to these views.

    Raises LimlocError when a view has no group in the file or its stored image size is not the
    view's camera size (a file of another dataset, or of resized images).
    """
    path = Path(path)
    have = set(list_h5_names(path))
    missing = [v.name for v in views if v.name not in have]
    if missing:
        raise LimlocError(f"{path}: no features for image {missing[0]!r} ({len(missing)} of {len(views)} "
                          f"reference images missing: a file of another dataset?)")
    feats = read_features_h5(path, [v.name for v in views])
    for v in views:
        if tuple(feats[v.name].image_size) != tuple(v.camera.size):
            raise LimlocError(f"{path}[{v.name!r}]: image_size {list(feats[v.name].image_size)} differs from the "
                              f"camera's {list(v.camera.size)}")
    return feats


# ---------------------------------------------------------------------------- writing maps


def _check_map_inputs(views, keypoints, points_xyz, point_of_keypoint, point_colors, where: str):
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise LimlocError(f"{where}: duplicate image names among the views")
    xyz = np.asarray(points_xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise LimlocError(f"{where}: points_xyz must have shape (P, 3), got {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise LimlocError(f"{where}: points_xyz contains NaN or infinite values")
    if point_colors is not None:
        point_colors = np.asarray(point_colors)
        if point_colors.shape != xyz.shape:
            raise LimlocError(f"{where}: point_colors must have shape {xyz.shape}, got {point_colors.shape}")
        point_colors = point_colors.astype(np.uint8)
    pok = {}
    for v in views:
        if v.pose is None:
            raise LimlocError(f"{where}: image {v.name!r} has no pose")
        if v.name not in keypoints:
            raise LimlocError(f"{where}: no features for image {v.name!r}")
        if v.name not in point_of_keypoint:
            raise LimlocError(f"{where}: no point_of_keypoint for image {v.name!r}")
        idx = np.asarray(point_of_keypoint[v.name]).reshape(-1)
        n = len(keypoints[v.name])
        if len(idx) != n:
            raise LimlocError(f"{where}: image {v.name!r} has {n} keypoints but {len(idx)} point indices")
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise LimlocError(f"{where}: point indices of {v.name!r} must be integers, got {idx.dtype}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < -1 or idx.max() >= len(xyz)):
            raise LimlocError(f"{where}: point indices of {v.name!r} out of range [-1, {len(xyz)})")
        pok[v.name] = idx
    return xyz, point_colors, pok


def build_reconstruction(
    views: Sequence,
    keypoints: Mapping[str, np.ndarray],
    points_xyz: np.ndarray,
    point_of_keypoint: Mapping[str, np.ndarray],
    point_colors: np.ndarray | None = None,
    scratch: str | os.PathLike | None = None,
) -> pycolmap.Reconstruction:
    """The COLMAP model of a map (see :func:`write_reference_map`; keypoints: {name: (N, 2)}).

    Image ids are 1.. in the order of ``views``; camera ids 1.. in order of first use (one per
    distinct intrinsics); Point3D ids 1.. in increasing order of the point index, for the points
    hit by at least one keypoint, each track ordered by (image id, keypoint). points2D are the
    keypoints + 0.5, in their order.

    pycolmap adds a Point3D one call at a time (about 6 us each, 1 s for 150k points), so the
    points go in through COLMAP's own binary reader instead: the model without points is written
    to ``scratch`` (a temporary directory when None), its images' point ids and a points3D file
    are filled in by array operations, and the model is read back; the same model, byte for byte,
    as adding each point (tests/test_mapio.py).
    """
    import tempfile

    xyz, colors, pok = _check_map_inputs(views, keypoints, points_xyz, point_of_keypoint, point_colors, "map")
    rec = pycolmap.Reconstruction()
    camera_ids: dict[Camera, int] = {}
    for image_id, v in enumerate(views, start=1):
        if v.camera not in camera_ids:
            cid = len(camera_ids) + 1
            camera_ids[v.camera] = cid
            cam = pycolmap.Camera(
                model=v.camera.model, width=v.camera.width, height=v.camera.height,
                params=list(v.camera.params), camera_id=cid,
            )
            rec.add_camera_with_trivial_rig(cam)
        kp = np.asarray(keypoints[v.name], np.float32).astype(np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(name=v.name, keypoints=kp, camera_id=camera_ids[v.camera], image_id=image_id)
        rec.add_image_with_trivial_frame(image, v.pose.to_rigid3d())
    used = np.unique(np.concatenate([np.zeros(0, np.int64)] + [i[i >= 0] for i in pok.values()]))
    if not len(used):
        return rec
    with tempfile.TemporaryDirectory(prefix=".points-", dir=scratch) as tmp:
        rec.write_binary(tmp)
        ids = _fill_point_ids(Path(tmp) / "images.bin", [pok[v.name] for v in views], used)
        _write_points3d_bin(Path(tmp) / "points3D.bin", ids, used, xyz, colors)
        rec = pycolmap.Reconstruction()
        rec.read_binary(tmp)
    # Each Point3D's mean reprojection error, as COLMAP's points3D files carry it.
    rec.update_point_3d_errors()
    return rec


# One points2D record of images.bin (x, y, point3D_id) and a Point3D's record before its track.
_POINT2D = np.dtype([("xy", "<f8", 2), ("point3D_id", "<u8")])
_POINT3D = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track", "<u8")])
_TRACK_ELEMENT = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])
_NO_POINT3D = np.iinfo(np.uint64).max  # COLMAP's invalid point3D_t
POINTS3D_BLOCK = 1 << 16  # points3D records assembled at a time


def _signed_ids(pid: np.ndarray) -> np.ndarray:
    """(N,) int64 point3D ids of (N,) uint64 COLMAP ones, -1 for the invalid id."""
    return np.where(pid == _NO_POINT3D, -1, pid.astype(np.int64))


def _fill_point_ids(path: Path, point_of_keypoint: Sequence[np.ndarray], used: np.ndarray) -> list[np.ndarray]:
    """Set the point3D_id of every points2D record of the images.bin at ``path`` (written by
    pycolmap, images 1.. in order, no points yet): the id (1..) of its point in ``used`` (ascending
    point indices), or none. Returns each image's (N,) int64 ids, 0 where none."""
    buf = bytearray(path.read_bytes())
    n = struct.unpack_from("<Q", buf, 0)[0]
    if n != len(point_of_keypoint):
        raise LimlocError(f"{path}: {n} images written, {len(point_of_keypoint)} expected")
    pos, out = 8, []
    for image_id, idx in enumerate(point_of_keypoint, start=1):
        if struct.unpack_from("<I", buf, pos)[0] != image_id:
            raise LimlocError(f"{path}: image records not in id order (record {image_id})")
        pos = buf.index(b"\0", pos + 64) + 1  # id, pose, camera id, then the name
        m = struct.unpack_from("<Q", buf, pos)[0]
        pos += 8
        if m != len(idx):
            raise LimlocError(f"{path}: {m} points2D written, {len(idx)} expected")
        rec = np.frombuffer(buf, _POINT2D, m, pos)  # a view: writes go into buf
        ids = np.where(idx >= 0, np.searchsorted(used, idx) + 1, 0)
        rec["point3D_id"] = np.where(ids > 0, ids.astype(np.uint64), _NO_POINT3D)
        out.append(ids)
        pos += _POINT2D.itemsize * m
    path.write_bytes(buf)
    return out


def _write_points3d_bin(path: Path, ids: Sequence[np.ndarray], used: np.ndarray, xyz: np.ndarray,
                        colors: np.ndarray | None) -> None:
    """COLMAP's points3D.bin for the points ``used`` (ids 1.. in their order; ``ids``: each
    image's :func:`_fill_point_ids`), each track the (image id, keypoint) pairs that hit it in
    increasing order; errors 0 (the reader's caller computes them)."""
    obs_image = np.concatenate([np.full(int((i > 0).sum()), j, np.int64) for j, i in enumerate(ids, start=1)])
    obs_kp = np.concatenate([np.flatnonzero(i > 0) for i in ids])
    obs_point = np.concatenate([i[i > 0] for i in ids]) - 1
    # Grouped by point (a stable sort keeps each track in image, then keypoint order).
    order = np.argsort(obs_point, kind="stable")
    length = np.bincount(obs_point, minlength=len(used)).astype(np.int64)
    before = np.cumsum(length) - length  # observations of the points before each point
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(used)))
        # In blocks of points: the byte positions of a block's records stay small arrays.
        for a in range(0, len(used), POINTS3D_BLOCK):
            b = min(a + POINTS3D_BLOCK, len(used))
            head = np.zeros(b - a, _POINT3D)
            head["id"] = np.arange(a + 1, b + 1, dtype=np.uint64)
            head["xyz"] = xyz[used[a:b]]
            if colors is not None:
                head["rgb"] = colors[used[a:b]]
            n = head["track"] = length[a:b]
            o = slice(int(before[a]), int(before[a] + n.sum()))
            elems = np.zeros(o.stop - o.start, _TRACK_ELEMENT)
            elems["image_id"], elems["point2D_idx"] = obs_image[order[o]], obs_kp[order[o]]
            # Record p of the block starts after the records and the tracks before it there.
            starts = _POINT3D.itemsize * np.arange(b - a) + _TRACK_ELEMENT.itemsize * (before[a:b] - before[a])
            buf = np.empty(_POINT3D.itemsize * (b - a) + _TRACK_ELEMENT.itemsize * len(elems), np.uint8)
            buf[starts[:, None] + np.arange(_POINT3D.itemsize)] = head.view(np.uint8).reshape(b - a, -1)
            # Element e of a track sits at its record's start + header + 8 e.
            rank = np.arange(len(elems)) - np.repeat(before[a:b] - before[a], n)
            at = np.repeat(starts, n) + _POINT3D.itemsize + _TRACK_ELEMENT.itemsize * rank
            buf[at[:, None] + np.arange(_TRACK_ELEMENT.itemsize)] = elems.view(np.uint8).reshape(len(elems), -1)
            f.write(buf)


class MapWriter:
    """Writes a map directory incrementally into a temporary sibling, renamed by :meth:`finish`.

    Features go to the h5 file as they are added (only keypoints stay in memory), so a large map
    never holds all descriptors at once. Used as a context manager, an exception removes the
    temporary directory and leaves any existing ``out_dir`` untouched.
    """

    def __init__(self, out_dir: str | os.PathLike, overwrite: bool = False):
        import h5py

        self.out = check_output(out_dir, overwrite)
        self.tmp = self.out.with_name(f".{self.out.name}.partial")
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True)
        try:
            self._h5 = h5py.File(self.tmp / FEATURES_FILE, "w")
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise
        self.keypoints: dict[str, np.ndarray] = {}

    def add_features(self, name: str, feats: Features) -> None:
        if name in self.keypoints:
            raise LimlocError(f"{self.out}: features for {name!r} added twice")
        if not name or name.startswith("/"):
            raise LimlocError(f"{self.out}: image name {name!r} cannot be an h5 group name")
        _write_group(self._h5, name, feats)
        self.keypoints[name] = feats.keypoints

    def finish(
        self,
        views: Sequence,
        points_xyz: np.ndarray,
        point_of_keypoint: Mapping[str, np.ndarray],
        point_colors: np.ndarray | None = None,
        extra_files: Mapping[str, str] | None = None,
        extra_paths: Mapping[str, str | os.PathLike] | None = None,
    ) -> Path:
        """Write sfm/ and the extra files, move the extra paths in, then move the map into place.

        extra_files: {relative path: text}; extra_paths: {relative path: existing file}, moved.
        Returns out_dir.
        """
        extra = set(self.keypoints) - {v.name for v in views}
        if extra:
            raise LimlocError(f"{self.out}: features of {sorted(extra)[0]!r} have no view")
        rec = build_reconstruction(views, self.keypoints, points_xyz, point_of_keypoint, point_colors, self.tmp)
        self._h5.close()
        (self.tmp / SFM_DIR).mkdir()
        rec.write_binary(str(self.tmp / SFM_DIR))
        for rel, text in (extra_files or {}).items():
            p = self.tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(text)
        for rel, src in (extra_paths or {}).items():
            p = self.tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(os.fspath(src), p)
        replace_directory(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        try:
            self._h5.close()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None or self.tmp.exists():
            self.abort()
        return False


def write_reference_map(
    out_dir: str | os.PathLike,
    views: Sequence,
    features: Mapping[str, Features],
    points_xyz: np.ndarray,
    point_of_keypoint: Mapping[str, np.ndarray],
    point_colors: np.ndarray | None = None,
    overwrite: bool = False,
    extra_files: Mapping[str, str] | None = None,
    extra_paths: Mapping[str, str | os.PathLike] | None = None,
) -> Path:
    """Write a map directory (``sfm/`` + ``features.h5``), never half-written.

    Args:
        views: objects with ``name``, ``camera`` (limloc.camera.Camera) and ``pose``
            (cam_from_world), e.g. limloc.dataset.View.
        features: {name: Features} for every view.
        points_xyz: (P, 3) world points.
        point_of_keypoint: {name: (N,) int64} index into points_xyz per keypoint, -1 none.
        point_colors: (P, 3) uint8 or None.
        overwrite: replace an existing out_dir.
        extra_files: {relative path: text} written into the map too (e.g. stats.json).
        extra_paths: {relative path: existing file} moved into the map (e.g. matches.h5).
    Returns:
        out_dir. Everything goes to a temporary sibling directory renamed when complete.
    """
    missing = [v.name for v in views if v.name not in features]
    if missing:
        raise LimlocError(f"{out_dir}: no features for image {missing[0]!r}")
    # Check before creating anything, so bad input leaves no trace.
    _check_map_inputs(views, {v.name: features[v.name].keypoints for v in views}, points_xyz,
                      point_of_keypoint, point_colors, str(out_dir))
    with MapWriter(out_dir, overwrite) as w:
        for v in views:
            w.add_features(v.name, features[v.name])
        return w.finish(views, points_xyz, point_of_keypoint, point_colors, extra_files, extra_paths)


# ---------------------------------------------------------------------------- loading maps


class LazyFeatures(Mapping):
    """{name: Features} read from features.h5 on first access and cached."""

    def __init__(self, path: Path, names: Sequence[str]):
        self.path = Path(path)
        self._names = list(names)
        self._known = set(self._names)
        self._cache: dict[str, Features] = {}

    def __getitem__(self, name: str) -> Features:
        if name not in self._known:
            raise KeyError(name)
        if name not in self._cache:
            self._cache.update(read_features_h5(self.path, [name]))
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


@dataclass
class ReferenceMap:
    """A loaded map. ``features`` is lazy; keypoints and point ids are read at load time."""

    root: Path
    reconstruction: pycolmap.Reconstruction
    names: list[str]
    features: Mapping[str, Features]
    keypoints: dict[str, np.ndarray] = field(repr=False)
    _ids: dict[str, np.ndarray] = field(repr=False)
    _image_of: dict[str, int] = field(repr=False)
    _points: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def image(self, name: str) -> pycolmap.Image:
        return self.reconstruction.image(self._image_id(name))

    def _image_id(self, name: str) -> int:
        if name not in self._image_of:
            raise LimlocError(f"{self.root}: no image named {name!r} in the map")
        return self._image_of[name]

    def point3d_ids(self, name: str) -> np.ndarray:
        """(N,) int64 Point3D id per keypoint of ``name`` (h5 order), -1 where none."""
        self._image_id(name)
        return self._ids[name]

    def points_xyz(self, ids: np.ndarray) -> np.ndarray:
        """(K,) Point3D ids -> (K, 3) float64 xyz."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        all_ids, all_xyz = self._point_table()
        pos = np.searchsorted(all_ids, ids)
        pos = np.minimum(pos, max(len(all_ids) - 1, 0))
        if len(ids) and (len(all_ids) == 0 or (all_ids[pos] != ids).any()):
            bad = ids[(all_ids[pos] != ids)] if len(all_ids) else ids
            raise LimlocError(f"{self.root}: no Point3D with id {int(bad[0])} in the map")
        return all_xyz[pos]

    def _point_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Sorted (P,) ids and their (P, 3) xyz, built once (pycolmap has no bulk accessor)."""
        if self._points is None:
            pts = self.reconstruction.points3D
            ids = np.array(sorted(pts.keys()), dtype=np.int64)
            xyz = np.array([pts[i].xyz for i in ids.tolist()], dtype=np.float64).reshape(-1, 3)
            self._points = (ids, xyz)
        return self._points

    def camera(self, name: str) -> Camera:
        return Camera.from_colmap(self.image(name).camera)

    def pose(self, name: str) -> Pose:
        """cam_from_world of ``name``."""
        return Pose.from_rigid3d(self.image(name).cam_from_world())

    @property
    def num_points3D(self) -> int:
        return self.reconstruction.num_points3D()


class _Reader:
    """Bounds-checked little-endian reads over one binary model file."""

    def __init__(self, path: Path):
        self.path, self.buf, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.buf):
            raise LimlocError(f"{self.path}: truncated COLMAP binary file (record at byte {self.pos})")
        out = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += size
        return out

    def skip(self, nbytes: int) -> None:
        if nbytes < 0 or self.pos + nbytes > len(self.buf):
            raise LimlocError(f"{self.path}: truncated COLMAP binary file (record at byte {self.pos})")
        self.pos += nbytes

    def name(self) -> None:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise LimlocError(f"{self.path}: truncated COLMAP binary file (unterminated image name)")
        self.pos = end + 1

    def done(self) -> None:
        if self.pos != len(self.buf):
            raise LimlocError(f"{self.path}: {len(self.buf) - self.pos} unexpected trailing bytes")


def _camera_num_params(model_id: int, path: Path) -> int:
    try:
        return len(pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)
    except Exception as e:  # unknown enum value or model
        raise LimlocError(f"{path}: unknown camera model id {model_id}") from e


@dataclass(frozen=True)
class ModelArrays:
    """A binary model's points2D and points3D as arrays, read by :func:`check_binary_model`'s
    walk (pycolmap hands them out one object at a time: 5 s for a 562k-point city map).

    images: {image_id: (xy (N, 2) float64, point3D_id (N,) int64, -1 for none)};
    point_ids: (P,) int64 ascending; point_xyz: (P, 3) float64 in that order.
    """

    images: dict[int, tuple[np.ndarray, np.ndarray]]
    point_ids: np.ndarray
    point_xyz: np.ndarray


def check_binary_model(sfm: Path) -> ModelArrays:
    """Walk the records of a binary COLMAP model and check that every file ends where it should;
    returns its points2D and points3D as arrays.

    pycolmap reads past the end of truncated files without noticing (it can loop for ever or
    allocate without bound), so a truncated or padded file must be caught before it gets there.
    """
    files = {n: sfm / f"{n}.bin" for n in ("rigs", "cameras", "frames", "images", "points3D")}
    if files["rigs"].is_file():
        r = _Reader(files["rigs"])
        for _ in range(r.take("<Q")[0]):
            _, n_sensors = r.take("<II")
            if n_sensors > 0:
                r.skip(8)
            for _ in range(max(n_sensors - 1, 0)):
                r.skip(8)
                if r.take("<B")[0]:
                    r.skip(56)
        r.done()
    r = _Reader(files["cameras"])
    for _ in range(r.take("<Q")[0]):
        _, model_id, _, _ = r.take("<IiQQ")
        r.skip(8 * _camera_num_params(model_id, files["cameras"]))
    r.done()
    if files["frames"].is_file():
        r = _Reader(files["frames"])
        for _ in range(r.take("<Q")[0]):
            r.skip(64)
            r.skip(16 * r.take("<I")[0])
        r.done()
    r = _Reader(files["images"])
    images = {}
    for _ in range(r.take("<Q")[0]):
        image_id = r.take("<I")[0]
        r.skip(56 + 4)
        r.name()
        m = r.take("<Q")[0]
        at = r.pos
        r.skip(_POINT2D.itemsize * m)
        rec = np.frombuffer(r.buf, _POINT2D, m, at)
        images[image_id] = (rec["xy"].astype(np.float64), _signed_ids(rec["point3D_id"]))
    r.done()
    r = _Reader(files["points3D"])
    # One step per Point3D: the records have variable length (their tracks). A bare loop: a map
    # has many points (150k records in 0.1 s, not 0.8 s through take and skip).
    count = r.take("<Q")[0]
    buf, pos, end = r.buf, r.pos, len(r.buf)
    length = struct.Struct("<Q").unpack_from
    starts = array("q")  # 8 bytes a record, not a Python int's 36
    for _ in range(count):
        if pos + 51 > end:
            r.pos = pos
            r.skip(51)  # raises: truncated at this record
        starts.append(pos)
        pos += 51 + 8 * length(buf, pos + 43)[0]
    r.skip(pos - r.pos)  # raises when the last track runs past the end
    r.done()
    # Each record's id and xyz (its first 32 bytes), gathered through a sliding window of the file.
    head = np.dtype([("id", "<u8"), ("xyz", "<f8", 3)])
    raw = np.frombuffer(buf, np.uint8)
    window = np.lib.stride_tricks.as_strided(raw, (max(len(raw) - head.itemsize + 1, 0), head.itemsize), (1, 1))
    rows = np.ascontiguousarray(window[np.frombuffer(starts, np.int64)]).view(head).reshape(-1)
    order = np.argsort(rows["id"], kind="stable")
    return ModelArrays(images, rows["id"][order].astype(np.int64), rows["xyz"][order].astype(np.float64))


def read_reconstruction(sfm: Path) -> tuple[pycolmap.Reconstruction, ModelArrays | None]:
    """The COLMAP model in ``sfm`` (binary or text) and, for a binary one, its :class:`ModelArrays`."""
    if not sfm.is_dir():
        raise LimlocError(f"{sfm}: COLMAP model directory not found")
    have = {p.name for p in sfm.iterdir()}
    if not ({"cameras.bin", "images.bin", "points3D.bin"} <= have or
            {"cameras.txt", "images.txt", "points3D.txt"} <= have):
        raise LimlocError(f"{sfm}: no COLMAP model (cameras, images, points3D .bin or .txt)")
    arrays = None
    if {"cameras.bin", "images.bin", "points3D.bin"} <= have:
        arrays = check_binary_model(sfm)
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(sfm))
    except Exception as e:  # pycolmap raises several types for truncated or invalid files
        raise LimlocError(f"{sfm}: unreadable COLMAP model ({e.__class__.__name__}: {e})") from e
    return rec, arrays


def check_map_version(map_dir: str | os.PathLike) -> None:
    """Refuse a map whose stats.json records a format this limloc does not read (one line naming it)."""
    path = Path(map_dir) / STATS_FILE
    if not path.is_file():
        return  # a map written by hloc or by hand: nothing recorded
    from .dataset import read_json

    version = read_json(path, "a map's stats object").get("format_version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise LimlocError(f"{path}: format_version must be a positive integer, got {version!r}")
    if version > MAP_FORMAT_VERSION:
        raise LimlocError(f"{path}: map format {version} is newer than this limloc reads ({MAP_FORMAT_VERSION}); "
                          "upgrade limloc or rebuild the map")


def load_map(map_dir: str | os.PathLike) -> ReferenceMap:
    """Load and validate a map directory written by :func:`write_reference_map` (or by hloc).

    Raises LimlocError when stats.json records a newer format (:func:`check_map_version`), when
    sfm/ or features.h5 is missing or unreadable, when an image of the model
    has no features, or when an image's points2D do not match its keypoints (count, or xy != kp + 0.5).
    """
    root = Path(map_dir)
    if not root.is_dir():
        raise LimlocError(f"{root}: map directory not found")
    check_map_version(root)
    rec, arrays = read_reconstruction(root / SFM_DIR)
    h5 = root / FEATURES_FILE
    image_of = {im.name: int(iid) for iid, im in rec.images.items()}
    names = sorted(image_of)
    kps = {n: f.keypoints for n, f in read_features_h5(h5, names, with_descriptors=False).items()}
    ids = {}
    for name in names:
        if arrays is not None:
            xy, ids[name] = arrays.images[image_of[name]]
        else:  # a text model: pycolmap's objects
            pts2d = rec.image(image_of[name]).points2D
            xy = np.array([p.xy for p in pts2d], dtype=np.float64).reshape(-1, 2)
            ids[name] = _signed_ids(np.array([p.point3D_id for p in pts2d], dtype=np.uint64))
        kp = kps[name]
        if len(xy) != len(kp):
            raise LimlocError(
                f"{root}: image {name!r} has {len(xy)} points2D in sfm/ but {len(kp)} keypoints in {FEATURES_FILE}"
            )
        if len(kp) and np.abs(xy - (kp.astype(np.float64) + COLMAP_PIXEL_OFFSET)).max() > XY_TOL:
            raise LimlocError(f"{root}: image {name!r}: points2D xy differ from {FEATURES_FILE} keypoints + 0.5")
    points = None if arrays is None else (arrays.point_ids, arrays.point_xyz)
    return ReferenceMap(root, rec, names, LazyFeatures(h5, names), kps, ids, image_of, points)
