"""Reference Image Reduction (RIR, paper section 3.1).

The map is divided into a regular grid. Inside a cell every pair of reference images (i, j)
gets a *global* metric C_ij, the cosine similarity of their shooting directions (optical axes
in the world), and a *local* metric F_ij, the number of matches between them that agree with
the known relative pose, also kept relative to the smaller image as the overlap
O_ij = F_ij / min(n_i, n_j) (n: keypoints matched), which does not depend on how textured the
place is. A pair is redundant when C_ij >= cos_threshold, F_ij >= min_inliers and
O_ij >= min_overlap; of a redundant pair the image with fewer keypoints goes.

Two greedy, deterministic selections; in both every removed image has a kept partner in its own
cell with which it is redundant (so a cell is never emptied and no image that is the only view of
some region, by these metrics, goes):

- ``cover`` (default): a small dominating set of the redundancy graph. Repeatedly keep the image
  that covers the most images not yet covered (itself and its redundant partners), more
  keypoints first on ties; an image never kept is removed, its partner the first kept image that
  covered it. Redundancy is a local notion, so chains matter: under ``pairwise`` an image removed
  by a neighbour stops covering anything, and the kept set drifts towards textured images with
  gaps between them; ``cover`` keeps the images central to their neighbourhoods. On 7-Scenes
  redkitchen (225 references) it kept fewer images than ``pairwise`` at the same thresholds and,
  at equal counts, localized better than ``pairwise`` and about as well as uniform thinning (see
  the README). It needs F_ij of every same-cell pair with C_ij >= cos_threshold.
- ``pairwise``: the paper's rule read literally. Images are visited from most to fewest
  keypoints and an image is removed when it is redundant with an already kept image, so of a
  redundant pair the image with fewer keypoints goes and the kept images are pairwise
  non-redundant.

Neither greedy is exactly monotone in its thresholds (set cover and independent sets are not): on
the 225-image 7-Scenes import, 25 of 4,564 neighbouring threshold steps keep one image fewer at the
stricter step with ``cover`` (10 with ``pairwise``), never more than one.

The metrics of all pairs are computed once (:func:`compute_pair_metrics`) and thresholded many
times (:func:`select`), so an interactive slider can re-run the selection in milliseconds. A
single selection (:func:`reduce_views`) matches only the pairs it can use: with ``pairwise``
those the greedy visit asks about (an image against the kept images that could explain its
removal), with ``cover`` the same-cell pairs with C_ij >= cos_threshold.
"""

from __future__ import annotations

import heapq
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .atomic import run_key, write_json_atomic, write_npz_atomic
from .dataset import View
from .errors import LimlocError
from .features import FeatureConfig, Features, extract_features, keep_strongest
from .geometry import epipolar_errors_px
from .matching import MatcherConfig, match_descriptors


@dataclass(frozen=True)
class RIRConfig:
    """RIR parameters.

    cell_size: grid cell edge in metres.
    grid: "3d" cells, or "2d" cells over the ground plane (the axis ``up_axis`` is ignored).
    up_axis: world axis pointing up (0, 1, 2) for the 2d grid.
    cos_threshold: C_ij threshold (cosine of the angle between optical axes; 0.95 is 18 deg).
    min_inliers: F_ij threshold (pose-verified matches), a floor for weakly textured images.
    min_overlap: O_ij threshold, the fraction of the smaller image's keypoints that match the
        other image and agree with the known relative pose.
    epipolar_px: a match is an inlier when its epipolar error is below this.
    match_min_cos: :func:`compute_pair_metrics` never matches pairs whose C_ij is below this
        (they can never be redundant for any cos_threshold >= match_min_cos); bounds the cost.
    max_keypoints: strongest keypoints per image used for F_ij (matching cost).
    selection: ``cover`` or ``pairwise`` (module docstring).
    """

    cell_size: float = 2.0
    grid: str = "3d"
    up_axis: int = 2
    cos_threshold: float = 0.95
    min_inliers: int = 100
    min_overlap: float = 0.33
    epipolar_px: float = 4.0
    match_min_cos: float = 0.5
    max_keypoints: int = 2048
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    selection: str = "cover"

    def __post_init__(self):
        check_thresholds(self.cos_threshold, self.min_inliers, self.min_overlap)
        check_selection(self.selection)
        if not (np.isfinite(self.cell_size) and self.cell_size > 0):
            raise LimlocError(f"RIR cell size must be a positive number of metres, got {self.cell_size}")
        if self.grid not in ("2d", "3d"):
            raise LimlocError(f"RIR grid must be '2d' or '3d', got {self.grid!r}")
        if self.up_axis not in (0, 1, 2):
            raise LimlocError(f"RIR up axis must be 0, 1 or 2, got {self.up_axis}")
        if not (self.epipolar_px > 0):
            raise LimlocError(f"RIR epipolar threshold must be positive, got {self.epipolar_px}")
        if not (-1.0 <= self.match_min_cos <= 1.0):
            raise LimlocError(f"RIR match_min_cos must be in [-1, 1], got {self.match_min_cos}")
        if self.max_keypoints <= 0:
            raise LimlocError(f"RIR max_keypoints must be positive, got {self.max_keypoints}")


SELECTIONS = ("cover", "pairwise")


def check_selection(selection: str) -> None:
    if selection not in SELECTIONS:
        raise LimlocError(f"RIR selection must be one of {', '.join(SELECTIONS)}, got {selection!r}")


def check_thresholds(cos_threshold: float, min_inliers: float, min_overlap: float = 0.0) -> None:
    if not (np.isfinite(cos_threshold) and -1.0 <= cos_threshold <= 1.0):
        raise LimlocError(f"RIR cos threshold must be in [-1, 1], got {cos_threshold}")
    if not (np.isfinite(min_inliers) and min_inliers >= 0):
        raise LimlocError(f"RIR min inliers must be a non-negative number, got {min_inliers}")
    if not (np.isfinite(min_overlap) and 0.0 <= min_overlap <= 1.0):
        raise LimlocError(f"RIR min overlap must be in [0, 1], got {min_overlap}")


@dataclass(frozen=True)
class PairMetrics:
    """Cached RIR metrics of a set of reference images.

    names: (N,) image names. cells: (N,) int64 cell id per image. keypoints: (N,) int64.
    i, j: (P,) int64 image indices of the pairs sharing a cell (i < j).
    cos: (P,) float64 C_ij. inliers: (P,) int64 F_ij (-1 where not matched).
    match_min_cos: the lowest cos_threshold these metrics can answer exactly.
    overlap: (P,) float64 O_ij = F_ij / min(n_i, n_j) with n the keypoints matched (-1 where
        not matched); None derives it from ``keypoints``.
    only_for: None when every pair with C_ij >= match_min_cos is matched; otherwise the one
        (cos_threshold, min_inliers, min_overlap) the pairs were matched for
        (:func:`reduce_views`), the only thresholds :func:`select` accepts then.
    """

    names: tuple[str, ...]
    cells: np.ndarray
    keypoints: np.ndarray
    i: np.ndarray
    j: np.ndarray
    cos: np.ndarray
    inliers: np.ndarray
    match_min_cos: float
    overlap: np.ndarray | None = None
    only_for: tuple[float, float, float] | None = None

    def __post_init__(self):
        if self.overlap is None:
            object.__setattr__(self, "overlap", pair_overlap(self.inliers, self.keypoints, self.i, self.j))


@dataclass(frozen=True)
class Selection:
    """Result of thresholding: kept (N,) bool and, per removed image, why."""

    names: tuple[str, ...]
    kept: np.ndarray
    removals: tuple[dict, ...]
    cos_threshold: float
    min_inliers: int
    min_overlap: float = 0.0
    selection: str = "cover"

    @property
    def kept_names(self) -> list[str]:
        return [n for n, k in zip(self.names, self.kept) if k]

    @property
    def removed_names(self) -> list[str]:
        return [n for n, k in zip(self.names, self.kept) if not k]


def pair_overlap(inliers: np.ndarray, keypoints: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """O_ij = F_ij / min(n_i, n_j): (P,) float64, -1 where F_ij is -1 (not matched)."""
    inliers = np.asarray(inliers)
    n = np.minimum(np.asarray(keypoints)[i], np.asarray(keypoints)[j]) if len(inliers) else np.zeros(0)
    out = np.where(inliers >= 0, inliers / np.maximum(n, 1), -1.0)
    return np.asarray(out, np.float64).reshape(-1)


def cell_ids(centers: np.ndarray, cell_size: float, grid: str = "3d", up_axis: int = 2) -> np.ndarray:
    """Grid cell of each camera centre.

    Args:
        centers: (N, 3) camera centres in the world.
    Returns:
        (N,) int64 cell ids (dense, 0..C-1, in order of first appearance of sorted cells).
    """
    keys = np.floor(np.asarray(centers, dtype=np.float64) / cell_size).astype(np.int64)
    if grid == "2d":
        keys = np.delete(keys, up_axis, axis=1)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    return ids.reshape(-1).astype(np.int64)


def same_cell_pairs(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j), i < j, with cells[i] == cells[j]; (P,), (P,) int64, sorted."""
    order = np.argsort(cells, kind="stable")
    ii, jj = [], []
    bounds = np.flatnonzero(np.diff(cells[order])) + 1
    for group in np.split(order, bounds):
        if len(group) > 1:
            g = np.sort(group)
            a, b = np.triu_indices(len(g), k=1)
            ii.append(g[a])
            jj.append(g[b])
    if not ii:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = np.concatenate(ii), np.concatenate(jj)
    o = np.lexsort((j, i))
    return i[o], j[o]


def verified_matches(f0: Features, f1: Features, v0: View, v1: View, config: RIRConfig) -> int:
    """F_ij: matches between two images consistent with their known relative pose."""
    m = match_descriptors(f0.descriptors, f1.descriptors, config.matcher)
    if len(m) == 0:
        return 0
    err = epipolar_errors_px(
        f0.keypoints[m.pairs[:, 0]], f1.keypoints[m.pairs[:, 1]], v0.camera, v1.camera, v0.pose, v1.pose
    )
    return int((err < config.epipolar_px).sum())


def _pair_geometry(views: Sequence[View], features: dict[str, Features], config: RIRConfig):
    """Checks, then (names, cells, i, j, cos, reduced features, matched keypoint counts)."""
    if not views:
        raise LimlocError("RIR needs at least one reference image")
    missing = [v.name for v in views if v.name not in features]
    if missing:
        raise LimlocError(f"RIR: no features for image {missing[0]!r}")
    if any(v.pose is None for v in views):
        raise LimlocError("RIR: every reference image needs a pose")
    names = tuple(v.name for v in views)
    if len(set(names)) != len(names):
        raise LimlocError("RIR: reference image names must be unique")
    centers = np.stack([v.pose.center for v in views])
    dirs = np.stack([v.pose.viewing_direction for v in views])
    cells = cell_ids(centers, config.cell_size, config.grid, config.up_axis)
    i, j = same_cell_pairs(cells)
    cos = np.einsum("ij,ij->i", dirs[i], dirs[j]) if len(i) else np.zeros(0)
    reduced = {n: keep_strongest(features[n], config.max_keypoints) for n in names}
    used = np.array([len(reduced[n]) for n in names], np.int64)
    return names, cells, i, j, np.asarray(cos, np.float64), reduced, used


class ReductionCheckpoint:
    """The features and pair counts F_ij of an interrupted reduction, kept in a
    :class:`limloc.atomic.Checkpoint` (``features/<name>`` and ``pairs/<name>|<name>`` steps; the
    features as one ``.npz`` each), so ``reduce --resume`` redoes only what was not finished."""

    SAVE_EVERY_S = 2.0  # pair counts are written at most this often (a kill loses at most that much)

    def __init__(self, state):
        self.state = state
        (state.root / "features").mkdir(exist_ok=True)
        self._saved = time.monotonic()
        self.reused = {"features": 0, "pairs": 0}  # taken from the interrupted run

    def features(self, index: int, view: View, config: FeatureConfig) -> Features:
        step = f"features/{view.name}"
        done = self.state.get(step)
        if done is not None:
            self.reused["features"] += 1
            with np.load(self.state.root / "features" / done["file"], allow_pickle=False) as z:
                return Features(z["keypoints"], z["descriptors"], z["scores"], tuple(int(v) for v in z["image_size"]))
        f = extract_features(view.load_image(grayscale=True), config, what=str(view.image_path))
        name = f"{index:06d}.npz"
        write_npz_atomic(self.state.root / "features" / name, keypoints=f.keypoints, descriptors=f.descriptors,
                         scores=f.scores, image_size=np.asarray(f.image_size, np.int64))
        self.state.mark(step, {"file": name})
        return f

    def inliers(self, a: View, b: View, compute: Callable[[], int]) -> int:
        step = f"pairs/{a.name}|{b.name}"
        done = self.state.get(step)
        if done is not None:
            self.reused["pairs"] += 1
            return int(done["inliers"])
        n = int(compute())
        now = time.monotonic()
        due = now - self._saved >= self.SAVE_EVERY_S
        self.state.mark(step, {"inliers": n}, save=due)
        if due:
            self._saved = now
        return n

    def save(self) -> None:
        self.state.save()


def _verify(a: View, b: View, reduced: dict[str, Features], config: RIRConfig,
            checkpoint: ReductionCheckpoint | None) -> int:
    def compute() -> int:
        return verified_matches(reduced[a.name], reduced[b.name], a, b, config)

    return compute() if checkpoint is None else checkpoint.inliers(a, b, compute)


def compute_pair_metrics(
    views: Sequence[View],
    features: dict[str, Features],
    config: RIRConfig = RIRConfig(),
    progress: Callable[[int, int], None] | None = None,
    checkpoint: ReductionCheckpoint | None = None,
) -> PairMetrics:
    """C_ij for every same-cell pair, F_ij and O_ij for those with C_ij >= match_min_cos."""
    names, cells, i, j, cos, reduced, used = _pair_geometry(views, features, config)
    inliers = np.full(len(i), -1, np.int64)
    todo = np.flatnonzero(cos >= config.match_min_cos)
    for step, p in enumerate(todo):
        inliers[p] = _verify(views[i[p]], views[j[p]], reduced, config, checkpoint)
        if progress is not None:
            progress(step + 1, len(todo))
    keypoints = np.array([len(features[n]) for n in names], np.int64)
    return PairMetrics(names, cells, keypoints, i, j, cos, inliers, config.match_min_cos,
                       pair_overlap(inliers, used, i, j))


def greedy_order(names: Sequence[str], keypoints: np.ndarray) -> list[int]:
    """Visit order: more keypoints first, then name, so "fewer keypoints" is a strict order."""
    return sorted(range(len(names)), key=lambda k: (-int(keypoints[k]), names[k]))


def _rank(names: Sequence[str], keypoints: np.ndarray) -> np.ndarray:
    """(N,) int64 position of each image in :func:`greedy_order`."""
    rank = np.empty(len(names), np.int64)
    rank[greedy_order(names, keypoints)] = np.arange(len(names))
    return rank


def _neighbours(n: int, i: np.ndarray, j: np.ndarray, mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """Per image, [(other image, pair index)] of the pairs selected by ``mask`` ((P,) bool)."""
    out: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for p in np.flatnonzero(mask).tolist():
        a, b = int(i[p]), int(j[p])
        out[a].append((b, p))
        out[b].append((a, p))
    return out


def _greedy(names, keypoints, i, j, cos, cos_threshold: float, redundant: Callable[[int], bool]):
    """The greedy visit shared by :func:`select` and :func:`reduce_views`.

    An image is compared with the kept images that have more keypoints and share its cell with
    C_ij >= cos_threshold, most similar direction first; the first redundant one (``redundant(p)``
    for pair index p) removes it. Returns kept (N,) bool and [(removed, partner, pair)].
    """
    n = len(names)
    candidates = _neighbours(n, i, j, cos >= cos_threshold)
    rank = _rank(names, keypoints)
    kept = np.ones(n, bool)
    removed = []
    for k in greedy_order(names, keypoints):
        stronger = sorted(((q, p) for q, p in candidates[k] if rank[q] < rank[k] and kept[q]),
                          key=lambda x: (-cos[x[1]], rank[x[0]]))
        for q, p in stronger:
            if redundant(p):
                kept[k] = False
                removed.append((k, q, p))
                break
    return kept, removed


def _cover(names, keypoints, i, j, redundant: np.ndarray):
    """Greedy dominating set of the graph whose edges are the pairs ``redundant`` ((P,) bool).

    Lazy evaluation: a candidate's gain (images it would newly cover) only shrinks, so a popped
    entry whose gain is still current is the best one. Ties: more keypoints, then name.
    Returns kept (N,) bool and [(removed, partner, pair)] in the order images were covered.
    """
    n = len(names)
    partners = _neighbours(n, i, j, redundant)
    covered = np.zeros(n, bool)
    kept = np.zeros(n, bool)
    rank = _rank(names, keypoints)  # the tie-break

    def gain(k: int) -> int:
        return int(not covered[k]) + sum(1 for q, _ in partners[k] if not covered[q])

    heap = [(-gain(k), int(rank[k]), k) for k in range(n)]
    heapq.heapify(heap)
    by = {}
    left = n  # images not yet covered
    while left:
        g, r, k = heapq.heappop(heap)
        now = gain(k)
        if now != -g:
            if now > 0:
                heapq.heappush(heap, (-now, r, k))
            continue
        kept[k] = True
        left -= int(not covered[k])
        covered[k] = True
        for q, p in sorted(partners[k], key=lambda x: rank[x[0]]):
            if not covered[q]:
                covered[q] = True
                left -= 1
                by[q] = (k, p)
    removed = [(q, k, p) for q, (k, p) in by.items() if not kept[q]]
    return kept, removed


def _removal(metrics: PairMetrics, k: int, q: int, p: int) -> dict:
    return {
        "removed": metrics.names[k],
        "kept_partner": metrics.names[q],
        "cos": round(float(metrics.cos[p]), 6),
        "inliers": int(metrics.inliers[p]),
        "overlap": round(float(metrics.overlap[p]), 4),
        "keypoints_removed": int(metrics.keypoints[k]),
        "keypoints_partner": int(metrics.keypoints[q]),
        "cell": int(metrics.cells[k]),
    }


def select(metrics: PairMetrics, cos_threshold: float, min_inliers: float, min_overlap: float = 0.0,
           selection: str = "cover") -> Selection:
    """Threshold cached metrics (see the module docstring for the two greedy rules). Deterministic."""
    check_thresholds(cos_threshold, min_inliers, min_overlap)
    check_selection(selection)
    if cos_threshold < metrics.match_min_cos - 1e-12:
        raise LimlocError(
            f"RIR cos threshold {cos_threshold} is below {metrics.match_min_cos}, the lowest value "
            "the cached metrics were computed for"
        )
    if metrics.only_for is not None and selection == "cover":
        raise LimlocError("RIR metrics matched for one pairwise selection cannot answer a cover selection; "
                          "compute_pair_metrics gives metrics for any threshold")
    if metrics.only_for is not None and not np.allclose(metrics.only_for, (cos_threshold, min_inliers, min_overlap)):
        raise LimlocError(
            f"RIR metrics were matched for the thresholds {metrics.only_for} only; "
            "compute_pair_metrics gives metrics for any threshold"
        )
    ok = (metrics.inliers >= 0) & (metrics.inliers >= min_inliers) & (metrics.overlap >= min_overlap)
    if selection == "cover":
        kept, removed = _cover(metrics.names, metrics.keypoints, metrics.i, metrics.j, ok & (metrics.cos >= cos_threshold))
    else:
        kept, removed = _greedy(metrics.names, metrics.keypoints, metrics.i, metrics.j, metrics.cos, cos_threshold,
                                lambda p: bool(ok[p]))
    removals = tuple(_removal(metrics, k, q, p) for k, q, p in removed)
    return Selection(metrics.names, kept, removals, float(cos_threshold), int(min_inliers), float(min_overlap),
                     selection)


def thin_uniformly(names: Sequence[str], count: int) -> list[str]:
    """The No-RIR ablation: ``count`` images evenly spaced along the capture order."""
    names = sorted(names)
    if not (1 <= count <= len(names)):
        raise LimlocError(f"cannot thin {len(names)} images to {count}")
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, count)).astype(int))
    return [names[i] for i in idx]


def selection_report(selection: Selection, metrics: PairMetrics, config: RIRConfig, seconds: float,
                     timings: dict[str, float] | None = None) -> dict:
    cfg = asdict(config)
    cfg["cos_threshold"], cfg["min_inliers"] = selection.cos_threshold, selection.min_inliers
    cfg["min_overlap"] = selection.min_overlap
    out = {
        "config": cfg,
        "images": len(selection.names),
        "kept_count": int(selection.kept.sum()),
        "removed_count": int((~selection.kept).sum()),
        "kept_fraction": round(float(selection.kept.mean()), 4),
        "cells": int(metrics.cells.max() + 1) if len(metrics.cells) else 0,
        "pairs_in_cells": int(len(metrics.i)),
        "pairs_matched": int((metrics.inliers >= 0).sum()),
        "seconds": round(seconds, 3),
    }
    if timings is not None:
        out["timings"] = {k: round(v, 3) for k, v in timings.items()}
    out["kept"] = selection.kept_names
    out["removed"] = list(selection.removals)
    return out


def extract_reference_features(
    views: Sequence[View], config: FeatureConfig = FeatureConfig(), progress: bool = True,
    checkpoint: ReductionCheckpoint | None = None,
) -> dict[str, Features]:
    """Local features of every view, from the grayscale image as the map build reads it."""
    from tqdm import tqdm

    out = {}
    for k, v in enumerate(tqdm(views, desc="features", unit="img", disable=not progress, leave=False)):
        if checkpoint is not None:
            out[v.name] = checkpoint.features(k, v, config)
        else:
            out[v.name] = extract_features(v.load_image(grayscale=True), config, what=str(v.image_path))
    return out


def lazy_pair_metrics(
    views: Sequence[View],
    features: dict[str, Features],
    config: RIRConfig = RIRConfig(),
    progress: Callable[[int, int], None] | None = None,
    checkpoint: ReductionCheckpoint | None = None,
) -> tuple[Selection, PairMetrics]:
    """One selection at the config's thresholds, matching only the pairs it can use; same result
    as ``select(compute_pair_metrics(...), ...)``.

    ``cover`` matches every same-cell pair with C_ij >= cos_threshold (its metrics then answer
    any threshold from there up); ``pairwise`` only those its greedy visit asks about.

    Returns:
        The selection and the metrics of the matched pairs (``pairwise``: ``only_for`` set).
    """
    if config.selection == "cover":
        metrics = compute_pair_metrics(views, features, replace(config, match_min_cos=config.cos_threshold), progress,
                                       checkpoint)
        return select(metrics, config.cos_threshold, config.min_inliers, config.min_overlap, "cover"), metrics
    names, cells, i, j, cos, reduced, used = _pair_geometry(views, features, config)
    inliers = np.full(len(i), -1, np.int64)
    overlap = np.full(len(i), -1.0)
    total = int((cos >= config.cos_threshold).sum())
    done = [0]

    def redundant(p: int) -> bool:
        if inliers[p] < 0:
            inliers[p] = _verify(views[i[p]], views[j[p]], reduced, config, checkpoint)
            overlap[p] = inliers[p] / max(min(used[i[p]], used[j[p]]), 1)
            done[0] += 1
            if progress is not None:
                progress(done[0], total)
        return bool(inliers[p] >= config.min_inliers and overlap[p] >= config.min_overlap)

    keypoints = np.array([len(features[n]) for n in names], np.int64)
    kept, removed = _greedy(names, keypoints, i, j, cos, config.cos_threshold, redundant)
    thresholds = (config.cos_threshold, float(config.min_inliers), config.min_overlap)
    metrics = PairMetrics(names, cells, keypoints, i, j, cos, inliers, config.cos_threshold, overlap, thresholds)
    removals = tuple(_removal(metrics, k, q, p) for k, q, p in removed)
    selection = Selection(names, kept, removals, float(config.cos_threshold), int(config.min_inliers),
                          float(config.min_overlap), "pairwise")
    return selection, metrics


def reduce_views(
    views: Sequence[View],
    config: RIRConfig = RIRConfig(),
    features: dict[str, Features] | None = None,
    feature_config: FeatureConfig = FeatureConfig(),
    progress: bool = True,
    checkpoint: ReductionCheckpoint | None = None,
) -> tuple[Selection, PairMetrics, dict]:
    """RIR over reference views: (selection, metrics of the matched pairs, JSON-ready report).

    The report's ``timings`` split the cost into feature extraction and pair matching (of this
    run: what ``checkpoint`` gave back from an interrupted one costs nothing).
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    if features is None:
        features = extract_reference_features(views, feature_config, progress, checkpoint)
    t1 = time.perf_counter()
    bar = tqdm(desc="RIR pairs", unit="pair", disable=not progress, leave=False)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    selection, metrics = lazy_pair_metrics(views, features, config, tick, checkpoint)
    bar.close()
    if checkpoint is not None:
        checkpoint.save()
    t2 = time.perf_counter()
    timings = {"features": t1 - t0, "matching": t2 - t1}
    return selection, metrics, selection_report(selection, metrics, config, t2 - t0, timings)


def reduction_key(views, config: RIRConfig, feature_config: FeatureConfig) -> str:
    """Identity of a reduction (:func:`limloc.atomic.run_key`: settings, :func:`limloc.dataset.view_stamps`)."""
    from .dataset import view_stamps

    return run_key({"rir": repr(config), "features": repr(feature_config), "views": view_stamps(views)})


def reduce_with_checkpoint(dataset, out: str | os.PathLike, config: RIRConfig = RIRConfig(),
                           feature_config: FeatureConfig = FeatureConfig(), resume: bool = False,
                           progress: bool = True) -> dict:
    """``limloc reduce``: RIR of the dataset's references into the JSON report ``out``, its
    features and pair counts kept in ``OUT.partial/`` until done (:class:`ReductionCheckpoint`);
    ``resume`` continues an interrupted run of the same settings and data, to the same report."""
    from .atomic import Checkpoint
    from .executors import checkpoint_dir

    out = Path(out)
    if not out.parent.is_dir():
        raise LimlocError(f"{out.parent}: output directory does not exist")
    state = Checkpoint(checkpoint_dir(out), reduction_key(dataset.references, config, feature_config), resume,
                       "reduce")
    try:
        checkpoint = ReductionCheckpoint(state)
        _, _, report = reduce_views(dataset.references, config, feature_config=feature_config, progress=progress,
                                    checkpoint=checkpoint)
        report["dataset"] = str(dataset.root)
        report["reused"] = checkpoint.reused
        write_json_atomic(out, report)
    except BaseException:
        if not state.done:
            state.remove()  # nothing to resume from
        raise
    state.remove()
    return report
