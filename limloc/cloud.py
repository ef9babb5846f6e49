"""Point cloud files: load once into numpy, write atomically."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LimlocError

CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz")


@dataclass(frozen=True)
class Cloud:
    """A registered point cloud in the world frame, metres.

    xyz: (N, 3) float64. rgb: (N, 3) uint8 or None.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        return self.xyz.min(axis=0), self.xyz.max(axis=0)


def validate_xyz(xyz: np.ndarray, what: str = "cloud") -> np.ndarray:
    """Return xyz as (N, 3) float64, or raise naming what is wrong."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise LimlocError(f"{what}: points must have shape (N, 3), got {xyz.shape}")
    xyz = xyz.astype(np.float64, copy=False)
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise LimlocError(f"{what}: {int(bad.sum())} of {len(xyz)} points are NaN or infinite")
    return xyz


def load_cloud(path: str | os.PathLike, min_points: int = 4) -> Cloud:
    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: point cloud file not found")
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        try:
            import laspy
        except ImportError as e:  # pragma: no cover - laspy is a dependency
            raise LimlocError(f"{path}: reading LAS needs the laspy package") from e
        try:
            las = laspy.read(str(path))
        except Exception as e:
            raise LimlocError(f"{path}: unreadable LAS file ({e})") from e
        xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
        rgb = None
        if {"red", "green", "blue"} <= set(las.point_format.dimension_names):
            c = np.stack([las.red, las.green, las.blue], axis=1).astype(np.float64)
            rgb = (c / 256.0 if c.max() > 255 else c).clip(0, 255).astype(np.uint8)
    elif suffix in (".ply", ".pcd"):
        import open3d as o3d

        pcd = o3d.io.read_point_cloud(str(path), format="auto", remove_nan_points=False,
                                      remove_infinite_points=False)
        xyz = np.asarray(pcd.points)
        if len(xyz) == 0 and path.stat().st_size > 0:
            # Open3D reports parse failures only on stderr; a PLY of mesh vertices still loads.
            xyz = _ply_vertices_with_trimesh(path) if suffix == ".ply" else xyz
        rgb = (np.asarray(pcd.colors) * 255).round().astype(np.uint8) if pcd.has_colors() else None
    else:
        raise LimlocError(f"{path}: unsupported cloud format {suffix!r} (use {', '.join(CLOUD_SUFFIXES)})")
    xyz = validate_xyz(xyz, str(path))
    if len(xyz) < min_points:
        raise LimlocError(f"{path}: cloud has {len(xyz)} points, need at least {min_points}")
    return Cloud(xyz, rgb)


def _ply_vertices_with_trimesh(path: Path) -> np.ndarray:
    import trimesh

    try:
        obj = trimesh.load(str(path), process=False)
    except Exception as e:
        raise LimlocError(f"{path}: unreadable PLY file ({e})") from e
    return np.asarray(getattr(obj, "vertices", np.zeros((0, 3))))


def save_cloud(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a binary PLY (float64 xyz, uint8 rgb) atomically."""
    import open3d as o3d

    path = Path(path)
    xyz = validate_xyz(xyz, str(path))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64) / 255.0)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
        raise LimlocError(f"{path}: could not write point cloud")
    os.replace(tmp, path)
