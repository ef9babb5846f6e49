"""Import posed RGB-D sequences in the 7-Scenes layout.

Input layout (flat, or one level of sequence folders such as ``seq-01/``)::

    DIR/camera-intrinsics.txt            3x3 K, OpenCV pixel convention (a sequence folder may have its own)
    DIR/[seq-XX/]frame-XXXXXX.color.jpg  (or .png) colour image
    DIR/[seq-XX/]frame-XXXXXX.depth.png  uint16 depth in millimetres, 0 (or 65535) = none
    DIR/[seq-XX/]frame-XXXXXX.pose.txt   4x4 world_from_cam, metres

Within each sequence, frames at positions ``i % query_every == query_every // 2`` become
queries, and every ``reference_every``-th of the remaining frames a reference image. The
registered cloud is fused from *all* non-query frames, so no query's own depth is in the map.
Depth maps of references and queries are kept as ground truth.

Fusion (``RgbdImportConfig.fusion``):

* ``points``: every depth pixel back-projected, averaged per voxel. Depth of frames far apart
  disagrees by centimetres (sensor noise, pose drift), so surfaces come out that thick.
* ``tsdf`` (default): a truncated signed distance field (Open3D's ``VoxelBlockGrid``) averages
  those disagreements along the viewing rays; the cloud is its zero crossing, one thin layer.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..camera import COLMAP_PIXEL_OFFSET, Camera, Pose
from ..cloud import save_cloud
from ..dataset import ORTHONORMAL_TOL, DatasetWriter
from ..errors import LimlocError
from ..images import image_size, read_depth_png, read_image

INTRINSICS_FILE = "camera-intrinsics.txt"
FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(jpg|jpeg|png)$", re.IGNORECASE)
# The original 7-Scenes release marks missing depth with 65535 rather than 0.
INVALID_DEPTH_MM = 65535
# Voxel indices are packed into one int64 key with this many bits per axis.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
# Merge the per-frame voxel tables once this many rows are pending (bounds memory).
_MERGE_ROWS = 6_000_000

ROLE_OTHER, ROLE_REFERENCE, ROLE_QUERY = 0, 1, 2
FUSIONS = ("points", "tsdf")
# Default voxel (metres) per fusion, measured on 7-Scenes (benchmarks/import_fusion.py): a 5 mm
# TSDF gives about as many points as 1 cm point voxels, and 1 cm TSDF voxels (about 3 pixels
# apart at 2 m) leave most pixels of a z-buffered view empty.
DEFAULT_VOXEL = {"points": 0.01, "tsdf": 0.005}
# TSDF voxels per hash block edge; 8 allocates a thinner band around surfaces than Open3D's 16.
_TSDF_BLOCK_RES = 8
# Initial hash-map capacity in blocks; Open3D grows it as needed.
_TSDF_BLOCKS = 20_000


@dataclass(frozen=True)
class RgbdImportConfig:
    """Split and fusion options. ``query_every=0`` makes no queries.

    ``fusion`` is one of :data:`FUSIONS` (see the module docstring); ``voxel`` (metres) left
    as None becomes :data:`DEFAULT_VOXEL` of the fusion. For ``points``, ``min_samples`` drops
    voxels backed by fewer depth pixels (over all fused frames): flying pixels and noise. For
    ``tsdf``, ``voxel`` is the TSDF voxel, ``trunc_voxels`` the truncation distance in voxels
    (it must cover the centimetres by which frames disagree), and ``min_weight`` drops surface
    points seen by fewer frames.
    """

    query_every: int = 10
    reference_every: int = 4
    voxel: float | None = None
    max_depth: float = 4.0
    min_samples: int = 1
    fusion: str = "tsdf"
    trunc_voxels: float = 5.0
    min_weight: float = 3.0

    def __post_init__(self):
        if self.fusion not in FUSIONS:
            raise LimlocError(f"fusion must be one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        if self.voxel is None:
            object.__setattr__(self, "voxel", DEFAULT_VOXEL[self.fusion])
        if not isinstance(self.query_every, int) or self.query_every < 0 or self.query_every == 1:
            raise LimlocError(f"query_every must be 0 (no queries) or at least 2, got {self.query_every!r}")
        if not isinstance(self.reference_every, int) or self.reference_every < 1:
            raise LimlocError(f"reference_every must be a positive integer, got {self.reference_every!r}")
        if not (np.isfinite(self.voxel) and self.voxel > 0):
            raise LimlocError(f"voxel must be a positive size in metres, got {self.voxel!r}")
        if not (np.isfinite(self.max_depth) and self.max_depth > 0):
            raise LimlocError(f"max_depth must be a positive depth in metres, got {self.max_depth!r}")
        if not isinstance(self.min_samples, int) or self.min_samples < 1:
            raise LimlocError(f"min_samples must be a positive integer, got {self.min_samples!r}")
        # Below ~1.5 voxels the band misses voxels on one side of the surface: holes.
        if not (np.isfinite(self.trunc_voxels) and self.trunc_voxels >= 1.5):
            raise LimlocError(f"trunc_voxels must be at least 1.5, got {self.trunc_voxels!r}")
        # Weight counts frames; below one, never-observed voxels would give spurious crossings.
        if not (np.isfinite(self.min_weight) and self.min_weight >= 1):
            raise LimlocError(f"min_weight must be a frame count of at least 1, got {self.min_weight!r}")


@dataclass(frozen=True)
class RgbdFrame:
    """One frame on disk. ``name`` is the colour image path relative to DIR (the dataset image name)."""

    name: str
    sequence: str
    index: int
    color_path: Path
    depth_path: Path
    pose_path: Path


# ---------------------------------------------------------------------------- reading


def find_frames(root: Path) -> list[RgbdFrame]:
    """Frames in ``root`` and its immediate sub-folders, sorted by (sequence, frame number)."""
    root = Path(root)
    if not root.is_dir():
        raise LimlocError(f"{root}: input directory not found")
    folders = [root] + sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    frames = []
    for folder in folders:
        seq = folder.relative_to(root).as_posix() if folder != root else ""
        for p in folder.iterdir():
            m = FRAME_RE.match(p.name)
            if not m or not p.is_file():
                continue
            stem = f"frame-{m.group(1)}"
            frames.append(
                RgbdFrame(
                    name=p.relative_to(root).as_posix(),
                    sequence=seq,
                    index=int(m.group(1)),
                    color_path=p,
                    depth_path=folder / f"{stem}.depth.png",
                    pose_path=folder / f"{stem}.pose.txt",
                )
            )
    if not frames:
        raise LimlocError(f"{root}: no frames found (expected frame-XXXXXX.color.jpg|png, here or in sub-folders)")
    frames.sort(key=lambda f: (f.sequence, f.index, f.name))
    for a, b in zip(frames, frames[1:]):
        if (a.sequence, a.index) == (b.sequence, b.index):
            raise LimlocError(f"{b.color_path}: frame {b.index} also has colour image {a.color_path.name}")
    return frames


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, UnicodeDecodeError) as e:
        raise LimlocError(f"{path}: unreadable {what} file ({e.__class__.__name__})") from e
    except ValueError as e:
        raise LimlocError(f"{path}: malformed {what} file (non-numeric entry)") from e
    if values.size != shape[0] * shape[1]:
        raise LimlocError(
            f"{path}: malformed {what} file (expected {shape[0]}x{shape[1]} numbers, got {values.size})"
        )
    return values.reshape(shape)


def read_intrinsics(path: Path, width: int, height: int) -> Camera:
    """A 3x3 K in OpenCV convention (pixel centres at integers) -> PINHOLE Camera in COLMAP's."""
    if not path.is_file():
        raise LimlocError(f"{path}: intrinsics file not found")
    K = _read_matrix(path, (3, 3), "intrinsics")
    if not np.isfinite(K).all():
        raise LimlocError(f"{path}: intrinsics contain NaN or infinite values")
    if np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise LimlocError(f"{path}: not a pinhole K (last row must be [0 0 1], K[1,0] must be 0)")
    if abs(K[0, 1]) > 1e-9:
        raise LimlocError(f"{path}: skewed K (K[0,1] = {K[0, 1]:g}) is not supported")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise LimlocError(f"{path}: focal lengths must be positive, got {K[0, 0]:g}, {K[1, 1]:g}")
    params = (K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET)
    return Camera("PINHOLE", width, height, params)


def read_pose(path: Path) -> Pose | None:
    """A 4x4 world_from_cam file -> cam_from_world Pose; None when it holds NaN/inf (tracking lost)."""
    if not path.is_file():
        raise LimlocError(f"{path}: pose file not found")
    T = _read_matrix(path, (4, 4), "pose")
    if not np.isfinite(T).all():
        return None
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise LimlocError(f"{path}: rotation is not orthonormal (error {err:.2g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise LimlocError(f"{path}: last row must be [0 0 0 1]")
    # Snap to the nearest rotation so the stored pose is exact.
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    T[3] = [0, 0, 0, 1]
    return Pose.from_world_from_cam(T)


def read_depth_mm(path: Path, size: tuple[int, int]) -> np.ndarray:
    """(H, W) uint16 depth in millimetres, 0 where unknown. ``size`` is the expected (W, H)."""
    if not path.is_file():
        raise LimlocError(f"{path}: depth map not found")
    d = read_depth_png(path, size, against="the colour image")
    d[d == INVALID_DEPTH_MM] = 0
    return d


# ---------------------------------------------------------------------------- splitting


def split_roles(n: int, query_every: int, reference_every: int) -> np.ndarray:
    """(n,) uint8 role per position: ROLE_QUERY at ``i % q == q // 2``, then every
    ``reference_every``-th remaining frame ROLE_REFERENCE, the rest ROLE_OTHER (fused only)."""
    pos = np.arange(n)
    is_query = (pos % query_every == query_every // 2) if query_every else np.zeros(n, bool)
    roles = np.full(n, ROLE_OTHER, np.uint8)
    rest = np.flatnonzero(~is_query)
    roles[rest[np.arange(len(rest)) % reference_every == 0]] = ROLE_REFERENCE
    roles[is_query] = ROLE_QUERY
    return roles


# ---------------------------------------------------------------------------- fusion


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H*W, 3) camera-frame rays (z = 1) through every pixel centre, row-major."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    return camera.unproject(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))


def backproject(depth_mm: np.ndarray, rays: np.ndarray, pose: Pose, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth map -> world points.

    Args:
        depth_mm: (H, W) uint16 millimetres, 0 = none.
        rays: (H*W, 3) from :func:`pixel_rays`.
        pose: cam_from_world of the frame.
        max_depth: metres; deeper pixels are dropped.
    Returns:
        xyz: (K, 3) float64 world points; pix: (K,) int64 flat pixel indices they came from.
    """
    z = depth_mm.ravel().astype(np.float64) / 1000.0
    pix = np.flatnonzero((z > 0) & (z <= max_depth))
    cam = rays[pix] * z[pix, None]
    # x_world = R^T (x_cam - t)
    return (cam - pose.t) @ pose.R, pix


def voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) points -> (N,) int64 keys of their voxels (cells of size ``voxel``)."""
    ijk = np.floor(xyz / voxel).astype(np.int64)
    if len(ijk) and np.abs(ijk).max() >= _KEY_OFFSET:
        raise LimlocError(
            f"points reach {np.abs(xyz).max():.0f} m from the origin, too far for {voxel:g} m voxels"
        )
    ijk += _KEY_OFFSET
    return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]


def _reduce(keys: np.ndarray, sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum rows of ``sums`` (N, C) that share a key -> (unique keys (M,), (M, C))."""
    uniq, inv = np.unique(keys, return_inverse=True)
    out = np.empty((len(uniq), sums.shape[1]))
    for c in range(sums.shape[1]):
        out[:, c] = np.bincount(inv, weights=sums[:, c], minlength=len(uniq))
    return uniq, out


class VoxelGrid:
    """Running voxel average of points and colours, fed frame by frame.

    Each frame is reduced to one row per voxel (sum xyz, sum rgb, count); pending rows are
    merged whenever they exceed a bound, so memory stays proportional to the occupied voxels.
    """

    def __init__(self, voxel: float, merge_rows: int = _MERGE_ROWS):
        self.voxel = float(voxel)
        self.merge_rows = int(merge_rows)
        self._keys: list[np.ndarray] = []
        self._sums: list[np.ndarray] = []
        self._pending = 0

    def add(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """xyz (N, 3) float64 world points, rgb (N, 3) uint8."""
        if len(xyz) == 0:
            return
        rows = np.concatenate([xyz, rgb.astype(np.float64), np.ones((len(xyz), 1))], axis=1)
        keys, sums = _reduce(voxel_keys(xyz, self.voxel), rows)
        self._keys.append(keys)
        self._sums.append(sums)
        self._pending += len(keys)
        if self._pending > self.merge_rows:
            self._merge()

    def _merge(self) -> None:
        if len(self._keys) > 1:
            keys, sums = _reduce(np.concatenate(self._keys), np.concatenate(self._sums))
            self._keys, self._sums = [keys], [sums]
        self._pending = len(self._keys[0]) if self._keys else 0

    def __len__(self) -> int:
        self._merge()
        return self._pending

    def points(self, min_samples: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) float64 mean point per voxel with at least ``min_samples`` points, (M, 3) uint8
        mean colour; sorted by voxel."""
        self._merge()
        if not self._keys:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        sums = self._sums[0]
        if min_samples > 1:
            sums = sums[sums[:, 6] >= min_samples]
        n = sums[:, 6:7]
        return sums[:, :3] / n, np.clip(np.rint(sums[:, 3:6] / n), 0, 255).astype(np.uint8)


class TsdfVolume:
    """Open3D TSDF (tensor ``VoxelBlockGrid``, CPU) fed frame by frame; the cloud is its zero
    crossing. Weights count the frames that saw a voxel (one per integrated frame)."""

    def __init__(self, voxel: float, trunc_voxels: float, max_depth: float):
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        self.voxel = float(voxel)
        self.trunc_voxels = float(trunc_voxels)
        self.max_depth = float(max_depth)
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel,
            block_resolution=_TSDF_BLOCK_RES,
            block_count=_TSDF_BLOCKS,
            device=o3c.Device("CPU:0"),
        )

    def add(self, depth_mm: np.ndarray, rgb: np.ndarray, camera: Camera, pose: Pose) -> None:
        """depth_mm (H, W) uint16, rgb (H, W, 3) uint8, camera PINHOLE, pose cam_from_world."""
        o3d, o3c = self._o3d, self._o3c
        K = camera.K()  # our convention: pixel centres at integers, as Open3D unprojects
        # Open3D's integration reads the pixel at int(u), int(v) (truncation); shifting the
        # principal point by half a pixel makes that the nearest pixel, int(u + 0.5).
        K_lookup = K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        T = o3c.Tensor(pose.matrix(), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_mm)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
        blocks = self._grid.compute_unique_block_coordinates(
            depth, o3c.Tensor(K, o3c.float64), T, 1000.0, self.max_depth, self.trunc_voxels
        )
        Kl = o3c.Tensor(K_lookup, o3c.float64)
        self._grid.integrate(blocks, depth, color, Kl, Kl, T, 1000.0, self.max_depth, self.trunc_voxels)

    def points(self, min_weight: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) float64 zero-crossing points of voxels with weight >= ``min_weight``, (M, 3)
        uint8 colours; sorted by position (Open3D's order depends on its hash map)."""
        # Open3D keeps weights strictly above its threshold; ours are whole frame counts.
        pcd = self._grid.extract_point_cloud(weight_threshold=float(min_weight) - 0.5)
        if "positions" not in pcd.point or len(pcd.point.positions) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        xyz = pcd.point.positions.numpy().astype(np.float64)
        # Open3D stores colours scaled to [0, 1].
        rgb = np.clip(np.rint(pcd.point.colors.numpy() * 255.0), 0, 255).astype(np.uint8)
        order = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))
        return xyz[order], rgb[order]


class PointFusion:
    """``fusion="points"``: back-projected depth pixels averaged in a :class:`VoxelGrid`."""

    def __init__(self, config: RgbdImportConfig):
        self.config = config
        self.grid = VoxelGrid(config.voxel)
        self._rays: dict[Camera, np.ndarray] = {}

    def add(self, depth_mm: np.ndarray, rgb: np.ndarray, camera: Camera, pose: Pose) -> None:
        """depth_mm (H, W) uint16, rgb (H, W, 3) uint8, pose cam_from_world."""
        if camera not in self._rays:
            self._rays[camera] = pixel_rays(camera)
        xyz, pix = backproject(depth_mm, self._rays[camera], pose, self.config.max_depth)
        self.grid.add(xyz, rgb.reshape(-1, 3)[pix])

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        return self.grid.points(self.config.min_samples)


class TsdfFusion:
    """``fusion="tsdf"``: a :class:`TsdfVolume` with the config's voxel, truncation and weight."""

    def __init__(self, config: RgbdImportConfig):
        self.config = config
        self.volume = TsdfVolume(config.voxel, config.trunc_voxels, config.max_depth)

    def add(self, depth_mm: np.ndarray, rgb: np.ndarray, camera: Camera, pose: Pose) -> None:
        self.volume.add(depth_mm, rgb, camera, pose)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        return self.volume.points(self.config.min_weight)


def make_fusion(config: RgbdImportConfig) -> PointFusion | TsdfFusion:
    return TsdfFusion(config) if config.fusion == "tsdf" else PointFusion(config)


# ---------------------------------------------------------------------------- import


def import_rgbd(
    root: str | os.PathLike,
    out: str | os.PathLike,
    config: RgbdImportConfig = RgbdImportConfig(),
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Convert an RGB-D sequence folder into a native dataset at ``out``.

    Returns stats: frames, skipped_invalid_pose, references, queries, fused_frames,
    cloud_points, seconds. Writes ``out/import.json`` with the source and options.
    Nothing is left at ``out`` if anything fails.
    """
    import cv2
    from tqdm import tqdm

    t0 = time.perf_counter()
    root = Path(root)
    frames = find_frames(root)
    for f in frames:
        for p, what in ((f.depth_path, "depth map"), (f.pose_path, "pose file")):
            if not p.is_file():
                raise LimlocError(f"{p}: {what} missing for frame {f.name}")
    poses = [read_pose(f.pose_path) for f in frames]
    skipped = [f for f, p in zip(frames, poses) if p is None]
    if skipped:
        warnings.warn(
            f"{root}: skipped {len(skipped)} frame(s) with NaN/infinite poses (first: {skipped[0].pose_path.name})",
            stacklevel=2,
        )
    kept = [(f, p) for f, p in zip(frames, poses) if p is not None]
    if not kept:
        raise LimlocError(f"{root}: every frame has an invalid (NaN/infinite) pose")

    # One camera per sequence: its intrinsics file (or the root's) and its first image's size.
    cameras: dict[str, Camera] = {}
    for f, _ in kept:
        if f.sequence not in cameras:
            own = root / f.sequence / INTRINSICS_FILE
            path = own if own.is_file() else root / INTRINSICS_FILE
            cameras[f.sequence] = read_intrinsics(path, *image_size(f.color_path))

    roles = np.empty(len(kept), np.uint8)
    seqs = np.array([f.sequence for f, _ in kept])
    for seq in cameras:
        idx = np.flatnonzero(seqs == seq)
        roles[idx] = split_roles(len(idx), config.query_every, config.reference_every)
    if not (roles == ROLE_REFERENCE).any():
        raise LimlocError(f"{root}: no reference frames with these options")

    fusion = make_fusion(config)
    with DatasetWriter(out, overwrite=overwrite) as writer:
        items = tqdm(
            list(zip(kept, roles)), desc="import rgbd", unit="frame", file=sys.stderr, disable=not progress
        )
        for (f, pose), role in items:
            cam = cameras[f.sequence]
            depth = read_depth_mm(f.depth_path, cam.size)
            color = read_image(f.color_path, expect_size=cam.size, against="the sequence's first image")
            if role != ROLE_QUERY:
                fusion.add(depth, color, cam, pose)
            if role != ROLE_OTHER:
                split = "query" if role == ROLE_QUERY else "reference"
                shutil.copyfile(f.color_path, writer.image_path(split, f.name))
                if not cv2.imwrite(str(writer.depth_path(split, f.name)), depth):
                    raise LimlocError(f"{writer.depth_path(split, f.name)}: could not write depth map")
                writer.add_view(split, f.name, cam, pose)
        xyz, rgb = fusion.points()
        if len(xyz) < 4:
            hint = f", or none seen by {config.min_weight:g} frames" if config.fusion == "tsdf" else ""
            raise LimlocError(
                f"{root}: fused cloud has {len(xyz)} points (no valid depth within {config.max_depth} m{hint}?)"
            )
        save_cloud(writer.cloud_path(), xyz, rgb)
        stats = {
            "frames": len(frames),
            "skipped_invalid_pose": len(skipped),
            "references": int((roles == ROLE_REFERENCE).sum()),
            "queries": int((roles == ROLE_QUERY).sum()),
            "fused_frames": int((roles != ROLE_QUERY).sum()),
            "cloud_points": int(len(xyz)),
        }
        meta = {"importer": "rgbd", "source": str(root.resolve()), "options": asdict(config), **stats}
        (writer.tmp / "import.json").write_text(json.dumps(meta, indent=1))
        writer.commit()
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    return stats
