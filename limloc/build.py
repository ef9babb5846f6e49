"""The LiM-Loc map builder (paper sections 3.2-3.3): LiDAR cloud + posed images -> hloc-format map.

Per reference image (:func:`process_reference_image`, pure, picklable in and out so it can run
in worker processes): extract features, remove hidden points, render the virtual image of the
visible points (splatted by the cloud spacing, :mod:`limloc.virtual_image`; the spacing is
estimated once per cloud by :func:`build_map` unless the config gives it), lift every keypoint to
the cloud point under it. :func:`build_map` then gives
each cloud point hit by at least one keypoint one Point3D (its exact LiDAR coordinates and
colour; every hitting keypoint of every image is in its track), writes the map with
:mod:`limloc.mapio` and a ``stats.json``.

Running a build (none of it changes the map: results are merged in reference order):

* ``workers=N``: N local processes ('spawn'), each memory-mapping the cloud from a ``.npy`` written
  once into the map's temporary directory, so the cloud is not sent with every task, and the
  cloud's spatial index, built once by this process while the workers start. Callers of build_map
  with workers > 1 in a script need the usual ``if __name__ == "__main__":`` guard of multiprocessing.
* ``executor="dask"``: the same work units on a dask.distributed cluster; the cloud is broadcast
  to the workers once, and the workers read the images and depth maps at the dataset's paths
  (a shared filesystem, or the dataset copied to the same path on every machine) with the same
  limloc version installed.
* ``checkpoint`` / ``resume``: each finished result is stored in ``OUT.partial/`` under a key of
  the config, the cloud, the image's camera, pose and file contents; a resumed build reuses the
  matching ones. The map itself is still written to a temporary sibling and renamed when complete.

With ground-truth reference depth maps, the build also measures:

* visibility precision/recall of the predicted visible set over the frustum points, against the
  depth map (truth: |z - depth| <= max(3 cm, 2 %), loose: max(6 cm, 4 %)); points on pixels
  without depth are left out; micro-averaged over images;
* the lift error: distance between a keypoint's lifted point and the depth map's back-projection
  at the keypoint (keypoints on pixels without depth left out).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import LimlocError
from .features import FeatureConfig, Features, extract_features
from .lift import REASONS, LiftConfig, lift_keypoints, refine_on_surface
from .virtual_image import VirtualImageConfig, estimate_spacing, pixel_of, render_virtual_image
from .visibility import VisibilityConfig, visibility_and_frustum, visibility_ground_truth

# Ground-truth tolerances max(abs m, rel * depth): strict and loose.
GT_TOL = (0.03, 0.02)
GT_TOL_LOOSE = (0.06, 0.04)
LIFT_ERROR_THRESHOLDS = (0.01, 0.03, 0.10)
# Refined points of one cloud point closer than this are one physical point (merge_points).
MERGE_TOL_M = 0.002


@dataclass(frozen=True)
class BuildConfig:
    """Every parameter of a map build."""

    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    virtual_image: VirtualImageConfig = field(default_factory=VirtualImageConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


@dataclass(frozen=True)
class ImageResult:
    """What one reference image contributes to the map.

    features: its Features (the keypoints in map order).
    point_idx: (N,) int64 cloud index per keypoint, -1 not lifted.
    reason: (N,) uint8 limloc.lift LIFT_* code per keypoint.
    frustum_points, visible_points: cloud points in the frustum / kept by visibility.
    timings: seconds per step ("features", "visibility", "render", "lift", "ground_truth").
    vis_counts: with ground truth, {"strict"|"loose": (tp, fp, fn)} over points with depth.
    lift_errors: with ground truth, (K,) float64 metres for lifted keypoints on pixels with depth.
    xyz: (N, 3) float64 world point per keypoint (NaN not lifted) when the lift refines points onto
        their rays (limloc.lift.refine_on_surface); None when every lifted keypoint takes its
        cloud point as it is.
    """

    name: str
    features: Features
    point_idx: np.ndarray
    reason: np.ndarray
    frustum_points: int
    visible_points: int
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)
    vis_counts: dict[str, tuple[int, int, int]] | None = None
    lift_errors: np.ndarray | None = None
    xyz: np.ndarray | None = None

    def points(self, cloud_xyz: np.ndarray) -> np.ndarray:
        """(K, 3) world points of the lifted keypoints, in keypoint order."""
        hit = self.point_idx >= 0
        return self.xyz[hit] if self.xyz is not None else np.asarray(cloud_xyz)[self.point_idx[hit]]

    @property
    def lifted(self) -> int:
        return int((self.point_idx >= 0).sum())

    @property
    def lift_ratio(self) -> float:
        return self.lifted / len(self.point_idx) if len(self.point_idx) else 0.0


def visibility_counts(
    points_cam: np.ndarray, uv: np.ndarray, predicted: np.ndarray, depth: np.ndarray, tol: tuple[float, float]
) -> tuple[int, int, int]:
    """(tp, fp, fn) of ``predicted`` (M,) bool against the depth map, over points with depth.

    Args:
        points_cam: (M, 3) camera-frame points; uv: (M, 2) their pixels (centres at integers).
        depth: (H, W) metres, 0 unknown.
    """
    truth, valid = visibility_ground_truth(points_cam, uv, depth, *tol)
    p, t = predicted[valid], truth[valid]
    return int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())


def frustum_counts(
    frustum, predicted: np.ndarray, depth: np.ndarray, tols: Sequence[tuple[float, float]]
) -> list[tuple[int, int, int]]:
    """:func:`visibility_counts` for several tolerances, from the cull's columns in one depth lookup.

    Args:
        frustum: limloc.visibility.FrustumPoints (M points, finite pixels).
        predicted: (M,) bool; depth: (H, W) metres, 0 unknown.
    """
    h, w = depth.shape
    cu = np.floor(frustum.u + 0.5).astype(np.int64)
    cv = np.floor(frustum.v + 0.5).astype(np.int64)
    inside = np.flatnonzero((cu >= 0) & (cu < w) & (cv >= 0) & (cv < h))
    ref = depth[cv[inside], cu[inside]].astype(np.float64)
    ok = (ref > 0) & np.isfinite(ref)
    inside, ref = inside[ok], ref[ok]
    p = predicted[inside]
    err = np.abs(frustum.z[inside] - ref)
    out = []
    for abs_tol, rel_tol in tols:
        t = err <= np.maximum(abs_tol, rel_tol * ref)
        tp = int(np.count_nonzero(p & t))
        out.append((tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp))
    return out


def lift_errors(
    keypoints: np.ndarray, points_cam: np.ndarray, camera, depth: np.ndarray
) -> np.ndarray:
    """Distances (K,) between lifted points and the depth map's back-projection at their keypoints.

    Args:
        keypoints: (K, 2) pixel coordinates (centres at integers) of lifted keypoints.
        points_cam: (K, 3) their lifted points in the camera frame.
        depth: (H, W) metres, 0 unknown; keypoints on unknown pixels are left out.
    """
    h, w = depth.shape
    pix = pixel_of(keypoints)
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    z = np.zeros(len(pix))
    z[inside] = depth[pix[inside, 1], pix[inside, 0]]
    ok = inside & (z > 0) & np.isfinite(z)
    ref = camera.unproject(keypoints[ok]) * z[ok, None]
    return np.linalg.norm(points_cam[ok] - ref, axis=1)


def resolve_spacing(xyz: np.ndarray, config: VirtualImageConfig) -> float | None:
    """The cloud spacing the virtual images use: None without splatting, else the config's or
    :func:`limloc.virtual_image.estimate_spacing` of the (P, 3) cloud."""
    if not config.splat:
        return None
    return config.spacing if config.spacing is not None else estimate_spacing(xyz)


def render_for_build(xyz: np.ndarray, point_idx: np.ndarray, camera, pose, config: VirtualImageConfig,
                     spacing: float | None):
    """render_virtual_image with the build's virtual image config (spacing from resolve_spacing)."""
    if spacing is None:
        return render_virtual_image(xyz, point_idx, camera, pose)
    return render_virtual_image(xyz, point_idx, camera, pose, spacing=spacing, splat_scale=config.splat_scale,
                                max_splat_px=config.max_splat_px, occlusion=config.occlusion,
                                depth_band=config.depth_band)


def process_reference_image(
    view, xyz: np.ndarray, config: BuildConfig = BuildConfig(), with_ground_truth: bool = True,
    spacing: float | None = None,
) -> ImageResult:
    """Features, visibility, virtual image and lifting for one reference image.

    Args:
        view: a limloc.dataset.View with a pose (its image and depth are read from disk).
        xyz: (P, 3) float64 world cloud.
        with_ground_truth: measure visibility and lift error when the view has a depth map.
        spacing: the cloud spacing in metres for splatting (:func:`resolve_spacing`, computed
            once per cloud by build_map); None takes config.virtual_image.spacing or, when that is
            None too, estimates it here (a k-d tree over the cloud, per call).
    """
    return process_reference_stages(view, xyz, config, with_ground_truth, spacing)[0]


def process_reference_stages(
    view, xyz: np.ndarray, config: BuildConfig = BuildConfig(), with_ground_truth: bool = True,
    spacing: float | None = None, keep_shelled: bool = True, features: Features | None = None,
):
    """:func:`process_reference_image` (same arguments) that also returns the stage outputs.

    keep_shelled: fill the Visibility's ``shelled`` points (False: skip compressing every frustum
        point when nothing will look at them; the result is the same).
    features: the image's features when already extracted with ``config.features`` (a re-lift
        after a pose change); None extracts them.

    Returns:
        (ImageResult, limloc.visibility.Visibility, limloc.virtual_image.VirtualImage).
    """
    if view.pose is None:
        raise LimlocError(f"{view.image_path}: reference image has no pose")
    t0 = time.perf_counter()
    times = {}
    feats = features if features is not None else extract_features(view.load_image(grayscale=True), config.features,
                                                                      what=str(view.image_path))
    if feats.image_size != view.camera.size:
        raise LimlocError(
            f"{view.image_path}: image is {feats.image_size[0]}x{feats.image_size[1]} "
            f"but the camera is {view.camera.width}x{view.camera.height}"
        )
    t1 = time.perf_counter()
    times["features"] = t1 - t0
    vis, frustum = visibility_and_frustum(xyz, view.camera, view.pose, config.visibility,
                                          keep_shelled=keep_shelled)
    t2 = time.perf_counter()
    times["visibility"] = t2 - t1
    if spacing is None:
        spacing = resolve_spacing(xyz, config.virtual_image)
    elif not config.virtual_image.splat:
        spacing = None
    vimg = render_for_build(xyz, vis.visible_idx, view.camera, view.pose, config.virtual_image, spacing)
    t3 = time.perf_counter()
    times["render"] = t3 - t2
    lift = lift_keypoints(feats.keypoints, vimg, config.lift)
    points = None
    if config.lift.refine != "none":
        sp = spacing if spacing is not None else resolve_spacing(xyz, replace(config.virtual_image, splat=True))
        points = refine_on_surface(feats.keypoints, lift.point_idx, vimg, xyz, view.camera, view.pose, sp,
                                   config.lift).xyz
    t4 = time.perf_counter()
    times["lift"] = t4 - t3

    vis_counts = errors = None
    if with_ground_truth and view.depth_path is not None:
        depth = view.load_depth()
        if depth.shape != (view.camera.height, view.camera.width):
            raise LimlocError(f"{view.depth_path}: depth map is {depth.shape[::-1]}, camera is {view.camera.size}")
        # The cull's camera-frame depths and pixels: no second transform of the frustum points.
        strict, loose = frustum_counts(frustum, vis.visible, depth, (GT_TOL, GT_TOL_LOOSE))
        vis_counts = {"strict": strict, "loose": loose}
        hit = lift.point_idx >= 0
        lifted_xyz = points[hit] if points is not None else xyz[lift.point_idx[hit]]
        errors = lift_errors(feats.keypoints[hit], view.pose.transform(lifted_xyz), view.camera, depth)
        times["ground_truth"] = time.perf_counter() - t4
    result = ImageResult(
        name=view.name,
        features=feats,
        point_idx=lift.point_idx.astype(np.int64),
        reason=lift.reason,
        frustum_points=int(len(vis.frustum_idx)),
        visible_points=int(vis.visible.sum()),
        seconds=time.perf_counter() - t0,
        timings=times,
        vis_counts=vis_counts,
        lift_errors=errors,
        xyz=points,
    )
    return result, vis, vimg


def compact_points(point_idx: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Cloud indices per keypoint -> (used (P,) sorted cloud indices, {name: (N,) index into used or -1})."""
    hits = [i[i >= 0] for i in point_idx.values()]
    used = np.unique(np.concatenate(hits)) if hits else np.zeros(0, np.int64)
    out = {}
    for name, idx in point_idx.items():
        c = np.full(len(idx), -1, np.int64)
        c[idx >= 0] = np.searchsorted(used, idx[idx >= 0])
        out[name] = c
    return used.astype(np.int64), out


def merge_points(results: Sequence[ImageResult], cloud_xyz: np.ndarray, tol: float = MERGE_TOL_M
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The map's 3D points from per-image lifts.

    Without refined points (ImageResult.xyz None) a Point3D is a cloud point, and every keypoint
    that took it is in its track. With refined points, keypoints that took the same cloud point
    share a Point3D only when their refined points fall in the same tol-sized cell (the same
    physical point seen twice, e.g. one corner in two images); the Point3D is their mean.

    Returns:
        (points_xyz (P, 3) float64, source (P,) int64 cloud index each came from,
        {name: (N,) int64 index into points_xyz or -1}).
    """
    if all(r.xyz is None for r in results):
        used, pok = compact_points({r.name: r.point_idx for r in results})
        return np.asarray(cloud_xyz)[used].astype(np.float64), used, pok
    if not tol > 0:
        raise LimlocError(f"merge tolerance must be > 0, got {tol}")
    keys, pts = [], []
    for r in results:
        hit = r.point_idx >= 0
        p = r.points(cloud_xyz).astype(np.float64)
        cell = np.floor(p / tol).astype(np.int64)
        keys.append(np.column_stack([r.point_idx[hit], cell]))
        pts.append(p)
    allk = np.concatenate(keys) if keys else np.zeros((0, 4), np.int64)
    allp = np.concatenate(pts) if pts else np.zeros((0, 3))
    uniq, inv = np.unique(allk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    xyz = np.stack([np.bincount(inv, allp[:, a], minlength=len(uniq)) for a in range(3)], axis=1) / count[:, None]
    pok, start = {}, 0
    for r, k in zip(results, keys):
        c = np.full(len(r.point_idx), -1, np.int64)
        c[r.point_idx >= 0] = inv[start:start + len(k)]
        pok[r.name] = c
        start += len(k)
    return xyz, uniq[:, 0].astype(np.int64), pok


def _ratio(a: float, b: float) -> float | None:
    return float(a / b) if b else None


def summarize(results: Sequence[ImageResult], points3d: int, seconds: float, config: BuildConfig) -> dict:
    """The stats.json content (see the module docstring and build_map)."""
    images = {
        r.name: {
            "keypoints": len(r.point_idx),
            "lifted": r.lifted,
            "lift_ratio": r.lift_ratio,
            "visible_points": r.visible_points,
            "frustum_points": r.frustum_points,
            "seconds": r.seconds,
            "timings": dict(r.timings),
        }
        for r in results
    }
    n_kp = sum(len(r.point_idx) for r in results)
    n_lift = sum(r.lifted for r in results)
    reasons = np.concatenate([r.reason for r in results]) if results else np.zeros(0, np.uint8)
    timings: dict[str, float] = {}
    for r in results:
        for k, v in r.timings.items():
            timings[k] = timings.get(k, 0.0) + v
    stats = {
        "images": images,
        "totals": {
            "images": len(results),
            "keypoints": n_kp,
            "lifted": n_lift,
            "lift_ratio": _ratio(n_lift, n_kp) or 0.0,
            "points3D": int(points3d),
            "seconds": seconds,
        },
        "lift_reasons": {name: int((reasons == code).sum()) for code, name in REASONS.items()},
        "timings": timings,
        "config": config.to_dict(),
    }
    gt = [r for r in results if r.vis_counts is not None]
    if gt and len(gt) == len(results):
        vis = {}
        for key, suffix in (("strict", ""), ("loose", "_loose")):
            tp, fp, fn = (sum(r.vis_counts[key][i] for r in gt) for i in range(3))
            vis["precision" + suffix] = _ratio(tp, tp + fp)
            vis["recall" + suffix] = _ratio(tp, tp + fn)
        vis["tolerance"] = {"strict": list(GT_TOL), "loose": list(GT_TOL_LOOSE)}
        stats["visibility"] = vis
        err = np.concatenate([r.lift_errors for r in gt])
        stats["lift_error_m"] = lift_error_summary(err)
    return stats


def lift_error_summary(err: np.ndarray) -> dict:
    """{count, median, p90, frac_below_<t>} of (K,) errors in metres (None values when K = 0)."""
    out = {"count": int(len(err))}
    out["median"] = float(np.median(err)) if len(err) else None
    out["p90"] = float(np.percentile(err, 90)) if len(err) else None
    for t in LIFT_ERROR_THRESHOLDS:
        out[f"frac_below_{t:.2f}"] = float((err < t).mean()) if len(err) else None
    return out


# ---------------------------------------------------------------------------- running a build

EXECUTORS = ("local", "dask")
CHECKPOINT_SUFFIX = ".partial"
# Results buffered ahead of the next one in reference order, per worker (bounds parent memory).
WINDOW_PER_WORKER = 3
DASK_CONNECT_TIMEOUT_S = 20


def check_run_options(workers: int, executor: str, scheduler: str | None) -> None:
    """Raise LimlocError for a bad ``--workers`` / ``--executor`` / ``--scheduler`` combination."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise LimlocError(f"workers must be an integer >= 1, got {workers!r}")
    if executor not in EXECUTORS:
        raise LimlocError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    if executor == "dask" and not scheduler:
        raise LimlocError("the dask executor needs a scheduler address (--scheduler tcp://HOST:PORT)")
    if executor != "dask" and scheduler:
        raise LimlocError("a scheduler address is only used with the dask executor (--executor dask)")


def checkpoint_dir(out_dir: str | os.PathLike) -> Path:
    """Where a build of ``out_dir`` keeps its finished per-image results: ``OUT.partial/``."""
    out = Path(out_dir)
    return out.with_name(out.name + CHECKPOINT_SUFFIX)


def _hash_array(h, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))


def _hash_file(h, path: Path | None) -> None:
    if path is None:
        h.update(b"-")
        return
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def build_key(config: BuildConfig, xyz: np.ndarray, with_ground_truth: bool) -> str:
    """Identity of everything a per-image result depends on besides the image itself: the code
    version, the config (with the spacing resolved), the ground-truth switch and the (P, 3) cloud."""
    from . import __version__

    h = hashlib.sha256()
    h.update(json.dumps({"version": __version__, "config": config.to_dict(), "gt": bool(with_ground_truth)},
                        sort_keys=True).encode())
    _hash_array(h, np.asarray(xyz, np.float64))
    return h.hexdigest()


def image_key(key: str, view, with_ground_truth: bool) -> str:
    """Identity of one reference image's result: the build key, its name, camera, pose and the
    bytes of its image (and depth map when ground truth is measured)."""
    cam = view.camera
    h = hashlib.sha256()
    h.update(json.dumps([key, view.name, cam.model, cam.width, cam.height,
                         [float(p) for p in cam.params]]).encode())
    _hash_array(h, np.asarray(view.pose.R, np.float64))
    _hash_array(h, np.asarray(view.pose.t, np.float64))
    _hash_file(h, Path(view.image_path))
    _hash_file(h, Path(view.depth_path) if with_ground_truth and view.depth_path is not None else None)
    return h.hexdigest()


class ResultStore:
    """Finished per-image results of a build, one ``<image key>.npz`` each (written to a temporary
    sibling and renamed, so a file that exists is complete). A changed config, cloud, pose or
    image changes the key, so stale results are never reused."""

    def __init__(self, root: Path, keep: bool):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise LimlocError(f"{self.root}: checkpoint path exists and is not a directory")
        if not keep:
            shutil.rmtree(self.root, ignore_errors=True)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.root / f"{key[:40]}.npz"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def save(self, key: str, r: ImageResult) -> None:
        f = r.features
        meta = {"key": key, "name": r.name, "image_size": list(f.image_size), "frustum_points": r.frustum_points,
                "visible_points": r.visible_points, "seconds": r.seconds, "timings": r.timings,
                "vis_counts": r.vis_counts}
        arrays = {"keypoints": f.keypoints, "descriptors": f.descriptors, "scores": f.scores,
                  "point_idx": r.point_idx, "reason": r.reason,
                  "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
        if r.lift_errors is not None:
            arrays["lift_errors"] = r.lift_errors
        if r.xyz is not None:
            arrays["xyz"] = r.xyz
        path = self.path(key)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        try:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    def load(self, key: str, name: str) -> ImageResult | None:
        """The stored result, or None when it is missing or unreadable (it is then recomputed)."""
        try:
            with np.load(self.path(key), allow_pickle=False) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                if meta["key"] != key or meta["name"] != name:
                    return None
                feats = Features(z["keypoints"], z["descriptors"], z["scores"], tuple(meta["image_size"]))
                vis = meta["vis_counts"]
                return ImageResult(
                    name=name, features=feats, point_idx=z["point_idx"], reason=z["reason"],
                    frustum_points=int(meta["frustum_points"]), visible_points=int(meta["visible_points"]),
                    seconds=float(meta["seconds"]), timings=dict(meta["timings"]),
                    vis_counts=None if vis is None else {k: tuple(v) for k, v in vis.items()},
                    lift_errors=z["lift_errors"] if "lift_errors" in z.files else None,
                    xyz=z["xyz"] if "xyz" in z.files else None,
                )
        except (OSError, ValueError, KeyError, LimlocError):
            return None

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def _pack(stages, keep_stages: bool):
    """What a worker sends back: the result, and the stage outputs only when a hook wants them
    (without the shell-compressed points, which nothing downstream reads)."""
    r, vis, vimg = stages
    if not keep_stages:
        return r, None, None
    return r, replace(vis, shelled=None), vimg


# Per-process state of a local worker, set once by _init_worker (the cloud and its spatial index
# are memory-mapped, so all workers share one copy in the page cache).
_WORKER: dict = {}


# Set for the spawned workers (unless the user set them): N processes already fill the cores, and
# idle BLAS threads spinning in one worker steal the core of the other (measured: 2x per image).
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _init_worker(cloud_npy: str, config: BuildConfig, with_gt: bool, spacing: float | None,
                 keep_stages: bool, index_dir: str | None = None) -> None:
    import cv2

    cv2.setNumThreads(1)  # OpenCV's own thread pool, for the same reason as SINGLE_THREAD_ENV
    _WORKER.update(xyz=np.load(cloud_npy, mmap_mode="r"), config=config, with_gt=with_gt, spacing=spacing,
                   keep_stages=keep_stages, index_dir=index_dir)


def _local_task(view):
    w = _WORKER
    if w.get("index_dir"):
        # The parent's index, written while this worker started (before any task was sent).
        from .spatial import load_index
        from .visibility import remember_index

        remember_index(w["xyz"], load_index(w.pop("index_dir")))
    # keep_shelled=False: _pack drops the shelled points anyway.
    return _pack(process_reference_stages(view, w["xyz"], w["config"], w["with_gt"], w["spacing"],
                                          keep_shelled=False), w["keep_stages"])


def _dask_task(view, xyz, config: BuildConfig, with_gt: bool, spacing: float | None, keep_stages: bool):
    # xyz is the worker's copy of the broadcast cloud: the same object for every task on that
    # worker, so limloc.visibility's per-array index cache builds the index once per worker.
    return _pack(process_reference_stages(view, xyz, config, with_gt, spacing, keep_shelled=False), keep_stages)


def _in_order(n: int, submit, wait_first, window: int, on_done):
    """Run tasks 0..n-1 with at most ``window`` ahead of the next one due; yield (i, result) in
    index order. ``submit(i)`` returns a future, ``wait_first(futures)`` the done ones;
    ``on_done(i, result)`` sees each result as soon as it completes (any order)."""
    running: dict = {}
    done: dict[int, object] = {}
    next_submit = next_yield = 0
    while next_yield < n:
        while next_submit < n and next_submit < next_yield + window:
            running[submit(next_submit)] = next_submit
            next_submit += 1
        if next_yield not in done:
            for fut in wait_first(list(running)):
                i = running.pop(fut)
                done[i] = fut.result()
                on_done(i, done[i])
        while next_yield in done:
            yield next_yield, done.pop(next_yield)
            next_yield += 1


def _make_runner(workers: int, client, n: int, args: tuple, scratch: Path):
    """The runner for n images (None when there is nothing to compute). client: a dask Client or
    None (local); args: (xyz, config, with_gt, spacing, keep_stages); scratch: a directory for the
    local workers' cloud file."""
    if n == 0:
        return None
    if client is not None:
        return _DaskPool(client, *args)
    if workers > 1 and n > 1:
        return _LocalPool(min(workers, n), *args, scratch)
    return _Sequential(*args)


class _Sequential:
    """Runs the images one after the other in this process."""

    workers = 1

    def __init__(self, xyz, config, with_gt, spacing, keep_stages):
        self.args = (xyz, config, with_gt, spacing)
        self.keep_stages = keep_stages

    def run(self, views, on_done):
        for i, view in enumerate(views):
            out = process_reference_stages(view, *self.args, keep_shelled=self.keep_stages)
            if not self.keep_stages:
                out = (out[0], None, None)
            on_done(i, out)
            yield i, out

    def close(self):
        pass


class _LocalPool:
    """Worker processes on this machine ('spawn': no inherited thread pools or locks) that map the
    cloud from a .npy file instead of receiving it with every task."""

    def __init__(self, workers, xyz, config, with_gt, spacing, keep_stages, scratch: Path):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from .spatial import build_index, save_index
        from .visibility import LAZY_INDEX_MIN_POINTS

        self.workers = workers
        self.npy = scratch / "cloud.npy"
        xyz = np.ascontiguousarray(xyz, np.float64)
        np.save(self.npy, xyz)
        # One spatial index for all workers, memory-mapped like the cloud (as compute_visibility
        # would build it lazily in each).
        self.index_dir = scratch / "cloud-index" if len(xyz) >= LAZY_INDEX_MIN_POINTS else None
        # Workers are spawned on submit and inherit the environment then: keep it until close.
        self.env = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV if k not in os.environ}
        os.environ.update({k: "1" for k in self.env})
        try:
            self.pool = ProcessPoolExecutor(
                workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                initargs=(str(self.npy), config, with_gt, spacing, keep_stages,
                          None if self.index_dir is None else str(self.index_dir)))
            # Start the workers now: their imports overlap the index build below.
            for _ in range(workers):
                self.pool.submit(os.getpid)
            if self.index_dir is not None:
                save_index(build_index(xyz), self.index_dir)
        except BaseException:
            self.close()
            raise

    def run(self, views, on_done):
        from concurrent.futures import FIRST_COMPLETED, wait

        yield from _in_order(len(views), lambda i: self.pool.submit(_local_task, views[i]),
                             lambda fs: wait(fs, return_when=FIRST_COMPLETED).done,
                             WINDOW_PER_WORKER * self.workers, on_done)

    def close(self):
        try:
            if hasattr(self, "pool"):
                self.pool.shutdown(wait=True, cancel_futures=True)
        finally:
            for k in self.env:
                os.environ.pop(k, None)
            self.npy.unlink(missing_ok=True)
            if self.index_dir is not None:
                shutil.rmtree(self.index_dir, ignore_errors=True)


def connect_dask(scheduler: str):
    """A dask.distributed Client of the scheduler at ``scheduler``, or LimlocError."""
    try:
        from distributed import Client
    except ImportError as e:
        raise LimlocError("the dask executor needs the 'distributed' package (pip install "
                          "'dask[distributed]')") from e
    try:
        return Client(scheduler, timeout=f"{DASK_CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError, ValueError) as e:
        raise LimlocError(f"cannot connect to the dask scheduler at {scheduler} ({e})") from e


class _DaskPool:
    """Tasks on a dask.distributed cluster. The cloud is broadcast once to every worker; images and
    depth maps are read by the workers, so they must see the dataset at the same path."""

    def __init__(self, client, xyz, config, with_gt, spacing, keep_stages):
        self.client = client
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        self.workers = max(n, 1)  # sizes the submission window only
        self.cloud = client.scatter(np.ascontiguousarray(xyz, np.float64), broadcast=True)
        self.args = (config, with_gt, spacing, keep_stages)
        self.futures: list = []

    def run(self, views, on_done):
        from distributed import wait

        def submit(i):
            fut = self.client.submit(_dask_task, views[i], self.cloud, *self.args, pure=False,
                                     key=f"limloc-build-{i}-{uuid.uuid4().hex}")
            self.futures.append(fut)
            return fut

        yield from _in_order(len(views), submit,
                             lambda fs: wait(fs, return_when="FIRST_COMPLETED").done,
                             WINDOW_PER_WORKER * self.workers, on_done)

    def close(self):
        # The client belongs to build_map, which closes it.
        self.client.cancel([f for f in self.futures if not f.done()] + [self.cloud])


def build_map(
    dataset,
    out_dir: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    progress: bool = True,
    overwrite: bool = False,
    names: Sequence[str] | None = None,
    workers: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
    checkpoint: bool = False,
    resume: bool = False,
    on_result=None,
    extra_stats: dict | None = None,
) -> dict:
    """Build a LiM-Loc map of the dataset's reference images into ``out_dir``.

    The per-image work (:func:`process_reference_stages`) runs in this process (workers=1), in
    ``workers`` local processes, or on a dask cluster; results are merged in reference order, so
    the map does not depend on how it was run.

    Args:
        dataset: a limloc.dataset.Dataset.
        names: build from these reference images only (default: all).
        progress: tqdm progress bar on stderr.
        workers: local worker processes (executor "local"); 1 runs in this process.
        executor: "local" or "dask" (then ``scheduler`` is the address of a dask.distributed
            scheduler; its workers must see the dataset directory at the same path).
        checkpoint: keep each finished per-image result in ``OUT.partial/`` (:func:`checkpoint_dir`)
            until the map is complete, so that an interrupted build can be resumed.
        resume: reuse the results in ``OUT.partial/`` that match this build (same config, cloud,
            pose and image); implies checkpoint.
        on_result: called as ``on_result(index, view, result, visibility, vimg)`` in reference
            order with the ImageResult (descriptors included), the limloc.visibility.Visibility
            (its ``shelled`` dropped in worker processes) and the VirtualImage; both are None for
            results reused from a checkpoint.
        extra_stats: more top-level entries for stats.json (e.g. ``pose_refinement``).
    Returns:
        The stats dict, also written to out_dir/stats.json: ``images`` {name: {keypoints, lifted,
        lift_ratio, visible_points, frustum_points, seconds, timings (seconds per step)}},
        ``totals`` {images, keypoints, lifted, lift_ratio, points3D, seconds}, ``lift_reasons``,
        ``timings`` (seconds per step, summed), ``config`` (with ``virtual_image.spacing`` the
        spacing used), ``virtual_image`` {spacing (metres, None without splatting),
        spacing_estimated}, ``run`` {executor, workers, reused (images taken from the checkpoint),
        computed}; with reference depth also ``visibility`` {precision, recall, precision_loose,
        recall_loose} and ``lift_error_m`` {count, median,
        p90, frac_below_0.01/0.03/0.10}.
    """
    t0 = time.perf_counter()
    check_run_options(workers, executor, scheduler)
    views = list(dataset.references) if names is None else [dataset.reference(n) for n in names]
    if not views:
        raise LimlocError(f"{dataset.root}: no reference images to build a map from")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise LimlocError(f"{out}: output exists (pass --overwrite to replace it)")
    # Connect before loading anything: an unreachable scheduler fails at once.
    client = connect_dask(scheduler) if executor == "dask" else None
    try:
        return _build(dataset, views, out, config, progress, overwrite, workers, executor, client, checkpoint,
                      resume, on_result, t0, extra_stats or {})
    finally:
        if client is not None:
            client.close()


def _build(dataset, views, out, config, progress, overwrite, workers, executor, client, checkpoint, resume,
           on_result, t0, extra_stats) -> dict:
    from tqdm import tqdm

    from .mapio import MapWriter

    cloud = dataset.cloud
    xyz = cloud.xyz
    with_gt = all(v.depth_path is not None for v in views)
    # Once per cloud; the stats record the spacing used.
    spacing = resolve_spacing(xyz, config.virtual_image)
    estimated = spacing is not None and config.virtual_image.spacing is None
    if spacing is not None:
        config = replace(config, virtual_image=replace(config.virtual_image, spacing=spacing))
    elif config.lift.refine != "none" and config.virtual_image.spacing is None:
        # Exact-pixel rendering still needs the spacing for the refinement's neighbourhoods.
        config = replace(config, virtual_image=replace(config.virtual_image, spacing=estimate_spacing(xyz)))
        estimated = True
    store = keys = None
    cached = [False] * len(views)
    if checkpoint or resume:
        key = build_key(config, xyz, with_gt)
        keys = [image_key(key, v, with_gt) for v in views]
        store = ResultStore(checkpoint_dir(out), keep=resume)
        cached = [resume and store.has(k) for k in keys]
    todo = [i for i, c in enumerate(cached) if not c]
    keep_stages = on_result is not None
    reused = 0
    if resume and progress:
        print(f"build-map: reusing {sum(cached)} of {len(views)} images from {store.root}", file=sys.stderr)

    def on_done(j: int, stages) -> None:
        if store is not None:
            store.save(keys[todo[j]], stages[0])

    results: list[ImageResult] = []
    with MapWriter(out, overwrite) as writer:
        runner = _make_runner(workers, client, len(todo), (xyz, config, with_gt, spacing, keep_stages), writer.tmp)
        with contextlib.ExitStack() as stack:
            if runner is not None:
                stack.callback(runner.close)
            computed = runner.run([views[i] for i in todo], on_done) if runner is not None else iter(())
            bar = stack.enter_context(tqdm(total=len(views), desc="build-map", unit="img", file=sys.stderr,
                                           disable=not progress))
            for i, view in enumerate(views):
                r = vis = vimg = None
                if cached[i]:
                    r = store.load(keys[i], view.name)
                    if r is None:  # unreadable: compute it here
                        r, vis, vimg = process_reference_stages(view, xyz, config, with_gt, spacing)
                        store.save(keys[i], r)
                    else:
                        reused += 1
                else:
                    j, (r, vis, vimg) = next(computed)
                    assert todo[j] == i, "results must arrive in reference order"
                writer.add_features(r.name, r.features)
                if on_result is not None:
                    on_result(i, view, r, vis, vimg)
                # Keep the result without its descriptors: they are in the h5 file now.
                results.append(_slim(r))
                bar.update()
        points, used, pok = merge_points(results, xyz)
        colors = cloud.rgb[used] if cloud.rgb is not None else None
        t_write = time.perf_counter()
        stats = summarize(results, len(used), t_write - t0, config)
        stats["virtual_image"] = {"spacing": spacing, "spacing_estimated": estimated}
        stats["run"] = {"executor": executor, "workers": runner.workers if runner is not None else 0,
                        "reused": reused, "computed": len(views) - reused}
        stats.update(extra_stats)
        writer.finish(views, points, pok, colors, {"stats.json": json.dumps(stats, indent=1)})
    # Now that the map is in place, record the full time including writing (atomic replace).
    stats["timings"]["write"] = time.perf_counter() - t_write
    stats["totals"]["seconds"] = time.perf_counter() - t0
    tmp = out / ".stats.json.tmp"
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, out / "stats.json")
    if store is not None:
        store.remove()
    return stats


def _slim(r: ImageResult) -> ImageResult:
    f = r.features
    empty = Features(f.keypoints, np.zeros((len(f), 0), np.float32), f.scores, f.image_size)
    return ImageResult(r.name, empty, r.point_idx, r.reason, r.frustum_points, r.visible_points,
                       r.seconds, r.timings, r.vis_counts, r.lift_errors, r.xyz)


def format_stats(stats: dict) -> str:
    """A short human summary of build stats."""
    t = stats["totals"]
    lines = [
        f"images      {t['images']}",
        f"keypoints   {t['keypoints']:,}",
        f"lifted      {t['lifted']:,} ({100 * t['lift_ratio']:.1f} %)",
        f"points3D    {t['points3D']:,}",
        f"seconds     {t['seconds']:.1f} ({t['seconds'] / max(t['images'], 1):.2f} per image)",
    ]
    v = stats.get("visibility")
    if v:
        f = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        lines.append(
            f"visibility  precision {f(v['precision'])}, recall {f(v['recall'])} "
            f"(loose: {f(v['precision_loose'])}, {f(v['recall_loose'])})"
        )
    e = stats.get("lift_error_m")
    if e and e["count"]:
        lines.append(
            f"lift error  median {100 * e['median']:.2f} cm, p90 {100 * e['p90']:.2f} cm, "
            f"< 1/3/10 cm: {100 * e['frac_below_0.01']:.1f} / {100 * e['frac_below_0.03']:.1f} / "
            f"{100 * e['frac_below_0.10']:.1f} %"
        )
    return "\n".join(lines)
