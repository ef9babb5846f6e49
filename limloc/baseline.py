"""The image-only reference map: triangulation from known poses (what hloc does with COLMAP).

Steps: reference pairs from poses (nearby centres, similar viewing directions, a cap per image);
the same features and matcher as LiM-Loc (``auto``: nearest neighbour for SIFT, LightGlue for the
learned features); epipolar verification of each pair's matches with the known relative pose
(:func:`match_pairs`, shared by both triangulators); then one of

- ``colmap`` (:mod:`limloc.triangulation`): COLMAP's own point triangulator through pycolmap, the
  step hloc's triangulation runs, with COLMAP's filters and a point-only bundle adjustment;
- ``dlt``: tracks from the pairwise matches (connected components over (image, keypoint) nodes),
  multi-view DLT per track, vectorised over all tracks, with a few rounds of dropping observations
  whose reprojection error is large; then tracks with too small a triangulation angle or points
  behind a camera are dropped.

The map is written with :func:`limloc.mapio.write_reference_map`, so the same localizer runs on
both maps, plus hloc's ``pairs.txt`` and ``matches.h5`` (and COLMAP's ``database.db``).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from .atomic import check_output
from .camera import Camera, Pose
from .errors import LimlocError
from .features import FeatureConfig, Features, extract_features
from .geometry import epipolar_errors_px
from .matching import MatcherConfig, Matches, match_features, resolve_matcher
from .triangulation import PairMatches

TRIANGULATORS = ("colmap", "dlt")
PAIRS_FILE = "pairs.txt"
MATCHES_FILE = "matches.h5"


@dataclass(frozen=True)
class BaselineConfig:
    """Image-only triangulation parameters.

    features, matcher: as for LiM-Loc; ``auto`` matches with the feature type's own matcher.
    triangulator: ``colmap`` (COLMAP's point triangulator, :mod:`limloc.triangulation`) or ``dlt``
        (our multi-view DLT below).
    bundle_adjust: ``colmap`` only: COLMAP's point-only bundle adjustment (poses held) and filters.

    pairs_per_image: nearest references (by centre distance) matched with each image.
    max_pair_angle_deg: viewing directions of a pair differ by at most this.
    max_pair_distance_m: centre distance bound for a pair (None: no bound).
    max_epipolar_px: Sampson error bound of a verified match under the known poses.
    max_reproj_px: ``dlt``: reprojection error bound of a kept observation.
    min_tri_angle_deg: ``dlt``: largest angle between the rays of a track at its point (COLMAP: 1.5).
    refine_rounds: ``dlt``: rounds of dropping each track's worst observation.

    ``colmap`` keeps COLMAP's own thresholds (4 px, 1.5 deg, tracks of three or more images).
    """

    features: FeatureConfig = FeatureConfig()
    matcher: MatcherConfig = MatcherConfig()
    pairs_per_image: int = 20
    max_pair_angle_deg: float = 30.0
    max_pair_distance_m: float | None = None
    max_epipolar_px: float = 4.0
    max_reproj_px: float = 4.0
    min_tri_angle_deg: float = 1.5
    refine_rounds: int = 4
    triangulator: str = "colmap"
    bundle_adjust: bool = True

    def __post_init__(self):
        if self.triangulator not in TRIANGULATORS:
            raise LimlocError(f"unknown triangulator {self.triangulator!r} (use {', '.join(TRIANGULATORS)})")
        if self.pairs_per_image < 1:
            raise LimlocError(f"baseline pairs_per_image must be >= 1, got {self.pairs_per_image}")
        for k in ("max_pair_angle_deg", "max_epipolar_px", "max_reproj_px"):
            if not getattr(self, k) > 0:
                raise LimlocError(f"baseline {k} must be positive, got {getattr(self, k)}")
        if self.min_tri_angle_deg < 0:
            raise LimlocError(f"baseline min_tri_angle_deg must be >= 0, got {self.min_tri_angle_deg}")


def pairs_from_poses(poses: list[Pose], k: int, max_angle_deg: float,
                     max_distance_m: float | None = None) -> np.ndarray:
    """Covisible-looking image pairs from poses.

    Each image is paired with its k nearest others (centre distance) among those whose viewing
    direction is within max_angle_deg (and within max_distance_m).

    Returns:
        (P, 2) int64 unique pairs (i < j).
    """
    n = len(poses)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    c = np.stack([p.center for p in poses])
    d = np.stack([p.viewing_direction for p in poses])
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    ok = d @ d.T >= np.cos(np.radians(max_angle_deg))
    if max_distance_m is not None:
        ok &= dist <= max_distance_m
    np.fill_diagonal(ok, False)
    dist = np.where(ok, dist, np.inf)
    kk = min(k, n - 1)
    nn = np.argsort(dist, axis=1, kind="stable")[:, :kk]
    i = np.repeat(np.arange(n), kk)
    j = nn.reshape(-1)
    good = np.isfinite(dist[i, j])
    pairs = np.sort(np.stack([i[good], j[good]], axis=1), axis=1)
    return np.unique(pairs, axis=0).astype(np.int64)


def verify_matches(matches: Matches, kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, cam1: Camera,
                   pose0: Pose, pose1: Pose, max_px: float) -> Matches:
    """Keep the matches consistent with the known relative pose (Sampson error <= max_px)."""
    if not len(matches):
        return matches
    err = epipolar_errors_px(kp0[matches.pairs[:, 0]], kp1[matches.pairs[:, 1]], cam0, cam1, pose0, pose1)
    keep = err <= max_px
    return Matches(matches.pairs[keep], matches.scores[keep])


@dataclass(frozen=True)
class Tracks:
    """Observations grouped into tracks, sorted by track.

    image (M,) int64, keypoint (M,) int64, track (M,) int64 in [0, T).
    """

    image: np.ndarray
    keypoint: np.ndarray
    track: np.ndarray

    @property
    def num_tracks(self) -> int:
        return int(self.track.max()) + 1 if len(self.track) else 0


def build_tracks(num_keypoints: list[int], pair_matches: list[tuple[int, int, np.ndarray]]) -> Tracks:
    """Union of pairwise matches into tracks (connected components over (image, keypoint)).

    Args:
        num_keypoints: keypoints per image.
        pair_matches: [(image i, image j, (K, 2) keypoint index pairs)].
    Returns:
        Tracks with >= 2 images each. Where a component holds several keypoints of one image
        (inconsistent matches) that image's observations are dropped from the track.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offset = np.concatenate([[0], np.cumsum(num_keypoints)]).astype(np.int64)
    a = [offset[i] + m[:, 0] for i, j, m in pair_matches if len(m)]
    b = [offset[j] + m[:, 1] for i, j, m in pair_matches if len(m)]
    if not a:
        z = np.zeros(0, np.int64)
        return Tracks(z, z, z)
    a, b = np.concatenate(a), np.concatenate(b)
    nodes = np.unique(np.concatenate([a, b]))
    ia, ib = np.searchsorted(nodes, a), np.searchsorted(nodes, b)
    g = coo_matrix((np.ones(len(ia), np.int8), (ia, ib)), shape=(len(nodes), len(nodes)))
    _, comp = connected_components(g, directed=False)
    image = np.searchsorted(offset, nodes, side="right") - 1
    kp = nodes - offset[image]
    # Drop (component, image) groups with several keypoints.
    key = comp.astype(np.int64) * len(num_keypoints) + image
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    keep = cnt[inv] == 1
    comp, image, kp = comp[keep], image[keep], kp[keep]
    # Tracks need two images.
    uc, inv, cnt = np.unique(comp, return_inverse=True, return_counts=True)
    keep = cnt[inv] >= 2
    comp, image, kp = comp[keep], image[keep], kp[keep]
    _, track = np.unique(comp, return_inverse=True)
    order = np.lexsort((image, track))
    return Tracks(image[order].astype(np.int64), kp[order].astype(np.int64), track[order].astype(np.int64))


def _dlt(rays: np.ndarray, P: np.ndarray, track: np.ndarray, weight: np.ndarray, T: int) -> np.ndarray:
    """Multi-view DLT for all tracks at once.

    Args:
        rays: (M, 2) normalised image coordinates (z = 1) of the observations.
        P: (M, 3, 4) cam_from_world [R | t] of each observation's image.
        track: (M,) track index. weight: (M,) 0/1 (observation used or not). T: number of tracks.
    Returns:
        (T, 4) homogeneous points (smallest eigenvector of the summed normal equations).
    """
    r1 = rays[:, :1] * P[:, 2] - P[:, 0]
    r2 = rays[:, 1:] * P[:, 2] - P[:, 1]
    A = (r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :]) * weight[:, None, None]
    M = np.zeros((T, 4, 4))
    np.add.at(M, track, A)
    _, vec = np.linalg.eigh(M)
    return vec[:, :, 0]


def _solve(rays, P, track, use, T, focal):
    """DLT with the used observations -> xyz (T,3), reprojection error px (M,), depth (M,)."""
    X = _dlt(rays, P, track, use.astype(np.float64), T)
    w = X[:, 3]
    xyz = X[:, :3] / np.where(np.abs(w) < 1e-12, 1e-12, w)[:, None]
    pc = np.einsum("mij,mj->mi", P[:, :, :3], xyz[track]) + P[:, :, 3]
    z = pc[:, 2]
    # Reprojection error in normalised coordinates, scaled to pixels by the focal length.
    err = np.linalg.norm(pc[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None] - rays, axis=1) * focal
    return xyz, err, z


def _max_pair_angle_deg(rays_world: np.ndarray, track: np.ndarray, use: np.ndarray, T: int) -> np.ndarray:
    """(M,3) unit rays (point -> camera centre), grouped by sorted track -> (T,) largest pairwise angle."""
    idx = np.flatnonzero(use)
    tr = track[idx]
    start = np.searchsorted(tr, np.arange(T))
    cnt = np.bincount(tr, minlength=T)
    # All ordered pairs within each track: obs k pairs with the cnt[track] obs of its track.
    rep = cnt[tr]
    i = np.repeat(np.arange(len(idx)), rep)
    within = np.arange(len(i)) - np.repeat(np.cumsum(rep) - rep, rep)
    j = start[tr[i]] + within
    cosang = np.einsum("ij,ij->i", rays_world[idx[i]], rays_world[idx[j]])
    best = np.ones(T)
    np.minimum.at(best, tr[i], cosang)
    return np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))


def triangulate_tracks(tracks: Tracks, keypoints: list[np.ndarray], cameras: list[Camera], poses: list[Pose],
                       config: BaselineConfig = BaselineConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate every track from known poses.

    Returns:
        xyz (T, 3) float64; valid (T,) bool (enough inlier views, angle, in front);
        inlier (M,) bool per observation (reprojection error <= max_reproj_px).
    """
    T, M = tracks.num_tracks, len(tracks.track)
    if T == 0:
        return np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0, bool)
    uv = np.empty((M, 2))
    rays = np.empty((M, 2))
    for i in np.unique(tracks.image):  # per image, vectorised over its observations
        sel = tracks.image == i
        uv[sel] = keypoints[i][tracks.keypoint[sel]]
        rays[sel] = cameras[i].unproject(uv[sel])[:, :2]
    Pimg = np.stack([np.hstack([p.R, p.t[:, None]]) for p in poses])
    P = Pimg[tracks.image]
    fimg = np.array([np.mean(c.focal_lengths) for c in cameras])[tracks.image]
    use = np.ones(M, bool)
    for _ in range(config.refine_rounds):
        xyz, err, z = _solve(rays, P, tracks.track, use, T, fimg)
        bad = use & ((err > config.max_reproj_px) | (z <= 0))
        if not bad.any():
            break
        # Drop only each track's worst observation per round: one gross outlier drags the DLT
        # point so that good observations look bad too until it is gone.
        worst = np.full(T, -1.0)
        score = np.where(bad, np.where(z <= 0, np.inf, err), -1.0)
        np.maximum.at(worst, tracks.track, score)
        use &= ~(bad & (score == worst[tracks.track]))
    xyz, err, z = _solve(rays, P, tracks.track, use, T, fimg)
    use &= (err <= config.max_reproj_px) & (z > 0)
    n_use = np.bincount(tracks.track, weights=use, minlength=T)
    centres = np.stack([p.center for p in poses])[tracks.image]
    d = centres - xyz[tracks.track]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    angle = _max_pair_angle_deg(d, tracks.track, use, T)
    # A track with a rejected observation behind a camera is still fine; all kept ones are in front.
    valid = (n_use >= 2) & (angle >= config.min_tri_angle_deg) & np.isfinite(xyz).all(axis=1)
    return xyz, valid, use


@dataclass
class BaselineStats:
    triangulator: str = ""
    reference_images: int = 0
    pairs: int = 0
    raw_matches: int = 0
    verified_matches: int = 0
    tracks: int = 0
    points: int = 0
    observations: int = 0
    mean_track_length: float = 0.0
    mean_reprojection_px: float = 0.0
    keypoints_per_image: float = 0.0
    lifted_per_image: float = 0.0
    lift_ratio: float = 0.0
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)


def match_pairs(views, features: dict[str, Features], config: BaselineConfig = BaselineConfig(),
                progress: bool = False) -> list[PairMatches]:
    """Reference pairs from the poses, matched and verified with the known relative poses.

    Returns:
        One PairMatches per pair of :func:`pairs_from_poses` (indices into ``views``).
    """
    poses = [v.pose for v in views]
    pairs = pairs_from_poses(poses, config.pairs_per_image, config.max_pair_angle_deg, config.max_pair_distance_m)
    matcher = resolve_matcher(config.matcher, config.features)
    it = pairs.tolist()
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"match pairs ({matcher.name})", unit="pair")
    out = []
    for i, j in it:
        fi, fj = features[views[i].name], features[views[j].name]
        m = match_features(fi, fj, matcher)
        v = verify_matches(m, fi.keypoints, fj.keypoints, views[i].camera, views[j].camera, poses[i], poses[j],
                           config.max_epipolar_px)
        out.append(PairMatches(i, j, m.pairs.astype(np.int64), v.pairs.astype(np.int64)))
    return out


def triangulate_dlt(views, features: dict[str, Features], pairs: list[PairMatches],
                    config: BaselineConfig = BaselineConfig()) -> tuple[np.ndarray, dict[str, np.ndarray], int]:
    """Tracks + multi-view DLT -> (xyz (P, 3), {name: (N,) point index or -1}, number of tracks)."""
    feats = [features[v.name] for v in views]
    tracks = build_tracks([len(f) for f in feats], [(p.i, p.j, p.verified) for p in pairs])
    xyz, valid, inlier = triangulate_tracks(tracks, [f.keypoints for f in feats], [v.camera for v in views],
                                            [v.pose for v in views], config)
    point_of_track = np.full(tracks.num_tracks, -1, np.int64)
    point_of_track[valid] = np.arange(int(valid.sum()))
    pok = {v.name: np.full(len(f), -1, np.int64) for v, f in zip(views, feats)}
    obs_pt = np.where(inlier, point_of_track[tracks.track], -1)
    for i, v in enumerate(views):
        sel = tracks.image == i
        pok[v.name][tracks.keypoint[sel]] = obs_pt[sel]
    return xyz[valid], pok, tracks.num_tracks


def reprojection_errors_px(views, features: dict[str, Features], xyz: np.ndarray,
                           point_of_keypoint: dict[str, np.ndarray]) -> np.ndarray:
    """(M,) pixel distance between each observation's keypoint and its point's projection (inf behind)."""
    errs = [np.zeros(0)]
    for v in views:
        idx = point_of_keypoint[v.name]
        has = np.flatnonzero(idx >= 0)
        if not len(has):
            continue
        uv, ok = v.camera.project(v.pose.transform(xyz[idx[has]]))
        e = np.linalg.norm(uv - features[v.name].keypoints[has].astype(np.float64), axis=1)
        errs.append(np.where(ok, e, np.inf))
    return np.concatenate(errs)


def triangulate_map(views, features: dict[str, Features], config: BaselineConfig = BaselineConfig(),
                    progress: bool = False, pairs: list[PairMatches] | None = None,
                    database: str | os.PathLike | None = None):
    """Image-only map in memory.

    Args:
        views: reference views (name, camera, pose).
        features: {name: Features} for every view.
        progress: a progress bar over the matched pairs.
        pairs: matched pairs from :func:`match_pairs` (default: matched here).
        database: ``colmap``: keep COLMAP's database at this path.
    Returns:
        (points_xyz (P, 3), point_of_keypoint {name: (N,) int64}, BaselineStats, colours (P, 3) uint8 or None).
    """
    if len(views) < 2:
        raise LimlocError(f"image-only triangulation needs at least two reference images, got {len(views)}")
    t0 = time.perf_counter()
    st = BaselineStats(triangulator=config.triangulator, reference_images=len(views))
    if pairs is None:
        pairs = match_pairs(views, features, config, progress)
    st.pairs = len(pairs)
    st.raw_matches = int(sum(len(p.raw) for p in pairs))
    st.verified_matches = int(sum(len(p.verified) for p in pairs))
    t1 = time.perf_counter()
    colors = None
    if config.triangulator == "colmap":
        from .triangulation import triangulate_colmap

        xyz, colors, pok, _ = triangulate_colmap(views, {v.name: features[v.name].keypoints for v in views}, pairs,
                                                 bundle_adjust=config.bundle_adjust, database=database)
        st.tracks = len(xyz)
    else:
        xyz, pok, st.tracks = triangulate_dlt(views, features, pairs, config)
    t2 = time.perf_counter()
    st.points = len(xyz)
    err = reprojection_errors_px(views, features, xyz, pok)
    st.observations = len(err)
    st.mean_track_length = float(len(err) / max(len(xyz), 1))
    st.mean_reprojection_px = float(np.mean(err)) if len(err) else 0.0
    n_kp = np.array([len(features[v.name]) for v in views], float)
    n_lift = np.array([int((pok[v.name] >= 0).sum()) for v in views], float)
    st.keypoints_per_image = float(n_kp.mean()) if len(n_kp) else 0.0
    st.lifted_per_image = float(n_lift.mean()) if len(n_lift) else 0.0
    st.lift_ratio = float(n_lift.sum() / max(n_kp.sum(), 1))
    st.timings = {"matching": t1 - t0, "triangulation": t2 - t1}
    st.seconds = time.perf_counter() - t0
    return xyz, pok, st, colors


def write_pairs(path: str | os.PathLike, views, pairs: list[PairMatches]) -> None:
    """hloc's pairs file: one ``name0 name1`` line per matched pair."""
    from pathlib import Path

    Path(path).write_text("".join(f"{views[p.i].name} {views[p.j].name}\n" for p in pairs))


def build_baseline_map(dataset, out: str | os.PathLike, config: BaselineConfig = BaselineConfig(),
                       features: dict[str, Features] | None = None, overwrite: bool = False,
                       progress: bool = False) -> BaselineStats:
    """Extract features (unless given) for all references, triangulate and write the map.

    The map directory holds ``sfm/``, ``features.h5``, ``stats.json``, hloc's ``pairs.txt`` and
    ``matches.h5`` (the raw matches of every pair), and for ``colmap`` the ``database.db`` that
    COLMAP triangulated from (raw matches and the verified two-view geometries).

    Returns:
        BaselineStats (also written to out/stats.json); seconds include extraction.
    """
    import tempfile
    from pathlib import Path

    from .mapio import MAP_FORMAT_VERSION, write_reference_map
    from .matching import write_matches_h5

    t0 = time.perf_counter()
    views = list(dataset.references)
    if len(views) < 2:
        raise LimlocError(f"{dataset.root}: image-only triangulation needs at least two reference images, "
                          f"got {len(views)}")
    out = check_output(out, overwrite)
    feats = dict(features or {})
    it = [v for v in views if v.name not in feats]
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="features", unit="img")
    for v in it:
        feats[v.name] = extract_features(v.load_image(grayscale=True), config.features, what=str(v.image_path))
    t_ext = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="limloc-baseline-") as tmp:
        tmp = Path(tmp)
        pairs = match_pairs(views, feats, config, progress)
        database = tmp / "database.db" if config.triangulator == "colmap" else None
        xyz, pok, st, colors = triangulate_map(views, feats, config, progress=progress, pairs=pairs,
                                               database=database)
        st.timings = {"extract": t_ext, **st.timings}
        write_pairs(tmp / PAIRS_FILE, views, pairs)
        write_matches_h5(tmp / MATCHES_FILE, {
            (views[p.i].name, views[p.j].name): (Matches(p.raw, np.ones(len(p.raw), np.float32)),
                                                 len(feats[views[p.i].name]), len(feats[views[p.j].name]))
            for p in pairs})
        st.seconds = time.perf_counter() - t0
        stats = {"format_version": MAP_FORMAT_VERSION, **asdict(st)}
        stats["config"] = json.loads(json.dumps(asdict(config)))
        moved = {PAIRS_FILE: tmp / PAIRS_FILE, MATCHES_FILE: tmp / MATCHES_FILE}
        if database is not None:
            moved["database.db"] = database
        write_reference_map(out, views, feats, xyz, pok, point_colors=colors, overwrite=overwrite,
                            extra_files={"stats.json": json.dumps(stats, indent=1)}, extra_paths=moved)
    return st
