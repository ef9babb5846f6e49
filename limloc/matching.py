"""Local feature matching (mutual nearest neighbour + ratio test, LightGlue) and hloc's matches.h5.

Matchers: ``nn`` (mutual nearest neighbour + Lowe's ratio, numpy), ``lightglue`` (ALIKED and DISK
checkpoints) and ``lighterglue`` (XFeat), the last two from the optional learned extra
(:mod:`limloc.learned`). ``auto`` (the default) takes the extractor's own matcher: ``nn`` for
SIFT, ``lightglue`` for ALIKED and DISK, ``lighterglue`` for XFeat (:func:`default_matcher`).
:func:`resolve_matcher` turns ``auto`` into a concrete config for a feature type once, and
:func:`match_features` runs it on two :class:`~limloc.features.Features`.

hloc's ``matches.h5`` holds one group per image pair, named by :func:`names_to_pair`, with
``matches0 (N0,)`` (index into image 1's keypoints, -1 for unmatched) and
``matching_scores0 (N0,)``. Current hloc nests the pair as ``name0/name1`` and still reads the
older flat ``name0_name1`` groups; both are written and read here by ``separator``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import LimlocError

# Rows of the distance matrix computed at once: bounds memory at CHUNK x N1 float32.
CHUNK_ROWS = 2048
# Descriptor norms count as constant when their spread is below this fraction.
NORM_SPREAD = 1e-4


MATCHERS = ("auto", "nn", "lightglue", "lighterglue")
# Learned matcher -> the feature types it has checkpoints for.
GLUE_FEATURES = {"lightglue": ("aliked", "disk", "superpoint"), "lighterglue": ("xfeat",)}


@dataclass(frozen=True)
class MatcherConfig:
    """How two images' features are matched.

    name: one of MATCHERS; ``auto`` takes the feature type's default (:func:`default_matcher`).
    ratio: (nn) Lowe's ratio test on distances (best / second best < ratio); None disables it.
    mutual: (nn) keep only mutual nearest neighbours.
    max_distance: (nn) absolute L2 distance bound on the best match; None disables it.
    features: (lightglue, lighterglue) the feature type whose checkpoint is used; set by
        :func:`resolve_matcher` from the map's or the extractor's feature type.
    filter_threshold: (lightglue) minimum match confidence (the reference 0.1).
    depth_confidence, width_confidence: (lightglue) early stopping and point pruning, -1
        disables; None takes :data:`limloc.learned.GLUE_DEFAULTS` for the checkpoint.
    weights: (lightglue) a checkpoint file instead of the shipped one; required for superpoint
        (:func:`resolve_matcher` takes it from the features' ``superpoint_lightglue_weights``).
    precision: (lightglue) ``auto`` (bfloat16 for LightGlue where the CPU has it natively, else
        float32; LighterGlue float32), ``float32`` or ``bfloat16``; resolved when matching
        (:func:`matcher_precision` says how).
    """

    ratio: float | None = 0.8
    mutual: bool = True
    max_distance: float | None = None
    name: str = "auto"
    features: str | None = None
    filter_threshold: float = 0.1
    depth_confidence: float | None = None
    width_confidence: float | None = None
    weights: str | None = None
    precision: str = "auto"

    def __post_init__(self):
        from .learned import PRECISIONS

        if self.precision not in PRECISIONS:
            raise LimlocError(f"matcher precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.name not in MATCHERS:
            raise LimlocError(f"unknown matcher {self.name!r} (use {', '.join(MATCHERS)})")
        if self.ratio is not None and not (0.0 < self.ratio <= 1.0):
            raise LimlocError(f"matcher ratio must be in (0, 1], got {self.ratio}")
        if self.max_distance is not None and self.max_distance <= 0:
            raise LimlocError(f"matcher max_distance must be positive, got {self.max_distance}")
        if not (0.0 <= self.filter_threshold < 1.0):
            raise LimlocError(f"matcher filter_threshold must be in [0, 1), got {self.filter_threshold}")
        for k in ("depth_confidence", "width_confidence"):
            v = getattr(self, k)
            if v is not None and not (v == -1 or 0.0 < v < 1.0):
                raise LimlocError(f"matcher {k} must be -1 (off) or in (0, 1), got {v}")
        if self.name in GLUE_FEATURES and self.features is not None and self.features not in GLUE_FEATURES[self.name]:
            raise LimlocError(
                f"matcher {self.name} has weights for {', '.join(GLUE_FEATURES[self.name])} features, "
                f"not {self.features}"
            )


def default_matcher(feature_name: str | None) -> str:
    """The matcher a feature type is matched with by default (``nn`` for SIFT and unknown types)."""
    for matcher, feats in GLUE_FEATURES.items():
        if feature_name in feats:
            return matcher
    return "nn"


def resolve_matcher(config: MatcherConfig, features) -> MatcherConfig:
    """A concrete matcher config (name != auto; ``features`` set for learned matchers).

    Args:
        features: the extractor that produced the features to be matched: its name, or its
            :class:`limloc.features.FeatureConfig` (which also names user-supplied LightGlue
            weights); None: unknown, SIFT-like.
    Raises:
        LimlocError: a learned matcher asked for features it has no checkpoint for, or for
            superpoint without a checkpoint file; early stopping or pruning asked of nn.
    """
    feature_name = getattr(features, "name", features)
    name = default_matcher(feature_name) if config.name == "auto" else config.name
    if name in GLUE_FEATURES:
        feats = config.features or feature_name
        if feats not in GLUE_FEATURES[name]:
            raise LimlocError(
                f"matcher {name} has weights for {', '.join(GLUE_FEATURES[name])} features, not {feats or 'unknown'}"
            )
        weights = config.weights
        if weights is None and feats == "superpoint":
            weights = getattr(features, "superpoint_lightglue_weights", None)
            if weights is None:
                raise LimlocError("superpoint LightGlue weights are not shipped and never downloaded: "
                                  "pass --superpoint-lightglue-weights PATH (or --matcher nn)")
        return replace(config, name=name, features=feats, weights=weights)
    given = [k for k in ("depth_confidence", "width_confidence") if getattr(config, k) is not None]
    if given:  # LightGlue's settings for a matcher that has none: a mistake, not a no-op
        flag = "--" + given[0].replace("_", "-")
        raise LimlocError(f"{given[0]} ({flag}) is a setting of the learned matchers ({', '.join(GLUE_FEATURES)}), "
                          f"not of {name} (the matcher of {feature_name or 'these'} features)")
    return replace(config, name=name, features=None, weights=None)


def matcher_precision(config: MatcherConfig) -> str | None:
    """The arithmetic a resolved learned matcher runs in (``float32`` / ``bfloat16``); None for nn."""
    if config.name not in GLUE_FEATURES:
        return None
    from .learned import resolve_precision

    return resolve_precision(config.precision, config.features, "match")


def matcher_adaptive(config: MatcherConfig) -> dict | None:
    """A resolved learned matcher's early stopping and point pruning (``depth_confidence``,
    ``width_confidence``; -1 is off); None for nn."""
    if config.name not in GLUE_FEATURES:
        return None
    from .learned import glue_adaptive

    depth, width = glue_adaptive(config.features, config.depth_confidence, config.width_confidence)
    return {"depth_confidence": depth, "width_confidence": width}


@dataclass(frozen=True)
class Matches:
    """Index pairs into (keypoints0, keypoints1) and a score per match (higher is better).

    pairs: (K, 2) int64. scores: (K,) float32 in [0, 1] (1 - best/second-best distance ratio).
    """

    pairs: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.pairs)


def empty_matches() -> Matches:
    return Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32))


def _nearest_two(d0: np.ndarray, d1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two nearest neighbours in d1 of every row of d0, and whether the match is mutual.

    Works on similarities: |a - b|^2 = |a|^2 + |b|^2 - 2ab, so the nearest b of a row is the
    argmax of ab - |b|^2/2 and the nearest a of a column the argmax of ab - |a|^2/2. With
    constant norms (RootSIFT and most learned descriptors are unit vectors) the offsets are
    skipped: they change distances by at most the norms' spread.

    Args:
        d0: (N0, D) float32. d1: (N1, D) float32, N1 >= 1.
    Returns:
        nn (N0,) int64, dist1 (N0,), dist2 (N0,) (inf when N1 == 1) squared distances,
        mutual (N0,) bool: row i is also the nearest row of d0 for d1[nn[i]].
    """
    n0, n1 = len(d0), len(d1)
    sq0 = np.einsum("ij,ij->i", d0, d0)
    sq1 = np.einsum("ij,ij->i", d1, d1)
    const0 = np.ptp(sq0) <= NORM_SPREAD * max(float(sq0.max()), 1e-12)
    const1 = np.ptp(sq1) <= NORM_SPREAD * max(float(sq1.max()), 1e-12)
    nn = np.empty(n0, np.int64)
    best = np.empty(n0, np.float32)  # row key at nn
    best_c = np.empty(n0, np.float32)  # column key at nn
    second = np.full(n0, -np.inf, np.float32)
    col_max = np.full(n1, -np.inf, np.float32)
    for s in range(0, n0, CHUNK_ROWS):
        S = d0[s : s + CHUNK_ROWS] @ d1.T
        rows = np.arange(len(S))
        # Column maxima reduce along axis 0, which numpy vectorises (argmax there is slow).
        Kc = S if const0 else S - 0.5 * sq0[s : s + len(S), None]
        np.maximum(col_max, Kc.max(axis=0), out=col_max)
        # Kc is read out (max, best_c) before Kr is written, so they may share S.
        Kr = S if const1 else S - 0.5 * sq1[None, :]
        j = Kr.argmax(axis=1)
        nn[s : s + len(S)] = j
        best[s : s + len(S)] = Kr[rows, j]
        best_c[s : s + len(S)] = Kc[rows, j]
        if n1 >= 2:
            Kr[rows, j] = -np.inf
            second[s : s + len(S)] = Kr.max(axis=1)
    mutual = best_c >= col_max[nn]
    # Back to squared distances, clipped against round-off.
    if const1:
        best, second = best - 0.5 * sq1.mean(), second - 0.5 * sq1.mean()
    dist1 = np.maximum(sq0 - 2.0 * best, 0.0)
    dist2 = np.where(np.isfinite(second), np.maximum(sq0 - 2.0 * second, 0.0), np.inf)
    return nn, dist1.astype(np.float32), dist2.astype(np.float32), mutual


def match_descriptors(d0: np.ndarray, d1: np.ndarray, config: MatcherConfig = MatcherConfig()) -> Matches:
    """Match two descriptor sets.

    Args:
        d0: (N0, D) descriptors of image 0. d1: (N1, D) descriptors of image 1 (same D).
    Returns:
        Matches with pairs (K, 2) = (index in d0, index in d1), sorted by the index in d0.
    """
    if config.name in GLUE_FEATURES:
        raise LimlocError(f"matcher {config.name} needs keypoints and image sizes: use match_features")
    d0 = np.ascontiguousarray(d0, dtype=np.float32)
    d1 = np.ascontiguousarray(d1, dtype=np.float32)
    if d0.ndim != 2 or d1.ndim != 2 or d0.shape[1] != d1.shape[1]:
        raise LimlocError(f"descriptor shapes do not match: {d0.shape} vs {d1.shape}")
    if len(d0) == 0 or len(d1) == 0:
        return empty_matches()
    nn, dist1, dist2, mutual = _nearest_two(d0, d1)
    keep = mutual.copy() if config.mutual else np.ones(len(d0), bool)
    # Ratio on distances, tested on squares to avoid square roots of every entry.
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.sqrt(dist1 / dist2)
    ratio = np.where(np.isfinite(ratio), ratio, 0.0)
    if config.ratio is not None:
        keep &= ratio < config.ratio
    if config.max_distance is not None:
        keep &= dist1 <= config.max_distance**2
    idx = np.flatnonzero(keep)
    pairs = np.stack([idx, nn[idx]], axis=1).astype(np.int64)
    return Matches(pairs, (1.0 - ratio[idx]).astype(np.float32))


def match_features(f0, f1, config: MatcherConfig = MatcherConfig(), feature_name: str | None = None) -> Matches:
    """Match two images' features.

    Args:
        f0, f1: :class:`limloc.features.Features` of images 0 and 1 (keypoints with pixel centres at
            integers, descriptors (N, D), image_size (W, H)).
        config: a matcher config; ``auto`` is resolved with ``feature_name``.
        feature_name: the extractor of both feature sets (needed for ``auto`` and learned matchers
            unless ``config.features`` is set).
    Returns:
        Matches with pairs (K, 2) = (index in f0, index in f1), sorted by the index in f0, scores in [0, 1]
        (nn: 1 - distance ratio; LightGlue: match confidence).
    """
    if config.name == "auto" or (config.name in GLUE_FEATURES and config.features is None):
        config = resolve_matcher(config, feature_name)
    if config.name not in GLUE_FEATURES:
        return match_descriptors(f0.descriptors, f1.descriptors, config)
    from .learned import glue_match

    pairs, scores = glue_match(
        f0.keypoints, f0.descriptors, f0.image_size, f1.keypoints, f1.descriptors, f1.image_size,
        config.features, config.filter_threshold, config.depth_confidence, config.width_confidence,
        config.weights, config.precision,
    )
    return Matches(pairs, scores)


# ---------------------------------------------------------------------------- hloc files


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's group name for a pair (``/`` in current hloc, ``_`` in older files)."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def matches_to_array(matches: Matches, n0: int, n1: int) -> tuple[np.ndarray, np.ndarray]:
    """(K,2) pairs -> hloc's ``matches0 (n0,)`` (-1 unmatched) and ``matching_scores0 (n0,)``.

    matches0 is int16 as in hloc when n1 fits, int32 otherwise (int16 would overflow).
    """
    dtype = np.int16 if n1 <= np.iinfo(np.int16).max else np.int32
    m0 = np.full(n0, -1, dtype)
    s0 = np.zeros(n0, np.float16)
    if len(matches):
        if matches.pairs[:, 0].max() >= n0 or matches.pairs[:, 1].max() >= n1:
            raise LimlocError(f"match indices exceed keypoint counts ({n0}, {n1})")
        m0[matches.pairs[:, 0]] = matches.pairs[:, 1]
        s0[matches.pairs[:, 0]] = matches.scores
    return m0, s0


def write_matches_h5(
    path: str | os.PathLike,
    matches: dict[tuple[str, str], tuple[Matches, int, int]],
    separator: str = "/",
) -> Path:
    """Write ``{(name0, name1): (Matches, n0, n1)}`` in hloc's matches.h5 layout.

    Existing pairs in the file are replaced; others are kept (like hloc's incremental matching).
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as f:
        for (name0, name1), (m, n0, n1) in matches.items():
            key = names_to_pair(name0, name1, separator)
            if key in f:
                del f[key]
            g = f.create_group(key)
            m0, s0 = matches_to_array(m, n0, n1)
            g.create_dataset("matches0", data=m0)
            g.create_dataset("matching_scores0", data=s0)
    return path


def read_matches_h5(path: str | os.PathLike, name0: str, name1: str) -> Matches:
    """Read one pair the way hloc does: either order, either separator.

    Returns Matches with pairs (K, 2) = (index in name0, index in name1).
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise LimlocError(f"{path}: matches file not found")
    with h5py.File(path, "r") as f:
        for sep in ("/", "_"):
            for a, b, rev in ((name0, name1, False), (name1, name0, True)):
                key = names_to_pair(a, b, sep)
                if key in f and isinstance(f[key], h5py.Group) and "matches0" in f[key]:
                    m0 = np.asarray(f[key]["matches0"]).astype(np.int64)
                    s0 = np.asarray(f[key]["matching_scores0"]).astype(np.float32)
                    idx = np.flatnonzero(m0 >= 0)
                    pairs = np.stack([idx, m0[idx]], axis=1)
                    if rev:
                        pairs = pairs[:, ::-1].copy()
                    return Matches(pairs, s0[idx])
    raise LimlocError(f"{path}: no matches for pair ({name0!r}, {name1!r})")
