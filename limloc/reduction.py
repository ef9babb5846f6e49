"""Reference Image Reduction (RIR, paper section 3.1).

The map is divided into a regular grid. Inside a cell every pair of reference images (i, j)
gets a *global* metric C_ij, the cosine similarity of their shooting directions (optical axes
in the world), and a *local* metric F_ij, the number of matches between them that agree with
the known relative pose. A pair is redundant when C_ij >= cos_threshold and
F_ij >= min_inliers; of a redundant pair the image with fewer keypoints goes.

The metrics are computed once (:func:`compute_pair_metrics`) and thresholded many times
(:func:`select`), so an interactive slider can re-run the selection in microseconds.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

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
    cos_threshold: C_ij threshold (cosine of the angle between optical axes).
    min_inliers: F_ij threshold (pose-verified matches).
    epipolar_px: a match is an inlier when its epipolar error is below this.
    match_min_cos: pairs whose C_ij is below this are never matched (they can never be
        redundant for any cos_threshold >= match_min_cos); bounds the matching cost.
    max_keypoints: strongest keypoints per image used for F_ij (matching cost).
    """

    cell_size: float = 2.0
    grid: str = "3d"
    up_axis: int = 2
    cos_threshold: float = 0.9
    min_inliers: int = 100
    epipolar_px: float = 4.0
    match_min_cos: float = 0.5
    max_keypoints: int = 2048
    matcher: MatcherConfig = field(default_factory=MatcherConfig)

    def __post_init__(self):
        check_thresholds(self.cos_threshold, self.min_inliers)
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


def check_thresholds(cos_threshold: float, min_inliers: float) -> None:
    if not (np.isfinite(cos_threshold) and -1.0 <= cos_threshold <= 1.0):
        raise LimlocError(f"RIR cos threshold must be in [-1, 1], got {cos_threshold}")
    if not (np.isfinite(min_inliers) and min_inliers >= 0):
        raise LimlocError(f"RIR min inliers must be a non-negative number, got {min_inliers}")


@dataclass(frozen=True)
class PairMetrics:
    """Cached RIR metrics of a set of reference images.

    names: (N,) image names. cells: (N,) int64 cell id per image. keypoints: (N,) int64.
    i, j: (P,) int64 image indices of the pairs sharing a cell (i < j).
    cos: (P,) float64 C_ij. inliers: (P,) int64 F_ij (-1 where not matched: C_ij < match_min_cos).
    match_min_cos: the lowest cos_threshold these metrics can answer exactly.
    """

    names: tuple[str, ...]
    cells: np.ndarray
    keypoints: np.ndarray
    i: np.ndarray
    j: np.ndarray
    cos: np.ndarray
    inliers: np.ndarray
    match_min_cos: float


@dataclass(frozen=True)
class Selection:
    """Result of thresholding: kept (N,) bool and, per removed image, why."""

    names: tuple[str, ...]
    kept: np.ndarray
    removals: tuple[dict, ...]
    cos_threshold: float
    min_inliers: int

    @property
    def kept_names(self) -> list[str]:
        return [n for n, k in zip(self.names, self.kept) if k]

    @property
    def removed_names(self) -> list[str]:
        return [n for n, k in zip(self.names, self.kept) if not k]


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


def compute_pair_metrics(
    views: Sequence[View],
    features: dict[str, Features],
    config: RIRConfig = RIRConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> PairMetrics:
    """Compute C_ij for every same-cell pair and F_ij for those with C_ij >= match_min_cos."""
    if not views:
        raise LimlocError("RIR needs at least one reference image")
    missing = [v.name for v in views if v.name not in features]
    if missing:
        raise LimlocError(f"RIR: no features for image {missing[0]!r}")
    if any(v.pose is None for v in views):
        raise LimlocError("RIR: every reference image needs a pose")
    names = tuple(v.name for v in views)
    centers = np.stack([v.pose.center for v in views])
    dirs = np.stack([v.pose.viewing_direction for v in views])
    cells = cell_ids(centers, config.cell_size, config.grid, config.up_axis)
    i, j = same_cell_pairs(cells)
    cos = np.einsum("ij,ij->i", dirs[i], dirs[j]) if len(i) else np.zeros(0)
    inliers = np.full(len(i), -1, np.int64)
    todo = np.flatnonzero(cos >= config.match_min_cos)
    reduced = {n: keep_strongest(features[n], config.max_keypoints) for n in names}
    for step, p in enumerate(todo):
        a, b = views[i[p]], views[j[p]]
        inliers[p] = verified_matches(reduced[a.name], reduced[b.name], a, b, config)
        if progress is not None:
            progress(step + 1, len(todo))
    keypoints = np.array([len(features[n]) for n in names], np.int64)
    return PairMetrics(names, cells, keypoints, i, j, cos, inliers, config.match_min_cos)


def select(metrics: PairMetrics, cos_threshold: float, min_inliers: float) -> Selection:
    """Threshold cached metrics.

    Images are visited from most to fewest keypoints (ties by name); an image is removed when
    it forms a redundant pair with an image that is kept and has more keypoints. So every
    removed image is covered by a kept one in its own cell (a cell is never emptied), and
    kept images are pairwise non-redundant. Deterministic.
    """
    check_thresholds(cos_threshold, min_inliers)
    if cos_threshold < metrics.match_min_cos - 1e-12:
        raise LimlocError(
            f"RIR cos threshold {cos_threshold} is below {metrics.match_min_cos}, the lowest value "
            "the cached metrics were computed for"
        )
    n = len(metrics.names)
    redundant = (metrics.cos >= cos_threshold) & (metrics.inliers >= min_inliers)
    ri, rj = metrics.i[redundant], metrics.j[redundant]
    rc, rf = metrics.cos[redundant], metrics.inliers[redundant]
    partners: list[list[tuple[int, float, int]]] = [[] for _ in range(n)]
    for a, b, c, f in zip(ri.tolist(), rj.tolist(), rc.tolist(), rf.tolist()):
        partners[a].append((b, c, f))
        partners[b].append((a, c, f))
    # Rank: more keypoints first, then name, so "fewer keypoints" is a strict order.
    order = sorted(range(n), key=lambda k: (-int(metrics.keypoints[k]), metrics.names[k]))
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    kept = np.ones(n, bool)
    removals = []
    for k in order:
        stronger = [(p, c, f) for p, c, f in partners[k] if rank[p] < rank[k] and kept[p]]
        if stronger:
            # The most similar kept partner explains the removal.
            p, c, f = max(stronger, key=lambda x: (x[2], x[1], -rank[x[0]]))
            kept[k] = False
            removals.append(
                {
                    "removed": metrics.names[k],
                    "kept_partner": metrics.names[p],
                    "cos": round(float(c), 6),
                    "inliers": int(f),
                    "keypoints_removed": int(metrics.keypoints[k]),
                    "keypoints_partner": int(metrics.keypoints[p]),
                    "cell": int(metrics.cells[k]),
                }
            )
    return Selection(metrics.names, kept, tuple(removals), float(cos_threshold), int(min_inliers))


def thin_uniformly(names: Sequence[str], count: int) -> list[str]:
    """The No-RIR ablation: ``count`` images evenly spaced along the capture order."""
    names = sorted(names)
    if not (1 <= count <= len(names)):
        raise LimlocError(f"cannot thin {len(names)} images to {count}")
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, count)).astype(int))
    return [names[i] for i in idx]


def selection_report(selection: Selection, metrics: PairMetrics, config: RIRConfig, seconds: float) -> dict:
    cfg = asdict(config)
    cfg["cos_threshold"], cfg["min_inliers"] = selection.cos_threshold, selection.min_inliers
    return {
        "config": cfg,
        "images": len(selection.names),
        "kept_count": int(selection.kept.sum()),
        "removed_count": int((~selection.kept).sum()),
        "kept_fraction": round(float(selection.kept.mean()), 4),
        "cells": int(metrics.cells.max() + 1) if len(metrics.cells) else 0,
        "pairs_in_cells": int(len(metrics.i)),
        "pairs_matched": int((metrics.inliers >= 0).sum()),
        "seconds": round(seconds, 3),
        "kept": selection.kept_names,
        "removed": list(selection.removals),
    }


def write_json_atomic(path: str | os.PathLike, data: dict) -> Path:
    path = Path(path)
    if not path.parent.is_dir():
        raise LimlocError(f"{path.parent}: output directory does not exist")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)
    return path


def extract_reference_features(
    views: Sequence[View], config: FeatureConfig = FeatureConfig(), progress: bool = True
) -> dict[str, Features]:
    """Local features of every view (the images are read from disk one at a time)."""
    from tqdm import tqdm

    out = {}
    for v in tqdm(views, desc="features", unit="img", disable=not progress, leave=False):
        out[v.name] = extract_features(v.load_image(), config)
    return out


def reduce_views(
    views: Sequence[View],
    config: RIRConfig = RIRConfig(),
    features: dict[str, Features] | None = None,
    feature_config: FeatureConfig = FeatureConfig(),
    progress: bool = True,
) -> tuple[Selection, PairMetrics, dict]:
    """RIR over reference views: (selection, cached metrics, JSON-ready report)."""
    import time

    from tqdm import tqdm

    from dataclasses import replace

    t0 = time.perf_counter()
    # One selection needs only the pairs that can pass its own cos threshold: match no others.
    config = replace(config, match_min_cos=max(config.match_min_cos, config.cos_threshold))
    if features is None:
        features = extract_reference_features(views, feature_config, progress)
    bar = tqdm(desc="RIR pairs", unit="pair", disable=not progress, leave=False)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    metrics = compute_pair_metrics(views, features, config, tick)
    bar.close()
    selection = select(metrics, config.cos_threshold, config.min_inliers)
    return selection, metrics, selection_report(selection, metrics, config, time.perf_counter() - t0)
