"""The LiM-Loc map builder (paper sections 3.2-3.3): LiDAR cloud + posed images -> hloc-format map.

Per reference image (:func:`process_reference_image`, pure, picklable in and out so it can run
in worker processes): extract features, remove hidden points, render the virtual image of the
visible points (splatted by the cloud spacing, :mod:`limloc.virtual_image`; the spacing is
estimated once per cloud by :func:`build_map` unless the config gives it), lift every keypoint to
the cloud point under it. :func:`build_map` then gives
each cloud point hit by at least one keypoint one Point3D (its exact LiDAR coordinates and
colour; every hitting keypoint of every image is in its track), writes the map with
:mod:`limloc.mapio` and a ``stats.json``.

With ground-truth reference depth maps, the build also measures:

* visibility precision/recall of the predicted visible set over the frustum points, against the
  depth map (truth: |z - depth| <= max(3 cm, 2 %), loose: max(6 cm, 4 %)); points on pixels
  without depth are left out; micro-averaged over images;
* the lift error: distance between a keypoint's lifted point and the depth map's back-projection
  at the keypoint (keypoints on pixels without depth left out).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import LimlocError
from .features import FeatureConfig, Features, extract_features
from .lift import REASONS, LiftConfig, lift_keypoints
from .virtual_image import VirtualImageConfig, estimate_spacing, pixel_of, render_virtual_image
from .visibility import VisibilityConfig, compute_visibility, visibility_ground_truth

# Ground-truth tolerances max(abs m, rel * depth): strict and loose.
GT_TOL = (0.03, 0.02)
GT_TOL_LOOSE = (0.06, 0.04)
LIFT_ERROR_THRESHOLDS = (0.01, 0.03, 0.10)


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
    if view.pose is None:
        raise LimlocError(f"{view.image_path}: reference image has no pose")
    t0 = time.perf_counter()
    times = {}
    feats = extract_features(view.load_image(grayscale=True), config.features, what=str(view.image_path))
    if feats.image_size != view.camera.size:
        raise LimlocError(
            f"{view.image_path}: image is {feats.image_size[0]}x{feats.image_size[1]} "
            f"but the camera is {view.camera.width}x{view.camera.height}"
        )
    t1 = time.perf_counter()
    times["features"] = t1 - t0
    vis = compute_visibility(xyz, view.camera, view.pose, config.visibility)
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
    t4 = time.perf_counter()
    times["lift"] = t4 - t3

    vis_counts = errors = None
    if with_ground_truth and view.depth_path is not None:
        depth = view.load_depth()
        if depth.shape != (view.camera.height, view.camera.width):
            raise LimlocError(f"{view.depth_path}: depth map is {depth.shape[::-1]}, camera is {view.camera.size}")
        pts = view.pose.transform(xyz[vis.frustum_idx])
        uv, _ = view.camera.project(pts)
        vis_counts = {
            "strict": visibility_counts(pts, uv, vis.visible, depth, GT_TOL),
            "loose": visibility_counts(pts, uv, vis.visible, depth, GT_TOL_LOOSE),
        }
        hit = lift.point_idx >= 0
        errors = lift_errors(
            feats.keypoints[hit], view.pose.transform(xyz[lift.point_idx[hit]]), view.camera, depth
        )
        times["ground_truth"] = time.perf_counter() - t4
    return ImageResult(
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
    )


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


def build_map(
    dataset,
    out_dir: str | os.PathLike,
    config: BuildConfig = BuildConfig(),
    progress: bool = True,
    overwrite: bool = False,
    names: Sequence[str] | None = None,
) -> dict:
    """Build a LiM-Loc map of the dataset's reference images into ``out_dir``.

    Args:
        dataset: a limloc.dataset.Dataset.
        names: build from these reference images only (default: all).
        progress: tqdm progress bar on stderr.
    Returns:
        The stats dict, also written to out_dir/stats.json: ``images`` {name: {keypoints, lifted,
        lift_ratio, visible_points, frustum_points, seconds}}, ``totals`` {images, keypoints, lifted,
        lift_ratio, points3D, seconds}, ``lift_reasons``, ``timings`` (seconds per step, summed),
        ``config`` (with ``virtual_image.spacing`` the spacing used), ``virtual_image`` {spacing
        (metres, None without splatting), spacing_estimated}; with reference depth also ``visibility`` {precision, recall, precision_loose,
        recall_loose} and ``lift_error_m`` {count, median, p90, frac_below_0.01/0.03/0.10}.
    """
    from tqdm import tqdm

    from .mapio import MapWriter

    t0 = time.perf_counter()
    views = list(dataset.references) if names is None else [dataset.reference(n) for n in names]
    if not views:
        raise LimlocError(f"{dataset.root}: no reference images to build a map from")
    cloud = dataset.cloud
    xyz = cloud.xyz
    with_gt = all(v.depth_path is not None for v in views)
    # Once per cloud; the stats record the spacing used.
    spacing = resolve_spacing(xyz, config.virtual_image)
    estimated = spacing is not None and config.virtual_image.spacing is None
    if spacing is not None:
        config = replace(config, virtual_image=replace(config.virtual_image, spacing=spacing))
    results: list[ImageResult] = []
    point_idx: dict[str, np.ndarray] = {}
    out = Path(out_dir)
    with MapWriter(out, overwrite) as writer:
        for view in tqdm(views, desc="build-map", unit="img", file=sys.stderr, disable=not progress):
            r = process_reference_image(view, xyz, config, with_ground_truth=with_gt, spacing=spacing)
            writer.add_features(r.name, r.features)
            point_idx[r.name] = r.point_idx
            # Keep the result without its descriptors: they are in the h5 file now.
            results.append(_slim(r))
        used, pok = compact_points(point_idx)
        colors = cloud.rgb[used] if cloud.rgb is not None else None
        t_write = time.perf_counter()
        stats = summarize(results, len(used), t_write - t0, config)
        stats["virtual_image"] = {"spacing": spacing, "spacing_estimated": estimated}
        writer.finish(views, xyz[used], pok, colors, {"stats.json": json.dumps(stats, indent=1)})
    # Now that the map is in place, record the full time including writing (atomic replace).
    stats["timings"]["write"] = time.perf_counter() - t_write
    stats["totals"]["seconds"] = time.perf_counter() - t0
    tmp = out / ".stats.json.tmp"
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, out / "stats.json")
    return stats


def _slim(r: ImageResult) -> ImageResult:
    f = r.features
    empty = Features(f.keypoints, np.zeros((len(f), 0), np.float32), f.scores, f.image_size)
    return ImageResult(r.name, empty, r.point_idx, r.reason, r.frustum_points, r.visible_points,
                       r.seconds, r.timings, r.vis_counts, r.lift_errors)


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
