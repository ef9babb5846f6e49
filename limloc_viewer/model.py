"""The viewer's state and caches, with no GUI: what each control recomputes and what it draws.

Every pipeline step is a call into :mod:`limloc`; this module only decides what to cache:

* per image: features; per reference: frustum cull (camera-frame points, ground-truth
  visibility from its depth map) and the virtual image of the whole frustum (to tell hidden
  keypoints apart);
* per (reference, visibility config): visibility and the virtual image;
* per (reference, visibility config, lift config): the lift;
* per RIR cell size: pair metrics (thresholds re-select from them).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from limloc.camera import Camera, Pose, pose_error
from limloc.dataset import Dataset, View, load_dataset
from limloc.errors import LimlocError
from limloc.features import FeatureConfig, Features, extract_features
from limloc.lift import LIFT_AMBIGUOUS, REASONS, Lift, LiftConfig, lift_keypoints
from limloc.reduction import PairMetrics, RIRConfig, Selection, compute_pair_metrics, select
from limloc.virtual_image import VirtualImage, pixel_of, render_virtual_image
from limloc.visibility import MODES, Visibility, VisibilityConfig, compute_visibility, frustum_cull, visibility_ground_truth

log = logging.getLogger("limloc_viewer")

# Keypoint fates, drawn in the panel.
FATE_LIFTED, FATE_NO_POINT, FATE_HIDDEN, FATE_AMBIGUOUS = 0, 1, 2, 3
FATES = {
    FATE_LIFTED: "lifted",
    FATE_NO_POINT: "no point within max_px",
    FATE_HIDDEN: "hidden (culled by visibility)",
    FATE_AMBIGUOUS: "ambiguous (depth edge)",
}
PREVIEW_POINTS = 25_000  # frustums larger than this get a preview first: HPR time grows with the points
CACHE_ENTRIES = 8  # visibility/lift results kept per kind: enough to flick a slider back and forth


@dataclass(frozen=True)
class ViewParams:
    """What the reference panel shows: the GUI's visibility and lift controls."""

    reference: str
    mode: str = "shell-hpr"
    hpr_exponent: float = 3.0
    s_min: float = 1.0
    s_max: float = 2.0
    max_px: float = 1.5

    def visibility_config(self) -> VisibilityConfig:
        """Raises LimlocError for invalid combinations (e.g. s_min >= s_max)."""
        return VisibilityConfig(mode=self.mode, s_min=float(self.s_min), s_max=float(self.s_max),
                                hpr_exponent=float(self.hpr_exponent))

    def lift_config(self) -> LiftConfig:
        return LiftConfig(max_px=float(self.max_px))


@dataclass(frozen=True)
class RIRParams:
    cell_size: float = RIRConfig.cell_size
    cos_threshold: float = RIRConfig.cos_threshold
    min_inliers: int = RIRConfig.min_inliers
    min_overlap: float = RIRConfig.min_overlap


@dataclass(frozen=True)
class Frustum:
    """One reference's frustum cull, independent of the visibility parameters.

    idx: (M,) cloud indices. points_cam: (M, 3). truth, valid: (M,) bool ground-truth
    visibility from the depth map (None without one). display_rows: rows drawn (point budget).
    preview_rows: the sample that previews run visibility on.
    """

    idx: np.ndarray
    points_cam: np.ndarray
    truth: np.ndarray | None
    valid: np.ndarray | None
    display_rows: np.ndarray
    preview_rows: np.ndarray
    seconds: float


@dataclass(frozen=True)
class ReferenceView:
    """Everything the viewer draws for one reference under one ViewParams.

    rows: (M',) rows of ``frustum`` that the visibility covers (all of them in practice);
    visibility: over the whole cloud's indices. fates: (N,) FATE_* per keypoint.
    """

    name: str
    params: ViewParams
    frustum: Frustum
    rows: np.ndarray
    visibility: Visibility
    vimg: VirtualImage
    features: Features
    lift: Lift
    fates: np.ndarray
    precision: float | None
    recall: float | None
    timings: dict[str, float]
    preview: bool = False

    @property
    def counters(self) -> dict[str, float | int | None]:
        n = len(self.features)
        return {
            "frustum points": int(len(self.frustum.idx)),
            "visible points": int(self.visibility.visible.sum()),
            "keypoints": n,
            "lifted": int(self.lift.lifted.sum()),
            "lift ratio": self.lift.ratio,
            "visibility precision": self.precision,
            "visibility recall": self.recall,
        }


@dataclass(frozen=True)
class KeypointInfo:
    """One keypoint's assignment: its ray, the point it got, depth and ground-truth error."""

    index: int
    uv: tuple[float, float]
    fate: int
    reason: str
    point_idx: int
    point_world: np.ndarray | None
    depth: float | None
    gt_depth: float | None

    @property
    def depth_error(self) -> float | None:
        if self.depth is None or self.gt_depth is None:
            return None
        return self.depth - self.gt_depth


@dataclass(frozen=True)
class Localization:
    """One query's localization, with what is needed to draw it.

    keypoints: (K, 2) query keypoints of the 2D-3D correspondences; points: (K, 3) their world
    points; inliers: (K,) bool PnP inliers. error: (cm, deg) against ground truth, or None.
    """

    name: str
    pose: Pose | None
    reason: str | None
    retrieved: list[tuple[str, float]]
    keypoints: np.ndarray
    points: np.ndarray
    inliers: np.ndarray
    error: tuple[float, float] | None
    seconds: float


class _LRU:
    """A small thread-safe LRU (the GUI thread and the full-resolution worker share it)."""

    def __init__(self, size: int):
        self.size = size
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._d

    def put(self, key, value):
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return value

    def hit(self, key):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        return None


def display_indices(n: int, budget: int, seed: int = 0) -> np.ndarray:
    """(min(n, budget),) sorted random indices: a display sample that does not alias the scan order."""
    if n <= budget:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=budget, replace=False))


def precision_recall(visible: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> tuple[float | None, float | None]:
    """Visibility precision/recall over the points with a ground-truth verdict."""
    tp = int((visible & truth & valid).sum())
    predicted = int((visible & valid).sum())
    actual = int((truth & valid).sum())
    return (tp / predicted if predicted else None, tp / actual if actual else None)


def keypoint_fates(lift: Lift, lift_all_frustum: Lift) -> np.ndarray:
    """Lifted; hidden (a point would be there without hidden point removal); ambiguous; no point."""
    fates = np.full(len(lift.point_idx), FATE_NO_POINT, np.uint8)
    fates[lift.reason == LIFT_AMBIGUOUS] = FATE_AMBIGUOUS
    fates[~lift.lifted & lift_all_frustum.lifted & (lift.reason != LIFT_AMBIGUOUS)] = FATE_HIDDEN
    fates[lift.lifted] = FATE_LIFTED
    return fates


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "limloc" / "viewer"


def map_cache_key(ds: Dataset, config) -> str:
    """Changes when the dataset's files or the build configuration change."""
    parts = [str(ds.root.resolve()), repr(config)]
    for p in [ds.cloud_path, ds.root / "reference" / "extrinsics.json", ds.root / "reference" / "intrinsics.json"]:
        st = p.stat()
        parts.append(f"{p.name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


class ViewerModel:
    """Dataset, cloud, caches and the slow jobs (RIR metrics, map) behind the viewer."""

    def __init__(self, dataset_path: str | os.PathLike, map_dir: str | os.PathLike | None = None,
                 max_points: int = 300_000, cache_dir: str | os.PathLike | None = None,
                 feature_config: FeatureConfig = FeatureConfig(), preview_points: int = PREVIEW_POINTS):
        if max_points < 1:
            raise LimlocError(f"--max-points must be positive, got {max_points}")
        self.dataset = load_dataset(dataset_path, load_points=True)
        self.map_dir = Path(map_dir) if map_dir is not None else None
        if self.map_dir is not None and not (self.map_dir / "sfm").is_dir():
            raise LimlocError(f"{self.map_dir}: not a map directory (no sfm/)")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.max_points = int(max_points)
        self.preview_points = int(preview_points)
        self.feature_config = feature_config
        cloud = self.dataset.cloud
        self.xyz = cloud.xyz
        self.rgb = cloud.rgb
        self.display_idx = display_indices(len(self.xyz), self.max_points)
        self.refs = {v.name: v for v in self.dataset.references}
        self.queries = {v.name: v for v in self.dataset.queries}
        self._features: dict[str, Features] = {}
        self._frustums: dict[str, Frustum] = {}
        self._depth: dict[str, np.ndarray | None] = {}
        self._vis = _LRU(CACHE_ENTRIES)
        self._lift = _LRU(CACHE_ENTRIES)
        self._lift_all = _LRU(CACHE_ENTRIES)
        self._vimg_all: dict[str, VirtualImage] = {}
        self._metrics: dict[float, PairMetrics] = {}
        self._localizer = None
        self._image: tuple[str | None, np.ndarray | None] = (None, None)
        self._map_lock = threading.Lock()

    # ------------------------------------------------------------------ per image

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        return self.dataset.cloud.extent

    def features(self, view: View) -> Features:
        """Extracted once; taken from the loaded map when it holds the image (same extractor)."""
        f = self._features.get(view.name)
        if f is None:
            loc = self._localizer
            if loc is not None and view.name in loc.map.features and loc.config.features == self.feature_config:
                f = loc.map.features[view.name]
            else:
                f = extract_features(view.load_image(), self.feature_config, what=str(view.image_path))
            self._features[view.name] = f
        return f

    def image(self, name: str) -> np.ndarray:
        """(H, W, 3) RGB of a reference; the last one is kept (the panel redraws it often)."""
        if self._image[0] != name:
            self._image = (name, self.refs[name].load_image())
        return self._image[1]

    def has_features(self, name: str) -> bool:
        return name in self._features

    def depth(self, view: View) -> np.ndarray | None:
        if view.name not in self._depth:
            self._depth[view.name] = view.load_depth()
        return self._depth[view.name]

    def frustum(self, name: str) -> Frustum:
        fr = self._frustums.get(name)
        if fr is not None:
            return fr
        v = self.refs[name]
        cfg = VisibilityConfig()
        t0 = time.perf_counter()
        idx, pts = frustum_cull(self.xyz, v.camera, v.pose, cfg.frustum_margin_px, cfg.near, cfg.far)
        truth = valid = None
        depth = self.depth(v)
        if depth is not None:
            uv, _ = v.camera.project(pts)
            truth, valid = visibility_ground_truth(pts, uv, depth)
        rows = display_indices(len(idx), self.max_points, seed=1)
        preview = display_indices(len(idx), self.preview_points, seed=2)
        fr = Frustum(idx, pts, truth, valid, rows, preview, time.perf_counter() - t0)
        self._frustums[name] = fr
        return fr

    # ------------------------------------------------------------------ the reference view

    def visibility(self, name: str, cfg: VisibilityConfig, preview: bool = False):
        """Visibility over the cached frustum (or its preview sample).

        Returns (Visibility with cloud indices, frustum rows it covers, VirtualImage).
        """
        key = (name, cfg, preview)
        hit = self._vis.hit(key)
        if hit is not None:
            return hit
        fr = self.frustum(name)
        v = self.refs[name]
        sample = fr.preview_rows if preview else np.arange(len(fr.idx))
        # The frustum points pass the cull again unchanged; only their HPR is new work.
        sub = compute_visibility(self.xyz[fr.idx[sample]], v.camera, v.pose, cfg)
        rows = sample[sub.frustum_idx]
        timings = dict(sub.timings)
        timings["cull (cached)"] = fr.seconds
        vis = Visibility(fr.idx[rows], sub.visible, sub.shelled, timings)
        t0 = time.perf_counter()
        vimg = render_virtual_image(self.xyz, vis.visible_idx, v.camera, v.pose)
        timings["virtual image"] = time.perf_counter() - t0
        return self._vis.put(key, (vis, rows, vimg))

    def needs_preview(self, params: ViewParams) -> bool:
        """True when the full result is not cached and the frustum is larger than the preview sample."""
        fr = self.frustum(params.reference)
        return (len(fr.preview_rows) < len(fr.idx)
                and (params.reference, params.visibility_config(), False) not in self._vis)

    def _lift_all_frustum(self, name: str, lcfg: LiftConfig) -> Lift:
        """The lift against every frustum point (no hidden point removal): tells hidden keypoints apart."""
        key = (name, lcfg)
        hit = self._lift_all.hit(key)
        if hit is not None:
            return hit
        v = self.refs[name]
        if name not in self._vimg_all:
            self._vimg_all[name] = render_virtual_image(self.xyz, self.frustum(name).idx, v.camera, v.pose)
        return self._lift_all.put(key, lift_keypoints(self.features(v).keypoints, self._vimg_all[name], lcfg))

    def reference_view(self, params: ViewParams, preview: bool = False) -> ReferenceView:
        """Recompute what depends on params, reusing the caches. Raises LimlocError on bad params.

        preview: run visibility on the frustum's preview sample (a fast first answer for big frustums).
        """
        if params.reference not in self.refs:
            raise LimlocError(f"no reference image named {params.reference!r}")
        vcfg, lcfg = params.visibility_config(), params.lift_config()
        t0 = time.perf_counter()
        v = self.refs[params.reference]
        feats = self.features(v)
        vis, rows, vimg = self.visibility(v.name, vcfg, preview)
        key = (v.name, vcfg, lcfg, preview)
        t1 = time.perf_counter()
        lift = self._lift.hit(key)
        if lift is None:
            lift = self._lift.put(key, lift_keypoints(feats.keypoints, vimg, lcfg))
        lift_s = time.perf_counter() - t1
        fates = keypoint_fates(lift, self._lift_all_frustum(v.name, lcfg))
        fr = self.frustum(v.name)
        precision = recall = None
        if fr.truth is not None:
            precision, recall = precision_recall(vis.visible, fr.truth[rows], fr.valid[rows])
        timings = dict(vis.timings)
        timings["lift"] = lift_s
        timings["recompute"] = time.perf_counter() - t0
        return ReferenceView(v.name, params, fr, rows, vis, vimg, feats, lift, fates, precision, recall, timings,
                             preview)

    def keypoint_info(self, rv: ReferenceView, index: int) -> KeypointInfo:
        if not (0 <= index < len(rv.features)):
            raise LimlocError(f"keypoint index {index} out of range (0..{len(rv.features) - 1})")
        v = self.refs[rv.name]
        uv = rv.features.keypoints[index].astype(np.float64)
        pidx = int(rv.lift.point_idx[index])
        world = depth = None
        if pidx >= 0:
            world = self.xyz[pidx].astype(np.float64)
            depth = float(v.pose.transform(world[None])[0, 2])
        gt = None
        d = self.depth(v)
        if d is not None:
            c, r = pixel_of(uv[None])[0]
            if 0 <= r < d.shape[0] and 0 <= c < d.shape[1] and d[r, c] > 0:
                gt = float(d[r, c])
        return KeypointInfo(index, (float(uv[0]), float(uv[1])), int(rv.fates[index]),
                            REASONS.get(int(rv.lift.reason[index]), "?"), pidx, world, depth, gt)

    @staticmethod
    def nearest_keypoint(rv: ReferenceView, uv: tuple[float, float]) -> int:
        if len(rv.features) == 0:
            raise LimlocError(f"{rv.name}: no keypoints")
        d = np.hypot(*(rv.features.keypoints.astype(np.float64) - np.asarray(uv, np.float64)).T)
        return int(np.argmin(d))

    # ------------------------------------------------------------------ RIR

    def pair_metrics(self, cell_size: float, progress=None) -> PairMetrics:
        """Slow (features of every reference, then matching); cached per cell size."""
        m = self._metrics.get(float(cell_size))
        if m is None:
            views = list(self.dataset.references)
            feats = {}
            for i, v in enumerate(views):
                feats[v.name] = self.features(v)
                if progress:
                    progress(f"features {i + 1}/{len(views)}")
            m = compute_pair_metrics(views, feats, RIRConfig(cell_size=float(cell_size)))
            self._metrics[float(cell_size)] = m
        return m

    def cached_metrics(self, cell_size: float) -> PairMetrics | None:
        return self._metrics.get(float(cell_size))

    @staticmethod
    def selection(metrics: PairMetrics, params: RIRParams) -> Selection:
        return select(metrics, params.cos_threshold, params.min_inliers, params.min_overlap)

    # ------------------------------------------------------------------ localization

    @property
    def map_ready(self) -> bool:
        return self._localizer is not None

    def localizer(self, progress=None):
        """The Localizer on --map, or on a map built into the cache (built once per dataset)."""
        with self._map_lock:
            if self._localizer is None:
                from limloc.localize import LocalizationMap, Localizer
                from limloc.mapio import load_map

                map_dir = self.map_dir or self._build_cached_map(progress)
                if progress:
                    progress(f"loading map {map_dir}")
                self._localizer = Localizer(LocalizationMap.from_reference_map(load_map(map_dir)))
                self.map_dir = map_dir
            return self._localizer

    def _build_cached_map(self, progress=None) -> Path:
        from limloc.build import BuildConfig, build_map

        cfg = BuildConfig()
        out = self.cache_dir / f"map-{map_cache_key(self.dataset, cfg)}"
        if (out / "sfm").is_dir():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
        if progress:
            progress(f"building the map into {out}")
        log.info("building map for %s into %s", self.dataset.root, out)
        t0 = time.perf_counter()
        stats = build_map(self.dataset, out, cfg, progress=False, overwrite=True)
        log.info("map built in %.1f s", time.perf_counter() - t0)
        meta = {"dataset": str(self.dataset.root), "seconds": round(time.perf_counter() - t0, 2)}
        try:
            meta["stats"] = json.loads(json.dumps(stats if isinstance(stats, dict) else asdict(stats), default=str))
        except TypeError:
            pass
        (out / "viewer-build.json").write_text(json.dumps(meta, indent=1))
        return out

    def localize(self, name: str) -> Localization:
        from limloc.localize import collect_correspondences, estimate_pose

        if name not in self.queries:
            raise LimlocError(f"no query image named {name!r}")
        v = self.queries[name]
        loc = self.localizer()
        t0 = time.perf_counter()
        feats = extract_features(v.load_image(grayscale=True), loc.config.features, what=str(v.image_path))
        # The Localizer's own steps, called one by one to keep the correspondences for drawing.
        retrieved = loc.retrieve(feats, v.pose if loc.config.retrieval == "poses" else None)
        kp, rows, _ = collect_correspondences(feats, loc.map, [r for r, _ in retrieved], loc.config.matcher)
        est = estimate_pose(feats.keypoints[kp], loc.map.xyz[rows], v.camera, loc.config)
        err = None
        if est.pose is not None and v.pose is not None:
            t, r = pose_error(est.pose, v.pose)
            err = (100.0 * t, r)
        return Localization(name, est.pose, est.reason if retrieved else "no retrieval candidates", retrieved,
                            feats.keypoints[kp], loc.map.xyz[rows], est.inliers, err, time.perf_counter() - t0)


def camera_scale(lo: np.ndarray, hi: np.ndarray) -> float:
    """Frustum size for a scene of this extent."""
    return float(np.clip(0.04 * np.linalg.norm(hi - lo), 0.05, 0.6))


def fov_aspect(camera: Camera) -> tuple[float, float]:
    """Vertical field of view (radians) and aspect ratio, viser's frustum parameters."""
    fy = camera.focal_lengths[1]
    return 2.0 * float(np.arctan2(camera.height / 2.0, fy)), camera.width / camera.height


__all__ = [
    "FATES", "MODES", "KeypointInfo", "Localization", "ReferenceView", "RIRParams", "ViewParams",
    "ViewerModel", "camera_scale", "fov_aspect",
]
