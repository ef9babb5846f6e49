"""Image-only points from COLMAP's own point triangulator, from known poses (pycolmap).

The pairs, features and verified matches come from :mod:`limloc.baseline` (the same as the DLT
baseline's). They go into a COLMAP database through pycolmap's ``Database`` API, laid out as
pycolmap 4 expects: cameras, one trivial rig and frame per image, images, keypoints in COLMAP's
pixel convention (+0.5), each pair's raw matches, and a two-view geometry whose inliers are the
matches verified against the known relative pose (``CALIBRATED``, with that pose and its essential
matrix). ``pycolmap.triangulate_points`` then runs COLMAP's point triangulator on the posed images,
the step hloc's ``triangulation.py`` calls: per-image triangulation, track completion and merging,
retriangulation, bundle adjustment of the points with every pose held fixed, and COLMAP's default
filters (4 px reprojection error, 1.5 deg triangulation angle, tracks of three or more images).
Nothing here triangulates by hand.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .camera import COLMAP_PIXEL_OFFSET, Pose
from .errors import LimlocError

DATABASE_FILE = "database.db"


@dataclass(frozen=True)
class PairMatches:
    """One reference pair: image indices i < j, raw matches and those verified with the known poses.

    raw, verified: (K, 2) int64 keypoint index pairs (index in image i, index in image j).
    """

    i: int
    j: int
    raw: np.ndarray
    verified: np.ndarray


def essential_matrix(cam2_from_cam1: Pose) -> np.ndarray:
    """(3, 3) E = [t]x R, so that x2^T E x1 = 0 for normalised image points of a scene point."""
    t = cam2_from_cam1.t
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ cam2_from_cam1.R


def two_view_geometry(pose1: Pose, pose2: Pose, inliers: np.ndarray) -> pycolmap.TwoViewGeometry:
    """A calibrated two-view geometry from known cam_from_world poses, with the given inlier matches."""
    rel = pose2 @ pose1.inverse()
    tvg = pycolmap.TwoViewGeometry()
    tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    tvg.cam2_from_cam1 = rel.to_rigid3d()
    tvg.E = essential_matrix(rel)
    tvg.inlier_matches = np.ascontiguousarray(inliers, dtype=np.uint32).reshape(-1, 2)
    return tvg


def posed_reconstruction(views: Sequence, keypoints: Mapping[str, np.ndarray]) -> pycolmap.Reconstruction:
    """The reference images as a COLMAP model without points (ids as in :func:`limloc.mapio.build_reconstruction`)."""
    from .mapio import build_reconstruction

    return build_reconstruction(views, keypoints, np.zeros((0, 3)),
                                {v.name: np.full(len(keypoints[v.name]), -1, np.int64) for v in views})


def write_database(path: str | os.PathLike, rec: pycolmap.Reconstruction, keypoints: Mapping[str, np.ndarray],
                   poses: Sequence[Pose], pairs: Sequence[PairMatches]) -> Path:
    """Write a COLMAP database for known-pose triangulation.

    Args:
        rec: the posed model (:func:`posed_reconstruction`); its camera, rig, frame and image ids are
            kept, image ``k`` (0-based, as in ``pairs``) being image id ``k + 1``.
        keypoints: {image name: (N, 2) float32} in our convention (pixel centres at integers).
        poses: cam_from_world per image, in image-id order.
        pairs: matches per pair; raw go to the matches table, verified to the two-view geometries.
    """
    path = Path(path)
    if path.exists():
        path.unlink()
    n = len(poses)
    db = pycolmap.Database.open(str(path))
    try:
        for _, cam in sorted(rec.cameras.items()):
            db.write_camera(cam, use_camera_id=True)
        for _, rig in sorted(rec.rigs.items()):
            db.write_rig(rig, use_rig_id=True)
        for _, frame in sorted(rec.frames.items()):
            db.write_frame(frame, use_frame_id=True)
        for image_id, im in sorted(rec.images.items()):
            entry = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=image_id)
            entry.frame_id = im.frame_id
            db.write_image(entry, use_image_id=True)
            kp = np.asarray(keypoints[im.name], np.float32).reshape(-1, 2) + np.float32(COLMAP_PIXEL_OFFSET)
            db.write_keypoints(image_id, np.ascontiguousarray(kp))
        for p in pairs:
            if not (0 <= p.i < p.j < n):
                raise LimlocError(f"{path}: pair ({p.i}, {p.j}) is not i < j within {n} images")
            db.write_matches(p.i + 1, p.j + 1, np.ascontiguousarray(p.raw, dtype=np.uint32).reshape(-1, 2))
            db.write_two_view_geometry(p.i + 1, p.j + 1, two_view_geometry(poses[p.i], poses[p.j], p.verified))
    finally:
        db.close()
    return path


def pipeline_options(bundle_adjust: bool = True, seed: int = 0) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's defaults, seeded; ``bundle_adjust=False`` stops after triangulation, track completion
    and retriangulation (no refinement rounds)."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.triangulation.random_seed = seed
    if not bundle_adjust:
        opts.ba_global_max_refinements = 0
    return opts


@contextlib.contextmanager
def _quiet_glog(verbose: bool):
    """COLMAP logs every image at INFO; keep warnings only unless asked."""
    old = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def model_points(rec: pycolmap.Reconstruction, views: Sequence,
                 num_keypoints: Mapping[str, int]) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """A triangulated model -> (xyz (P, 3), colours (P, 3) uint8, {name: (N,) int64 point index or -1})."""
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    pts = rec.points3D
    xyz = np.array([pts[i].xyz for i in ids.tolist()], np.float64).reshape(-1, 3)
    rgb = np.array([pts[i].color for i in ids.tolist()], np.uint8).reshape(-1, 3)
    invalid = pycolmap.INVALID_POINT3D_ID
    pok = {}
    for image_id, v in enumerate(views, start=1):
        pids = np.array([p.point3D_id for p in rec.image(image_id).points2D], dtype=np.uint64)
        if len(pids) != num_keypoints[v.name]:
            raise LimlocError(f"COLMAP model: image {v.name!r} has {len(pids)} points2D, expected {num_keypoints[v.name]}")
        has = pids != invalid
        idx = np.full(len(pids), -1, np.int64)
        idx[has] = np.searchsorted(ids, pids[has].astype(np.int64))
        pok[v.name] = idx
    return xyz, rgb, pok


def image_root(views: Sequence) -> Path | None:
    """The directory every view's image path is ``<root>/<name>`` of, or None."""
    roots = set()
    for v in views:
        p = getattr(v, "image_path", None)
        if p is None:
            return None
        p = Path(p).as_posix()
        if not p.endswith("/" + v.name):
            return None
        roots.add(p[: -len(v.name) - 1])
    return Path(roots.pop()) if len(roots) == 1 else None


def triangulate_colmap(views: Sequence, keypoints: Mapping[str, np.ndarray], pairs: Sequence[PairMatches],
                       bundle_adjust: bool = True, database: str | os.PathLike | None = None,
                       verbose: bool = False, seed: int = 0):
    """Known-pose triangulation with COLMAP's point triangulator.

    Args:
        views: reference views (name, camera, pose; image_path for the point colours).
        keypoints: {name: (N, 2) float32}.
        pairs: verified matches per pair (indices into ``views``).
        bundle_adjust: COLMAP's point-only bundle adjustment (poses fixed) and its filters after
            triangulation.
        database: where to keep the database (default: a temporary file, removed).
    Returns:
        (xyz (P, 3), colours (P, 3) uint8, {name: (N,) int64 point index or -1}, pycolmap.Reconstruction).
    """
    if len(views) < 2:
        raise LimlocError(f"known-pose triangulation needs at least two reference images, got {len(views)}")
    if not any(len(p.verified) for p in pairs):
        raise LimlocError(f"no verified matches between any of the {len(pairs)} reference pairs: nothing to triangulate")
    rec = posed_reconstruction(views, keypoints)
    with tempfile.TemporaryDirectory(prefix="limloc-tri-") as tmp:
        db_path = Path(database) if database is not None else Path(tmp) / DATABASE_FILE
        write_database(db_path, rec, keypoints, [v.pose for v in views], pairs)
        root = image_root(views)
        out = Path(tmp) / "model"
        out.mkdir()
        with _quiet_glog(verbose):
            try:
                tri = pycolmap.triangulate_points(rec, str(db_path), str(root or tmp), str(out),
                                                  options=pipeline_options(bundle_adjust, seed))
            except (ValueError, RuntimeError) as e:  # COLMAP's failed checks come back as these
                raise LimlocError(f"COLMAP point triangulation failed: {e}") from e
        # COLMAP filters inside its refinement loop only; without bundle adjustment that loop does
        # not run, so its filter (the mapper's default thresholds) is applied here, to both.
        mapper = pipeline_options(bundle_adjust, seed).mapper
        pycolmap.ObservationManager(tri).filter_all_points3D(mapper.filter_max_reproj_error, mapper.filter_min_tri_angle)
    xyz, rgb, pok = model_points(tri, views, {v.name: len(keypoints[v.name]) for v in views})
    return xyz, rgb, pok, tri
