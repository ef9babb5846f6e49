"""Dataset QA: every check of :func:`limloc.dataset.load_dataset`, all of them, plus warnings.

``load_dataset`` stops at the first problem; :func:`validate_dataset` keeps going and collects
every error (up to ``max_per_check`` messages per kind of check, then a count), so one run over
a messy export lists what to fix. Errors are what makes the pipeline refuse the dataset (or
would feed it garbage); warnings are data that loads but is suspect:

* a pose that puts the cloud behind the camera, or almost no cloud points in its frustum;
* a reference image with almost no visible points (hidden point removal, optional);
* duplicate cloud points, a planar / collinear cloud, cloud points at a camera centre;
* a camera far outside the cloud's bounding box;
* unusual intrinsics (principal point outside the image, focal < 0.1 W or > 10 W);
* a uniform image (it gets no keypoints), images on disk that no JSON lists, JSON keys given
  twice (``json`` keeps the last silently), query images without ground truth, a query depth map
  whose size differs from its image.

Nothing here raises on bad data: a check that fails unexpectedly is reported as an error naming
the check, so a bug in a loader cannot hide behind a traceback or an empty report.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera, Pose
from .cloud import load_cloud
from .tiled import TiledCloud, read_by_tiles
from .dataset import check_image_name, find_cloud, parse_camera, parse_pose, read_depth, read_json
from .images import read_image
from .errors import LimlocError
from .rows import bounds, unique_rows

# Messages listed per kind of check; the rest are counted.
MAX_PER_CHECK = 20
# Fewer frustum / visible points than these is "almost none".
MIN_FRUSTUM_POINTS = 100
MIN_VISIBLE_POINTS = 50
# Below this fraction of (sampled) cloud points in front of the camera, the cloud is "behind" it.
MIN_FRONT_FRACTION = 0.01
# A camera centre farther than this many bounding-box diagonals outside the box is "far outside".
FAR_OUTSIDE_DIAGONALS = 0.5
# Cloud points closer than this to a camera centre (metres): VisibilityConfig.near culls them
# and HPR has no direction for them.
AT_CENTRE_M = 1e-3
FOCAL_RANGE_W = (0.1, 10.0)
# Flatness: the smallest principal extent below this fraction of the largest.
FLAT_TOL = 1e-9
SAMPLE_POINTS = 100_000
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}


@dataclass(frozen=True)
class Report:
    """errors: one line each; warnings: one line each; stats: counts (JSON-ready)."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_json(self) -> dict:
        return {"ok": self.ok, "errors": list(self.errors), "warnings": list(self.warnings), "stats": self.stats}


class _Collector:
    """Messages by kind, capped per kind so a dataset with 10k bad images stays readable."""

    def __init__(self, cap: int):
        self.cap = cap
        self.errors: list[str] = []
        self.warnings: list[str] = []
        self.counts: dict[tuple[str, str], int] = {}

    def _add(self, level: str, kind: str, message: str) -> None:
        n = self.counts.get((level, kind), 0) + 1
        self.counts[(level, kind)] = n
        if n <= self.cap:
            (self.errors if level == "error" else self.warnings).append(" ".join(str(message).split()))

    def error(self, kind: str, message: str) -> None:
        self._add("error", kind, message)

    def warn(self, kind: str, message: str) -> None:
        self._add("warning", kind, message)

    def run(self, kind: str, where: str, fn, *args):
        """fn(*args), reporting a LimlocError (or any other failure) as an error of ``kind``."""
        try:
            return fn(*args)
        except LimlocError as e:
            self.error(kind, str(e))
        except Exception as e:  # a loader bug must show up in the report, not as a traceback
            self.error(kind, f"{where}: check failed unexpectedly ({e.__class__.__name__}: {e})")
        return None

    def finish(self, stats: dict) -> Report:
        for (level, kind), n in sorted(self.counts.items()):
            if n > self.cap:
                more = f"... and {n - self.cap} more {kind} {level}s not listed"
                (self.errors if level == "error" else self.warnings).append(more)
        stats = {**stats, "errors": len(self.errors), "warnings": len(self.warnings)}
        return Report(self.errors, self.warnings, stats)


@dataclass(frozen=True)
class _Entry:
    split: str
    name: str
    camera: Camera | None
    pose: Pose | None


def _duplicate_keys(path: Path) -> list[str]:
    """Top-level keys a JSON object file gives more than once (json.loads keeps the last)."""
    try:
        pairs = json.loads(path.read_text(), object_pairs_hook=lambda p: p)
    except Exception:
        return []  # read_json reports unreadable files
    if not isinstance(pairs, list):
        return []
    seen, dup = set(), []
    for item in pairs:
        if isinstance(item, tuple) and len(item) == 2:
            if item[0] in seen and item[0] not in dup:
                dup.append(item[0])
            seen.add(item[0])
    return dup


def _check_image(c: _Collector, img: Path, cam: Camera) -> None:
    """Every check of the one image reader (:func:`limloc.images.read_image`: missing, unreadable,
    unsupported mode, EXIF orientation, wrong size, truncated or corrupt), then uniform (warning)."""
    if not img.is_file():
        c.error("image", f"{img}: image listed in intrinsics.json is missing")
        return
    grey = read_image(img, grayscale=True, expect_size=cam.size)
    lo, hi = int(grey.min()), int(grey.max())
    if lo == hi:
        c.warn("uniform image", f"{img}: image is uniform (grey level {lo}); it will have no keypoints")


def _check_depth(c: _Collector, path: Path, cam: Camera, split: str) -> None:
    try:
        read_depth(path, cam.size)
    except LimlocError as e:
        if split == "reference" or "depth map is" not in str(e):
            raise
        c.warn("depth", str(e))  # a query's depth is not read by any command


def _check_intrinsics(c: _Collector, where: str, cam: Camera) -> None:
    w, h = cam.size
    k = cam.K()
    cx, cy = k[0, 2] + 0.5, k[1, 2] + 0.5  # back to COLMAP's corner convention
    if not (0 <= cx <= w and 0 <= cy <= h):
        c.warn("intrinsics", f"{where}: principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image")
    lo, hi = FOCAL_RANGE_W
    for f in sorted(set(cam.focal_lengths)):
        if f < lo * w or f > hi * w:
            c.warn("intrinsics", f"{where}: focal length {f:g} px is outside [{lo:g}, {hi:g}] x width {w}")


def _load_split(c: _Collector, root: Path, split: str, need_poses: bool, check_images: bool) -> list[_Entry]:
    base = root / split
    intr_path, extr_path = base / "intrinsics.json", base / "extrinsics.json"
    intr = c.run("json", str(intr_path), read_json, intr_path)
    if intr is None:
        return []
    extr: dict = {}
    if need_poses or extr_path.exists():
        extr = c.run("json", str(extr_path), read_json, extr_path)
        if extr is None:
            extr = {}
            need_poses = False  # already reported; no per-image "no pose" on top
    for path, data in ((intr_path, intr), (extr_path, extr)):
        for key in _duplicate_keys(path) if data else []:
            c.warn("json", f"{path}: image {key!r} is listed more than once (the last entry is used)")
    entries = []
    for name in sorted(intr):
        where = f"{intr_path}[{name!r}]"
        # The image path is images/<name>: a name that is no relative path there is not opened.
        named = c.run("intrinsics", where, lambda: check_image_name(name, intr_path) or True)
        cam = c.run("intrinsics", where, parse_camera, intr[name], where)
        pose = None
        if name in extr:
            pose = c.run("pose", f"{extr_path}[{name!r}]", parse_pose, extr[name], f"{extr_path}[{name!r}]")
        elif need_poses or extr:
            c.error("pose", f"{extr_path}: no pose for image {name!r}")
        if cam is not None and named:
            c.run("intrinsics", where, _check_intrinsics, c, where, cam)
            img = base / "images" / name
            if check_images:
                c.run("image", str(img), _check_image, c, img, cam)
            depth = base / "depth" / (name + ".png")
            if c.run("depth", str(depth), depth.is_file):
                c.run("depth", str(depth), _check_depth, c, depth, cam, split)
        entries.append(_Entry(split, name, cam, pose))
    for name in extr:
        if name not in intr:
            c.error("pose", f"{extr_path}: image {name!r} has a pose but no intrinsics")
    c.run("image", str(base / "images"), _unlisted_images, c, base, set(intr))
    return entries


def _unlisted_images(c: _Collector, base: Path, listed: set[str]) -> None:
    images = base / "images"
    if not images.is_dir():
        return
    extra = sorted(
        p.relative_to(images).as_posix()
        for p in images.rglob("*")
        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and p.relative_to(images).as_posix() not in listed
    )
    if extra:
        c.warn("unlisted", f"{images}: {len(extra)} image files not listed in intrinsics.json (e.g. {extra[0]!r})")


def _summary(values: list[int]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values)
    return {"min": int(a.min()), "median": float(np.median(a)), "max": int(a.max())}


def _shape_warnings(c: _Collector, path: Path, n: int, distinct: int, sample: np.ndarray) -> None:
    """Coincident, collinear or planar clouds, from a sample of their distinct points."""
    p = sample - sample.mean(axis=0)
    # Principal extents measured directly (singular values lose digits on flat clouds).
    _, _, vt = np.linalg.svd(p, full_matrices=False)
    extent = np.abs(p @ vt.T).max(axis=0)
    if distinct == 1 or extent[0] == 0:
        c.warn("cloud", f"{path}: all {n} points coincide")
    elif len(extent) < 2 or extent[1] <= FLAT_TOL * extent[0]:
        c.warn("cloud", f"{path}: the cloud is collinear (all points on one line)")
    elif len(extent) < 3 or extent[2] <= FLAT_TOL * extent[0]:
        c.warn("cloud", f"{path}: the cloud is planar (all points on one plane)")


def _duplicate_warning(c: _Collector, path: Path, n: int, distinct: int, stats: dict) -> None:
    stats["duplicate_points"] = int(n - distinct)
    if n - distinct:
        c.warn("cloud", f"{path}: {n - distinct} of {n} points are exact duplicates ({distinct} distinct)")


def _check_cloud_shape(c: _Collector, path: Path, xyz: np.ndarray, stats: dict) -> bool:
    uniq = unique_rows(xyz)[0]
    _duplicate_warning(c, path, len(xyz), len(uniq), stats)
    rows = np.random.default_rng(0).choice(len(uniq), SAMPLE_POINTS, replace=False) if len(uniq) > SAMPLE_POINTS else slice(None)
    _shape_warnings(c, path, len(xyz), len(uniq), uniq[rows])
    return True


def _check_store_shape(c: _Collector, path: Path, cloud, stats: dict) -> bool:
    """:func:`_check_cloud_shape` of a tile store read one tile at a time (every tile checked as a
    build's read checks it): equal points share a tile, so duplicates are counted per tile; the
    shape comes from a per-tile sample."""
    distinct = 0
    for ti in range(len(cloud.store.tiles)):
        distinct += len(unique_rows(cloud.tile_points(ti))[0])
    _duplicate_warning(c, path, len(cloud), distinct, stats)
    _shape_warnings(c, path, len(cloud), distinct, cloud.overview(SAMPLE_POINTS)[1])
    return True


class _WholeCloud:
    """The camera checks' questions answered on a cloud in memory."""

    def __init__(self, xyz: np.ndarray):
        from scipy.spatial import cKDTree

        from .spatial import build_index
        from .visibility import LAZY_INDEX_MIN_POINTS

        self.xyz = xyz
        self.lo, self.hi = bounds(xyz)
        self.tree = cKDTree(xyz)
        self.index = build_index(xyz) if len(xyz) >= LAZY_INDEX_MIN_POINTS else None
        rng = np.random.default_rng(0)
        self.sample = xyz[rng.choice(len(xyz), SAMPLE_POINTS, replace=False)] if len(xyz) > SAMPLE_POINTS else xyz

    def near(self, centre: np.ndarray, r: float) -> int:
        return int(self.tree.query_ball_point(centre, r, return_length=True))

    def frustum(self, camera, pose, cfg) -> int:
        from .visibility import frustum_cull

        return len(frustum_cull(self.xyz, camera, pose, cfg.frustum_margin_px, cfg.near, cfg.far, index=self.index)[0])

    def visible(self, camera, pose, cfg) -> int:
        from .visibility import compute_visibility

        return int(compute_visibility(self.xyz, camera, pose, cfg, index=self.index).visible.sum())


class _StoreCloud:
    """The same questions answered on a tile store (limloc.tiled.TiledCloud) by frustum and by
    the tiles near a point, as a tiled build reads it."""

    def __init__(self, cloud):
        self.cloud = cloud
        self.lo, self.hi = cloud.bounds()
        self.sample = cloud.overview(SAMPLE_POINTS)[1]
        self._part = None

    def near(self, centre: np.ndarray, r: float) -> int:
        lo, hi = self.cloud.tile_boxes()
        gap = np.maximum(0, np.maximum(lo - centre, centre - hi))
        n = 0
        for ti in np.flatnonzero(np.linalg.norm(gap, axis=1) <= r).tolist():
            n += int((np.linalg.norm(self.cloud.tile_points(ti) - centre, axis=1) <= r).sum())
        return n

    def frustum(self, camera, pose, cfg) -> int:
        self._part = (pose, self.cloud.frustum(camera, pose, cfg))
        return len(self._part[1].idx)

    def visible(self, camera, pose, cfg) -> int:
        from .visibility import visibility_of_frustum

        part = self._part[1] if self._part is not None and self._part[0] is pose else self.cloud.frustum(camera, pose, cfg)
        return int(visibility_of_frustum(part.frustum, cfg, keep_shelled=False).visible.sum())


def _check_cameras(c: _Collector, cloud, entries: list[_Entry], visibility: bool, stats: dict) -> None:
    """Camera centres, frustums and visible sets against the cloud (a :class:`_WholeCloud` or a
    :class:`_StoreCloud`)."""
    from .visibility import VisibilityConfig

    cfg = VisibilityConfig()
    lo, hi = cloud.lo, cloud.hi
    diag = float(np.linalg.norm(hi - lo))
    frustum, visible = [], []
    for e in entries:
        if e.camera is None or e.pose is None:
            continue
        where = f"{e.split}/images/{e.name}"
        centre = e.pose.center
        outside = float(np.linalg.norm(np.maximum(0, np.maximum(lo - centre, centre - hi))))
        if outside > FAR_OUTSIDE_DIAGONALS * max(diag, 1e-12):
            c.warn("camera", f"{where}: camera centre is {outside:.3g} m outside the cloud's bounding box "
                             f"(diagonal {diag:.3g} m)")
        near = cloud.near(centre, AT_CENTRE_M)
        if near:
            c.warn("camera", f"{where}: {int(near)} cloud points lie within {AT_CENTRE_M * 1000:g} mm of the camera centre")
        n_frustum = cloud.frustum(e.camera, e.pose, cfg)
        frustum.append(n_frustum)
        if n_frustum < MIN_FRUSTUM_POINTS:
            front = float((e.pose.transform(cloud.sample)[:, 2] > cfg.near).mean())
            if front < MIN_FRONT_FRACTION:
                c.warn("frustum", f"{where}: the cloud is behind the camera ({100 * front:.2g} % of points in front;"
                                  " is the pose cam_from_world instead of world_from_cam?)")
            else:
                c.warn("frustum", f"{where}: only {n_frustum} cloud points in the camera's frustum")
            continue
        if visibility and e.split == "reference":
            n = cloud.visible(e.camera, e.pose, cfg)
            visible.append(n)
            if n < MIN_VISIBLE_POINTS:
                c.warn("visible", f"{where}: only {n} cloud points visible after hidden point removal "
                                  f"({n_frustum} in the frustum)")
    stats["frustum_points"] = _summary(frustum)
    stats["visible_points"] = _summary(visible) if visibility else None


def validate_dataset(path: str | os.PathLike, visibility: bool = True, check_images: bool = True,
                     max_per_check: int = MAX_PER_CHECK) -> Report:
    """Run every check on a dataset directory; never raises on bad data.

    Args:
        path: dataset directory in the native format (limloc.dataset).
        visibility: run hidden point removal per reference image (the slowest check).
        check_images: open every image (existence, size, decoding, uniformity).
        max_per_check: messages listed per kind of check; the rest are counted in one line.
    Returns:
        Report(errors, warnings, stats).
    """
    t0 = time.perf_counter()
    c = _Collector(max(1, int(max_per_check)))
    root = Path(path)
    stats: dict = {"dataset": str(root)}
    if not root.is_dir():
        c.error("dataset", f"{root}: dataset directory not found")
        return c.finish(stats)
    cloud_path = c.run("cloud", str(root), find_cloud, root)
    # A store past the build's threshold is checked as a tiled build reads it: tile by tile.
    tiled = c.run("cloud", str(cloud_path), read_by_tiles, cloud_path) if cloud_path is not None else None
    if tiled is None:  # no cloud, or a store whose index was refused
        cloud = None
    elif tiled:
        cloud = TiledCloud(cloud_path)
    else:
        cloud = c.run("cloud", str(cloud_path), load_cloud, cloud_path)
    refs = _load_split(c, root, "reference", need_poses=True, check_images=check_images)
    if not refs and (root / "reference" / "intrinsics.json").is_file():
        c.error("dataset", f"{root / 'reference' / 'intrinsics.json'}: no reference images")
    queries = _load_split(c, root, "query", False, check_images) if (root / "query").is_dir() else []
    no_gt = [q.name for q in queries if q.pose is None]
    if queries and no_gt:
        c.warn("query", f"{root / 'query'}: {len(no_gt)} of {len(queries)} query images have no ground-truth pose "
                        f"(e.g. {no_gt[0]!r}); evaluate cannot score them")
    stats.update(reference_images=len(refs), query_images=len(queries), query_ground_truth=len(queries) - len(no_gt))
    if cloud is not None:
        lo, hi = cloud.bounds() if tiled else cloud.extent
        stats.update(cloud_points=len(cloud), cloud_min=[float(x) for x in lo], cloud_max=[float(x) for x in hi],
                     cloud_access="tiles" if tiled else "memory")
        if tiled:  # a damaged tile is reported once, by the pass that reads every tile
            read = c.run("cloud", str(cloud_path), _check_store_shape, c, cloud_path, cloud, stats) is not None
        else:
            read = c.run("cloud", str(cloud_path), _check_cloud_shape, c, cloud_path, cloud.xyz, stats) is not None
        readers = c.run("camera", str(root), _StoreCloud if tiled else _WholeCloud, cloud if tiled else cloud.xyz) \
            if read else None
        if readers is not None:
            c.run("camera", str(root), _check_cameras, c, readers, refs + queries, visibility, stats)
    stats["seconds"] = time.perf_counter() - t0
    return c.finish(stats)


def format_report(report: Report) -> str:
    """Human-readable report: a summary line, then one line per error and warning."""
    s = report.stats
    lines = [f"{s.get('dataset', '?')}: {len(report.errors)} errors, {len(report.warnings)} warnings"]
    lines += [f"error: {m}" for m in report.errors]
    lines += [f"warning: {m}" for m in report.warnings]
    facts = []
    for key, label in (("reference_images", "reference images"), ("query_images", "query images"),
                       ("cloud_points", "cloud points"), ("duplicate_points", "duplicate points")):
        if key in s:
            facts.append(f"{label} {s[key]:,}")
    for key, label in (("frustum_points", "frustum points"), ("visible_points", "visible points")):
        if s.get(key):
            v = s[key]
            facts.append(f"{label} min {v['min']:,} / median {v['median']:,.0f} / max {v['max']:,}")
    if facts:
        lines.append("; ".join(facts))
    return "\n".join(lines)
