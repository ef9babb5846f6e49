"""Image retrieval without downloaded weights.

``vocab``: VLAD over the local descriptors (a k-means visual vocabulary learned from the
reference descriptors; residuals summed per word, intra-normalised, signed square root, L2) and
cosine similarity. ``poses``: nearest reference poses to a given prior pose (camera-centre
distance among references whose viewing direction is within an angle), for debugging the
rest of the pipeline with retrieval taken out of the question.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Pose
from .errors import LimlocError

RETRIEVAL_MODES = ("vocab", "poses")


@dataclass(frozen=True)
class RetrievalConfig:
    """num_words: vocabulary size. sample: descriptors drawn for k-means. max_angle_deg: poses mode."""

    num_words: int = 64
    sample: int = 40000
    kmeans_iter: int = 20
    seed: int = 0
    max_angle_deg: float = 45.0

    def __post_init__(self):
        if self.num_words < 2:
            raise LimlocError(f"retrieval num_words must be >= 2, got {self.num_words}")
        if self.sample < self.num_words:
            raise LimlocError(f"retrieval sample ({self.sample}) must be >= num_words ({self.num_words})")
        if not (0 < self.max_angle_deg <= 180):
            raise LimlocError(f"retrieval max_angle_deg must be in (0, 180], got {self.max_angle_deg}")


@dataclass(frozen=True)
class RetrievalIndex:
    """names (R,); words (W, D) float32; vectors (R, W*D) float32, unit rows (zero for no features)."""

    names: tuple[str, ...]
    words: np.ndarray
    vectors: np.ndarray


def _normalize_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding, vectorised with matrix products.

    Args:
        x: (N, D) float32, N >= k.
    Returns:
        (k, D) float32 centres. An emptied cluster keeps its previous centre.
    """
    from scipy.sparse import csr_matrix

    rng = np.random.default_rng(seed)
    n = len(x)
    xx = np.einsum("ij,ij->i", x, x)
    centres = np.empty((k, x.shape[1]), np.float32)
    centres[0] = x[rng.integers(n)]
    d2 = np.maximum(xx + centres[0] @ centres[0] - 2.0 * (x @ centres[0]), 0.0)
    for i in range(1, k):  # k sequential seeding steps, each vectorised over the points
        p = d2.astype(np.float64)
        total = p.sum()
        centres[i] = x[rng.choice(n, p=p / total)] if total > 0 else x[rng.integers(n)]
        d2 = np.minimum(d2, np.maximum(xx + centres[i] @ centres[i] - 2.0 * (x @ centres[i]), 0.0))
    cols = np.arange(n)
    for _ in range(iters):
        # Nearest centre: argmin |c|^2 - 2 x.c (|x|^2 is constant per row).
        assign = (np.einsum("ij,ij->i", centres, centres)[None, :] - 2.0 * (x @ centres.T)).argmin(axis=1)
        onehot = csr_matrix((np.ones(n, np.float32), (assign, cols)), shape=(k, n))
        counts = np.bincount(assign, minlength=k)
        sums = np.asarray(onehot @ x)
        new = centres.copy()
        nz = counts > 0
        new[nz] = sums[nz] / counts[nz, None]
        if np.allclose(new, centres, atol=1e-7):
            break
        centres = new
    return centres


def learn_vocabulary(descriptors: np.ndarray, config: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """(N, D) descriptors -> (W, D) float32 k-means centres of the unit-normalised descriptors."""
    d = _normalize_rows(np.asarray(descriptors, np.float32))
    if len(d) < config.num_words:
        raise LimlocError(
            f"retrieval: {len(d)} reference descriptors, need at least num_words={config.num_words}"
        )
    rng = np.random.default_rng(config.seed)
    if len(d) > config.sample:
        d = d[rng.choice(len(d), config.sample, replace=False)]
    return kmeans(d, config.num_words, config.kmeans_iter, config.seed)


def vlad(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """(N, D) descriptors -> (W*D,) float32 VLAD vector (unit norm; zeros when N == 0)."""
    W, D = words.shape
    if len(descriptors) == 0:
        return np.zeros(W * D, np.float32)
    d = _normalize_rows(np.asarray(descriptors, np.float32))
    # Nearest word by L2: argmin |c|^2 - 2 d.c (|d| = 1 is constant).
    assign = np.argmin(np.einsum("ij,ij->i", words, words)[None, :] - 2.0 * d @ words.T, axis=1)
    # Residual sums per word: sum(d) - count * word, with the sums as one sparse product.
    from scipy.sparse import csr_matrix

    onehot = csr_matrix((np.ones(len(d), np.float32), (assign, np.arange(len(d)))), shape=(W, len(d)))
    v = np.asarray(onehot @ d) - np.bincount(assign, minlength=W)[:, None] * words
    v = _normalize_rows(v)  # intra-normalisation: bursty words do not dominate
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = v.reshape(-1)
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def build_index(ref_descriptors: dict[str, np.ndarray], config: RetrievalConfig = RetrievalConfig()) -> RetrievalIndex:
    """{reference name: (N_i, D) descriptors} -> RetrievalIndex (vocabulary from the references)."""
    if not ref_descriptors:
        raise LimlocError("retrieval: no reference images to index")
    names = tuple(sorted(ref_descriptors))
    dims = {np.asarray(ref_descriptors[n]).shape[1] for n in names if len(ref_descriptors[n])}
    if len(dims) > 1:
        raise LimlocError(f"retrieval: reference descriptors have mixed dimensions {sorted(dims)}")
    rng = np.random.default_rng(config.seed)
    total = sum(len(ref_descriptors[n]) for n in names)
    # An equal share per image, so that k-means sees every image and no image dominates.
    take = max(1, int(np.ceil(config.sample / max(len(names), 1))))
    parts = []
    for n in names:
        d = np.asarray(ref_descriptors[n], np.float32)
        if len(d) > take and total > config.sample:
            d = d[rng.choice(len(d), take, replace=False)]
        parts.append(d)
    words = learn_vocabulary(np.concatenate(parts), config)
    vectors = np.stack([vlad(ref_descriptors[n], words) for n in names])
    return RetrievalIndex(names, words, vectors)


def query(index: RetrievalIndex, descriptors: np.ndarray, k: int = 10) -> list[tuple[str, float]]:
    """Top-k references by cosine similarity of VLAD vectors: [(name, similarity)], best first.

    Empty when the query has no descriptors (nothing to compare).
    """
    if k < 1:
        raise LimlocError(f"retrieval top-k must be >= 1, got {k}")
    if len(descriptors) == 0:
        return []
    if descriptors.shape[1] != index.words.shape[1]:
        raise LimlocError(
            f"retrieval: query descriptors have dimension {descriptors.shape[1]}, "
            f"the index {index.words.shape[1]}"
        )
    sims = index.vectors @ vlad(descriptors, index.words)
    order = np.argsort(-sims, kind="stable")[:k]
    return [(index.names[i], float(sims[i])) for i in order]


# ---------------------------------------------------------------------------- poses


def viewing_angle_deg(dirs: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(R,3) unit viewing directions vs (3,) -> (R,) angles in degrees."""
    return np.degrees(np.arccos(np.clip(dirs @ d, -1.0, 1.0)))


def query_by_pose(
    ref_names: tuple[str, ...] | list[str],
    ref_poses: list[Pose],
    prior: Pose,
    k: int = 10,
    max_angle_deg: float = 45.0,
) -> list[tuple[str, float]]:
    """References nearest to a prior pose: [(name, centre distance m)], nearest first.

    Only references whose viewing direction is within max_angle_deg of the prior's qualify;
    fewer than k are returned when fewer qualify.
    """
    if k < 1:
        raise LimlocError(f"retrieval top-k must be >= 1, got {k}")
    if len(ref_names) != len(ref_poses):
        raise LimlocError("retrieval: reference names and poses differ in length")
    if not ref_poses:
        return []
    centres = np.stack([p.center for p in ref_poses])
    dirs = np.stack([p.viewing_direction for p in ref_poses])
    dist = np.linalg.norm(centres - prior.center, axis=1)
    ok = viewing_angle_deg(dirs, prior.viewing_direction) <= max_angle_deg
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(dist[idx], kind="stable")][:k]
    return [(ref_names[i], float(dist[i])) for i in idx]
