"""The per-reference-image pipeline (paper sections 3.2-3.3), one stage at a time.

features -> cull + shell + HPR (:mod:`limloc.visibility`) -> virtual image
(:mod:`limloc.virtual_image`, splatted by the cloud spacing) -> lift (:mod:`limloc.lift`) ->
refine onto the surface -> keypoint fates (:mod:`limloc.fates`) -> ground-truth metrics (when the
reference has a depth map).

:func:`run_reference` runs them all and keeps every intermediate result in a
:class:`ReferenceStages`; given the stages of an earlier run (``reuse``), it recomputes only the
stages whose inputs changed. The map build (:mod:`limloc.build`), the viewer, the rerun log, pose
refinement and QA all call it: nothing else re-implements a stage. :class:`BuildConfig` is the one
parameter object.

Ground truth (reference depth maps):

* visibility precision/recall of the predicted visible set over the frustum points, against the
  depth map (truth: |z - depth| <= max(3 cm, 2 %), loose: max(6 cm, 4 %)); points on pixels
  without depth are left out;
* the lift error: distance between a keypoint's lifted point and the depth map's back-projection
  at the keypoint (keypoints on pixels without depth left out).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Sequence

import numpy as np

from .blockstats import array_blocks, file_blocks, percentiles
from .errors import LimlocError
from .fates import fate_counts, keypoint_fates, occupancy
from .features import FeatureConfig, Features, extract_features
from .lift import Lift, LiftConfig, Refinement, depth_edge_risk, drop_off_ray, lift_keypoints, refine_on_surface
from .tiled import TiledCloud
from .virtual_image import (VirtualImage, VirtualImageConfig, estimate_local_spacing, estimate_spacing, local_spacing,
                            pixel_of, render_virtual_image)
from .visibility import (CHUNK, FrustumPoints, Visibility, VisibilityConfig, visibility_and_frustum,
                         visibility_ground_truth, visibility_of_frustum)

# Ground-truth tolerances max(abs m, rel * depth): strict and loose.
GT_TOL = (0.03, 0.02)
GT_TOL_LOOSE = (0.06, 0.04)


# Settings added after maps were first written, with the value that describes a map without them.
BEFORE_SETTINGS = {
    ("virtual_image", "spacing_mode"): "cloud",
    ("lift", "refine_grow"): 0,
    ("lift", "refine_min_spread"): 0.0,
}


@dataclass(frozen=True)
class BuildConfig:
    """Every parameter of a map build."""

    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    virtual_image: VirtualImageConfig = field(default_factory=VirtualImageConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d, what: str = "config") -> "BuildConfig":
        """The inverse of :meth:`to_dict` (a map's stats.json ``config``); LimlocError naming
        ``what`` for unknown sections or settings and invalid values. Missing ones take the
        defaults, except the settings of :data:`BEFORE_SETTINGS` in a section that is there: a
        map written before they existed was built the way those values say."""
        if not isinstance(d, dict):
            raise LimlocError(f"{what}: must be an object, got {type(d).__name__}")
        parts = {f.name: f.default_factory for f in fields(cls)}
        unknown = set(d) - set(parts)
        if unknown:
            raise LimlocError(f"{what}: unknown sections {sorted(unknown)}")
        out = {}
        for name, factory in parts.items():
            sub = d.get(name, {})
            if not isinstance(sub, dict):
                raise LimlocError(f"{what}.{name}: must be an object, got {type(sub).__name__}")
            if name in d:
                sub = {**{k: v for (sec, k), v in BEFORE_SETTINGS.items() if sec == name}, **sub}
            kind = type(factory())
            known = {f.name for f in fields(kind)}
            bad = set(sub) - known
            if bad:
                raise LimlocError(f"{what}.{name}: unknown settings {sorted(bad)}")
            try:
                out[name] = kind(**sub)
            except (TypeError, ValueError, OverflowError) as e:
                raise LimlocError(f"{what}.{name}: invalid settings ({e})") from e
        return cls(**out)


def resolve_spacing(xyz: np.ndarray, config: VirtualImageConfig):
    """The spacing the stages use (virtual-image discs, refinement neighbourhoods): the config's
    spacing or :func:`limloc.virtual_image.estimate_spacing` of the (P, 3) cloud, as one float
    (``spacing_mode="cloud"``) or (P,) float64 per point (``"local"``, :func:`local_spacing`)."""
    return resolve_spacings(xyz, config)[1]


def resolve_spacings(xyz: np.ndarray, config: VirtualImageConfig, record: dict | None = None):
    """(the cloud's spacing: the config's or estimated, the stages' spacing: that one or per point),
    read from this machine's cache (:mod:`limloc.cache`) when computed before for the same points;
    ``record["spacing_cached"]`` says which."""
    from .cache import SPACING, SPACING_FILE, array_identity, cached_spacing, spacing_key, store

    local = config.spacing_mode == "local"
    hit = None
    if config.spacing is not None and not local:
        value = spacing = config.spacing
    else:
        key = spacing_key(array_identity(xyz), config.spacing, config.spacing_mode)
        hit = cached_spacing(key, len(xyz), local)
        if hit is not None:
            value, path = hit
            try:
                spacing = np.load(path) if local else value
            except (OSError, ValueError):  # removed (or replaced) by another process since: compute it
                hit = None
        if hit is None:
            if config.spacing is None and local:
                value, spacing = estimate_local_spacing(xyz)  # the two searches side by side, the same values
            else:
                value = config.spacing if config.spacing is not None else estimate_spacing(xyz)
                spacing = local_spacing(xyz, value) if local else value
            store(SPACING, key, {"spacing": float(value), "points": len(xyz), "mode": config.spacing_mode},
                  (lambda entry: np.save(entry / SPACING_FILE, np.asarray(spacing, np.float64))) if local else None)
    if record is not None:
        record["spacing_cached"] = hit is not None
    return value, spacing


# The last cloud's resolved spacing: (weakref to the array, its coordinate sum, virtual-image
# config, the estimate, the stages' spacing, whether limloc.cache had it). A build after a
# refinement of the same cloud asks again.
_RESOLVED: list = []


def resolve_config(config: BuildConfig, xyz: np.ndarray, record: dict | None = None):
    """The config a build of this (P, 3) cloud runs with: the spacing estimated once and recorded.

    The result for the last cloud array is kept while that array object lives with the same
    coordinate sum (a refinement and the build after it resolve it once); across processes,
    :mod:`limloc.cache` keeps it (``record["spacing_cached"]``: whether it came from there).

    Returns:
        (config with virtual_image.spacing set, the spacing the stages use
        (:func:`resolve_spacing`: one float or per point, read-only), whether the spacing was estimated).
    """
    import weakref

    from .spatial import cloud_checksum

    estimated = config.virtual_image.spacing is None
    vi = config.virtual_image
    sums = cloud_checksum(xyz) if isinstance(xyz, np.ndarray) else None
    if sums is not None and _RESOLVED:
        ref, had, for_vi, value, spacing, cached = _RESOLVED[0]
        if ref() is xyz and for_vi == vi and np.array_equal(had, sums):
            if record is not None:
                record["spacing_cached"] = cached
            return replace(config, virtual_image=replace(vi, spacing=value)), spacing, estimated
    record = {} if record is None else record
    value, spacing = resolve_spacings(xyz, vi, record)
    config = replace(config, virtual_image=replace(vi, spacing=value))
    if np.ndim(spacing):
        spacing.flags.writeable = False  # shared by every build of this cloud
    _RESOLVED.clear()
    if sums is not None:
        # Forgotten with the array (the per-point spacing is as long as the cloud).
        ref = weakref.ref(xyz, lambda r: _RESOLVED.clear() if _RESOLVED and _RESOLVED[0][0] is r else None)
        _RESOLVED.append((ref, sums, vi, value, spacing, record["spacing_cached"]))
    return config, spacing, estimated


def spacing_summary(config: VirtualImageConfig, spacing, estimated: bool, blocks_of=None) -> dict:
    """A map's stats.json ``virtual_image`` section: the cloud's spacing (None without splatting),
    whether it was estimated, the spacing mode and, per point, how the spacings spread
    (quantiles in metres; ``raised``: the share of points sparser than the cloud's spacing).

    spacing: one float, a (P,) array, or the path of a (P,) float64 .npy file read by the slices
    ``blocks_of`` (a tiled cloud's tiles: limloc.tiled.TiledCloud.tile_slices)."""
    out = {"spacing": config.spacing if config.splat else None, "spacing_estimated": bool(estimated),
           "spacing_mode": config.spacing_mode}
    if isinstance(spacing, (str, os.PathLike)):  # a tiled build's per-point file, read tile by tile
        blocks, n = file_blocks(spacing, blocks_of), blocks_of[-1].stop if blocks_of else 0
        # By blocks (limloc.blockstats): np.percentile's values without every point's spacing in memory.
        q = percentiles(blocks, n, [50, 90, 99])
    elif np.ndim(spacing):
        sp = np.asarray(spacing, np.float64)
        blocks, n = array_blocks(sp), len(sp)
        q = np.percentile(sp, [50, 90, 99]) if n else percentiles(blocks, n, [50, 90, 99])  # in memory already
    else:
        return out
    top, raised = -np.inf, 0
    for b in blocks():
        top = max(top, float(b.max()))
        raised += int(np.count_nonzero(b > config.spacing * (1 + 1e-6)))
    out["local_spacing"] = {"median_m": float(q[0]), "p90_m": float(q[1]), "p99_m": float(q[2]),
                            "max_m": top, "raised": float(raised / n)}
    return out


def cloud_points(cloud, idx: np.ndarray) -> np.ndarray:
    """(K, 3) float64 points ``idx`` of a (P, 3) cloud or of a limloc.tiled.TiledCloud (its rows)."""
    if isinstance(cloud, TiledCloud):
        return cloud.points(idx)
    return np.asarray(cloud)[np.asarray(idx, np.int64)].astype(np.float64)


@dataclass(frozen=True)
class ImageResult:
    """What one reference image contributes to the map (what the build keeps of its stages).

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
    fates: (N,) uint8 limloc.fates id per keypoint.
    edge_risk: (N,) bool, lifted beside a depth edge (:func:`limloc.lift.depth_edge_risk`).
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
    fates: np.ndarray | None = None
    edge_risk: np.ndarray | None = None

    def points(self, cloud_xyz) -> np.ndarray:
        """(K, 3) world points of the lifted keypoints, in keypoint order (cloud_xyz: the (P, 3)
        cloud or a limloc.tiled.TiledCloud)."""
        hit = self.point_idx >= 0
        return self.xyz[hit] if self.xyz is not None else cloud_points(cloud_xyz, self.point_idx[hit])

    @property
    def lifted(self) -> int:
        return int((self.point_idx >= 0).sum())

    @property
    def lift_ratio(self) -> float:
        return self.lifted / len(self.point_idx) if len(self.point_idx) else 0.0

    @property
    def fate_counts(self) -> dict[str, int]:
        return fate_counts(self.fates if self.fates is not None else np.zeros(0, np.uint8))

    @property
    def edge_risk_count(self) -> int | None:
        return None if self.edge_risk is None else int(self.edge_risk.sum())


@dataclass(frozen=True)
class ReferenceStages:
    """Every stage output of one reference image under one BuildConfig.

    config: the config it ran with; spacing: the spacing of splatting and refinement (one float,
    or (P,) per cloud point; :func:`resolve_spacing`).
    visibility: over the frustum points (its ``shelled`` None unless kept). frustum: the cull's
        camera-frame points and pixels (None when dropped, e.g. sent back by a worker process).
    refinement: the lifted points (refined or the cloud points) and which were refined.
    fates: (N,) uint8 limloc.fates id per keypoint. depth: the ground-truth depth map used, or None.
    vis_counts, lift_errors: ground truth (ImageResult), None without a depth map.
    preview: visibility ran on a sample of the cloud (``candidates``): not the map's result.
    edge_risk: (N,) bool, lifted keypoints beside a depth edge (:func:`limloc.lift.depth_edge_risk`).
    """

    name: str
    config: BuildConfig
    spacing: float | np.ndarray | None
    features: Features
    visibility: Visibility
    frustum: FrustumPoints | None
    vimg: VirtualImage
    lift: Lift
    refinement: Refinement
    fates: np.ndarray
    vis_counts: dict[str, tuple[int, int, int]] | None
    lift_errors: np.ndarray | None
    timings: dict[str, float]
    seconds: float
    preview: bool = False
    edge_risk: np.ndarray | None = None

    def result(self) -> ImageResult:
        return ImageResult(
            name=self.name, features=self.features, point_idx=self.lift.point_idx.astype(np.int64),
            reason=self.lift.reason, frustum_points=int(len(self.visibility.frustum_idx)),
            visible_points=int(self.visibility.visible.sum()), seconds=self.seconds, timings=dict(self.timings),
            vis_counts=self.vis_counts, lift_errors=self.lift_errors,
            xyz=self.refinement.xyz if self.config.lift.refine != "none" else None, fates=self.fates,
            edge_risk=self.edge_risk,
        )

    def in_cloud(self, idx: np.ndarray) -> "ReferenceStages":
        """These stages, run on a part of a cloud (its points ``idx`` (K,) int64), with every
        point index mapped to the whole cloud (``spacing`` stays the part's)."""
        idx = np.asarray(idx, np.int64)

        def m(a):
            a = np.asarray(a)
            out = np.full(a.shape, -1, np.int64)
            hit = a >= 0
            out[hit] = idx[a[hit]]
            return out

        vis = replace(self.visibility, frustum_idx=idx[self.visibility.frustum_idx])
        fr = None if self.frustum is None else replace(self.frustum, idx=idx[self.frustum.idx])
        return replace(self, visibility=vis, frustum=fr, vimg=replace(self.vimg, index=m(self.vimg.index)),
                       lift=replace(self.lift, point_idx=m(self.lift.point_idx)))

    def slim(self) -> "ReferenceStages":
        """Without the frustum columns and shelled points (what a worker process sends back)."""
        return replace(self, frustum=None, visibility=replace(self.visibility, shelled=None))


# ---------------------------------------------------------------------------- the stages


def stage_features(view, config: FeatureConfig) -> Features:
    """The reference image's features (grayscale, as every map builder reads it)."""
    feats = extract_features(view.load_image(grayscale=True), config, what=str(view.image_path))
    if feats.image_size != view.camera.size:
        raise LimlocError(
            f"{view.image_path}: image is {feats.image_size[0]}x{feats.image_size[1]} "
            f"but the camera is {view.camera.width}x{view.camera.height}"
        )
    return feats


def stage_visibility(view, xyz: np.ndarray, config: VisibilityConfig, keep_shelled: bool = True,
                     candidates: np.ndarray | None = None, frustum: FrustumPoints | None = None,
                     cull_seconds: float = 0.0) -> tuple[Visibility, FrustumPoints]:
    """Frustum cull, shell compression and hidden point removal.

    candidates: (C,) cloud indices to run on (a preview sample) instead of the whole (P, 3) cloud;
        the returned indices are into the whole cloud either way.
    frustum: the cull of xyz already done (a tile store's frustum read, which took
        ``cull_seconds``): only hidden point removal runs.
    """
    if frustum is not None:
        return visibility_of_frustum(frustum, config, keep_shelled, cull_seconds), frustum
    if candidates is None:
        return visibility_and_frustum(xyz, view.camera, view.pose, config, keep_shelled=keep_shelled)
    cand = np.asarray(candidates, np.int64)
    vis, fr = visibility_and_frustum(np.asarray(xyz)[cand], view.camera, view.pose, config, keep_shelled=keep_shelled)
    return replace(vis, frustum_idx=cand[vis.frustum_idx]), replace(fr, idx=cand[fr.idx])


def stage_render(view, xyz: np.ndarray, visibility: Visibility, config: VirtualImageConfig,
                 spacing, frustum: FrustumPoints | None = None) -> VirtualImage:
    """The virtual image of the visible points (splatted with ``spacing``, one or per point, when
    config.splat; else exact pixels). frustum: the cull ``visibility`` ran on, whose depths and
    pixels of the visible points are drawn instead of projecting them again."""
    projected = None
    if frustum is not None:
        v = np.flatnonzero(visibility.visible)
        projected = (np.take(frustum.z, v), np.stack([np.take(frustum.u, v), np.take(frustum.v, v)], axis=1))
    if spacing is None or not config.splat:
        return render_virtual_image(xyz, visibility.visible_idx, view.camera, view.pose, projected=projected)
    return render_virtual_image(xyz, visibility.visible_idx, view.camera, view.pose, spacing=spacing,
                                splat_scale=config.splat_scale, max_splat_px=config.max_splat_px,
                                occlusion=config.occlusion, depth_band=config.depth_band, projected=projected)


def stage_refine(view, xyz: np.ndarray, features: Features, lift: Lift, vimg: VirtualImage, config: BuildConfig,
                 spacing) -> tuple[Lift, Refinement]:
    """The lifted keypoints' points, moved onto the fitted surface where config.lift.refine says so;
    the lift without the keypoints whose unrefined point lies off their ray (:func:`drop_off_ray`)."""
    if config.lift.refine == "none":
        out = np.full((len(lift.point_idx), 3), np.nan)
        hit = lift.point_idx >= 0
        out[hit] = np.asarray(xyz)[lift.point_idx[hit]]
        return lift, Refinement(out, np.zeros(len(hit), bool))
    sp = spacing if spacing is not None else resolve_spacing(xyz, config.virtual_image)
    ref = refine_on_surface(features.keypoints, lift.point_idx, vimg, xyz, view.camera, view.pose, sp, config.lift)
    return drop_off_ray(features.keypoints, lift, ref, view.camera, view.pose, sp, config.lift)


def stage_fates(view, features: Features, lift: Lift, refinement: Refinement, visibility: Visibility,
                frustum: FrustumPoints, config: LiftConfig) -> np.ndarray:
    """(N,) uint8 fate per keypoint (limloc.fates), from the lift and the removed frustum points."""
    removed = occupancy(frustum.u, frustum.v, view.camera.size, ~visibility.visible)
    return keypoint_fates(features.keypoints, lift.point_idx, lift.reason, refinement.refined, removed,
                          view.camera.size, config.max_px)


def stage_edge_risk(view, features: Features, refinement: Refinement, vimg: VirtualImage,
                    config: LiftConfig) -> np.ndarray:
    """(N,) bool: lifted keypoints whose point's depth disagrees with pixels around them."""
    z = np.full(len(refinement.xyz), np.nan)
    hit = np.isfinite(refinement.xyz).all(axis=1)
    z[hit] = view.pose.transform(refinement.xyz[hit])[:, 2]
    return depth_edge_risk(features.keypoints, z, vimg, config)


def stage_ground_truth(view, depth: np.ndarray, features: Features, lift: Lift, refinement: Refinement,
                       visibility: Visibility, frustum: FrustumPoints):
    """(vis_counts {"strict"|"loose": (tp, fp, fn)}, lift errors (K,) metres) against a depth map."""
    if depth.shape != (view.camera.height, view.camera.width):  # View.load_depth checks it: a depth from elsewhere
        raise LimlocError(f"{view.depth_path}: depth map is {depth.shape[1]}x{depth.shape[0]} but the image is "
                          f"{view.camera.width}x{view.camera.height}")
    # The cull's camera-frame depths and pixels: no second transform of the frustum points.
    strict, loose = frustum_counts(frustum, visibility.visible, depth, (GT_TOL, GT_TOL_LOOSE))
    hit = lift.point_idx >= 0
    errors = lift_errors(features.keypoints[hit], view.pose.transform(refinement.xyz[hit]), view.camera, depth)
    return {"strict": strict, "loose": loose}, errors


def _same(a, b) -> bool:
    return a is not None and b is not None and a == b


def _same_spacing(a, b) -> bool:
    # Per-point spacings are the same array (one per cloud and config), not compared point by point.
    if np.ndim(a) or np.ndim(b):
        return a is b
    return a == b


def run_reference(
    view, xyz: np.ndarray, config: BuildConfig = BuildConfig(), with_ground_truth: bool = True,
    spacing: float | None = None, keep_shelled: bool = True, features: Features | None = None,
    reuse: ReferenceStages | None = None, candidates: np.ndarray | None = None,
    depth: np.ndarray | None = None, frustum: FrustumPoints | None = None, cull_seconds: float = 0.0,
) -> ReferenceStages:
    """Every stage for one reference image.

    Args:
        view: a limloc.dataset.View with a pose (its image and depth are read from disk).
        xyz: (P, 3) float64 world cloud, or a limloc.tiled.TiledCloud (a tile store read by
            frustum, its spacing its own: ``spacing``, ``reuse`` and ``candidates`` not taken).
        with_ground_truth: measure visibility and lift error when the view has a depth map.
        spacing: the spacing in metres for splatting and refinement, one float or (P,) per point
            (:func:`resolve_config`, once per cloud); None resolves it here (:func:`resolve_spacing`).
        keep_shelled: fill the Visibility's ``shelled`` points (False: skip compressing every
            frustum point when nothing will look at them; the result is the same).
        features: the image's features when already extracted with ``config.features`` (a map's
            features.h5, a re-lift after a pose change); None extracts them.
        reuse: the stages of an earlier run of this image (same view, pose and cloud): the stages
            whose config did not change are taken from it.
        candidates: (C,) cloud indices that visibility runs on (a preview); None: the whole cloud.
        depth: the view's depth map when already read (ground truth).
        frustum: the cull of xyz already done (:func:`stage_visibility`).
    """
    if view.pose is None:
        raise LimlocError(f"{view.image_path}: reference image has no pose")
    if isinstance(xyz, TiledCloud):
        if spacing is not None or reuse is not None or candidates is not None or frustum is not None:
            raise LimlocError("a tiled cloud's stages take its own spacing, without reuse or candidates")
        t0 = time.perf_counter()
        part = xyz.frustum(view.camera, view.pose, config.visibility)
        sp = xyz.spacing_at(part.idx)
        if sp is None:
            raise LimlocError(f"{xyz.root}: tiled cloud has no spacing (limloc.tiled.resolve_tiled)")
        read = time.perf_counter() - t0
        st = run_reference(view, part.xyz, config, with_ground_truth, sp, keep_shelled, features,
                           depth=depth, frustum=part.frustum, cull_seconds=read)
        # The frustum read is the cull: its time counts in the visibility step and the total.
        st = replace(st, seconds=st.seconds + read, timings={**st.timings, "visibility": st.timings["visibility"] + read})
        return st.in_cloud(part.idx)
    if spacing is None:
        spacing = resolve_spacing(xyz, config.virtual_image)
    if reuse is not None and reuse.name != view.name:
        reuse = None
    preview = candidates is not None
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    prev = reuse.config if reuse is not None else None

    same_feats = features is None and _same(prev and prev.features, config.features)
    if features is None:
        features = reuse.features if same_feats else stage_features(view, config.features)
    else:
        same_feats = reuse is not None and reuse.features is features
    t1 = time.perf_counter()
    times["features"] = t1 - t0

    same_vis = (not preview and reuse is not None and not reuse.preview and reuse.frustum is not None
                and _same(prev.visibility, config.visibility)
                and (reuse.visibility.shelled is not None or not keep_shelled))
    if same_vis:
        vis, frustum = reuse.visibility, reuse.frustum
    else:
        vis, frustum = stage_visibility(view, xyz, config.visibility, keep_shelled, candidates, frustum, cull_seconds)
    t2 = time.perf_counter()
    times["visibility"] = t2 - t1

    same_vimg = (same_vis and _same(prev.virtual_image, config.virtual_image)
                 and _same_spacing(reuse.spacing, spacing))
    vimg = reuse.vimg if same_vimg else stage_render(view, xyz, vis, config.virtual_image, spacing, frustum)
    t3 = time.perf_counter()
    times["render"] = t3 - t2

    same_lift = same_vimg and same_feats and _same(prev.lift, config.lift)
    if same_lift and reuse.edge_risk is not None:
        lift, refinement, edge_risk = reuse.lift, reuse.refinement, reuse.edge_risk
    else:
        lift = lift_keypoints(features.keypoints, vimg, config.lift)
        lift, refinement = stage_refine(view, xyz, features, lift, vimg, config, spacing)
        edge_risk = stage_edge_risk(view, features, refinement, vimg, config.lift)
    fates = stage_fates(view, features, lift, refinement, vis, frustum, config.lift)
    t4 = time.perf_counter()
    times["lift"] = t4 - t3

    vis_counts = errors = None
    if with_ground_truth and view.depth_path is not None:
        if same_lift and reuse.vis_counts is not None:
            vis_counts, errors, depth = reuse.vis_counts, reuse.lift_errors, depth
        else:
            depth = view.load_depth() if depth is None else depth
            vis_counts, errors = stage_ground_truth(view, depth, features, lift, refinement, vis, frustum)
        times["ground_truth"] = time.perf_counter() - t4
    return ReferenceStages(view.name, config, spacing, features, vis, frustum, vimg, lift, refinement, fates,
                           vis_counts, errors, times, time.perf_counter() - t0, preview, edge_risk)


def process_reference_image(
    view, xyz: np.ndarray, config: BuildConfig = BuildConfig(), with_ground_truth: bool = True,
    spacing: float | None = None,
) -> ImageResult:
    """:func:`run_reference`'s ImageResult (pure, picklable in and out: worker processes run it)."""
    return run_reference(view, xyz, config, with_ground_truth, spacing, keep_shelled=False).result()


# ---------------------------------------------------------------------------- ground-truth metrics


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
    flat = depth.ravel()
    counts = np.zeros((len(tols), 3), np.int64)
    # In cache-sized steps (the cull's): these are a few passes over every frustum point. Every
    # point reads a pixel (clipped to the image), and those outside or without depth are masked:
    # no compacted copies.
    for s in range(0, len(frustum.z), CHUNK):
        cu = frustum.u[s:s + CHUNK] + 0.5
        np.floor(cu, out=cu)
        cv = frustum.v[s:s + CHUNK] + 0.5
        np.floor(cv, out=cv)
        ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
        np.clip(cu, 0, w - 1, out=cu)
        np.clip(cv, 0, h - 1, out=cv)
        cv *= w
        cv += cu
        ref = np.take(flat, cv.astype(np.int64)).astype(np.float64)
        ok &= ref > 0
        ok &= np.isfinite(ref)
        p = predicted[s:s + CHUNK] & ok
        err = np.abs(frustum.z[s:s + CHUNK] - ref)
        for i, (abs_tol, rel_tol) in enumerate(tols):
            t = err <= np.maximum(abs_tol, rel_tol * ref)
            t &= ok
            tp = int(np.count_nonzero(p & t))
            counts[i] += (tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp)
    return [tuple(int(c) for c in row) for row in counts]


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


def ratio(a: float, b: float) -> float | None:
    return float(a / b) if b else None


def image_counters(r: ImageResult) -> dict:
    """One image's stats.json entry without timings: the numbers the viewer shows for it.

    {keypoints, lifted, lift_ratio, visible_points, frustum_points, fates {key: count}}, and with
    ground truth visibility {precision, recall} (strict tolerance) and lift_error_m {count, median}.
    """
    out = {
        "keypoints": len(r.point_idx),
        "lifted": r.lifted,
        "lift_ratio": r.lift_ratio,
        "visible_points": r.visible_points,
        "frustum_points": r.frustum_points,
        "fates": r.fate_counts,
    }
    if r.edge_risk is not None:
        k = r.edge_risk_count
        out["depth_edge_risk"] = {"count": k, "ratio": ratio(k, r.lifted)}
    if r.vis_counts is not None:
        tp, fp, fn = r.vis_counts["strict"]
        out["visibility"] = {"precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn)}
    if r.lift_errors is not None:
        e = r.lift_errors
        out["lift_error_m"] = {"count": int(len(e)), "median": float(np.median(e)) if len(e) else None}
    return out


__all__ = [
    "GT_TOL", "GT_TOL_LOOSE", "BuildConfig", "ImageResult", "ReferenceStages", "cloud_points", "frustum_counts",
    "image_counters",
    "lift_errors", "process_reference_image", "resolve_config", "resolve_spacing", "run_reference",
    "spacing_summary",
    "stage_edge_risk", "stage_features", "stage_fates", "stage_ground_truth", "stage_refine", "stage_render", "stage_visibility",
    "visibility_counts",
]
