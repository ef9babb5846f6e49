"""The viewer's state and caches, with no GUI: what each control recomputes and what it shows.

Every pipeline step is a call into :mod:`limloc`; this module only decides what to cache and
which numbers to show:

* the map's configuration is the viewer's starting state (``--map``: the map's stats.json;
  otherwise the defaults of ``limloc build-map``, its spacing resolved as a build resolves it); an
  edit is a :class:`~limloc.stages.BuildConfig` made with ``dataclasses.replace``;
* per (reference, config): the stage runner's :class:`~limloc.stages.ReferenceStages`
  (:func:`limloc.stages.run_reference`, reusing the stages an edit does not touch);
* the numbers of an unedited reference are the map's own (stats.json), and the 3D point of a
  keypoint is the map's Point3D; an edited one shows its change against them;
* localization is :class:`limloc.localize.Localizer` itself.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from limloc.build import read_map_stats
from limloc.cache import cache_root
from limloc.camera import Camera, Pose, pose_error
from limloc.dataset import Dataset, View, file_stamp, load_dataset
from limloc.errors import LimlocError
from limloc.fates import BY_ID
from limloc.images import read_image
from limloc.features import Features, extract_features
from limloc.geometry import local_origin, pose_in_local, pose_in_world
from limloc.lift import REASONS
from limloc.reduction import PairMetrics, RIRConfig, Selection, compute_pair_metrics, select
from limloc.stages import (BuildConfig, ReferenceStages, cloud_points, image_counters, resolve_config, resolve_spacings,
                           run_reference)
from limloc.tiled import TiledCloud, read_by_tiles, resolve_tiled
from limloc.virtual_image import pixel_of
from limloc.visibility import MODES

log = logging.getLogger("limloc_viewer")

# Display budgets: in headless Chromium's software WebGL (SwiftShader, 2 cores, 1400x900) a full
# redraw of 20k cloud + 10k frustum points takes about 0.27 s, 30k + 30k about 0.36 s, and a typed
# slider value reaches the page's counters in 1.7 s against 2.2 s (benchmarks/viewer_page.py);
# a GPU browser can take --max-points in the millions.
DEFAULT_CLOUD_POINTS = 20_000
DEFAULT_FRUSTUM_POINTS = 10_000
PREVIEW_POINTS = 10_000  # frustums larger than this get a preview first: HPR time grows with the points
CACHE_ENTRIES = 8  # stage results kept: enough to flick a slider back and forth
# Counters shown per reference, in order: (label, stats.json path).
COUNTERS = (
    ("keypoints", ("keypoints",)),
    ("lifted", ("lifted",)),
    ("lift ratio", ("lift_ratio",)),
    ("frustum points", ("frustum_points",)),
    ("visible points", ("visible_points",)),
    ("visibility precision", ("visibility", "precision")),
    ("visibility recall", ("visibility", "recall")),
    ("lift error median", ("lift_error_m", "median")),
    ("depth-edge risk", ("depth_edge_risk", "ratio")),
)


@dataclass(frozen=True)
class RIRParams:
    cell_size: float = RIRConfig.cell_size
    cos_threshold: float = RIRConfig.cos_threshold
    min_inliers: int = RIRConfig.min_inliers
    min_overlap: float = RIRConfig.min_overlap


@dataclass(frozen=True)
class ReferenceView:
    """What the viewer shows for one reference under one config.

    stages: the stage runner's result. as_built: config is the map's (the numbers are the map's).
    counters: {stats.json key: value} of these stages (:func:`limloc.stages.image_counters`);
    baseline: the map's entry for this image (stats.json, or the as-built stages without a map).
    """

    name: str
    config: BuildConfig
    stages: ReferenceStages
    as_built: bool
    counters: dict
    baseline: dict
    timings: dict[str, float]

    @property
    def preview(self) -> bool:
        return self.stages.preview

    @property
    def features(self) -> Features:
        return self.stages.features

    @property
    def fates(self) -> np.ndarray:
        return self.stages.fates


@dataclass(frozen=True)
class KeypointInfo:
    """One keypoint's assignment: its fate, the point it got, depth and ground-truth error.

    cloud_point: the cloud point it took (None when not lifted); point: its 3D point in the map
    (the map's Point3D when as built, else the runner's refined point). pixel_px: distance from
    the keypoint to the pixel centre of its cloud point's projection. observers: other references
    whose keypoints share its Point3D (as built only).
    """

    index: int
    uv: tuple[float, float]
    fate: int
    reason: str
    point_idx: int
    cloud_point: np.ndarray | None
    point: np.ndarray | None
    depth: float | None
    gt_depth: float | None
    pixel_px: float | None
    observers: tuple[str, ...]

    @property
    def depth_error(self) -> float | None:
        if self.depth is None or self.gt_depth is None:
            return None
        return self.depth - self.gt_depth

    @property
    def fate_label(self) -> str:
        return BY_ID[self.fate].label


@dataclass(frozen=True)
class Localization:
    """One query's localization: the Localizer's QueryResult and its error against ground truth.

    result: limloc.localize.QueryResult (pose, correspondences, inlier mask). camera: the query's.
    error: (cm, deg) or None.
    """

    name: str
    result: object
    camera: Camera
    error: tuple[float, float] | None
    seconds: float
    uploaded: bool = False

    @property
    def pose(self) -> Pose | None:
        return self.result.pose

    @property
    def reason(self) -> str | None:
        return self.result.reason

    @property
    def retrieved(self) -> list[tuple[str, float]]:
        return self.result.retrieved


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


def counter_value(entry: dict, path: tuple[str, ...]):
    """entry[path[0]][path[1]]..., None where absent."""
    for k in path:
        if not isinstance(entry, dict) or k not in entry:
            return None
        entry = entry[k]
    return entry


def counter_diffs(counters: dict, baseline: dict) -> dict[str, tuple]:
    """{label: (value, map value)} for every counter (and fate) whose value differs from the map's."""
    out = {}
    for label, path in COUNTERS:
        a, b = counter_value(counters, path), counter_value(baseline, path)
        if a != b:
            out[label] = (a, b)
    for key, n in counters.get("fates", {}).items():
        m = baseline.get("fates", {}).get(key)
        if n != m:
            out[key] = (n, m)
    return out


# Reference table columns: (label, stats.json path, worst first: True = highest first).
SORT_KEYS = {
    "lift ratio": (("lift_ratio",), False),
    "visible points": (("visible_points",), False),
    "visibility precision": (("visibility", "precision"), False),
    "visibility recall": (("visibility", "recall"), False),
    "lift error median": (("lift_error_m", "median"), True),
    "depth-edge risk": (("depth_edge_risk", "ratio"), True),
    "name": (None, False),
}


def rank_references(images: dict, key: str) -> list[str]:
    """Reference names of a stats.json ``images`` dict, worst first by ``key`` (SORT_KEYS); images
    without the value go last, ties by name."""
    if key not in SORT_KEYS:
        raise LimlocError(f"unknown sort key {key!r} (known: {', '.join(SORT_KEYS)})")
    path, high_first = SORT_KEYS[key]
    names = sorted(images)
    if path is None:
        return names
    have = [n for n in names if counter_value(images[n], path) is not None]
    missing = [n for n in names if counter_value(images[n], path) is None]
    have.sort(key=lambda n: -counter_value(images[n], path) if high_first else counter_value(images[n], path))
    return have + missing


def reference_table_md(images: dict, order: list[str], rows: int = 12) -> str:
    """The first ``rows`` references of ``order`` with their stats.json numbers, as a markdown table."""
    def pct(x):
        return "–" if x is None else f"{100 * x:.1f}"

    lines = ["| reference | lift % | visible | prec. % | recall % | lift err cm | edge risk % |",
             "|---|---|---|---|---|---|---|"]
    for n in order[:rows]:
        e = images.get(n)
        if e is None:  # a reference the map was built without (RIR, a subset)
            lines.append(f"| {n} | not in the map | | | | | |")
            continue
        err = counter_value(e, ("lift_error_m", "median"))
        lines.append(f"| {n} | {pct(e.get('lift_ratio'))} | {e.get('visible_points', 0):,} | "
                     f"{pct(counter_value(e, ('visibility', 'precision')))} | "
                     f"{pct(counter_value(e, ('visibility', 'recall')))} | "
                     f"{'–' if err is None else f'{100 * err:.2f}'} | "
                     f"{pct(counter_value(e, ('depth_edge_risk', 'ratio')))} |")
    if len(order) > rows:
        lines.append(f"\n{len(order) - rows} more: the Reference dropdown lists all in this order")
    return "\n".join(lines)


def default_cache_dir() -> Path:
    """The viewer's maps: ``viewer/`` under limloc's cache root (:func:`limloc.cache.cache_root`)."""
    return cache_root() / "viewer"


def map_cache_key(ds: Dataset, config) -> str:
    """Changes when the dataset's files or the build configuration change."""
    parts = [str(ds.root.resolve()), repr(config)]
    for p in [ds.cloud_path, ds.root / "reference" / "extrinsics.json", ds.root / "reference" / "intrinsics.json"]:
        _, size, mtime = file_stamp(p)  # a tile store: its index's
        parts.append(f"{p.name}:{size}:{mtime}")
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


class ViewerModel:
    """Dataset, cloud, the map and the caches behind the viewer."""

    def __init__(self, dataset_path: str | os.PathLike, map_dir: str | os.PathLike | None = None,
                 max_points: int = DEFAULT_CLOUD_POINTS, cache_dir: str | os.PathLike | None = None,
                 preview_points: int = PREVIEW_POINTS, max_frustum_points: int = DEFAULT_FRUSTUM_POINTS,
                 qa_dir: str | os.PathLike | None = None, cloud_access: str = "auto"):
        if max_points < 1:
            raise LimlocError(f"--max-points must be positive, got {max_points}")
        if max_frustum_points < 1:
            raise LimlocError(f"--max-frustum-points must be positive, got {max_frustum_points}")
        self.max_frustum_points = int(max_frustum_points)
        self.dataset = load_dataset(dataset_path)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.max_points = int(max_points)
        self.preview_points = int(preview_points)
        # A tile store past the build's threshold is read as the build reads it: by frustum, one
        # reference at a time; the scene draws a per-tile sample of it (TiledCloud.overview).
        self.tiled = read_by_tiles(self.dataset.cloud_path, cloud_access)
        # The viewer works where the build ran its stages: relative to the cloud's local origin
        # (zero near the frame's origin). Far from it (a projected or ECEF frame) the stages
        # stay as built and the drawing's float32 keeps millimetres.
        if self.tiled:
            self._store = store = TiledCloud(self.dataset.cloud_path)  # the build resolves spacing on it
            self.origin = store.local_origin()
            # xyz: what the stages take (the store in the run frame; its spacing is set per config).
            self.xyz = store.with_run_frame(self.origin, None)
            self.display_idx, shown, self.display_rgb = store.overview(self.max_points)
            self.display_xyz = shown - self.origin
            self._scratch = tempfile.TemporaryDirectory(prefix="limloc-viewer-")  # per-point spacing files
        else:
            cloud = self.dataset.cloud
            self.origin = local_origin(cloud.xyz)
            far = bool(self.origin.any())
            self.xyz = cloud.xyz - self.origin if far else cloud.xyz
            self.display_idx = display_indices(len(self.xyz), self.max_points)
            self.display_xyz = self.xyz[self.display_idx]
            self.display_rgb = None if cloud.rgb is None else cloud.rgb[self.display_idx]
        self.refs = {v.name: self._local_view(v) for v in self.dataset.references}
        self.queries = {v.name: self._local_view(v) for v in self.dataset.queries}
        self.map_dir = Path(map_dir) if map_dir is not None else None
        self.map_stats: dict | None = None
        self._lmap = None
        self._spacings: dict[tuple, object] = {}
        if self.map_dir is not None:
            self._open_map(self.map_dir)
            self.config = self.map_config
        else:
            # As a build resolves it (limloc.cache keeps it across runs).
            if self.tiled:
                scratch = Path(self._scratch.name) / "0"
                scratch.mkdir()
                config, path, _ = resolve_tiled(self._store, BuildConfig(), scratch)
                spacing = self.xyz.with_run_frame(self.origin, path)
            else:
                config, spacing, _ = resolve_config(BuildConfig(), self.xyz)
            self._spacings[(config.virtual_image.spacing, config.virtual_image.spacing_mode)] = spacing
            self.map_config = self.config = config
        # The map's QA as limloc qa wrote it (qa.json and its residual arrows), read once.
        self.qa: dict | None = None
        self.qa_arrows: dict[str, tuple] = {}
        if qa_dir is not None:
            if self._lmap is None:
                raise LimlocError(f"{qa_dir}: --qa needs --map (the map the QA was run on)")
            from limloc.qa import read_qa

            self.qa, self.qa_arrows = read_qa(qa_dir, self._lmap.names)
        self._features: dict[tuple, Features] = {}
        self._depth: dict[str, np.ndarray | None] = {}
        self._stages = _LRU(CACHE_ENTRIES)
        self._built: dict[str, ReferenceStages] = {}
        self._latest: dict[str, ReferenceStages] = {}
        self._metrics: dict[float, PairMetrics] = {}
        self._localizer = None
        self._image: tuple[str | None, np.ndarray | None] = (None, None)
        self._map_lock = threading.Lock()
        # One computation per stage key at a time: sessions asking for the same new result (every
        # browser opens on the first reference) wait for the first one's instead of repeating it.
        self._key_locks: dict[tuple, threading.Lock] = {}
        self._key_locks_lock = threading.Lock()

    def _local_view(self, view: View) -> View:
        if view.pose is None or not self.origin.any():
            return view
        return replace(view, pose=pose_in_local(view.pose, self.origin))

    def world(self, xyz: np.ndarray) -> np.ndarray:
        """(..., 3) viewer-frame points -> the dataset's frame (what the viewer prints)."""
        return np.asarray(xyz, np.float64) + self.origin

    def _open_map(self, map_dir: Path) -> None:
        from limloc.evaluate import load_localization_map

        # The map reader localize and qa use, with its checks and messages; then the as-built config.
        lmap = load_localization_map(map_dir, self.dataset)
        self.map_stats, self.map_config = read_map_stats(map_dir)
        self._lmap = lmap

    # ------------------------------------------------------------------ per image

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.xyz.bounds() if self.tiled else self.dataset.cloud.extent
        return lo - self.origin, hi - self.origin

    def points(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) float64 viewer-frame points of cloud indices ``idx`` (store rows of a tiled cloud)."""
        if self.tiled:
            return cloud_points(self.xyz, idx) - self.origin
        return np.asarray(self.xyz[np.asarray(idx, np.int64)], np.float64)

    @property
    def in_map(self) -> set[str]:
        return set(self._lmap.names) if self._lmap is not None else set(self.refs)

    def features(self, view: View, config: BuildConfig) -> Features:
        """The map's features of the image when config extracts as the map did; else extracted once."""
        if (self._lmap is not None and view.name in self._lmap.features
                and config.features == self.map_config.features):
            return self._lmap.features[view.name]
        key = (view.name, config.features)
        f = self._features.get(key)
        if f is None:
            f = extract_features(view.load_image(grayscale=True), config.features, what=str(view.image_path))
            self._features[key] = f
        return f

    def image(self, name: str) -> np.ndarray:
        """(H, W, 3) RGB of a reference; the last one is kept (the panel redraws it often)."""
        if self._image[0] != name:
            self._image = (name, self.refs[name].load_image())
        return self._image[1]

    def depth(self, view: View) -> np.ndarray | None:
        if view.name not in self._depth:
            self._depth[view.name] = view.load_depth()
        return self._depth[view.name]

    def has_stages(self, name: str, config: BuildConfig) -> bool:
        return (name, config, False) in self._stages

    def stages(self, name: str, config: BuildConfig, preview: bool = False) -> ReferenceStages:
        """The stage runner on one reference, reusing the stages an edit does not change."""
        if name not in self.refs:
            raise LimlocError(f"no reference image named {name!r}")
        key = (name, config, preview)
        hit = self._stages.hit(key)
        if hit is None:
            with self._key_locks_lock:
                lock = self._key_locks.setdefault(key, threading.Lock())
            with lock:
                hit = self._stages.hit(key)  # computed by another session while this one waited
                if hit is None:
                    hit = self._compute_stages(name, config, preview, key)
            with self._key_locks_lock:
                self._key_locks.pop(key, None)
        if not preview:
            self._latest[name] = hit
        return hit

    def spacing(self, config: BuildConfig):
        """The stages' spacing for this config (one float or per point, as a build resolves it),
        computed once per spacing and mode."""
        vi = config.virtual_image
        key = (vi.spacing, vi.spacing_mode)
        if key not in self._spacings:
            # The map's own estimate is asked as the build asked it, so the build's entry in
            # limloc.cache answers (a spacing given outright is another entry).
            asked = [replace(vi, spacing=None), vi] if self._map_estimate(vi) else [vi]
            for ask in asked:
                if self.tiled:  # the store in the run frame carrying this spacing, as a tiled build's
                    scratch = Path(self._scratch.name) / str(len(self._spacings) + 1)
                    scratch.mkdir(exist_ok=True)
                    got, spacing, _ = resolve_tiled(self._store, replace(config, virtual_image=ask), scratch)
                    value = got.virtual_image.spacing
                    spacing = self.xyz.with_run_frame(self.origin, spacing)
                else:
                    value, spacing = resolve_spacings(self.xyz, ask)
                if value == vi.spacing:
                    break
            self._spacings[key] = spacing
        return self._spacings[key]

    def _map_estimate(self, vi) -> bool:
        """Whether ``vi``'s spacing is the one the map's build estimated (its stats.json)."""
        built = (self.map_stats or {}).get("virtual_image") or {}
        return (vi.spacing is not None and built.get("spacing_estimated") is True
                and built.get("spacing") == vi.spacing and built.get("spacing_mode") == vi.spacing_mode)

    def _compute_stages(self, name: str, config: BuildConfig, preview: bool, key: tuple) -> ReferenceStages:
        v = self.refs[name]
        base = self._latest.get(name)  # the last exact stages of this image: what an edit leaves alone is reused
        preview = preview and not self.tiled  # a tiled cloud's stages always run on the frustum read
        candidates = None
        if preview:
            built = self._built.get(name) or self.stages(name, self.map_config)
            idx = built.visibility.frustum_idx
            candidates = idx[display_indices(len(idx), self.preview_points, seed=2)]
        cloud, spacing = self.xyz, self.spacing(config)
        if self.tiled:  # read by frustum like the build: the store carries its spacing; nothing reused
            cloud, spacing, base = spacing, None, None
        run_config = config
        if preview:
            # A preview is approximate anyway: a sample is sparser than the cloud's spacing, so its
            # splats would not close the holes, and the refinement's fits wait for the exact result.
            run_config = replace(config, lift=replace(config.lift, refine="none"),
                                 virtual_image=replace(config.virtual_image, splat=False))
        st = run_reference(v, cloud, run_config, with_ground_truth=True, spacing=spacing,
                           features=self.features(v, config), reuse=base, candidates=candidates,
                           depth=self.depth(v) if v.depth_path is not None else None)
        if not preview:
            self._latest[name] = st
            if config == self.map_config:
                self._built[name] = st
        return self._stages.put(key, st)

    def needs_preview(self, name: str, config: BuildConfig) -> bool:
        """True when the exact result is not cached and the frustum is larger than the preview sample
        (never for a tiled cloud: its stages run on the frustum read, as the build's)."""
        if self.tiled or config == self.map_config or self.has_stages(name, config):
            return False
        latest = self._latest.get(name)
        if latest is not None and latest.config.visibility == config.visibility:
            return False  # no new visibility: the exact result is quick
        base = self._built.get(name)
        n = len(base.visibility.frustum_idx) if base is not None else 0
        return n > self.preview_points

    def baseline(self, name: str) -> dict:
        """The map's numbers for this reference: its stats.json entry, or the as-built stages' without a map."""
        if self.map_stats is not None and name in self.map_stats["images"]:
            return self.map_stats["images"][name]
        # Not in the map (left out of the build, e.g. by RIR): the map's configuration's numbers.
        return image_counters(self.stages(name, self.map_config).result())

    def in_map_stats(self, name: str) -> bool:
        return self.map_stats is None or name in self.map_stats["images"]

    def reference_view(self, name: str, config: BuildConfig, preview: bool = False) -> ReferenceView:
        """Recompute what depends on config, reusing the caches. Raises LimlocError on bad params."""
        t0 = time.perf_counter()
        st = self.stages(name, config, preview)
        counters = image_counters(st.result())
        timings = dict(st.timings)
        timings["recompute"] = time.perf_counter() - t0
        as_built = config == self.map_config and not preview
        return ReferenceView(name, config, st, as_built, counters, self.baseline(name), timings)

    def map_point(self, name: str, index: int) -> tuple[int, np.ndarray] | None:
        """(row, (3,) xyz) of the map's Point3D of keypoint ``index`` of ``name``, None when it has none."""
        lmap = self.localizer_map()
        if lmap is None or name not in lmap.point_rows:
            return None
        row = int(lmap.point_rows[name][index])
        return (row, lmap.xyz[row] - self.origin) if row >= 0 else None

    def observers(self, row: int, exclude: str) -> tuple[str, ...]:
        """References with a keypoint on the map's Point3D ``row``."""
        lmap = self.localizer_map()
        return tuple(n for n in lmap.names if n != exclude and (lmap.point_rows[n] == row).any())

    def keypoint_info(self, rv: ReferenceView, index: int) -> KeypointInfo:
        if not (0 <= index < len(rv.features)):
            raise LimlocError(f"keypoint index {index} out of range (0..{len(rv.features) - 1})")
        v = self.refs[rv.name]
        st = rv.stages
        uv = rv.features.keypoints[index].astype(np.float64)
        pidx = int(st.lift.point_idx[index])
        cloud_pt = point = depth = pixel = None
        observers: tuple[str, ...] = ()
        if pidx >= 0:
            cloud_pt = self.points([pidx])[0]
            point = st.refinement.xyz[index].astype(np.float64)
            if rv.as_built:
                mp = self.map_point(rv.name, index)
                if mp is not None:
                    point = np.asarray(mp[1], np.float64)
                    observers = self.observers(mp[0], rv.name)
            depth = float(v.pose.transform(point[None])[0, 2])
            cuv, _ = v.camera.project(v.pose.transform(cloud_pt[None]))
            pixel = float(np.hypot(*(pixel_of(cuv)[0] - uv)))
        gt = None
        d = self.depth(v) if v.depth_path is not None else None
        if d is not None:
            c, r = pixel_of(uv[None])[0]
            if 0 <= r < d.shape[0] and 0 <= c < d.shape[1] and d[r, c] > 0:
                gt = float(d[r, c])
        return KeypointInfo(index, (float(uv[0]), float(uv[1])), int(rv.fates[index]),
                            REASONS.get(int(st.lift.reason[index]), "?"), pidx, cloud_pt, point, depth, gt, pixel,
                            observers)

    @staticmethod
    def nearest_keypoint(rv: ReferenceView, uv: tuple[float, float]) -> int:
        if len(rv.features) == 0:
            raise LimlocError(f"{rv.name}: no keypoints")
        d = np.hypot(*(rv.features.keypoints.astype(np.float64) - np.asarray(uv, np.float64)).T)
        return int(np.argmin(d))

    # ------------------------------------------------------------------ RIR

    def pair_metrics(self, cell_size: float, progress=None) -> PairMetrics:
        """Slow (every reference's features, then matching): computed when asked, cached per cell size.
        The features are the map's (features.h5) when there is a map."""
        m = self._metrics.get(float(cell_size))
        if m is None:
            views = list(self.dataset.references)
            feats = {}
            for i, v in enumerate(views):
                feats[v.name] = self.features(v, self.map_config)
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

    def map_images(self) -> dict | None:
        """The map's per-image stats.json entries (--map, or the map the viewer built), None before there is one."""
        if self.map_stats is not None:
            return self.map_stats["images"]
        if self.map_dir is not None and (self.map_dir / "stats.json").is_file():
            return read_map_stats(self.map_dir)[0]["images"]
        return None

    def localizer_map(self):
        """The loaded map's LocalizationMap (None while no map is loaded or built)."""
        return self._lmap

    def localizer(self, progress=None):
        """The Localizer on --map, or on a map built into the cache with the viewer's defaults."""
        with self._map_lock:
            if self._localizer is None:
                from limloc.evaluate import load_localization_map
                from limloc.localize import LocalizeConfig, Localizer, map_feature_config

                if self._lmap is None:
                    map_dir = self._build_cached_map(progress)
                    if progress:
                        progress(f"loading map {map_dir}")
                    self._lmap = load_localization_map(map_dir)
                    self.map_dir = map_dir
                self._localizer = Localizer(self._lmap, LocalizeConfig(features=map_feature_config(self.map_dir)))
            return self._localizer

    def _build_cached_map(self, progress=None) -> Path:
        from limloc.build import build_map

        cfg = BuildConfig()
        out = self.cache_dir / f"map-{map_cache_key(self.dataset, cfg)}"
        if (out / "sfm").is_dir():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
        if progress:
            progress(f"building the map into {out}")
        log.info("building map for %s into %s", self.dataset.root, out)
        t0 = time.perf_counter()
        build_map(self.dataset, out, cfg, progress=False, overwrite=True)
        log.info("map built in %.1f s", time.perf_counter() - t0)
        return out

    def localize(self, name: str) -> Localization:
        """A dataset query, localized by the Localizer exactly as ``limloc localize`` does."""
        if name not in self.queries:
            raise LimlocError(f"no query image named {name!r}")
        v = self.queries[name]
        return self.localize_image(name, v.load_image(grayscale=True), v.camera, v.pose)

    def localize_image(self, name: str, image: np.ndarray, camera: Camera, gt: Pose | None = None,
                       uploaded: bool = False) -> Localization:
        """Any image (uploaded: a photo that is not a dataset query): the Localizer's result, and its
        error when ``gt`` is given."""
        loc = self.localizer()
        t0 = time.perf_counter()
        # The map and the Localizer are in the dataset's frame; the viewer's poses are local.
        far = bool(self.origin.any())
        res, _ = loc.localize_image(name, image, camera, pose_in_world(gt, self.origin) if far and gt is not None
                                    else gt)
        if far:
            res = replace(res, pose=None if res.pose is None else pose_in_local(res.pose, self.origin),
                          points3d=None if res.points3d is None else res.points3d - self.origin)
        err = None
        if res.pose is not None and gt is not None:
            t, r = pose_error(res.pose, gt)
            err = (100.0 * t, r)
        return Localization(name, res, camera, err, time.perf_counter() - t0, uploaded)


DEFAULT_UPLOAD_FOV_DEG = 60.0  # horizontal; a typical phone or webcam photo


def upload_camera(width: int, height: int, focal_px: float = 0.0, fov_deg: float = DEFAULT_UPLOAD_FOV_DEG) -> Camera:
    """A SIMPLE_PINHOLE camera for a photo of this size: the focal length in pixels when given
    (> 0), else from the horizontal field of view; principal point at the image centre (COLMAP's
    convention: measured from the image corner). LimlocError for impossible values."""
    if not np.isfinite(focal_px) or focal_px < 0:
        raise LimlocError(f"focal length must be >= 0 pixels (0: from the field of view), got {focal_px}")
    if focal_px == 0:
        if not (np.isfinite(fov_deg) and 1.0 <= fov_deg <= 170.0):
            raise LimlocError(f"field of view must be in [1, 170] degrees, got {fov_deg}")
        focal_px = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return Camera("SIMPLE_PINHOLE", width, height, (float(focal_px), width / 2.0, height / 2.0))


def decode_upload(name: str, content: bytes) -> np.ndarray:
    """(H, W) uint8 grayscale of an uploaded photo, through the one image reader and its checks
    (:func:`limloc.images.read_image`); LimlocError naming the file when it is not one."""
    return read_image(content, grayscale=True, what=name or "upload")


def camera_scale(lo: np.ndarray, hi: np.ndarray) -> float:
    """Frustum size for a scene of this extent."""
    return float(np.clip(0.04 * np.linalg.norm(hi - lo), 0.05, 0.6))


def fov_aspect(camera: Camera) -> tuple[float, float]:
    """Vertical field of view (radians) and aspect ratio, viser's frustum parameters."""
    fy = camera.focal_lengths[1]
    return 2.0 * float(np.arctan2(camera.height / 2.0, fy)), camera.width / camera.height


def edit_config(config: BuildConfig, mode: str, hpr_exponent: float, s_min: float, s_max: float,
                max_px: float) -> BuildConfig:
    """The GUI's visibility and lift controls applied to a BuildConfig (LimlocError for invalid values)."""
    return replace(config,
                   visibility=replace(config.visibility, mode=mode, hpr_exponent=float(hpr_exponent),
                                      s_min=float(s_min), s_max=float(s_max)),
                   lift=replace(config.lift, max_px=float(max_px)))


__all__ = [
    "COUNTERS", "MODES", "KeypointInfo", "Localization", "ReferenceView", "RIRParams", "ViewerModel",
    "SORT_KEYS", "camera_scale", "counter_diffs", "decode_upload", "rank_references", "reference_table_md", "edit_config", "fov_aspect", "upload_camera",
]
